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


def test_the_fast_path_is_built() -> None:
    assert codec._fast is not None


def test_valid_payloads_decode_the_same_and_take_the_fast_path(
        payloads: tuple[list[bytes], list[bytes]], monkeypatch: pytest.MonkeyPatch) -> None:
    txs, rxs = payloads
    taken = {"n": 0}
    real = codec._fast.tx_batch

    def counted(*a: object) -> object:
        out = real(*a)
        taken["n"] += out is not None
        return out

    monkeypatch.setattr(codec._fast, "tx_batch", counted, raising=False)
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
    elif choice == 4 and out.get("nbr"):
        out["nbr"][0] = out["src"]
    elif choice == 5:
        out["applied"] = int(rng.integers(-3, out["tick"] + 3)) if rng.random() < 0.8 else 1.0
    elif choice == 6 and out.get("nbr"):
        m = len(out["nbr"])
        out["hops"] = [int(h) for h in rng.integers(0, 3, size=m)]
        if rng.random() < 0.3:
            out["hops"][0] = 300
    elif choice == 7 and isinstance(out.get("p"), list):
        out["p"] = [1, 2]  # ints where floats go: the reference converts, the fast path declines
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
