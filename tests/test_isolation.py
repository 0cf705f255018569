"""Fault isolation (paper §4, eqs. 25-29): geometry, rule choice, batching, kinematics."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.agent.agent import AgentGroup
from fdi.agent.params import AgentParams, FDIParams
from fdi.agent.standdown import StandDown
from fdi.core.control import ControlParams, Table, robot_command
from fdi.core.flocking import FlockParams, pair_terms, repulsion_terms
from fdi.core.isolation import (
    IsolationParams,
    command_for_velocity,
    is_flocked,
    isolation_velocity,
    tangents,
)
from fdi.core.keyed import align, pair_keys, union_keys
from fdi.core.packets import Inbox, Packets
from fdi.core.sensing import sense
from fdi.scenario import RunConfig

P = IsolationParams()
LEADER_FAR_AHEAD = np.array([1000.0, 0.0])


def one(p_i, v_i, p_f, flocked, p_gamma=LEADER_FAR_AHEAD, params=P):
    """Override for a single owner with flagged robots at rows of ``p_f``."""
    p_f = np.asarray(p_f, dtype=float).reshape(-1, 2)
    active, v_new = isolation_velocity(
        np.zeros(len(p_f), dtype=np.intp), np.asarray([p_i], float), np.asarray([v_i], float),
        p_f, np.asarray(p_gamma, float), np.array([flocked]), 1, params,
    )
    return bool(active[0]), v_new[0]


def line_distance(p, direction, c) -> float:
    """Distance from c to the line through p along direction."""
    d = direction / np.linalg.norm(direction)
    w = c - p
    return abs(d[0] * w[1] - d[1] * w[0])


def test_defaults() -> None:
    assert P.r_d == 6.0
    assert P.r_s > P.r_d
    assert P.steer_radius == P.r_d + P.margin == 6.2
    assert P.flocked_tol == 0.5
    with pytest.raises(ValueError):
        IsolationParams(r_d=6.0, r_s=5.0)
    with pytest.raises(ValueError):
        IsolationParams(flocked_tol=-1.0)
    for name in ("closing_mps", "report_age_s", "track_agree_mps"):
        with pytest.raises(ValueError, match=name):
            IsolationParams(**{name: -1.0})


def test_tangents_touch_the_zone() -> None:
    dp = np.array([[8.0, 0.0], [0.0, -7.0], [3.0, 4.0]])
    dt_1, dt_2, dist = tangents(dp, 6.0)
    np.testing.assert_allclose(dist, [8.0, 7.0, 5.0])
    for k in range(2):  # outside: tangent lines at distance r_d from the centre
        assert math.isclose(line_distance(np.zeros(2), dt_1[k], dp[k]), 6.0, rel_tol=1e-12)
        assert math.isclose(line_distance(np.zeros(2), dt_2[k], dp[k]), 6.0, rel_tol=1e-12)
        # dt_1 counter-clockwise of dp, dt_2 clockwise (eq. 25 orientation)
        assert dp[k, 0] * dt_1[k, 1] - dp[k, 1] * dt_1[k, 0] > 0
        assert dp[k, 0] * dt_2[k, 1] - dp[k, 1] * dt_2[k, 0] < 0
    # inside the zone: perpendicular to dp
    assert abs(dt_1[2] @ dp[2]) < 1e-12 and abs(dt_2[2] @ dp[2]) < 1e-12


@pytest.mark.parametrize("flocked", [True, False])
def test_head_on_turns_onto_tangent_at_same_speed(flocked: bool) -> None:
    p_i, v_i, p_f = np.zeros(2), np.array([3.0, 0.0]), np.array([8.0, 0.0])
    active, v = one(p_i, v_i, p_f, flocked, p_gamma=np.array([30.0, 0.0]))
    assert active
    assert math.isclose(np.linalg.norm(v), 3.0, rel_tol=1e-12)  # eq. 27: speed kept
    assert math.isclose(line_distance(p_i, v, p_f), P.steer_radius, rel_tol=1e-12)  # tangent
    assert v[0] > 0 and v[1] > 0  # head-on tie -> dt_1 (left)
    assert math.isclose(math.degrees(math.atan2(v[1], v[0])),
                        math.degrees(math.asin(P.steer_radius / 8)), rel_tol=1e-12)


def test_flocked_picks_tangent_on_velocity_side() -> None:
    # eq. 27: v slightly clockwise of dp -> dt_2, slightly counter-clockwise -> dt_1
    p_f = np.array([8.0, 0.0])
    for vy, sign in [(-0.2, -1.0), (0.2, 1.0)]:
        active, v = one(np.zeros(2), np.array([2.0, vy]), p_f, True,
                        p_gamma=np.array([0.0, -sign * 50.0]))
        assert active
        assert np.sign(v[1]) == sign
        assert math.isclose(line_distance(np.zeros(2), v, p_f), P.steer_radius, rel_tol=1e-12)
        assert math.isclose(np.linalg.norm(v), math.hypot(2.0, vy), rel_tol=1e-12)


def test_not_flocked_leader_behind_picks_leader_side() -> None:
    # §4.1, eq. 26: leader in Z_1 left of dp -> dt_1 even though v is right of dp
    p_f = np.array([8.0, 0.0])
    v_i = np.array([2.0, -0.3])
    for leader_y, sign in [(2.0, 1.0), (-2.0, -1.0)]:
        active, v = one(np.zeros(2), v_i, p_f, False, p_gamma=np.array([20.0, leader_y]))
        assert active
        assert np.sign(v[1]) == sign
        assert math.isclose(line_distance(np.zeros(2), v, p_f), P.steer_radius, rel_tol=1e-12)
        assert math.isclose(np.linalg.norm(v), np.linalg.norm(v_i), rel_tol=1e-12)


def test_not_flocked_leader_not_behind_turns_to_leader() -> None:
    # §4.1, eqs. 28-29: leader outside the tangent cone -> head to the leader, same speed
    p_f = np.array([8.0, 0.0])
    v_i = np.array([2.0, 0.5])
    p_gamma = np.array([0.0, 10.0])
    active, v = one(np.zeros(2), v_i, p_f, False, p_gamma=p_gamma)
    assert active
    np.testing.assert_allclose(v, np.linalg.norm(v_i) * np.array([0.0, 1.0]), atol=1e-15)
    # flocked robots ignore the leader (§4.2)
    active, v = one(np.zeros(2), v_i, p_f, True, p_gamma=p_gamma)
    assert active
    assert math.isclose(line_distance(np.zeros(2), v, p_f), P.steer_radius, rel_tol=1e-12)


@pytest.mark.parametrize("flocked", [True, False])
def test_no_override_when_behind_beyond_r_s_or_missing(flocked: bool) -> None:
    v_i = np.array([3.0, 0.0])
    cases = [
        np.array([-8.0, 0.0]),          # behind
        np.array([0.0, 7.0]),           # abeam
        np.array([P.r_s + 0.01, 0.0]),  # straight ahead, beyond r_s
        np.array([8.0, 6.5]),           # within r_s but v misses the zone (eq. 25 false)
    ]
    for p_f in cases:
        active, v = one(np.zeros(2), v_i, p_f, flocked)
        assert not active, p_f
        np.testing.assert_array_equal(v, v_i)
    active, _ = one(np.zeros(2), v_i, np.array([P.r_s, 0.0]), flocked)
    assert active  # |dp| <= r_s is inclusive


def test_nearest_flagged_robot_ahead_is_used() -> None:
    near = np.array([7.0, 0.5])
    far = np.array([8.2, -0.5])
    behind_closer = np.array([-6.5, 0.0])  # nearer, but not ahead
    v_i = np.array([3.0, 0.0])
    _, v_near = one(np.zeros(2), v_i, near, True)
    for rows in ([far, near, behind_closer], [behind_closer, near, far]):
        active, v = one(np.zeros(2), v_i, np.array(rows), True)
        assert active
        np.testing.assert_array_equal(v, v_near)
    assert math.isclose(line_distance(np.zeros(2), v_near, near), P.steer_radius, rel_tol=1e-12)


def test_equally_near_flagged_robots_do_not_depend_on_row_order() -> None:
    # both at exactly distance 1 (inside the zone) but on either side of v's line
    a, b = np.array([0.0, 0.0]), np.array([1e-20, 0.0])
    p_i, v_i = np.array([0.0, 1.0]), np.array([0.0, -1.0])
    _, v_ab = one(p_i, v_i, [a, b], True)
    _, v_ba = one(p_i, v_i, [b, a], True)
    np.testing.assert_array_equal(v_ab, v_ba)


finite = st.floats(-15, 15, allow_nan=False, allow_infinity=False)
vec = st.tuples(finite, finite)


@settings(max_examples=200, deadline=None)
@given(
    owners=st.lists(
        st.tuples(vec, vec, st.booleans(), st.lists(vec, max_size=4)), min_size=1, max_size=6
    ),
    p_gamma=vec,
    perm_seed=st.integers(0, 2**16),
)
def test_batch_equals_alone_bit_for_bit(owners, p_gamma, perm_seed) -> None:
    n = len(owners)
    p_i = np.array([o[0] for o in owners], dtype=float)
    v_i = np.array([o[1] for o in owners], dtype=float)
    flocked = np.array([o[2] for o in owners])
    owner = np.array([q for q, o in enumerate(owners) for _ in o[3]], dtype=np.intp)
    # flagged positions near their owner so that many rows are within r_s
    p_f = np.array([np.add(o[0], f) * 0.6 for o in owners for f in o[3]],
                   dtype=float).reshape(-1, 2)
    perm = np.random.default_rng(perm_seed).permutation(len(owner))  # any row order
    active, v_new = isolation_velocity(owner[perm], p_i, v_i, p_f[perm], np.array(p_gamma),
                                       flocked, n, P)
    for q in range(n):
        rows = owner == q
        a1, v1 = isolation_velocity(np.zeros(rows.sum(), dtype=np.intp), p_i[q:q + 1],
                                    v_i[q:q + 1], p_f[rows], np.array(p_gamma),
                                    flocked[q:q + 1], 1, P)
        assert active[q] == a1[0]
        assert v_new[q].tobytes() == v1[0].tobytes()


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(
    dist=st.floats(P.r_s + 0.05, 20.0),
    heading=st.floats(0, 2 * math.pi),
    aim=st.floats(-0.95, 0.95),
    speed=st.floats(2.0, 16.0),
    leader=vec,
    flocked=st.booleans(),
)
def test_kinematic_never_enters_danger_zone(dist, heading, aim, speed, leader, flocked) -> None:
    """Constant-speed robot aimed into the zone, override re-applied every dt = 0.01."""
    dt = 0.01
    c = np.array([3.0, -2.0])  # static flagged robot
    p = c - dist * np.array([math.cos(heading), math.sin(heading)])
    # aim inside the tangent cone seen from p: offset from the centre line < arcsin(r_d/dist)
    ang = heading + aim * math.asin(P.r_d / dist)
    v = speed * np.array([math.cos(ang), math.sin(ang)])
    p_gamma = c + np.array(leader)
    min_dist = np.inf
    was_active = False
    steps = int(2 * (dist + 2 * P.r_s) / (speed * dt)) + 10
    for _ in range(steps):
        if min_dist < np.inf and np.linalg.norm(p - c) > P.r_s and v @ (p - c) > 0:
            break  # beyond r_s and moving away: nothing more can happen
        active, v_new = isolation_velocity(np.zeros(1, dtype=np.intp), p[None], v[None],
                                           c[None], p_gamma, np.array([flocked]), 1, P)
        was_active |= bool(active[0])
        u = command_for_velocity(v_new, v[None], dt)[0]
        v = v + dt * u  # semi-implicit Euler
        p = p + dt * v
        min_dist = min(min_dist, float(np.linalg.norm(p - c)))
    assert was_active
    assert min_dist >= P.steer_radius - 1e-9
    assert math.isclose(np.linalg.norm(v), speed, rel_tol=1e-9)  # speed kept (eqs. 27/29)


def test_degenerate_inputs_give_no_nan() -> None:
    owner = np.array([0, 1, 2, 3, 4], dtype=np.intp)
    p_i = np.array([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0], [0.0, 0.0], [2.0, 0.0]])
    v_i = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 2.0], [1.0, 0.0]])
    p_f = np.array([[3.0, 0.0],   # zero velocity
                    [1.0, 1.0],   # owner exactly at the zone centre
                    [6.0, 6.0],   # owner inside the zone, heading at the centre
                    [0.0, 7.0],   # leader exactly at the owner (d_gamma = 0)
                    [8.0, 0.0]])  # leader exactly on the dp line behind the zone
    for flocked in (np.zeros(5, bool), np.ones(5, bool)):
        for p_gamma in (np.array([0.0, 0.0]), np.array([20.0, 0.0])):
            active, v_new = isolation_velocity(owner, p_i, v_i, p_f, p_gamma, flocked, 5, P)
            assert np.isfinite(v_new).all()
            assert not active[0] and not active[1]
            assert active[2]
            # inside the zone: never further in; tangent (perpendicular to dp) when flocked
            assert v_new[2] @ (p_f[2] - p_i[2]) < 1e-12
            if flocked[2]:
                assert abs(v_new[2] @ (p_f[2] - p_i[2])) < 1e-12
            np.testing.assert_allclose(np.linalg.norm(v_new, axis=1), np.linalg.norm(v_i, axis=1))
    # f = 0 and n_owners = 0
    active, v_new = isolation_velocity(np.zeros(0, np.intp), p_i, v_i, np.zeros((0, 2)),
                                       np.zeros(2), np.zeros(5, bool), 5, P)
    assert not active.any()
    np.testing.assert_array_equal(v_new, v_i)
    active, v_new = isolation_velocity(np.zeros(0, np.intp), np.zeros((0, 2)), np.zeros((0, 2)),
                                       np.zeros((0, 2)), np.zeros(2), np.zeros(0, bool), 0, P)
    assert active.shape == (0,) and v_new.shape == (0, 2)


def test_is_flocked() -> None:
    v_owner = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [2.0, 2.0]])
    owner = np.array([0, 0, 1, 1, 3])
    v_nbr = np.array([[1.2, 0.1], [0.7, 0.0],   # owner 0: both within 0.5 -> flocked
                      [1.1, 0.0], [1.0, 0.6],   # owner 1: one 0.6 away -> not flocked
                      [2.0, 2.5]])              # owner 3: exactly at the tolerance -> flocked
    # owner 2 has no neighbours -> not flocked (lone robot follows the leader rule)
    np.testing.assert_array_equal(is_flocked(owner, v_owner, v_nbr, 4, P),
                                  [True, False, False, True])
    assert is_flocked(np.zeros(0, np.intp), v_owner, np.zeros((0, 2)), 4, P).tolist() == [
        False] * 4
    nan_nbr = np.array([[np.nan, 0.0]])
    assert not is_flocked(np.array([0]), v_owner[:1], nan_nbr, 1, P)[0]


def test_command_for_velocity_reaches_v_new() -> None:
    v_i = np.array([[1.0, 2.0], [-3.0, 0.5]])
    v_new = np.array([[0.0, 2.5], [4.0, -1.0]])
    u = command_for_velocity(v_new, v_i, 0.01)
    np.testing.assert_allclose(v_i + 0.01 * u, v_new, atol=1e-14)


@pytest.mark.parametrize("y0", [-2.0, -1.0, 0.0, 0.5, 1.5, 2.5])
def test_flocking_pull_does_not_drag_a_robot_into_the_zone(y0: float) -> None:
    """A robot flies at 16 m/s at a flagged robot ringed by six healthy ones at d = 7 m
    (a stopped robot in a lattice). The ring's alpha terms pull it towards the zone by
    hundreds of m/s^2; the full command (``robot_command``: flocking + isolation,
    re-applied every tick, eq. 25 tested on the velocity the flocking command would
    give) must still keep it out (docs/design.md §7.7)."""
    prm = ControlParams()
    c = np.zeros(2)
    ring = 7.0 * np.array([[math.cos(a), math.sin(a)] for a in np.arange(6) * math.pi / 3])
    others = np.vstack([c, ring])
    p, v = np.array([-9.0, y0]), np.array([16.0, 0.0])
    min_dist = np.inf
    for _ in range(200):
        near = np.flatnonzero(np.linalg.norm(others - p, axis=1) < prm.flock.r)
        table = Table(np.zeros(near.size, dtype=np.intp), near, others[near],
                      np.zeros((near.size, 2)), near == 0)
        u = robot_command(p[None], v[None], table, np.array([40.0, 0.0]),
                          np.array([16.0, 0.0]), prm)[0]
        v = v + prm.dt * u
        p = p + prm.dt * v
        min_dist = min(min_dist, float(np.linalg.norm(p - c)))
    assert min_dist >= prm.isolation.r_d


def _with_v_f(v_i, v_f):
    """Override of a robot at the origin with velocity v_i, a flagged robot 8 m ahead
    moving at v_f."""
    active, v_new = isolation_velocity(
        np.zeros(1, dtype=np.intp), np.zeros((1, 2)), np.asarray([v_i], float),
        np.array([[8.0, 0.0]]), LEADER_FAR_AHEAD, np.array([True]), 1, P,
        v_f=np.asarray([v_f], float))
    return bool(active[0]), v_new[0]


def test_a_flagged_robot_moving_with_the_flock_is_not_steered_around() -> None:
    # it moves as the robot does: no closing, no override (the barrier keeps it clear)
    assert not _with_v_f([16.0, 0.0], [15.0, 0.5])[0]
    # moving, but the robot closes on it at 6 m/s: steered around
    assert _with_v_f([16.0, 0.0], [10.0, 0.0])[0]
    # at rest (tracked below closing_mps): the paper's rule, even for a slow robot
    assert _with_v_f([1.0, 0.0], [0.5, 0.0])[0]
    got, ref = _with_v_f([16.0, 0.0], [0.0, 0.0]), one(np.zeros(2), [16.0, 0.0], [8.0, 0.0], True)
    assert got[0] and ref[0] and np.array_equal(got[1], ref[1])


def test_repulsion_is_the_pushing_half_of_the_gradient_term() -> None:
    fp = FlockParams()
    rng = np.random.default_rng(1)
    dp = rng.uniform(-9.0, 9.0, size=(400, 2))
    got = repulsion_terms(dp, fp)
    ref = pair_terms(dp, np.zeros_like(dp), fp)
    dist = np.linalg.norm(dp, axis=1)
    closer = dist < fp.d - 1e-6
    assert np.array_equal(got[closer], ref[closer])
    assert np.all(got[~closer] == 0.0)  # beyond d: no pull; beyond r: nothing
    assert np.all(np.einsum("ij,ij->i", got[closer], dp[closer]) < 0.0)  # away from it


def _command_with_flagged(v_f: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """The command of a robot at the origin moving at 16 m/s along x, a flagged robot 5 m
    to its side moving at ``v_f``; and the same without the flagged robot."""
    params = ControlParams()
    p, v = np.zeros((1, 2)), np.array([[16.0, 0.0]])
    lp, lv = np.array([0.0, 0.0]), np.array([16.0, 0.0])
    flagged = Table(np.array([0]), np.array([1]), np.array([[0.0, 6.5]]),
                    np.asarray([v_f], float), np.array([True]))
    return (robot_command(p, v, flagged, lp, lv, params),
            robot_command(p, v, Table.empty(), lp, lv, params))


def test_a_moving_flagged_robot_pushes_its_neighbour_off_and_a_still_one_does_not() -> None:
    moving, alone = _command_with_flagged([16.0, 0.0])
    assert moving[0, 1] < alone[0, 1] - 1.0  # pushed away from the robot at +y
    still, _ = _command_with_flagged([0.0, 0.0])
    assert np.array_equal(still, alone)  # at rest, beside the path: eqs. 25-29 alone


def _scene_after_a_stop(keep_packets: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robots 0, 1, 2 cruise at 10 m/s; robot 0 has flagged robot 1, which stops dead at
    tick 40. Returns, at tick 43, robot 1's velocity in robot 0's table, the one robot 1's
    latest packet (heard at tick 43) reported and robot 0's track of it.
    ``keep_packets=False``: robot 0 hears nothing from tick 30 on."""

    params = RunConfig().agent_params()
    me, others = AgentGroup([0], params), AgentGroup([1, 2], params)
    me.flagged_keys = pair_keys(np.array([0]), np.array([1]))
    rng = np.random.default_rng(0)
    p = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 7.0]])
    v = np.full((3, 2), 10.0 / np.sqrt(2.0))
    obs_i = np.array([0, 0, 1, 1, 2, 2], dtype=np.intp)
    tgt_j = np.array([1, 2, 0, 2, 0, 1], dtype=np.intp)
    inbox, sent = Inbox.empty(), None
    for k in range(44):
        if k == 40:
            v[1] = 0.0
        d = p[tgt_j] - p[obs_i]
        obs = sense(k, k * params.dt, p, v, p[0] + 3.0, v[0], 2.0 * params.flock.r,
                    params.noise, rng, neighbours=(obs_i, tgt_j, d, np.einsum("ij,ij->i", d, d)))
        heard = inbox.packets
        out = me.act(obs.for_robots([0]), inbox)
        theirs = others.act(obs.for_robots([1, 2]), Inbox.empty()).packets
        if keep_packets or k < 30:
            inbox, sent = Inbox.for_one(0, theirs), heard
        else:
            inbox = Inbox.empty()
        p = p + v * params.dt
    tab = out.packets.table
    row = np.flatnonzero((tab.owner == 0) & (tab.nbr == 1))[0]
    i_tr = align(me.tracker.target, np.array([1]))[0][0]
    reported = sent.v[np.flatnonzero(sent.src == 1)[0]]
    return tab.v[row], reported, out.packets.v[0] + me.tracker.dv[i_tr]


