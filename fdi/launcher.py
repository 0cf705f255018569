"""``fdi run``: the whole emulator on one machine.

Starts a Zenoh router, the world, the netem relay and one process per robot (with the
``spawn`` or ``forkserver`` start method: no child is forked from a process holding a
Zenoh session), runs the recorder node (``fdi.recorder``, the very node ``fdi record``
runs) in a thread of its own, shows progress, injects the emulator's own faults (agent
crashes, relay outages), samples each child's CPU and memory, adds those to the
recorder's summary, and stops every child on the way out (SIGTERM, then SIGKILL after a
grace period), also on Ctrl-C. A child that dies unexpectedly is reported by name. With
``secure``, every node joins with its own credentials of an ``fdi secure init`` directory
(``fdi.secure``).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fdi.node_base import CLOCKS, NodeError, NodeOptions
from fdi.recorder import RecorderNode
from fdi.scenario import RunConfig
from fdi.zenoh_util import DEFAULT_ROUTER_LISTEN, ShutdownFlag, ZenohOptions

GRACE_S = 1.0  # SIGTERM -> SIGKILL


@dataclass(frozen=True)
class LaunchOptions:
    """``listen``: the router's endpoint (default tcp/127.0.0.1:7447). ``crash``: (robot,
    time s) pairs: the launcher SIGKILLs that robot's agent process once the world reaches
    that time (the ``crash`` fault of docs/design.md §4.12: a real fault of the emulator).
    ``relay_down``: (from s, to s) outages: the relay is SIGKILLed at the first time and a
    new relay started at the second (inf: never). ``secure``: an ``fdi secure init``
    directory; the router and every node use its configs (``zenoh_config`` is then
    ignored), over TLS if it was made with ``--tls``."""

    run_id: str = "default"
    listen: str = DEFAULT_ROUTER_LISTEN
    zenoh_config: str | None = None
    clock: str = "lockstep"
    crash: tuple[tuple[int, float], ...] = ()
    relay_down: tuple[tuple[float, float], ...] = ()
    secure: str | None = None
    join_timeout: float = 120.0
    stall_timeout: float = 10.0
    plots: bool = True
    progress: bool = True
    verbose: bool = False
    start_method: str = "spawn"


# ------------------------------------------------------------------------- children


def _child(role: str, ident: int, config: RunConfig | None, opts: NodeOptions,
           kwargs: dict[str, Any]) -> None:
    """Entry point of a child. It leaves when the launcher (``opts.parent_pid``) is gone:
    no orphan outlives a run."""
    code = 0
    try:
        if role == "router":
            from fdi import router

            router.main(opts)
        elif role == "world":
            from fdi.world import node as world_node

            assert config is not None
            world_node.main(config, opts, **kwargs)
        elif role == "netem":
            from fdi.netem import node as netem_node

            netem_node.main(opts)
        elif role == "agent":
            from fdi.agent import node as agent_node

            agent_node.main(ident, opts)
        else:  # pragma: no cover
            raise ValueError(role)
    except NodeError as exc:
        print(f"[{role}{'' if role != 'agent' else ' ' + str(ident)}] error: {exc}",
              file=sys.stderr, flush=True)
        code = 1
    except KeyboardInterrupt:
        code = 130
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    # The session is closed and nothing is left to flush but stdio: leave now. A full
    # interpreter teardown after a Zenoh session has run can take over a second, which
    # would break the launcher's "every child gone within 2 s of Ctrl-C".
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


START_METHODS = ("spawn", "forkserver")
# Pure modules a forkserver imports once before forking children. No Zenoh among them: the
# server process never holds a session (nor the Zenoh runtime) when it forks. Nor scipy or
# scikit-learn: every forked child would carry them (an agent needs neither; the world
# imports scipy.spatial itself).
PRELOAD = ["numpy", "fdi.scenario", "fdi.agent.agent", "fdi.world.world", "fdi.netem.relay",
           "fdi.wire"]


class Children:
    """The launcher's child processes by name; stops them all, never leaving orphans.

    ``spawn`` (the default) starts each child as a fresh interpreter, which imports numpy
    and fdi again. ``forkserver`` forks each child from a fresh server process that has
    imported the pure modules (``PRELOAD``) but never Zenoh, so a child starts with them
    loaded (docs/design.md §2.1).
    """

    def __init__(self, start_method: str = "spawn") -> None:
        if start_method not in START_METHODS:
            raise ValueError(f"start method must be one of {START_METHODS}")
        self.ctx = mp.get_context(start_method)
        if start_method == "forkserver":
            self.ctx.set_forkserver_preload(PRELOAD)
        self.procs: dict[str, Any] = {}
        self.expected_exit: set[str] = set()
        self.reported: set[str] = set()

    def start(self, name: str, *args: Any) -> None:
        p = self.ctx.Process(target=_child, args=args, name=name, daemon=False)
        p.start()
        self.procs[name] = p

    def pid(self, name: str) -> int | None:
        p = self.procs.get(name)
        return None if p is None else p.pid

    def kill(self, name: str) -> None:
        """SIGKILL a child on purpose (a crash fault)."""
        p = self.procs.get(name)
        if p is not None and p.is_alive():
            self.expected_exit.add(name)
            os.kill(p.pid, signal.SIGKILL)

    def died(self) -> list[tuple[str, int | None]]:
        """Children that exited unexpectedly since the last call: (name, exit code)."""
        out = []
        for name, p in self.procs.items():
            if name in self.reported or name in self.expected_exit or p.is_alive():
                continue
            self.reported.add(name)
            if p.exitcode != 0:
                out.append((name, p.exitcode))
        return out

    def wait(self, names: list[str], timeout: float) -> None:
        end = time.monotonic() + timeout
        for name in names:
            p = self.procs.get(name)
            if p is not None:
                p.join(max(0.0, end - time.monotonic()))

    def stop(self, names: list[str] | None = None, grace: float = GRACE_S) -> None:
        """SIGTERM the given (default all) children, SIGKILL whoever is left after
        ``grace`` seconds, and reap them all."""
        names = list(self.procs) if names is None else names
        procs = [(n, self.procs[n]) for n in names if n in self.procs]
        for n, p in procs:
            self.expected_exit.add(n)
            if p.is_alive():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGTERM)
        end = time.monotonic() + grace
        for _, p in procs:
            p.join(max(0.0, end - time.monotonic()))
        for _, p in procs:
            if p.is_alive():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
        for _, p in procs:
            p.join(2.0)

    def exit_codes(self) -> dict[str, int | None]:
        return {n: p.exitcode for n, p in self.procs.items()}


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds a process has used so far, from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process from /proc (psutil is not a dependency)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def wait_tcp(endpoint: str, timeout: float, alive: Any = None) -> bool:
    """Wait until ``tcp/host:port`` accepts connections (the router is up)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if alive is not None and not alive():
            return False
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex((host, int(port))) == 0:
                return True
        time.sleep(0.05)
    return False


