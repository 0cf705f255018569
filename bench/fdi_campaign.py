"""FDI campaign: detection times per fault kind, mode and evaluation; false alarms;
the safety of isolation.

Prints tables and writes ``bench/results/fdi_campaign.json``. Usage:

    python bench/fdi_campaign.py [--seeds 5] [--false-alarm-seeds 10] [--jobs 2]
    python bench/fdi_campaign.py --only safety [--jobs 2]   # -> results/fdi_safety.json

The safety part (``fdi.campaign.safety_cases``: two-stops over 50 seeds, then leader x
onset x fault set x flock size with the loss models taking turns, 3 seeds each, and one
50-robot case; 221 runs) runs every case with FDI and without, and its fault-free twin
with FDI (how long the flock takes to form by itself), and prints one line per case and
the safe-isolation criteria as PASS/FAIL (docs/design.md §7.14).

Detection trials start from a fault-free run warmed up to 12 s (a formed flock) and
snapshotted (see ``fdi.campaign``); the fault goes on the robot nearest the flock's centre.
Limits (from the issue): stop 0.5 s; bias 3 m/s^2, random 5 m/s^2, and stuck / scale 0.3
under a turning leader: 1.5 s in packet mode, 3 s in sensor mode.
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

from fdi.executor import make_executor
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
# A robot "closes in" after its own alarm when it gets this much closer to the faulty
# robot than the alarm found it (m): above the ticks' rounding, below any manoeuvre.
CLOSING_TOL_M = 0.01
EVALS = ("mean", "energy", "combined")


def detect_rows(seed: int, leader: str, evals: tuple[str, ...], base: Any = None,
                **extra: Any) -> list[dict[str, Any]]:
    """The detection trials of ``FAULTS`` on ``leader`` from seed ``seed``'s formed flock
    (``base``: the RunConfig it starts from), one row per fault, mode and evaluation, with
    ``extra`` in every row."""
    from fdi.campaign import faulty_robot, run_trial, warm_start

    sim, prefix = warm_start(seed, leader, base=base)
    robot = faulty_robot(sim)
    out = []
    for name, (lead, p_lim, s_lim) in FAULTS.items():
        if lead != leader:
            continue
        spec = name.split(" ")[0]
        for mode in MODES:
            for ev in evals:
                lim = s_lim if mode == "sensor" else p_lim
                tr = run_trial(sim, prefix, f"{robot}:{spec}", mode, ev, horizon_s=3.5)
                d = tr.as_dict()
                d.update(name=name, **extra, limit_s=lim,
                         false_alarm_count=len(tr.false_alarms),
                         within_limit=tr.detection_time_s is not None
                         and tr.detection_time_s < lim)
                d.pop("false_alarms")
                out.append(d)
    return out


def _detect_job(args: tuple[int, str]) -> list[dict[str, Any]]:
    seed, leader = args
    return detect_rows(seed, leader, EVALS)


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


def _safety_job(args: tuple[int, int]) -> dict[str, Any]:
    from fdi.campaign import safety_cases, safety_trial

    index, seed = args
    return safety_trial(safety_cases()[index], seed)


def safety_verdicts(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The safe-isolation issue's criteria over every run of the safety campaign."""
    fdi = [r["fdi"] for r in rows]
    plain = [r["no_fdi"] for r in rows]
    rec = [f["spread_recovery_after_last_detection_s"] for f in fdi]
    back = [x is not None and x <= 10.0 for x in rec]
    within = sum(back)
    # A flock not yet formed at the onset may take longer than 10 s to form at all: how
    # many of the runs that miss 10 s are such runs (their fault-free twin misses it too).
    twins = [(ok, r["fault_free"]["spread_recovery_s"])
             for ok, r in zip(back, rows, strict=True) if "fault_free" in r]
    missed_slow_forming = sum(not ok and (y is None or y > 10.0) for ok, y in twins)
    from fdi.campaign import safety_cases

    # A run that never re-forms counts with the whole time it ran after the onset: the
    # means are lower bounds where a run is censored, and their "never" counts are kept.
    after = {c.name: c.after_s for c in safety_cases()}
    cap = [after[r["case"]] for r in rows]
    mean_rec = [f["spread_recovery_s"] for f in fdi]
    mean_plain = [f["spread_recovery_s"] for f in plain]

    def mean(xs: list[float | None]) -> float | None:
        if not xs:
            return None
        return float(np.mean([c if x is None else x for x, c in zip(xs, cap, strict=True)]))

    checks = {
        "healthy_pairs_at_least_3.5_m": all(f["closest_healthy_m"] >= 3.5 for f in fdi),
        "faulty_at_least_5.5_m_after_own_alarm": all(
            f["closest_to_faulty_after_own_alarm_m"] >= 5.5 for f in fdi),
        "final_speeds_within_10_percent": all(f["final_speed_error"] <= 0.10 for f in fdi),
        "spread_back_within_10_s_in_95_percent": within >= 0.95 * len(rows),
        "recovery_on_average_no_later_than_without_fdi": (
            mean(mean_rec) is not None and mean(mean_plain) is not None
            and mean(mean_rec) <= mean(mean_plain)),
        "no_false_alarm_in_95_percent": sum(f["false_alarms"] == 0 for f in fdi)
        >= 0.95 * len(rows),
        "no_false_alarm_leads_to_a_collision": all(
            f["closest_healthy_after_false_alarm_m"] is None
            or f["closest_healthy_after_false_alarm_m"] >= 3.5 for f in fdi),
    }
    return {
        "runs": len(rows),
        "closest_healthy_m": min(f["closest_healthy_m"] for f in fdi),
        "closest_healthy_m_without_fdi": min(f["closest_healthy_m"] for f in plain),
        "closest_to_faulty_after_own_alarm_m": min(
            f["closest_to_faulty_after_own_alarm_m"] for f in fdi),
        "closest_to_faulty_after_detection_m": min(
            f["closest_to_faulty_after_detection_m"] for f in fdi),
        "runs_under_5.5_m_after_own_alarm": sum(
            f["closest_to_faulty_after_own_alarm_m"] < 5.5 for f in fdi),
        # Of those, the runs where a robot got closer after its own alarm than the alarm
        # found it (or than 5.5 m): isolation's failures, not late alarms.
        "runs_closing_in_after_own_alarm": sum(
            f.get("closing_after_own_alarm_m", 0.0) > CLOSING_TOL_M for f in fdi),
        "worst_closing_after_own_alarm_m": max(
            f.get("closing_after_own_alarm_m", 0.0) for f in fdi),
        "closest_to_faulty_after_detection_m_without_fdi": min(
            f["closest_to_faulty_after_detection_m"] for f in plain),
        "recovered_within_10_s_of_last_detection": within,
        "missed_10_s_where_fault_free_twin_forms_later_than_10_s": missed_slow_forming,
        "fault_free_twins_with_false_alarms": sum(
            r["fault_free"]["false_alarms"] > 0 for r in rows if "fault_free" in r),
        "mean_recovery_s": mean(mean_rec),
        "mean_recovery_s_without_fdi": mean(mean_plain),
        "never_recovered": sum(x is None for x in mean_rec),
        "never_recovered_without_fdi": sum(x is None for x in mean_plain),
        "worst_final_speed_error": max(f["final_speed_error"] for f in fdi),
        "runs_with_false_alarms": sum(f["false_alarms"] > 0 for f in fdi),
        "checks": checks,
    }