def test_a_flagged_robot_moves_in_the_table_as_its_latest_packet_says() -> None:
    """Its track lags the stop; its packets do not (docs/design.md §7.15)."""
    v_table, v_reported, v_track = _scene_after_a_stop(keep_packets=True)
    assert np.array_equal(v_table, v_reported)
    assert np.linalg.norm(v_reported) < 0.2 < 1.0 < np.linalg.norm(v_track)
    v_table, v_reported, v_track = _scene_after_a_stop(keep_packets=False)
    assert np.array_equal(v_table, v_track)  # its last packet is too old: the track's


def _exchange(me: AgentGroup, others: AgentGroup, p: np.ndarray, v: np.ndarray,
              obs_i: np.ndarray, tgt_j: np.ndarray,
              check: Callable[[Packets], None] | None = None) -> Packets:
    """Six ticks in which robot 0 (``me``) hears robots 1 and 2 (``others``), which hear
    nobody; robots move at constant ``v``. ``check`` sees the others' packets each tick.
    Returns robot 0's last packets."""
    params = me.params
    rng = np.random.default_rng(0)
    inbox = Inbox.empty()
    for k in range(6):
        d = p[tgt_j] - p[obs_i]
        obs = sense(k, k * params.dt, p, v, np.array([50.0, 0.0]), np.zeros(2),
                    2.0 * params.flock.r, params.noise, rng,
                    neighbours=(obs_i, tgt_j, d, np.einsum("ij,ij->i", d, d)))
        out = me.act(obs.for_robots([0]), inbox)
        sent = others.act(obs.for_robots([1, 2]), Inbox.empty()).packets
        if check is not None:
            check(sent)
        inbox = Inbox.for_one(0, sent)
        p = p + v * params.dt
    return out.packets


