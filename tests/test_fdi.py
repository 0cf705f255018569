"""The FDI scheme in the pure agent: residual generators, windows, detection, alarms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.agent.params import FDIParams
from fdi.campaign import faulty_robot, run_trial, warm_start
from fdi.core.residuals import ENERGY_TAU, ConsecutiveResidual, WindowBank, WindowParams
from fdi.core.sensing import NoiseParams
from fdi.scenario import RunConfig
from fdi.sim import Simulator

SEEDS = range(5)


# --------------------------------------------------------------------------- residuals
def test_consecutive_residual_only_across_consecutive_ticks() -> None:
    gen = ConsecutiveResidual(dt=0.1)
    keys = np.array([1, 2], dtype=np.int64)
    v0 = np.array([[0.0, 0.0], [1.0, 0.0]])
    u = np.array([[1.0, 0.0], [0.0, 0.0]])
    present, r = gen.update(keys, 10, v0, u)
    assert not present.any()  # nothing before: no residual
    # tick 11: link 1 consistent with u = (1, 0); link 2 missing (a lost packet)
    present, r = gen.update(keys[:1], 11, v0[:1] + np.array([[0.1, 0.0]]), u[:1])
    assert present.tolist() == [True, False]
    np.testing.assert_allclose(r[0], 0.0, atol=1e-12)
    # tick 12: link 2 again, but its last state is from tick 10: a gap, no residual
    present, r = gen.update(keys, 12, np.array([[0.2, 0.0], [1.0, 0.0]]), u)
    assert present.tolist() == [True, False]
    assert np.all(r[~present] == 0.0)


class AlwaysMerged(ConsecutiveResidual):
    """The generator without its fast path for an unchanged set of links."""

    def _unchanged(self, keys: np.ndarray) -> bool:
        return False


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sets(st.integers(0, 5), max_size=6), st.booleans(),
                          st.integers(0, 3)), min_size=1, max_size=30),
       st.integers(0, 2**32 - 1))
def test_consecutive_residual_fast_path_equals_the_merge(
        calls: list[tuple[set[int], bool, int]], seed: int) -> None:
    rng = np.random.default_rng(seed)
    fast, ref = ConsecutiveResidual(dt=0.1, horizon=4, depth=2), AlwaysMerged(
        dt=0.1, horizon=4, depth=2)
    tick, prev = 0, np.zeros(0, dtype=np.int64)
    for links, repeat, step in calls:
        keys = prev if repeat else np.array(sorted(links), dtype=np.int64)
        tick += step + 1
        v, u = rng.normal(size=(keys.size, 2)), rng.normal(size=(keys.size, 2))
        applied = tick - 1 - rng.integers(0, 3, size=keys.size)
        got, want = fast.update(keys, tick, v, u, applied), ref.update(keys, tick, v, u, applied)
        for a, b in zip(got, want, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        for name in ("keys", "tick", "v", "u", "u_tick"):
            assert np.array_equal(getattr(fast, name), getattr(ref, name))
        prev = fast.keys


def test_window_mean_cancels_noise_the_energy_keeps() -> None:
    rng = np.random.default_rng(0)
    bank = WindowBank(WindowParams(window=100))
    bank.align(np.array([7], dtype=np.int64))
    for k in range(300):
        bank.push(k, np.array([True]), rng.normal(0, 3.0, size=(1, 2)))
    jm, vm = bank.evaluate("mean")
    je, _ = bank.evaluate("energy")
    assert vm[0]
    assert jm[0] < 1.5 < 3.0 < je[0]


def test_window_needs_min_fill() -> None:
    bank = WindowBank(WindowParams(window=10, min_fill=0.5))
    bank.align(np.array([1], dtype=np.int64))
    for k in range(4):
        bank.push(k, np.array([True]), np.ones((1, 2)))
    assert not bank.evaluate("mean")[1][0]
    bank.push(4, np.array([True]), np.ones((1, 2)))
    assert bank.evaluate("mean")[1][0]


def test_energy_tau_is_eq9_over_the_whole_window_and_bounds_every_filling() -> None:
    """Eq. (9) as written divides by tau: holes count zero, so the value is valid from
    the first sample, never exceeds the min_fill evaluation of the same samples, and no
    filling of the holes brings the energy below it."""
    rng = np.random.default_rng(3)
    params = WindowParams(window=20, min_fill=0.5)
    bank = WindowBank(params)
    bank.align(np.array([4], dtype=np.int64))
    assert not bank.evaluate("energy_tau")[1][0]
    r = rng.normal(0, 2.0, size=(20, 2))
    for k in range(4):
        bank.push(k, np.array([True]), r[k:k + 1])
    j_tau, valid = bank.evaluate("energy_tau")
    assert valid[0] and not bank.evaluate("energy")[1][0]
    assert j_tau[0] == pytest.approx(np.sqrt((r[:4] ** 2).sum() / 20), rel=1e-12)
    for k in range(4, 20):  # fill the holes, at random sizes
        bank.push(k, np.array([True]), r[k:k + 1] * rng.uniform(0, 3))
        j_e, v_e = bank.evaluate("energy")
        if v_e[0]:
            assert j_e[0] >= j_tau[0]
    assert bank.evaluate("energy_tau")[0][0] <= bank.evaluate("energy")[0][0]


def test_evaluate_at_is_evaluate_on_the_rows() -> None:
    """``WindowBank.evaluate_at`` gives each evaluation of the whole bank on the rows
    asked for, bit for bit, whatever the rows' fill (the judge reads it this way)."""
    rng = np.random.default_rng(5)
    bank = WindowBank(WindowParams(window=10, min_fill=0.5))
    bank.align(np.arange(6, dtype=np.int64))
    for k in range(14):
        present = rng.random(6) < np.linspace(0.1, 1.0, 6)  # rows filled 10 % ... 100 %
        bank.push(k, present, rng.normal(0, 3.0, size=(6, 2)))
    rows = np.array([5, 0, 3, 3, 1])
    evaluations = ["mean", "energy", ENERGY_TAU]
    got = bank.evaluate_at(rows, evaluations)
    for ev, (j, valid) in zip(evaluations, got, strict=True):
        j_all, valid_all = bank.evaluate(ev)
        assert np.array_equal(valid, valid_all[rows]), ev
        assert j.tobytes() == j_all[rows].tobytes(), ev
    energy_valid = got[1][1]
    assert energy_valid.any() and not energy_valid.all()  # both branches are checked


