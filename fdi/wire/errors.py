"""The wire's limits, its rejection reasons, :class:`WireError` and the thread-safe
:class:`RejectCounter` every node keeps (docs/wire.md)."""

from __future__ import annotations

import threading
from collections.abc import Iterator

SCHEMA_VERSION = 1
MAX_PAYLOAD = 1 << 20  # bytes; larger payloads are rejected ("too_large")
MAX_INT = (1 << 63) - 1  # ticks, sequence numbers and counters fit an int64
MAX_STR = 1 << 12  # longest string field / info value / map key
MAX_INFO = 64  # most entries in a ctl info map
MAX_HOPS = 255  # largest tx hop count of a row avoided on reports
J_INVALID = -1.0  # diag J value meaning "not evaluated" (NaN is not allowed on the wire)

ROLES = ("world", "agent", "netem", "router", "recorder")
CTL_NAMES = ("start", "stop", "hello", "config", "resync")
KINDS = ("truth", "sense", "tx", "rx", "cmd", "diag", "netem_stats", "ctl")
ROBOT_KINDS = ("sense", "tx", "rx", "cmd", "diag")  # keys ending in a robot id

REASONS = (
    "too_large",  # payload above MAX_PAYLOAD
    "msgpack",  # not decodable msgpack (bad bytes, truncated, too deep, extra data)
    "not_map",  # top level is not a map
    "version",  # "v" missing or not SCHEMA_VERSION
    "kind",  # "type" missing or not the expected kind; unknown kind
    "field",  # a required field is missing
    "type",  # a field has the wrong type (bool for int, str for float, ...)
    "shape",  # wrong length / nesting, or lengths that must agree do not
    "nonfinite",  # NaN or +-inf in a float field
    "id_range",  # a robot id outside [0, n_robots)
    "value",  # out-of-range value: negative tick/seq/count/range, plr outside [0,1], ...
    "order",  # ids that must be strictly increasing are not
    "key",  # malformed key expression, or key and payload disagree
)


class WireError(ValueError):
    """A rejected key or message. ``reason`` is a short stable code from REASONS."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REASONS, reason
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class RejectCounter:
    """Thread-safe count of rejected messages by reason (zenoh callbacks run on their own
    threads)."""

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, reason: str | WireError) -> None:
        key = reason.reason if isinstance(reason, WireError) else reason
        with self._lock:
            self._counts[key] = self._counts.get(key, 0) + 1

    def count(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))

    def __getitem__(self, reason: str) -> int:
        return self.count(reason)

    def __iter__(self) -> Iterator[str]:
        return iter(self.as_dict())

    def __len__(self) -> int:
        with self._lock:
            return len(self._counts)

    def __repr__(self) -> str:
        return f"RejectCounter({self.as_dict()})"
