"""Scaling benchmark of the in-process simulator and of the flocking law.

Run from the repository root::

    python bench/sim_scaling.py [--sizes 10,100,1000,10000]
                                [--out bench/results/sim_scaling.json]
                                [--seconds-per-case 3]

For every n it measures, each over a bounded wall time (``--seconds-per-case``, at
least ``MIN_STEPS`` steps, at most ``MAX_STEPS``):

- ``Simulator.step()`` at the paper's start density: ``RunConfig(n, init_side =
  50 sqrt(n / 10), seed = 0)``, i.e. 10 robots per 50 m x 50 m, as in paper §5;
- ``Simulator.step()`` at the density of a formed flock: the robots start on a
  hexagonal lattice of spacing d = 7 m at rest (about 18 robots within the 2r = 16.8 m
  sensing range of an interior robot);
- the law alone from the same start-density state: ``control_input`` (k-d tree) +
  ``dynamics.step`` on the true states, and the dense all-pairs ``control_input_dense``
  + ``dynamics.step`` where its n x n temporaries fit in memory; plus the largest
  difference between the two laws' inputs at that state, as a correctness check.

It prints a table and PASS/FAIL lines for the targets of docs/design.md §9.1 (sim at
n = 1000 >= 500 steps/s, at n = 10000 >= 50 steps/s, on the start-density figure) and
writes every number with machine information to JSON. It is a benchmark, not a test: it
exits 0 whatever the figures are.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy

from fdi.agent.params import FDIParams
from fdi.core.dynamics import step as dynamics_step
from fdi.core.flocking import FlockParams, control_input, control_input_dense
from fdi.runtime import tune_allocator
from fdi.scenario import RunConfig
from fdi.sim import Simulator
from fdi.world.leader import LeaderPath

DEFAULT_SIZES = (10, 100, 1000, 10000)
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sim_scaling.json"
SIM_WARMUP_STEPS = 5
LAW_WARMUP_STEPS = 2
MIN_STEPS = 3
MAX_STEPS = 200_000
WINDOW_S = 0.5
# control_input_dense holds ~10 live (n, n, 2) float64 temporaries at its peak.
DENSE_TEMPORARIES = 10
DEFAULT_DENSE_MAX_GB = 4.0
LATTICE_SPACING_M = 7.0
# (n, minimum start-density sim steps/s): the targets of docs/design.md §9.1.
TARGETS: tuple[tuple[int, float], ...] = ((1000, 500.0), (10000, 50.0))


@dataclass(frozen=True)
class Timing:
    """A bounded timing loop's result: the whole run, and its rate in consecutive windows
    of about ``WINDOW_S`` (the spread shows noise from other load on the machine)."""

    steps: int
    wall_s: float
    window_steps_per_s: tuple[float, ...] = ()
    cpu_s: float = 0.0  # this process's CPU time over the loop (time.process_time)
    minor_faults: int = 0  # minor page faults over the loop (see fdi/runtime.py)

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def steps_per_cpu_s(self) -> float:
        """Steps per second of this process's own CPU time: what the code does on one core
        when other load takes the CPU away (the targets are read on wall time)."""
        return self.steps / self.cpu_s if self.cpu_s > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        w = self.window_steps_per_s
        return {
            "steps": self.steps,
            "wall_s": self.wall_s,
            "steps_per_s": self.steps_per_s,
            "cpu_s": self.cpu_s,
            "steps_per_cpu_s": self.steps_per_cpu_s,
            "window_s": WINDOW_S,
            "window_steps_per_s_median": float(np.median(w)) if w else None,
            "window_steps_per_s_max": max(w) if w else None,
            "window_steps_per_s_min": min(w) if w else None,
            "n_windows": len(w),
            "minor_faults_per_step": self.minor_faults / self.steps if self.steps else None,
        }


def timed(fn: Callable[[], object], seconds: float, min_steps: int = MIN_STEPS,
          max_steps: int = MAX_STEPS) -> Timing:
    """Call ``fn`` until ``seconds`` have passed and at least ``min_steps`` calls are
    done, never more than ``max_steps`` calls."""
    steps = 0
    f0 = minor_faults()
    c0 = time.process_time()
    t0 = time.perf_counter()
    elapsed = 0.0
    win_start, win_steps = 0.0, 0
    windows: list[float] = []
    while steps < max_steps and (steps < min_steps or elapsed < seconds):
        fn()
        steps += 1
        win_steps += 1
        elapsed = time.perf_counter() - t0
        if elapsed - win_start >= WINDOW_S:
            windows.append(win_steps / (elapsed - win_start))
            win_start, win_steps = elapsed, 0
    return Timing(steps, elapsed, tuple(windows), time.process_time() - c0,
                  minor_faults() - f0)


def minor_faults() -> int:
    """This process's minor page faults so far (0 where the platform does not count)."""
    try:
        import resource
    except ImportError:
        return 0
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)


