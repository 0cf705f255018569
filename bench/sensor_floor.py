"""Sensor-mode noise floor: how large a fault sensor mode can see, against sensor noise.

Run from the repository root::

    python bench/sensor_floor.py [--scales 1,0.5,0.2,0.1] [--seeds 3] [--jobs 2]
                                 [--out bench/results/sensor_floor.json]

Sensor mode (paper §3.2) has a limit of 3 s for a 3 m/s^2 bias and a random 5 m/s^2
fault (docs/design.md §5). This measures whether what it detects at the default noise is
set by the estimator or by the information in the readings; the result is
docs/design.md §5.12. For each noise scale s (range and bearing sigma times s;
localisation noise unchanged) and each seed it warms a fault-free flock up to 12 s
(``fdi.campaign.warm_start``), then from that snapshot:

- runs 8 s more fault-free with every link forced into sensor mode and no threshold
  (nothing is ever flagged), and records every healthy link's sensor evaluation J_s
  (the windowed mean for bias, the eq. 9 energy for random);
- injects ``bias=3,0`` (evaluated by the mean) and ``random=5`` (by the energy) on the
  robot nearest the flock's centre and records J_s of every healthy observer of it for
  3.5 s.

From the fault-free runs of a scale it sets the threshold ``fdi calibrate`` would set
(1.25 x the sup, eq. 10) and reports when the fault's J_s first exceeds it: the best
detection time any threshold with no false alarm on those runs could give. The
thresholds shipped in ``fdi/data/thresholds.json`` are not used. A benchmark, not a test:
it exits 0 whatever the figures are.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import multiprocessing as mp
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from fdi.runtime import tune_allocator

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sensor_floor.json"
FAULT_FREE_S = 8.0
HORIZON_S = 3.5
LIMIT_S = 3.0
MARGIN = 1.25
FAULTS = (("bias=3,0", "mean"), ("random=5", "energy"))


def _run(sim: Any, seconds: float, faulty: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Step ``seconds``; return (t, J_s) of the links a healthy robot watches on the
    faulty robot (``faulty`` given) or of every link between healthy robots (None)."""
    ts, js = [], []
    end = sim.world.t + seconds
    while sim.world.t < end - 1e-9:
        t = sim.world.t
        sim.step()
        out = sim.last
        if out.alarms.shape[0]:
            raise RuntimeError("an alarm with the threshold off: the bench is misconfigured")
        lk = out.links
        if faulty is None:
            sel = lk.j_sensor >= 0
        else:
            sel = (lk.j_sensor >= 0) & (lk.nbr == faulty) & (lk.owner != faulty)
        ts.append(np.full(int(sel.sum()), t))
        js.append(lk.j_sensor[sel])
    return np.concatenate(ts), np.concatenate(js)


def _job(args: tuple[float, int]) -> dict[str, Any]:
    from fdi.agent.params import FDIParams
    from fdi.campaign import faulty_robot, warm_start
    from fdi.core.faults import parse_fault
    from fdi.scenario import RunConfig

    scale, seed = args
    base = RunConfig()
    noise = dataclasses.replace(base.noise, range_sigma=base.noise.range_sigma * scale,
                                bearing_sigma_deg=base.noise.bearing_sigma_deg * scale)
    out: dict[str, Any] = {"scale": scale, "seed": seed}
    for fault, evaluation in FAULTS:
        det = FDIParams(detect="sensor", evaluation=evaluation,
                        threshold_packet=1e9, threshold_sensor=1e9)
        cfg = dataclasses.replace(base, noise=noise, detection=det)
        snap, _ = warm_start(seed, "line", base=cfg)
        robot = faulty_robot(snap)
        sim = copy.deepcopy(snap)
        _, j_free = _run(sim, FAULT_FREE_S, None)
        sim = copy.deepcopy(snap)
        onset = sim.world.t
        sim.world.inject(parse_fault(f"{robot}:{fault}@{onset:.6f}"))
        t_f, j_f = _run(sim, HORIZON_S, robot)
        out[fault] = {"evaluation": evaluation, "robot": robot,
                      "healthy_j": j_free.tolist(), "fault_t": (t_f - onset).tolist(),
                      "fault_j": j_f.tolist()}
    return out


def summarise(jobs: list[dict[str, Any]], scales: list[float]) -> list[dict[str, Any]]:
    rows = []
    for scale in scales:
        mine = [j for j in jobs if j["scale"] == scale]
        for fault, evaluation in FAULTS:
            healthy = np.concatenate([np.asarray(j[fault]["healthy_j"]) for j in mine])
            th = MARGIN * float(healthy.max())
            times = []
            medians = []
            for j in mine:
                t = np.asarray(j[fault]["fault_t"])
                v = np.asarray(j[fault]["fault_j"])
                over = t[v > th]
                times.append(float(over.min()) if over.size else None)
                late = v[t >= 2.0]
                medians.append(float(np.median(late)) if late.size else float("nan"))
            detected = [x for x in times if x is not None and x < LIMIT_S]
            rows.append({
                "scale": scale, "fault": fault, "evaluation": evaluation,
                "healthy_p50": float(np.percentile(healthy, 50)),
                "healthy_p99": float(np.percentile(healthy, 99)),
                "healthy_p999": float(np.percentile(healthy, 99.9)),
                "healthy_max": float(healthy.max()), "threshold": th,
                "fault_median_after_2s": float(np.nanmedian(medians)),
                "detection_times_s": times,
                "detected_within_limit": len(detected), "seeds": len(mine),
            })
    return rows


def main() -> None:
    tune_allocator()  # as every fdi command does (the pool workers too)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", default="1,0.5,0.2,0.1",
                    help="noise scales (range and bearing sigma x s), comma-separated")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    work = [(s, seed) for s in scales for seed in range(args.seeds)]
    t0 = time.perf_counter()
    jobs = []
    with mp.get_context("spawn").Pool(args.jobs, initializer=tune_allocator) as pool:
        for i, res in enumerate(pool.imap_unordered(_job, work), 1):
            jobs.append(res)
            print(f"  [{i}/{len(work)}] scale {res['scale']:g} seed {res['seed']} done "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = summarise(jobs, scales)
    print(f"\nsensor mode, fault on the robot nearest the centre at 12 s; J_th = {MARGIN} x "
          f"the sup of healthy J_s over the scale's {FAULT_FREE_S:g}-s fault-free runs")
    print(f"{'scale':>6} {'bearing':>8} | {'fault':>9} {'eval':>6} | {'healthy p50':>11} "
          f"{'p99':>6} {'max':>6} {'J_th':>6} | {'fault J':>7} | detected < {LIMIT_S:g} s")
    for r in rows:
        times = ", ".join("-" if x is None else f"{x:.2f}" for x in r["detection_times_s"])
        print(f"{r['scale']:>6g} {0.5 * r['scale']:>7.3g}° | {r['fault']:>9} "
              f"{r['evaluation']:>6} | {r['healthy_p50']:>11.2f} {r['healthy_p99']:>6.2f} "
              f"{r['healthy_max']:>6.2f} {r['threshold']:>6.2f} | "
              f"{r['fault_median_after_2s']:>7.2f} | {r['detected_within_limit']}/"
              f"{r['seeds']} ({times})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "benchmark": "sensor_floor", "python": platform.python_version(),
        "settings": {"scales": scales, "seeds": args.seeds, "fault_free_s": FAULT_FREE_S,
                     "horizon_s": HORIZON_S, "margin": MARGIN, "limit_s": LIMIT_S},
        "rows": rows, "wall_s": time.perf_counter() - t0}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