def _fmt(x: float | None, unit: str = "") -> str:
    return "-" if x is None else f"{x:.2f}{unit}"


def print_safety(rows: list[dict[str, Any]]) -> None:
    """One line per case (over its seeds), then the totals and verdicts."""
    print("\nSafety (with FDI | without): closest healthy pair, closest to a faulty robot "
          "after its detection, mean spread recovery (s after onset), runs back under 1 m/s "
          "within 10 s of the last detection, worst final speed error, runs with false "
          "alarms")
    for case in dict.fromkeys(r["case"] for r in rows):
        rs = [r for r in rows if r["case"] == case]
        f = [r["fdi"] for r in rs]
        g = [r["no_fdi"] for r in rs]
        rec_f = [x["spread_recovery_s"] for x in f]
        rec_g = [x["spread_recovery_s"] for x in g]
        back = sum(x["spread_recovery_after_last_detection_s"] is not None
                   and x["spread_recovery_after_last_detection_s"] <= 10 for x in f)
        mf = np.mean([x for x in rec_f if x is not None]) if any(rec_f) else None
        mg = np.mean([x for x in rec_g if x is not None]) if any(rec_g) else None
        print(f"  {case:<44} {min(x['closest_healthy_m'] for x in f):5.2f} | "
              f"{min(x['closest_healthy_m'] for x in g):5.2f}  "
              f"{min(x['closest_to_faulty_after_own_alarm_m'] for x in f):5.2f} | "
              f"{min(x['closest_to_faulty_after_detection_m'] for x in g):5.2f}  "
              f"{_fmt(mf):>5} | {_fmt(mg):>5}  {back}/{len(rs)}  "
              f"{max(x['final_speed_error'] for x in f):5.1%}  "
              f"{sum(x['false_alarms'] > 0 for x in f)}")
    v = safety_verdicts(rows)
    print(f"  all {v['runs']} runs: closest healthy {v['closest_healthy_m']:.2f} m "
          f"(without FDI {v['closest_healthy_m_without_fdi']:.2f}), closest to a faulty "
          f"robot after own alarm {v['closest_to_faulty_after_own_alarm_m']:.2f} m "
          f"({v['runs_under_5.5_m_after_own_alarm']} runs under 5.5 m, "
          f"{v['runs_closing_in_after_own_alarm']} of them closing in after the alarm, "
          f"at most {v['worst_closing_after_own_alarm_m']:.2f} m), "
          f"recovered within 10 s {v['recovered_within_10_s_of_last_detection']}/{v['runs']} "
          f"(of the rest, {v['missed_10_s_where_fault_free_twin_forms_later_than_10_s']} "
          f"where the fault-free flock itself takes longer), "
          f"mean recovery {_fmt(v['mean_recovery_s'], ' s')} ({v['never_recovered']} never; "
          f"without FDI {_fmt(v['mean_recovery_s_without_fdi'], ' s')}, "
          f"{v['never_recovered_without_fdi']} never), worst final speed error "
          f"{v['worst_final_speed_error']:.1%}, runs with false alarms "
          f"{v['runs_with_false_alarms']}")
    for name, ok in v["checks"].items():
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")


