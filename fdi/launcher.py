"""``fdi run``: the whole emulator on one machine, and its recorder.

Starts a Zenoh router, the world, the netem relay and one process per robot (all with the
``spawn`` start method: no child is forked from a process holding a Zenoh session), shows
progress, records the run from ``truth`` and ``diag/*`` into the very record ``fdi sim``
writes (same ``RecordWriter``, same ``FlockMonitor``/``FDIMonitor``; with the same seed a
lock-step run's record equals the simulator's), writes the summary and figures, and stops
every child on the way out (SIGTERM, then SIGKILL after a grace period), also on Ctrl-C.
A child that dies unexpectedly is reported by name.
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
from types import SimpleNamespace
from typing import Any

import numpy as np

from fdi import wire
from fdi.core.links import LinkDiag
from fdi.emulator import CLOCKS, Node, NodeError, NodeOptions
from fdi.monitor import FDIMonitor, FlockMonitor, link_rows, link_true_loss
from fdi.record import RecordWriter
from fdi.scenario import RunConfig
from fdi.zenoh_util import DEFAULT_ROUTER_LISTEN, ShutdownFlag, ZenohOptions

REALTIME_LAG = 25  # ticks the recorder waits for a late diag before going on without it
GRACE_S = 1.0  # SIGTERM -> SIGKILL
TICK_LIMIT = 4 * REALTIME_LAG  # a message this far ahead of the newest truth is bogus


@dataclass(frozen=True)
class LaunchOptions:
    """``listen``: the router's endpoint (default tcp/127.0.0.1:7447). ``crash``: (robot,
    time s) pairs: the launcher SIGKILLs that robot's agent process once the world reaches
    that time (the ``crash`` fault of DESIGN.md §5: a real fault of the emulator).
    ``relay_down``: (from s, to s) outages: the relay is SIGKILLed at the first time and a
    new relay started at the second (inf: never)."""

    run_id: str = "default"
    listen: str = DEFAULT_ROUTER_LISTEN
    zenoh_config: str | None = None
    clock: str = "lockstep"
    crash: tuple[tuple[int, float], ...] = ()
    relay_down: tuple[tuple[float, float], ...] = ()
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

    ``spawn`` (the default) starts each child as a fresh interpreter, re-importing numpy
    and fdi (~0.5 s of CPU each), so 10 robots take a few seconds to start on two cores.
    ``forkserver`` forks each child from a fresh server process that has imported the
    pure modules but never Zenoh, which starts a hundred robots in seconds.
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


# ------------------------------------------------------------------------- recorder


def add_crash_faults(fdi: FDIMonitor, flock: FlockMonitor,
                     crashes: tuple[tuple[int, float], ...]) -> None:
    """Count crashed robots as faulty in the monitors (a ``crash`` is not one of the
    world's actuator fault kinds: the launcher injects it by killing the process)."""
    for robot, t in crashes:
        fdi.faults[robot] = SimpleNamespace(robot=robot, kind="crash", onset_s=t,  # type: ignore[assignment]
                                            spec=f"{robot}:crash@{t:g}")
        fdi.healthy[robot] = False
        fdi.detected_by.setdefault(robot, set())
        flock.healthy[robot] = False


class Recorder(Node):
    """Subscribes to ``truth``, ``diag/*``, ``netem/stats`` and ``ctl/*`` and writes the
    run's record tick by tick, like ``Simulator.run`` does."""

    role = "launcher"

    def __init__(self, config: RunConfig, out_dir: Path, options: NodeOptions,
                 stop_event: threading.Event, *, clock: str = "lockstep",
                 crashes: tuple[tuple[int, float], ...] = ()) -> None:
        super().__init__(options, stop_event)
        self.config = config
        self.n = n = config.n
        self.clock = clock
        self.writer = RecordWriter(out_dir, n, config.to_dict())
        self.flock = FlockMonitor(config)
        self.fdi = FDIMonitor(config)
        add_crash_faults(self.fdi, self.flock, crashes)
        self.loss = config.loss_model()
        self.truth: dict[int, wire.TruthMsg] = {}
        self.diag: dict[int, dict[int, wire.DiagMsg]] = {}
        self.core_rejected: dict[int, dict[str, Any]] = {}
        self.flagged = [set[int]() for _ in range(n)]
        self.dead: set[int] = set()
        self.next_k = 0
        self.newest = -1
        self.stop_info: dict[str, Any] | None = None
        self.start_seen = False
        self.stats: wire.NetemStatsMsg | None = None
        self.blocked_since: float | None = None
        self.final: wire.TruthMsg | None = None

    # callbacks (under self.cond)
    def _on_truth(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "truth", self.n)
        if got is None:
            return
        msg = got[1]
        if not self.next_k <= msg.tick <= self.config.ticks or msg.tick > self.newest + \
                TICK_LIMIT:
            self._wrong_tick("truth", msg.tick)
            return
        self.truth[msg.tick] = msg
        self.newest = max(self.newest, msg.tick)

    def _on_diag(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "diag", self.n)
        if got is None:
            return
        i, msg = got
        if not self.next_k <= msg.tick < self.config.ticks or msg.tick > self.newest + \
                TICK_LIMIT:
            self._wrong_tick(f"diag/{i}", msg.tick)
            return
        self.diag.setdefault(msg.tick, {})[i] = msg

    def _wrong_tick(self, what: str, tick: int) -> None:
        self._count("wrong_tick")
        self.log(f"{what} for tick {tick} rejected: recording tick {self.next_k}, newest "
                 f"truth {self.newest}", every=5.0, key="wrongtick")

    def _on_stats(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "netem_stats", self.n)
        if got is not None and (self.stats is None or got[1].tick >= self.stats.tick):
            self.stats = got[1]

    def _on_ctl(self, key: str, payload: bytes) -> None:
        got = self.decode_ctl(key, payload, self.n)
        if got is None:
            return
        name, msg = got
        if name == "start":
            self.start_seen = True
        elif name == "stop" and msg.tick == self.config.ticks:
            self.stop_info = dict(msg.info)  # the world's end of run (others ignored)

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        if role == "agent":
            (self.dead.discard if alive else self.dead.add)(i)
            if self.start_seen and self.newest + 1 < self.config.ticks:
                self.log(f"agent {i} {'joined' if alive else 'left'} (newest truth "
                         f"{self.newest})")

    def attach(self) -> None:
        run = self.run_id
        self.watch_alive(self.n)
        self.subscribe(wire.key_truth(run), self._on_truth)
        self.subscribe(wire.key_diag_all(run), self._on_diag)
        self.subscribe(wire.key_netem_stats(run), self._on_stats)
        self.subscribe(wire.key_ctl_all(run), self._on_ctl)
        self.declare_alive()

    # processing (main thread, under self.cond)
    def _ready(self, k: int) -> bool:
        if k not in self.truth or k + 1 not in self.truth:
            return False
        have = self.diag.get(k, {})
        missing = [i for i in range(self.n) if i not in have and i not in self.dead]
        if not missing:
            return True
        if self.clock == "realtime" and (self.newest >= k + REALTIME_LAG
                                         or self.stop_info is not None):
            return True  # an agent that skipped this tick: go on without its diag
        now = time.monotonic()
        if self.blocked_since is None:
            self.blocked_since = now
        if now - self.blocked_since > self.opts.stall_timeout:
            self._count("missing_diag")
            self.log(f"tick {k}: no diag from agents {missing} within "
                     f"{self.opts.stall_timeout:g} s; recording without them", every=5.0,
                     key="missdiag")
            return True
        return False

    def advance(self) -> int:
        """Record every tick that is complete; returns how many."""
        done = 0
        while self.next_k < self.config.ticks and self._ready(self.next_k):
            self._record(self.next_k)
            self.blocked_since = None
            done += 1
        if self.next_k >= self.config.ticks and self.config.ticks in self.truth:
            self.final = self.truth[self.config.ticks]
        return done

    def _record(self, k: int) -> None:
        T, T1 = self.truth.pop(k), self.truth[k + 1]
        diags = self.diag.pop(k, {})
        n = self.n
        owners, nbrs, modes, plrs, jps, jss, flg = [], [], [], [], [], [], []
        alarms = []
        for i in sorted(diags):
            d = diags[i]
            m = d.nbr.size
            owners.append(np.full(m, i, dtype=np.intp))
            nbrs.append(d.nbr)
            modes.append(d.mode.astype(np.intp))
            plr = d.plr.copy()
            plr[plr == wire.J_INVALID] = np.nan  # "no estimate yet", as LinkDiag has it
            plrs.append(plr)
            jps.append(d.j_packet)
            jss.append(d.j_sensor)
            now = {int(x) for x in d.alarms}
            flg.append(np.isin(d.nbr, d.alarms))
            alarms.extend((i, j) for j in sorted(now - self.flagged[i]))
            self.flagged[i] |= now
            if d.rejected is not None:
                self.core_rejected[i] = d.rejected

        def cat(xs: list[np.ndarray], dtype: Any) -> np.ndarray:
            return np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype=dtype)

        links = LinkDiag(cat(owners, np.intp), cat(nbrs, np.intp), cat(modes, np.intp),
                         cat(plrs, float), cat(jps, float), cat(jss, float), cat(flg, bool))
        al = np.array(alarms, dtype=np.int64).reshape(-1, 2)
        p, v, t = T.p, T.v, T.t
        u = T1.u
        u_cmd = T1.u_cmd if T1.u_cmd is not None else np.zeros((n, 2))
        self.flock.sample(k, t, p, v)
        true_loss = link_true_loss(self.loss, links, p, t, self.config.flock.r)
        events = self.fdi.on_tick(t, p, al, links, true_loss)
        self.writer.frame(k, t, p, v, u, u_cmd)
        self.writer.links(link_rows(k, links, true_loss))
        for ev in events:
            self.writer.event(ev)
        self.next_k = k + 1

    def summary(self) -> dict[str, Any]:
        cfg = self.config
        info = self.stop_info or {}
        final = self.final
        assert final is not None
        core: dict[str, int] = {}
        agents_wire: dict[str, int] = {}
        for rej in self.core_rejected.values():
            for r, c in rej.items():
                if not isinstance(c, int):
                    continue
                if r.startswith("wire."):
                    agents_wire[r[5:]] = agents_wire.get(r[5:], 0) + c
                else:
                    core[r] = core.get(r, 0) + c
        st = self.stats
        return {
            "backend": "emulator",
            "clock": self.clock,
            "n": cfg.n,
            "seed": cfg.seed,
            "duration_s": cfg.duration,
            "ticks": cfg.ticks,
            "wall_s": info.get("wall_s"),
            "steps_per_s": info.get("steps_per_s"),
            "thresholds": cfg.thresholds_used() if cfg.detection.enabled else None,
            **self.fdi.summary(),
            **self.flock.summary(final.p, final.v),
            "rejected_inputs": dict(sorted(core.items())),
            "deadline_misses": info.get("deadline_misses"),
            "deadline_miss_rate": info.get("deadline_miss_rate"),
            "late_cmds": info.get("late_cmds"),
            "wire_rejected": {
                "world": {k[4:]: v for k, v in info.items() if k.startswith("rej.")},
                "netem": dict(st.rejected or {}) if st is not None else {},
                "agents": dict(sorted(agents_wire.items())),
                "launcher": self.rejects.as_dict(),
            },
            "netem": None if st is None else {
                "delivered": int(st.delivered.sum()), "dropped": int(st.dropped.sum()),
                "links": int(st.src.size), "tick": st.tick},
        }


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


