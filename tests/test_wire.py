"""fdi.wire: keys, round trips (bit-exact), every rejection reason, hostile input."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fdi import wire
from fdi.core.control import Table
from fdi.core.packets import Packets
from fdi.core.sensing import NoiseParams, sense
from fdi.wire import WireError

RUN = "run-1_A"
N = 6

# Floats whose bits are hard to keep: subnormals, -0.0, extremes, non-round decimals.
AWKWARD = [0.1, -0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 1 / 3,
           math.pi, -1e-300, 123456789.123456789, 2.0**-1074 * 3]


def bits(a: Any) -> list[int]:
    return [struct.unpack("<q", struct.pack("<d", float(x)))[0]
            for x in np.asarray(a, dtype=np.float64).ravel()]


def assert_bits(a: Any, b: Any) -> None:
    assert np.asarray(a).shape == np.asarray(b).shape
    assert bits(a) == bits(b)


def rng_floats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    x = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
    flat = x.ravel()
    flat[: min(len(flat), len(AWKWARD))] = AWKWARD[: len(flat)]
    return x


# ------------------------------------------------------------------------ sample messages


def sample_tx(src: int = 2, m: int = 3, seed: int = 0) -> wire.TxMsg:
    rng = np.random.default_rng(seed)
    nbr = np.array(sorted(set(range(N)) - {src})[:m], dtype=np.intp)
    return wire.TxMsg(src, 17, 40, rng_floats(rng, (2,)), rng_floats(rng, (2,)), nbr,
                      rng_floats(rng, (m, 2)), rng_floats(rng, (m, 2)),
                      np.arange(m) % 2 == 0)


def samples() -> dict[str, wire.Message]:
    rng = np.random.default_rng(1)
    return {
        "truth": wire.TruthMsg(5, 0.05, rng_floats(rng, (N, 2)), rng_floats(rng, (N, 2)),
                               rng_floats(rng, (N, 2)), rng_floats(rng, (2,)),
                               rng_floats(rng, (2,))),
        "sense": wire.SenseMsg(3, 5, 0.05, rng_floats(rng, (2,)), rng_floats(rng, (2,)),
                               np.array([0, 1, 4], dtype=np.intp),
                               np.abs(rng_floats(rng, (3,))), rng_floats(rng, (3,)),
                               rng_floats(rng, (2,)), rng_floats(rng, (2,))),
        "tx": sample_tx(),
        "rx": wire.RxMsg(4, 41, wire.TxBatch.of([sample_tx(2, 3, 1), sample_tx(0, 0, 2),
                                                sample_tx(5, 5, 3)])),
        "cmd": wire.CmdMsg(1, 7, rng_floats(rng, (2,))),
        "diag": wire.DiagMsg(2, 9, np.array([4], dtype=np.intp),
                             np.array([0, 1, 4], dtype=np.intp), np.array([0, 1, 0]),
                             np.array([0.0, 1.0, 0.3]), np.array([0.5, -1.0, 1e-9]),
                             np.array([-1.0, 0.25, 0.0])),
        "netem_stats": wire.NetemStatsMsg(9, np.array([0, 1]), np.array([1, 0]),
                                          np.array([9, 3]), np.array([0, 6])),
        "ctl": wire.CtlMsg("start", 0, {"n": 6, "dt": 0.01, "who": "world", "ok": True,
                                        "none": None}),
    }


def assert_same(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if dataclasses.is_dataclass(x):
            assert_same(x, y)
        elif isinstance(x, tuple):
            assert len(x) == len(y)
            for p, q in zip(x, y, strict=True):
                assert_same(p, q)
        elif isinstance(x, np.ndarray):
            assert x.shape == y.shape, name
            if x.dtype.kind == "f":
                assert_bits(x, y)
            else:
                assert x.tolist() == y.tolist(), name
        elif isinstance(x, float):
            assert bits([x]) == bits([y]), name
        else:
            assert x == y, name


@pytest.mark.parametrize("kind", wire.KINDS)
def test_round_trip_every_message(kind: str) -> None:
    msg = samples()[kind]
    payload = wire.encode(msg)
    back = wire.decode(kind, payload, n_robots=N)
    assert_same(msg, back)
    # the generic payload is a plain msgpack map any client can read
    raw = msgpack.unpackb(payload)
    assert raw["v"] == 1 and raw["type"] == kind


def test_decoded_dtypes() -> None:
    s = samples()
    t = wire.decode("tx", wire.encode(s["tx"]))
    assert t.nbr.dtype == np.intp and t.flagged.dtype == bool and t.nbr_p.dtype == np.float64
    assert t.nbr_p.shape == (3, 2)
    e = wire.decode("tx", wire.encode_tx(1, 0, 0, [0, 0], [0, 0], [], [], [], []))
    assert e.nbr_p.shape == (0, 2) and e.nbr.dtype == np.intp and e.flagged.dtype == bool
    st_ = wire.decode("netem_stats", wire.encode(s["netem_stats"]))
    assert st_.delivered.dtype == np.int64


def test_typed_encoders_match_generic() -> None:
    s = samples()
    c = s["cmd"]
    assert wire.encode_cmd(c.robot, c.tick, c.u) == wire.encode(c)
    assert wire.decode_cmd(wire.encode_cmd(1, 2, [0.5, -1])).u.tolist() == [0.5, -1.0]
    ctl = wire.decode_ctl(wire.encode_ctl("stop", 3))
    assert ctl.name == "stop" and ctl.info == {}
    d = wire.decode_diag(wire.encode_diag(0, 1, [], [1, 2], [0, 1], [0.1, 0.2],
                                          [np.nan, 0.5], [0.1, np.nan]))
    assert d.j_packet.tolist() == [wire.J_INVALID, 0.5]
    assert d.j_sensor.tolist() == [0.1, wire.J_INVALID]
    assert isinstance(wire.decode_truth(wire.encode(s["truth"])), wire.TruthMsg)
    assert isinstance(wire.decode_sense(wire.encode(s["sense"])), wire.SenseMsg)
    assert isinstance(wire.decode_rx(wire.encode_rx(4, 1, [])), wire.RxMsg)
    assert isinstance(wire.decode_tx(wire.encode(s["tx"])), wire.TxMsg)
    assert isinstance(wire.decode_netem_stats(wire.encode(s["netem_stats"])),
                      wire.NetemStatsMsg)


@pytest.mark.parametrize("kind", wire.KINDS)
def test_unchecked_encoding_is_the_same_bytes(kind: str) -> None:
    msg = samples()[kind]
    assert wire.encode(msg, check=False) == wire.encode(msg)


def test_unchecked_encoding_still_refuses_nonfinite_numbers_and_bad_types() -> None:
    for u in ([np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(WireError) as e:
            wire.encode_cmd(0, 0, u, check=False)
        assert e.value.reason == "nonfinite"
    with pytest.raises(WireError) as e:
        wire.encode(wire.CmdMsg(0, 0, ["a", "b"]), check=False)  # type: ignore[arg-type]
    assert e.value.reason == "type"
    with pytest.raises(WireError) as e:
        wire.encode(dataclasses.replace(samples()["truth"], t=math.nan), check=False)
    assert e.value.reason == "nonfinite"


def test_ctl_without_info_field_from_outside_client() -> None:
    m = wire.decode("ctl", msgpack.packb({"v": 1, "type": "ctl", "name": "hello", "tick": 0}))
    assert m.info == {}
    # ints where floats are expected are accepted (JS-like clients)
    c = wire.decode("cmd", msgpack.packb({"v": 1, "type": "cmd", "robot": 0, "tick": 1,
                                           "u": [1, 2], "extra": "ignored"}))
    assert c.u.dtype == np.float64 and c.u.tolist() == [1.0, 2.0]


# ------------------------------------------------------------------ bridges to the core


def test_observation_round_trip() -> None:
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 20, size=(N, 2))
    v = rng.normal(size=(N, 2))
    obs = sense(12, 0.12, p, v, np.array([1.0, 2.0]), np.array([16.0, 0.0]), 16.8,
                NoiseParams(), rng)
    applied = np.full(N, 11, dtype=np.int64)
    applied[[1, 3]] = [9, -1]  # two held commands (docs/design.md §3.7)
    obs = dataclasses.replace(obs, applied=applied)
    every = wire.observation_to_senses(obs, rx_tick=11)
    assert every == [wire.observation_to_sense(obs, i, rx_tick=11) for i in range(N)]
    for i in range(N):
        payload = wire.observation_to_sense(obs, i)
        assert payload == wire.encode_sense(*wire.decode_sense(payload).__dict__.values())
        back = wire.sense_to_observation(wire.decode_sense(payload, n_robots=N))
        ref = obs.for_robots([i])
        assert back.tick == 12 and bits([back.t]) == bits([0.12])
        assert back.applied_ticks().tolist() == [applied[i]]
        for name in ("robots", "observer", "target"):
            a, b = getattr(back, name), getattr(ref, name)
            assert a.dtype == np.intp and a.tolist() == b.tolist()
        for name in ("own_p", "own_v", "range_m", "bearing_rad", "leader_p", "leader_v"):
            a, b = getattr(back, name), getattr(ref, name)
            assert a.dtype == np.float64
            assert_bits(a, b)


def test_packets_round_trip() -> None:
    rng = np.random.default_rng(4)
    owner = np.array([0, 0, 1, 2, 2, 2], dtype=np.intp)
    nbr = np.array([1, 3, 0, 0, 1, 5], dtype=np.intp)
    table = Table(owner, nbr, rng_floats(rng, (6, 2)), rng_floats(rng, (6, 2)),
                  np.array([False, True, False, False, False, True]))
    pk = Packets(np.array([4, 2, 3]), np.array([10, 11, 12]), np.array([7, 7, 7]),
                 rng_floats(rng, (3, 2)), rng_floats(rng, (3, 2)), table,
                 np.array([6, 4, -1]), np.array([0, 0, 0, 0, 0, 2]))
    msgs = [wire.decode_tx(wire.packets_to_tx(pk, k), n_robots=N) for k in range(pk.size)]
    back = wire.tx_to_packets(wire.TxBatch.of(msgs))
    for name in ("src", "seq", "tick", "applied"):
        assert getattr(back, name).dtype == np.int64
        assert getattr(back, name).tolist() == getattr(pk, name).tolist()
    assert_bits(back.p, pk.p)
    assert_bits(back.v, pk.v)
    assert back.table.owner.dtype == np.intp and back.table.nbr.dtype == np.intp
    assert back.table.owner.tolist() == owner.tolist()
    assert back.table.nbr.tolist() == nbr.tolist()
    assert back.table.flagged.tolist() == table.flagged.tolist()
    assert back.hops is not None and back.hops.dtype == np.int64
    assert back.hops.tolist() == pk.hops.tolist()
    # a packet with no row avoided on reports leaves the field out
    assert "hops" not in msgpack.unpackb(wire.packets_to_tx(pk, 0))
    assert_bits(back.table.p, table.p)
    assert_bits(back.table.v, table.v)
    # a sub-selection survives too, and the empty case is Packets.empty()
    sub = wire.tx_to_packets(wire.TxBatch.of([msgs[2], msgs[0]]))
    ref = pk.take(np.array([2, 0]))
    assert sub.table.owner.tolist() == ref.table.owner.tolist()
    assert sub.hops is not None and ref.hops is not None
    assert sub.hops.tolist() == ref.hops.tolist()
    assert wire.tx_to_packets(wire.TxBatch.of([])).size == 0


# ----------------------------------------------------------------------------- keys


def test_keys() -> None:
    assert wire.key_truth(RUN) == f"fdi/{RUN}/truth"
    assert wire.key_sense(RUN, 3) == f"fdi/{RUN}/sense/3"
    assert wire.key_tx_all(RUN) == f"fdi/{RUN}/tx/*"
    assert wire.key_netem_stats(RUN) == f"fdi/{RUN}/netem/stats"
    assert wire.key_ctl(RUN, "start") == f"fdi/{RUN}/ctl/start"
    assert wire.key_alive(RUN, "agent", 4) == f"fdi/{RUN}/alive/agent/4"
    assert wire.key_alive_all(RUN) == f"fdi/{RUN}/alive/**"
    assert wire.key_alive_all(RUN, "agent") == f"fdi/{RUN}/alive/agent/*"
    assert wire.key_run_all(RUN) == f"fdi/{RUN}/**"
    builders = {"sense": wire.key_sense, "tx": wire.key_tx, "rx": wire.key_rx,
                "cmd": wire.key_cmd, "diag": wire.key_diag}
    for kind, f in builders.items():
        assert wire.parse_key(RUN, f(RUN, np.int64(5)), n_robots=N) == (kind, 5)
    assert wire.parse_key(RUN, wire.key_truth(RUN)) == ("truth", None)
    assert wire.parse_key(RUN, wire.key_netem_stats(RUN)) == ("netem_stats", None)
    assert wire.parse_key(RUN, wire.key_ctl(RUN, "stop")) == ("ctl", None)
    assert wire.parse_ctl_key(RUN, wire.key_ctl(RUN, "stop")) == "stop"
    assert wire.parse_key(RUN, wire.key_alive(RUN, "world")) == ("alive", 0)
    assert wire.parse_alive_key(RUN, wire.key_alive(RUN, "agent", 3)) == ("agent", 3)


@pytest.mark.parametrize("key", [
    "", "fdi", f"fdi/{RUN}", f"fdi/{RUN}/", "fdi/other/truth", f"xdi/{RUN}/truth",
    f"fdi/{RUN}/truth/1", f"fdi/{RUN}/sense", f"fdi/{RUN}/sense/", f"fdi/{RUN}/sense/-1",
    f"fdi/{RUN}/sense/01", f"fdi/{RUN}/sense/+1", f"fdi/{RUN}/sense/1 ", f"fdi/{RUN}/sense/*",
    f"fdi/{RUN}/sense/1.0", f"fdi/{RUN}/sense/1/2", f"fdi/{RUN}/bogus/1",
    f"fdi/{RUN}/netem/other", f"fdi/{RUN}/ctl/reboot", f"fdi/{RUN}/alive/agent",
    f"fdi/{RUN}/alive/thief/1", f"fdi/{RUN}/alive/agent/x", f"fdi/{RUN}/sense/٣",
    f"fdi/{RUN}/sense/9999999999",
])
def test_parse_key_rejects_junk(key: str) -> None:
    with pytest.raises(WireError) as e:
        wire.parse_key(RUN, key)
    assert e.value.reason == "key"


def test_key_id_range_and_run_id() -> None:
    with pytest.raises(WireError) as e:
        wire.parse_key(RUN, f"fdi/{RUN}/cmd/6", n_robots=N)
    assert e.value.reason == "id_range"
    for bad in ["", "a/b", "a*", "a b", "x" * 65, "é", None, 3]:
        with pytest.raises(WireError) as e:
            wire.key_truth(bad)  # type: ignore[arg-type]
        assert e.value.reason == "key"
    assert wire.key_truth("x" * 64)
    for bad_id in [-1, True, 1.0, "1"]:
        with pytest.raises(WireError):
            wire.key_sense(RUN, bad_id)  # type: ignore[arg-type]
    with pytest.raises(WireError):
        wire.key_alive(RUN, "thief")
    with pytest.raises(WireError):
        wire.key_ctl(RUN, "reboot")


def test_decode_sample_checks_key_against_body() -> None:
    s = samples()
    payload = wire.encode(s["cmd"])  # robot 1
    kind, i, msg = wire.decode_sample(RUN, wire.key_cmd(RUN, 1), payload, n_robots=N)
    assert (kind, i) == ("cmd", 1) and isinstance(msg, wire.CmdMsg)
    for key in [wire.key_cmd(RUN, 2), wire.key_alive(RUN, "agent", 1), wire.key_tx(RUN, 1)]:
        with pytest.raises(WireError) as e:
            wire.decode_sample(RUN, key, payload, n_robots=N)
        assert e.value.reason in ("key", "kind")
    ctl = wire.encode_ctl("start", 0)
    assert wire.decode_sample(RUN, wire.key_ctl(RUN, "start"), ctl)[0] == "ctl"
    with pytest.raises(WireError) as e:
        wire.decode_sample(RUN, wire.key_ctl(RUN, "stop"), ctl)
    assert e.value.reason == "key"


# ---------------------------------------------------------------- every rejection reason


def good_map(kind: str) -> dict[str, Any]:
    return msgpack.unpackb(wire.encode(samples()[kind]))


def with_(kind: str, **changes: Any) -> bytes:
    m = good_map(kind)
    for k, v in changes.items():
        if v is _DEL:
            del m[k]
        else:
            m[k] = v
    return msgpack.packb(m)


_DEL = object()
NAN = float("nan")

REJECTIONS: list[tuple[str, str, Any]] = [
    ("too_large", "cmd", b"\x00" * (wire.MAX_PAYLOAD + 1)),
    ("msgpack", "cmd", b"\xc1"),
    ("msgpack", "cmd", wire.encode(samples()["cmd"])[:-3]),
    ("msgpack", "cmd", wire.encode(samples()["cmd"]) + b"\x00"),
    ("msgpack", "cmd", b"\x91" * 5000),  # nested too deep
    ("msgpack", "cmd", b"\xdd\xff\xff\xff\xff"),  # huge declared array
    ("msgpack", "cmd", msgpack.packb({1: 2})),  # non-str map key
    ("msgpack", "cmd", b"\xa2\xff\xfe"),  # invalid utf-8
    ("not_map", "cmd", msgpack.packb([1, 2])),
    ("not_map", "cmd", msgpack.packb(None)),
    ("version", "cmd", with_("cmd", v=2)),
    ("version", "cmd", with_("cmd", v=True)),
    ("version", "cmd", with_("cmd", v=_DEL)),
    ("kind", "cmd", with_("cmd", type="diag")),
    ("kind", "cmd", with_("cmd", type=_DEL)),
    ("kind", "bogus", wire.encode(samples()["cmd"])),
    ("field", "cmd", with_("cmd", u=_DEL)),
    ("field", "rx", with_("rx", packets=[{k: v for k, v in good_map("tx").items()
                                          if k != "seq"}])),
    ("type", "cmd", with_("cmd", tick=True)),
    ("type", "cmd", with_("cmd", tick=1.0)),
    ("type", "cmd", with_("cmd", robot=False)),
    ("type", "cmd", with_("cmd", u=[True, 0.0])),
    ("type", "cmd", with_("cmd", u=["1", 0.0])),
    ("type", "cmd", with_("cmd", u={"x": 1})),
    ("type", "cmd", with_("cmd", u=b"\x00" * 16)),
    ("type", "tx", with_("tx", flagged=[1, 0, 1])),
    ("type", "tx", with_("tx", hops=[True, False, False])),
    ("type", "tx", with_("tx", nbr=[0.0, 1, 3])),
    ("type", "ctl", with_("ctl", info={"x": [1]})),
    ("type", "ctl", with_("ctl", info=[1])),
    ("type", "ctl", with_("ctl", name=1)),
    ("type", "cmd", "a str, not bytes"),
    ("shape", "cmd", with_("cmd", u=[0.0])),
    ("shape", "cmd", with_("cmd", u=[0.0, 1.0, 2.0])),
    ("shape", "cmd", with_("cmd", u=[[0.0, 1.0]])),
    ("shape", "truth", with_("truth", p=[[0.0, 1.0, 2.0]] * N)),
    ("shape", "truth", with_("truth", p=[[0.0, 1.0]] * (N - 1), vel=[[0.0, 1.0]] * (N - 1),
                             u=[[0.0, 1.0]] * (N - 1))),  # n != n_robots
    ("shape", "truth", with_("truth", u=[[0.0, 1.0]] * (N - 1))),
    ("shape", "sense", with_("sense", range_m=[1.0])),
    ("shape", "tx", with_("tx", flagged=[True])),
    ("shape", "tx", with_("tx", hops=[1])),
    ("shape", "diag", with_("diag", plr=[0.5])),
    ("shape", "netem_stats", with_("netem_stats", dropped=[1, 2, 3])),
    ("nonfinite", "cmd", with_("cmd", u=[NAN, 0.0])),
    ("nonfinite", "cmd", with_("cmd", u=[float("inf"), 0.0])),
    ("nonfinite", "truth", with_("truth", t=float("-inf"))),
    ("nonfinite", "truth", with_("truth", vel=[[0.0, NAN]] * N)),
    ("field", "tx", with_("tx", vel=_DEL)),
    ("nonfinite", "diag", with_("diag", j_packet=[NAN, 0.0, 0.0])),
    ("nonfinite", "ctl", with_("ctl", info={"x": NAN})),
    ("id_range", "cmd", with_("cmd", robot=N)),
    ("id_range", "cmd", with_("cmd", robot=-1)),
    ("id_range", "diag", with_("diag", alarms=[N])),
    ("id_range", "tx", with_("tx", nbr=[0, 1, 99])),
    ("id_range", "rx", with_("rx", packets=[{**good_map("tx"), "src": N}])),
    ("id_range", "netem_stats", with_("netem_stats", src=[0, -3])),
    ("value", "cmd", with_("cmd", tick=-1)),
    ("value", "cmd", with_("cmd", tick=2**64 - 1)),
    ("value", "tx", with_("tx", seq=-5)),
    ("value", "tx", with_("tx", nbr=[0, 1, 2])),  # src 2 is its own neighbour
    ("value", "tx", with_("tx", hops=[0, 1, 0])),  # row 1 is not flagged
    ("value", "tx", with_("tx", hops=[0, 0, 256])),  # beyond MAX_HOPS
    ("value", "tx", with_("tx", hops=[0, 0, -1])),
    ("value", "sense", with_("sense", range_m=[1.0, -0.5, 2.0])),
    ("value", "sense", with_("sense", target=[0, 1, 3])),  # robot 3 senses itself
    ("value", "diag", with_("diag", mode=[0, 2, 1])),
    ("value", "diag", with_("diag", plr=[0.0, 1.5, 0.0])),
    ("value", "diag", with_("diag", j_sensor=[-0.5, 0.0, 0.0])),
    ("value", "netem_stats", with_("netem_stats", delivered=[-1, 0])),
    ("value", "ctl", with_("ctl", name="reboot")),
    ("value", "ctl", with_("ctl", info={str(i): i for i in range(wire.MAX_INFO + 1)})),
    ("value", "ctl", with_("ctl", info={"s": "x" * (wire.MAX_STR + 1)})),
    ("order", "sense", with_("sense", target=[1, 0, 4])),
    ("order", "tx", with_("tx", nbr=[0, 0, 1])),
]


@pytest.mark.parametrize(("reason", "kind", "payload"), REJECTIONS,
                         ids=[f"{r}-{k}-{i}" for i, (r, k, _) in enumerate(REJECTIONS)])
def test_rejections(reason: str, kind: str, payload: Any) -> None:
    with pytest.raises(WireError) as e:
        wire.decode(kind, payload, n_robots=N)
    assert e.value.reason == reason, str(e.value)


def batch_txs(seed: int) -> list[bytes]:
    """tx payloads of one rx batch: empty tables, applied and hops present or absent,
    and ids that fall across packet boundaries (packet 0's last nbr above packet 1's
    first, the next src among the others' neighbours)."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(int(rng.integers(1, 6))):
        src = int(rng.integers(0, N))
        nbr = np.sort(rng.choice([j for j in range(N) if j != src], size=int(rng.integers(0, N)),
                                 replace=False))
        flagged = rng.random(nbr.size) < 0.5
        hops = np.where(flagged, rng.integers(0, 4, nbr.size), 0) if e % 2 else None
        out.append(wire.encode_tx(src, int(rng.integers(0, 99)), 40, rng_floats(rng, (2,)),
                                  rng_floats(rng, (2,)), nbr, rng_floats(rng, (nbr.size, 2)),
                                  rng_floats(rng, (nbr.size, 2)), flagged,
                                  None if e % 3 == 1 else int(rng.integers(-1, 40)), hops))
    return out


@pytest.mark.parametrize("seed", range(12))
def test_rx_batch_is_its_packets_decoded_alone(seed: int) -> None:
    txs = batch_txs(seed)
    batch = wire.decode_rx(wire.encode_rx_raw(3, 40, txs), n_robots=N).packets
    assert len(batch) == len(txs)
    for got, tx in zip(batch.messages(), txs, strict=True):
        assert_same(got, wire.decode_tx(tx, n_robots=N))
    # the bridge gives what the packets give one by one
    one_by_one = wire.tx_to_packets(wire.TxBatch.of([wire.decode_tx(t, n_robots=N)
                                                     for t in txs]))
    both = wire.tx_to_packets(batch), one_by_one
    for name in ("src", "seq", "tick", "p", "v", "applied"):
        assert_bits(getattr(both[0], name), getattr(both[1], name))
    for name in ("owner", "nbr", "p", "v", "flagged"):
        assert_bits(getattr(both[0].table, name), getattr(both[1].table, name))
    assert (both[0].hops is None) == (both[1].hops is None)
    if both[0].hops is not None:
        assert both[0].hops.tolist() == both[1].hops.tolist()


BAD_TX: list[dict[str, Any]] = [
    {"nbr": [0, 0, 1]}, {"nbr": [0, 1, 2]}, {"nbr": [0, 1, N]}, {"nbr": [0, 1.0, 3]},
    {"nbr_p": [[0.0, 1.0]] * 2}, {"nbr_v": [[0.0, NAN]] * 3}, {"flagged": [1, 0, 1]},
    {"hops": [0, 1, 0]}, {"hops": [0, 0, 256]}, {"applied": 40}, {"applied": -2},
    {"p": [0.0]}, {"vel": [True, 0.0]}, {"src": N}, {"seq": -1}, {"tick": True},
]


@pytest.mark.parametrize("change", BAD_TX, ids=[next(iter(c)) + str(i)
                                                 for i, c in enumerate(BAD_TX)])
def test_a_bad_packet_anywhere_rejects_the_batch_as_it_alone_is(change: dict[str, Any]
                                                                 ) -> None:
    bad = {**good_map("tx"), **change}
    with pytest.raises(WireError) as alone:
        wire.decode("tx", msgpack.packb(bad), n_robots=N)
    good = [wire.encode(sample_tx(0, 3, 1)), wire.encode(sample_tx(5, 2, 2))]
    for at in range(len(good) + 1):
        txs = [*good[:at], msgpack.packb(bad), *good[at:]]
        with pytest.raises(WireError) as e:
            wire.decode_rx(wire.encode_rx_raw(3, 40, txs), n_robots=N)
        assert e.value.reason == alone.value.reason, (at, str(e.value))


def test_every_reason_is_exercised() -> None:
    hit = {r for r, _, _ in REJECTIONS} | {"key"}
    assert hit == set(wire.REASONS)


def test_reject_counter_and_try_decode() -> None:
    c = wire.RejectCounter()
    assert wire.try_decode("cmd", b"\xc1", c) is None
    assert wire.try_decode("cmd", msgpack.packb([]), c) is None
    assert wire.try_decode("cmd", b"\xc1", c) is None
    assert isinstance(wire.try_decode("cmd", wire.encode(samples()["cmd"]), c), wire.CmdMsg)
    assert c.count("msgpack") == 2 and c["not_map"] == 1 and c.count("version") == 0
    assert c.as_dict() == {"msgpack": 2, "not_map": 1}
    assert c.total() == 3 and len(c) == 2 and sorted(c) == ["msgpack", "not_map"]
    c.add("too_large")
    assert c.count("too_large") == 1


def test_encoders_refuse_what_decoders_reject() -> None:
    with pytest.raises(WireError) as e:
        wire.encode_cmd(0, 0, [np.nan, 0.0])
    assert e.value.reason == "nonfinite"
    with pytest.raises(WireError) as e:
        wire.encode_cmd(0, -1, [0.0, 0.0])
    assert e.value.reason == "value"
    with pytest.raises(WireError):
        wire.encode_cmd(True, 0, [0.0, 0.0])  # type: ignore[arg-type]
    with pytest.raises(WireError):
        wire.encode_cmd(0, 0, ["a", "b"])
    with pytest.raises(WireError) as e:
        wire.encode_tx(0, 0, 0, [0, 0], [0, 0], [1], [[0, 0, 0]], [[0, 0]], [False])
    assert e.value.reason == "shape"
    with pytest.raises(WireError):
        wire.encode_tx(0, 0, 0, [0, 0], [0, 0], [1.5], [[0, 0]], [[0, 0]], [False])
    with pytest.raises(WireError):
        wire.encode_ctl("reboot", 0)
    with pytest.raises(WireError) as e:
        wire.encode_truth(0, 0.0, *(np.zeros((60000, 2)),) * 3, [0, 0], [0, 0])
    assert e.value.reason == "too_large"
    with pytest.raises(ValueError):
        wire.decode("cmd", wire.encode(samples()["cmd"]), n_robots=0)


# --------------------------------------------------------------------------- fuzzing

scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
           | st.binary(max_size=8))