def _judged_on_reports(**fdi: Any) -> AgentParams:
    """Agent parameters for the report scenes: the robots there do not flock, so robot
    0's own eq. (9) energy over its partial windows (docs/design.md §5.2) would flag them
    by itself; the ``mean`` evaluation leaves robot 0 only the reports."""
    params = RunConfig().agent_params()
    return dataclasses.replace(params, fdi=dataclasses.replace(
        params.fdi, evaluation="mean", **fdi))


def _first_meeting(speed_1: float, quorum: int = 1) -> bool:
    """Robot 0 meets robots 1 and 2 (7 m away, nothing judged yet); robot 2 has flagged
    robot 1 and says so in its packets, robot 1 moves at ``speed_1``, ``quorum`` is
    ``unjudged_quorum``. Whether robot 0
    steers around robot 1 at tick 5, long before a window of its own could judge it."""
    params = _judged_on_reports(unjudged_quorum=quorum)
    me, others = AgentGroup([0], params), AgentGroup([1, 2], params)
    others.flagged_keys = pair_keys(np.array([2]), np.array([1]))
    p = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 7.0]])
    v = np.array([[0.0, 0.0], [speed_1, 0.0], [0.0, 0.0]])
    obs_i = np.array([0, 0, 1, 1, 2, 2], dtype=np.intp)
    tgt_j = np.array([1, 2, 0, 2, 0, 1], dtype=np.intp)
    tab = _exchange(me, others, p, v, obs_i, tgt_j).table
    return bool(tab.flagged[(tab.owner == 0) & (tab.nbr == 1)].any())


