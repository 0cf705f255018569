"""Message schemas, the validating msgpack decoder and the encoders (docs/wire.md).

Every payload is a msgpack map carrying ``"v": 1`` (the schema version) and ``"type"``
(the message kind). Float arrays travel as (nested) lists of float64, so any msgpack
client can read them and a float64 survives the round trip bit-exactly. Decoding is
hostile-input safe: every rejection raises :class:`WireError`; nothing else escapes
:func:`decode`."""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from fdi.core.links import MODE_PACKET, MODE_SENSOR
from fdi.core.packets import ROBOT_ID_LIMIT
from fdi.wire.errors import (
    CTL_NAMES,
    J_INVALID,
    MAX_HOPS,
    MAX_INFO,
    MAX_INT,
    MAX_PAYLOAD,
    MAX_STR,
    ROLES,
    SCHEMA_VERSION,
    RejectCounter,
    WireError,
)
from fdi.wire.keys import parse_ctl_key, parse_key

# ----------------------------------------------------------------------- messages
# Decoded arrays: floats float64, ids np.intp, counters int64, flags bool.


@dataclass(frozen=True, eq=False)
class TruthMsg:
    tick: int
    t: float
    p: np.ndarray  # (n, 2) m
    v: np.ndarray  # (n, 2) m/s (wire key "vel")
    u: np.ndarray  # (n, 2) m/s^2, inputs applied (after actuator faults)
    leader_p: np.ndarray  # (2,)
    leader_v: np.ndarray  # (2,)
    # optional: the commands the world received for the inputs in ``u`` (the emulator's
    # world sends u and u_cmd of the step k-1 -> k with the state of tick k)
    u_cmd: np.ndarray | None = None  # (n, 2)


@dataclass(frozen=True, eq=False)
class SenseMsg:
    robot: int
    tick: int
    t: float
    own_p: np.ndarray  # (2,)
    own_v: np.ndarray  # (2,)
    target: np.ndarray  # (m,) ids, strictly increasing, != robot
    range_m: np.ndarray  # (m,) >= 0
    bearing_rad: np.ndarray  # (m,) world-frame angle of p_target - p_robot
    leader_p: np.ndarray  # (2,)
    leader_v: np.ndarray  # (2,)
    # optional (lock-step clock): the tick of the rx batch the agent should wait for
    # before acting on this tick; absent = act without waiting for the relay
    rx_tick: int | None = None
    # optional: tick of the command the robot's actuator applied in the step k-1 -> k,
    # in [-1, k-1] (k-1 on time, older for a held command, -1 none yet); absent = k-1
    applied: int | None = None


@dataclass(frozen=True, eq=False)
class TxMsg:
    src: int
    seq: int
    tick: int
    p: np.ndarray  # (2,)
    v: np.ndarray  # (2,) (wire key "vel")
    nbr: np.ndarray  # (m,) ids, strictly increasing, != src
    nbr_p: np.ndarray  # (m, 2)
    nbr_v: np.ndarray  # (m, 2)
    flagged: np.ndarray  # (m,) bool
    # optional: tick of the command the sender's actuator applied in the step k-1 -> k,
    # in [-1, k-1]; absent = k-1 (on time)
    applied: int | None = None
    # optional: (m,) int, 0 where the sender flagged the row by its own alarm (or not at
    # all), h in [1, MAX_HOPS] where it avoids it on reports h robots from the nearest own
    # alarm; absent = 0 everywhere
    hops: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class RxMsg:
    dst: int
    tick: int
    packets: tuple[TxMsg, ...]


@dataclass(frozen=True, eq=False)
class CmdMsg:
    robot: int
    tick: int
    u: np.ndarray  # (2,) m/s^2


@dataclass(frozen=True, eq=False)
class DiagMsg:
    robot: int
    tick: int
    alarms: np.ndarray  # (k,) ids flagged faulty
    nbr: np.ndarray  # (m,) ids of the links
    mode: np.ndarray  # (m,) 0 packet, 1 sensor
    plr: np.ndarray  # (m,) in [0, 1], or J_INVALID (no estimate yet)
    j_packet: np.ndarray  # (m,) >= 0, or J_INVALID
    j_sensor: np.ndarray  # (m,) >= 0, or J_INVALID
    rejected: dict[str, Any] | None = None  # optional: the agent's reject counts by reason


