"""Real-time benchmark of the emulator with FDI checks, beside fdi sim (docs/design.md §3.3).

For each case (n = 10 at T = 0.01 s, n = 10 at T = 0.02 s, n = 30 at T = 0.05 s) and each
seed, two ``fdi run --realtime`` runs: one with a stop fault and a bias fault (robots 3
and 5, ``3:stop@8``, ``5:bias=3,0@8``) and its fault-free twin, each beside ``fdi sim``
of the same configuration (the lock-step reference: lock-step ``fdi run`` equals it bit
for bit). Per run: the deadline-miss rate and the start's misses (ticks 0-49), whether
the flock formed as in the simulator (final mean nearest-neighbour distance and velocity
spread of the healthy robots), each fault's detection delay against the simulator's and
the lock-step limit (bench/fdi_campaign.py's, stop 0.5 s and bias 1.5 s, or the
simulator's own delay at that period where that is longer), false alarms, the minimum
pairwise distance after 5 s, and the load average at the start of the run. Per case,
one short lock-step run gives the CPU time a tick costs all processes together, hence
the cores real time needs at that period (``cores_needed``).

Prints a table and writes bench/results/realtime.json. ``--quick``: one seed, 10 s runs
with the faults at 6 s. Runs are launched by bench/emulator.py's ``run_emulator``. Not
a test: always exits 0. Real-time figures depend on the machine's load: read them with
the load beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from emulator import config as base_config
from emulator import cpu_by_role, run_emulator

from fdi import launcher
from fdi.core.faults import parse_fault
from fdi.core.plr import WINDOW_PHASES
from fdi.scenario import RunConfig
from fdi.sim import Simulator

CASES = ((10, 0.01, 0.01), (10, 0.02, 0.001), (30, 0.05, 0.001))  # n, T (s), miss target
FAULT_ROBOTS = {"stop": 3, "bias=3,0": 5}
LIMITS_S = {"stop": 0.5, "bias=3,0": 1.5}  # bench/fdi_campaign.py's packet-mode limits
NN_TOL_M = 0.7  # |mean n-n distance - the simulator's| for "formed as in lock-step" (0.1 d)
SPREAD_TOL_MPS = 0.5  # velocity spread above the simulator's still counted as formed
MIN_DIST_M = 3.0  # no two robots closer after 5 s


def with_window_phase(cfg: RunConfig, phase: str) -> RunConfig:
    """``cfg`` with the PLR windows closing ``aligned`` or by ``robot`` (PLRParams)."""
    det = cfg.detection
    return dataclasses.replace(cfg, detection=dataclasses.replace(
        det, plr=dataclasses.replace(det.plr, window_phase=phase)))


def run_config(n: int, dt: float, seed: int, duration: float, onset: float | None,
               window_phase: str = "aligned") -> RunConfig:
    """bench/emulator.py's configuration (start density, 10 % Bernoulli loss) at sample
    time ``dt`` and ``seed``, with the stop and bias faults at ``onset`` (None: none) and
    the PLR windows' ``window_phase``."""
    faults = () if onset is None else tuple(
        parse_fault(f"{robot}:{kind}@{onset:g}") for kind, robot in FAULT_ROBOTS.items())
    cfg = dataclasses.replace(base_config(n, duration), seed=seed, dt=dt, faults=faults)
    return with_window_phase(cfg, window_phase)


def delays(summary: dict[str, Any]) -> dict[str, float | None]:
    """Detection delay (s) of each fault kind of the run, None if not detected."""
    by_robot = {f["robot"]: f for f in summary.get("faults") or []}
    return {kind: by_robot[r]["detection_time_s"] if r in by_robot else None
            for kind, r in FAULT_ROBOTS.items()}