def host_reference(seconds: float = 1.0) -> float:
    """Rate (kernels/s) of a fixed numpy kernel that no fdi code enters: ~6,000-element
    gathers, arithmetic, a cosine and a sort, the mix of a simulator tick. Taken before
    and after the sizes, it says which state of the shared host (docs/design.md §9.1) a
    run's numbers come from."""
    rng = np.random.default_rng(0)
    x = rng.random(6000)
    idx = rng.integers(0, 6000, size=6000)
    xy = rng.random((6000, 2))

    def kernel() -> None:
        y = x.take(idx)
        z = np.sqrt(1.0 + 0.1 * y * y)
        np.cos(z)
        xy.take(idx, axis=0).sum(axis=0)
        np.sort(y)

    return timed(kernel, seconds).steps_per_s


def load_average() -> list[float] | None:
    """1/5/15-minute load averages, where the platform has them."""
    try:
        return list(os.getloadavg())
    except (AttributeError, OSError):
        return None


def start_side(n: int) -> float:
    """Side of the start box that keeps the paper's density (10 robots in [0, 50]^2)."""
    return 50.0 * math.sqrt(n / 10.0)


def hex_lattice(n: int, spacing: float, centre: tuple[float, float]) -> np.ndarray:
    """n points of a hexagonal lattice of the given spacing, in a roughly square patch
    centred on ``centre``: (n, 2)."""
    row_h = spacing * math.sqrt(3.0) / 2.0
    cols = max(1, math.ceil(math.sqrt(n * row_h / spacing)))
    rows = math.ceil(n / cols)
    r, c = np.divmod(np.arange(rows * cols)[:n], cols)
    pts = np.column_stack([spacing * (c + 0.5 * (r % 2)), row_h * r]).astype(float)
    pts -= pts.mean(axis=0)
    return pts + np.asarray(centre, dtype=float)


def pairs_per_robot(sim: Simulator) -> float:
    """Tracked (sensed) pairs per robot: robots within the 2r sensing range, on average."""
    return sim.agents.tracker.keys.size / sim.config.n


@dataclass
class SimCase:
    """The simulator at one starting state."""

    pairs_per_robot_start: float
    pairs_per_robot_end: float
    timing: Timing

    def to_dict(self) -> dict[str, Any]:
        return {
            "pairs_per_robot_after_warmup": self.pairs_per_robot_start,
            "pairs_per_robot_at_end": self.pairs_per_robot_end,
            **self.timing.to_dict(),
        }


def warm_up(sim: Simulator) -> None:
    for _ in range(SIM_WARMUP_STEPS):
        sim.step()


def bench_sim(sim: Simulator, seconds: float) -> SimCase:
    """Time ``sim.step()`` from its current (warmed-up) state."""
    before = pairs_per_robot(sim)
    timing = timed(sim.step, seconds)
    return SimCase(before, pairs_per_robot(sim), timing)