def test_one_report_is_enough_for_a_robot_at_rest_met_for_the_first_time() -> None:
    """docs/design.md §7.12: a robot that meets a stopped robot late steers around it on
    one neighbour's report; a moving robot reported once is not avoided."""
    assert _first_meeting(0.0)
    assert not _first_meeting(10.0)
    assert not _first_meeting(0.0, quorum=2)  # one report short of the rule


def _reported_by_two(hops: int) -> tuple[bool, int]:
    """Robots 1 and 2 avoid robot 3 and say so in their packets: by their own alarms
    (``hops`` 0) or on a quorum resting on an alarm ``hops`` robots away. Whether robot
    0 steers around robot 3 at tick 5, and the hop count robot 0's packet gives it."""
    params = _judged_on_reports()
    me, others = AgentGroup([0], params), AgentGroup([1, 2], params)
    keys = pair_keys(np.array([1, 2]), np.array([3, 3]))
    if hops == 0:
        others.flagged_keys = keys
    else:
        others.standdown.quorum_keys = keys
        others.standdown.quorum_hops = np.full(2, hops, dtype=np.int64)
    p = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 7.0], [5.0, 5.0]])
    v = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [10.0, 0.0]])  # 3 moves: no
    ii, jj = np.nonzero(~np.eye(4, dtype=bool))  # unjudged-at-rest rule (§7.12)
    obs_i, tgt_j = ii.astype(np.intp), jj.astype(np.intp)

    def check(sent: Packets) -> None:
        to_3 = sent.table.nbr == 3
        assert sent.table.flagged[to_3].all()
        sent_hops = (np.zeros(to_3.size, dtype=np.int64) if sent.hops is None
                     else sent.hops)
        assert sent_hops[to_3].tolist() == [hops] * 2

    pk = _exchange(me, others, p, v, obs_i, tgt_j, check)
    row = (pk.table.owner == 0) & (pk.table.nbr == 3)
    hop = int(pk.hops[row].max()) if pk.hops is not None and row.any() else 0
    return bool(pk.table.flagged[row].any()), hop


