"""The decoder's compiled fast path (``fdi.wire._fast``) against the Python decoder.

The fast path either gives what the Python decoder gives, array for array and bit for
bit, or declines; it never accepts what the Python decoder rejects. Held on real rx
batches and tx packets of a run, and on thousands of mutations of them: wrong types,
ints where floats go, NaN and infinities, ids out of range or out of order, a robot its
own neighbour, bad applied ticks and hop counts, missing and extra fields.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import msgpack
import numpy as np
import pytest

import fdi.wire.codec as codec
from fdi import wire
from fdi.core.faults import parse_fault
from fdi.scenario import RunConfig
from fdi.sim import Simulator


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return type(a) is type(b) and a == b


def _decode_both(kind: str, payload: bytes, monkeypatch: pytest.MonkeyPatch
                 ) -> tuple[object, object]:
    def one() -> object:
        try:
            return wire.decode(kind, payload, n_robots=12)
        except wire.WireError as e:
            return ("rejected", e.reason)

    fast = one()
    with monkeypatch.context() as m:
        m.setattr(codec, "_fast", None)
        ref = one()
    return fast, ref


def _count_taken(monkeypatch: pytest.MonkeyPatch, name: str) -> dict[str, int]:
    """Count the calls of ``fdi.wire._fast.<name>`` that take the fast path (not None)."""
    taken = {"n": 0}
    real = getattr(codec._fast, name)

    def counted(*a: object) -> object:
        out = real(*a)
        taken["n"] += out is not None
        return out

    monkeypatch.setattr(codec._fast, name, counted, raising=False)
    return taken


@pytest.fixture(scope="module")
def schema_payloads() -> list[tuple[str, bytes]]:
    """truth, sense, cmd, diag and netem_stats payloads of a 12-robot run with loss and a
    stop: what the world, the agents, the relay and the recorder send."""
    cfg = RunConfig(n=12, seed=5, duration=2.0, init_side=20.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("3:stop@0.6"),))
    sim = Simulator(cfg)
    out: list[tuple[str, bytes]] = []
    for k in range(cfg.ticks):
        w = sim.world
        obs = w.observe()
        sim.step()
        if k % 10:
            continue
        last = sim.last
        out += [("sense", p) for p in wire.observation_to_senses(obs, rx_tick=k - 1 if k else None)]
        out.append(("truth", wire.encode_truth(k, float(obs.t), w.p, w.v, w.u_applied,
                                               obs.leader_p, obs.leader_v, last.u)))
        for i in range(cfg.n):
            lk = last.links
            mine = lk.owner == i
            alarms = last.alarms[last.alarms[:, 0] == i, 1]
            out.append(("cmd", wire.encode_cmd(i, k, last.u[i])))
            out.append(("diag", wire.encode_diag(i, k, alarms, lk.nbr[mine], lk.mode[mine],
                                                 lk.plr[mine], lk.j_packet[mine],
                                                 lk.j_sensor[mine], {} if i % 2 else None)))
        out.append(("netem_stats", wire.encode_netem_stats(k, [0, 1], [1, 2], [k, 3], [1, 0])))
    return out


@pytest.fixture(scope="module")
def payloads() -> tuple[list[bytes], list[bytes]]:
    """tx packets and rx batches of a 12-robot run with loss and a stop (flags and hop
    counts in the tables)."""
    cfg = RunConfig(n=12, seed=4, duration=2.0, init_side=20.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("2:stop@0.6"),))
    sim = Simulator(cfg)
    txs: list[bytes] = []
    for k in range(cfg.ticks):
        sim.step()
        if k % 10 == 0:
            txs += [wire.packets_to_tx(sim.last.packets, j) for j in range(cfg.n)]
    rxs = [wire.encode_rx_raw(i % 12, 100 + i, txs[i:i + 1 + i % 7])
           for i in range(0, len(txs) - 8, 3)]
    return txs, rxs


@pytest.fixture(autouse=True)
def _fast_path_built() -> None:
    assert codec._fast is not None, \
        "fdi.wire._fast is not built: install with a C compiler (README)"


def test_valid_payloads_decode_the_same_and_take_the_fast_path(
        payloads: tuple[list[bytes], list[bytes]], monkeypatch: pytest.MonkeyPatch) -> None:
    txs, rxs = payloads
    taken = _count_taken(monkeypatch, "tx_batch")
    flagged = 0
    for kind, group in (("tx", txs), ("rx", rxs)):
        for payload in group:
            fast, ref = _decode_both(kind, payload, monkeypatch)
            assert not isinstance(ref, tuple), ref
            assert _same(fast, ref)
            batch = fast.packets if kind == "rx" else fast
            flagged += int(np.count_nonzero(batch.flagged))
    assert taken["n"] == len(txs) + len(rxs)  # every valid payload took the fast path
    assert flagged > 0


def _mutations(obj: dict, rng: np.random.Generator) -> dict:
    """One random change to a tx map."""
    out = copy.deepcopy(obj)
    key = str(rng.choice([*sorted(out), "applied", "hops", "bogus"]))
    choice = int(rng.integers(0, 12))
    bad_values = [None, True, 1.5, -1, 2**63, "x", [], [1.0], [[1.0, 2.0]], float("nan"),
                  float("inf"), 12, 11, 0, [True], [1, 2], [0.0, 0.0], {"a": 1}]
    if choice == 0:
        out.pop(key, None)
    elif choice == 1 and isinstance(out.get(key), list) and out[key]:
        lst = out[key]
        i = int(rng.integers(0, len(lst)))
        lst[i] = bad_values[int(rng.integers(0, len(bad_values)))]
    elif choice == 2 and isinstance(out.get(key), list) and out[key]:
        lst = out[key]
        i = int(rng.integers(0, len(lst)))
        if isinstance(lst[i], list) and lst[i]:
            lst[i][int(rng.integers(0, len(lst[i])))] = bad_values[
                int(rng.integers(0, len(bad_values)))]
        else:
            lst.reverse()
    elif choice == 3 and isinstance(out.get(key), list):
        out[key] = out[key][:-1]
    elif choice == 4 and out.get("nbr") and "src" in out:
        out["nbr"][0] = out["src"]
    elif choice == 5 and "tick" in out:
        out["applied"] = int(rng.integers(-3, out["tick"] + 3)) if rng.random() < 0.8 else 1.0
    elif choice == 6 and out.get("nbr"):
        m = len(out["nbr"])
        out["hops"] = [int(h) for h in rng.integers(0, 3, size=m)]
        if rng.random() < 0.3:
            out["hops"][0] = 300
    elif choice == 7 and any(n in out for n in ("p", "own_p", "u", "leader_v")):
        # ints where floats go: the reference converts, the fast path declines
        name = next(n for n in ("p", "own_p", "u", "leader_v") if n in out)
        out[name] = [1, 2] if name != "p" or "src" in out else [[1, 2]] * len(out[name])
    elif choice == 8:
        # an id one past the last robot, where ids are listed in order
        lists = [n for n in ("target", "nbr", "alarms", "src", "dst")
                 if isinstance(out.get(n), list) and out[n]]
        if lists:
            out[lists[int(rng.integers(0, len(lists)))]][-1] = 12
    else:
        out[key] = bad_values[int(rng.integers(0, len(bad_values)))]
    return out


def test_mutated_payloads_are_judged_as_the_python_decoder_judges_them(
        payloads: tuple[list[bytes], list[bytes]], monkeypatch: pytest.MonkeyPatch) -> None:
    txs, _ = payloads
    rng = np.random.default_rng(29)
    verdicts = {"accepted": 0, "rejected": 0}
    maps = [msgpack.unpackb(t) for t in txs if msgpack.unpackb(t)["nbr"]]
    for trial in range(3000):
        base = maps[trial % len(maps)]
        obj = _mutations(base, rng)
        if trial % 2:  # as one packet of an rx batch, among valid ones
            others = [maps[(trial + j) % len(maps)] for j in (1, 2)]
            objs = [others[0], obj, others[1]]
            payload = msgpack.packb({"v": 1, "type": "rx", "dst": 3, "tick": 500,
                                     "packets": objs})
            kind = "rx"
        else:
            payload, kind = msgpack.packb(obj), "tx"
        fast, ref = _decode_both(kind, payload, monkeypatch)
        assert _same(fast, ref), (trial, fast, ref)
        verdicts["rejected" if isinstance(ref, tuple) else "accepted"] += 1
    assert min(verdicts.values()) > 300, verdicts


def test_schema_kinds_decode_the_same_and_take_the_fast_path(
        schema_payloads: list[tuple[str, bytes]], monkeypatch: pytest.MonkeyPatch) -> None:
    taken = _count_taken(monkeypatch, "from_map")
    kinds = set()
    for kind, payload in schema_payloads:
        fast, ref = _decode_both(kind, payload, monkeypatch)
        assert not isinstance(ref, tuple), (kind, ref)
        assert _same(fast, ref), kind
        kinds.add(kind)
    assert kinds == {"truth", "sense", "cmd", "diag", "netem_stats"}
    assert taken["n"] == len(schema_payloads)


def test_mutated_schema_kinds_are_judged_as_the_python_decoder_judges_them(
        schema_payloads: list[tuple[str, bytes]], monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(31)
    verdicts = {"accepted": 0, "rejected": 0}
    for trial in range(4000):
        kind, payload = schema_payloads[int(rng.integers(0, len(schema_payloads)))]
        obj = _mutations(msgpack.unpackb(payload), rng)
        if trial % 7 == 0:
            obj["type"] = str(rng.choice(["sense", "cmd", "diag", "truth", "tx"]))
        if trial % 11 == 0:
            obj["v"] = int(rng.choice([0, 1, 2]))
        fast, ref = _decode_both(kind, msgpack.packb(obj), monkeypatch)
        assert _same(fast, ref), (trial, kind, fast, ref)
        verdicts["rejected" if isinstance(ref, tuple) else "accepted"] += 1
    assert min(verdicts.values()) > 300, verdicts


def _encode_both(msg: object, monkeypatch: pytest.MonkeyPatch, check: bool
                 ) -> tuple[object, object]:
    def one() -> object:
        try:
            return ("ok", wire.encode(msg, check=check))
        except wire.WireError as e:
            return ("rejected", e.reason)
        except Exception as e:  # whatever the reference raises, the fast path must too
            return ("raised", type(e).__name__)

    fast = one()
    with monkeypatch.context() as m:
        m.setattr(codec, "_fast", None)
        ref = one()
    return fast, ref


def test_the_fast_encoder_writes_the_python_encoder_s_bytes(
        schema_payloads: list[tuple[str, bytes]], payloads: tuple[list[bytes], list[bytes]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every message of a run re-encoded both ways gives the same bytes (the fast path
    taken for all), and so do messages whose fields are swapped for hostile values:
    NaN, infinities, bools, numpy scalars, other dtypes, 0-d and empty arrays, lists,
    None; or both refuse them for the same reason."""
    taken = _count_taken(monkeypatch, "to_map")
    written = _count_taken(monkeypatch, "to_bytes")
    txs, _ = payloads
    msgs = [wire.decode(kind, p) for kind, p in schema_payloads]
    msgs += [wire.decode("tx", t) for t in txs[::5]]
    for check in (True, False):
        for msg in msgs:
            fast, ref = _encode_both(msg, monkeypatch, check=check)
            assert fast == ref and fast[0] == "ok", type(msg).__name__
    # with the check, the map is formed (to validate it); without, the bytes are written
    assert taken["n"] == written["n"] == len(msgs)

    rng = np.random.default_rng(37)
    hostile = [np.nan, np.inf, True, np.bool_(True), np.float64(1.5), np.int64(3), 2, 2.5,
               None, np.array(1.0), np.zeros(0), np.zeros((0, 2)), np.zeros(3, dtype=np.int32),
               np.zeros(2, dtype=np.float32), np.array([1, 2], dtype=np.uint8),
               np.array([True, False]), np.array([1.0, np.nan]), np.array([[1.0, 2.0]]),
               [1.0, 2.0], [1, 2], [], [True], [1.0, 2], [[1.0, 2.0]], {"a": 1}, "x",
               np.arange(4), np.full(2, np.inf), 2**70, -1]
    # every width of msgpack's ints and strs, for the writer (to_bytes)
    widths = [0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1, 2**64, -1,
              -32, -33, -128, -129, -32768, -32769, -2**31, -2**31 - 1, -2**63]
    hostile += [*widths, np.array(widths[:10], dtype=np.int64),
                np.array(widths[11:], dtype=np.int64), list(widths[:10]),
                {"k" * 31: 1, "k" * 32: -1.5, "k" * 300: True, "x": "y" * 70000},
                {"a": [1]}, {"a": None}, {1: 2}, {"a": 2**64}, {"é": "ü"},
                np.zeros(70000), np.zeros((20, 2))]
    verdicts: dict[str, int] = {}
    for trial in range(3000):
        msg = msgs[int(rng.integers(0, len(msgs)))]
        fields = [f.name for f in dataclasses.fields(msg)]
        name = fields[int(rng.integers(0, len(fields)))]
        bad = dataclasses.replace(msg, **{name: hostile[int(rng.integers(0, len(hostile)))]})
        fast, ref = _encode_both(bad, monkeypatch, check=bool(trial % 2))
        assert fast == ref, (trial, type(msg).__name__, name, fast, ref)
        verdicts[str(ref[0])] = verdicts.get(str(ref[0]), 0) + 1
    assert verdicts.get("ok", 0) > 200 and verdicts.get("rejected", 0) > 200, verdicts
    assert written["n"] > len(msgs) + 200  # the writer took many of the hostile ones


