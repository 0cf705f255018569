"""Whole-run properties of the FDI scheme: no false alarms, adaptivity, Figs. 3-4."""

from __future__ import annotations

import pytest

from fdi.campaign import loss_jump_trial, two_stops_trial
from fdi.scenario import RunConfig
from fdi.sim import Simulator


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



def test_stop_in_sensor_mode_sets_off_no_cascade_of_false_alarms() -> None:
    """The campaign's loss-jump trial on seed 3 (80 % loss from 14 s, a stop at 18 s, 4 s
    after it): the robots steering around the stopped one agitate a flock whose links
    are all in sensor mode. Before the own-manoeuvre hold and the lagging-track holes
    (``AgentParams.fdi.manoeuvre_hold_ticks`` / ``lag_nis``) this seed gave 3 false
    alarms, and each falsely flagged robot was then steered around in turn."""
    r = loss_jump_trial(seed=3)
    assert r["detected"] and r["detection_time_s"] < 0.5, r
    assert r["false_alarms"] == [], r


def test_sensor_mode_waits_for_the_flock_to_settle_after_a_stop_yet_sees_the_stop() -> None:
    """Seed 9 of the loss-jump trial watched 12 s after the stop. The isolation
    manoeuvres make the flock ring for seconds and every tracker lags it. With no
    stand-down this seed gave 3 false alarms within 4 s of the stop (from 20.6 s); with
    a stand-down after new suspects only, 4 between 20.8 and 27 s (each victim then
    steered around in turn). Sensor mode now also stands down after a robot's own hard
    command (``sensor_rearm_s``). Standing down on the stopped robot too would miss it
    (its neighbours' commands jump as it stops, before their windows alarm): its own
    track losing it (NIS beyond ``lost_nis``) keeps that link armed."""
    r = loss_jump_trial(seed=9, duration_s=30.0)
    assert r["detected"] and r["detection_time_s"] < 0.5, r
    assert r["false_alarms"] == [], r

# --------------------------------------------------------------------------- isolation
def test_two_stops_with_and_without_fdi() -> None:
    """Figs. 3-4 as properties: two robots stop at 12 s in a formed flock (seed 0).

    Measured (see the issue note; 5 seeds with ``bench/fdi_campaign.py``): without FDI
    the healthy robots' velocity spread is above 1 m/s for ~4-6 s and the flock then
    re-forms by itself, because at 16 m/s the stopped robots fall out of communication
    range within a second (the paper's Fig. 3 shows a broken flock; that part does not
    reproduce here). With FDI both stopped robots are detected at once, the spread is
    back under 1 m/s for good within ~5-8 s, and no healthy robot enters a detected
    robot's dangerous zone: the zone is placed from the latest reading, eq. (25) is
    tested on the velocity the flocking command would give, and the tangents are drawn
    to r_d + 0.2 m (the reading's error). Before those three changes robots went up to
    1.4 m deep into it."""
    r = two_stops_trial(seed=0, onset_s=12.0, duration_s=24.0)
    assert r["no_fdi"]["time_above_1mps_after_onset_s"] > 2.0, r
    back = r["fdi"]["spread_back_under_1_after_s"]
    assert back is not None and back < 9.0, r
    assert r["fdi"]["detections"] >= 2, r
    assert r["fdi"]["zone_violations"] == 0, r


def test_forced_sensor_mode_does_not_judge_a_robot_steering_by_flags_it_reported() -> None:
    """A robot at 30 % actuator effectiveness in a turning flock (seed 4, circle:50,
    every link forced into sensor mode) is detected within the 3-s limit, and robot 9
    no longer flags healthy robot 2 at 13.12 s. Robot 2 flagged the faulty robot at
    12.54 s and turned onto a tangent around it; robot 9 heard that flag in 2's next
    packet but had no quorum on the faulty robot, so its flocking model of 2 was wrong.
    A new flag in a neighbour's packet now stands sensor mode down on that neighbour
    for ``sensor_rearm_s``."""
    from fdi.campaign import faulty_robot, run_trial, warm_start

    sim, prefix = warm_start(4, "circle:50")
    robot = faulty_robot(sim)
    tr = run_trial(sim, prefix, f"{robot}:scale=0.3", "sensor", "combined", horizon_s=3.5)
    assert tr.detection_time_s is not None and tr.detection_time_s < 3.0, tr
    assert tr.false_alarms == [], tr
