"""The barrier filter: an exact 2-D QP over half-planes, and what it keeps apart."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from fdi.core.barrier import barrier_decay, barrier_rows, closest_in_halfplanes
from fdi.core.control import ControlParams, Table
from fdi.core.dynamics import step


def _reference_qp(u0: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """scipy's SLSQP on the same problem (None where it reports failure)."""
    cons = [{"type": "ineq", "fun": lambda u, ai=ai, bi=bi: ai @ u - bi} for ai, bi in zip(
        a, b, strict=True)]
    res = minimize(lambda u: np.sum((u - u0) ** 2), u0, constraints=cons, method="SLSQP",
                   options={"ftol": 1e-12, "maxiter": 500})
    return res.x if res.success else None


def test_qp_matches_slsqp_on_random_feasible_problems() -> None:
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(200):
        m = int(rng.integers(1, 6))
        u_feasible = rng.normal(0, 5, 2)
        a = rng.normal(0, 1, (m, 2))
        b = a @ u_feasible - rng.uniform(0, 3, m)  # u_feasible meets every constraint
        u0 = rng.normal(0, 20, 2)
        got, feasible = closest_in_halfplanes(u0[None], np.zeros(m, dtype=np.intp), a, b, 1)
        assert feasible[0]
        assert np.all(a @ got[0] >= b - 1e-7)
        ref = _reference_qp(u0, a, b)
        if ref is None:
            continue
        assert np.sum((got[0] - u0) ** 2) <= np.sum((ref - u0) ** 2) + 1e-6
        assert np.allclose(got[0], ref, atol=1e-4)
        checked += 1
    assert checked > 100  # SLSQP reports failure on some; every other one agrees


def test_a_command_that_meets_every_condition_is_returned_unchanged() -> None:
    u0 = np.array([[3.0, -1.0]])
    a = np.array([[1.0, 0.0], [0.0, 1.0]])
    b = np.array([-10.0, -10.0])
    got, feasible = closest_in_halfplanes(u0, np.zeros(2, dtype=np.intp), a, b, 1)
    assert feasible[0] and np.array_equal(got, u0)


def test_infeasible_conditions_give_the_least_largest_violation() -> None:
    # u_x >= 1 and u_x <= -1 cannot both hold: u_x = 0 falls short of each by 1, and of
    # those commands (0, 2) is the nearest to u0
    u0 = np.array([[5.0, 2.0]])
    a = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([1.0, 1.0])
    got, feasible = closest_in_halfplanes(u0, np.zeros(2, dtype=np.intp), a, b, 1)
    assert not feasible[0]
    assert np.allclose(got[0], [0.0, 2.0])