def test_packet_residual_is_zero_without_noise_and_loss() -> None:
    """Eq. (14) on a healthy robot with perfect packets: zero to 1e-9 at every tick."""
    cfg = RunConfig(duration=6.0, noise=NoiseParams.zero())
    sim = Simulator(cfg)
    worst = 0.0
    samples = 0
    for _ in range(cfg.ticks):
        sim.step()
        j, valid = sim.agents.packet_bank.evaluate("energy")  # RMS of ||r|| over the window
        if valid.any():
            worst = max(worst, float(j[valid].max()))
            samples += int(sim.agents.packet_bank.count.sum())
    assert samples > 10_000
    assert worst < 1e-9, worst


# --------------------------------------------------------------------------- detection
@pytest.fixture(scope="module")
def warm() -> dict[tuple[int, str], tuple[Simulator, int]]:
    return {(seed, leader): warm_start(seed, leader)
            for seed in SEEDS for leader in ("line", "circle:50")}


PACKET_LIMITS = {  # (fault, leader, limit in s): the limits of docs/design.md §5
    "stop": ("line", 0.5),
    "bias=3,0": ("line", 1.5),
    "random=5": ("line", 1.5),
    "stuck": ("circle:50", 1.5),
    "scale=0.3": ("circle:50", 1.5),
}


@pytest.mark.slow
@pytest.mark.parametrize("detect", ["packet", "adaptive"])
@pytest.mark.parametrize("fault", list(PACKET_LIMITS))
def test_fault_detected_in_packet_and_adaptive_mode(warm: dict, fault: str, detect: str
                                                    ) -> None:
    leader, limit = PACKET_LIMITS[fault]
    for seed in SEEDS:
        sim, prefix = warm[(seed, leader)]
        assert prefix == 0
        robot = faulty_robot(sim)
        tr = run_trial(sim, prefix, f"{robot}:{fault}", detect, "combined", horizon_s=limit)
        assert tr.detection_time_s is not None and tr.detection_time_s < limit, tr
        if detect == "packet":
            # Adaptive mode watches links at the edge of radio range (and new ones) by
            # sensor, which can raise false alarms in the agitated flock after an
            # isolation manoeuvre; bench/fdi_campaign.py counts them (docs/design.md §5.1).
            assert tr.false_alarms == [], tr


