"""Benchmark of the multi-process Zenoh emulator, beside fdi sim (docs/design.md §9.8).

For each n (default 10, 30, 100 agent processes):

- lock-step: ticks per second of the world's loop (startup excluded), relay packet copies
  per second, resident memory (VmRSS from /proc) of every agent process sampled mid-run;
- real-time at 1/dt = 100 Hz: deadline misses (a robot's command not in by the end of
  its tick) as a count and a rate;
- ``fdi sim`` of the same configuration in this process, before and after the lock-step
  run (``sim_baseline``): steps per second of wall time, and CPU ms a step over the ticks
  the emulator's CPU figures cover; the ratios use the mean of the two.

Writes bench/results/emulator.json and prints a table with the targets of
docs/design.md §9.1, and PASS/FAIL lines for the ratios to ``fdi sim`` measured in the same
run (``RATIO_TARGETS``: lock-step ticks/s over sim steps/s, an agent's CPU per tick over
the sim's per robot, all processes' CPU per tick over the sim's whole step). Not a test:
always exits 0. ``--security`` measures instead what a
secured bus costs (no security, usrpwd + access control, mutual TLS), side by side in
one run (bench/results/emulator_security.json). Durations are short so the whole run
takes a few minutes on two cores; ``--start-method spawn`` measures the default start
(slower to start, docs/design.md §2.1).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from fdi import launcher
from fdi.scenario import RunConfig
from fdi.sim import Simulator
from fdi.zenoh_util import free_tcp_endpoint

DURATIONS = {10: 5.0, 30: 2.0, 100: 1.0}  # simulated seconds per lock-step case
RT_DURATIONS = {10: 5.0, 30: 2.0, 100: 1.0}


def config(n: int, duration: float) -> RunConfig:
    # the paper's start density (10 robots per 50 m x 50 m), 10 % Bernoulli loss
    return RunConfig(n=n, seed=0, duration=duration, init_side=50.0 * (n / 10) ** 0.5,
                     loss=("bernoulli:0.1",))


def run_emulator(cfg: RunConfig, clock: str, start_method: str, tag: str,
                 secure_dir: str | None = None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        opts = launcher.LaunchOptions(run_id=tag, listen=free_tcp_endpoint(), clock=clock,
                                      plots=False, progress=False, start_method=start_method,
                                      join_timeout=600.0, stall_timeout=30.0,
                                      secure=secure_dir)
        stop = threading.Event()
        t0 = time.perf_counter()
        s = launcher.main(cfg, Path(tmp) / "run", opts, stop)
        s["total_wall_s"] = time.perf_counter() - t0
        return s


def sim_baseline(cfg: RunConfig, min_s: float = 2.0) -> dict[str, float]:
    """``fdi sim`` of the emulator's own configuration, run from its start again and again
    for at least ``min_s`` s of stepping: steps/s of wall time over whole runs, and CPU
    ms of this process a step over the ticks the launcher's CPU figures cover (its
    ``Profile``: from a quarter of the run to half of it), the same ticks."""
    lo = cfg.ticks // 4
    hi = max(cfg.ticks // 2, lo + 1)
    steps, wall, window_steps, window_cpu = 0, 0.0, 0, 0.0
    while wall < min_s or steps < 20:
        sim = Simulator(cfg)
        c0 = 0.0
        w0 = time.perf_counter()
        for k in range(cfg.ticks):
            if k == lo:
                c0 = time.process_time()
            sim.step()
            if k == hi - 1:
                window_cpu += time.process_time() - c0
                window_steps += hi - lo
        wall += time.perf_counter() - w0
        steps += cfg.ticks
    return {"steps_per_s": steps / wall, "cpu_ms_per_step": 1e3 * window_cpu / window_steps,
            "steps": steps, "wall_s": wall}


def cpu_by_role(per_child: dict[str, float]) -> dict[str, float]:
    """CPU ms per lock-step tick summed by role (all agents together, world, relay,
    router, launcher/recorder) and in total: where a tick's time goes."""
    out: dict[str, float] = {}
    for name, ms in per_child.items():
        role = "agents" if name.startswith("agent-") else name.split("-")[0]
        out[role] = out.get(role, 0.0) + ms
    if out:
        out["total"] = sum(out.values())
        n_agents = sum(1 for name in per_child if name.startswith("agent-"))
        if n_agents:
            out["per_agent"] = out["agents"] / n_agents
    return out


