"""FDI campaign: detection times per fault kind, mode and evaluation; false alarms.

Prints tables and writes ``bench/results/fdi_campaign.json``. Usage:

    python bench/fdi_campaign.py [--seeds 5] [--false-alarm-seeds 10] [--jobs 2]

Detection trials start from a fault-free run warmed up to 12 s (a formed flock) and
snapshotted (see ``fdi.campaign``); the fault goes on the robot nearest the flock's centre.
Limits (from the issue): stop 0.5 s; bias 3 m/s^2, random 5 m/s^2, and stuck / scale 0.3
under a turning leader: 1.5 s in packet mode, 3 s in sensor mode.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fdi.runtime import tune_allocator

FAULTS = {  # fault -> (leader, packet limit, sensor limit)
    "stop": ("line", 0.5, 0.5),
    "bias=3,0": ("line", 1.5, 3.0),
    "random=5": ("line", 1.5, 3.0),
    "stuck": ("circle:50", 1.5, 3.0),
    "scale=0.3": ("circle:50", 1.5, 3.0),
    "stuck (straight)": ("line", 1.5, 3.0),
}
MODES = ("packet", "sensor", "adaptive")
EVALS = ("mean", "energy", "combined")


def _detect_job(args: tuple[int, str]) -> list[dict[str, Any]]:
    from fdi.campaign import faulty_robot, run_trial, warm_start

    seed, leader = args
    sim, prefix = warm_start(seed, leader)
    robot = faulty_robot(sim)
    out = []
    for name, (lead, p_lim, s_lim) in FAULTS.items():
        if lead != leader:
            continue
        spec = name.split(" ")[0]
        for mode in MODES:
            for ev in EVALS:
                lim = s_lim if mode == "sensor" else p_lim
                tr = run_trial(sim, prefix, f"{robot}:{spec}", mode, ev, horizon_s=3.5)
                d = tr.as_dict()
                d.update(name=name, limit_s=lim, false_alarm_count=len(tr.false_alarms),
                         within_limit=tr.detection_time_s is not None
                         and tr.detection_time_s < lim)
                d.pop("false_alarms")
                out.append(d)
    return out


def _fault_free_job(args: tuple[int, str, tuple[str, ...], str]) -> dict[str, Any]:
    import dataclasses

    from fdi.scenario import RunConfig
    from fdi.sim import Simulator

    seed, leader, loss, ev = args
    cfg = RunConfig(seed=seed, leader=leader, loss=loss)
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection, evaluation=ev))
    s = Simulator(cfg).run()
    return {"seed": seed, "leader": leader, "loss": list(loss), "evaluation": ev,
            "false_alarms": s["false_alarms"], "mode_fraction": s["mode_fraction"],
            "plr_estimate_error": s["plr_estimate_error"],
            "final_velocity_spread_mps": s["final_velocity_spread_mps"]}


def _loss_jump_job(seed: int) -> dict[str, Any]:
    from fdi.campaign import loss_jump_trial

    return loss_jump_trial(seed)


def _two_stops_job(seed: int) -> dict[str, Any]:
    from fdi.campaign import two_stops_trial

    return two_stops_trial(seed)


def _pool_map(fn: Any, jobs: list, n_jobs: int) -> list:
    if n_jobs <= 1:
        return [fn(j) for j in jobs]
    with mp.get_context("spawn").Pool(n_jobs, initializer=tune_allocator) as pool:
        return pool.map(fn, jobs)


def main() -> None:
    tune_allocator()  # as every fdi command does (the pool workers too)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--false-alarm-seeds", type=int, default=10)
    ap.add_argument("--loss-jump-seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fdi_campaign.json"))
    ap.add_argument("--skip", nargs="*", default=[], help="parts to skip: detect falsealarm "
                    "lossjump twostops")
    args = ap.parse_args()
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "benchmark": "fdi_campaign",
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "git_commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True,
                                     text=True, cwd=Path(__file__).parent).stdout.strip(),
    }
    if "detect" not in args.skip:
        jobs = [(s, lead) for s in range(args.seeds) for lead in ("line", "circle:50")]
        rows = [r for part in _pool_map(_detect_job, jobs, args.jobs) for r in part]
        result["detection"] = rows
        print("\nDetection (fault at 12 s into a formed flock; times in s after onset; "
              f"{args.seeds} seeds; '-' = not detected within 3.5 s)")
        print(f"{'fault':<17} {'mode':<9} {'eval':<9} {'limit':>5} {'ok':>5} "
              f"{'median':>7} {'max':>6} {'false':>5}")
        for name in FAULTS:
            for mode in MODES:
                for ev in EVALS:
                    rs = [r for r in rows if r["name"] == name and r["detect"] == mode
                          and r["evaluation"] == ev]
                    dts = [r["detection_time_s"] for r in rs if r["detection_time_s"] is not None]
                    ok = sum(r["within_limit"] for r in rs)
                    fa = sum(r["false_alarm_count"] for r in rs)
                    med = f"{np.median(dts):.2f}" if dts else "-"
                    mx = f"{max(dts):.2f}" if len(dts) == len(rs) else "-"
                    print(f"{name:<17} {mode:<9} {ev:<9} {rs[0]['limit_s']:>5} "
                          f"{ok:>2}/{len(rs):<2} {med:>7} {mx:>6} {fa:>5}")
    if "falsealarm" not in args.skip:
        conds = [(s, lead, loss, ev) for s in range(100, 100 + args.false_alarm_seeds)
                 for lead in ("line", "circle:100") for loss in ((), ("bernoulli:0.5",))
                 for ev in ("combined",)]
        rows = _pool_map(_fault_free_job, conds, args.jobs)
        result["fault_free"] = rows
        print(f"\nFault-free 30-s runs, seeds 100..{99 + args.false_alarm_seeds} "
              "(held out from calibration)")
        for lead in ("line", "circle:100"):
            for loss in ([], ["bernoulli:0.5"]):
                rs = [r for r in rows if r["leader"] == lead and r["loss"] == loss]
                n_fa = sum(len(r["false_alarms"]) for r in rs)
                runs_fa = sum(bool(r["false_alarms"]) for r in rs)
                sens = np.mean([r["mode_fraction"]["sensor"] or 0 for r in rs])
                perr = [r["plr_estimate_error"] for r in rs if r["plr_estimate_error"] is not None]
                print(f"  {lead:<11} loss {','.join(loss) or 'none':<14} runs with a false "
                      f"alarm {runs_fa}/{len(rs)} (alarms {n_fa}); sensor-mode share "
                      f"{sens:.1%}; PLR MAE {np.mean(perr) if perr else float('nan'):.3f}")
    if "lossjump" not in args.skip:
        rows = _pool_map(_loss_jump_job, list(range(args.loss_jump_seeds)), args.jobs)
        result["loss_jump"] = rows
        print("\nLoss 0 -> 80 % at 14 s, robot stops at 18 s, watched to 30 s")
        def secs(x: float | None) -> str:
            return "never" if x is None else f"{x:.2f} s"

        for r in rows:
            print(f"  seed {r['seed']}: every healthy link in sensor mode "
                  f"{secs(r['all_links_sensor_after_s'])} after the jump; stop detected "
                  f"after {secs(r['detection_time_s'])}; false alarms "
                  f"{len(r['false_alarms'])} {r['false_alarms'][:3]}")
    if "twostops" not in args.skip:
        rows = _pool_map(_two_stops_job, list(range(args.seeds)), args.jobs)
        result["two_stops"] = rows
        print("\nTwo robots stop at 12 s in a formed flock (Figs. 3-4)")
        for r in rows:
            a, b = r["no_fdi"], r["fdi"]
            print(f"  seed {r['seed']}: without FDI spread (last 5 s max) "
                  f"{a['max_spread_last_5s_mps']:.2f} m/s; with FDI back under 1 m/s after "
                  f"{b['spread_back_under_1_after_s']} s, last 5 s max "
                  f"{b['max_spread_last_5s_mps']:.2f}, zone violations {b['zone_violations']}")
    result["wall_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"\nwritten to {args.out} in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