objects = st.recursive(
    scalars,
    lambda kids: st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=6), kids,
                                                              max_size=6),
    max_leaves=40,
)
FIELDS = sorted({k for kind in wire.KINDS for k in good_map(kind)})


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(wire.KINDS), data=st.binary(max_size=300))
def test_fuzz_random_bytes(kind: str, data: bytes) -> None:
    try:
        wire.decode(kind, data, n_robots=N)
    except WireError as e:
        assert e.reason in wire.REASONS


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(wire.KINDS), obj=objects)
def test_fuzz_random_objects(kind: str, obj: Any) -> None:
    try:
        wire.decode(kind, msgpack.packb(obj), n_robots=N)
    except WireError as e:
        assert e.reason in wire.REASONS


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(wire.KINDS), changes=st.dictionaries(st.sampled_from(FIELDS),
                                                                 objects, max_size=3),
       drop=st.lists(st.sampled_from(FIELDS), max_size=2))
def test_fuzz_mutated_valid_messages(kind: str, changes: dict[str, Any],
                                     drop: list[str]) -> None:
    m = good_map(kind)
    m.update(changes)
    for k in drop:
        m.pop(k, None)
    try:
        msg = wire.decode(kind, msgpack.packb(m), n_robots=N)
    except WireError as e:
        assert e.reason in wire.REASONS
        return
    # whatever is accepted re-encodes to something that decodes again
    wire.decode(kind, wire.encode(msg), n_robots=N)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(min_size=1, max_size=200), cut=st.integers(min_value=0))
def test_fuzz_truncated_and_spliced(data: bytes, cut: int) -> None:
    good = wire.encode(samples()["rx"])
    k = cut % len(good)
    for payload in (good[:k], good[:k] + data, data + good[k:]):
        try:
            wire.decode("rx", payload, n_robots=N)
        except WireError as e:
            assert e.reason in wire.REASONS


@settings(max_examples=200, deadline=None)
@given(key=st.text(max_size=40) | st.builds(lambda s: f"fdi/{RUN}/" + s, st.text(max_size=20)))
def test_fuzz_parse_key(key: str) -> None:
    try:
        kind, i = wire.parse_key(RUN, key, n_robots=N)
    except WireError as e:
        assert e.reason in ("key", "id_range")
        return
    assert kind in (*wire.KINDS, "alive")
    assert i is None or i >= 0


@settings(max_examples=100, deadline=None)
@given(x=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=2, max_size=2))
def test_fuzz_floats_bit_exact(x: list[float]) -> None:
    back = wire.decode_cmd(wire.encode_cmd(0, 0, np.array(x)))
    assert bits(back.u) == bits(x)