def test_a_report_travels_report_hops_robots() -> None:
    """docs/design.md §7.16: two neighbours' own alarms make robot 0 avoid robot 3, and
    its packet says it avoids it one robot away from the alarm; two neighbours that avoid
    it on an alarm one robot away make it avoid it two away; at ``report_hops = 2`` that
    is as far as a report goes (a faulty robot's alarms on its healthy neighbours would
    spread through the whole flock and echo back otherwise)."""
    assert FDIParams().report_hops == 2
    assert _reported_by_two(0) == (True, 1)
    assert _reported_by_two(1) == (True, 2)
    assert _reported_by_two(2) == (False, 0)


def test_a_quorum_rests_on_its_nearest_report_in_any_reporter_order() -> None:
    """Robot 0 hears robot 1 avoid robot 5 on a report two robots away, robot 3 flag
    robot 5 by its own alarm, and robots 2 and 4 flag robot 9 by theirs. In (robot,
    reporter, flagged) order the reports of 5 and 9 interleave; robot 5's nearest report
    is robot 3's own alarm all the same, so both robots are quorums one robot from an
    alarm (two-stops seed 32 lost such a quorum while two own alarms stood)."""
    sd = StandDown(np.array([0]), FDIParams())
    sd.hear(np.array([0, 0, 0, 0]), np.array([1, 2, 3, 4]), np.array([5, 9, 5, 9]),
            np.array([2, 0, 0, 0]), 1.0)
    both = pair_keys(np.array([0, 0]), np.array([5, 9]))
    assert sd.quorum_keys.tolist() == both.tolist()
    assert sd.hops_of(both).tolist() == [1, 1]


