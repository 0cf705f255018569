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
import json
import platform
import time
from pathlib import Path

from fdi.executor import make_executor
from fdi.experiments.sweeps import (
    FAULT_FREE_S,
    FLOOR_HORIZON_S,
    FLOOR_LIMIT_S,
    FLOOR_MARGIN,
    sensor_floor_job,
    summarise_floor,
)
from fdi.runtime import tune_allocator

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sensor_floor.json"


def main() -> None:
    tune_allocator()  # as every fdi command does (the pool workers too)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", default="1,0.5,0.2,0.1",
                    help="noise scales (range and bearing sigma x s), comma-separated")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    work = [(s, seed) for s in scales for seed in range(args.seeds)]
    t0 = time.perf_counter()
    executor = make_executor(args.jobs, args.scheduler)

    def progress(done: int, total: int) -> None:
        print(f"  [{done}/{total}] done ({time.perf_counter() - t0:.0f} s)", flush=True)

    try:
        jobs = executor.map(sensor_floor_job, work, progress)
    finally:
        executor.close()
    rows = summarise_floor(jobs, scales)
    print(f"\nsensor mode, fault on the robot nearest the centre at 12 s; J_th = "
          f"{FLOOR_MARGIN} x the sup of healthy J_s over the scale's {FAULT_FREE_S:g}-s "
          f"fault-free runs")
    print(f"{'scale':>6} {'bearing':>8} | {'fault':>9} {'eval':>6} | {'healthy p50':>11} "
          f"{'p99':>6} {'max':>6} {'J_th':>6} | {'fault J':>7} | detected < "
          f"{FLOOR_LIMIT_S:g} s")
    for r in rows:
        times = ", ".join("-" if x is None else f"{x:.2f}" for x in r["detection_times_s"])
        print(f"{r['scale']:>6g} {0.5 * r['scale']:>7.3g}° | {r['fault']:>9} "
              f"{r['evaluation']:>6} | {r['healthy_p50']:>11.2f} {r['healthy_p99']:>6.2f} "
              f"{r['healthy_max']:>6.2f} {r['threshold']:>6.2f} | "
              f"{r['fault_median_after_2s']:>7.2f} | {r['detected_within_limit']}/"
              f"{len(r['seeds'])} ({times})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "benchmark": "sensor_floor", "python": platform.python_version(),
        "settings": {"scales": scales, "seeds": args.seeds, "fault_free_s": FAULT_FREE_S,
                     "horizon_s": FLOOR_HORIZON_S, "margin": FLOOR_MARGIN,
                     "limit_s": FLOOR_LIMIT_S},
        "rows": rows, "wall_s": time.perf_counter() - t0}, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