# ------------------------------------------------------------ raw payloads (an agent's)

_RAW_KEY = {"sense": (wire.key_sense, "robot"), "rx": (wire.key_rx, "dst"),
            "cmd": (wire.key_cmd, "robot"), "tx": (wire.key_tx, "src"),
            "diag": (wire.key_diag, "robot")}
_FAST_READ = {"sense": wire.fast_sense_observation, "rx": wire.fast_rx_packets,
              "cmd": wire.fast_cmd, "tx": wire.fast_tx_seq, "diag": wire.fast_diag}
# rejected maps of a diag: valid ones, and ones the reference rejects or a fast read
# declines (long, non-ASCII or repeated keys, NaN, ints beyond int64, nested values)
_INFOS = [{}, {"stale_tick": 3}, {"a": None, "b": True, "c": -2**63, "d": 2.5, "e": "x"},
          {f"k{i}": i for i in range(64)}, {f"k{i}": i for i in range(65)},
          {"k" * 4096: 1}, {"k" * 4097: 1}, {"é": 1}, {"a": "é"}, {"a": "v" * 4097},
          {"a": float("nan")}, {"a": float("inf")}, {"a": 2**63}, {"a": [1]}, {"a": {}},
          {"a": b"x"}]


def _raw_both(kind: str, payload: bytes, robot: int) -> tuple[object, object, bool]:
    """A node's fast read of a ``<kind>/<robot>`` payload, the reference's read
    (``decode_sample`` on that key, then the bridge the node applies), and whether the
    reference rejects it."""
    run = "r"
    fast: object = _FAST_READ[kind](payload, robot, 12)  # type: ignore[operator]
    try:
        msg: Any = wire.decode_sample(run, _RAW_KEY[kind][0](run, robot), payload,
                                      n_robots=12)[2]
    except wire.WireError as e:
        return fast, e.reason, True
    if kind == "sense":
        return fast, (wire.sense_to_observation(msg), msg.rx_tick), False
    if kind == "rx":
        return fast, (msg.tick, wire.tx_to_packets(msg.packets)), False
    return fast, msg if kind in ("cmd", "diag") else (msg.seq, msg.tick), False