@dataclass(frozen=True, eq=False)
class NetemStatsMsg:
    tick: int
    src: np.ndarray  # (L,) ids
    dst: np.ndarray  # (L,) ids
    delivered: np.ndarray  # (L,) int64 >= 0
    dropped: np.ndarray  # (L,) int64 >= 0
    rejected: dict[str, Any] | None = None  # optional: the relay's reject counts by reason


@dataclass(frozen=True, eq=False)
class CtlMsg:
    name: str
    tick: int
    info: dict[str, Any] = field(default_factory=dict)  # str -> None|bool|int|float|str


Message = TruthMsg | SenseMsg | TxMsg | RxMsg | CmdMsg | DiagMsg | NetemStatsMsg | CtlMsg

# Field specs: (name, spec, dim). Fields sharing a dim must have the same length.
_SCHEMAS: dict[str, tuple[type, tuple[tuple[str, str, str | None], ...]]] = {
    "truth": (TruthMsg, (
        ("tick", "count", None), ("t", "float", None),
        ("p", "mat2", "n"), ("v", "mat2", "n"), ("u", "mat2", "n"),
        ("leader_p", "vec2", None), ("leader_v", "vec2", None), ("u_cmd", "mat2", "n"),
    )),
    "sense": (SenseMsg, (
        ("robot", "id", None), ("tick", "count", None), ("t", "float", None),
        ("own_p", "vec2", None), ("own_v", "vec2", None),
        ("target", "ids", "m"), ("range_m", "floats", "m"), ("bearing_rad", "floats", "m"),
        ("leader_p", "vec2", None), ("leader_v", "vec2", None), ("rx_tick", "count", None),
        ("applied", "tick_ref", None),
    )),
    "tx": (TxMsg, (
        ("src", "id", None), ("seq", "count", None), ("tick", "count", None),
        ("p", "vec2", None), ("v", "vec2", None),
        ("nbr", "ids", "m"), ("nbr_p", "mat2", "m"), ("nbr_v", "mat2", "m"),
        ("flagged", "bools", "m"), ("applied", "tick_ref", None), ("hops", "counts", "m"),
    )),
    "rx": (RxMsg, (("dst", "id", None), ("tick", "count", None), ("packets", "packets", None))),
    "cmd": (CmdMsg, (("robot", "id", None), ("tick", "count", None), ("u", "vec2", None))),
    "diag": (DiagMsg, (
        ("robot", "id", None), ("tick", "count", None), ("alarms", "ids", "k"),
        ("nbr", "ids", "m"), ("mode", "counts", "m"), ("plr", "floats", "m"),
        ("j_packet", "floats", "m"), ("j_sensor", "floats", "m"), ("rejected", "info", None),
    )),
    "netem_stats": (NetemStatsMsg, (
        ("tick", "count", None), ("src", "ids", "L"), ("dst", "ids", "L"),
        ("delivered", "counts", "L"), ("dropped", "counts", "L"), ("rejected", "info", None),
    )),
    "ctl": (CtlMsg, (("name", "str", None), ("tick", "count", None), ("info", "info", None))),
}
_OPTIONAL = {("ctl", "info"), ("truth", "u_cmd"), ("sense", "rx_tick"), ("diag", "rejected"),
             ("netem_stats", "rejected"), ("sense", "applied"), ("tx", "applied"),
             ("tx", "hops")}
# Attribute -> wire key where they differ: "v" on the wire is the schema version, so the
# velocity attribute ``v`` (TruthMsg.v, TxMsg.v) travels as "vel".
_WIRE_NAME = {"v": "vel"}


# ------------------------------------------------------------- decode (validate)


def _int(x: Any, name: str) -> int:
    if type(x) is not int:  # rejects bool, float, ...
        raise WireError("type", f"{name} must be int")
    return x


