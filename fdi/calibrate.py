"""Threshold calibration (paper eq. 10): J_th = margin * sup of J over fault-free runs.

For every evaluation (``mean``, ``energy``) and mode (``packet``, ``sensor``), fault-free
runs under the configured noise give the largest valid evaluation any healthy robot
computed for any neighbour (for the energy, also eq. (9) over windows short of
``min_fill``, which the agent judges too); the threshold is that sup times ``margin``.
Sensor-mode sups count from ``sensor_arm_after_s`` on (the time sensor alarms are
armed). The runs cover leader on a line and on circle:100, no loss and 50 % Bernoulli
loss.

Held-out seeds then check the thresholds: every tick, every valid window of both banks
(packet and sensor) of every link is compared with its bank's threshold, whatever mode
the link is in and without the sensor-mode stand-down. A window over its threshold is an
*exceedance*. The held-out counts (``held_out.false_alarms`` in the output: runs with an
exceedance, and exceedances per link-tick) are therefore an upper bound on the false
alarms a robot would raise, by evaluation and mode, not a count of them. The method and
the shipped thresholds' figures: docs/design.md §5.3.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.core.residuals import ENERGY_TAU, EVALUATIONS, WindowBank
from fdi.executor import Executor, LocalExecutor
from fdi.scenario import RunConfig
from fdi.sim import Simulator

MODES = ("packet", "sensor")
VARIANTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("line", ()), ("line", ("bernoulli:0.5",)),
    ("circle:100", ()), ("circle:100", ("bernoulli:0.5",)),
)


@dataclass(frozen=True)
class RunPeaks:
    """Per run: the sup of J over healthy links for each (evaluation, mode), and per
    threshold candidate the count of (link, tick) exceedances (the held-out check)."""

    seed: int
    leader: str
    loss: tuple[str, ...]
    sup: dict[str, dict[str, float]]
    sup_time_s: dict[str, dict[str, float | None]]
    exceed: dict[str, dict[str, int]]
    first_exceed_s: dict[str, dict[str, float | None]]
    link_ticks: dict[str, int]
    wall_s: float


def judged(bank: WindowBank, evaluation: str) -> tuple[np.ndarray, np.ndarray]:
    """``(J, judged)`` per link of ``bank``: what the agent compares with J_th for
    ``evaluation`` (``mean`` or ``energy``). The valid windows' evaluation; for the
    energy also eq. (9) over the whole window of those short of ``min_fill``
    (docs/design.md §5.2)."""
    j, valid = bank.evaluate(evaluation)
    if evaluation != "energy":
        return j, valid
    j_tau, partial = bank.evaluate(ENERGY_TAU)
    return np.where(valid, j, j_tau), partial


def fault_free_peaks(base: RunConfig, seed: int, leader: str, loss: tuple[str, ...],
                     thresholds: dict[str, dict[str, float]] | None = None) -> RunPeaks:
    """Run one fault-free configuration and read both banks of every robot each tick."""
    cfg = dataclasses.replace(
        base, seed=seed, leader=leader, loss=loss, faults=(),
        detection=dataclasses.replace(base.detection, enabled=True, detect="adaptive",
                                      threshold_packet=1e300, threshold_sensor=1e300))
    sim = Simulator(cfg)
    agents = sim.agents
    arm = cfg.detection.sensor_arm_after_s
    sup = {e: {m: 0.0 for m in MODES} for e in EVALUATIONS}
    sup_t: dict[str, dict[str, float | None]] = {e: {m: None for m in MODES} for e in EVALUATIONS}
    exceed = {e: {m: 0 for m in MODES} for e in EVALUATIONS}
    first: dict[str, dict[str, float | None]] = {e: {m: None for m in MODES} for e in EVALUATIONS}
    ticks = {m: 0 for m in MODES}
    t0 = time.perf_counter()
    for _ in range(cfg.ticks):
        t = sim.world.t
        sim.step()
        for mode, bank in (("packet", agents.packet_bank), ("sensor", agents.sensor_bank)):
            if mode == "sensor" and t < arm:
                continue
            for ev in EVALUATIONS:
                j, valid = judged(bank, ev)
                if not valid.any():
                    continue
                jv = j[valid]
                peak = float(jv.max())
                if peak > sup[ev][mode]:
                    sup[ev][mode], sup_t[ev][mode] = peak, t
                if thresholds is not None:
                    n_over = int((jv > thresholds[ev][mode]).sum())
                    exceed[ev][mode] += n_over
                    if n_over and first[ev][mode] is None:
                        first[ev][mode] = t
            ticks[mode] += int(bank.count.size)
    return RunPeaks(seed, leader, loss, sup, sup_t, exceed, first, ticks,
                    time.perf_counter() - t0)


def _job(args: tuple[RunConfig, int, str, tuple[str, ...], Any]) -> RunPeaks:
    return fault_free_peaks(*args)


def calibrate(base: RunConfig, runs: int = 10, held_out: int = 10, margin: float = 1.25,
              first_seed: int = 1000, n_jobs: int = 1,
              progress: Callable[[int, int], None] | None = None,
              executor: Executor | None = None) -> dict[str, Any]:
    """Calibrate on seeds ``first_seed ..``, check on the next ``held_out`` seeds; the
    runs go to ``executor`` (``fdi.executor``; default ``n_jobs`` local processes)."""
    if runs < 1 or held_out < 0 or not (margin >= 1.0 and math.isfinite(margin)):
        raise ValueError("need runs >= 1, held_out >= 0 and a finite margin >= 1")
    cal_jobs = [(base, first_seed + s, leader, loss, None)
                for s in range(runs) for leader, loss in VARIANTS]
    hold_seeds = [first_seed + runs + s for s in range(held_out)]
    total = len(cal_jobs) + held_out * len(VARIANTS)
    done = [0]

    def step(i: int, n: int) -> None:
        if progress:
            progress(done[0] + i, total)

    ex = executor or LocalExecutor(n_jobs)
    cal = ex.map(_job, cal_jobs, step)
    done[0] = len(cal_jobs)
    thresholds = {e: {m: margin * max(r.sup[e][m] for r in cal) for m in MODES}
                  for e in EVALUATIONS}
    hold_jobs = [(base, s, leader, loss, thresholds) for s in hold_seeds
                 for leader, loss in VARIANTS]
    hold = ex.map(_job, hold_jobs, step)

    def variant_name(r: RunPeaks) -> str:
        return f"{r.leader}" + (f" + {','.join(r.loss)}" if r.loss else "")

    false_alarms: dict[str, dict[str, Any]] = {}
    for e in EVALUATIONS:
        false_alarms[e] = {}
        for m in MODES:
            runs_with = [r for r in hold if r.exceed[e][m] > 0]
            lt = sum(r.link_ticks[m] for r in hold)
            false_alarms[e][m] = {
                "runs_with_false_alarm": len(runs_with),
                "runs": len(hold),
                "run_false_alarm_rate": len(runs_with) / len(hold) if hold else None,
                "link_tick_exceedance_rate": sum(r.exceed[e][m] for r in hold) / lt if lt
                else None,
                "which": [f"seed {r.seed} {variant_name(r)} at {r.first_exceed_s[e][m]:.2f} s"
                          for r in runs_with],
                "held_out_sup": max((r.sup[e][m] for r in hold), default=None),
            }
    return {
        "format": "fdi-thresholds/1",
        "thresholds": thresholds,
        "margin": margin,
        "method": "J_th = margin * sup over fault-free calibration runs of the largest valid "
                  "evaluation a healthy robot computed for a neighbour (eq. 10), the energy "
                  "also over windows short of min_fill as eq. (9) writes it (holes count "
                  f"zero); sensor mode from t = {base.detection.sensor_arm_after_s} s",
        "calibration": {
            "seeds": sorted({r.seed for r in cal}),
            "variants": [f"{lead}" + (f" + {','.join(loss)}" if loss else "")
                         for lead, loss in VARIANTS],
            "duration_s": base.duration,
            "noise": dataclasses.asdict(base.noise),
            "windows": {"packet": base.detection.packet_window,
                        "sensor": base.detection.sensor_window},
            "sup": {e: {m: max(r.sup[e][m] for r in cal) for m in MODES} for e in EVALUATIONS},
            "per_run_sup": [{"seed": r.seed, "variant": variant_name(r), "sup": r.sup,
                             "at_s": r.sup_time_s} for r in cal],
        },
        "held_out": {"seeds": hold_seeds, "false_alarms": false_alarms},
    }