# How long the launcher waits, once the world process has exited, for the world's last
# truth and its stop message before it gives up on them (a lost message must not hang
# the run for ever; the record keeps what did arrive).
WORLD_SILENT_S = 5.0


def world_went_silent(world_alive: bool, gone_since: float | None, now: float,
                      grace: float = WORLD_SILENT_S) -> tuple[float | None, bool]:
    """``(gone_since, give_up)``: when the world was first seen gone, and whether that
    is more than ``grace`` seconds ago (the caller checks for a finished run first)."""
    if world_alive:
        return None, False
    since = now if gone_since is None else gone_since
    return since, now - since > grace


def _launch(config: RunConfig, out: Path, opts: LaunchOptions, stop: threading.Event
            ) -> dict[str, Any]:
    n, ticks = config.n, config.ticks
    ep = opts.listen
    quiet = not opts.verbose
    zc = ZenohOptions(connect=[ep], mode="client", multicast=False,
                      config_file=opts.zenoh_config)
    node_opts = NodeOptions(run_id=opts.run_id, zenoh=zc, join_timeout=opts.join_timeout,
                            stall_timeout=opts.stall_timeout, quiet=quiet,
                            parent_pid=os.getpid())
    router_opts = replace(node_opts, zenoh=ZenohOptions(listen=[ep], multicast=False,
                                                        config_file=opts.zenoh_config))
    kids = Children(opts.start_method)
    rec: Recorder | None = None
    t_launch = time.monotonic()
    result: dict[str, Any] = {"completed": False}

    def say(msg: str) -> None:
        print(f"[fdi run] {msg}", file=sys.stderr, flush=True)

    try:
        kids.start("router", "router", 0, None, router_opts, {})
        if not wait_tcp(ep, 15.0, kids.procs["router"].is_alive):
            raise NodeError(f"the router did not come up on {ep}")
        rec = Recorder(config, out, replace(node_opts, quiet=False, parent_pid=None), stop,
                       clock=opts.clock, crashes=opts.crash)
        rec.open()
        rec.attach()
        # The world serves the config; the relay and agents fetch it over Zenoh, exactly
        # as processes started by hand would.
        kids.start("world", "world", 0, config, node_opts,
                   {"clock": opts.clock, "wait_launcher": True})
        kids.start("netem", "netem", 0, None, node_opts, {})
        for i in range(n):
            kids.start(f"agent-{i}", "agent", i, None, node_opts, {})
        crash_at = sorted((round(t / config.dt), i) for i, t in opts.crash)
        relay_at = sorted([(round(a / config.dt), "down") for a, _ in opts.relay_down]
                          + [(round(b / config.dt), "up") for _, b in opts.relay_down
                             if b < float("inf")])
        relay_name = "netem"
        rss_sampled: dict[str, float | None] | None = None
        # CPU per child over the middle of the run (first quarter to half): where a
        # tick's time goes, without startup.
        cpu_from: tuple[int, float, dict[str, float | None]] | None = None
        cpu_ms_per_tick: dict[str, float] | None = None
        last_print = 0.0
        t_run: float | None = None
        vital_dead = False
        world_gone: float | None = None  # when the world was first seen to have exited
        silent_world = False
        while not stop.is_set():
            with rec.cond:
                rec.cond.wait(0.05)
                rec.advance()
                k, newest, started = rec.next_k, rec.newest, rec.start_seen
                finished = rec.final is not None and rec.stop_info is not None
                joined = rec.alive.count("agent")
            if started and t_run is None:
                t_run = time.monotonic()
            for name, code in kids.died():
                say(f"child {name} (pid {kids.pid(name)}) died unexpectedly "
                    f"(exit code {code})")
                if name in ("world", "router"):
                    vital_dead = True
            if vital_dead or finished:
                break
            world_gone, silent_world = world_went_silent(
                kids.procs["world"].is_alive(), world_gone, time.monotonic())
            if silent_world:
                with rec.cond:
                    rejects = rec.reject_summary()
                    have_truth = rec.final is not None or ticks in rec.truth
                    have_stop = rec.stop_info is not None
                say(f"the world exited, but its end of run never reached the recorder "
                    f"within {WORLD_SILENT_S:g} s (final truth {'in' if have_truth else 'missing'}"
                    f", stop {'in' if have_stop else 'missing'}; recorder rejections "
                    f"{rejects or 'none'})")
                break
            while crash_at and newest >= crash_at[0][0]:
                _, i = crash_at.pop(0)
                say(f"crash: SIGKILL agent {i} (pid {kids.pid(f'agent-{i}')}) at tick {newest}")
                kids.kill(f"agent-{i}")
            while relay_at and newest >= relay_at[0][0]:
                _, what = relay_at.pop(0)
                if what == "down":
                    say(f"relay outage: SIGKILL {relay_name} at tick {newest}")
                    kids.kill(relay_name)
                else:
                    relay_name = f"netem-{len(kids.procs)}"
                    say(f"relay outage over: starting {relay_name} at tick {newest}")
                    kids.start(relay_name, "netem", 0, None, node_opts, {})
            if cpu_from is None and k >= ticks // 4 and started:
                cpu_from = (k, time.process_time(),
                            {name: cpu_s(p.pid) for name, p in kids.procs.items()})
            if rss_sampled is None and k >= ticks // 2 and started:
                rss_sampled = {name: rss_mb(p.pid) for name, p in kids.procs.items()
                               if p.is_alive()}
                if cpu_from is not None and k > cpu_from[0]:
                    k0, own0, c0 = cpu_from
                    cpu_ms_per_tick = {"launcher": 1e3 * (time.process_time() - own0) / (k - k0)}
                    for name, p in kids.procs.items():
                        a, b = c0.get(name), cpu_s(p.pid)
                        if a is not None and b is not None:
                            cpu_ms_per_tick[name] = 1e3 * (b - a) / (k - k0)
            now = time.monotonic()
            if opts.progress and now - last_print >= 1.0:
                last_print = now
                if not started:
                    say(f"starting: {joined}/{n} agents joined, relay "
                        f"{'up' if rec.alive.has('netem') else 'not yet'} "
                        f"({now - t_launch:.0f} s)")
                else:
                    rate = k / (now - t_run) if t_run and now > t_run else 0.0
                    say(f"tick {k}/{ticks} ({100 * k / max(1, ticks):.0f} %), "
                        f"{rate:.0f} ticks/s, agents {rec.alive.count('agent')}/{n}, relay "
                        f"{'up' if rec.alive.has('netem') else 'DOWN'}")
        if rec.final is not None and rec.stop_info is not None and not stop.is_set():
            # The world has finished: let the others leave on their own, then record.
            kids.wait([x for x in kids.procs if x != "router"], 2.0)
            with rec.cond:
                summary = rec.summary()
            summary["startup_s"] = (t_run - t_launch) if t_run else None
            summary["rss_mb"] = rss_sampled
            summary["cpu_ms_per_tick"] = cpu_ms_per_tick
            summary["crashed"] = [{"robot": i, "t_s": t} for i, t in opts.crash]
            summary["relay_down"] = [list(x) for x in opts.relay_down]
            summary["children_exit"] = kids.exit_codes()
            summary["completed"] = True
            rec.writer.summary(summary)
            result = summary
        else:
            why = ("interrupted" if stop.is_set() else
                   "the world's end of run never arrived" if silent_world else
                   "a vital child died")
            say(f"run not completed ({why}) at tick {rec.next_k}/{ticks}; record "
                f"{out} holds the prefix")
            result = {"completed": False, "reason": why, "ticks_recorded": rec.next_k}
    finally:
        t_stop = time.monotonic()
        if rec is not None:
            rec.writer.close()
        kids.stop([x for x in kids.procs if x != "router"])
        t1 = time.monotonic()
        if rec is not None:
            rec.close()
        t2 = time.monotonic()
        kids.stop(["router"])
        if opts.verbose or not result.get("completed"):
            killed = [n for n, c in kids.exit_codes().items() if c == -signal.SIGKILL]
            say(f"stopped {len(kids.procs)} children in {time.monotonic() - t_stop:.2f} s "
                f"(nodes {t1 - t_stop:.2f} s, session {t2 - t1:.2f} s)"
                + (f"; SIGKILLed {killed}" if killed else ""))
    if result.get("completed") and opts.plots:
        from fdi.plot import plot_run

        plot_run(out)
    return result

