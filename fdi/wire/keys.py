"""Key expressions: every key of a run lives under ``fdi/<run_id>/``; builders and the
validating parsers (docs/wire.md)."""

from __future__ import annotations

import operator
import re

import numpy as np

from fdi.core.packets import ROBOT_ID_LIMIT
from fdi.wire.errors import CTL_NAMES, ROBOT_KINDS, ROLES, WireError

_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID_RE = re.compile(r"0|[1-9][0-9]{0,8}")



def check_run_id(run_id: str) -> str:
    """``run_id`` itself if it is 1-64 chars of [A-Za-z0-9_-], else WireError("key")."""
    if not isinstance(run_id, str) or not _RUN_RE.fullmatch(run_id):
        raise WireError("key", f"bad run id {run_id!r}")
    return run_id


def _id_str(i: int) -> str:
    if isinstance(i, bool | np.bool_):
        raise WireError("key", f"bad id {i!r}")
    try:
        i = operator.index(i)
    except TypeError:
        raise WireError("key", f"bad id {i!r}") from None
    if not 0 <= i < ROBOT_ID_LIMIT:
        raise WireError("key", f"id {i} out of range")
    return str(i)


def _base(run_id: str) -> str:
    return f"fdi/{check_run_id(run_id)}"


def key_run_all(run_id: str) -> str:
    """``fdi/<run>/**``: everything of one run."""
    return f"{_base(run_id)}/**"


def key_truth(run_id: str) -> str:
    return f"{_base(run_id)}/truth"


def key_sense(run_id: str, i: int) -> str:
    return f"{_base(run_id)}/sense/{_id_str(i)}"


def key_sense_all(run_id: str) -> str:
    return f"{_base(run_id)}/sense/*"


def key_tx(run_id: str, i: int) -> str:
    return f"{_base(run_id)}/tx/{_id_str(i)}"


def key_tx_all(run_id: str) -> str:
    return f"{_base(run_id)}/tx/*"


def key_rx(run_id: str, i: int) -> str:
    return f"{_base(run_id)}/rx/{_id_str(i)}"


def key_rx_all(run_id: str) -> str:
    return f"{_base(run_id)}/rx/*"


def key_cmd(run_id: str, i: int) -> str:
    return f"{_base(run_id)}/cmd/{_id_str(i)}"


def key_cmd_all(run_id: str) -> str:
    return f"{_base(run_id)}/cmd/*"


def key_diag(run_id: str, i: int) -> str:
    return f"{_base(run_id)}/diag/{_id_str(i)}"


def key_diag_all(run_id: str) -> str:
    return f"{_base(run_id)}/diag/*"


def key_netem_stats(run_id: str) -> str:
    return f"{_base(run_id)}/netem/stats"


def key_ctl(run_id: str, name: str) -> str:
    if name not in CTL_NAMES:
        raise WireError("key", f"unknown ctl name {name!r}")
    return f"{_base(run_id)}/ctl/{name}"


def key_ctl_all(run_id: str) -> str:
    return f"{_base(run_id)}/ctl/*"


def key_alive(run_id: str, role: str, i: int = 0) -> str:
    """Liveliness token key ``fdi/<run>/alive/<role>/<id>`` (id 0 for singletons)."""
    if role not in ROLES:
        raise WireError("key", f"unknown role {role!r}")
    return f"{_base(run_id)}/alive/{role}/{_id_str(i)}"


def key_alive_all(run_id: str, role: str | None = None) -> str:
    """``fdi/<run>/alive/**``, or ``fdi/<run>/alive/<role>/*`` for one role."""
    if role is None:
        return f"{_base(run_id)}/alive/**"
    if role not in ROLES:
        raise WireError("key", f"unknown role {role!r}")
    return f"{_base(run_id)}/alive/{role}/*"


def _split(run_id: str, key: object) -> list[str]:
    s = str(key)  # accepts zenoh.KeyExpr too
    parts = s.split("/")
    if len(parts) < 3 or parts[0] != "fdi" or parts[1] != check_run_id(run_id):
        raise WireError("key", f"not a key of run {run_id}: {s[:100]!r}")
    return parts[2:]


def _parse_id(tok: str, n_robots: int | None) -> int:
    if not _ID_RE.fullmatch(tok):
        raise WireError("key", f"bad id {tok[:20]!r}")
    i = int(tok)
    hi = ROBOT_ID_LIMIT if n_robots is None else n_robots
    if i >= hi:
        raise WireError("id_range", f"id {i} not in [0, {hi})")
    return i


def parse_key(run_id: str, key: object, *, n_robots: int | None = None) -> tuple[str, int | None]:
    """``(kind, id)`` of a key of this run; id is the robot id for sense/tx/rx/cmd/diag,
    the token id for ``"alive"`` and None for truth, netem_stats and ctl.

    Raises WireError("key") for anything else (or "id_range" for a robot id >= n_robots).
    Use :func:`parse_alive_key` / :func:`parse_ctl_key` for the role / ctl name.
    """
    rest = _split(run_id, key)
    head = rest[0]
    if len(rest) == 1 and head == "truth":
        return "truth", None
    if len(rest) == 2 and head in ROBOT_KINDS:
        return head, _parse_id(rest[1], n_robots)
    if rest == ["netem", "stats"]:
        return "netem_stats", None
    if len(rest) == 2 and head == "ctl" and rest[1] in CTL_NAMES:
        return "ctl", None
    if len(rest) == 3 and head == "alive" and rest[1] in ROLES:
        return "alive", _parse_id(rest[2], n_robots if rest[1] == "agent" else None)
    raise WireError("key", f"unknown key {str(key)[:100]!r}")


def parse_alive_key(run_id: str, key: object, *, n_robots: int | None = None) -> tuple[str, int]:
    """``(role, id)`` of a liveliness token key ``fdi/<run>/alive/<role>/<id>``."""
    rest = _split(run_id, key)
    if len(rest) != 3 or rest[0] != "alive" or rest[1] not in ROLES:
        raise WireError("key", f"not an alive key {str(key)[:100]!r}")
    return rest[1], _parse_id(rest[2], n_robots if rest[1] == "agent" else None)


def parse_ctl_key(run_id: str, key: object) -> str:
    """The name of a control key ``fdi/<run>/ctl/<name>``."""
    rest = _split(run_id, key)
    if len(rest) != 2 or rest[0] != "ctl" or rest[1] not in CTL_NAMES:
        raise WireError("key", f"not a ctl key {str(key)[:100]!r}")
    return rest[1]
