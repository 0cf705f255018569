"""FDI under deadline misses: ``--late P`` (docs/design.md §3.7).

Each robot's command of a tick misses its deadline with probability P and its actuator
holds its last command. For P in {0.01, 0.05} this counts the fault-free 30-s runs with
a false alarm (seeds 100-109, held out from the calibration; no loss and 50 % Bernoulli
loss, which puts most links in sensor mode) and runs the fault catalog of
``bench/fdi_campaign.py`` (its ``FAULTS`` and limits, the trials of ``fdi.campaign``) at
P and at 0, from the same seeds. Prints tables and writes ``bench/results/fdi_late.json``.

    python bench/fdi_late.py [--quick] [--jobs 2] [--only falsealarm naive detect] [--merge]

``--quick``: 3 fault-free seeds of 20 s and 2 detection seeds. The ``naive`` part runs the
fault-free seeds without loss at the largest P with receivers that ignore the applied
tick in packets (judging every step against the command of the tick before it), to show
what the applied tick is for. ``--only PART ...`` with ``--merge`` runs some parts and
keeps the others in the JSON (each part records its seeds and duration).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fdi_campaign import FAULTS, MODES, _pool_map, detect_rows  # bench/ is no package

from fdi.runtime import tune_allocator

LATES = (0.01, 0.05)
LOSSES: tuple[tuple[str, ...], ...] = ((), ("bernoulli:0.5",))
EVALUATION = "combined"  # the default


def _fault_free_job(args: tuple[int, float, tuple[str, ...], float, bool]) -> dict[str, Any]:
    from fdi.scenario import RunConfig
    from fdi.sim import Simulator

    seed, late, loss, duration, naive = args
    cfg = RunConfig(seed=seed, loss=loss, late=late, duration=duration)
    t0 = time.process_time()
    sim = Simulator(cfg)
    if naive:  # receivers that ignore the applied tick in packets (what §3.7 avoids)
        update = sim.agents.packet_gen.update
        sim.agents.packet_gen.update = (  # type: ignore[method-assign]
            lambda keys, tick, v, u, applied=None: update(keys, tick, v, u))
    s = sim.run()
    return {"seed": seed, "late": late, "loss": list(loss), "duration_s": duration,
            "naive": naive,
            "false_alarms": s["false_alarms"], "mode_fraction": s["mode_fraction"],
            "final_velocity_spread_mps": s["final_velocity_spread_mps"],
            "cpu_s": time.process_time() - t0}


def _detect_job(args: tuple[int, str, float]) -> list[dict[str, Any]]:
    from fdi.scenario import RunConfig

    seed, leader, late = args
    return detect_rows(seed, leader, (EVALUATION,), base=RunConfig(late=late), late=late)


def _fmt(xs: list[float | None]) -> str:
    """``ok/n median max`` of detection times (max '-' if one was missed)."""
    got = [x for x in xs if x is not None]
    med = f"{np.median(got):.2f}" if got else "-"
    mx = f"{max(got):.2f}" if got and len(got) == len(xs) else "-"
    return f"{med:>6} {mx:>6}"


def _fault_free_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Runs with a false alarm per (P, loss), printed."""
    out = []
    for p in sorted({r["late"] for r in rows}):
        for loss in LOSSES:
            rs = [r for r in rows if r["late"] == p and r["loss"] == list(loss)]
            if not rs:
                continue
            runs_fa = sum(bool(r["false_alarms"]) for r in rs)
            sens = float(np.mean([r["mode_fraction"]["sensor"] or 0.0 for r in rs]))
            out.append({"late": p, "loss": list(loss), "runs": len(rs),
                        "runs_with_false_alarm": runs_fa,
                        "false_alarms": sum(len(r["false_alarms"]) for r in rs),
                        "sensor_share": sens})
            print(f"  late {p:<5} loss {','.join(loss) or 'none':<14} runs with a false "
                  f"alarm {runs_fa}/{len(rs)} (alarms {out[-1]['false_alarms']}); "
                  f"sensor-mode share {sens:.1%}")
    return out