def test_stand_down_needs_a_near_report_and_forgets_a_flagged_reporter() -> None:
    """docs/design.md §7.16: two neighbours that avoid robot 5 on an alarm too far away
    start robot 0's stand-down but make no quorum; one own alarm on 5 makes it; a
    quorum follows the hop counts its reporters give now; what a reporter robot 0 flags
    itself said is forgotten."""
    sd = StandDown(np.array([0]), FDIParams())
    assert FDIParams().avoid_quorum == 2 and FDIParams().report_hops == 2
    pair_05 = pair_keys(np.array([0]), np.array([5]))
    sd.hear(np.array([0, 0]), np.array([1, 2]), np.array([5, 5]), np.array([2, 2]), 1.0)
    assert sd.quorum_keys.size == 0  # nearest alarm two robots away from 1 and 2
    assert sd.reporter_keys.tolist() == sorted(pair_keys(np.array([0, 0]),
                                                         np.array([1, 2])).tolist())
    assert sd.avoids_on_reports(np.array([0, 0, 0]), np.array([1, 2, 4]),
                                np.array([5, 5, 5])).tolist() == [True, True, False]
    sd.rearm_on(np.zeros(0, dtype=np.int64), 1.0)
    assert sd.last_suspect_t.tolist() == [1.0]  # the flock around robot 0 is steering
    sd.hear(np.array([0]), np.array([3]), np.array([5]), np.array([0]), 2.0)
    assert sd.quorum_keys.tolist() == pair_05.tolist()
    assert sd.hops_of(pair_05).tolist() == [1]
    sd.distrust(union_keys(pair_keys(np.array([0]), np.array([3])),
                           pair_keys(np.array([0]), np.array([9]))))
    assert sd.quorum_keys.size == 0  # robot 0 has flagged reporter 3 since
    sd.hear(np.array([0]), np.array([1]), np.array([5]), np.array([1]), 3.0)
    assert sd.quorum_keys.tolist() == pair_05.tolist()  # 1 is nearer the alarm now
    assert sd.hops_of(pair_05).tolist() == [2]
    sd.hear(np.array([0]), np.array([1]), np.array([5]), np.array([2]), 4.0)
    assert sd.quorum_keys.size == 0  # and farther again: an echo dies out
    sd.distrust(pair_keys(np.array([0]), np.array([1])))
    assert sd.avoids_on_reports(np.array([0, 0]), np.array([1, 2]),
                                np.array([5, 5])).tolist() == [False, True]