def _float(x: Any, name: str) -> float:
    if type(x) is float:
        pass
    elif type(x) is int:
        x = float(x)
    else:
        raise WireError("type", f"{name} must be float")
    if not math.isfinite(x):
        raise WireError("nonfinite", name)
    return x


def _list(x: Any, name: str) -> list[Any]:
    if type(x) is not list:
        raise WireError("type", f"{name} must be an array")
    return x


def _check_num(xs: list[Any], name: str) -> bool:
    """Raise on an element that is not a float or an int; return whether every float
    is finite (the type check of every element comes first)."""
    finite = True
    isfinite = math.isfinite
    for x in xs:
        tx = type(x)
        if tx is float:
            if finite and not isfinite(x):
                finite = False
        elif tx is not int:
            raise WireError("shape" if tx is list else "type", f"{name}: bad element")
    return finite


def _floats(x: Any, name: str) -> np.ndarray:
    xs = _list(x, name)
    if not _check_num(xs, name):
        raise WireError("nonfinite", name)
    return np.array(xs, dtype=np.float64) if xs else np.zeros(0)


def _vec2(x: Any, name: str) -> np.ndarray:
    a = _floats(x, name)
    if a.shape != (2,):
        raise WireError("shape", f"{name} must have 2 elements")
    return a


def _mat2(x: Any, name: str) -> np.ndarray:
    rows = _list(x, name)
    finite = True
    for r in rows:
        if type(r) is not list or len(r) != 2:
            raise WireError("shape", f"{name} rows must be [x, y]")
        finite &= _check_num(r, name)
    if not finite:
        raise WireError("nonfinite", name)
    return np.array(rows, dtype=np.float64) if rows else np.zeros((0, 2))


def _int_list(x: Any, name: str) -> list[int]:
    xs = _list(x, name)
    for v in xs:
        if type(v) is not int:
            raise WireError("shape" if type(v) is list else "type", f"{name}: ints only")
    return xs


def _ids(x: Any, name: str, n_robots: int | None) -> np.ndarray:
    xs = _int_list(x, name)
    hi = ROBOT_ID_LIMIT if n_robots is None else n_robots
    if xs and (min(xs) < 0 or max(xs) >= hi):
        raise WireError("id_range", f"{name} not in [0, {hi})")
    return np.array(xs, dtype=np.intp)


def _counts(x: Any, name: str) -> np.ndarray:
    xs = _int_list(x, name)
    if xs and (min(xs) < 0 or max(xs) > MAX_INT):
        raise WireError("value", f"{name} must be in [0, 2^63)")
    return np.array(xs, dtype=np.int64)


def _bools(x: Any, name: str) -> np.ndarray:
    xs = _list(x, name)
    for v in xs:
        if type(v) is not bool:
            raise WireError("type", f"{name}: bools only")
    return np.array(xs, dtype=bool)


def _str(x: Any, name: str) -> str:
    if type(x) is not str:
        raise WireError("type", f"{name} must be str")
    if len(x) > MAX_STR:
        raise WireError("value", f"{name} too long")
    return x


def _info(x: Any, name: str) -> dict[str, Any]:
    if type(x) is not dict:
        raise WireError("type", f"{name} must be a map")
    if len(x) > MAX_INFO:
        raise WireError("value", f"{name} has more than {MAX_INFO} entries")
    out: dict[str, Any] = {}
    for k, v in x.items():
        if type(k) is not str or len(k) > MAX_STR:
            raise WireError("type", f"{name} keys must be short str")
        if v is None or type(v) in (bool, int):
            if type(v) is int and not -MAX_INT - 1 <= v <= MAX_INT:
                raise WireError("value", f"{name}[{k}] out of int64")
            out[k] = v
        elif type(v) is float:
            out[k] = _float(v, f"{name}[{k}]")
        elif type(v) is str:
            out[k] = _str(v, f"{name}[{k}]")
        else:
            raise WireError("type", f"{name}[{k}] must be a scalar")
    return out


def _strictly_increasing(a: np.ndarray, name: str) -> None:
    if a.size > 1 and not (np.diff(a) > 0).all():
        raise WireError("order", f"{name} must be strictly increasing")


