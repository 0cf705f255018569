"""Run metrics shared by both backends (docs/design.md §4.12): flock cohesion and FDI
outcomes.

The simulator and the emulator's recorder feed one :class:`RunObserver` tick by tick with
ground truth and what the agents reported; it writes the record and builds the summary,
so the two backends' records and summaries are made by the same code.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from fdi.core.links import MODE_PACKET, MODE_SENSOR, LinkDiag
from fdi.core.metrics import (
    min_distance_between,
    min_pair_distance,
    nearest_neighbour_distances,
    velocity_spread,
)
from fdi.netem.channel import LossModel
from fdi.record import RecordWriter
from fdi.scenario import RunConfig

FLOCKED_SPREAD_MPS = 0.5
FLOCKED_SPACING_TOL = 0.10


class FlockMonitor:
    """Running flock metrics over healthy robots, sampled every ``every`` ticks.

    "Flocked" means: velocity spread under 0.5 m/s and mean nearest-neighbour distance
    within 10 % of d (docs/design.md §8.4).
    """

    def __init__(self, config: RunConfig, every: int = 10) -> None:
        self.config = config
        self.every = every
        self.healthy = np.ones(config.n, dtype=bool)
        for f in config.faults:
            self.healthy[f.robot] = False
        self.flocked_at_s: float | None = None
        self.min_pair_after_5s = float("inf")
        self.spread_series: list[tuple[float, float]] = []

    def sample(self, k: int, t: float, p: np.ndarray, v: np.ndarray) -> None:
        if k % self.every:
            return
        spread = velocity_spread(v, self.healthy)
        self.spread_series.append((t, spread))
        if t >= 5.0 and self.config.n > 1:
            self.min_pair_after_5s = min(self.min_pair_after_5s, min_pair_distance(p))
        if self.flocked_at_s is None and self.config.n > 1:
            nn = nearest_neighbour_distances(p[self.healthy]).mean()
            d = self.config.flock.d
            if spread < FLOCKED_SPREAD_MPS and abs(nn - d) < FLOCKED_SPACING_TOL * d:
                self.flocked_at_s = t

    def summary(self, p: np.ndarray, v: np.ndarray) -> dict[str, Any]:
        h = self.healthy
        nn = nearest_neighbour_distances(p[h]) if h.sum() > 1 else np.array([np.inf])
        return {
            "final_velocity_spread_mps": velocity_spread(v, h),
            "final_mean_speed_mps": float(np.linalg.norm(v[h].mean(axis=0))),
            "final_mean_nn_distance_m": float(nn.mean()),
            "min_pair_distance_after_5s_m": self.min_pair_after_5s,
            "flocked_at_s": self.flocked_at_s,
        }


def link_true_loss(loss: LossModel, links: LinkDiag, p_true: np.ndarray, t: float,
                   r: float) -> np.ndarray:
    """The loss each monitored link really had at ``t`` (what its PLR estimate targets):
    the channel's loss for a sender within r, 1 beyond (the radio does not reach)."""
    if links.owner.size == 0:
        return np.zeros(0)
    src, dst = links.nbr, links.owner
    d = p_true[src] - p_true[dst]
    dist = np.hypot(d[:, 0], d[:, 1])
    out = loss.true_loss(src, dst, t, dist)
    return np.where(dist < r, out, 1.0)


class FDIMonitor:
    """Detections, false alarms, isolation distance, mode use and PLR error
    (docs/design.md §4.12).

    Only alarms raised by healthy robots count: a faulty robot's software still runs, but
    what it concludes is not the scheme's output.
    """

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.n = config.n
        self.faults = {f.robot: f for f in config.faults}
        self.healthy = np.ones(config.n, dtype=bool)
        for f in config.faults:
            self.healthy[f.robot] = False
        self.first_alarm: dict[int, float] = {}
        self.detected_by: dict[int, set[int]] = {f: set() for f in self.faults}
        self.false_alarms: list[dict[str, Any]] = []
        self.min_dist_faulty = float("inf")
        self.mode_ticks = np.zeros(2, dtype=np.int64)
        self.plr_err_sum = 0.0
        self.plr_err_n = 0
        self.alarm_log: list[dict[str, Any]] = []

    def on_tick(self, t: float, p_true: np.ndarray, alarms: np.ndarray, links: LinkDiag,
                true_loss: np.ndarray) -> list[dict[str, Any]]:
        """Feed one tick; returns the alarm events of the tick (for the record)."""
        events = []
        for by, on in np.asarray(alarms, dtype=np.int64).reshape(-1, 2).tolist():
            f = self.faults.get(on)
            kind = "detection" if f is not None and t >= f.onset_s - 1e-9 else "false_alarm"
            ev = {"t_s": t, "by": by, "on": on, "kind": kind, "by_healthy": bool(self.healthy[by])}
            events.append(ev)
            self.alarm_log.append(ev)
            if not self.healthy[by]:
                continue
            if kind == "detection":
                self.first_alarm.setdefault(on, t)
                self.detected_by[on].add(by)
            else:
                self.false_alarms.append({"robot": on, "by": by, "t_s": t})
        active = [r for r, f in self.faults.items() if t >= f.onset_s - 1e-9]
        if active:
            self.min_dist_faulty = min(self.min_dist_faulty, min_distance_between(
                p_true, np.flatnonzero(self.healthy), np.array(active)))
        healthy_owner = self.healthy[links.owner]
        self.mode_ticks[MODE_PACKET] += int(((links.mode == MODE_PACKET) & healthy_owner).sum())
        self.mode_ticks[MODE_SENSOR] += int(((links.mode == MODE_SENSOR) & healthy_owner).sum())
        ok = np.isfinite(links.plr) & np.isfinite(true_loss)
        self.plr_err_sum += float(np.abs(links.plr[ok] - true_loss[ok]).sum())
        self.plr_err_n += int(ok.sum())
        return events

    def summary(self) -> dict[str, Any]:
        faults = []
        for robot, f in sorted(self.faults.items()):
            first = self.first_alarm.get(robot)
            faults.append({
                "robot": robot, "kind": f.kind, "spec": f.spec, "onset_s": f.onset_s,
                "detected": first is not None, "first_alarm_s": first,
                "detection_time_s": None if first is None else first - f.onset_s,
                "detected_by": sorted(self.detected_by[robot]),
            })
        total = int(self.mode_ticks.sum())
        n_det = sum(1 for f in faults if f["detected"])
        return {
            "faults": faults,
            "false_alarms": self.false_alarms,
            "correct_detection_rate": n_det / len(faults) if faults else None,
            "min_distance_to_faulty_m": self.min_dist_faulty if self.faults else None,
            "mode_fraction": {
                "packet": self.mode_ticks[MODE_PACKET] / total if total else None,
                "sensor": self.mode_ticks[MODE_SENSOR] / total if total else None,
            },
            "plr_estimate_error": self.plr_err_sum / self.plr_err_n if self.plr_err_n else None,
        }