SECURITY_MODES = ("none", "usrpwd", "tls")


def security_cost(n: int = 10, duration: float = 5.0, rounds: int = 2,
                  start_method: str = "forkserver") -> dict[str, Any]:
    """The CPU cost of a secured bus: lock-step runs of the same configuration with no
    security, with user/password authentication and access control (``fdi secure
    init``), and with mutual TLS on top, in alternating order over ``rounds`` rounds in
    this one process tree; CPU ms per tick by role (median over rounds) and the ratio of
    each secured mode to the open bus."""
    from fdi.secure import init

    cfg = config(n, duration)
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in SECURITY_MODES}
    with tempfile.TemporaryDirectory() as tmp:
        dirs = {"none": None}
        for m in ("usrpwd", "tls"):
            init(Path(tmp) / m, n, tls=m == "tls")
            dirs[m] = str(Path(tmp) / m)
        for r in range(rounds):
            order = SECURITY_MODES if r % 2 == 0 else SECURITY_MODES[::-1]
            for m in order:
                print(f"security {m}, round {r + 1}/{rounds} ...", file=sys.stderr, flush=True)
                s = run_emulator(cfg, "lockstep", start_method, f"sec{m}{r}", dirs[m])
                runs[m].append({"ticks_per_s": s.get("steps_per_s"),
                                "completed": s.get("completed"),
                                "cpu_ms_per_tick": cpu_by_role(s.get("cpu_ms_per_tick") or {})})

    def median(xs: list[float]) -> float:
        xs = sorted(xs)
        k = len(xs) // 2
        return xs[k] if len(xs) % 2 else 0.5 * (xs[k - 1] + xs[k])

    out: dict[str, Any] = {"n": n, "duration_s": duration, "rounds": rounds, "modes": {}}
    for m, rs in runs.items():
        roles = sorted({k for r in rs for k in r["cpu_ms_per_tick"]})
        out["modes"][m] = {
            "completed": all(r["completed"] for r in rs),
            "ticks_per_s": median([r["ticks_per_s"] or 0.0 for r in rs]),
            "cpu_ms_per_tick": {k: median([r["cpu_ms_per_tick"].get(k, 0.0) for r in rs])
                                for k in roles},
            "runs": rs,
        }
    base = out["modes"]["none"]
    for m in ("usrpwd", "tls"):
        mo = out["modes"][m]
        mo["cpu_total_ratio"] = (mo["cpu_ms_per_tick"].get("total", 0.0)
                                 / base["cpu_ms_per_tick"]["total"]
                                 if base["cpu_ms_per_tick"].get("total") else None)
        mo["ticks_per_s_ratio"] = (mo["ticks_per_s"] / base["ticks_per_s"]
                                   if base["ticks_per_s"] else None)
    return out


def print_security(res: dict[str, Any]) -> None:
    print(f"CPU ms per lock-step tick, n={res['n']}, by security mode (median of "
          f"{res['rounds']} alternating rounds):")
    print(f"{'mode':>7} {'ticks/s':>8} {'total':>7} {'per agent':>9} {'world':>6} "
          f"{'relay':>6} {'router':>7} {'recorder':>8} {'x CPU':>6} {'x ticks/s':>9}")
    for m, mo in res["modes"].items():
        c = mo["cpu_ms_per_tick"]
        print(f"{m:>7} {mo['ticks_per_s']:8.1f} {c.get('total', 0):7.2f} "
              f"{c.get('per_agent', 0):9.2f} {c.get('world', 0):6.2f} {c.get('netem', 0):6.2f} "
              f"{c.get('router', 0):7.2f} {c.get('launcher', 0):8.2f} "
              f"{mo.get('cpu_total_ratio') or 1.0:6.2f} {mo.get('ticks_per_s_ratio') or 1.0:9.2f}")


RATIO_TARGETS: dict[str, tuple[int, float, str]] = {
    # name: (n, bound, sense), ratios to fdi sim measured in the same run
    "lockstep_ticks_per_sim_step": (10, 0.2, ">="),
    "agent_cpu_per_sim_robot": (10, 4.0, "<="),
    "all_cpu_per_sim_step": (10, 8.0, "<="),
    "lockstep_ticks_per_sim_step_n30": (30, 0.15, ">="),
}