def _from_map(kind: str, obj: Any, n_robots: int | None) -> Message:
    if type(obj) is not dict:
        raise WireError("not_map", type(obj).__name__)
    ver = obj.get("v")
    if type(ver) is not int or ver != SCHEMA_VERSION:
        raise WireError("version", f"expected v={SCHEMA_VERSION}")
    if obj.get("type") != kind:
        raise WireError("kind", f"expected type={kind!r}")
    cls, schema = _SCHEMAS[kind]
    vals: dict[str, Any] = {}
    dims: dict[str, int] = {}
    for name, spec, dim in schema:
        wname = _WIRE_NAME.get(name, name)
        if wname not in obj:
            if (kind, name) in _OPTIONAL:
                continue
            raise WireError("field", f"missing {wname}")
        x = obj[wname]
        val: Any
        if spec == "count":
            val = _int(x, name)
            if not 0 <= val <= MAX_INT:
                raise WireError("value", f"{name} must be in [0, 2^63)")
        elif spec == "tick_ref":
            val = _int(x, name)
            if not -1 <= val <= MAX_INT:
                raise WireError("value", f"{name} must be in [-1, 2^63)")
        elif spec == "id":
            val = _int(x, name)
            hi = ROBOT_ID_LIMIT if n_robots is None else n_robots
            if not 0 <= val < hi:
                raise WireError("id_range", f"{name}={val} not in [0, {hi})")
        elif spec == "float":
            val = _float(x, name)
        elif spec == "vec2":
            val = _vec2(x, name)
        elif spec == "mat2":
            val = _mat2(x, name)
        elif spec == "floats":
            val = _floats(x, name)
        elif spec == "ids":
            val = _ids(x, name, n_robots)
        elif spec == "counts":
            val = _counts(x, name)
        elif spec == "bools":
            val = _bools(x, name)
        elif spec == "str":
            val = _str(x, name)
        elif spec == "info":
            val = _info(x, name)
        elif spec == "packets":
            val = tuple(_from_map("tx", p, n_robots) for p in _list(x, name))
        else:  # pragma: no cover
            raise AssertionError(spec)
        if dim is not None:
            size = len(val)
            if dims.setdefault(dim, size) != size:
                raise WireError("shape", f"{name} has {size} rows, expected {dims[dim]}")
        vals[name] = val
    if kind == "truth" and n_robots is not None and dims["n"] != n_robots:
        raise WireError("shape", f"truth has {dims['n']} robots, expected {n_robots}")
    msg = cls(**vals)
    _post_check(msg)
    return msg


def _post_check(msg: Message) -> None:
    if isinstance(msg, SenseMsg):
        if (msg.range_m < 0).any():
            raise WireError("value", "range_m must be >= 0")
        _strictly_increasing(msg.target, "target")
        if (msg.target == msg.robot).any():
            raise WireError("value", "a robot does not sense itself")
        if msg.applied is not None and msg.applied >= msg.tick:
            raise WireError("value", "applied must be before tick")
    elif isinstance(msg, TxMsg):
        _strictly_increasing(msg.nbr, "nbr")
        if msg.applied is not None and msg.applied >= msg.tick:
            raise WireError("value", "applied must be before tick")
        if (msg.nbr == msg.src).any():
            raise WireError("value", "a robot is not its own neighbour")
        if msg.hops is not None:
            if (msg.hops > MAX_HOPS).any():
                raise WireError("value", f"hops must be at most {MAX_HOPS}")
            if ((msg.hops > 0) & ~msg.flagged).any():
                raise WireError("value", "a row with hops must be flagged")
    elif isinstance(msg, DiagMsg):
        if not ((msg.mode == MODE_PACKET) | (msg.mode == MODE_SENSOR)).all():
            raise WireError("value", "mode must be 0 or 1")
        if (((msg.plr < 0) & (msg.plr != J_INVALID)) | (msg.plr > 1)).any():
            raise WireError("value", f"plr must be in [0, 1] or {J_INVALID}")
        for name in ("j_packet", "j_sensor"):
            j = getattr(msg, name)
            if ((j < 0) & (j != J_INVALID)).any():
                raise WireError("value", f"{name} must be >= 0 or {J_INVALID}")
    elif isinstance(msg, CtlMsg) and msg.name not in CTL_NAMES:
        raise WireError("value", f"unknown ctl name {msg.name!r}")