# ------------------------------------------------------------------------- the parts


class NodeConfigs:
    """How each process joins: the router listens on ``listen``, every node is its
    client; with a secure directory, each one with its own credentials (and over TLS if
    the directory says so)."""

    def __init__(self, opts: LaunchOptions, parent_pid: int) -> None:
        self.secure = None
        ep = opts.listen
        if opts.secure is not None:
            from fdi.secure import SecureDir

            self.secure = SecureDir(opts.secure)
            ep = self.secure.endpoint_scheme(ep)
        self.endpoint = ep
        self.base = NodeOptions(
            run_id=opts.run_id,
            zenoh=ZenohOptions(connect=[ep], mode="client", multicast=False,
                               config_file=opts.zenoh_config),
            join_timeout=opts.join_timeout, stall_timeout=opts.stall_timeout,
            quiet=not opts.verbose, parent_pid=parent_pid)

    def _file(self, name: str, fallback: str | None) -> str | None:
        return str(self.secure.config_path(name)) if self.secure is not None else fallback

    def router(self) -> NodeOptions:
        return replace(self.base, zenoh=ZenohOptions(
            listen=[self.endpoint], multicast=False,
            config_file=self._file("router", self.base.zenoh.config_file)))

    def node(self, name: str) -> NodeOptions:
        """Options of node ``name``: world, netem, recorder or agent-<i>."""
        return replace(self.base, zenoh=replace(
            self.base.zenoh, config_file=self._file(name, self.base.zenoh.config_file)))


