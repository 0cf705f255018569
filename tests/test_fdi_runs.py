"""Whole-run properties of the FDI scheme: no false alarms, adaptivity, Figs. 3-4.

The seeds here are those the sensor-mode stand-down parameters were chosen on
(``regression``, docs/design.md §10.3): they pin the cases those rules are for. The
held-out evidence is ``bench/fdi_campaign.py`` (ten fault-free seeds per condition, five
per fault).
"""

from __future__ import annotations

import pytest

from fdi.campaign import loss_jump_trial, safety_cases, safety_trial, two_stops_trial
from fdi.scenario import RunConfig
from fdi.sim import Simulator

pytestmark = pytest.mark.slow  # whole 30-s runs


# --------------------------------------------------------------------------- false alarms
@pytest.mark.parametrize("leader", ["line", "circle:100"])
@pytest.mark.parametrize("loss", [(), ("bernoulli:0.5",)])
def test_no_false_alarm_fault_free(leader: str, loss: tuple[str, ...]) -> None:
    """Fault-free runs at default noise with the shipped thresholds: no alarm at all.
    (Two 30-s seeds here; ``bench/fdi_campaign.py`` runs ten per condition.)"""
    for seed in range(2):
        s = Simulator(RunConfig(seed=seed, leader=leader, loss=loss)).run()
        assert s["false_alarms"] == [], (seed, s["false_alarms"][:3])
        if loss:
            assert s["mode_fraction"]["sensor"] > 0.5  # 50 % loss: most links in sensor mode


# --------------------------------------------------------------------------- adaptivity
def test_loss_jump_switches_to_sensor_and_still_detects() -> None:
    """Loss 0 -> 80 % at 14 s: every healthy link in sensor mode within 0.5 s (PLR
    windows are 0.2 s); a robot stopping at 16 s is still detected, no false alarm."""
    r = loss_jump_trial(seed=0, jump_s=14.0, onset_s=16.0, duration_s=17.0)
    assert r["all_links_sensor_after_s"] is not None and r["all_links_sensor_after_s"] < 0.5, r
    assert r["detected"] and r["detection_time_s"] < 0.5, r
    assert r["false_alarms"] == [], r



@pytest.mark.regression
def test_stop_in_sensor_mode_sets_off_no_cascade_of_false_alarms() -> None:
    """The loss-jump trial on seed 3 (80 % loss from 14 s, a stop at 18 s, 4 s after it):
    the robots steering around the stopped one agitate a flock whose links are all in
    sensor mode; the own-manoeuvre hold and the lagging-track holes
    (``FDIParams.manoeuvre_hold_ticks``, ``lag_nis``) keep that from raising alarms on
    healthy robots (docs/design.md §5.9)."""
    r = loss_jump_trial(seed=3)
    assert r["detected"] and r["detection_time_s"] < 0.5, r
    assert r["false_alarms"] == [], r


@pytest.mark.regression
def test_sensor_mode_waits_for_the_flock_to_settle_after_a_stop_yet_sees_the_stop() -> None:
    """Seed 9 of the loss-jump trial, watched 12 s after the stop: the isolation
    manoeuvres make the flock ring for seconds and every tracker lags it. Sensor mode
    stands down after new suspects and after a robot's own hard command
    (``sensor_rearm_s``), yet the stopped robot is seen: its own track losing it (NIS
    beyond ``lost_nis``) keeps that link armed (docs/design.md §5.10)."""
    r = loss_jump_trial(seed=9, duration_s=30.0)
    assert r["detected"] and r["detection_time_s"] < 0.5, r
    assert r["false_alarms"] == [], r

# --------------------------------------------------------------------------- isolation
@pytest.mark.regression
def test_two_stops_with_and_without_fdi() -> None:
    """Figs. 3-4 as properties: two robots stop at 12 s in a formed flock (seed 0).

    Without FDI the healthy robots' velocity spread stays above 1 m/s for seconds, then
    the flock re-forms by itself (the stopped robots fall out of range). With FDI both
    stopped robots are detected, the spread is back under 1 m/s within 9 s, and no
    healthy robot enters a detected robot's danger_zone (docs/design.md §7)."""
    r = two_stops_trial(seed=0, onset_s=12.0, duration_s=24.0)
    assert r["no_fdi"]["time_above_1mps_after_onset_s"] > 2.0, r
    back = r["fdi"]["spread_back_under_1_after_s"]
    assert back is not None and back < 9.0, r
    assert r["fdi"]["detections"] >= 2, r
    assert r["fdi"]["zone_violations"] == 0, r