def _as_bytes(payload: Any) -> bytes:
    if hasattr(payload, "to_bytes") and not isinstance(payload, int):
        payload = payload.to_bytes()  # zenoh.ZBytes
    if isinstance(payload, bytes | bytearray | memoryview):
        return bytes(payload)
    raise WireError("type", f"payload must be bytes, got {type(payload).__name__}")


def _check_n(n_robots: int | None) -> None:
    if n_robots is not None and (type(n_robots) is not int or n_robots <= 0):
        raise ValueError(f"n_robots must be a positive int or None, got {n_robots!r}")


def decode(kind: str, payload: bytes, *, n_robots: int | None = None) -> Message:
    """Decode and validate one payload of ``kind`` (one of KINDS). Ids must lie in
    ``[0, n_robots)`` when n_robots is given. Raises WireError and nothing else (a bad
    ``n_robots`` argument raises ValueError: that is a programming error)."""
    _check_n(n_robots)
    if kind not in _SCHEMAS:
        raise WireError("kind", f"unknown kind {kind!r}")
    raw = _as_bytes(payload)
    if len(raw) > MAX_PAYLOAD:
        raise WireError("too_large", f"{len(raw)} bytes")
    try:
        obj = msgpack.unpackb(
            raw, raw=False, strict_map_key=True, use_list=True,
            max_str_len=MAX_PAYLOAD, max_bin_len=MAX_PAYLOAD, max_array_len=MAX_PAYLOAD,
            max_map_len=MAX_PAYLOAD // 2, max_ext_len=MAX_PAYLOAD,
        )
    except Exception as e:  # FormatError, StackError, ExtraData, ValueError, Unicode...
        raise WireError("msgpack", type(e).__name__) from None
    try:
        return _from_map(kind, obj, n_robots)
    except WireError:
        raise
    except RecursionError:  # pragma: no cover - nesting is bounded by msgpack's stack
        raise WireError("shape", "too deep") from None


def try_decode(
    kind: str, payload: bytes, counter: RejectCounter, *, n_robots: int | None = None
) -> Message | None:
    """:func:`decode`, counting a rejection in ``counter`` and returning None."""
    try:
        return decode(kind, payload, n_robots=n_robots)
    except WireError as e:
        counter.add(e)
        return None


def decode_sample(
    run_id: str, key: object, payload: bytes, *, n_robots: int | None = None
) -> tuple[str, int | None, Message]:
    """Parse ``key``, decode ``payload`` as its kind and check they agree (the robot id
    in the key is the message's robot/src/dst, a ctl key's name is the message's name)."""
    kind, i = parse_key(run_id, key, n_robots=n_robots)
    if kind == "alive":
        raise WireError("key", "liveliness keys carry no payload")
    msg = decode(kind, payload, n_robots=n_robots)
    if i is not None:
        body_id = {"sense": "robot", "cmd": "robot", "diag": "robot", "tx": "src",
                   "rx": "dst"}[kind]
        if getattr(msg, body_id) != i:
            raise WireError("key", f"key id {i} != message {body_id}")
    if isinstance(msg, CtlMsg) and parse_ctl_key(run_id, key) != msg.name:
        raise WireError("key", "ctl key name != message name")
    return kind, i, msg


