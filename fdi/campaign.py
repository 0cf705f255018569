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


@dataclass(frozen=True)
class SafetyCase:
    """One condition of the safety campaign: ``faults`` (kinds such as ``stop``,
    ``bias=3,0``, ``random=5``) go on ``robots``, or on the robots nearest the flock's
    centre at ``onset_s``; the run lasts ``after_s`` past the onset."""

    name: str
    n: int = 10
    leader: str = "line"
    onset_s: float = 20.0
    faults: tuple[str, ...] = ("stop", "stop")
    loss: tuple[str, ...] = ()
    after_s: float = 16.0
    robots: tuple[int, ...] = ()  # the faulty robots; () = the most central ones


def _central_robots(p: np.ndarray, q: int) -> list[int]:
    order = np.argsort(np.linalg.norm(p - p.mean(axis=0), axis=1), kind="stable")
    return [int(i) for i in order[:q]]


def trajectory(sim: Simulator, end_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        list[tuple[float, int, int]]]:
    """Step ``sim`` to ``end_s``: times, positions, velocities after each tick, alarms."""
    ts, ps, vs = [], [], []
    alarms: list[tuple[float, int, int]] = []
    while sim.world.t < end_s - 1e-9:
        t = sim.world.t
        sim.step()
        assert sim.last is not None
        alarms.extend((t, int(a), int(b)) for a, b in sim.last.alarms.tolist())
        ts.append(sim.world.t)
        ps.append(sim.world.p.copy())
        vs.append(sim.world.v.copy())
    return np.array(ts), np.array(ps), np.array(vs), alarms


def safety_figures(t: np.ndarray, p: np.ndarray, v: np.ndarray,
                   alarms: list[tuple[float, int, int]], faulty: list[int], onset_s: float,
                   leader_speed: float, reference: list[tuple[float, int, int]] | None = None
                   ) -> dict[str, Any]:
    """The safety campaign's figures of one run (``fdi.core.safety``): closest
    approaches, detections, false alarms, the spread's recovery and the final speeds.
    ``reference``: the alarms the "after detection" figures are taken from (default
    ``alarms``; a run without FDI takes its FDI twin's)."""
    from fdi.core.safety import closest_pair, safety_report

    n = p.shape[1]
    healthy = np.ones(n, dtype=bool)
    healthy[faulty] = False
    ref = alarms if reference is None else reference
    detected = {}
    for ts, by, on in ref:
        if on in faulty and healthy[by] and on not in detected:
            detected[on] = ts
    false = [(ts, by, on) for ts, by, on in alarms if healthy[by] and healthy[on]]
    last = max(detected.values(), default=onset_s)
    rep = safety_report(t, p, v, healthy, ref, onset_s, leader_speed)
    from_last = safety_report(t, p, v, healthy, ref, last, leader_speed)
    after_false = (closest_pair(t, p, np.flatnonzero(healthy), false[0][0]).distance_m
                   if false else None)
    return {
        "closest_healthy_m": rep.healthy.distance_m,
        "closest_healthy_pair": [rep.healthy.a, rep.healthy.b, rep.healthy.t_s],
        "closest_to_faulty_after_own_alarm_m": rep.faulty_after_own_alarm.distance_m,
        "closest_to_faulty_after_detection_m": rep.faulty_after_detection.distance_m,
        "closing_after_own_alarm_m": rep.closing_after_own_alarm_m,
        "detection_time_s": {str(f): (detected[f] - onset_s if f in detected else None)
                             for f in faulty},
        "false_alarms": len(false),
        "closest_healthy_after_false_alarm_m": after_false,
        "spread_recovery_s": rep.spread_recovery_s,
        "spread_recovery_after_last_detection_s": from_last.spread_recovery_s,
        "final_speed_error": rep.final_speed_error,
        "final_speeds_mps": list(rep.final_speeds_mps),
    }


