"""An agent's tick in instructions: one robot's ``AgentGroup`` beside the group's, counted
by valgrind's callgrind (docs/design.md §9.8).

bench/agent_replay.py times the same work on the wall clock, which on a shared host moves
by tens of per cent from one run to the next. Instructions do not: callgrind counts the
same total for the same binary and inputs whatever else the machine does, so a change of
a few per cent in the agent's cost shows, and the ratio the emulator's target is about
(an agent process's robot against ``fdi sim``'s robot) is measured without the host.

How: ``fdi sim`` of bench/realtime.py's configuration runs natively to tick ``--from-tick``,
where the group and one single-robot group per robot are copied, and on for ``--ticks``
more, recording each tick's observation and deliveries. Three child processes load that
snapshot under callgrind: one only warms up (a copy of each group acts on the first
``WARM_TICKS`` ticks, so lazy imports and first calls are paid by all three), one then
replays the group's ``act``, one every single robot's ``prepare`` + ``act``. The
differences are the instructions of the two replays. Native runs of the same replays,
checked bit for bit against the group, give the thread CPU beside them (valgrind's
floating point is not the hardware's, so its replays are not checked).

The process (``--what process``): a lock-step emulator run of bench/emulator.py's
configuration (n robots, 10 % Bernoulli loss; router, world, relay and n - 1 agents
started as ``fdi`` commands, no recorder) with one agent process under callgrind, all its
threads counted (Zenoh's, the decoding callbacks, the main thread), and ``fdi sim``'s
step of the same configuration, each at two durations: the difference is the cost of the
ticks in between, startup and imports left out. That is the emulator's target measured
in instructions: an agent process's tick against the simulator's robot (its whole step,
world and radio included, over n).

Reports instructions per group step, per robot of the group, per single-robot tick and
their ratio; an agent process's tick and ``fdi sim``'s step and robot and their ratio; in
a table and in bench/results/agent_instructions.json. Not a test: exits 0, or 2 where
valgrind is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from agent_replay import deliver_and_step, write_result
from realtime import run_config
from sim_scaling import git_commit

from fdi.agent.agent import AgentGroup
from fdi.core.packets import Inbox
from fdi.sim import Simulator

WARM_TICKS = 10
PHASES = ("none", "group", "single")
COLLECTED = re.compile(r"Collected\s*:\s*(\d+)")


def snapshot(n: int, dt: float, from_tick: int, ticks: int, onset: float | None,
             seed: int = 0) -> dict[str, Any]:
    """The groups at ``from_tick`` and the inputs of the ``ticks`` after it, with the
    group's commands; fails where a single robot's command differs from the group's."""
    duration = (from_tick + ticks + 1) * dt
    cfg = run_config(n, dt, seed, duration, onset)
    sim = Simulator(cfg)
    singles = [AgentGroup(np.array([i]), cfg.agent_params()) for i in range(n)]
    inboxes = [Inbox.empty() for _ in range(n)]
    snap: dict[str, Any] = {"n": n, "dt": dt, "from_tick": from_tick, "inputs": []}
    for k in range(from_tick + ticks):
        if k == from_tick:
            snap["group"] = copy.deepcopy(sim.agents)
            snap["singles"] = copy.deepcopy(singles)
        w = sim.world
        obs = w.observe()
        p, t = w.p, w.t
        per = [(obs.for_robots(np.array([i])), inboxes[i]) for i in range(n)]
        if k >= from_tick:
            snap["inputs"].append((obs, sim.inbox, per))
        out = sim.agents.act(obs, sim.inbox)
        for i, g in enumerate(singles):
            g.prepare(k, per[i][1])
            u_i = g.act(per[i][0]).u[0]
            if not np.array_equal(u_i, out.u[i]):
                raise SystemExit(f"tick {k} robot {i}: the single robot's command differs "
                                 f"from the group's by {np.abs(u_i - out.u[i]).max():.3g}")
        inboxes = deliver_and_step(sim, out, p, t)
    return snap


