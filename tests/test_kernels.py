"""The compiled kernels of fdi.core held to the numpy paths they replace, bit for bit.

Each test runs the same sequence of calls through an object with the kernels and a twin
with them switched off (``compiled = None`` in the module), and compares every array of
state and every result by its bits. The law's and the tracker's kernels are held the same
way in test_flocking.py and test_sensing.py.
"""

from __future__ import annotations

import numpy as np
import pytest

import fdi.core.residuals as residuals
from fdi.core.kernels import COMPILED
from fdi.core.residuals import ENERGY_TAU, ConsecutiveResidual, WindowBank, WindowParams


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype == np.float64:
        return bool(np.array_equal(a.view(np.int64), b.view(np.int64)))
    return bool(np.array_equal(a, b))


def count_calls(monkeypatch: pytest.MonkeyPatch, kernels: object, name: str
                ) -> dict[str, int]:
    """Count the calls of the kernel ``name`` of the module ``kernels`` (and, under
    "done", those that returned something true)."""
    calls = {"n": 0, "done": 0}
    real = getattr(kernels, name)

    def counted(*a: object) -> object:
        out = real(*a)
        calls["n"] += 1
        calls["done"] += bool(out)
        return out

    monkeypatch.setattr(kernels, name, counted, raising=False)
    return calls


@pytest.fixture(autouse=True)
def _kernels_built() -> None:
    assert COMPILED, "fdi.core._kernels is not built: install with a C compiler (README)"




def test_window_bank_kernels_are_the_numpy_bank(monkeypatch: pytest.MonkeyPatch) -> None:
    """push and evaluate_known over 400 ticks: links appearing and leaving, holes, NaN
    residuals, cleared rows, windows that empty; every evaluation on a superset of the
    links (unknown ones -1)."""
    rng = np.random.default_rng(21)
    params = WindowParams(window=7, min_fill=0.5)
    fast, ref = WindowBank(params), WindowBank(params)
    pushes = count_calls(monkeypatch, residuals.compiled, "window_push")
    evaluations_done = count_calls(monkeypatch, residuals.compiled, "window_evaluate")
    universe = np.arange(12, dtype=np.int64) * 7 + 3
    evaluations = ("mean", "energy", ENERGY_TAU)
    for k in range(400):
        keys = np.sort(rng.choice(universe, size=int(rng.integers(0, 10)), replace=False))
        present = rng.random(keys.size) < (0.2 if k % 50 < 10 else 0.8)
        r = rng.normal(0.0, 2.0, (keys.size, 2))
        if keys.size and k % 37 == 0:
            r[0, 1] = np.nan
        query = np.sort(rng.choice(universe, size=8, replace=False))
        clear = rng.random(keys.size) < 0.03
        outs = []
        for bank, kernel in ((fast, True), (ref, False)):
            with monkeypatch.context() as m:
                if not kernel:
                    m.setattr(residuals, "compiled", None)
                bank.align(keys)
                bank.push(k, present, r)
                if np.count_nonzero(clear):
                    bank.clear(clear.nonzero()[0])
                if bank.keys.size:
                    from fdi.core.keyed import align

                    outs.append(bank.evaluate_known(*align(bank.keys, query), evaluations))
        for name in ("buf", "has", "sum", "sumsq", "count"):
            assert same_bits(getattr(fast, name), getattr(ref, name)), (k, name)
        if outs:
            for a, b in zip(*outs, strict=True):
                assert same_bits(a, b), k
    assert pushes["n"] == 400 and evaluations_done["n"] > 300