class FaultSchedule:
    """The emulator's own faults, by tick: agent crashes (SIGKILL) and relay outages
    (SIGKILL, then a new relay). :meth:`apply` carries out whatever is due."""

    def __init__(self, opts: LaunchOptions, dt: float) -> None:
        self.crash_at = sorted((round(t / dt), i) for i, t in opts.crash)
        self.relay_at = sorted([(round(a / dt), "down") for a, _ in opts.relay_down]
                               + [(round(b / dt), "up") for _, b in opts.relay_down
                                  if b < float("inf")])
        self.relay_name = "netem"

    def apply(self, newest: int, kids: Children, configs: NodeConfigs,
              say: Any) -> None:
        while self.crash_at and newest >= self.crash_at[0][0]:
            _, i = self.crash_at.pop(0)
            say(f"crash: SIGKILL agent {i} (pid {kids.pid(f'agent-{i}')}) at tick {newest}")
            kids.kill(f"agent-{i}")
        while self.relay_at and newest >= self.relay_at[0][0]:
            _, what = self.relay_at.pop(0)
            if what == "down":
                say(f"relay outage: SIGKILL {self.relay_name} at tick {newest}")
                kids.kill(self.relay_name)
            else:
                self.relay_name = f"netem-{len(kids.procs)}"
                say(f"relay outage over: starting {self.relay_name} at tick {newest}")
                kids.start(self.relay_name, "netem", 0, None, configs.node("netem"), {})


class Profile:
    """CPU per child per tick over the middle of the run (first quarter to half: where a
    tick's time goes, without startup), and resident memory at half-time."""

    def __init__(self, ticks: int) -> None:
        self.ticks = ticks
        self.cpu_from: tuple[int, float, dict[str, float | None]] | None = None
        self.cpu_ms_per_tick: dict[str, float] | None = None
        self.rss: dict[str, float | None] | None = None

    def sample(self, k: int, kids: Children) -> None:
        ticks = self.ticks
        if self.cpu_from is None and k >= ticks // 4:
            self.cpu_from = (k, time.process_time(),
                             {name: cpu_s(p.pid) for name, p in kids.procs.items()})
        if self.rss is None and k >= ticks // 2:
            self.rss = {name: rss_mb(p.pid) for name, p in kids.procs.items()
                        if p.is_alive()}
            if self.cpu_from is not None and k > self.cpu_from[0]:
                k0, own0, c0 = self.cpu_from
                # The launcher's own CPU is the recorder's (it runs in a launcher thread).
                cpu = {"launcher": 1e3 * (time.process_time() - own0) / (k - k0)}
                for name, p in kids.procs.items():
                    a, b = c0.get(name), cpu_s(p.pid)
                    if a is not None and b is not None:
                        cpu[name] = 1e3 * (b - a) / (k - k0)
                self.cpu_ms_per_tick = cpu


class ProgressLine:
    """One line a second: who has joined, then the tick, the rate and who is up."""

    def __init__(self, n: int, ticks: int, say: Any, t_launch: float) -> None:
        self.n, self.ticks, self.say, self.t_launch = n, ticks, say, t_launch
        self.last = 0.0

    def show(self, rec: RecorderNode, k: int, started: bool, t_run: float | None) -> None:
        now = time.monotonic()
        if now - self.last < 1.0:
            return
        self.last = now
        n = self.n
        agents, relay = rec.alive.count("agent"), rec.alive.has("netem")
        if not started:
            self.say(f"starting: {agents}/{n} agents joined, relay "
                     f"{'up' if relay else 'not yet'} ({now - self.t_launch:.0f} s)")
        else:
            rate = k / (now - t_run) if t_run and now > t_run else 0.0
            self.say(f"tick {k}/{self.ticks} ({100 * k / max(1, self.ticks):.0f} %), "
                     f"{rate:.0f} ticks/s, agents {agents}/{n}, relay "
                     f"{'up' if relay else 'DOWN'}")


def _say(msg: str) -> None:
    print(f"[fdi run] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------- launcher


def main(config: RunConfig, out_dir: str | Path, options: LaunchOptions | None = None,
         stop_event: threading.Event | None = None) -> dict[str, Any]:
    """Run the emulator for ``config``; returns the summary (also written to out_dir),
    with ``"completed": False`` if it was stopped or a vital child died."""
    opts = options or LaunchOptions()
    if opts.clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}")
    if stop_event is not None:
        return _launch(config, Path(out_dir), opts, stop_event)
    with ShutdownFlag() as flag:
        return _launch(config, Path(out_dir), opts, flag.event)


def _start(config: RunConfig, opts: LaunchOptions, configs: NodeConfigs, kids: Children,
           rec: RecorderNode) -> threading.Thread:
    """Router first; then the world (which serves the config), the relay, the agents
    and, in a thread of this process, the recorder, which fetches the config from the
    world exactly as a node started by hand would."""
    kids.start("router", "router", 0, None, configs.router(), {})
    if not wait_tcp(configs.endpoint, 15.0, kids.procs["router"].is_alive):
        raise NodeError(f"the router did not come up on {configs.endpoint}")
    kids.start("world", "world", 0, config, configs.node("world"), {"clock": opts.clock})
    kids.start("netem", "netem", 0, None, configs.node("netem"), {})
    for i in range(config.n):
        kids.start(f"agent-{i}", "agent", i, None, configs.node(f"agent-{i}"), {})
    box: dict[str, Any] = {}

    def body() -> None:
        try:
            rec.join()
            box["finished"] = rec.record()
        except BaseException as exc:  # reported by the supervisor
            box["error"] = exc
            rec.stop_event.set()

    th = threading.Thread(target=body, name="recorder", daemon=True)
    th.box = box  # type: ignore[attr-defined]
    th.start()
    return th


