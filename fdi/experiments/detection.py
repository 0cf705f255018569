"""Figs. 5 and 6: the proposed scheme against the ``uio`` and ``hinf`` baselines.

Every run warms a fault-free flock up to ``ONSET_S`` (a formed flock), snapshots it
(simulator and observers, ``copy.deepcopy``), and from the snapshot injects the run's
faults on q robots drawn from the seed and watches ``HORIZON_S`` seconds:

- ``proposed``: the robots' own FDI (``fdi.agent``), flagging and isolating for real,
  at thresholds ``kappa`` times the shipped ones;
- ``uio`` and ``hinf``: :class:`~fdi.core.uio.FlockUIOBank` on every robot's own tracks
  and :class:`~fdi.core.hinf.CentralFilter` on every robot's packets through the same
  lossy channel (robot -> unit links, the run's loss model and seed), watching a flock
  whose robots run the flocking law and flag nobody (the baselines ignore faulty robots
  and steer around none, as in the paper; a detection here changes nobody's motion).

**Fair comparison.** Before any faulty run, each method's threshold is set on the same
fault-free runs (seeds of their own, ``CALIBRATION_SEED_OFFSET`` on): each run's peak
score over the horizon (the largest evaluation any healthy unit reached, in that
method's units; for ``proposed`` the largest evaluation-over-shipped-threshold ratio in
the mode in force) and the threshold the smallest value that at most ``alpha`` of those
peaks exceed. All three methods are thus at the same false-alarm rate on those runs
(``calibration.json`` states it), and the faulty runs report the false alarms they
really raised. With the thresholds unknown until the calibration runs are done, a sweep
runs in two phases.

Columns beyond the common ones: ``fault``, ``threshold``, ``peak_faulty`` (the largest
score on a faulty robot, for the ROC curves), ``peak_healthy``, ``false_robots``
(healthy robots flagged), ``rank_failures`` (UIO pair-ticks whose rank condition
failed).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fdi.core.faults import parse_fault
from fdi.core.hinf import CentralFilter, HinfParams, isolate
from fdi.core.keyed import align, key_observer, key_other
from fdi.core.residuals import WindowBank, WindowParams
from fdi.core.uio import FlockUIOBank, UIOParams
from fdi.scenario import RunConfig
from fdi.sim import Simulator

METHODS = ("proposed", "uio", "hinf")
ONSET_S = 12.0
HORIZON_S = 4.0
OBSERVE_LEAD_S = 3.0  # observers start this long before the onset (windows fill)
CALIBRATION_SEED_OFFSET = 100_000
BIG = 1e9  # threshold scale that never alarms: the proposed scheme's scores only
UIO_WINDOW = 200  # ticks, as sensor mode (the UIO reads the same tracks)
HINF_WINDOW = 50  # ticks, as packet mode (the unit reads packets)
HINF_MAX_FAULTS = 3
ALPHA = 0.05


@dataclass(frozen=True)
class DetectTask:
    """One warm-up and, from its snapshot, one run per entry of ``qs`` (q faulty robots;
    q = 0 is a fault-free calibration run). ``values[i]`` is the swept value of run i.
    ``thresholds``: per method (None: a calibration task)."""

    experiment: str
    seed: int
    n: int
    qs: tuple[int, ...]
    values: tuple[float, ...]
    fault: str = "bias=3,0"
    loss: tuple[str, ...] = ("bernoulli:0.2",)
    onset_s: float = ONSET_S
    horizon_s: float = HORIZON_S
    thresholds: dict[str, float] | None = None
    measure_cpu: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


def faulty_robots(seed: int, n: int, q: int) -> list[int]:
    """The q faulty robots of a run, drawn from the seed."""
    if q == 0:
        return []
    rng = np.random.default_rng([seed, 101, q])
    return sorted(int(x) for x in rng.choice(n, size=q, replace=False))


def set_threshold_scale(sim: Simulator, scale: float) -> None:
    """The robots' four thresholds (packet/sensor, mean/energy) at ``scale`` times the
    configured (shipped) ones."""
    base = sim.config.agent_params().fdi
    prm = sim.agents.params
    sim.agents.params = dataclasses.replace(prm, fdi=dataclasses.replace(
        prm.fdi, threshold_packet=base.threshold_packet * scale,
        threshold_sensor=base.threshold_sensor * scale,
        threshold_packet_energy=base.threshold_packet_energy * scale,
        threshold_sensor_energy=base.threshold_sensor_energy * scale))


class Observers:
    """The two baselines watching one simulator, with their windows (mean evaluation)."""

    def __init__(self, cfg: RunConfig) -> None:
        n = cfg.n
        self.n = n
        self.uio = FlockUIOBank(UIOParams(flock=cfg.flock, dt=cfg.dt))
        self.uio_bank = WindowBank(WindowParams(UIO_WINDOW))
        self.hinf = CentralFilter(n, HinfParams(
            flock=cfg.flock, dt=cfg.dt, pos_sigma=max(cfg.noise.pos_sigma, 1e-4),
            vel_sigma=max(cfg.noise.vel_sigma, 1e-4), max_faults=HINF_MAX_FAULTS))
        self.hinf_bank = WindowBank(WindowParams(HINF_WINDOW))
        self.hinf_bank.align(np.arange(n, dtype=np.int64))
        self.loss = cfg.loss_model()
        self.unit = n  # the unit's id on the channel (robot j -> unit links)
        self.cpu_ns = {"uio": 0, "hinf": 0}
        self.ticks = 0

    def tick(self, k: int, t: float, obs: Any, agents: Any
             ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """After the agents acted on tick ``k``: ``((by, on, J) of the UIO pairs with a
        valid window, J per robot of the unit (-1 where no valid window))``."""
        c0 = time.process_time_ns()
        tr = agents.tracker
        y = obs.own_p[tr.observer] + tr.dp
        keys, r = self.uio.step(agents.ids[tr.observer], tr.target, y, tr.age, agents.ids,
                                obs.own_p, obs.own_v, obs.leader_p, obs.leader_v)
        bank = self.uio_bank
        bank.align(np.union1d(bank.keys, keys))
        idx, _ = align(bank.keys, keys)
        present = np.zeros(bank.keys.size, dtype=bool)
        present[idx] = True
        rr = np.zeros((bank.keys.size, 2))
        rr[idx] = r
        bank.push(k, present, rr)
        j, valid = bank.evaluate("mean")
        uio = (key_observer(bank.keys[valid]), key_other(bank.keys[valid]), j[valid])
        if bank.keys.size > 4 * self.n * self.n:  # forget links long gone
            bank.align(bank.keys[bank.count > 0])
        c1 = time.process_time_ns()
        src = np.arange(self.n)
        lost = self.loss.drop(src, np.full(self.n, self.unit), np.full(self.n, k), t,
                              np.zeros(self.n))
        present_h, f_hat = self.hinf.step(~lost, obs.own_p, obs.own_v, obs.leader_p,
                                          obs.leader_v)
        self.hinf_bank.push(k, present_h, f_hat)
        jh, vh = self.hinf_bank.evaluate("mean")
        c2 = time.process_time_ns()
        self.cpu_ns["uio"] += c1 - c0
        self.cpu_ns["hinf"] += c2 - c1
        self.ticks += 1
        return uio, np.where(vh, jh, -1.0)


class Board:
    """One method's outcome over a run: first alarm per faulty robot, false (by, on)
    pairs, and the peak scores on faulty and healthy robots (alarms by healthy robots,
    or by the unit, ``by = -1``, only)."""

    def __init__(self, n: int, faulty: list[int], threshold: float | None) -> None:
        self.healthy = np.ones(n + 1, dtype=bool)  # index n: the unit (by = -1)
        self.healthy[faulty] = False
        self.faulty = set(faulty)
        self.threshold = threshold
        self.first: dict[int, float] = {}
        self.false_pairs: set[tuple[int, int]] = set()
        self.peak_faulty: float | None = 0.0
        self.peak_healthy: float | None = 0.0

    def see(self, t: float, by: np.ndarray, on: np.ndarray, score: np.ndarray | None,
            alarm: np.ndarray | None = None) -> None:
        by = np.asarray(by, dtype=np.intp)
        on = np.asarray(on, dtype=np.intp)
        ok = self.healthy[by] & (by != on)
        on_faulty = ~self.healthy[on]
        if score is not None:
            s = np.asarray(score, dtype=float)
            if (ok & on_faulty).any():
                self.peak_faulty = max(self.peak_faulty or 0.0,
                                       float(s[ok & on_faulty].max()))
            if (ok & ~on_faulty).any():
                self.peak_healthy = max(self.peak_healthy or 0.0,
                                        float(s[ok & ~on_faulty].max()))
            if alarm is None:
                alarm = s > self.threshold if self.threshold is not None else np.zeros(
                    s.size, dtype=bool)
        if alarm is None:
            return
        hit = ok & np.asarray(alarm, dtype=bool)
        if not hit.any():
            return
        for b, o in zip(by[hit].tolist(), on[hit].tolist(), strict=True):
            if o in self.faulty:
                self.first.setdefault(o, t)
            else:
                self.false_pairs.add((b, o))

    def row(self, onset: float, q: int) -> dict[str, Any]:
        times = [self.first[f] - onset for f in sorted(self.first)]
        false_robots = {o for _, o in self.false_pairs}
        judged = q + len(false_robots)
        return {
            "detected": len(self.first),
            "detection_time_s": float(np.mean(times)) if times else None,
            "false_alarms": len(self.false_pairs),
            "false_robots": len(false_robots),
            "correct_detection_rate": len(self.first) / judged if judged else None,
            "peak_faulty": self.peak_faulty if self.faulty else None,
            "peak_healthy": self.peak_healthy,
        }


def _warm(task: DetectTask) -> tuple[Simulator, Observers]:
    cfg = RunConfig(n=task.n, seed=task.seed, loss=task.loss,
                    duration=task.onset_s + task.horizon_s + 1.0)
    sim = Simulator(cfg)
    set_threshold_scale(sim, BIG)
    obs = Observers(cfg)
    start = task.onset_s - OBSERVE_LEAD_S
    while sim.world.t < task.onset_s - 1e-9:
        k, t = sim.world.k, sim.world.t
        o = sim.world.observe()
        sim.step()
        if t >= start - 1e-9:
            obs.tick(k, t, o, sim.agents)
    return sim, obs


def _inject(sim: Simulator, faulty: list[int], fault: str) -> float:
    onset = sim.world.t
    for r in faulty:
        sim.world.inject(parse_fault(f"{r}:{fault}@{onset:.6f}"))
    return onset


def _passive(sim: Simulator, obs: Observers, faulty: list[int], task: DetectTask,
             scores: bool) -> tuple[dict[str, Board], float]:
    """The baselines on one run, and with ``scores`` the proposed scheme's scores (its
    thresholds at ``BIG``: it never alarms). Without, the robots' FDI is off: the same
    motion (nobody is flagged either way), five times faster."""
    th = task.thresholds or {}
    boards = {m: Board(task.n, faulty, th.get(m)) for m in METHODS}
    _inject(sim, faulty, task.fault)
    sim.agents.keep_scores = scores
    if not scores:
        fdi_off(sim)
    ticks = round(task.horizon_s / sim.config.dt)
    unit = np.full(task.n, -1)
    robots = np.arange(task.n)
    t0 = time.perf_counter()
    for _ in range(ticks):
        k, t = sim.world.k, sim.world.t
        o = sim.world.observe()
        sim.step()
        (ub, uo, uj), hj = obs.tick(k, t, o, sim.agents)
        boards["uio"].see(t, ub, uo, uj)
        valid = hj >= 0
        scores = np.where(valid, hj, 0.0)
        alarm = None
        if th.get("hinf") is not None:
            _, alarm = isolate(scores, th["hinf"], HINF_MAX_FAULTS)
        boards["hinf"].see(t, unit, robots, scores, alarm)
        if sim.agents.scores is not None:
            by, on, ratio = sim.agents.scores
            boards["proposed"].see(t, by, on, ratio * BIG,
                                   np.zeros(ratio.size, dtype=bool))
    return boards, time.perf_counter() - t0


def _active(sim: Simulator, faulty: list[int], task: DetectTask, kappa: float
            ) -> tuple[Board, float, int]:
    """The proposed scheme flagging and isolating at ``kappa`` x the shipped thresholds;
    returns the board, the wall time and the CPU ns of the steps."""
    set_threshold_scale(sim, kappa)
    sim.agents.keep_scores = False
    board = Board(task.n, faulty, None)
    _inject(sim, faulty, task.fault)
    ticks = round(task.horizon_s / sim.config.dt)
    t0, c0 = time.perf_counter(), time.process_time_ns()
    for _ in range(ticks):
        t = sim.world.t
        sim.step()
        assert sim.last is not None
        a = sim.last.alarms
        if a.shape[0]:
            board.see(t, a[:, 0], a[:, 1], None, np.ones(a.shape[0], dtype=bool))
    return board, time.perf_counter() - t0, time.process_time_ns() - c0


def fdi_off(sim: Simulator) -> None:
    """Turn the robots' FDI off in a running simulator (nobody reads packets, nobody is
    flagged; the flocking law and the tracking go on as before)."""
    cfg = sim.config
    sim.config = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection,
                                                                        enabled=False))
    prm = sim.agents.params
    sim.agents.params = dataclasses.replace(prm, fdi=dataclasses.replace(prm.fdi,
                                                                         enabled=False))


def _no_fdi_cpu_ns(sim: Simulator, ticks: int) -> int:
    """CPU ns of ``ticks`` simulator steps with FDI off (the flocking law, tracking,
    world): what the proposed scheme's CPU is measured against."""
    fdi_off(sim)
    c0 = time.process_time_ns()
    for _ in range(ticks):
        sim.step()
    return time.process_time_ns() - c0