def ratios(case: dict[str, Any]) -> dict[str, float | None]:
    """The emulator's figures of ``case`` as ratios to ``fdi sim``'s in the same run:
    lock-step ticks/s over the sim's steps/s, an agent's CPU-ms per tick over the sim's
    ms per robot per step, and all processes' CPU-ms per tick over the sim's whole step."""
    n, sim_sps, sim_ms = case["n"], case.get("sim_steps_per_s"), case.get("sim_ms_per_step")
    cpu = case.get("cpu_ms_per_tick") or {}
    tps = case.get("lockstep_ticks_per_s")
    tick_ratio = tps / sim_sps if tps and sim_sps else None
    return {
        "lockstep_ticks_per_sim_step" + ("" if n == 10 else f"_n{n}"): tick_ratio,
        "agent_cpu_per_sim_robot": (cpu["per_agent"] / (sim_ms / n)
                                    if sim_ms and cpu.get("per_agent") else None),
        "all_cpu_per_sim_step": cpu["total"] / sim_ms if sim_ms and cpu.get("total") else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10,30,100")
    ap.add_argument("--start-method", default="forkserver", choices=launcher.START_METHODS)
    ap.add_argument("--out", default="bench/results/emulator.json")
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds of every lock-step case (default: 5 at n = 10, "
                         "2 at 30, 1 at 100); the CPU figures cover its second quarter")
    ap.add_argument("--security", action="store_true",
                    help="Only the cost of a secured bus (none / usrpwd+ACL / mutual TLS) at "
                    "the first size; writes bench/results/emulator_security.json")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of --security")
    args = ap.parse_args()
    if args.security:
        n = int(args.sizes.split(",")[0]) if args.sizes != "10,30,100" else 10
        res = security_cost(n, DURATIONS.get(n, 2.0), args.rounds, args.start_method)
        res["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                          "platform": platform.platform(), "loadavg": os.getloadavg()}
        out = Path("bench/results/emulator_security.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2, default=str) + "\n")
        print_security(res)
        print(f"written to {out}")
        return
    sizes = [int(x) for x in args.sizes.split(",")]
    cases = []
    for n in sizes:
        dur = args.duration or DURATIONS.get(n, 1.0)
        cfg = config(n, dur)
        print(f"n={n}: fdi sim ...", file=sys.stderr, flush=True)
        sim_before = sim_baseline(cfg)
        print(f"n={n}: lock-step emulator, {dur:g} s ...", file=sys.stderr, flush=True)
        ls = run_emulator(cfg, "lockstep", args.start_method, f"bench{n}")
        print(f"n={n}: fdi sim again ...", file=sys.stderr, flush=True)
        sim_after = sim_baseline(cfg)
        sim_sps = (sim_before["steps_per_s"] + sim_after["steps_per_s"]) / 2
        sim_ms = (sim_before["cpu_ms_per_step"] + sim_after["cpu_ms_per_step"]) / 2
        rss = {k: v for k, v in (ls.get("rss_mb") or {}).items() if k.startswith("agent-")}
        rss_vals = [v for v in rss.values() if v is not None]
        net = ls.get("netem") or {}
        copies = (net.get("delivered", 0) + net.get("dropped", 0))
        case: dict[str, Any] = {
            "n": n, "duration_s": dur, "ticks": cfg.ticks,
            "completed": ls.get("completed"),
            "lockstep_ticks_per_s": ls.get("steps_per_s"),
            "lockstep_wall_s": ls.get("wall_s"),
            "startup_s": ls.get("startup_s"),
            "relay_copies_per_s": copies / ls["wall_s"] if ls.get("wall_s") else None,
            "relay_delivered_per_s": (net.get("delivered", 0) / ls["wall_s"]
                                      if ls.get("wall_s") else None),
            "agent_rss_mb_mean": sum(rss_vals) / len(rss_vals) if rss_vals else None,
            "agent_rss_mb_max": max(rss_vals) if rss_vals else None,
            "rss_mb": ls.get("rss_mb"),
            "cpu_ms_per_tick": cpu_by_role(ls.get("cpu_ms_per_tick") or {}),
            "sim_steps_per_s": sim_sps,
            "sim_ms_per_step": sim_ms,
            "sim_before": sim_before, "sim_after": sim_after,
        }
        if not args.no_realtime:
            rdur = RT_DURATIONS.get(n, 1.0)
            print(f"n={n}: real-time emulator, {rdur:g} s ...", file=sys.stderr, flush=True)
            rt = run_emulator(config(n, rdur), "realtime", args.start_method, f"rt{n}")
            case.update({
                "realtime_duration_s": rdur, "realtime_completed": rt.get("completed"),
                "realtime_deadline_misses": rt.get("deadline_misses"),
                "realtime_deadline_miss_rate": rt.get("deadline_miss_rate"),
                "realtime_ticks_per_s": rt.get("steps_per_s"),
                "realtime_late_cmds": rt.get("late_cmds"),
            })
        case["ratios"] = ratios(case)
        cases.append(case)
        print(json.dumps(case, default=str), file=sys.stderr, flush=True)
    result = {
        "benchmark": "emulator", "start_method": args.start_method,
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                    "platform": platform.platform(), "loadavg": os.getloadavg()},
        "targets": {"lockstep_ticks_per_s_n10": 200, "realtime_miss_rate_n10": 0.001,
                    "agent_rss_mb": 100, "n30_completes": True,
                    "ratio_targets": RATIO_TARGETS},
        "cases": cases,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=str) + "\n")

    def f(x: Any, fmt: str = ".1f") -> str:
        return "n/a" if x is None else format(x, fmt)

    print(f"{'n':>4} {'lock-step t/s':>13} {'sim st/s':>9} {'RT misses':>10} {'RT miss %':>9} "
          f"{'relay cp/s':>10} {'agent RSS MB':>12} {'startup s':>9}")
    for c in cases:
        print(f"{c['n']:>4} {f(c['lockstep_ticks_per_s']):>13} {f(c['sim_steps_per_s']):>9} "
              f"{f(c.get('realtime_deadline_misses'), 'd'):>10} "
              f"{f(100 * (c.get('realtime_deadline_miss_rate') or 0), '.3f'):>9} "
              f"{f(c['relay_copies_per_s'], '.0f'):>10} {f(c['agent_rss_mb_mean']):>12} "
              f"{f(c['startup_s']):>9}")
    print("CPU ms per lock-step tick, by process (sum over 2 cores; sim = CPU of a whole "
          "fdi sim step, over the same ticks):")
    for c in cases:
        cpu = c.get("cpu_ms_per_tick") or {}
        parts = ", ".join(f"{k} {v:.2f}" for k, v in cpu.items())
        sb, sa = c.get("sim_before") or {}, c.get("sim_after") or {}
        print(f"  n={c['n']}: {parts}; sim {f(c.get('sim_ms_per_step'), '.2f')} "
              f"({f(sb.get('cpu_ms_per_step'), '.2f')} before, "
              f"{f(sa.get('cpu_ms_per_step'), '.2f')} after)")
    c10 = next((c for c in cases if c["n"] == 10), None)
    if c10:
        ok = (c10["lockstep_ticks_per_s"] or 0) >= 200
        print(f"{'PASS' if ok else 'FAIL'}: lock-step >= 200 ticks/s with 10 agents "
              f"({f(c10['lockstep_ticks_per_s'])})")
        if "realtime_deadline_miss_rate" in c10:
            ok = (c10["realtime_deadline_miss_rate"] or 1) < 0.001
            print(f"{'PASS' if ok else 'FAIL'}: real-time 100 Hz, < 0.1 % deadline misses "
                  f"({f(100 * (c10['realtime_deadline_miss_rate'] or 0), '.3f')} %)")
    rss_all = [c["agent_rss_mb_max"] for c in cases if c["agent_rss_mb_max"] is not None]
    if rss_all:
        print(f"{'PASS' if max(rss_all) <= 100 else 'FAIL'}: <= 100 MB per agent process "
              f"(max {max(rss_all):.1f} MB)")
    c30 = next((c for c in cases if c["n"] == 30), None)
    if c30:
        print(f"{'PASS' if c30['completed'] else 'FAIL'}: 30 agent processes complete")
    for c in cases:
        r = c.get("ratios") or {}
        for name, (n, bound, sense) in RATIO_TARGETS.items():
            if n != c["n"] or r.get(name) is None:
                continue
            ok = r[name] >= bound if sense == ">=" else r[name] <= bound
            print(f"{'PASS' if ok else 'FAIL'}: n={n} {name} {r[name]:.3f} {sense} {bound:g}")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
