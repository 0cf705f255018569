"""Sensor model statistics and the relative-state tracker."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.agent.agent import AgentGroup
from fdi.core.sensing import NoiseParams, _uniforms_f32, sense, standard_normals
from fdi.core.tracking import RelativeTracker, reading_variance
from fdi.scenario import RunConfig
from fdi.sim import Simulator


def test_readings_cover_exactly_the_sensing_range_with_stated_noise() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 60, (40, 2))
    v = rng.normal(0, 1, (40, 2))
    noise = NoiseParams()
    errs_r, errs_b, pos = [], [], []
    for _ in range(200):
        obs = sense(0, 0.0, p, v, np.zeros(2), np.zeros(2), 16.8, noise, rng)
        d = p[obs.target] - p[obs.observer]
        true_r = np.hypot(d[:, 0], d[:, 1])
        assert true_r.max() < 16.8
        errs_r.append(obs.range_m - true_r)
        errs_b.append(np.angle(np.exp(1j * (obs.bearing_rad - np.arctan2(d[:, 1], d[:, 0])))))
        pos.append(obs.own_p - p)
    full = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
    assert obs.observer.size == int(((full < 16.8) & (full > 0)).sum())
    assert abs(np.concatenate(errs_r).std() - 0.02) < 0.001
    assert abs(np.degrees(np.concatenate(errs_b).std()) - 0.5) < 0.02
    assert abs(np.concatenate(pos).std() - 0.02) < 0.001


def test_for_robots_slices_one_robots_view() -> None:
    sim = Simulator(RunConfig())
    obs = sim.world.observe()
    mine = obs.for_robots([4])
    assert np.all(mine.observer == 4)
    np.testing.assert_array_equal(mine.target, obs.target[obs.observer == 4])
    np.testing.assert_array_equal(mine.own_p[0], obs.own_p[4])


def test_agent_alone_computes_the_same_command_as_in_the_group() -> None:
    """A robot's numbers must not depend on which group runs it (sim vs one process)."""
    sim = Simulator(RunConfig(seed=2))
    loners = {i: AgentGroup([i], sim.config.agent_params()) for i in (0, 4, 9)}
    for _ in range(300):
        obs = sim.world.observe()
        out = sim.agents.act(obs)
        for i, agent in loners.items():
            alone = agent.act(obs.for_robots([i]))
            assert np.array_equal(alone.u[0], out.u[i])
        sim.world.step(out.u)


@pytest.mark.slow
def test_tracker_beats_raw_differences_by_a_wide_margin() -> None:
    """Eq. (16)'s raw difference of two readings vs the filter, on a flock in motion."""
    sim = Simulator(RunConfig(seed=0, duration=20.0))
    raw_err, kf_err = [], []
    prev: dict[tuple[int, int], np.ndarray] = {}
    tracker: RelativeTracker = sim.agents.tracker
    for k in range(sim.config.ticks):
        w = sim.world
        obs = w.observe()
        z = obs.relative_positions()
        true_dv = w.v[obs.target] - w.v[obs.observer]
        sim.step()
        if k < 1000:
            prev = {(a, b): zz for a, b, zz in zip(obs.observer, obs.target, z, strict=True)}
            continue
        for row, (a, b) in enumerate(zip(obs.observer, obs.target, strict=True)):
            if (a, b) in prev:
                raw_err.append((z[row] - prev[(a, b)]) / 0.01 - true_dv[row])
        prev = {(a, b): zz for a, b, zz in zip(obs.observer, obs.target, z, strict=True)}
        # tracker rows are the same (observer, target) table, sorted the same way
        kf_err.append(tracker.dv - true_dv)
    raw = np.sqrt(np.mean(np.concatenate(raw_err) ** 2))
    kf = np.sqrt(np.mean(np.concatenate(kf_err) ** 2))
    print(f"relative-velocity RMS error: raw difference {raw:.3f} m/s, filter {kf:.3f} m/s")
    assert raw > 2.0
    # The acceleration-state filter trades a little velocity noise against a
    # constant-velocity model for no lag bias when the flock turns (docs/design.md §5.5).
    assert kf < 0.2
    assert raw / kf > 20