def _same_raw(fast: object, ref: object, rejected: bool) -> bool:
    """The fast read declined, or gave what the reference gives (and the reference did
    not reject)."""
    if fast is None:
        return True
    if rejected:
        return False
    if isinstance(fast, tuple):
        return isinstance(ref, tuple) and len(fast) == len(ref) and all(map(_same, fast, ref))
    return _same(fast, ref)


def _robot_of(kind: str, payload: bytes) -> int:
    return int(msgpack.unpackb(payload)[_RAW_KEY[kind][1]])


def _node_payloads(schema_payloads: list[tuple[str, bytes]],
                   payloads: tuple[list[bytes], list[bytes]]) -> dict[str, list[bytes]]:
    txs, rxs = payloads
    diags = [p for kind, p in schema_payloads if kind == "diag"]
    rng = np.random.default_rng(47)
    for payload in diags[:200]:  # with rejected maps of every sort
        obj = msgpack.unpackb(payload)
        obj["rejected"] = _INFOS[int(rng.integers(0, len(_INFOS)))]
        diags.append(msgpack.packb(obj))
    return {"sense": [p for kind, p in schema_payloads if kind == "sense"], "rx": rxs,
            "cmd": [p for kind, p in schema_payloads if kind == "cmd"], "tx": txs,
            "diag": diags}


