"""Safety figures of a run (fdi.core.safety) on trajectories whose answers are known."""

from __future__ import annotations

import numpy as np

from fdi.core.safety import (
    closest_after,
    closest_pair,
    closing_after,
    recovery_time,
    safety_report,
    velocity_spread_series,
)


def _straight(n: int, K: int, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robots on a line 10 m apart moving right at 2 m/s."""
    t = np.arange(K) * dt
    p = np.zeros((K, n, 2))
    p[:, :, 0] = np.arange(n)[None, :] * 10.0 + 2.0 * t[:, None]
    v = np.zeros((K, n, 2))
    v[:, :, 0] = 2.0
    return t, p, v


def test_closest_pair_finds_the_pair_the_tick_and_the_distance() -> None:
    t, p, _ = _straight(4, 50)
    p[30, 2, 0] = p[30, 1, 0] + 0.5  # robot 2 jumps next to robot 1 at tick 30
    a = closest_pair(t, p, np.arange(4))
    assert (a.a, a.b) == (1, 2) and np.isclose(a.distance_m, 0.5) and np.isclose(a.t_s, 3.0)
    # the same pair is not watched before its start, nor a robot outside the members
    assert np.isclose(closest_pair(t, p, np.array([0, 1, 3])).distance_m, 10.0)
    assert np.isclose(closest_pair(t, p, np.arange(4), since_s=3.05).distance_m, 10.0)


def test_closest_after_starts_each_pair_at_its_own_time() -> None:
    t, p, _ = _straight(3, 40)
    p[10, 1, 0] = p[10, 0, 0] + 1.0  # close at t = 1.0
    p[30, 2, 0] = p[30, 1, 0] + 3.0  # close at t = 3.0
    got = closest_after(t, p, np.array([0, 1]), np.array([1, 2]), np.array([2.0, 0.0]))
    assert (got.a, got.b) == (1, 2) and np.isclose(got.distance_m, 3.0)
    got = closest_after(t, p, np.array([0]), np.array([1]), np.array([0.5]))
    assert np.isclose(got.distance_m, 1.0) and np.isclose(got.t_s, 1.0)


def test_recovery_time_is_from_the_last_tick_at_or_above_the_level() -> None:
    t = np.arange(10) * 1.0
    spread = np.array([0, 2, 0, 2, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5])
    assert recovery_time(t, spread, 1.0) == 3.0  # above at 1 and 3, below from 4 on
    assert recovery_time(t, spread, 4.0) == 0.0
    spread[-1] = 5
    assert recovery_time(t, spread, 1.0) is None


def test_velocity_spread_series_is_the_largest_deviation_from_the_mean() -> None:
    v = np.zeros((2, 3, 2))
    v[1, 0] = [3.0, 0.0]  # mean (1, 0): deviations 2, 1, 1
    s = velocity_spread_series(v, np.arange(3))
    assert np.allclose(s, [0.0, 2.0])
    assert np.allclose(velocity_spread_series(v, np.array([1, 2])), [0.0, 0.0])


def test_safety_report_reads_alarms_per_pair_and_per_faulty_robot() -> None:
    t, p, v = _straight(4, 60)
    healthy = np.array([True, True, False, True])
    # robot 2 is faulty; robot 3 comes within 2 m of it at t = 4.0, robot 1 within 4 m
    # at t = 1.0 (before anybody detected it)
    p[40, 3, 0] = p[40, 2, 0] + 2.0
    p[10, 1, 0] = p[10, 2, 0] - 4.0
    alarms = [(0.5, 1, 2), (0.6, 1, 2), (3.0, 0, 2), (3.5, 3, 1), (4.5, 3, 2)]
    rep = safety_report(t, p, v, healthy, alarms, since_s=0.0, leader_speed=2.0)
    # robot 3's own alarm on 2 comes after the approach: only the anyone-view sees it
    assert np.isclose(rep.faulty_after_detection.distance_m, 2.0)
    assert (rep.faulty_after_detection.a, rep.faulty_after_detection.b) == (3, 2)
    assert np.isclose(rep.faulty_after_own_alarm.distance_m, 4.0)
    assert rep.faulty_after_own_alarm.a == 1
    # robot 1 flagged 2 at 10 m and came to 4 m: 1.5 m inside the 5.5-m clearance
    assert np.isclose(rep.closing_after_own_alarm_m, 1.5)
    # healthy robots 0, 1, 3 never come closer than the 10 m of robots 0 and 1
    assert np.isclose(rep.healthy.distance_m, 10.0) and (rep.healthy.a, rep.healthy.b) == (0, 1)
    assert rep.spread_recovery_s == 0.0
    assert rep.final_speeds_mps == (2.0, 2.0, 2.0) and rep.final_speed_error == 0.0


def test_closing_after_tells_a_late_alarm_from_a_robot_that_closes_in() -> None:
    t, p, _ = _straight(4, 30)
    p[12:, 1, 0] = p[12:, 0, 0] + 3.0  # robot 1 sits 3 m from robot 0 from tick 12 on
    p[20, 3, 0] = p[20, 2, 0] + 5.0  # robot 3 comes to 5 m of robot 2 at tick 20
    # an alarm raised at 3 m that finds the robot no closer later: nothing closed in
    late = closing_after(t, p, np.array([1]), np.array([0]), np.array([1.5]), 5.5)
    assert np.isclose(late, 0.0, atol=1e-9)
    # an alarm at 10 m, then 5 m: 0.5 m inside the clearance; the worst pair counts
    got = closing_after(t, p, np.array([1, 3]), np.array([0, 2]), np.array([1.5, 1.0]), 5.5)
    assert np.isclose(got, 0.5)
    # an alarm at 3 m followed by 2 m closes in by 1 m, below the alarm's own distance
    p[25, 1, 0] = p[25, 0, 0] + 2.0
    assert np.isclose(closing_after(t, p, np.array([1]), np.array([0]), np.array([1.5]),
                                   5.5), 1.0)
    # a start after the last tick watches nothing
    assert closing_after(t, p, np.array([1]), np.array([0]), np.array([99.0]), 5.5) == 0.0


def test_safety_report_without_alarms_or_faults() -> None:
    t, p, v = _straight(3, 20)
    rep = safety_report(t, p, v, np.ones(3, dtype=bool), [], since_s=0.0)
    assert rep.faulty_after_detection.distance_m == np.inf
    assert rep.faulty_after_own_alarm.a is None
    assert np.isclose(rep.healthy.distance_m, 10.0)
    assert np.isnan(rep.final_speed_error)