class LawLoop:
    """The law alone on true states: u = law(p, v, leader), then eq. (2)."""

    def __init__(self, law: Callable[..., np.ndarray], p: np.ndarray, v: np.ndarray,
                 t: float, path: LeaderPath, dt_s: float, params: FlockParams) -> None:
        self.law = law
        self.p = p.copy()
        self.v = v.copy()
        self.t = t
        self.path = path
        self.dt = dt_s
        self.params = params

    def step(self) -> None:
        pg, vg = self.path.state(self.t)
        u = self.law(self.p, self.v, pg, vg, self.params)
        self.p, self.v = dynamics_step(self.p, self.v, u, self.dt)
        self.t += self.dt


def dense_bytes(n: int) -> float:
    return float(n) * n * 2 * 8 * DENSE_TEMPORARIES


def available_memory_bytes() -> float | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        return None
    return None


def law_diff(p: np.ndarray, v: np.ndarray, pg: np.ndarray, vg: np.ndarray,
             params: FlockParams) -> tuple[float, float]:
    """max |control_input - control_input_dense| and max |control_input| at a state."""
    u_kd = control_input(p, v, pg, vg, params)
    u_dense = control_input_dense(p, v, pg, vg, params)
    return float(np.max(np.abs(u_kd - u_dense))), float(np.max(np.abs(u_kd)))


def bench_size(n: int, seconds: float, dense_limit_bytes: float, fdi: bool = False
               ) -> dict[str, Any]:
    params = FlockParams()
    out: dict[str, Any] = {"n": n, "load_average_before": load_average()}

    # 1. The simulator at the paper's start density.
    side = start_side(n)
    cfg = RunConfig(n=n, init_side=side, seed=0,
                    detection=FDIParams(enabled=fdi))
    sim = Simulator(cfg)
    out["init_side_m"] = side
    warm_up(sim)
    # Snapshot the warmed-up state for the law measurements, then time the sim from it.
    w = sim.world
    p0, v0, t0 = w.p.copy(), w.v.copy(), w.t
    pg0, vg0 = w.leader_state()
    sim_start = bench_sim(sim, seconds)
    out["sim_start_density"] = sim_start.to_dict()
    print(f"  n={n}: sim (start density) {sim_start.timing.steps_per_s:10.1f} steps/s "
          f"({sim_start.timing.steps_per_cpu_s:.1f} per CPU-s, "
          f"{sim_start.timing.to_dict()['minor_faults_per_step']:.1f} page faults/step), "
          f"{sim_start.pairs_per_robot_start:.2f} sensed pairs/robot", flush=True)

    # 2. The simulator on a formed-flock hexagonal lattice (at rest), same leader start.
    lat_sim = Simulator(cfg)
    lat_sim.world.p = hex_lattice(n, LATTICE_SPACING_M, lat_sim.world.path.start)
    lat_sim.world.v = np.zeros((n, 2))
    warm_up(lat_sim)
    lattice = bench_sim(lat_sim, seconds)
    out["sim_lattice_density"] = {"spacing_m": LATTICE_SPACING_M, **lattice.to_dict()}
    print(f"  n={n}: sim (lattice d=7)    {lattice.timing.steps_per_s:10.1f} steps/s, "
          f"{lattice.pairs_per_robot_start:.2f} sensed pairs/robot", flush=True)

    # 3a. The law alone, k-d tree, from the start-density state.
    kd = LawLoop(control_input, p0, v0, t0, w.path, cfg.dt, params)
    for _ in range(LAW_WARMUP_STEPS):
        kd.step()
    kd_timing = timed(kd.step, seconds)
    out["law_kdtree"] = kd_timing.to_dict()
    print(f"  n={n}: law k-d tree         {kd_timing.steps_per_s:10.1f} steps/s", flush=True)

    # 3b. The dense all-pairs law, where it fits; and the correctness check.
    need = dense_bytes(n)
    out["dense_estimated_peak_gb"] = need / 1e9
    if need > dense_limit_bytes:
        out["law_dense"] = None
        out["dense_skipped"] = f"memory: {need / 1e9:.1f} GB"
        out["check"] = None
        print(f"  n={n}: law dense            skipped (memory: {need / 1e9:.1f} GB > "
              f"{dense_limit_bytes / 1e9:.1f} GB limit)", flush=True)
        out["load_average_after"] = load_average()
        return out
    out["dense_skipped"] = None
    diff_start, umax_start = law_diff(p0, v0, pg0, vg0, params)
    lw = lat_sim.world
    lpg, lvg = lw.leader_state()
    diff_lat, umax_lat = law_diff(lw.p, lw.v, lpg, lvg, params)
    out["check"] = {
        "max_abs_diff_start_state": diff_start,
        "max_abs_u_start_state": umax_start,
        "max_abs_diff_lattice_state": diff_lat,
        "max_abs_u_lattice_state": umax_lat,
    }
    dense = LawLoop(control_input_dense, p0, v0, t0, w.path, cfg.dt, params)
    dense.step()  # warm-up
    dense_timing = timed(dense.step, seconds, min_steps=1)
    out["law_dense"] = dense_timing.to_dict()
    print(f"  n={n}: law dense            {dense_timing.steps_per_s:10.1f} steps/s, "
          f"max|u_kd - u_dense| = {diff_start:.2e} (start), {diff_lat:.2e} (lattice)",
          flush=True)
    out["load_average_after"] = load_average()
    return out