def link_rows(k: int, links: LinkDiag, true_loss: np.ndarray) -> np.ndarray:
    """Record rows (``fdi.record.LINK_COLUMNS``) for one tick's link diagnostics."""
    m = links.owner.size
    return np.column_stack([
        np.full(m, k, dtype=float), links.owner, links.nbr, links.mode, links.plr,
        links.j_packet, links.j_sensor, links.flagged, true_loss,
    ]) if m else np.zeros((0, 9))


class RunObserver:
    """What both backends observe of a run: fed once per tick with ground truth and the
    agents' reports, it keeps the flock and FDI monitors and (given ``out_dir``) writes
    the run directory; :meth:`summary` is the summary both backends share.

    Parameters
    ----------
    config
        The run's configuration (``params.json`` is its ``to_dict()``).
    out_dir
        Run directory to write, or None for metrics only.
    metric_every
        Ticks between flock-metric samples.
    thresholds
        The detection thresholds in force (default: the configuration's own); an observer
        on another host than the world gets them from the world's served config.
    """

    def __init__(self, config: RunConfig, out_dir: str | Path | None = None, *,
                 metric_every: int = 10, thresholds: dict[str, float] | None = None) -> None:
        self.config = config
        self.flock = FlockMonitor(config, every=metric_every)
        self.fdi = FDIMonitor(config)
        self.loss = config.loss_model()
        if thresholds is None and config.detection.enabled:
            thresholds = config.thresholds_used()
        self.thresholds = thresholds if config.detection.enabled else None
        self.writer = (RecordWriter(out_dir, config.n, config.to_dict())
                       if out_dir is not None else None)
        self.ticks = 0

    def add_crashes(self, crashes: tuple[tuple[int, float], ...]) -> None:
        """Count crashed robots as faulty (a ``crash`` is not one of the world's actuator
        faults: the emulator's launcher injects it by killing the robot's process)."""
        for robot, t in crashes:
            self.fdi.faults[robot] = SimpleNamespace(  # type: ignore[assignment]
                robot=robot, kind="crash", onset_s=t, spec=f"{robot}:crash@{t:g}")
            self.fdi.healthy[robot] = False
            self.fdi.detected_by.setdefault(robot, set())
            self.flock.healthy[robot] = False

    def tick(self, k: int, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray,
             u_cmd: np.ndarray, alarms: np.ndarray, links: LinkDiag) -> list[dict[str, Any]]:
        """Observe tick ``k`` at time ``t`` s: true positions ``p`` (n, 2) m and velocities
        ``v`` (n, 2) m/s at the tick, the inputs of the step ``u`` applied and ``u_cmd``
        commanded (n, 2) m/s^2, the tick's new alarms ``(by, on)`` and the per-link
        diagnostics; returns the tick's alarm events."""
        self.flock.sample(k, t, p, v)
        true_loss = link_true_loss(self.loss, links, p, t, self.config.flock.r)
        events = self.fdi.on_tick(t, p, alarms, links, true_loss)
        if self.writer is not None:
            self.writer.frame(k, t, p, v, u, u_cmd)
            self.writer.links(link_rows(k, links, true_loss))
            for ev in events:
                self.writer.event(ev)
        self.ticks = k + 1
        return events

    def summary(self, p_final: np.ndarray, v_final: np.ndarray, *, backend: str,
                wall_s: float | None, steps_per_s: float | None,
                rejected_inputs: dict[str, Any], **extra: Any) -> dict[str, Any]:
        """The run's summary from the final true state (``p_final``, ``v_final``): the
        part both backends share, then ``extra`` (a backend's own entries)."""
        cfg = self.config
        return {
            "backend": backend,
            "n": cfg.n,
            "seed": cfg.seed,
            "duration_s": cfg.duration,
            "ticks": cfg.ticks,
            "wall_s": wall_s,
            "steps_per_s": steps_per_s,
            "thresholds": self.thresholds,
            **self.fdi.summary(),
            **self.flock.summary(p_final, v_final),
            "rejected_inputs": rejected_inputs,
            **extra,
        }

    def write_summary(self, summary: dict[str, Any]) -> None:
        if self.writer is not None:
            self.writer.summary(summary)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