def test_reading_variance_grows_with_range() -> None:
    var = reading_variance(np.array([1.0, 10.0]), 0.02, np.radians(0.5))
    assert var[1] > var[0] > 0.5 * 0.02**2


def test_packed_covariance_prediction_is_f_p_ft_plus_q() -> None:
    from fdi.core.tracking import _PACKED, _predict_covariance

    rng = np.random.default_rng(7)
    T = 0.01
    F = np.array([[1.0, T, T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    mats = [(lambda a: a @ a.T)(rng.normal(size=(3, 3))) for _ in range(20)]  # SPD
    Q = (lambda a: a @ a.T)(rng.normal(size=(3, 3))) * 1e-4
    packed = np.array([[M[a, b] for M in mats] for a, b in _PACKED])
    q = np.array([Q[a, b] for a, b in _PACKED])[:, None]
    got = _predict_covariance(packed, T, q)
    for k, M in enumerate(mats):
        want = F @ M @ F.T + Q
        np.testing.assert_allclose(got[:, k], [want[a, b] for a, b in _PACKED],
                                   rtol=1e-13, atol=1e-15)


def test_tracker_nis_is_calm_on_a_steady_target_and_rises_when_it_stops_dead() -> None:
    """``RelativeTracker.nis`` (the smoothed normalised innovation squared, chi^2 with 2
    degrees of freedom: mean 2) stays near 2 while the target moves as the model
    expects, and jumps far beyond any calm value when the target stops dead at 16 m/s:
    the lag that ``AgentParams.fdi.lag_nis`` turns into sensor-mode holes."""
    rng = np.random.default_rng(3)
    dt, sigma = 0.01, 0.05
    tr = RelativeTracker()
    p, v = np.array([5.0, 0.0]), np.array([16.0, 0.0])  # target; observer at rest at 0
    calm, after = [], []
    for k in range(600):
        if k == 400:
            v = np.zeros(2)
        p = p + dt * v
        z = (p + rng.normal(0.0, sigma, 2))[None]
        tr.update(np.array([0]), np.array([1]), z, np.array([sigma**2]), np.zeros((1, 2)), dt)
        (calm if 100 <= k < 400 else after if 400 <= k < 440 else []).append(tr.nis[0])
    assert 1.0 < float(np.mean(calm)) < 3.0
    assert max(calm) < 6.0
    assert max(after) > 50.0


def test_a_tracker_without_nis_tracks_the_same_and_refuses_to_report_nis() -> None:
    """``with_nis=False`` (an agent without FDI) leaves the state and covariance as they
    are with it, pairs coming and going included."""
    rng = np.random.default_rng(4)
    full, lean = RelativeTracker(), RelativeTracker(with_nis=False)
    for k in range(200):
        target = np.array([1, 2, 3]) if k % 7 else np.array([1, 3, 4])
        z = rng.normal(0.0, 5.0, (3, 2))
        var, acc = np.full(3, 1e-3), rng.normal(0.0, 1.0, (3, 2))
        for tr in (full, lean):
            tr.update(np.zeros(3, dtype=np.intp), target, z, var, acc, 0.01)
        np.testing.assert_array_equal(lean.X, full.X)
        np.testing.assert_array_equal(lean.P, full.P)
        np.testing.assert_array_equal(lean.age, full.age)
    assert full.nis.shape == (3,)
    with pytest.raises(RuntimeError, match="no NIS"):
        _ = lean.nis


def test_standard_normals_are_standard_normal_and_reproducible() -> None:
    """The Box-Muller draws the sensor noise comes from: N(0, 1) by a KS test on 200,000
    draws, independent halves (the cos and sin outputs of one uniform pair are
    uncorrelated), tails capped where float32 uniforms put them, any size, and the same
    numbers for the same seed."""
    from scipy import stats

    z = standard_normals(np.random.default_rng(7), 200_001)
    assert z.shape == (200_001,) and z.dtype == np.float64
    assert stats.kstest(z, "norm").pvalue > 0.01
    half = z.size // 2
    assert abs(np.corrcoef(z[:half], z[half:2 * half])[0, 1]) < 0.01
    assert np.abs(z).max() <= 5.8
    assert np.mean(np.abs(z) > 3.0) == pytest.approx(2 * stats.norm.sf(3.0), rel=0.15)
    again = standard_normals(np.random.default_rng(7), 200_001)
    assert np.array_equal(z, again)
    assert not np.array_equal(z[:1000], standard_normals(np.random.default_rng(8), 1000))
    assert standard_normals(np.random.default_rng(0), 0).shape == (0,)
    assert standard_normals(np.random.default_rng(0), 1).shape == (1,)


def test_fast_float32_uniforms_are_numpys_and_leave_the_stream_where_numpy_would() -> None:
    for seed in range(3):
        fast, ref = np.random.default_rng(seed), np.random.default_rng(seed)
        for size in (0, 2, 1000, 13_400, 7):  # 7: odd, numpy's own path
            np.testing.assert_array_equal(_uniforms_f32(fast, size),
                                          ref.random(size, dtype=np.float32))
            # whatever comes next (another tick's draws, a float64 draw) is the same
            np.testing.assert_array_equal(fast.random(3), ref.random(3))
    # A half output pending (after an odd float32 draw elsewhere) goes to numpy too.
    fast, ref = np.random.default_rng(9), np.random.default_rng(9)
    fast.random(1, dtype=np.float32)
    ref.random(1, dtype=np.float32)
    np.testing.assert_array_equal(_uniforms_f32(fast, 10), ref.random(10, dtype=np.float32))
    # Another bit generator: numpy's path, the same numbers.
    fast, ref = np.random.Generator(np.random.SFC64(1)), np.random.Generator(np.random.SFC64(1))
    np.testing.assert_array_equal(_uniforms_f32(fast, 10), ref.random(10, dtype=np.float32))


@pytest.mark.parametrize("with_nis", [True, False])
def test_the_compiled_tracker_step_is_the_numpy_step_bit_for_bit(
        with_nis: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """``RelativeTracker.update`` on unchanged tracks runs the compiled kernel for a few
    tracks; the numpy path (the kernel switched off) gives the same bits, tick after
    tick, with tracks coming and going, readings at the variance floor and a NaN one."""
    import fdi.core.tracking as tracking
    from fdi.core.kernels import COMPILED

    assert COMPILED
    rng = np.random.default_rng(8)
    fast, ref = RelativeTracker(with_nis=with_nis), RelativeTracker(with_nis=with_nis)
    calls = {"n": 0}
    step = fast._step_compiled

    def counted(*args: np.ndarray) -> None:
        calls["n"] += 1
        step(*args)

    monkeypatch.setattr(fast, "_step_compiled", counted)
    for k in range(300):
        target = np.array([1, 2, 3, 5]) if (k // 40) % 2 else np.array([1, 3, 4, 5])
        observer = np.array([0, 0, 0, 2])
        z = rng.normal(0.0, 5.0, (4, 2))
        var = rng.choice([1e-3, 0.0, 0.5], size=4)
        if k == 150:
            var[2] = np.nan
        acc = rng.normal(0.0, 1.0, (4, 2))
        fast.update(observer, target, z, var, acc, 0.01)
        with monkeypatch.context() as m:
            m.setattr(tracking, "compiled", None)
            ref.update(observer, target, z, var, acc, 0.01)
        for name in ("X", "P", "age", "keys"):
            a, b = getattr(fast, name), getattr(ref, name)
            assert np.array_equal(a.view(np.int64), b.view(np.int64)) if a.dtype == float \
                else np.array_equal(a, b), (k, name)
        if with_nis:
            assert np.array_equal(fast.nis.view(np.int64), ref.nis.view(np.int64)), k
    assert calls["n"] > 250  # the kernel did the unchanged ticks
