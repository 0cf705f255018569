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
from itertools import chain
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

try:
    from fdi.wire import _fast
except ImportError:  # built without a C compiler: the Python decoder does it all
    _fast = None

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
class TxBatch:
    """``tx`` messages in columns, as an ``rx`` batch is decoded (docs/design.md §9.8):
    packet e is entry e of the per-packet columns, and its table rows are rows
    ``rows[e]:rows[e + 1]`` of the per-row columns. ``has_applied`` and ``has_hops``
    mark the packets that carried those optional fields; where absent, ``applied`` is
    tick - 1 and ``hops`` is 0."""

    src: np.ndarray  # (P,) int64 ids
    seq: np.ndarray  # (P,) int64
    tick: np.ndarray  # (P,) int64
    p: np.ndarray  # (P, 2)
    v: np.ndarray  # (P, 2)
    applied: np.ndarray  # (P,) int64
    has_applied: np.ndarray  # (P,) bool
    rows: np.ndarray  # (P + 1,) intp offsets into the per-row columns
    nbr: np.ndarray  # (M,) intp ids
    nbr_p: np.ndarray  # (M, 2)
    nbr_v: np.ndarray  # (M, 2)
    flagged: np.ndarray  # (M,) bool
    hops: np.ndarray  # (M,) int64
    has_hops: np.ndarray  # (P,) bool

    def __len__(self) -> int:
        return int(self.src.size)

    def message(self, e: int) -> TxMsg:
        """Packet e as a TxMsg (its arrays are views of the columns)."""
        a, b = int(self.rows[e]), int(self.rows[e + 1])
        return TxMsg(int(self.src[e]), int(self.seq[e]), int(self.tick[e]), self.p[e],
                     self.v[e], self.nbr[a:b], self.nbr_p[a:b], self.nbr_v[a:b],
                     self.flagged[a:b], int(self.applied[e]) if self.has_applied[e] else None,
                     self.hops[a:b] if self.has_hops[e] else None)

    def messages(self) -> tuple[TxMsg, ...]:
        return tuple(self.message(e) for e in range(len(self)))

    @staticmethod
    def of(msgs: Sequence[TxMsg]) -> TxBatch:
        """The batch of ``msgs``, in that order (not validated: :func:`encode` and
        :func:`decode` do)."""
        sizes = [len(m.nbr) for m in msgs]
        rows = np.zeros(len(msgs) + 1, dtype=np.intp)
        np.cumsum(sizes, out=rows[1:])

        def rows_of(name: str, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
            parts = [np.asarray(getattr(m, name), dtype=dtype).reshape(-1, *shape)
                     for m in msgs]
            return np.concatenate(parts) if parts else np.zeros((0, *shape), dtype=dtype)

        return TxBatch(
            src=np.array([m.src for m in msgs], dtype=np.int64),
            seq=np.array([m.seq for m in msgs], dtype=np.int64),
            tick=np.array([m.tick for m in msgs], dtype=np.int64),
            p=np.array([np.asarray(m.p, dtype=np.float64) for m in msgs]).reshape(-1, 2),
            v=np.array([np.asarray(m.v, dtype=np.float64) for m in msgs]).reshape(-1, 2),
            applied=np.array([m.tick - 1 if m.applied is None else m.applied for m in msgs],
                             dtype=np.int64),
            has_applied=np.array([m.applied is not None for m in msgs], dtype=bool),
            rows=rows,
            nbr=rows_of("nbr", np.intp, ()),
            nbr_p=rows_of("nbr_p", np.float64, (2,)),
            nbr_v=rows_of("nbr_v", np.float64, (2,)),
            flagged=rows_of("flagged", bool, ()),
            hops=np.concatenate([np.zeros(n, dtype=np.int64) if m.hops is None
                                 else np.asarray(m.hops, dtype=np.int64)
                                 for m, n in zip(msgs, sizes, strict=True)]
                                or [np.zeros(0, dtype=np.int64)]),
            has_hops=np.array([m.hops is not None for m in msgs], dtype=bool),
        )


@dataclass(frozen=True, eq=False)
class RxMsg:
    dst: int
    tick: int
    packets: TxBatch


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

# Field specs: (name, spec, dim). Fields sharing a dim must have the same length. The
# encoder writes every kind from these; the decoder reads every kind from them except
# ``tx``, whose maps ``_tx_batch`` checks field for field as listed, a batch at a time.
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
    if not rows:
        return np.zeros((0, 2))
    if set(map(type, rows)) != _JUST_LIST or set(map(len, rows)) != _JUST_TWO:
        raise WireError("shape", f"{name} rows must be [x, y]")
    flat = list(chain.from_iterable(rows))
    if not _check_num(flat, name):
        raise WireError("nonfinite", name)
    return np.array(flat, dtype=np.float64).reshape(-1, 2)


_JUST_LIST, _JUST_TWO = {list}, {2}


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
    if a.size > 1 and np.count_nonzero(a[1:] <= a[:-1]):
        raise WireError("order", f"{name} must be strictly increasing")


def _count(x: Any, name: str) -> int:
    val = _int(x, name)
    if not 0 <= val <= MAX_INT:
        raise WireError("value", f"{name} must be in [0, 2^63)")
    return val


def _header(obj: Any, kind: str) -> None:
    if type(obj) is not dict:
        raise WireError("not_map", type(obj).__name__)
    ver = obj.get("v")
    if type(ver) is not int or ver != SCHEMA_VERSION:
        raise WireError("version", f"expected v={SCHEMA_VERSION}")
    if obj.get("type") != kind:
        raise WireError("kind", f"expected type={kind!r}")


def _id(x: Any, name: str, n_robots: int | None) -> int:
    val = _int(x, name)
    hi = ROBOT_ID_LIMIT if n_robots is None else n_robots
    if not 0 <= val < hi:
        raise WireError("id_range", f"{name}={val} not in [0, {hi})")
    return val


def _rows(x: Any, name: str, m: int) -> list[Any]:
    _list(x, name)
    if len(x) != m:
        raise WireError("shape", f"{name} has {len(x)} rows, expected {m}")
    return x


_TX_REQUIRED = ("src", "seq", "tick", "p", "vel", "nbr", "nbr_p", "nbr_v", "flagged")


def _tx_batch(objs: list[Any], n_robots: int | None, one: bool = False
              ) -> TxBatch | TxMsg:
    """Validate ``tx`` maps together (docs/wire.md): each packet's fields present, its
    scalars and the lengths of its arrays as it comes, then every array field as one
    column, then the rules between fields. Returns the TxBatch, or with ``one`` the
    TxMsg of the only map. Valid maps take the compiled fast path (``fdi.wire._fast``),
    which gives the same columns or declines, and then this code decides."""
    if _fast is not None:
        cols = _fast.tx_batch(objs, ROBOT_ID_LIMIT if n_robots is None else n_robots,
                              SCHEMA_VERSION, MAX_HOPS)
        if cols is not None:
            return _tx_from_columns(cols, one)
    src, seq, tick, applied, has_applied, has_hops = [], [], [], [], [], []
    p, v, nbr, nbr_p, nbr_v, flagged, hops = [], [], [], [], [], [], []
    rows = [0]
    for obj in objs:
        _header(obj, "tx")
        try:
            s, q, k, pos, vel, ids, ids_p, ids_v, flags = (obj[w] for w in _TX_REQUIRED)
        except KeyError as e:
            raise WireError("field", f"missing {e.args[0]}") from None
        src.append(_id(s, "src", n_robots))
        seq.append(_count(q, "seq"))
        tick.append(_count(k, "tick"))
        p.append(_rows(pos, "p", 2))
        v.append(_rows(vel, "vel", 2))
        m = len(_list(ids, "nbr"))
        nbr += ids
        nbr_p += _rows(ids_p, "nbr_p", m)
        nbr_v += _rows(ids_v, "nbr_v", m)
        flagged += _rows(flags, "flagged", m)
        a = k - 1
        if "applied" in obj:
            a = obj["applied"]
            if type(a) is not int:
                raise WireError("type", "applied must be int")
            if not -1 <= a < k:
                raise WireError("value", "applied must be in [-1, tick)")
        has_applied.append("applied" in obj)
        applied.append(a)
        has_hops.append("hops" in obj)
        hops += _rows(obj["hops"], "hops", m) if has_hops[-1] else [0] * m
        rows.append(rows[-1] + m)
    size, m = len(src), len(nbr)
    states = _mat2(p + v, "p, vel")
    ids = _ids(nbr, "nbr", n_robots)
    table = _mat2(nbr_p + nbr_v, "nbr_p, nbr_v")
    flags = _bools(flagged, "flagged")
    hop = _counts(hops, "hops")
    for e in range(size):
        seg = nbr[rows[e]:rows[e + 1]]
        if any(map(operator.ge, seg, seg[1:])):
            raise WireError("order", "nbr must be strictly increasing")
        if src[e] in seg:
            raise WireError("value", "a robot is not its own neighbour")
    if any(has_hops):
        if (hop > MAX_HOPS).any():
            raise WireError("value", f"hops must be at most {MAX_HOPS}")
        if ((hop > 0) & ~flags).any():
            raise WireError("value", "a row with hops must be flagged")
    if one:
        return TxMsg(src[0], seq[0], tick[0], states[0], states[1], ids, table[:m],
                     table[m:], flags, applied[0] if has_applied[0] else None,
                     hop if has_hops[0] else None)
    ints = np.array((src, seq, tick, applied), dtype=np.int64).reshape(4, size)
    given = np.array((has_applied, has_hops), dtype=bool).reshape(2, size)
    return TxBatch(ints[0], ints[1], ints[2], states[:size], states[size:], ints[3],
                   given[0], np.array(rows, dtype=np.intp), ids, table[:m], table[m:],
                   flags, hop, given[1])


def _tx_from_columns(cols: tuple[bytearray, ...], one: bool) -> TxBatch | TxMsg:
    """The TxBatch (or with ``one`` the TxMsg) of ``fdi.wire._fast.tx_batch``'s columns."""
    ints_b, given_b, states_b, rows_b, ids_b, table_b, flags_b, hops_b = cols
    rows = np.frombuffer(rows_b, dtype=np.intp)
    size, m = rows.size - 1, int(rows[-1])
    ints = np.frombuffer(ints_b, dtype=np.int64).reshape(4, size)
    given = np.frombuffer(given_b, dtype=bool).reshape(2, size)
    states = np.frombuffer(states_b, dtype=np.float64).reshape(-1, 2)
    ids = np.frombuffer(ids_b, dtype=np.intp)
    table = np.frombuffer(table_b, dtype=np.float64).reshape(-1, 2)
    flags = np.frombuffer(flags_b, dtype=bool)
    hop = np.frombuffer(hops_b, dtype=np.int64)
    if one:
        src, seq, tick, applied = ints[:, 0].tolist()
        has_applied, has_hops = given[:, 0].tolist()
        return TxMsg(src, seq, tick, states[0], states[1], ids, table[:m], table[m:], flags,
                     applied if has_applied else None, hop if has_hops else None)
    return TxBatch(ints[0], ints[1], ints[2], states[:size], states[size:], ints[3],
                   given[0], rows, ids, table[:m], table[m:], flags, hop, given[1])


_FAST_SPECS = ("count", "tick_ref", "id", "float", "vec2", "mat2", "floats", "ids", "counts",
               "bools", "info")  # fdi/wire/_fast.c's spec codes, in order
_FAST_DTYPES = {"vec2": np.float64, "mat2": np.float64, "floats": np.float64, "ids": np.intp,
                "counts": np.int64, "bools": bool}
# Per kind the fast path reads: (wire name, spec code, dim index or -1, optional) per field.
_FAST_FIELDS = {
    kind: tuple((_WIRE_NAME.get(name, name), _FAST_SPECS.index(spec),
                 -1 if dim is None else sorted({d for _, _, d in schema if d}).index(dim),
                 (kind, name) in _OPTIONAL) for name, spec, dim in schema)
    for kind, (_, schema) in _SCHEMAS.items()
    if all(spec in _FAST_SPECS for _, spec, _ in schema) and kind != "tx"
}


def _from_fast(kind: str, obj: Any, n_robots: int | None) -> Message | None:
    """The message of a valid map of ``kind`` by the compiled fast path, or None where it
    declines (then :func:`_from_map` decides)."""
    raw = _fast.from_map(obj, kind, _FAST_FIELDS[kind],
                         ROBOT_ID_LIMIT if n_robots is None else n_robots, SCHEMA_VERSION)
    if raw is None:
        return None
    cls, schema = _SCHEMAS[kind]
    vals: dict[str, Any] = {}
    for (name, spec, _), x in zip(schema, raw, strict=True):
        if x is None:
            continue  # an optional field absent
        if type(x) is bytearray:
            x = np.frombuffer(x, dtype=_FAST_DTYPES[spec])
            if spec == "mat2":
                x = x.reshape(-1, 2)
        vals[name] = x
    return cls(**vals)


def _from_map(kind: str, obj: Any, n_robots: int | None) -> Message:
    if kind == "tx":
        return _tx_batch([obj], n_robots, one=True)
    msg = _from_fast(kind, obj, n_robots) if _fast is not None and kind in _FAST_FIELDS else None
    if msg is not None:
        return _checked(kind, msg, n_robots)
    _header(obj, kind)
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
            val = _count(x, name)
        elif spec == "tick_ref":
            val = _int(x, name)
            if not -1 <= val <= MAX_INT:
                raise WireError("value", f"{name} must be in [-1, 2^63)")
        elif spec == "id":
            val = _id(x, name, n_robots)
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
            val = _tx_batch(_list(x, name), n_robots)
        else:  # pragma: no cover
            raise AssertionError(spec)
        if dim is not None:
            size = len(val)
            if dims.setdefault(dim, size) != size:
                raise WireError("shape", f"{name} has {size} rows, expected {dims[dim]}")
        vals[name] = val
    return _checked(kind, cls(**vals), n_robots)


def _checked(kind: str, msg: Message, n_robots: int | None) -> Message:
    """``msg`` after the rules between its fields (and a truth's robot count)."""
    if kind == "truth" and n_robots is not None and len(msg.p) != n_robots:
        raise WireError("shape", f"truth has {len(msg.p)} robots, expected {n_robots}")
    _post_check(msg)
    return msg


def _post_check(msg: Message) -> None:
    if isinstance(msg, SenseMsg):
        if np.count_nonzero(msg.range_m < 0):
            raise WireError("value", "range_m must be >= 0")
        _strictly_increasing(msg.target, "target")
        if np.count_nonzero(msg.target == msg.robot):
            raise WireError("value", "a robot does not sense itself")
        if msg.applied is not None and msg.applied >= msg.tick:
            raise WireError("value", "applied must be before tick")
    elif isinstance(msg, DiagMsg) and msg.nbr.size:
        if np.count_nonzero((msg.mode != MODE_PACKET) & (msg.mode != MODE_SENSOR)):
            raise WireError("value", "mode must be 0 or 1")
        if np.count_nonzero(((msg.plr < 0) & (msg.plr != J_INVALID)) | (msg.plr > 1)):
            raise WireError("value", f"plr must be in [0, 1] or {J_INVALID}")
        for name in ("j_packet", "j_sensor"):
            j = getattr(msg, name)
            if np.count_nonzero((j < 0) & (j != J_INVALID)):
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


def fast_readable(payload: object) -> bool:
    """Whether the compiled readers of raw payloads may try ``payload`` (built, bytes,
    not too large); the reference decides the rest."""
    return _fast is not None and type(payload) is bytes and len(payload) <= MAX_PAYLOAD


def fast_cmd(payload: bytes, robot: int, n_robots: int | None) -> CmdMsg | None:
    """The CmdMsg of a ``cmd/<robot>`` payload read by the compiled fast path from the
    bytes themselves (``fdi.wire._fast.cmd_raw``: the encoder's field order, float64
    commands); None where it declines or is not built, and then :func:`decode_sample`
    decides."""
    if not fast_readable(payload):
        return None
    raw = _fast.cmd_raw(payload, robot, ROBOT_ID_LIMIT if n_robots is None else n_robots,
                        SCHEMA_VERSION)
    if raw is None:
        return None
    return CmdMsg(robot, raw[0], np.array(raw[1:], dtype=np.float64))


def fast_diag(payload: bytes, robot: int, n_robots: int | None) -> DiagMsg | None:
    """The DiagMsg of a ``diag/<robot>`` payload read by the compiled fast path from the
    bytes themselves (``fdi.wire._fast.diag_raw``: the encoder's field order; ASCII
    keys and strs in the rejected map); None where it declines or is not built, and then
    :func:`decode_sample` decides."""
    if not fast_readable(payload):
        return None
    raw = _fast.diag_raw(payload, robot, ROBOT_ID_LIMIT if n_robots is None else n_robots,
                         SCHEMA_VERSION, MAX_INFO, MAX_STR, J_INVALID)
    if raw is None:
        return None
    tick, alarms, nbr, mode, js, rejected = raw
    j = np.frombuffer(js, dtype=np.float64).reshape(3, -1) if js else np.zeros((3, 0))
    return DiagMsg(robot, tick, np.frombuffer(alarms, dtype=np.intp),
                   np.frombuffer(nbr, dtype=np.intp), np.frombuffer(mode, dtype=np.int64),
                   j[0], j[1], j[2], rejected)


def fast_tx_seq(payload: bytes, src: int, n_robots: int | None) -> tuple[int, int] | None:
    """``(seq, tick)`` of a ``tx/<src>`` payload checked by the compiled fast path from
    the bytes themselves as :func:`decode_sample` checks it (``fdi.wire._fast.tx_raw``);
    None where it declines or is not built, and then :func:`decode_sample` decides."""
    if not fast_readable(payload):
        return None
    got: tuple[int, int] | None = _fast.tx_raw(
        payload, src, ROBOT_ID_LIMIT if n_robots is None else n_robots, SCHEMA_VERSION,
        MAX_HOPS)
    return got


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
            if a.dtype != np.float64:
                if a.size and a.dtype.kind not in "iuf":
                    raise WireError("type", f"{name} must be numeric")
                a = a.astype(np.float64)
            # A finite sum means finite elements; an infinite one may be an overflow.
            if not math.isfinite(np.add.reduce(a, axis=None)) and np.count_nonzero(
                    ~np.isfinite(a)):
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
            return [_to_map(p) for p in (x.messages() if isinstance(x, TxBatch) else x)]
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
    for name, wname, spec, optional in _WRITE_PLAN[kind]:
        val = getattr(msg, name)
        if val is None and optional:
            continue  # an absent optional field is simply not written
        out[wname] = _wire_value(spec, val, name)
    return out


# Per kind, in schema order: (attribute, wire key, spec, optional).
_WRITE_PLAN = {kind: tuple((name, _WIRE_NAME.get(name, name), spec, (kind, name) in _OPTIONAL)
                           for name, spec, _ in schema)
               for kind, (_, schema) in _SCHEMAS.items()}


# Per kind the fast encoder writes: (attribute, wire key, spec code, optional) per field.
_FAST_PLAN = {kind: tuple((name, wname, _FAST_SPECS.index(spec), optional)
                          for name, wname, spec, optional in plan)
              for kind, plan in _WRITE_PLAN.items()
              if all(spec in _FAST_SPECS for _, _, spec, _ in plan)}


def _fast_map(msg: Message) -> dict[str, Any] | None:
    """:func:`_to_map` of ``msg`` by the compiled fast path, or None where it declines
    (then :func:`_to_map` decides)."""
    kind = _KIND_OF.get(type(msg))
    if kind not in _FAST_PLAN:
        return None
    return _fast.to_map(msg, kind, _FAST_PLAN[kind], SCHEMA_VERSION)


def encode(msg: Message, *, check: bool = True) -> bytes:
    """The payload of ``msg`` (raises WireError).

    ``check``: the map is validated exactly as :func:`decode` would, so an encoder never
    emits what a decoder rejects. ``check=False`` is for messages the bridges build from
    the core's own types, whose structure (id ranges, order, shapes) the core keeps:
    every number is still checked to be finite and every field's type, and every
    receiver validates what it decodes.
    """
    if not check and _fast is not None:
        kind = _KIND_OF.get(type(msg))
        written = (_fast.to_bytes(msg, kind, _FAST_PLAN[kind], SCHEMA_VERSION)
                   if kind in _FAST_PLAN else None)
        if written is not None:
            if len(written) > MAX_PAYLOAD:
                raise WireError("too_large", f"{len(written)} bytes")
            return written
    m = _fast_map(msg) if _fast is not None else None
    if m is None:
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
    return encode(RxMsg(dst, tick, TxBatch.of(packets)))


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