def git_commit() -> str | None:
    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() or None


def machine_info() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cpu_count": os.cpu_count(),
        "timestamp_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
    }


def evaluate_targets(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_n = {r["n"]: r for r in results}
    out = []
    for n, minimum in TARGETS:
        case = by_n[n]["sim_start_density"] if n in by_n else None
        measured = case["steps_per_s"] if case else None
        out.append({
            "n": n,
            "metric": "sim_start_density.steps_per_s",
            "min_steps_per_s": minimum,
            "measured_steps_per_s": measured,
            "median_window_steps_per_s": case["window_steps_per_s_median"] if case else None,
            "steps_per_cpu_s": case["steps_per_cpu_s"] if case else None,
            "passed": None if measured is None else bool(measured >= minimum),
        })
    return out


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def _pairs(case: dict[str, Any]) -> str:
    a, b = case["pairs_per_robot_after_warmup"], case["pairs_per_robot_at_end"]
    return f"{a:.1f} -> {b:.1f}"


def print_table(results: list[dict[str, Any]]) -> None:
    """The summary table. Pairs/robot are sensed (2r) pairs per robot at the start and at
    the end of the timed loop: the state moves while it is timed (a small flock forms
    within the window), so a rate is an average over that range of densities."""
    cols = [("n", 6), ("pairs/robot", 14), ("sim start", 10), ("sim start", 10),
            ("pairs/robot", 14),
            ("sim lattice", 11), ("law k-d", 9), ("law dense", 9), ("k-d/dense", 9),
            ("max|du|", 8)]
    subs = ["", "(start dens.)", "steps/s", "per CPU-s", "(lattice)", "steps/s", "steps/s",
            "steps/s",
            "", "kd-dense"]
    print(" | ".join(f"{name:>{w}}" for name, w in cols))
    print(" | ".join(f"{sub:>{w}}" for sub, (_, w) in zip(subs, cols, strict=True)))
    print("-" * (sum(w for _, w in cols) + 3 * (len(cols) - 1)))
    for r in results:
        kd = r["law_kdtree"]["steps_per_s"]
        dense = r["law_dense"]["steps_per_s"] if r["law_dense"] else None
        if dense is None:
            dense_s, ratio_s, diff_s = "skipped", "-", "-"
        else:
            dense_s, ratio_s = f"{dense:.1f}", f"{kd / dense:.1f}x"
            diff_s = f"{r['check']['max_abs_diff_start_state']:.1e}"
        row = [str(r["n"]), _pairs(r["sim_start_density"]),
               f"{r['sim_start_density']['steps_per_s']:.1f}",
               f"{r['sim_start_density']['steps_per_cpu_s']:.1f}", _pairs(r["sim_lattice_density"]),
               f"{r['sim_lattice_density']['steps_per_s']:.1f}", f"{kd:.1f}", dense_s, ratio_s,
               diff_s]
        print(" | ".join(f"{cell:>{w}}" for cell, (_, w) in zip(row, cols, strict=True)))
    for r in results:
        if r["dense_skipped"]:
            print(f"n={r['n']}: dense skipped ({r['dense_skipped']})")


def parse_sizes(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"sizes must be integers like 10,100: {text!r}") from None
    if not sizes or any(s < 1 for s in sizes):
        raise argparse.ArgumentTypeError(f"sizes must be integers >= 1: {text!r}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=parse_sizes, default=list(DEFAULT_SIZES),
                    help="comma-separated robot counts (default 10,100,1000,10000)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help="JSON output path (default bench/results/sim_scaling.json)")
    ap.add_argument("--fdi", action="store_true",
                    help="run the agents' fault detection and isolation too (the "
                    "foundation figure, the default, is flocking + sensing + tracking)")
    ap.add_argument("--seconds-per-case", type=float, default=3.0,
                    help="wall time per measurement (default 3)")
    ap.add_argument("--dense-max-gb", type=float, default=DEFAULT_DENSE_MAX_GB,
                    help="skip the dense law above this estimated peak memory (default 4; "
                         "also capped at half the available memory)")
    args = ap.parse_args(argv)
    seconds: float = max(0.0, args.seconds_per_case)

    limit = args.dense_max_gb * 1e9
    avail = available_memory_bytes()
    if avail is not None:
        limit = min(limit, 0.5 * avail)

    # As every fdi command does at start (fdi/runtime.py).
    info = {**machine_info(), "allocator_tuned": tune_allocator()}
    print(f"sim scaling benchmark: sizes {args.sizes}, {seconds:g} s per case, "
          f"{info['cpu_count']} CPUs, numpy {info['numpy']}, scipy {info['scipy']}",
          flush=True)
    load = load_average()
    if load is not None and load[0] > 0.5:
        print(f"note: 1-min load average is {load[0]:.2f} before the run; other processes "
              "on this machine will lower (and add noise to) the figures", flush=True)
    ref_before = host_reference()
    print(f"host reference (fixed numpy kernel, no fdi code): {ref_before:.0f} kernels/s",
          flush=True)
    t_start = time.perf_counter()
    results = [bench_size(n, seconds, limit, args.fdi) for n in args.sizes]
    total = time.perf_counter() - t_start
    ref_after = host_reference()
    print(f"host reference after the sizes: {ref_after:.0f} kernels/s", flush=True)

    print()
    print_table(results)
    print()
    targets = evaluate_targets(results)
    for tg in targets:
        if tg["passed"] is None:
            verdict, got = "SKIP", "not measured"
        else:
            verdict = "PASS" if tg["passed"] else "FAIL"
            got = (f"{tg['measured_steps_per_s']:.1f} steps/s (median over "
                   f"{WINDOW_S:g} s windows {_fmt(tg['median_window_steps_per_s'])}; "
                   f"{_fmt(tg['steps_per_cpu_s'])} per CPU-second)")
        print(f"{verdict}: sim at n={tg['n']} >= {tg['min_steps_per_s']:g} steps/s "
              f"(start density): {got}")
    print(f"total wall time {total:.1f} s")

    report = {
        "benchmark": "sim_scaling",
        "machine": info,
        "settings": {
            "sizes": args.sizes,
            "seconds_per_case": seconds,
            "min_steps": MIN_STEPS,
            "max_steps": MAX_STEPS,
            "sim_warmup_steps": SIM_WARMUP_STEPS,
            "law_warmup_steps": LAW_WARMUP_STEPS,
            "dense_limit_gb": limit / 1e9,
            "start_density": "RunConfig(n, init_side=50*sqrt(n/10), seed=0)",
            "fdi": args.fdi,
            "lattice": f"hexagonal, spacing {LATTICE_SPACING_M} m, zero velocity",
            "flock_params": dataclasses.asdict(FlockParams()),
        },
        "host_reference_kernels_per_s": {"before": ref_before, "after": ref_after},
        "results": results,
        "targets": targets,
        "total_wall_s": total,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