PARTS = ("falsealarm", "naive", "detect")


def main() -> None:
    tune_allocator()
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="3 fault-free seeds of 20 s, 2 detection seeds")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fdi_late.json"))
    ap.add_argument("--only", nargs="*", default=list(PARTS),
                    help=f"parts to run, of {' '.join(PARTS)} (default all)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the other parts already in --out (each part records its "
                    "seeds and duration)")
    args = ap.parse_args()
    fa_seeds = list(range(100, 103) if args.quick else range(100, 110))
    duration = 20.0 if args.quick else 30.0
    det_seeds = list(range(2) if args.quick else range(5))
    out = Path(args.out)
    t0 = time.perf_counter()
    result: dict[str, Any] = {}
    if args.merge and out.exists():
        result = json.loads(out.read_text())
    result.update({
        "benchmark": "fdi_late",
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "git_commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True,
                                     text=True, cwd=Path(__file__).parent).stdout.strip(),
        "late": list(LATES), "evaluation": EVALUATION,
    })
    settings = {"quick": args.quick, "seeds": fa_seeds, "duration_s": duration}
    def fault_free_part(conds: list[tuple[Any, ...]], title: str) -> dict[str, Any]:
        t_part = time.perf_counter()
        rows = _pool_map(_fault_free_job, conds, args.jobs, args.scheduler)
        print(title)
        return {**settings, "rows": rows, "summary": _fault_free_summary(rows),
                "wall_s": time.perf_counter() - t_part}

    if "falsealarm" in args.only:
        result["fault_free"] = fault_free_part(
            [(s, p, loss, duration, False) for p in LATES for loss in LOSSES for s in fa_seeds],
            f"\nFault-free {duration:g}-s runs, seeds {fa_seeds[0]}..{fa_seeds[-1]}, "
            "line leader, adaptive mode")
    if "naive" in args.only:
        result["naive"] = fault_free_part(
            [(s, max(LATES), (), duration, True) for s in fa_seeds],
            f"\nThe same, receivers ignoring the applied tick in packets (P = {max(LATES)}, "
            "no loss)")
    if "detect" in args.only:
        t_part = time.perf_counter()
        jobs = [(s, lead, p) for p in (0.0, *LATES) for s in det_seeds
                for lead in ("line", "circle:50")]
        rows = [r for part in _pool_map(_detect_job, jobs, args.jobs, args.scheduler)
                for r in part]
        print(f"\nDetection (fault at 12 s into a formed flock, {EVALUATION}; "
              f"{len(det_seeds)} seeds; within limit, median and max s after onset, "
              "false alarms), at late = 0 | 0.01 | 0.05")
        table = []
        for name in FAULTS:
            for mode in MODES:
                cells = []
                for p in (0.0, *LATES):
                    rs = [r for r in rows if r["name"] == name and r["detect"] == mode
                          and r["late"] == p]
                    ok = sum(r["within_limit"] for r in rs)
                    fa = sum(r["false_alarm_count"] for r in rs)
                    times = [r["detection_time_s"] for r in rs]
                    cells.append(f"{ok}/{len(rs)} {_fmt(times)} {fa}")
                    table.append({"fault": name, "mode": mode, "late": p,
                                  "limit_s": rs[0]["limit_s"], "within_limit": ok,
                                  "trials": len(rs), "detection_time_s": times,
                                  "false_alarms": fa})
                print(f"  {name:<17} {mode:<9} {rs[0]['limit_s']:>4}  " + " | ".join(cells))
        result["detection"] = {"quick": args.quick, "seeds": det_seeds, "rows": rows,
                               "summary": table, "wall_s": time.perf_counter() - t_part}
    result["wall_s"] = time.perf_counter() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"\nwritten to {out} in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