@pytest.mark.regression
def test_forced_sensor_mode_does_not_judge_a_robot_steering_by_flags_it_reported() -> None:
    """A robot at 30 % actuator effectiveness in a turning flock (seed 4, circle:50,
    every link forced into sensor mode) is detected within the 3-s limit, and no healthy
    robot is flagged: robot 2 flags the faulty robot at 12.54 s and turns onto a tangent
    around it, and robot 9, which hears that flag in 2's next packet without a quorum on
    the faulty robot, stands sensor mode down on 2 for ``sensor_rearm_s``."""
    from fdi.campaign import faulty_robot, run_trial, warm_start

    sim, prefix = warm_start(4, "circle:50")
    robot = faulty_robot(sim)
    tr = run_trial(sim, prefix, f"{robot}:scale=0.3", "sensor", "combined", horizon_s=3.5)
    assert tr.detection_time_s is not None and tr.detection_time_s < 3.0, tr
    assert tr.false_alarms == [], tr


@pytest.mark.parametrize("seed", [3, 15, 18])
def test_two_stops_seeds_that_once_collided_keep_apart_and_re_form(seed: int) -> None:
    """``examples/two-stops.toml`` on the seeds where isolation made healthy robots
    collide (0.001-0.002 m) and left them circling the zones: healthy robots keep more
    than d / 2 apart, none comes within 5.5 m of a stopped robot after flagging it, and
    every healthy robot ends within 10 % of the leader's speed (docs/design.md §7.10)."""
    import dataclasses
    from pathlib import Path

    from fdi.campaign import safety_figures, trajectory
    from fdi.scenario import load_scenario

    path = Path(__file__).resolve().parent.parent / "examples" / "two-stops.toml"
    cfg = dataclasses.replace(load_scenario(path), seed=seed)
    t, p, v, alarms = trajectory(Simulator(cfg), cfg.duration)
    stop = 20.0
    after = t >= stop
    s = safety_figures(t[after], p[after], v[after], alarms, [3, 6], stop, cfg.leader_speed)
    assert s["closest_healthy_m"] > cfg.flock.d / 2, s
    assert s["closest_to_faulty_after_own_alarm_m"] >= 5.5, s
    assert s["final_speed_error"] <= 0.10, s
    assert s["false_alarms"] == 0, s


@pytest.mark.parametrize("case_name", ["1bias n10 line @20 ge:0.05,0.3",
                                       "1random n10 line @20 ge:0.05,0.3"])
def test_a_faulty_robot_flying_with_the_flock_does_not_keep_it_ringing(case_name: str) -> None:
    """A bias or random fault keeps the robot flocking among the healthy ones. Its
    neighbours are pushed off by it as by a neighbour closer than d and are not turned
    onto tangents while it does not close on them (docs/design.md §7.15): the healthy
    spread is back under 1 m/s within 10 s of the detection, final speeds within 10 %,
    nobody within 5.5 m of the faulty robot after flagging it."""
    case = next(c for c in safety_cases() if c.name == case_name)
    s = safety_trial(case, 0)["fdi"]
    rec = s["spread_recovery_after_last_detection_s"]
    assert rec is not None and rec <= 10.0, s
    assert s["final_speed_error"] <= 0.10, s
    assert s["closest_to_faulty_after_own_alarm_m"] >= 5.5, s
    assert s["closest_healthy_m"] >= 3.5, s
    assert s["false_alarms"] == 0, s


@pytest.mark.regression
def test_a_stop_in_a_30_robot_flock_with_loss_sets_off_no_false_alarm_rings_away() -> None:
    """Seed 0 of the safety campaign's ``1stop n30 line @20 bernoulli:0.5``: robot 18,
    calm itself and beyond every report, three rings from the stopped robot, flagged its
    healthy neighbour 22 1.71 s after the stop in sensor mode, its window filled with the
    flock's ringing. Its tracks of its neighbours accelerate 9-15 m/s^2 there, so its
    sensor mode stands down (``ringing_mps2``, docs/design.md §5.10); the stop is still
    detected in packet-mode time."""
    case = next(c for c in safety_cases() if c.name == "1stop n30 line @20 bernoulli:0.5")
    s = safety_trial(case, 0)["fdi"]
    assert s["false_alarms"] == 0, s
    assert all(x is not None and x < 0.5 for x in s["detection_time_s"].values()), s
    assert s["closest_healthy_m"] >= 3.5, s