def fault_free_figures(warm: Simulator, robots: list[int], end_s: float) -> dict[str, Any]:
    """The fault-free twin of a safety run (``warm`` continued to ``end_s`` with FDI and
    no fault): seconds from the onset until the velocity spread of the robots other than
    ``robots`` stays under 1 m/s (how long the flock takes to form by itself; 0 for a
    formed one), and its false alarms."""
    from fdi.core.safety import recovery_time, velocity_spread_series

    sim = copy.deepcopy(warm)
    onset = sim.world.t
    sim.config = dataclasses.replace(sim.config, faults=(), duration=end_s)
    t, _, v, alarms = trajectory(sim, end_s)
    others = np.setdiff1d(np.arange(v.shape[1]), robots)
    return {"spread_recovery_s": recovery_time(t, velocity_spread_series(v, others), onset),
            "false_alarms": len(alarms)}


def safety_trial(case: SafetyCase, seed: int) -> dict[str, Any]:
    """One run of ``case`` with FDI, its twin without FDI (same seed, same faults) and its
    fault-free twin with FDI (:func:`fault_free_figures`)."""
    warm, prefix = warm_start(seed, case.leader, case.loss, onset_s=case.onset_s,
                              base=RunConfig(n=case.n, init_side=50.0 * np.sqrt(case.n / 10)))
    onset = warm.world.t
    robots = list(case.robots) or _central_robots(warm.world.p, len(case.faults))
    faults = tuple(parse_fault(f"{r}:{kind}@{onset:.6f}")
                   for r, kind in zip(robots, case.faults, strict=True))
    end = onset + case.after_s
    out: dict[str, Any] = {"case": case.name, "seed": seed, "faulty": robots,
                           "faults": [f.spec for f in faults], "prefix_false_alarms": prefix}
    sim = copy.deepcopy(warm)
    for f in faults:
        sim.world.inject(f)
    sim.config = dataclasses.replace(sim.config, faults=faults, duration=end)
    t, p, v, alarms_fdi = trajectory(sim, end)
    out["fdi"] = safety_figures(t, p, v, alarms_fdi, robots, onset, sim.config.leader_speed)
    out["fault_free"] = fault_free_figures(warm, robots, end)
    cfg = dataclasses.replace(warm.config, faults=faults, duration=end)
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection, enabled=False))
    plain = Simulator(cfg)
    t, p, v, alarms = trajectory(plain, end)
    after = t >= onset
    out["no_fdi"] = safety_figures(t[after], p[after], v[after], alarms, robots, onset,
                                   cfg.leader_speed, reference=alarms_fdi)
    return out


def safety_cases() -> list[SafetyCase]:
    """The safety campaign's conditions: the paper's two-stops scenario, then a
    fractional grid over leader x onset (formed / not formed) x faults x flock size,
    each loss model taking turns, and one 50-robot case. ``two-stops`` is
    ``examples/two-stops.toml`` (robots 3 and 6 stop at 20 s), run 16 s past the stops."""
    kinds = {
        "1stop": ("stop",), "2stop": ("stop", "stop"), "3stop": ("stop", "stop", "stop"),
        "1bias": ("bias=3,0",), "2bias": ("bias=3,0", "bias=0,3"),
        "1random": ("random=5",), "mixed": ("stop", "bias=0,3", "random=5"),
    }
    losses = [(), ("bernoulli:0.5",), ("ge:0.05,0.3",), ("distance:0.0,0.6",)]
    cases = [SafetyCase("two-stops", robots=(3, 6))]
    i = 0
    for leader in ("line", "circle:80"):
        for onset in (20.0, 4.0):
            for name, faults in kinds.items():
                for n in (10, 30):
                    loss = losses[i % len(losses)]
                    i += 1
                    tag = f"{name} n{n} {leader} @{onset:g} {','.join(loss) or 'no loss'}"
                    cases.append(SafetyCase(tag, n, leader, onset, faults, loss))
    cases.append(SafetyCase("mixed n50 line @20 bernoulli:0.5", 50, "line", 20.0,
                            ("stop", "stop", "bias=0,3"), ("bernoulli:0.5",)))
    return cases