@pytest.mark.parametrize("depth", [1, 3])
@pytest.mark.parametrize("with_applied", [False, True])
def test_consecutive_residual_kernel_is_the_numpy_generator(
        depth: int, with_applied: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """update over 300 ticks: runs of unchanged links (the kernel's case) between link
    sets that change, applied ticks on time, held, too old and unknown (-1), and model
    inputs that are NaN (holes)."""
    rng = np.random.default_rng(5 + depth)
    fast = ConsecutiveResidual(0.01, horizon=5, depth=depth)
    ref = ConsecutiveResidual(0.01, horizon=5, depth=depth)
    used = count_calls(monkeypatch, residuals.compiled, "residual_step")
    links = np.array([4, 9, 17], dtype=np.int64)
    for k in range(1, 300):
        if k % 60 == 0:
            links = np.sort(rng.choice(np.arange(30, dtype=np.int64), size=4, replace=False))
        if k % 45 == 0:
            continue  # a tick without a call: no link is consecutive at the next
        # A link missing for a tick stays kept, stale: at the next tick the link set is
        # unchanged and that link's last state is not of the tick before.
        keys = links[1:] if k % 17 == 0 else links
        v = rng.normal(0.0, 3.0, (keys.size, 2))
        u = rng.normal(0.0, 3.0, (keys.size, 2))
        if k % 23 == 0:
            u[-1] = np.nan
        applied = None
        if with_applied:
            applied = k - 1 - rng.choice([0, 0, 0, 1, 2, 5], size=keys.size)
            applied[rng.random(keys.size) < 0.05] = -1
        results = []
        for gen, kernel in ((fast, True), (ref, False)):
            with monkeypatch.context() as m:
                if not kernel:
                    m.setattr(residuals, "compiled", None)
                results.append(gen.update(keys, k, v, u, applied))
        (p1, r1), (p2, r2) = results
        assert same_bits(p1, p2) and same_bits(r1, r2), k
        for name in ("keys", "tick", "v", "u", "u_tick"):
            assert same_bits(getattr(fast, name), getattr(ref, name)), (k, name)
    assert used["n"] > 150


def test_the_sensor_model_kernel_is_the_numpy_sensor_model(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Single-robot groups through a run with two stops and loss: at every tick each
    robot's sensor model is computed both ways, with the kernel and with the numpy path,
    and the two agree to the bit (flagged neighbours, neighbours avoided on reports,
    holes and the robot's own busy ticks included)."""
    import fdi.agent.agent as agent
    from fdi.agent.agent import AgentGroup
    from fdi.core.faults import parse_fault
    from fdi.core.packets import Inbox
    from fdi.netem.relay import Relay
    from fdi.scenario import RunConfig
    from fdi.world.world import World

    cfg = RunConfig(n=8, seed=3, duration=3.0, init_side=25.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("1:stop@0.8"), parse_fault("5:stop@1.2")))
    w = World(cfg.world_params())
    flock = AgentGroup(np.arange(cfg.n), cfg.agent_params())
    relay = Relay(cfg.loss_model(), cfg.flock.r)
    singles = [AgentGroup([i], cfg.agent_params()) for i in range(cfg.n)]
    seen = {"rows": 0, "flagged": 0, "reported": 0, "holes": 0}
    reference = AgentGroup._sensor_model
    kernel = count_calls(monkeypatch, agent.compiled, "sensor_table")

    def both(self: AgentGroup, k: int, obs, tracks, flagged):  # type: ignore[no-untyped-def]
        keys, u = reference(self, k, obs, tracks, flagged)
        with monkeypatch.context() as m:
            m.setattr(agent, "compiled", None)
            keys_ref, u_ref = reference(self, k, obs, tracks, flagged)
        assert same_bits(keys, keys_ref) and same_bits(u, u_ref), (int(self.ids[0]), k)
        seen["rows"] += keys.size
        seen["flagged"] += int(np.count_nonzero(flagged))
        seen["reported"] += int(self.standdown.passed_on.size > 0)
        seen["holes"] += int(np.count_nonzero(np.isnan(u[:, 0])))
        return keys, u

    monkeypatch.setattr(AgentGroup, "_sensor_model", both)
    inbox = Inbox.empty()
    for _ in range(cfg.ticks):
        obs = w.observe()
        everyone = flock.act(obs, inbox)
        for i in range(cfg.n):
            mine = Inbox.for_one(i, inbox.packets.take(inbox.pkt[inbox.dst == i]))
            singles[i].act(obs.for_robots([i]), mine)
        inbox = relay.deliver(everyone.packets, w.p, w.t).inbox
        w.step(everyone.u)
    assert min(seen.values()) > 0 and kernel["n"] > 0, (seen, kernel)


@pytest.mark.parametrize("adaptive_last", [False, True])
def test_the_link_alarm_kernel_is_the_judge_s_numpy_tests(adaptive_last: bool) -> None:
    """``link_alarms`` against ``AgentGroup._over`` over the same tests: invalid (-1) and
    NaN evaluations, evaluations at their thresholds, unarmed sensor mode, infinite
    (unset) thresholds, and the adaptive last test."""
    from fdi.agent.agent import AgentGroup
    from fdi.core.kernels import compiled

    rng = np.random.default_rng(13)
    for _ in range(200):
        E, L = int(rng.integers(1, 4)), int(rng.integers(0, 12))
        th = rng.choice([0.5, 1.0, 2.0, np.inf], size=(E, 2))
        jp = rng.choice([-1.0, np.nan, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0], size=(E, L))
        js = rng.choice([-1.0, np.nan, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0], size=(E, L))
        is_packet, armed = rng.random(L) < 0.5, rng.random(L) < 0.7
        tests = [(is_packet, jp[e], js[e], th[e, 0], th[e, 1]) for e in range(E)]
        if adaptive_last:
            tests[-1] = (is_packet | (jp[-1] > th[-1, 0]), *tests[-1][1:])
        want = AgentGroup._over(*tests[0], armed)
        for test in tests[1:]:
            want |= AgentGroup._over(*test, armed)
        got = np.empty(L, dtype=bool)
        compiled.link_alarms(jp, js, is_packet, armed, th, adaptive_last, got)
        assert np.array_equal(got, want)


def _random_packets(rng: np.random.Generator, n_robots: int, size: int):  # type: ignore[no-untyped-def]
    from fdi.core.control import Table
    from fdi.core.packets import Packets

    src = rng.integers(0, n_robots, size=size)
    rows = rng.integers(0, 4, size=size)
    owner = np.repeat(np.arange(size), rows)
    p, v = rng.normal(size=(size, 2)), rng.normal(size=(size, 2))
    tp, tv = rng.normal(size=(owner.size, 2)), rng.normal(size=(owner.size, 2))
    for arr in (p, v, tp, tv):
        if arr.size:
            bad = rng.random(arr.shape[0]) < 0.05
            arr[bad, int(rng.integers(0, 2))] = rng.choice([np.nan, np.inf, -np.inf])
    table = Table(owner, rng.integers(0, n_robots, size=owner.size), tp, tv,
                  rng.random(owner.size) < 0.2)
    return Packets(src, rng.integers(0, 50, size=size), rng.integers(5, 12, size=size), p, v,
                   table, rng.integers(-1, 10, size=size))


def test_the_usable_deliveries_kernel_is_the_numpy_path(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    """``AgentGroup._usable`` with and without its kernel on hostile inboxes: deliveries
    to other robots, a robot's own packets, non-finite states and table rows, packets
    from the future, several packets of one link, in and out of link order; the same
    deliveries kept and the same rejects counted."""
    import fdi.agent.agent as agent
    from fdi.agent.agent import AgentGroup
    from fdi.core.packets import Inbox
    from fdi.scenario import RunConfig

    rng = np.random.default_rng(17)
    params = RunConfig(n=6).agent_params()
    for case in range(300):
        ids = np.sort(rng.choice(6, size=int(rng.integers(1, 3)), replace=False))
        fast, ref = AgentGroup(ids, params), AgentGroup(ids, params)
        packets = _random_packets(rng, 6, int(rng.integers(0, 10)))
        d = int(rng.integers(0, 12)) if packets.size else 0
        pkt = rng.integers(0, max(packets.size, 1), size=d)
        dst = rng.choice(np.concatenate([ids, ids, [int(rng.integers(0, 7))]]), size=d)
        if case % 3 == 0 and d:  # an rx batch: one robot, packets in link order
            pkt = np.unique(pkt)
            dst = np.full(pkt.size, ids[0])
        inbox = Inbox(packets, dst.astype(np.intp), pkt.astype(np.intp))
        got = fast._usable(inbox, 10)
        with monkeypatch.context() as m:
            m.setattr(agent, "compiled", None)
            want = ref._usable(inbox, 10)
        assert all(np.array_equal(a, b) and a.dtype == b.dtype
                   for a, b in zip(got, want, strict=True)), case
        assert fast.rejected == ref.rejected and list(fast.rejected) == list(ref.rejected)


def test_the_seq_counter_kernel_is_the_numpy_counter(monkeypatch: pytest.MonkeyPatch) -> None:
    """``SeqCounter`` fed the same packets with and without its kernel: new links, late
    and duplicate seqs, gaps, rows that grow, windows closed now and then."""
    import fdi.core.seqcount as seqcount
    from fdi.core.seqcount import SeqCounter

    rng = np.random.default_rng(23)
    fast, ref = SeqCounter(capacity=4), SeqCounter(capacity=4)
    used = count_calls(monkeypatch, seqcount.compiled, "seq_take")
    seq = np.zeros(12, dtype=np.int64)
    for k in range(600):
        links = np.sort(rng.choice(12 if k > 100 else 6, size=int(rng.integers(0, 6)),
                                   replace=False)).astype(np.int64)
        seq[links] += rng.choice([1, 1, 1, 2, 0, -3], size=links.size)
        keys = links * (1 << 32) + 7
        for counter, kernel in ((fast, True), (ref, False)):
            with monkeypatch.context() as m:
                if not kernel:
                    m.setattr(seqcount, "compiled", None)
                counter.on_packets(keys, seq[links])
        if k % 9 == 0:
            for a, b in zip(fast.close_window(), ref.close_window(), strict=True):
                assert np.array_equal(a, b), k
        for name in ("keys", "_base", "_top", "_debt", "_got", "_n_got"):
            assert np.array_equal(getattr(fast, name), getattr(ref, name)), (k, name)
    assert used["done"] > 300


def test_the_key_kernels_are_the_numpy_key_functions(monkeypatch: pytest.MonkeyPatch) -> None:
    """``align``, ``contains``, ``same_keys``, ``increasing``, ``union_keys`` and
    ``pair_keys`` with their kernels against the numpy paths: sorted and unsorted keys,
    duplicates, empty arrays, keys that wrap int64, other dtypes and lists (which take
    the numpy path)."""
    import fdi.core.keyed as keyed

    rng = np.random.default_rng(43)
    kernel = count_calls(monkeypatch, keyed.compiled, "key_search")
    for trial in range(2000):
        n, m = int(rng.integers(0, 12)), int(rng.integers(0, 12))
        pool = rng.integers(-(2**62), 2**62, size=20) if trial % 5 == 0 else np.arange(20)
        a = np.sort(rng.choice(pool, size=n)).astype(np.int64)
        b = rng.choice(pool, size=m).astype(np.int64)
        if trial % 2:
            b = np.sort(b)
        if trial % 7 == 0:
            b = a.copy()
        other = [b.astype(np.int32), b.tolist(), b.astype(float)][trial % 3]
        calls = [("align", (a, b)), ("contains", (a, b)), ("same_keys", (a, b)),
                 ("same_keys", (a, other)), ("increasing", (b,)), ("increasing", (other,)),
                 ("union_keys", (a, b)), ("pair_keys", (b, b[::-1])),
                 ("pair_keys", (other, b)), ("pair_keys", (a[:1], a[:1] + 2**40))]
        for name, args in calls:
            if name in ("increasing", "same_keys") and isinstance(args[-1], list):
                continue  # not arrays: both paths refuse them alike (AttributeError)
            got = getattr(keyed, name)(*args)
            with monkeypatch.context() as m_:
                m_.setattr(keyed, "compiled", None)
                want = getattr(keyed, name)(*args)
            for g, w in zip(got if isinstance(got, tuple) else (got,),
                            want if isinstance(want, tuple) else (want,), strict=True):
                if isinstance(w, np.ndarray):
                    assert isinstance(g, np.ndarray) and g.dtype == w.dtype, (trial, name)
                    assert g.shape == w.shape and np.array_equal(g, w), (trial, name)
                else:  # a truth value: numpy's path gives np.bool_, the kernel bool
                    assert bool(g) == bool(w), (trial, name)
    assert kernel["n"] > 1000


def _isolating_case(rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """A random table with a flagged row for ``robot_command``: owners heading into
    zones at the flock's speed, flagged robots at rest and moving, crowded
    neighbourhoods (the barrier squeezed or infeasible) and the degenerate rows (a
    flagged robot on its owner, a robot at rest, the leader on a robot)."""
    from fdi.core.control import Table

    q = int(rng.integers(1, 4))
    own_p = rng.uniform(-5.0, 5.0, size=(q, 2))
    heading = rng.uniform(-np.pi, np.pi, size=q)
    speed = rng.choice([0.0, 2.0, 16.0, rng.uniform(0.0, 20.0)], size=q)
    own_v = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)
    counts = rng.integers(1, 9, size=q)
    owner = np.repeat(np.arange(q), counts)
    m = owner.size
    dist = rng.choice([0.0, 3.0, 5.5, 6.2, 8.4, rng.uniform(0.0, 14.0)], size=m)
    ang = heading[owner] + rng.normal(0.0, 0.6, size=m)
    p = own_p[owner] + np.stack([dist * np.cos(ang), dist * np.sin(ang)], axis=1)
    v = own_v[owner] + rng.normal(0.0, 1.0, size=(m, 2))
    flagged = rng.random(m) < 0.35
    flagged[int(rng.integers(0, m))] = True
    at_rest = flagged & (rng.random(m) < 0.5)
    v[at_rest] = rng.choice([0.0, 1.0, 2.0]) * rng.normal(size=(int(at_rest.sum()), 2)) / 3
    leader_p = own_p[0].copy() if rng.random() < 0.1 else rng.uniform(-60.0, 60.0, size=2)
    leader_v = rng.choice([0.0, 16.0]) * np.array([np.cos(rng.uniform(0, 6.3)), 0.6])
    return own_p, own_v, Table(owner, owner * 10 + 1, p, v, flagged), leader_p, leader_v


def test_the_isolating_command_kernel_is_the_numpy_path(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """``robot_command`` on tables with a flagged row, with ``robot_command_isolating``
    and with the numpy path (``ISOLATING_COMPILED`` off): the same bits, over cases that
    reach every branch: the override (eqs. 25-29) on and off, the push of a moving
    flagged robot, the barrier met, squeezed and infeasible."""
    import fdi.core.barrier as barrier
    import fdi.core.control as control
    import fdi.core.isolation as isolation
    from fdi.core.control import ControlParams

    assert control.ISOLATING_COMPILED
    seen = {"override": 0, "push": 0, "filtered": 0, "infeasible": 0}
    halfplanes, override = barrier.closest_in_halfplanes, isolation.isolation_velocity

    def counted_halfplanes(u_nom, owner, a, b, n_owners):  # type: ignore[no-untyped-def]
        u, feasible = halfplanes(u_nom, owner, a, b, n_owners)
        seen["filtered"] += int(not np.array_equal(u, u_nom))
        seen["infeasible"] += int(np.count_nonzero(~feasible))
        return u, feasible

    def counted_override(*a, **kw):  # type: ignore[no-untyped-def]
        active, v_new = override(*a, **kw)
        seen["override"] += int(np.count_nonzero(active))
        return active, v_new

    monkeypatch.setattr(control, "closest_in_halfplanes", counted_halfplanes)
    monkeypatch.setattr(control, "isolation_velocity", counted_override)
    rng = np.random.default_rng(23)
    for dt in (0.01, 0.05):
        params = ControlParams(dt=dt)
        for case in range(1500):
            own_p, own_v, table, lp, lv = _isolating_case(rng)
            got = control.robot_command(own_p, own_v, table, lp, lv, params)
            with monkeypatch.context() as m:
                m.setattr(control, "ISOLATING_COMPILED", False)
                want = control.robot_command(own_p, own_v, table, lp, lv, params)
            assert same_bits(got, want), (dt, case, got, want)
            moving = table.flagged & (np.hypot(*table.v.T) >= params.isolation.closing_mps)
            seen["push"] += int(np.count_nonzero(moving))
    assert min(seen.values()) > 20, seen


@pytest.mark.parametrize("built", [True, False], ids=["kernel", "no kernels"])
def test_the_isolation_angles_are_the_c_librarys(monkeypatch: pytest.MonkeyPatch,
                                                  built: bool) -> None:
    """``isolation.arctan2`` and ``arcsin`` give ``math.atan2`` and ``math.asin``'s bits
    on strided columns (what the compiled isolating command calls), with the kernels and
    without them (an install with no C compiler, as the container image), numpy's to 1
    ulp, and numpy's NaN where numpy has one."""
    import math

    import fdi.core.isolation as isolation
    from fdi.core.isolation import arcsin, arctan2

    if not built:
        monkeypatch.setattr(isolation, "compiled", None)

    rng = np.random.default_rng(5)
    xy = np.concatenate([rng.normal(scale=20.0, size=(400, 2)),
                         [[0.0, 0.0], [-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0], [np.inf, 1.0],
                          [1.0, -np.inf], [np.nan, 1.0], [1.0, np.nan]]])
    got = arctan2(xy[:, 1], xy[:, 0])
    want = [math.atan2(b, a) for a, b in xy.tolist()]
    assert np.array_equal(got.view(np.int64), np.array(want).view(np.int64))
    assert np.allclose(got, np.arctan2(xy[:, 1], xy[:, 0]), rtol=3e-16, atol=0.0,
                       equal_nan=True)
    s = np.concatenate([rng.uniform(-1.0, 1.0, 400), [-1.0, 1.0, 0.0, -0.0]])
    assert np.array_equal(arcsin(s).view(np.int64),
                          np.array([math.asin(v) for v in s.tolist()]).view(np.int64))
    assert np.allclose(arcsin(s), np.arcsin(s), rtol=3e-16, atol=0.0)
    with np.errstate(invalid="ignore"):
        outside = np.array([1.5, -2.0, np.nan, np.inf])
        assert np.isnan(arcsin(outside)).all() and np.isnan(np.arcsin(outside)).all()


def test_the_isolating_command_kernel_refuses_bad_tables(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """Out-of-range owners and a flagged column that is not bool are refused with a
    clear error, not read out of bounds; rows not sorted by owner are left to the numpy
    path, which ``robot_command`` then takes."""
    import fdi.core.control as control
    from fdi.core.control import ControlParams, Table, isolation_consts
    from fdi.core.kernels import compiled

    params = ControlParams()
    good = [np.array([0, 1]), np.zeros((2, 2)), np.zeros((2, 2)), np.array([True, False]),
            np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.empty((2, 2)),
            params.flock.kernel_consts, isolation_consts(params)]
    assert compiled.robot_command_isolating(*good) is True
    unsorted = list(good)
    unsorted[0], unsorted[8] = np.array([1, 0]), np.full((2, 2), 7.0)
    assert compiled.robot_command_isolating(*unsorted) is False
    assert np.all(unsorted[8] == 7.0)
    own_p, own_v = np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[16.0, 0.0], [16.0, 0.0]])
    table = Table(np.array([1, 0]), np.array([0, 1]), np.array([[0.0, 0.0], [5.0, 0.5]]),
                  np.zeros((2, 2)), np.array([False, True]))
    got = control.robot_command(own_p, own_v, table, [0.0, 0.0], [16.0, 0.0], params)
    with monkeypatch.context() as m:
        m.setattr(control, "ISOLATING_COMPILED", False)
        want = control.robot_command(own_p, own_v, table, [0.0, 0.0], [16.0, 0.0], params)
    assert same_bits(got, want)
    for i, bad in ((0, np.array([0, 2])), (3, np.array([1, 0])),
                   (1, np.zeros((3, 2))), (10, isolation_consts(params)[:-1])):
        args = list(good)
        args[i] = bad
        with pytest.raises((ValueError, TypeError)):
            compiled.robot_command_isolating(*args)