def _pool_map(fn: Any, jobs: list, n_jobs: int, scheduler: str | None = None) -> list:
    """``fn`` over ``jobs``, one progress line on stderr per finished run."""
    executor = make_executor(n_jobs, scheduler)
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"  {done}/{total} runs ({time.perf_counter() - t0:.0f} s)", file=sys.stderr,
              flush=True)

    try:
        return executor.map(fn, jobs, progress=progress)
    finally:
        executor.close()


def _indices(spec: str, n: int) -> list[int]:
    """``"0,3-7"`` -> [0, 3, 4, 5, 6, 7]; empty: all of ``range(n)``."""
    if not spec:
        return list(range(n))
    out: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return [i for i in out if 0 <= i < n]


def main() -> None:
    tune_allocator()  # as every fdi command does (the pool workers too)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--false-alarm-seeds", type=int, default=10)
    ap.add_argument("--loss-jump-seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler "
                    "to run the trials on instead of --jobs local processes")
    ap.add_argument("--out", default=None, help="where the JSON goes (default "
                    "bench/results/fdi_campaign.json, or fdi_safety.json for --only safety)")
    ap.add_argument("--safety-seeds", type=int, default=3,
                    help="seeds per case of the safety grid")
    ap.add_argument("--two-stops-seeds", type=int, default=50,
                    help="seeds of the two-stops case of the safety campaign")
    ap.add_argument("--cases", default="", help="safety cases to run (indices, e.g. 0,3-7)")
    ap.add_argument("--skip", nargs="*", default=[], help="parts to skip: detect falsealarm "
                    "lossjump twostops safety")
    ap.add_argument("--only", nargs="*", default=[], help="parts to run (the others skipped)")
    args = ap.parse_args()
    parts = ("detect", "falsealarm", "lossjump", "twostops", "safety")
    if args.only:
        args.skip = [p for p in parts if p not in args.only]
    if args.out is None:
        only_safety = set(parts) - set(args.skip) == {"safety"}
        name = "fdi_safety.json" if only_safety else "fdi_campaign.json"
        args.out = str(Path(__file__).parent / "results" / name)
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "benchmark": "fdi_campaign",
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "git_commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True,
                                     text=True, cwd=Path(__file__).parent).stdout.strip(),
    }
    if "detect" not in args.skip:
        jobs = [(s, lead) for s in range(args.seeds) for lead in ("line", "circle:50")]
        rows = [r for part in _pool_map(_detect_job, jobs, args.jobs, args.scheduler)
                for r in part]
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
        rows = _pool_map(_fault_free_job, conds, args.jobs, args.scheduler)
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
        rows = _pool_map(_loss_jump_job, list(range(args.loss_jump_seeds)), args.jobs,
                         args.scheduler)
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
        rows = _pool_map(_two_stops_job, list(range(args.seeds)), args.jobs, args.scheduler)
        result["two_stops"] = rows
        print("\nTwo robots stop at 12 s in a formed flock (Figs. 3-4)")
        for r in rows:
            a, b = r["no_fdi"], r["fdi"]
            print(f"  seed {r['seed']}: without FDI spread (last 5 s max) "
                  f"{a['max_spread_last_5s_mps']:.2f} m/s; with FDI back under 1 m/s after "
                  f"{b['spread_back_under_1_after_s']} s, last 5 s max "
                  f"{b['max_spread_last_5s_mps']:.2f}, zone violations {b['zone_violations']}")
    if "safety" not in args.skip:
        from fdi.campaign import safety_cases

        cases = safety_cases()
        wanted = _indices(args.cases, len(cases))
        jobs = [(i, s) for i in wanted
                for s in range(args.two_stops_seeds if cases[i].name == "two-stops"
                               else args.safety_seeds)]
        t_s = time.perf_counter()
        rows = _pool_map(_safety_job, jobs, args.jobs, args.scheduler)
        result["safety"] = {"rows": rows, "verdicts": safety_verdicts(rows),
                            "wall_s": time.perf_counter() - t_s}
        print_safety(rows)
    result["wall_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"\nwritten to {args.out} in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