def compare(rt: dict[str, Any], sim: dict[str, Any], faulty: bool, target: float
            ) -> dict[str, Any]:
    """One real-time run against the simulator's run of the same configuration."""
    nn_rt, nn_sim = rt.get("final_mean_nn_distance_m"), sim["final_mean_nn_distance_m"]
    sp_rt, sp_sim = rt.get("final_velocity_spread_mps"), sim["final_velocity_spread_mps"]
    formed = (nn_rt is not None and sp_rt is not None and abs(nn_rt - nn_sim) <= NN_TOL_M
              and sp_rt <= sp_sim + SPREAD_TOL_MPS)
    row: dict[str, Any] = {
        "completed": bool(rt.get("completed")),
        "deadline_miss_rate": rt.get("deadline_miss_rate"),
        "deadline_misses": rt.get("deadline_misses"),
        "start_misses": rt.get("start_misses"), "first_miss_tick": rt.get("first_miss_tick"),
        "miss_ticks": rt.get("miss_ticks"), "miss_ticks_all": rt.get("miss_ticks_all"),
        "most_misses_one_robot": rt.get("most_misses_one_robot"),
        "first_missed_ticks": rt.get("first_missed_ticks"),
        "late_cmds": rt.get("late_cmds"), "steps_per_s": rt.get("steps_per_s"),
        "nn_m": nn_rt, "sim_nn_m": nn_sim, "spread_mps": sp_rt, "sim_spread_mps": sp_sim,
        "nn_ratio": nn_rt / nn_sim if nn_rt is not None and nn_sim else None,
        "flocked_at_s": rt.get("flocked_at_s"), "sim_flocked_at_s": sim["flocked_at_s"],
        "formed_as_sim": formed,
        "false_alarms": len(rt.get("false_alarms") or []),
        "sim_false_alarms": len(sim["false_alarms"]),
        "min_pair_after_5s_m": rt.get("min_pair_distance_after_5s_m"),
        "departures": rt.get("departures"),
    }
    ok = (row["completed"] and formed and row["false_alarms"] == 0
          and (row["deadline_miss_rate"] if row["deadline_miss_rate"] is not None else 1)
          < target and (row["min_pair_after_5s_m"] or 0) >= MIN_DIST_M)
    if faulty:
        d_rt, d_sim = delays(rt), delays(sim)
        row["detection_s"], row["sim_detection_s"] = d_rt, d_sim
        row["detection_ratio"] = {k: d_rt[k] / d_sim[k] if d_rt[k] is not None and d_sim[k]
                                  else None for k in FAULT_ROBOTS}
        row["within_campaign_limit"] = {k: d_rt[k] is not None and d_rt[k] < LIMITS_S[k]
                                        for k in FAULT_ROBOTS}
        # The lock-step limit: the campaign's, or the lock-step run's own delay at this
        # period where that is longer (bias at T = 0.05 s takes 31 ticks, 1.55 s).
        row["within_limit"] = {k: row["within_campaign_limit"][k]
                               or (d_rt[k] is not None and d_sim[k] is not None
                                   and d_rt[k] <= d_sim[k] + 1e-9)
                               for k in FAULT_ROBOTS}
        ok = ok and all(row["within_limit"].values())
    row["pass"] = bool(ok)
    return row


def capacity(n: int, dt: float, start_method: str, duration: float = 3.0,
             window_phase: str = "aligned") -> dict[str, Any]:
    """CPU ms per tick of every process of a lock-step run of the case (exact ticks,
    the same work per tick as real time) and the cores real time at period ``dt`` needs
    for it: above the machine's free cores no schedule keeps up."""
    load = os.getloadavg()[0]
    print(f"n={n} T={dt:g}: lock-step {duration:g} s for the CPU per tick, load {load:.1f} ...",
          file=sys.stderr, flush=True)
    ls = run_emulator(run_config(n, dt, 0, duration, None, window_phase), "lockstep",
                      start_method,
                      f"cap{n}x{round(dt * 1000)}")
    cpu = cpu_by_role(ls.get("cpu_ms_per_tick") or {})
    return {"n": n, "dt": dt, "load_1min": load, "lockstep_ticks_per_s": ls.get("steps_per_s"),
            "cpu_ms_per_tick": cpu,
            "cores_needed": cpu["total"] / (1e3 * dt) if "total" in cpu else None}