@pytest.mark.parametrize("seed", [0, 1])
def test_stop_on_a_link_too_lossy_to_fill_a_window_is_flagged_at_once(seed: int) -> None:
    """At 70 % loss a packet residual (two packets in a row) exists on 9 % of ticks, so
    the packet window never reaches min_fill, and before sensor_arm_after_s sensor mode
    raises nothing: a stop at 6 s is flagged on eq. (9) over the whole window, whose
    first samples alone put it over J_th (docs/design.md §5.2)."""
    sim, prefix = warm_start(seed, "line", ("bernoulli:0.7",), onset_s=6.0)
    assert prefix == 0 and sim.world.t < sim.config.detection.sensor_arm_after_s
    tr = run_trial(sim, prefix, f"{faulty_robot(sim)}:stop", "adaptive", "combined",
                   horizon_s=0.5)
    assert tr.detection_time_s is not None and tr.detection_time_s < 0.5, tr
    assert tr.false_alarms == [], tr


@pytest.mark.slow
@pytest.mark.parametrize("detect", ["sensor"])
def test_stop_detected_in_sensor_mode(warm: dict, detect: str) -> None:
    for seed in SEEDS:
        sim, prefix = warm[(seed, "line")]
        tr = run_trial(sim, prefix, f"{faulty_robot(sim)}:stop", detect, "combined",
                       horizon_s=0.5)
        assert tr.detection_time_s is not None and tr.detection_time_s < 0.5, tr


@pytest.mark.slow
def test_stuck_in_straight_cruise_is_seen_later_than_in_a_turn(warm: dict) -> None:
    """A stuck robot in a flock cruising straight commands almost nothing at first; it
    is only seen once it has drifted out of its lattice place and the flock's pull on it
    (its reconstructed command) has grown: later than in a turn, where its missing
    centripetal input shows at once."""
    for seed in SEEDS:
        times = {}
        for leader in ("line", "circle:50"):
            sim, prefix = warm[(seed, leader)]
            tr = run_trial(sim, prefix, f"{faulty_robot(sim)}:stuck", "packet", "combined",
                           horizon_s=3.0)
            times[leader] = tr.detection_time_s
        assert times["circle:50"] is not None and times["circle:50"] < 1.5, times
        assert times["line"] is None or times["line"] > times["circle:50"], times


@pytest.mark.slow
def test_snapshot_trial_equals_a_run_from_scratch(warm: dict) -> None:
    sim, prefix = warm[(0, "line")]
    robot = faulty_robot(sim)
    tr = run_trial(sim, prefix, f"{robot}:bias=3,0", "packet", "combined", horizon_s=1.0)
    onset = sim.world.t
    from fdi.core.faults import parse_fault

    cfg = dataclasses.replace(
        sim.config, faults=(parse_fault(f"{robot}:bias=3,0@{onset:.6f}"),),
        duration=onset + 1.0,
        detection=FDIParams(detect="packet", evaluation="combined"))
    summary = Simulator(cfg).run()
    f = summary["faults"][0]
    assert f["detected"] and tr.detection_time_s is not None
    assert f["detection_time_s"] == pytest.approx(tr.detection_time_s, abs=1e-9)
    assert f["detected_by"] == tr.detected_by


@pytest.mark.slow
def test_link_plr_is_each_robots_own_estimate_every_tick() -> None:
    """The group reads every link's PLR from one table it refreshes when windows close
    and refits run; each value must still be what the robot's own estimator says."""
    from fdi.scenario import apply_overrides

    cfg = apply_overrides(RunConfig(n=15, seed=2, duration=9.0, init_side=60.0),
                          loss=("bernoulli:0.4",))
    sim = Simulator(cfg)
    ag = sim.agents
    checked = 0
    for _ in range(cfg.ticks):
        sim.step()
        out = sim.last
        assert out is not None
        if out.links.owner.size == 0:
            continue
        direct = np.concatenate([
            ag.plr.estimators[int(ag.local_index(np.array([i]))[0])].estimate(np.array([j]))
            for i, j in zip(out.links.owner.tolist(), out.links.nbr.tolist(), strict=True)])
        np.testing.assert_array_equal(out.links.plr, direct)
        checked += int(np.isfinite(direct).sum())
    refits = sum(len(est._mixtures) for est in ag.plr.estimators)
    assert checked > 1000 and refits > 0, (checked, refits)
