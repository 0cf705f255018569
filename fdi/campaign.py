"""Detection trials: a fault injected into a formed flock, watched in one detection mode.

Shared by the tests and ``bench/fdi_campaign.py``. A trial warms a fault-free run up to
the onset once per (seed, leader, loss), snapshots it (``copy.deepcopy`` of the whole
simulator: world, agents, relay), and from the snapshot injects one fault and runs with
one mode and evaluation. Up to the onset every such run is the same fault-free run (the
mode and evaluation only decide which window is compared with which threshold, and the
fault-free prefix has no alarm, which the trial checks), so this equals running each
configuration from t = 0; ``tests/test_fdi.py`` checks that on one case.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.core.faults import Fault, parse_fault
from fdi.scenario import RunConfig
from fdi.sim import Simulator

ONSET_S = 12.0


@dataclass
class Trial:
    """Outcome of one fault in one mode: first alarm on the faulty robot by a healthy one
    (seconds after onset, or None), who raised it, and any alarm on a healthy robot."""

    fault: str
    detect: str
    evaluation: str
    seed: int
    leader: str
    loss: tuple[str, ...]
    detection_time_s: float | None
    detected_by: list[int]
    false_alarms: list[tuple[float, int, int]]
    prefix_false_alarms: int

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def warm_start(seed: int, leader: str, loss: tuple[str, ...] = (), onset_s: float = ONSET_S,
               base: RunConfig | None = None) -> tuple[Simulator, int]:
    """A fault-free simulator advanced to ``onset_s``; returns it and the prefix's alarm
    count (should be 0)."""
    base = base or RunConfig()
    cfg = dataclasses.replace(base, seed=seed, leader=leader, loss=tuple(loss), faults=(),
                              duration=max(base.duration, onset_s + 1.0))
    sim = Simulator(cfg)
    alarms = 0
    while sim.world.t < onset_s - 1e-9:
        sim.step()
        assert sim.last is not None
        alarms += int(sim.last.alarms.shape[0])
    return sim, alarms


def run_trial(snapshot: Simulator, prefix_alarms: int, fault_spec: str, detect: str,
              evaluation: str = "mean", horizon_s: float = 3.5) -> Trial:
    """From a warm snapshot, inject ``fault_spec`` (``KIND[=ARGS]`` on robot 0 ... given
    in full as ``ROBOT:KIND[=ARGS]``, onset now) and run ``horizon_s`` in mode
    ``detect``."""
    sim = copy.deepcopy(snapshot)
    onset = sim.world.t
    fault: Fault = parse_fault(f"{fault_spec}@{onset:.6f}")
    sim.world.inject(fault)
    cfg = sim.config
    det = dataclasses.replace(cfg.detection, detect=detect, evaluation=evaluation)
    cfg = dataclasses.replace(cfg, detection=det)
    params = cfg.agent_params()
    sim.agents.params = params
    sim.config = cfg
    first: float | None = None
    by: set[int] = set()
    false_alarms: list[tuple[float, int, int]] = []
    end = onset + horizon_s
    while sim.world.t < end - 1e-9:
        t = sim.world.t
        sim.step()
        assert sim.last is not None
        for a, b in sim.last.alarms.tolist():
            if a == fault.robot:
                continue  # the faulty robot's own conclusions are not the scheme's output
            if b == fault.robot:
                if first is None:
                    first = t - onset
                by.add(a)
            else:
                false_alarms.append((t, a, b))
    return Trial(fault_spec, detect, evaluation, cfg.seed, cfg.leader, cfg.loss, first,
                 sorted(by), false_alarms, prefix_alarms)


def faulty_robot(snapshot: Simulator) -> int:
    """A robot in the middle of the flock (the one nearest the healthy centroid), so
    every kind of fault has several healthy neighbours to see it."""
    p = snapshot.world.p
    return int(np.argmin(np.linalg.norm(p - p.mean(axis=0), axis=1)))


def loss_jump_trial(seed: int, jump_s: float = 14.0, onset_s: float = 18.0,
                    duration_s: float = 30.0) -> dict[str, Any]:
    """Loss 0 -> 80 % at ``jump_s``, a robot stops at ``onset_s``: when every healthy
    link is in sensor mode, the detection, and every false alarm up to ``duration_s``
    (the flock rings for seconds after the stop, so the run goes on 12 s past it)."""
    jump, onset = jump_s, onset_s
    warm, _ = warm_start(seed, "line", onset_s=12.0)
    robot = faulty_robot(warm)
    cfg = RunConfig(seed=seed, duration=duration_s, loss=(f"bernoulli:0.8@{jump}",),
                    faults=(parse_fault(f"{robot}:stop@{onset}"),))
    sim = Simulator(cfg)
    switched_at = None
    detected_at = None
    false_alarms = []
    for _ in range(cfg.ticks):
        t = sim.world.t
        sim.step()
        assert sim.last is not None
        links = sim.last.links
        healthy = links.owner != robot
        if switched_at is None and t >= jump and healthy.any() and np.all(
                links.mode[healthy] == 1):
            switched_at = t - jump
        for by, on in sim.last.alarms.tolist():
            if by == robot:
                continue
            if on == robot and t >= onset:
                detected_at = t - onset if detected_at is None else detected_at
            else:
                false_alarms.append((t, by, on))
    return {"seed": seed, "jump_s": jump, "all_links_sensor_after_s": switched_at,
            "fault": f"{robot}:stop@{onset}", "detected": detected_at is not None,
            "detection_time_s": detected_at, "false_alarms": false_alarms}


def two_stops_trial(seed: int, onset_s: float = 12.0, duration_s: float = 30.0
                    ) -> dict[str, Any]:
    """Figs. 3-4 as properties: two robots stop in a formed flock, with and without FDI."""
    warm, _ = warm_start(seed, "line", onset_s=onset_s)
    p = warm.world.p
    order = np.argsort(np.linalg.norm(p - p.mean(axis=0), axis=1))
    a, b = int(order[0]), int(order[1])
    onset = onset_s
    res: dict[str, Any] = {"seed": seed, "stopped": [a, b]}
    for fdi_on in (False, True):
        cfg = RunConfig(seed=seed, duration=duration_s,
                        faults=(parse_fault(f"{a}:stop@{onset}"), parse_fault(f"{b}:stop@{onset}")))
        cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection,
                                                                     enabled=fdi_on))
        sim = Simulator(cfg)
        healthy = np.ones(cfg.n, dtype=bool)
        healthy[[a, b]] = False
        spread, times = [], []
        detected_at: dict[tuple[int, int], float] = {}
        inside_at_detection: set[tuple[int, int]] = set()
        violations = []
        r_d = cfg.isolation.r_d
        for _ in range(cfg.ticks):
            t = sim.world.t
            sim.step()
            pt = sim.world.p
            vt = sim.world.v
            vh = vt[healthy]
            spread.append(float(np.linalg.norm(vh - vh.mean(axis=0), axis=1).max()))
            times.append(t)
            assert sim.last is not None
            for by, on in sim.last.alarms.tolist():
                if on in (a, b) and healthy[by]:
                    detected_at[(by, on)] = t
                    if np.linalg.norm(pt[by] - pt[on]) < r_d:
                        inside_at_detection.add((by, on))
            for (by, on) in detected_at:
                d = float(np.linalg.norm(pt[by] - pt[on]))
                if d < r_d and (by, on) not in inside_at_detection:
                    violations.append((t, by, on, d))
        spread_a = np.array(spread)
        t_a = np.array(times)
        after = t_a >= onset
        below = np.flatnonzero(after & (spread_a < 1.0))
        # first time the spread is back under 1 m/s for good
        back = None
        if below.size:
            above_after = np.flatnonzero(after & (spread_a >= 1.0))
            last_above = above_after.max() if above_after.size else None
            if last_above is None:
                back = 0.0
            elif last_above + 1 < t_a.size:
                back = float(t_a[last_above + 1] - onset)
        dt = cfg.dt
        res["fdi" if fdi_on else "no_fdi"] = {
            "time_above_1mps_after_onset_s": float(np.sum(after & (spread_a >= 1.0)) * dt),
            "max_violation_depth_m": max((r_d - v[3] for v in violations), default=0.0),
            "final_spread_mps": float(spread_a[-1]),
            "max_spread_last_5s_mps": float(spread_a[t_a >= t_a[-1] - 5].max()),
            "spread_back_under_1_after_s": back,
            "zone_violations": len(violations),
            "first_violation": violations[0] if violations else None,
            "detections": len(detected_at),
        }
    return res