def bench(seeds: list[int], duration: float, onset: float, start_method: str,
          cases: tuple[tuple[int, float, float], ...] = CASES, window_phase: str = "aligned"
          ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    rows, caps = [], []
    for n, dt, target in cases:
        caps.append(capacity(n, dt, start_method, window_phase=window_phase))
        for seed in seeds:
            for faulty in (True, False):
                cfg = run_config(n, dt, seed, duration, onset if faulty else None,
                                 window_phase)
                sim = Simulator(cfg).run()
                load = os.getloadavg()
                tag = f"rt{n}x{round(dt * 1000)}s{seed}{'f' if faulty else 'c'}"
                print(f"n={n} T={dt:g} seed {seed} {'faults' if faulty else 'fault-free'}: "
                      f"{duration:g} s real time, load {load[0]:.1f} ...", file=sys.stderr,
                      flush=True)
                t0 = time.perf_counter()
                rt = run_emulator(cfg, "realtime", start_method, tag)
                row = {"n": n, "dt": dt, "seed": seed, "faulty": faulty, "target": target,
                       "duration_s": duration, "load_1min": load[0], "loadavg": list(load),
                       "total_wall_s": time.perf_counter() - t0}
                row.update(compare(rt, sim, faulty, target))
                rows.append(row)
                print(json.dumps(row, default=str), file=sys.stderr, flush=True)
    return rows, caps


def aggregate(rows: list[dict[str, Any]], caps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per case, over its seeds and both twins: the worst figures and whether all pass."""
    out = []
    for n, dt, target in sorted({(r["n"], r["dt"], r["target"]) for r in rows}):
        rs = [r for r in rows if r["n"] == n and r["dt"] == dt]
        cap = next((c for c in caps if c["n"] == n and c["dt"] == dt), {})
        rates = [r["deadline_miss_rate"] for r in rs if r["deadline_miss_rate"] is not None]
        out.append({
            "n": n, "dt": dt, "target": target, "runs": len(rs),
            "seeds": sorted({r["seed"] for r in rs}),
            "max_miss_rate": max(rates) if rates else None,
            "mean_miss_rate": sum(rates) / len(rates) if rates else None,
            "start_misses": sum(r["start_misses"] or 0 for r in rs),
            "formed_as_sim": sum(r["formed_as_sim"] for r in rs),
            "detected_within_limit": sum(all(r["within_limit"].values())
                                         for r in rs if r["faulty"]),
            "faulty_runs": sum(r["faulty"] for r in rs),
            "false_alarms": sum(r["false_alarms"] for r in rs),
            "min_pair_after_5s_m": min((r["min_pair_after_5s_m"] for r in rs
                                        if r["min_pair_after_5s_m"] is not None),
                                       default=None),
            "load_1min": [r["load_1min"] for r in rs],
            "cores_needed": cap.get("cores_needed"),
            "capacity_load_1min": cap.get("load_1min"),
            "pass": all(r["pass"] for r in rs),
        })
    return out


def print_table(rows: list[dict[str, Any]], cases: list[dict[str, Any]]) -> None:
    def f(x: Any, fmt: str = ".2f") -> str:
        return "n/a" if x is None else format(x, fmt)

    print(f"{'n':>3} {'T s':>5} {'seed':>4} {'run':>6} {'load':>5} {'miss %':>7} {'start':>5} "
          f"{'nn m':>5} {'sim':>5} {'sprd':>5} {'sim':>5} {'stop s':>6} {'sim':>5} "
          f"{'bias s':>6} {'sim':>5} {'FA':>3} {'min m':>5} pass")
    for r in rows:
        d, ds = r.get("detection_s") or {}, r.get("sim_detection_s") or {}
        print(f"{r['n']:>3} {r['dt']:>5g} {r['seed']:>4} {'fault' if r['faulty'] else 'free':>6} "
              f"{r['load_1min']:5.1f} {f(100 * (r['deadline_miss_rate'] or 0), '.3f'):>7} "
              f"{f(r['start_misses'], 'd'):>5} {f(r['nn_m']):>5} {f(r['sim_nn_m']):>5} "
              f"{f(r['spread_mps']):>5} {f(r['sim_spread_mps']):>5} "
              f"{f(d.get('stop')):>6} {f(ds.get('stop')):>5} {f(d.get('bias=3,0')):>6} "
              f"{f(ds.get('bias=3,0')):>5} {r['false_alarms']:>3} "
              f"{f(r['min_pair_after_5s_m']):>5} {'PASS' if r['pass'] else 'FAIL'}")
    for c in cases:
        print(f"{'PASS' if c['pass'] else 'FAIL'}: n={c['n']} T={c['dt']:g} s over seeds "
              f"{c['seeds']}: deadline misses max {f(100 * (c['max_miss_rate'] or 0), '.3f')} % "
              f"(target < {100 * c['target']:g} %), formed {c['formed_as_sim']}/{c['runs']}, "
              f"detected in limit {c['detected_within_limit']}/{c['faulty_runs']}, "
              f"false alarms {c['false_alarms']}, min distance {f(c['min_pair_after_5s_m'])} m "
              f"(load {', '.join(f'{x:.1f}' for x in c['load_1min'])}); CPU of a tick "
              f"needs {f(c['cores_needed'], '.1f')} cores at this T (lock-step, load "
              f"{f(c['capacity_load_1min'], '.1f')}; the machine has {os.cpu_count()})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..SEEDS-1")
    ap.add_argument("--quick", action="store_true", help="1 seed, 10 s runs, faults at 6 s")
    ap.add_argument("--duration", type=float, default=15.0, help="s per run")
    ap.add_argument("--onset", type=float, default=8.0, help="s, onset of both faults")
    ap.add_argument("--cases", default="",
                    help="subset of the cases as N:T,... (e.g. 10:0.02); default all")
    ap.add_argument("--start-method", default="forkserver", choices=launcher.START_METHODS)
    ap.add_argument("--window-phase", default="aligned", choices=WINDOW_PHASES,
                    help="PLR windows closing together (aligned, the default) or in each "
                         "robot's own phase (robot), which spreads the EM refits")
    ap.add_argument("--out", default="bench/results/realtime.json")
    args = ap.parse_args()
    seeds, duration, onset = list(range(args.seeds)), args.duration, args.onset
    if args.quick:
        seeds, duration, onset = [0], 10.0, 6.0
    cases = CASES
    if args.cases:
        want = {(int(a), float(b)) for a, b in (c.split(":") for c in args.cases.split(","))}
        cases = tuple(c for c in CASES if (c[0], c[1]) in want)
    t0 = time.perf_counter()
    rows, caps = bench(seeds, duration, onset, args.start_method, cases, args.window_phase)
    agg = aggregate(rows, caps)
    result = {
        "benchmark": "realtime", "quick": args.quick, "start_method": args.start_method,
        "window_phase": args.window_phase,
        "duration_s": duration, "fault_onset_s": onset,
        "faults": {k: f"{r}:{k}@{onset:g}" for k, r in FAULT_ROBOTS.items()},
        "limits_s": LIMITS_S, "nn_tol_m": NN_TOL_M, "spread_tol_mps": SPREAD_TOL_MPS,
        "min_distance_m": MIN_DIST_M, "wall_s": time.perf_counter() - t0,
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                    "platform": platform.platform(), "loadavg_end": os.getloadavg()},
        "cases": agg, "capacity": caps, "runs": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print_table(rows, agg)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