def replay(snap: dict[str, Any], phase: str) -> float:
    """Run ``phase`` of ``snap`` (after the warm-up on copies); returns its thread CPU s."""
    group, singles = copy.deepcopy(snap["group"]), copy.deepcopy(snap["singles"])
    _run(snap, "group", group, singles, WARM_TICKS)
    _run(snap, "single", group, singles, WARM_TICKS)
    c0 = time.thread_time()
    _run(snap, phase, snap["group"], snap["singles"], len(snap["inputs"]))
    return time.thread_time() - c0


def _run(snap: dict[str, Any], phase: str, group: AgentGroup, singles: list[AgentGroup],
         ticks: int) -> None:
    k0 = snap["from_tick"]
    for m, (obs, inbox, per) in enumerate(snap["inputs"][:ticks]):
        if phase == "group":
            group.act(obs, inbox)
        elif phase == "single":
            for g, (o, ib) in zip(singles, per, strict=True):
                g.prepare(k0 + m, ib)
                g.act(o)


def child(path: str, phase: str) -> None:
    with open(path, "rb") as f:
        snap = pickle.load(f)
    replay(snap, phase)


def _env() -> dict[str, str]:
    """The environment of every counted process: fixed hash seed, one BLAS thread."""
    return dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1")


def _callgrind(out_file: str, cmd: list[str]) -> list[str]:
    return ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_file}", *cmd]


def _instructions(log: str, what: str) -> int:
    m = COLLECTED.search(log)
    if m is None:
        raise SystemExit(f"callgrind of {what} reported no count:\n{log[-2000:]}")
    return int(m.group(1))


def _counted_child(args: list[str], out_file: str, what: str) -> int:
    """Instructions of this script run with ``args`` under callgrind."""
    res = subprocess.run(_callgrind(out_file, [sys.executable, __file__, *args]), env=_env(),
                         capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"callgrind of {what} failed ({res.returncode}):\n"
                         f"{res.stderr[-2000:]}")
    return _instructions(res.stderr, what)


def counted(path: str, phase: str, workdir: str) -> int:
    """Instructions of a child process doing ``phase`` of the snapshot at ``path``."""
    return _counted_child(["--child", path, phase], f"{workdir}/callgrind.{phase}.out",
                          f"phase {phase}")


def measure(n: int, dt: float, from_tick: int, ticks: int, onset: float | None
            ) -> dict[str, Any]:
    print(f"n={n} T={dt:g}: snapshot at tick {from_tick}, {ticks} ticks ...",
          file=sys.stderr, flush=True)
    snap = snapshot(n, dt, from_tick, ticks, onset)
    native = {phase: replay(copy.deepcopy(snap), phase) for phase in ("group", "single")}
    with tempfile.TemporaryDirectory(prefix="fdi-cg-") as tmp:
        path = f"{tmp}/snapshot.pkl"
        with open(path, "wb") as f:
            pickle.dump(snap, f)
        print(f"n={n} T={dt:g}: three runs under callgrind ...", file=sys.stderr, flush=True)
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(max_workers=len(PHASES)) as pool:
            ir = dict(zip(PHASES, pool.map(lambda ph: counted(path, ph, tmp), PHASES),
                          strict=True))
    group, single = ir["group"] - ir["none"], ir["single"] - ir["none"]
    robot_ticks = n * ticks
    return {
        "n": n, "dt": dt, "onset_s": onset, "from_tick": from_tick, "ticks": ticks,
        "instructions": {
            "warm_up_only": ir["none"],
            "group_per_step": group / ticks,
            "group_per_robot": group / robot_ticks,
            "single_per_robot_tick": single / robot_ticks,
            "single_over_group_robot": single / group,
        },
        "native_thread_cpu_ms": {
            "group_per_robot": native["group"] * 1e3 / robot_ticks,
            "single_per_robot_tick": native["single"] * 1e3 / robot_ticks,
            "single_over_group_robot": native["single"] / native["group"],
        },
    }