def _supervise(config: RunConfig, opts: LaunchOptions, configs: NodeConfigs,
               kids: Children, rec: RecorderNode, th: threading.Thread, profile: Profile,
               t_launch: float, stop: threading.Event) -> tuple[str | None, float | None]:
    """Watch the run until the recorder is done: report children that die, carry out
    the fault schedule, profile, show progress. Returns (why it ended early or None,
    when the world started)."""
    faults = FaultSchedule(opts, config.dt)
    progress = ProgressLine(config.n, config.ticks, _say, t_launch)
    t_run: float | None = None
    while th.is_alive():
        th.join(0.05)
        if stop.is_set():
            rec.stop_event.set()
        with rec.cond:
            k, newest, started = rec.next_k, rec.newest, rec.start_seen
        if started and t_run is None:
            t_run = time.monotonic()
        for name, code in kids.died():
            _say(f"child {name} (pid {kids.pid(name)}) died unexpectedly "
                 f"(exit code {code})")
            if name in ("world", "router"):
                rec.stop_event.set()
                return "a vital child died", t_run
        faults.apply(newest, kids, configs, _say)
        if started:
            profile.sample(k, kids)
        if opts.progress:
            progress.show(rec, k, started, t_run)
    box = th.box  # type: ignore[attr-defined]
    if "error" in box:
        raise box["error"]
    if box.get("finished"):
        return None, t_run
    if rec.gave_up:
        _say(rec.gave_up)
        return "the world's end of run never arrived", t_run
    return "interrupted", t_run


def _launch(config: RunConfig, out: Path, opts: LaunchOptions, stop: threading.Event
            ) -> dict[str, Any]:
    configs = NodeConfigs(opts, os.getpid())
    kids = Children(opts.start_method)
    t_launch = time.monotonic()
    rec = RecorderNode(out, replace(configs.node("recorder"), quiet=False, parent_pid=None),
                       threading.Event(), crashes=opts.crash, plots=opts.plots)
    profile = Profile(config.ticks)
    result: dict[str, Any] = {"completed": False}
    try:
        th = _start(config, opts, configs, kids, rec)
        why, t_run = _supervise(config, opts, configs, kids, rec, th, profile, t_launch,
                                stop)
        if why is None and not stop.is_set():
            # The world has finished: let the others leave on their own, then summarise.
            kids.wait([x for x in kids.procs if x != "router"], 2.0)
            result = rec.summary(
                startup_s=(t_run - t_launch) if t_run else None, rss_mb=profile.rss,
                cpu_ms_per_tick=profile.cpu_ms_per_tick,
                crashed=[{"robot": i, "t_s": t} for i, t in opts.crash],
                relay_down=[list(x) for x in opts.relay_down],
                children_exit=kids.exit_codes(), completed=True)
        else:
            why = "interrupted" if stop.is_set() else why
            _say(f"run not completed ({why}) at tick {rec.next_k}/{config.ticks}; record "
                 f"{out} holds the prefix")
            result = {"completed": False, "reason": why, "ticks_recorded": rec.next_k}
    finally:
        _shutdown(kids, rec, verbose=opts.verbose or not result.get("completed"))
    if result.get("completed"):
        rec.finish(result)
    return result


def _shutdown(kids: Children, rec: RecorderNode, *, verbose: bool) -> None:
    """Stop the nodes, close the recorder's session, stop the router; say how long it
    took when asked."""
    t_stop = time.monotonic()
    rec.stop_event.set()
    kids.stop([x for x in kids.procs if x != "router"])
    t1 = time.monotonic()
    rec.close_record()
    rec.close()
    t2 = time.monotonic()
    kids.stop(["router"])
    if verbose:
        killed = [n for n, c in kids.exit_codes().items() if c == -signal.SIGKILL]
        _say(f"stopped {len(kids.procs)} children in {time.monotonic() - t_stop:.2f} s "
             f"(nodes {t1 - t_stop:.2f} s, session {t2 - t1:.2f} s)"
             + (f"; SIGKILLed {killed}" if killed else ""))