def _shortfall(u: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    n = np.linalg.norm(a, axis=1)
    return float(np.max(b / n - (a @ u) / n))


def test_infeasible_conditions_match_the_lp_of_least_largest_violation() -> None:
    """Against scipy's ``linprog`` on ``min t s.t. n_k . u + t >= c_k`` (unit normals):
    the same t*, and among the commands that reach it the one nearest the nominal command
    (scipy's SLSQP on the rows relaxed by t*)."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(300):
        m = int(rng.integers(2, 8))
        a = rng.normal(0, 1, (m, 2)) * rng.uniform(0.5, 3.0, (m, 1))
        b = rng.normal(0, 10, m)
        u0 = rng.normal(0, 20, 2)
        got, feasible = closest_in_halfplanes(u0[None], np.zeros(m, dtype=np.intp), a, b, 1)
        n = a / np.linalg.norm(a, axis=1)[:, None]
        c = b / np.linalg.norm(a, axis=1)
        lp = linprog([0.0, 0.0, 1.0], A_ub=-np.c_[n, np.ones(m)], b_ub=-c,
                     bounds=[(None, None)] * 3, method="highs")
        t_star = lp.fun if lp.status == 0 else -np.inf  # unbounded: feasible
        if feasible[0]:
            assert t_star <= 1e-7
            continue
        assert t_star > 0
        assert np.isclose(_shortfall(got[0], a, b), t_star, rtol=1e-6, atol=1e-6)
        ref = _reference_qp(u0, n, c - t_star - 1e-9)
        if ref is not None and _shortfall(ref, a, b) <= t_star + 1e-6:
            assert np.sum((got[0] - u0) ** 2) <= np.sum((ref - u0) ** 2) + 1e-5
        checked += 1
    assert checked > 50


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_batch_equals_alone_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = int(rng.integers(1, 6))
    counts = rng.integers(0, 5, q)
    owner = np.repeat(np.arange(q), counts)
    a = rng.normal(0, 1, (owner.size, 2))
    b = rng.normal(0, 10, owner.size)
    u0 = rng.normal(0, 20, (q, 2))
    batch, feas = closest_in_halfplanes(u0, owner, a, b, q)
    for i in range(q):
        rows = owner == i
        alone, f1 = closest_in_halfplanes(u0[i:i + 1], np.zeros(rows.sum(), dtype=np.intp),
                                          a[rows], b[rows], 1)
        assert np.array_equal(alone[0], batch[i]) and f1[0] == feas[i]


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_a_command_meeting_the_row_meets_the_discrete_barrier_condition(seed: int) -> None:
    """The half-plane lies inside ``h(k+1) >= (1 - gamma) h(k)`` (``h = |dp| - D``) for
    the step the world takes, so a command on its boundary or beyond keeps the decay, and
    one well short of it does not."""
    rng = np.random.default_rng(seed)
    dt, D = 0.01, 4.0
    gamma = barrier_decay(10.0, dt)
    p_i, p_o = rng.normal(0, 5, 2), rng.normal(0, 5, 2)
    v_i, v_o = rng.normal(0, 10, 2), rng.normal(0, 10, 2)
    a, b = barrier_rows((p_i - p_o)[None], (v_i - v_o)[None], np.array([D]), gamma, dt)
    h = np.linalg.norm(p_i - p_o) - D
    for push in (0.0, 1.0, 50.0):
        u = rng.normal(0, 200, 2)
        u = u + (b[0] - a[0] @ u + push) * a[0]  # on the boundary, or beyond it
        q_i, _ = step(p_i, v_i, u, dt)
        q_o, _ = step(p_o, v_o, np.zeros(2), dt)
        assert np.linalg.norm(q_i - q_o) - D >= (1 - gamma) * h - 1e-9
    u = rng.normal(0, 200, 2)
    u = u + (b[0] - a[0] @ u - 100.0) * a[0]  # 100 m/s^2 short: 1 cm of offset too close
    q_i, _ = step(p_i, v_i, u, dt)
    q_o, _ = step(p_o, v_o, np.zeros(2), dt)
    assert np.linalg.norm(q_i - q_o) - D < (1 - gamma) * h + 0.01


def test_barrier_decay_is_the_rate_over_one_tick() -> None:
    assert np.isclose(barrier_decay(10.0, 0.01), 1 - np.exp(-0.1))
    assert barrier_decay(0.0, 0.01) == 0.0


def _coast_into_each_other(push: float, separation: float, steps: int = 300) -> float:
    """Two robots with a flagged robot in their tables fly at each other at 8 m/s each,
    and their nominal commands push them together with ``push`` m/s^2 while they are
    more than 8.4 m (r) apart; their commands pass through ``keep_clear``. Returns their
    smallest distance."""
    import dataclasses

    from fdi.core.control import keep_clear

    params = ControlParams()
    params = dataclasses.replace(params, isolation=dataclasses.replace(
        params.isolation, separation=separation))
    p = np.array([[0.0, 0.0], [30.0, 0.5]])
    v = np.array([[8.0, 0.0], [-8.0, 0.0]])
    far = np.array([15.0, 14.0])  # a flagged robot in both tables, never in the way
    closest = np.inf
    for _ in range(steps):
        table = Table(np.array([0, 0, 1, 1]), np.array([1, 2, 0, 2]),
                      np.array([p[1], far, p[0], far]), np.array([v[1], [0, 0], v[0], [0, 0]]),
                      np.array([False, True, False, True]))
        d = p[1] - p[0]
        u_nom = push * np.array([d, -d]) / np.linalg.norm(d)
        if np.linalg.norm(d) > params.flock.r:
            u_nom[:] = 0.0
        u = keep_clear(u_nom, p, v, table, params)
        v = v + params.dt * u
        p = p + params.dt * v
        closest = min(closest, float(np.linalg.norm(p[1] - p[0])))
    return closest


@pytest.mark.parametrize("push", [0.0, 50.0, 300.0])
def test_the_barrier_keeps_two_robots_on_a_collision_course_apart(push: float) -> None:
    """In discrete time, at T = 0.01 s, from 16 m/s of closing speed: the filter sees a
    robot from r = 8.4 m on (it is in the table from there)."""
    assert _coast_into_each_other(push, 4.0) >= 4.0 - 0.05
    assert _coast_into_each_other(push, 0.0) < 1.0  # without the filter they meet


def test_the_barrier_acts_only_for_robots_with_a_flagged_robot_in_their_table() -> None:
    from fdi.core.control import keep_clear

    p = np.array([[0.0, 0.0], [3.0, 0.0]])
    v = np.array([[5.0, 0.0], [-5.0, 0.0]])
    table = Table(np.array([0, 1]), np.array([1, 0]), p[::-1].copy(), v[::-1].copy(),
                  np.zeros(2, dtype=bool))
    u = np.array([[10.0, 0.0], [-10.0, 0.0]])
    assert np.array_equal(keep_clear(u, p, v, table, ControlParams()), u)


def _squeeze(params: ControlParams, ticks: int) -> tuple[float, float]:
    """Robot 0, at rest, between a flagged robot at rest 6.3 m ahead and a neighbour
    4.1 m behind that comes on at 2 m/s and does not give way: the closest it comes to
    each over ``ticks`` ticks of ``keep_clear`` on a zero nominal command."""
    from fdi.core.control import keep_clear

    dt = params.dt
    p, v = np.zeros((1, 2)), np.zeros((1, 2))
    f, o, v_o = np.array([6.3, 0.0]), np.array([-4.1, 0.0]), np.array([2.0, 0.0])
    to_f, to_o = np.inf, np.inf
    for _ in range(ticks):
        table = Table(np.array([0, 0]), np.array([1, 2]), np.array([f, o]),
                      np.array([[0.0, 0.0], v_o]), np.array([True, False]))
        u = keep_clear(np.zeros((1, 2)), p, v, table, params)
        p, v = step(p, v, u, dt)
        o = o + dt * v_o
        to_f = min(to_f, float(np.linalg.norm(p[0] - f)))
        to_o = min(to_o, float(np.linalg.norm(p[0] - o)))
    return to_f, to_o


def test_a_squeezed_robot_gives_up_the_margins_before_the_limits() -> None:
    """The neighbour closes the 10.4-m gap by 2 cm a tick. From 0.4 s on the robot
    cannot keep 6.2 m from the zone's centre and 4 m from the neighbour; it keeps 5.6 and
    3.6 (the limits 5.5 and 3.5 with 0.1 to spare) to 0.5 s and both limits to 0.6 s,
    then gives way to both alike. Least violation of the first set alone reaches the
    separation limit by 0.6 s."""
    import dataclasses

    params = ControlParams()
    iso = params.isolation
    assert (iso.squeezed_radius, iso.squeezed_separation) == (5.6, 3.6)
    to_f, to_o = _squeeze(params, 50)
    assert to_f >= 5.6 - 1e-6 and to_o >= 3.6 - 1e-6
    to_f, to_o = _squeeze(params, 60)
    assert to_f > 5.5 and to_o > 3.5
    to_f, to_o = _squeeze(params, 100)  # 0.8 m short of 5.6 + 3.6 in all
    assert abs((5.6 - to_f) - (3.6 - to_o)) < 0.01
    one_set = dataclasses.replace(params, isolation=dataclasses.replace(
        iso, squeezed_radius=iso.steer_radius, squeezed_separation=iso.separation))
    to_f, to_o = _squeeze(one_set, 60)
    assert to_o <= 3.5 + 1e-6