def _fdi(*args: str) -> list[str]:
    return [sys.executable, "-m", "fdi.cli", *args]


def agent_process_run(n: int, duration: float, robot: int, workdir: str) -> tuple[int, str]:
    """Instructions of agent ``robot``'s process over a lock-step emulator run of
    ``duration`` s, and the agent's exit summary line. Every process it starts is
    stopped before it returns."""
    from fdi.zenoh_util import free_tcp_endpoint

    ep = free_tcp_endpoint()
    rid = f"cg{os.getpid()}x{int(duration * 1000)}"
    env = _env()
    common = ["--run-id", rid, "--quiet"]
    join = ["--connect", ep, "--join-timeout", "300", "--stall-timeout", "300"]
    procs: list[subprocess.Popen[bytes]] = []

    def start(cmd: list[str], name: str) -> subprocess.Popen[bytes]:
        with open(f"{workdir}/{name}.log", "wb") as log:
            p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                 start_new_session=True)
        procs.append(p)
        return p

    try:
        start(_fdi("router", "--listen", ep, "--until-done", *common), "router")
        world = start(_fdi("world", "--n", str(n), "--duration", str(duration),
                           "--loss", "bernoulli:0.1", "--no-recorder", *common, *join),
                      "world")
        start(_fdi("netem", *common, "--connect", ep, "--join-timeout", "300"), "netem")
        for i in range(n):
            if i != robot:
                start(_fdi("agent", "--id", str(i), *common, *join), f"agent-{i}")
        measured = start(_callgrind(f"{workdir}/callgrind.agent.out",
                                    _fdi("agent", "--id", str(robot), "--run-id", rid, *join)),
                         "agent-measured")
        try:
            ok = (measured.wait(timeout=60.0 + duration * 200.0) == 0
                  and world.wait(timeout=60) == 0)
        except subprocess.TimeoutExpired:
            ok = False
        log = Path(f"{workdir}/agent-measured.log").read_text()
        if not ok:
            world_log = Path(f"{workdir}/world.log").read_text()
            raise SystemExit(f"the emulator run of {duration:g} s failed or timed out; "
                             f"the measured agent's log:\n{log[-1500:]}\nthe world's:\n"
                             f"{world_log[-1500:]}")
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    summary = next((ln for ln in log.splitlines() if ln.startswith("{")), "")
    return _instructions(log, f"agent {robot}"), summary


def sim_child(n: int, duration: float) -> None:
    from emulator import config

    sim = Simulator(config(n, duration))
    for _ in range(sim.config.ticks):
        sim.step()


def sim_run(n: int, duration: float, workdir: str) -> int:
    """Instructions of a process that builds ``fdi sim`` of the configuration and steps
    it through ``duration`` s."""
    return _counted_child(["--child-sim", str(n), str(duration)],
                          f"{workdir}/callgrind.sim.out", "fdi sim")