def decode_truth(payload: bytes, *, n_robots: int | None = None) -> TruthMsg:
    return decode("truth", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_sense(payload: bytes, *, n_robots: int | None = None) -> SenseMsg:
    return decode("sense", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_tx(payload: bytes, *, n_robots: int | None = None) -> TxMsg:
    return decode("tx", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_rx(payload: bytes, *, n_robots: int | None = None) -> RxMsg:
    return decode("rx", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_cmd(payload: bytes, *, n_robots: int | None = None) -> CmdMsg:
    return decode("cmd", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_diag(payload: bytes, *, n_robots: int | None = None) -> DiagMsg:
    return decode("diag", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_netem_stats(payload: bytes, *, n_robots: int | None = None) -> NetemStatsMsg:
    return decode("netem_stats", payload, n_robots=n_robots)  # type: ignore[return-value]


def decode_ctl(payload: bytes, *, n_robots: int | None = None) -> CtlMsg:
    return decode("ctl", payload, n_robots=n_robots)  # type: ignore[return-value]


# ------------------------------------------------------------------------ encode

_KIND_OF = {cls: kind for kind, (cls, _) in _SCHEMAS.items()}


def _wire_value(spec: str, x: Any, name: str) -> Any:
    try:
        if spec in ("count", "id", "tick_ref"):
            if isinstance(x, bool | np.bool_):
                raise WireError("type", f"{name} must be int")
            return operator.index(x)
        if spec == "float":
            if isinstance(x, bool | np.bool_):
                raise WireError("type", f"{name} must be float")
            f = float(x)
            if not math.isfinite(f):
                raise WireError("nonfinite", name)
            return f
        if spec in ("vec2", "mat2", "floats"):
            a = np.asarray(x)
            if a.size and a.dtype.kind not in "iuf":
                raise WireError("type", f"{name} must be numeric")
            a = a.astype(np.float64)
            if not np.isfinite(a).all():
                raise WireError("nonfinite", name)
            return a.tolist()
        if spec in ("ids", "counts", "bools"):
            a = np.asarray(x)
            if a.size == 0:
                return []
            want = "b" if spec == "bools" else "iu"
            if a.dtype.kind not in want:
                raise WireError("type", f"{name} must be {'bool' if spec == 'bools' else 'int'}")
            return a.tolist()
        if spec == "str":
            return x
        if spec == "info":
            return dict(x) if isinstance(x, Mapping) else x
        if spec == "packets":
            return [_to_map(p) for p in x]
    except (TypeError, ValueError, OverflowError) as e:
        if isinstance(e, WireError):
            raise
        raise WireError("type", f"{name}: {e}") from None
    raise AssertionError(spec)  # pragma: no cover


def _to_map(msg: Message) -> dict[str, Any]:
    kind = _KIND_OF.get(type(msg))
    if kind is None:
        raise WireError("kind", f"not a message: {type(msg).__name__}")
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": kind}
    for name, spec, _ in _SCHEMAS[kind][1]:
        val = getattr(msg, name)
        if val is None and (kind, name) in _OPTIONAL:
            continue  # an absent optional field is simply not written
        out[_WIRE_NAME.get(name, name)] = _wire_value(spec, val, name)
    return out


def encode(msg: Message, *, check: bool = True) -> bytes:
    """The payload of ``msg`` (raises WireError).

    ``check``: the map is validated exactly as :func:`decode` would, so an encoder never
    emits what a decoder rejects. ``check=False`` is for messages the bridges build from
    the core's own types, whose structure (id ranges, order, shapes) the core keeps:
    every number is still checked to be finite and every field's type, and every
    receiver validates what it decodes.
    """
    m = _to_map(msg)
    if check:
        _from_map(m["type"], m, None)
    out: bytes = msgpack.packb(m, use_bin_type=True)
    if len(out) > MAX_PAYLOAD:
        raise WireError("too_large", f"{len(out)} bytes")
    return out


def encode_truth(tick: int, t: float, p: Any, v: Any, u: Any, leader_p: Any,
                 leader_v: Any, u_cmd: Any = None, *, check: bool = True) -> bytes:
    return encode(TruthMsg(tick, t, p, v, u, leader_p, leader_v, u_cmd), check=check)


def encode_sense(robot: int, tick: int, t: float, own_p: Any, own_v: Any, target: Any,
                 range_m: Any, bearing_rad: Any, leader_p: Any, leader_v: Any,
                 rx_tick: int | None = None, applied: int | None = None, *,
                 check: bool = True) -> bytes:
    return encode(SenseMsg(robot, tick, t, own_p, own_v, target, range_m, bearing_rad,
                           leader_p, leader_v, rx_tick, applied), check=check)


def encode_tx(src: int, seq: int, tick: int, p: Any, v: Any, nbr: Any, nbr_p: Any,
              nbr_v: Any, flagged: Any, applied: int | None = None,
              hops: Any = None, *, check: bool = True) -> bytes:
    return encode(TxMsg(src, seq, tick, p, v, nbr, nbr_p, nbr_v, flagged, applied, hops),
                  check=check)


def encode_rx(dst: int, tick: int, packets: Sequence[TxMsg]) -> bytes:
    return encode(RxMsg(dst, tick, tuple(packets)))


def encode_rx_raw(dst: int, tick: int, tx_payloads: Sequence[bytes]) -> bytes:
    """The ``rx`` payload made of ``tx`` payloads exactly as they were received (each one
    must have passed :func:`decode`): the relay forwards packets without re-encoding
    them, which is bit-for-bit what :func:`encode_rx` would write for the decoded
    packets, at a fraction of the cost."""
    for name, x in (("dst", dst), ("tick", tick)):
        if type(x) is not int or not 0 <= x <= MAX_INT:
            raise WireError("value", f"{name} must be an int in [0, 2^63)")
    pk = msgpack.Packer(use_bin_type=True)
    head = (pk.pack_map_header(5) + pk.pack("v") + pk.pack(SCHEMA_VERSION) + pk.pack("type")
            + pk.pack("rx") + pk.pack("dst") + pk.pack(dst) + pk.pack("tick") + pk.pack(tick)
            + pk.pack("packets") + pk.pack_array_header(len(tx_payloads)))
    out = head + b"".join(tx_payloads)
    if len(out) > MAX_PAYLOAD:
        raise WireError("too_large", f"{len(out)} bytes")
    return out


def encode_cmd(robot: int, tick: int, u: Any, *, check: bool = True) -> bytes:
    return encode(CmdMsg(robot, tick, u), check=check)


def encode_diag(robot: int, tick: int, alarms: Any, nbr: Any, mode: Any, plr: Any,
                j_packet: Any, j_sensor: Any, rejected: Mapping[str, Any] | None = None,
                *, check: bool = True) -> bytes:
    """NaN J and PLR values (not evaluated / no estimate yet) are sent as J_INVALID;
    +-inf is rejected."""
    try:
        jp, js, pl = (np.asarray(j, dtype=np.float64) for j in (j_packet, j_sensor, plr))
    except (TypeError, ValueError) as e:
        raise WireError("type", f"J values: {e}") from None
    jp = np.where(np.isnan(jp), J_INVALID, jp)
    js = np.where(np.isnan(js), J_INVALID, js)
    pl = np.where(np.isnan(pl), J_INVALID, pl)
    return encode(DiagMsg(robot, tick, alarms, nbr, mode, pl, jp, js,
                          None if rejected is None else dict(rejected)), check=check)


def encode_netem_stats(tick: int, src: Any, dst: Any, delivered: Any, dropped: Any,
                       rejected: Mapping[str, Any] | None = None) -> bytes:
    return encode(NetemStatsMsg(tick, src, dst, delivered, dropped,
                                None if rejected is None else dict(rejected)))


def encode_ctl(name: str, tick: int, info: Mapping[str, Any] | None = None) -> bytes:
    return encode(CtlMsg(name, tick, dict(info or {})))


def encode_resync(tick: int, role: str, i: int = 0) -> bytes:
    """``ctl/resync``: node ``role``/``i`` is back on the bus (or waits without news
    after an outage) and still needs the messages of ticks >= ``tick``."""
    if role not in ROLES:
        raise WireError("value", f"unknown role {role!r}")
    return encode_ctl("resync", tick, {"role": role, "id": i})


def resync_sender(msg: CtlMsg) -> tuple[str, int] | None:
    """``(role, id)`` of a ``resync`` message's sender, None if it names none."""
    role, i = msg.info.get("role"), msg.info.get("id")
    if role in ROLES and isinstance(i, int) and not isinstance(i, bool):
        return role, i
    return None