def test_a_node_s_valid_payloads_are_read_from_their_bytes(
        schema_payloads: list[tuple[str, bytes]], payloads: tuple[list[bytes], list[bytes]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every sense, rx, cmd and tx payload of a run read from the bytes by the compiled
    fast path gives the reference's observation, packets, command and (seq, tick),
    array for array; a payload on another robot's key is declined; and without the fast
    path built, every read declines."""
    groups = _node_payloads(schema_payloads, payloads)
    for kind, group in groups.items():
        assert len(group) > 50, kind
        for payload in group:
            robot = _robot_of(kind, payload)
            fast, ref, rejected = _raw_both(kind, payload, robot)
            assert _same_raw(fast, ref, rejected), (kind, ref)
            # every valid payload the encoders write is read by the fast path
            assert fast is not None or (kind == "diag" and (rejected or not all(
                k.isascii() and isinstance(v, int | float | str | None) and
                (not isinstance(v, str) or v.isascii())
                for k, v in (ref.rejected or {}).items()))), (kind, ref)  # type: ignore[attr-defined]
            assert _raw_both(kind, payload, (robot + 1) % 12)[0] is None
    # a repeated key in a rejected map: the last value, both ways
    obj = msgpack.unpackb(groups["diag"][0])
    obj["rejected"] = {"a": 1, "b": 2}
    twice = msgpack.packb(obj).replace(b"\xa1b\x02", b"\xa1a\x02")
    fast, ref, rejected = _raw_both("diag", twice, _robot_of("diag", twice))
    assert fast is not None and _same_raw(fast, ref, rejected)
    assert fast.rejected == {"a": 2}  # type: ignore[attr-defined]
    flagged = [_raw_both("rx", p, _robot_of("rx", p))[0] for p in groups["rx"]]
    assert any(np.count_nonzero(f[1].table.flagged) for f in flagged)  # type: ignore[index]
    monkeypatch.setattr(codec, "_fast", None)
    for kind, group in groups.items():
        assert _raw_both(kind, group[0], _robot_of(kind, group[0]))[0] is None


def _byte_mutation(payload: bytes, rng: np.random.Generator) -> bytes:
    """A random change to the bytes: one flipped, set or deleted, the payload cut short
    or extended."""
    b = bytearray(payload)
    choice = int(rng.integers(0, 5))
    i = int(rng.integers(0, len(b)))
    if choice == 0:
        b[i] ^= 1 << int(rng.integers(0, 8))
    elif choice == 1:
        b[i] = int(rng.choice([0x00, 0x7f, 0x80, 0x90, 0xa0, 0xc0, 0xc2, 0xc3, 0xca, 0xcb,
                               0xcc, 0xcf, 0xd3, 0xd9, 0xdc, 0xde, 0xe0, 0xff]))
    elif choice == 2:
        del b[i]
    elif choice == 3:
        b = b[:i]
    else:
        b += bytes(rng.integers(0, 256, size=int(rng.integers(1, 4)), dtype=np.uint8))
    return bytes(b)


def test_mutated_payloads_are_read_only_where_the_reference_accepts_them(
        schema_payloads: list[tuple[str, bytes]], payloads: tuple[list[bytes], list[bytes]]
        ) -> None:
    """Mutations of the maps (as the other tests make them, re-packed), of the bytes, of
    the msgpack forms (float32, reordered keys) and of the payload's type, for sense, rx,
    cmd and tx: where the reference rejects, the fast read declines; where the fast read
    accepts, it gives the reference's result."""
    groups = _node_payloads(schema_payloads, payloads)
    tx_maps = [msgpack.unpackb(t) for t in payloads[0] if msgpack.unpackb(t)["nbr"]]
    rng = np.random.default_rng(41)
    seen = {kind: {"fast": 0, "declined": 0, "rejected": 0} for kind in groups}
    for trial in range(12000):
        kind = ("sense", "rx", "cmd", "tx", "diag")[trial % 5]
        group = groups[kind]
        payload = group[int(rng.integers(0, len(group)))]
        robot = _robot_of(kind, payload)
        how = (trial // 5) % 5
        if how in (0, 1):
            obj = msgpack.unpackb(payload)
            if kind == "rx":
                pk = obj["packets"]
                pk[int(rng.integers(0, len(pk)))] = _mutations(
                    tx_maps[int(rng.integers(0, len(tx_maps)))], rng)
            else:
                obj = _mutations(obj, rng)
            mutated: Any = msgpack.packb(obj)
        elif how in (2, 3):
            mutated = _byte_mutation(payload, rng)
        elif trial % 3 == 0:
            obj = msgpack.unpackb(payload)
            keys = list(obj)
            rng.shuffle(keys)
            mutated = msgpack.packb({k: obj[k] for k in keys},
                                    use_single_float=bool(rng.random() < 0.5))
        else:
            mutated = bytearray(payload) if trial % 2 else memoryview(payload)
        fast, ref, rejected = _raw_both(kind, mutated, robot)
        assert _same_raw(fast, ref, rejected), (trial, kind, how, fast, ref)
        seen[kind]["rejected" if rejected else "fast" if fast is not None
                   else "declined"] += 1
    assert min(min(v.values()) for v in seen.values()) > 100, seen


_WIDTHS = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1, -1, -32, -33,
           -128, -129, -32768, -32769, -2**31, -2**31 - 1, -2**63]


def test_the_writer_writes_every_msgpack_form_as_msgpack_does() -> None:
    """``to_bytes`` against ``msgpack.packb`` of the map, at every boundary of msgpack's
    forms: ints of every width, arrays and maps of 15/16 and 65535/65536 entries, strs
    of 31/32, 255/256 and 65535/65536 bytes (UTF-8 too), info maps of 15/16 entries,
    mixed bool arrays, optional fields absent between present ones."""
    rng = np.random.default_rng(43)
    msgs: list[object] = []
    for w in _WIDTHS:
        msgs.append(wire.CmdMsg(3, w, np.array([w * 0.5, -1.0])))
        msgs.append(wire.DiagMsg(1, 7, np.array([w], dtype=np.int64), np.arange(2),
                                 np.array([0, w], dtype=np.int64), np.zeros(2), np.ones(2),
                                 np.ones(2), {"c": w, "d": float(w), "b": w > 0}))
    for m in (0, 1, 15, 16, 17, 65535, 65536):
        flags = rng.random(m) < 0.5
        msgs.append(wire.TxMsg(2, 9, 10, np.array([1.0, 2.0]), np.array([3.0, 4.0]),
                               np.arange(m), rng.normal(size=(m, 2)), rng.normal(size=(m, 2)),
                               flags, None if m % 2 else 9,
                               np.where(flags, 1, 0).astype(np.int64) if m % 3 else None))
        msgs.append(wire.NetemStatsMsg(5, list(range(m)), np.arange(m), np.arange(m),
                                       np.zeros(m, dtype=np.int64)))
    for n in (15, 16, 31, 32, 255, 256, 65535, 65536):
        info = {"k" * n: "v" * n, "é" * (n // 2): n, **{f"k{i}": i for i in range(n % 300)}}
        msgs.append(wire.NetemStatsMsg(1, [0], [1], [2], [3], info))
    msgs.append(wire.SenseMsg(0, 5, 0.05, np.zeros(2), np.zeros(2), np.arange(1, 3),
                              np.ones(2), np.zeros(2), np.zeros(2), np.zeros(2), None, 4))
    kinds = set()
    for msg in msgs:
        kind = codec._KIND_OF[type(msg)]
        ref = msgpack.packb(codec._to_map(msg), use_bin_type=True)  # type: ignore[arg-type]
        assert codec._fast.to_bytes(msg, kind, codec._FAST_PLAN[kind], 1) == ref, msg
        kinds.add(kind)
    assert kinds == {"cmd", "diag", "tx", "netem_stats", "sense"}