def detection_task(task: DetectTask) -> dict[str, Any]:
    """Run a task; returns ``{"rows": [...], "cpu": [...]}`` (rows per run and method).

    A calibration task (no thresholds) runs each q passively with every method scored.
    An evaluation task runs each q twice: the baselines on a flock whose robots flag
    nobody, and the proposed scheme for real; with ``extra["roc"]`` also the proposed
    scheme never alarming for q = 1 (its peak scores for the ROC curves)."""
    sim0, obs0 = _warm(task)
    rows: list[dict[str, Any]] = []
    cpu: list[dict[str, Any]] = []
    dt = sim0.config.dt
    ticks = round(task.horizon_s / dt)
    calibrating = task.thresholds is None
    for q, value in zip(task.qs, task.values, strict=True):
        faulty = faulty_robots(task.seed, task.n, q)
        sim, obs = copy.deepcopy((sim0, obs0))
        obs.cpu_ns = {"uio": 0, "hinf": 0}
        obs.uio.rank_failures = obs.uio.pair_ticks = 0
        boards, wall_p = _passive(sim, obs, faulty, task, scores=calibrating)
        walls = {"uio": wall_p, "hinf": wall_p, "proposed": wall_p}
        if not calibrating:
            assert task.thresholds is not None
            board, wall_a, cpu_on = _active(copy.deepcopy(sim0), faulty, task,
                                            task.thresholds["proposed"])
            if task.extra.get("roc") and q == 1:
                s2, o2 = copy.deepcopy((sim0, obs0))
                never, _ = _passive(s2, o2, faulty, task, scores=True)
                board.peak_faulty = never["proposed"].peak_faulty
                board.peak_healthy = never["proposed"].peak_healthy
            else:
                board.peak_faulty = board.peak_healthy = None
            boards["proposed"] = board
            walls["proposed"] = wall_a
            if task.measure_cpu:
                off = _no_fdi_cpu_ns(copy.deepcopy(sim0), ticks)
                per = 1e-6 / (ticks * task.n)
                cpu.append({"experiment": task.experiment, "seed": task.seed, "n": task.n,
                            "value": value, "proposed": max(cpu_on - off, 0) * per,
                            "uio": obs.cpu_ns["uio"] * per, "hinf": obs.cpu_ns["hinf"] * per})
        for m in METHODS:
            b = boards[m]
            row = {"experiment": task.experiment, "method": m, "seed": task.seed,
                   "n": task.n, "q": q, "loss": ",".join(task.loss) or "none",
                   "value": value, "fault": task.fault,
                   "threshold": (task.thresholds or {}).get(m), "wall_s": walls[m],
                   **b.row(task.onset_s, q)}
            if m == "uio":
                row["rank_failures"] = obs.uio.rank_failures
            rows.append(row)
    return {"rows": rows, "cpu": cpu}


def calibrate_threshold(peaks: list[float], alpha: float) -> tuple[float, float]:
    """The smallest threshold that at most ``alpha`` of the runs' ``peaks`` exceed, and
    the false-alarm rate it gives on them."""
    a = np.sort(np.asarray(peaks, dtype=float))
    allowed = math.floor(alpha * a.size + 1e-9)
    th = float(a[a.size - allowed - 1]) if a.size > allowed else 0.0
    th = max(th, 1e-12)
    return th, float((a > th).sum()) / a.size