def measure_process(n: int, durations: tuple[float, float], robot: int) -> dict[str, Any]:
    short, long = durations
    dt = 0.01
    ticks = round((long - short) / dt)
    agent, sim = {}, {}
    with tempfile.TemporaryDirectory(prefix="fdi-cg-") as tmp:
        for d in durations:
            print(f"n={n}: lock-step run of {d:g} s, agent {robot} under callgrind ...",
                  file=sys.stderr, flush=True)
            agent[d], summary = agent_process_run(n, d, robot, tmp)
            print(f"n={n}: fdi sim of {d:g} s under callgrind ...", file=sys.stderr,
                  flush=True)
            sim[d] = sim_run(n, d, tmp)
    per_tick = (agent[long] - agent[short]) / ticks
    per_step = (sim[long] - sim[short]) / ticks
    return {
        "n": n, "robot": robot, "durations_s": list(durations), "ticks": ticks,
        "agent_process_total": agent, "sim_process_total": sim,
        "agent_process_per_tick": per_tick,
        "sim_per_step": per_step,
        "sim_per_robot": per_step / n,
        "agent_process_over_sim_robot": per_tick / (per_step / n),
        "agent_exit_summary_long_run": summary,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="10:0.01", help="N:T,... (default 10:0.01)")
    ap.add_argument("--from-tick", default="700,850",
                    help="ticks to start a replay at, comma-separated (default 700,850: "
                         "a formed flock, and just after the faults at --onset)")
    ap.add_argument("--ticks", type=int, default=100, help="ticks per replay")
    ap.add_argument("--onset", type=float, default=8.0,
                    help="s, onset of the stop and bias faults (negative: none)")
    ap.add_argument("--out", default="bench/results/agent_instructions.json")
    ap.add_argument("--what", default="replay,process",
                    help="replay (act alone), process (a whole agent process), or "
                         "replay,process (both, the default)")
    ap.add_argument("--process-durations", default="2,6",
                    help="s, the two lock-step runs the process figure is the difference "
                         "of (default 2,6: ticks 200-599)")
    ap.add_argument("--child", nargs=2, metavar=("SNAPSHOT", "PHASE"), help=argparse.SUPPRESS)
    ap.add_argument("--child-sim", nargs=2, metavar=("N", "DURATION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    if args.child_sim:
        sim_child(int(args.child_sim[0]), float(args.child_sim[1]))
        return
    if shutil.which("valgrind") is None:
        print("agent_instructions: valgrind is not installed (apt-get install valgrind)",
              file=sys.stderr)
        sys.exit(2)
    onset = None if args.onset < 0 else args.onset
    cases = [(int(a), float(b)) for a, b in (c.split(":") for c in args.cases.split(","))]
    t0 = time.perf_counter()
    what = set(args.what.split(","))
    if not what <= {"replay", "process"}:
        ap.error(f"--what: replay and/or process, not {args.what!r}")
    rows = ([measure(n, dt, int(k), args.ticks, onset) for n, dt in cases
             for k in args.from_tick.split(",")] if "replay" in what else [])
    short, long = (float(x) for x in args.process_durations.split(","))
    processes = ([measure_process(n, (short, long), robot=n // 2) for n, _ in cases]
                 if "process" in what else [])
    if rows:
        print(f"{'n':>3} {'T s':>5} {'ticks':>9} {'group/robot':>12} {'single':>10}"
              f" {'ratio':>6} {'native ms group/robot':>22} {'single':>7} {'ratio':>6}")
    for r in rows:
        ins, nat = r["instructions"], r["native_thread_cpu_ms"]
        span = f"{r['from_tick']}+{r['ticks']}"
        print(f"{r['n']:>3} {r['dt']:>5g} {span:>9} {ins['group_per_robot'] / 1e3:>10.0f} k"
              f" {ins['single_per_robot_tick'] / 1e3:>8.0f} k"
              f" {ins['single_over_group_robot']:>6.2f}"
              f" {nat['group_per_robot']:>22.3f} {nat['single_per_robot_tick']:>7.3f}"
              f" {nat['single_over_group_robot']:>6.2f}")
    if processes:
        print(f"{'n':>3} {'ticks':>6} {'agent process/tick':>19} {'sim/step':>10} "
              f"{'sim/robot':>10} {'ratio':>6}")
    for r in processes:
        print(f"{r['n']:>3} {r['ticks']:>6} {r['agent_process_per_tick'] / 1e3:>17.0f} k"
              f" {r['sim_per_step'] / 1e3:>8.0f} k {r['sim_per_robot'] / 1e3:>8.0f} k"
              f" {r['agent_process_over_sim_robot']:>6.2f}")
    valgrind = subprocess.run(["valgrind", "--version"], capture_output=True, text=True,
                              check=False).stdout.strip()
    write_result(args.out, {"benchmark": "agent_instructions", "git_commit": git_commit(),
                            "cases": rows, "processes": processes}, t0, {"valgrind": valgrind})


if __name__ == "__main__":
    main()
