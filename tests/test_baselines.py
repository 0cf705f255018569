"""The baselines' own tests: the UIO (fdi.core.uio) and the centralised hinf unit
(fdi.core.hinf), on systems small enough to know the answer, and on a short flock."""

from __future__ import annotations

import copy

import control
import numpy as np
import pytest

from fdi.core.control import ControlParams, Table, robot_command
from fdi.core.flocking import FlockParams
from fdi.core.hinf import (
    CentralFilter,
    HinfParams,
    axis_model,
    isolate,
    riccati_gain,
    structured_residual,
)
from fdi.core.isolation import IsolationParams
from fdi.core.uio import UIO, FlockUIOBank, UIOParams, design_uio

T = 0.05


def double_integrator(n_robots: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of n 1-D double integrators, state (p_1, v_1, p_2, v_2, ...)."""
    a = np.array([[1.0, T], [0.0, 1.0]])
    b = np.array([[T * T], [T]])
    return np.kron(np.eye(n_robots), a), np.kron(np.eye(n_robots), b)


def coupled_pair() -> dict[str, np.ndarray]:
    """Robot 1 follows robot 2 with a spring-damper; robot 2's acceleration is unknown
    (it depends on robots robot 1's observer cannot see); positions are measured."""
    A, B = double_integrator(2)
    k, c = 4.0, 3.0
    K = np.array([[-k, -c, k, c]])  # u_1 = k (p_2 - p_1) + c (v_2 - v_1)
    A = A + B[:, :1] @ K
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    return {"A": A, "B": B, "C": C, "E": B[:, 1:], "Bf": B[:, :1]}


def simulate(sys: dict[str, np.ndarray], steps: int, fault_at: int | None, gain: str
             ) -> tuple[np.ndarray, np.ndarray]:
    """A noiseless run: robot 2 driven by an unknown sinusoid, robot 1 faulty (bias 2)
    from ``fault_at``. Returns the residual norms and the state error norms."""
    design = design_uio(sys["A"], sys["C"], sys["E"], sys["Bf"], gain=gain)
    assert design.exists and design.detectable
    x = np.array([0.0, 1.0, 2.0, 1.0])
    obs = UIO(sys["A"], np.zeros((4, 1)), sys["C"], design, z0=np.zeros(4))
    res, err = [], []
    for k in range(steps):
        y = sys["C"] @ x
        err.append(float(np.linalg.norm(x - obs.estimate(y))))
        res.append(float(np.linalg.norm(obs.step(y, np.zeros(1)))))
        d = 3.0 * np.sin(0.7 * k * T)
        f = 2.0 if fault_at is not None and k >= fault_at else 0.0
        x = sys["A"] @ x + sys["E"][:, 0] * d + sys["Bf"][:, 0] * f
    return np.array(res), np.array(err)


@pytest.mark.parametrize("gain", ["riccati", "deadbeat"])
def test_uio_error_converges_and_residual_is_zero_without_fault(gain: str) -> None:
    sys = coupled_pair()
    res, err = simulate(sys, 400, None, gain)
    assert err[0] > 1.0  # started wrong
    assert err[-50:].max() < 1e-8  # the unknown input is decoupled: the error dies out
    assert res[-50:].max() < 1e-8


@pytest.mark.parametrize("gain", ["riccati", "deadbeat"])
def test_uio_residual_crosses_its_threshold_under_a_fault(gain: str) -> None:
    sys = coupled_pair()
    free, _ = simulate(sys, 400, None, gain)
    threshold = 1e-6  # far above the fault-free residual after convergence (< 1e-8)
    assert free[200:].max() < threshold
    faulty, _ = simulate(sys, 400, 300, gain)
    assert faulty[200:300].max() < threshold
    assert faulty[301:].max() > 100 * threshold
    assert np.flatnonzero(faulty > threshold)[0] <= 302  # within two steps of the onset


def test_rank_pitfall_unknown_input_through_b_blinds_the_residual() -> None:
    """The neighbour's unseen interactions as an unknown input through robot 1's own B
    column (the fault's channel): rank(C [E, B_f]) = rank(C E), T B_f = 0, and the
    residual of a faulty run equals the fault-free one."""
    sys = coupled_pair()
    E_bad = np.hstack([sys["E"], sys["Bf"]])  # everything robot 1 does not see, via B_1
    bad = design_uio(sys["A"], sys["C"], E_bad, sys["Bf"], gain="deadbeat")
    assert bad.rank_ce_bf == bad.rank_ce and not bad.detectable
    assert np.abs(bad.T @ sys["Bf"]).max() < 1e-12
    good = design_uio(sys["A"], sys["C"], sys["E"], sys["Bf"], gain="deadbeat")
    assert good.detectable and np.abs(good.T @ sys["Bf"]).max() > 1e-6
    # numerically: the blind observer's residual is the same with and without the fault
    runs = []
    for fault in (None, 100):
        x = np.array([0.0, 1.0, 2.0, 1.0])
        obs = UIO(sys["A"], np.zeros((4, 1)), sys["C"], bad)
        rs = []
        for k in range(200):
            rs.append(obs.step(sys["C"] @ x, np.zeros(1)))
            f = 2.0 if fault is not None and k >= fault else 0.0
            x = sys["A"] @ x + sys["E"][:, 0] * np.sin(0.7 * k * T) + sys["Bf"][:, 0] * f
        runs.append(np.array(rs))
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-9)


def test_flock_bank_is_the_uio_of_the_linearised_neighbourhood() -> None:
    """One step of FlockUIOBank for observer 0 watching robot 1 (neighbours 0 and 2)
    equals the generic UIO (deadbeat gain) built from the flocking law linearised at the
    estimate, with robot 2's acceleration as the unknown input and positions measured."""
    prm = UIOParams(dt=0.01, min_track_age=0, settle_ticks=0)
    fp = prm.flock
    ctrl = ControlParams(flock=fp, isolation=IsolationParams(), dt=prm.dt, isolate=False)
    lp, lv = np.array([30.0, 0.0]), np.array([16.0, 0.0])
    own = np.array([[0.0, 0.0]])
    y_prev = np.array([[6.8, 0.5], [12.9, 1.7]])  # robots 1, 2 as robot 0 tracks them
    y_now = y_prev + prm.dt * np.array([[15.8, 0.2], [16.3, -0.1]])
    own_v = np.array([[16.0, 0.1]])
    bank = FlockUIOBank(prm)
    obs_ids, tgt = np.array([0, 0]), np.array([1, 2])
    age = np.array([100, 100])
    bank.step(obs_ids, tgt, y_prev, age, np.array([0]), own - prm.dt * own_v, own_v, lp, lv)
    bank.step(obs_ids, tgt, y_now, age, np.array([0]), own, own_v, lp, lv)
    i1 = int(np.flatnonzero(bank.keys % (1 << 32) == 1)[0])
    y_pred_bank, v_hat_bank = bank.y_pred[i1], bank.v_hat[i1]
    v_hat_j = (y_now[0] - y_prev[0]) / prm.dt  # the pair started last tick: a difference

    # the generic UIO on x = (p_1, v_1, p_2, v_2) (2-D), linearised at the estimate
    def u1(x: np.ndarray) -> np.ndarray:
        table = Table(np.array([0, 0]), np.array([0, 2]), np.vstack([own[0], x[4:6]]),
                      np.vstack([own_v[0], x[6:8]]), np.zeros(2, dtype=bool))
        return robot_command(x[0:2], x[2:4], table, lp, lv, ctrl)[0]

    v2 = (y_now[1] - y_prev[1]) / prm.dt
    x0 = np.concatenate([y_now[0], v_hat_j, y_now[1], v2])
    J = np.zeros((2, 8))
    for c in range(8):
        h = np.zeros(8)
        h[c] = 1e-6
        J[:, c] = (u1(x0 + h) - u1(x0 - h)) / 2e-6
    I2 = np.eye(2)
    Ad = np.block([[I2, prm.dt * I2], [0 * I2, I2]])
    Bd = np.vstack([prm.dt**2 * I2, prm.dt * I2])
    A = np.kron(np.eye(2), Ad)
    A[0:4] += Bd @ J
    B1 = np.vstack([Bd, 0 * Bd])
    E = np.vstack([0 * Bd, Bd])
    C = np.kron(np.eye(2), np.hstack([I2, 0 * I2]))
    d = design_uio(A, C, E, B1, gain="deadbeat")
    assert d.exists and d.detectable
    # its state at this tick: z with x^ = z + H y equal to x0, i.e. z = x0 - H y
    y = np.concatenate([y_now[0], y_now[1]])
    u0 = u1(x0) - J @ x0  # the affine part of the linearised law, a known input
    z_next = d.F @ (x0 - d.H @ y) + d.T @ B1 @ u0 + d.K @ y
    # the next estimate of robot 1 (its rows of H are zero: x^_1 = z_1)
    np.testing.assert_allclose(z_next[0:2], y_pred_bank, atol=1e-9)
    np.testing.assert_allclose(z_next[2:4], v_hat_bank, atol=1e-7)


def test_flock_bank_counts_a_pair_whose_neighbourhood_it_cannot_see() -> None:
    prm = UIOParams(dt=0.01, min_track_age=50, settle_ticks=0)
    bank = FlockUIOBank(prm)
    lp, lv = np.array([30.0, 0.0]), np.array([16.0, 0.0])
    own, own_v = np.zeros((1, 2)), np.array([[16.0, 0.0]])
    y = np.array([[6.0, 0.0], [12.0, 0.5]])
    for age in (np.array([100, 10]), np.array([101, 11])):  # robot 2: a young track
        bank.step(np.array([0, 0]), np.array([1, 2]), y, age, np.array([0]), own, own_v,
                  lp, lv)
        y = y + 0.16
    assert bank.rank_failures >= 1
    assert 1 not in (bank.keys % (1 << 32)).tolist()  # no residual for pair (0, 1)


def test_riccati_gain_matches_python_control_dlqe() -> None:
    prm = HinfParams()
    g = riccati_gain(prm)
    A, B, C = axis_model(prm.dt)
    L, P, _ = control.dlqe(A, B, C, np.array([[prm.accel_sigma ** 2]]),
                           np.diag([prm.pos_sigma ** 2, prm.vel_sigma ** 2]))
    np.testing.assert_allclose(g.L, L, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.P, P, rtol=1e-9, atol=1e-15)
    assert np.max(np.abs(np.linalg.eigvals(A - g.L @ C))) < 1.0


def test_structured_residuals_and_isolation() -> None:
    s = np.array([0.5, 7.0, 0.4, 6.0, 0.1])
    assert structured_residual(s, np.array([0, 1, 0, 1, 0], dtype=bool)) == 0.5
    declared, iso = isolate(s, 1.0, max_faults=3)
    assert declared and iso.tolist() == [False, True, False, True, False]
    declared, iso = isolate(s, 1.0, max_faults=1)  # two over: detected, not isolated
    assert declared and not iso.any()
    declared, iso = isolate(s, 10.0, max_faults=3)
    assert not declared and not iso.any()


def _unit_run(fault_robot: int | None, seed: int, ticks: int = 600, onset: int = 300,
              loss: float = 0.2) -> np.ndarray:
    """Four robots flocking by the exact law (perfect perception, model error only from
    the localisation noise the robots act on); the unit receives each robot's noisy
    state with probability 1 - loss. Returns the per-robot windowed mean fault estimate
    over time (ticks, n)."""
    from fdi.core.flocking import control_input
    from fdi.core.residuals import WindowBank, WindowParams

    rng = np.random.default_rng(seed)
    fp = FlockParams()
    n, dt = 4, 0.01
    p = np.array([[0.0, 0.0], [7.0, 0.0], [3.5, 6.06], [10.5, 6.06]])
    v = np.tile([16.0, 0.0], (n, 1))
    unit = CentralFilter(n, HinfParams(flock=fp, dt=dt))
    bank = WindowBank(WindowParams(50))
    bank.align(np.arange(n, dtype=np.int64))
    out = []
    for k in range(ticks):
        lp = np.array([5.0 + 16.0 * k * dt, 3.0])
        lv = np.array([16.0, 0.0])
        y_p = p + 0.02 * rng.standard_normal((n, 2))
        y_v = v + 0.02 * rng.standard_normal((n, 2))
        got = rng.random(n) > loss
        present, f = unit.step(got, y_p, y_v, lp, lv)
        bank.push(k, present, f)
        j, valid = bank.evaluate("mean")
        out.append(np.where(valid, j, 0.0))
        u = control_input(y_p, y_v, lp, lv, fp)  # the robots act on their noisy states
        if fault_robot is not None and k >= onset:
            u[fault_robot] += np.array([3.0, 0.0])
        v = v + dt * u
        p = p + dt * v
    return np.array(out)


def test_hinf_residual_under_threshold_fault_free_and_over_it_under_a_fault() -> None:
    # threshold from fault-free calibration runs (eq. 10: margin x sup)
    cal = max(_unit_run(None, s)[100:].max() for s in range(3))
    threshold = 1.25 * cal
    held_out = _unit_run(None, 10)
    assert held_out[100:].max() < threshold
    faulty = _unit_run(2, 11)
    assert faulty[100:300].max() < threshold
    over = np.flatnonzero(faulty[300:, 2] > threshold)
    assert over.size and over[0] < 50  # within 0.5 s of a 3 m/s^2 bias
    declared, iso = isolate(faulty[300 + over[0]], threshold, max_faults=3)
    assert declared and iso[2]


def test_central_filter_copies_and_continues_identically() -> None:
    unit = CentralFilter(3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        unit.step(np.ones(3, dtype=bool), rng.normal(size=(3, 2)), rng.normal(size=(3, 2)),
                  np.zeros(2), np.ones(2))
    twin = copy.deepcopy(unit)
    y = rng.normal(size=(3, 2))
    a = unit.step(np.array([True, False, True]), y, y, np.zeros(2), np.ones(2))
    b = twin.step(np.array([True, False, True]), y, y, np.zeros(2), np.ones(2))
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].tolist() == [True, False, True]
