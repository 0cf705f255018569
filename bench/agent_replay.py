"""An agent's tick without the wire: one robot's ``AgentGroup.act`` beside the group's
(docs/design.md §9.8).

Runs ``fdi sim`` of one configuration and, tick by tick, feeds every robot's observation
and delivered packets to a single-robot ``AgentGroup`` of its own, as an agent process
does, checking each tick that the single-robot commands equal the group's bit for bit
(it stops with an error where they do not). Per configuration it reports:

- the group's ``act`` per step and per robot (what ``fdi sim`` pays for a robot);
- a single robot's ``act`` per tick: mean, median, 99th percentile and maximum, and its
  ratio to the group's per robot (the issue's target for a whole agent process is 4);
- the ticks whose sum over the robots' single ``act`` is largest, against the median
  tick (bursts: what a real-time deadline sees), and the EM refits of the PLR estimators
  (count, mean and largest time);
- each robot prepares its tick's packet side first (``AgentGroup.prepare``, as a
  real-time agent does when its packets come before its readings) and then acts: the
  share of the work done ahead, and what is left after the readings arrive (mean, p99,
  max, and its busiest ticks): the part of a tick on a real-time deadline's path.

Cases: ``n = 10, T = 0.01 s`` and ``n = 30, T = 0.05 s`` (bench/realtime.py's, a stop and a
bias fault at ``--onset``). Prints a table and writes bench/results/agent_replay.json. Not
a test: always exits 0 (except on a command mismatch). Timings are wall clock in one
process; read them beside the host's state (``fdi sim``'s own rate is in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from realtime import run_config, with_window_phase

from fdi.agent.agent import AgentGroup, AgentOutput
from fdi.core import plr as plr_module
from fdi.core.packets import Inbox
from fdi.core.plr import WINDOW_PHASES
from fdi.sim import Simulator

CASES = ((10, 0.01), (30, 0.05))
TOP_TICKS = 8


def deliver_and_step(sim: Simulator, out: AgentOutput, p: np.ndarray, t: float
                     ) -> list[Inbox]:
    """The group's packets of the tick through ``sim``'s relay (positions ``p`` at time
    ``t``), then the world's step on its commands; returns each robot's own inbox."""
    inbox = sim.relay.deliver(out.packets, p, t).inbox
    sim.inbox = inbox
    sim.world.step(out.u)
    return [Inbox(inbox.packets, inbox.dst[sel], inbox.pkt[sel])
            for sel in (inbox.dst == i for i in range(sim.config.n))]


def replay(n: int, dt: float, duration: float, onset: float | None, seed: int = 0,
           window_phase: str = "aligned", clock: Callable[[], float] = time.perf_counter
           ) -> dict[str, Any]:
    """One configuration's replay; see the module docstring. ``clock``: what times each
    ``act`` (wall time; ``time.thread_time``: this thread's CPU time)."""
    cfg = with_window_phase(run_config(n, dt, seed, duration, onset), window_phase)
    sim = Simulator(cfg)
    singles = [AgentGroup(np.array([i]), cfg.agent_params()) for i in range(n)]
    inboxes = [Inbox.empty() for _ in range(n)]
    fits: list[float] = []
    fit_mixture = plr_module.fit_mixture

    def timed_fit(samples: np.ndarray, params: plr_module.PLRParams) -> plr_module.Mixture:
        t0 = clock()
        try:
            return fit_mixture(samples, params)
        finally:
            fits.append(clock() - t0)

    group_s = np.zeros(cfg.ticks)
    single_s = np.zeros((cfg.ticks, n))
    prepare_s = np.zeros((cfg.ticks, n))
    plr_module.fit_mixture = timed_fit
    try:
        for k in range(cfg.ticks):
            w = sim.world
            obs = w.observe()
            p, t = w.p, w.t
            before = len(fits)
            t0 = clock()
            out = sim.agents.act(obs, sim.inbox)
            group_s[k] = clock() - t0
            del fits[before:]  # the group's own refits: only single robots' are counted
            u = np.empty_like(out.u)
            for i, g in enumerate(singles):
                o = obs.for_robots(np.array([i]))
                t0 = clock()
                g.prepare(k, inboxes[i])
                t1 = clock()
                u[i] = g.act(o).u[0]
                single_s[k, i] = clock() - t0
                prepare_s[k, i] = t1 - t0
            if not np.array_equal(u, out.u):
                raise SystemExit(f"n={n} T={dt:g} tick {k}: single-robot commands differ from "
                                 f"the group's by {np.abs(u - out.u).max():.3g}")
            inboxes = deliver_and_step(sim, out, p, t)
    finally:
        plr_module.fit_mixture = fit_mixture
    ms = single_s * 1e3
    per_tick = ms.sum(axis=1)
    group_robot_ms = float(group_s.mean() * 1e3 / n)
    top = np.argsort(-per_tick, kind="stable")[:TOP_TICKS]
    after = ms - prepare_s * 1e3  # what is left after the readings arrive
    after_tick = after.sum(axis=1)
    top_after = np.argsort(-after_tick, kind="stable")[:TOP_TICKS]
    f = np.array(fits) * 1e3
    return {
        "n": n, "dt": dt, "duration_s": duration, "onset_s": onset, "ticks": cfg.ticks,
        "window_phase": window_phase,
        "group_act_ms_per_step": float(group_s.mean() * 1e3),
        "group_act_ms_per_robot": group_robot_ms,
        "single_act_ms": {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)),
                          "p99": float(np.percentile(ms, 99)), "max": float(ms.max())},
        "single_over_group_robot": float(ms.mean() / group_robot_ms),
        "median_tick_all_robots_ms": float(np.median(per_tick)),
        "busiest_ticks": [{"tick": int(k), "all_robots_ms": float(per_tick[k]),
                           "worst_robot_ms": float(ms[k].max())} for k in sorted(top)],
        "prepare_ms": {"mean": float(prepare_s.mean() * 1e3),
                       "share_of_single_act": float(prepare_s.sum() / single_s.sum())},
        "after_readings_ms": {"mean": float(after.mean()), "p99": float(np.percentile(after, 99)),
                              "max": float(after.max())},
        "median_tick_all_robots_after_readings_ms": float(np.median(after_tick)),
        "busiest_ticks_after_readings": [
            {"tick": int(k), "all_robots_ms": float(after_tick[k]),
             "worst_robot_ms": float(after[k].max())} for k in sorted(top_after)],
        "em_refits": {"count": int(f.size), "mean_ms": float(f.mean()) if f.size else None,
                      "max_ms": float(f.max()) if f.size else None,
                      "share_of_single_act": float(f.sum() / ms.sum())},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=15.0, help="s per run")
    ap.add_argument("--onset", type=float, default=8.0,
                    help="s, onset of the stop and bias faults (negative: none)")
    ap.add_argument("--cases", default=None, help="N:T,... (default 10:0.01,30:0.05)")
    ap.add_argument("--window-phase", default="aligned,robot",
                    help="PLR window phases to replay, comma-separated "
                         f"({', '.join(WINDOW_PHASES)})")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="time each act by wall time (default) or by this thread's CPU time, "
                         "which other processes sharing the cores do not add to but may "
                         "still slow (caches)")
    ap.add_argument("--out", default="bench/results/agent_replay.json")
    args = ap.parse_args()
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    cases = (CASES if args.cases is None else
             [(int(a), float(b)) for a, b in (c.split(":") for c in args.cases.split(","))])
    onset = None if args.onset < 0 else args.onset
    rows = []
    t0 = time.perf_counter()
    phases = args.window_phase.split(",")
    for n, dt in cases:
        for phase in phases:
            print(f"n={n} T={dt:g} windows {phase}: replaying {args.duration:g} s ...",
                  file=sys.stderr, flush=True)
            rows.append(replay(n, dt, args.duration, onset, window_phase=phase, clock=clock))
    print(f"{'n':>3} {'T s':>5} {'windows':>8} {'group/robot ms':>14} {'single mean':>11} "
          f"{'p99':>6} {'max':>6} {'ratio':>6} {'median tick':>11} "
          "busiest ticks (all robots ms)")
    for r in rows:
        s = r["single_act_ms"]
        busiest = ", ".join(f"{b['tick']}:{b['all_robots_ms']:.1f}" for b in r["busiest_ticks"])
        print(f"{r['n']:>3} {r['dt']:>5g} {r['window_phase']:>8} "
              f"{r['group_act_ms_per_robot']:>14.3f} "
              f"{s['mean']:>11.3f} {s['p99']:>6.2f} {s['max']:>6.2f} "
              f"{r['single_over_group_robot']:>6.1f} {r['median_tick_all_robots_ms']:>11.2f} "
              f"{busiest}")
        em = r["em_refits"]
        print(f"    EM refits: {em['count']}, mean {em['mean_ms'] or 0:.3f} ms, max "
              f"{em['max_ms'] or 0:.3f} ms, {100 * em['share_of_single_act']:.1f} % of act")
        a, pr = r["after_readings_ms"], r["prepare_ms"]
        busiest = ", ".join(f"{b['tick']}:{b['all_robots_ms']:.1f}"
                            for b in r["busiest_ticks_after_readings"])
        share = 100 * pr["share_of_single_act"]
        print(f"    after the readings (packets prepared ahead, {share:.0f} % of act): "
              f"mean {a['mean']:.3f}, p99 {a['p99']:.2f}, max {a['max']:.2f} ms; "
              f"median tick {r['median_tick_all_robots_after_readings_ms']:.2f}; busiest {busiest}")
    write_result(args.out, {"benchmark": "agent_replay", "clock": args.clock, "cases": rows},
                 t0)


def write_result(path: str, fields: dict[str, Any], t0: float,
                 machine: dict[str, Any] | None = None) -> None:
    """Write a replay bench's JSON: ``fields``, the wall seconds since ``t0`` and the
    machine (with ``machine``'s extra entries)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        **fields, "wall_s": time.perf_counter() - t0,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform(), "loadavg": os.getloadavg(),
                    **(machine or {})}}, indent=1, default=float) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