def test_a_ringing_neighbourhood_stands_sensor_mode_down() -> None:
    """docs/design.md §5.10: a robot whose track of a neighbour within r accelerates more
    than ``ringing_mps2`` away from the leader stands its sensor mode down for
    ``sensor_rearm_s``; a track beyond r, a lost one, a milder one, or one turning with
    the leader does not; its lost tracks stay armed, a robot it suspects only through a
    quorum of reports does not."""
    prm = FDIParams()
    sd = StandDown(np.array([0, 1]), prm)
    keys = pair_keys(np.array([0, 1]), np.array([7, 8]))
    t = prm.sensor_arm_after_s + 10.0
    lost = np.zeros(2, dtype=bool)
    hard = np.array([[prm.ringing_mps2 + 1.0, 0.0]])
    calm_nis = np.array([1.0])
    sd.note_ringing(t, np.array([0]), hard, np.array([False]), calm_nis, 0.0)  # beyond r
    sd.note_ringing(t, np.array([0]), hard, np.array([True]), np.array([prm.lost_nis + 1]),
                    0.0)  # lost: its own link stays armed, the others need not wait
    sd.note_ringing(t, np.array([0]), hard, np.array([True]), calm_nis, hard[0])  # leader
    sd.note_ringing(t, np.array([0]), hard - 2.0, np.array([True]), calm_nis, 0.0)  # mild
    assert sd.sensor_armed(keys, np.array([0, 1]), t + 0.01, lost).tolist() == [True, True]
    sd.note_ringing(t, np.array([1]), hard, np.array([True]), calm_nis, 0.0)
    assert sd.sensor_armed(keys, np.array([0, 1]), t + 0.01, lost).tolist() == [True, False]
    assert sd.sensor_armed(keys, np.array([0, 1]), t + 0.01,
                           np.array([False, True])).tolist() == [True, True]
    sd.new_suspects(keys[1:])  # robot 1 suspects 8 on its neighbours' reports
    assert sd.sensor_armed(keys, np.array([0, 1]), t + 0.01, lost).tolist() == [True, False]
    assert sd.sensor_armed(keys, np.array([0, 1]), t + prm.sensor_rearm_s,
                           lost).tolist() == [True, True]
    off = StandDown(np.array([0]), FDIParams(ringing_mps2=float("inf")))
    off.note_ringing(t, np.array([0]), hard, np.array([True]), calm_nis, 0.0)
    assert off.last_agitated_t.tolist() == [-np.inf]
