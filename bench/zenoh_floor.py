"""Floor of the emulator's lock-step tick rate: the real Zenoh topology, no computation.

Run from the repository root::

    python bench/zenoh_floor.py [--sizes 10,30] [--seconds 5] [--warmup 100]
                                [--decode | --no-decode] [--[no-]express] [--wake ready|every]
                                [--agent-out split,one] [--rounds R]
                                [--out bench/results/zenoh_floor.json]

For every n it starts, exactly as ``fdi run`` lays out a run but with every node's work
removed, a real Zenoh router (``fdi.router.main``, listening on a free port of
127.0.0.1) and, each in its own OS process started with the multiprocessing ``spawn``
context, one world, one relay, one recorder and n agents, all Zenoh clients of that
router (mode client, multicast scouting off, as ``fdi.zenoh_util`` configures the real
nodes), all on the real key expressions of ``fdi.wire`` under a run id of their own.
Per lock-step tick k:

- the world publishes ``truth`` and ``sense/<i>`` for every agent i;
- agent i, once it has ``sense(k)`` and (for k > 0) ``rx/<i>(k-1)``, publishes
  ``tx/<i>``, ``diag/<i>`` and ``cmd/<i>`` (the real agent's order);
- the relay, once it has ``truth(k)`` and every agent's ``tx(k)``, publishes ``rx/<i>`` for
  every agent (and ``netem/stats`` every 10 ticks, as the real relay does);
- the recorder subscribes to ``truth``, ``diag/*`` and ``netem/stats``;
- the world steps to k + 1 once it has every agent's ``cmd(k)``.

Payloads are the real bytes ``fdi.wire`` encodes for one tick of a ``fdi sim`` run of the
same n (bench/emulator.py's configuration: the paper's start density, 10 % Bernoulli
loss, after ``--sim-steps`` steps), so every message has its real size and structure;
the ticks inside them are stale, the nodes count messages instead (each publisher sends
one message per tick and Zenoh keeps a publisher's order). The message sizes are printed.
With ``--decode`` (the default) every receiver ``msgpack.unpackb``-s each payload in its
callback, the unavoidable part of the real nodes' ``fdi.wire.decode`` (which also
validates); ``--no-decode`` leaves the payload untouched. Callbacks are ``in_order``
(run on the session's network thread) and hand over to the node's main thread through a
condition variable, which publishes, like ``fdi.node_base.Node``; publishers are declared
once with congestion control BLOCK, not express (``--express``: each put written on its
own). ``--wake ready`` (the default) notifies the main thread only when its wait is over, as
the real nodes' ``Node.wait_until`` does (the fewest thread hand-overs this design
allows); ``--wake every`` on every message, as they did before.

``--agent-out`` is how an agent's tick goes out: ``split`` (the default, the real
agents' wire) puts ``tx``, ``diag`` and ``cmd``; ``one`` puts a single message holding
all three (their maps in one msgpack map, on the ``tx/<i>`` key) that the world, the
relay and the recorder all subscribe to, the "one message per agent per tick" design:
n puts a tick instead of 3n, the same 3n deliveries, larger ones. ``--agent-out
split,one --rounds R`` runs the patterns in alternating rounds for each n, side by side.

Measured, after ``--warmup`` ticks, over ``--seconds`` of lock-step ticks: ticks per
second (and the median / 99th percentile tick time), and CPU ms per tick of every
process from /proc/<pid>/stat (utime + stime, all threads; sampled by the world at the
two ends of the window), by role: world, relay, recorder, agents (summed and mean),
router. The "CPU-bound ceiling" is the tick rate at which that CPU would fill every core
(1000 ms x cores / total CPU ms per tick); a measured rate well below it is bound by
latency (hand-overs, wake-ups, the router hop), not by CPU. The recorder here is a
process of its own (the real one runs inside ``fdi run``'s launcher process).

The figures are wall-clock rates on a shared machine: the "other" column is the CPU the
rest of the machine used per tick over the same window (/proc/stat busy time minus our
processes'; kernel work not charged to a process lands there too) and "steal" the time
the hypervisor gave our virtual CPUs away. A case with other or steal above ~1 ms per
tick was disturbed; run it again on a quiet machine.

It prints a table and writes every number with machine information to
bench/results/zenoh_floor.json. It is a benchmark, not a test: it exits 0 whatever the
numbers are. Every wait is bounded; on an error or Ctrl-C every child is terminated,
then killed, and reaped. A run of the defaults takes about a minute on two cores
(starting 30 spawned processes is most of it).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.metadata
import json
import os
import queue
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType, ModuleType
from typing import Any

import msgpack
import zenoh

from fdi.zenoh_util import ShutdownFlag, ZenohOptions, in_order, open_session

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "zenoh_floor.json"
STATS_EVERY = 10  # ticks between netem/stats messages (fdi.netem.node.STATS_EVERY)
POLL_S = 0.2  # a waiting node checks for stop this often
STALL_S = 10.0  # longest lock-step wait for one tick's messages before giving up
JOIN_S = 120.0  # longest wait for every process to be up and subscribed
# The roles' names as bench/emulator.py's cpu_by_role groups them ("agent-<i>" summed).
WORLD, RELAY, RECORDER, ROUTER = "world", "netem", "recorder", "router"
AGENT_OUTS = ("split", "one")  # an agent's tick as tx + diag + cmd, or as one message


# --------------------------------------------------------------------------- children
# Everything a child runs is below; it imports only zenoh, msgpack and fdi.zenoh_util
# (this module's top level), so a spawned child starts fast and carries no numpy.


def _decoder(decode: bool) -> Callable[[zenoh.Sample], None]:
    if not decode:
        return lambda _s: None

    def dec(sample: zenoh.Sample) -> None:
        # The msgpack part of fdi.wire.decode, with its limits.
        msgpack.unpackb(sample.payload.to_bytes(), raw=False, strict_map_key=True,
                        use_list=True)

    return dec


class _Counts:
    """Messages received by kind, shared by the callbacks and the main thread."""

    def __init__(self, kinds: tuple[str, ...]) -> None:
        self.cond = threading.Condition()
        self.c = dict.fromkeys(kinds, 0)
        self.ready: Callable[[], bool] = lambda: True  # "--wake ready": notify only then

    def subscribe(self, session: zenoh.Session, key: str, kind: str, decode: bool,
                  wake_every: bool, entities: list[Any]) -> None:
        dec = _decoder(decode)
        cond, c = self.cond, self.c

        def cb(sample: zenoh.Sample) -> None:
            try:
                str(sample.key_expr)  # the real nodes read the key of every sample
                dec(sample)
                with cond:
                    c[kind] += 1
                    if wake_every or self.ready():
                        cond.notify_all()
            except Exception as exc:  # never into Zenoh's thread
                print(f"[floor] callback error: {exc!r}", file=sys.stderr, flush=True)

        entities.append(session.declare_subscriber(key, in_order(cb)))

    def wait(self, pred: Callable[[], bool], stop: Callable[[], bool],
             timeout: float | None) -> bool:
        """Wait until ``pred()`` (under the condition); False on stop or timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        self.ready = pred
        with self.cond:
            while not pred():
                if not self.cond.wait(POLL_S) and (
                        stop() or (end is not None and time.monotonic() > end)):
                    return False
        return True


def _publisher(session: zenoh.Session, key: str, entities: list[Any],
               express: bool = False) -> zenoh.Publisher:
    # As fdi.node_base.Node.publisher does for lock-step traffic (not express).
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                    express=express)
    entities.append(pub)
    return pub


def _machine_cpu_s() -> tuple[float, float] | None:
    """``(busy, steal)`` CPU seconds of all cores from /proc/stat: busy is user + nice +
    system + irq + softirq (with our processes' share it tells how much else ran
    meanwhile), steal the time a hypervisor gave our virtual CPUs to someone else."""
    try:
        with open("/proc/stat") as f:
            cols = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    hz = os.sysconf("SC_CLK_TCK")
    return (cols[0] + cols[1] + cols[2] + cols[5] + cols[6]) / hz, cols[7] / hz


def _world(s: zenoh.Session, cfg: dict[str, Any], stop: Callable[[], bool],
           ents: list[Any]) -> dict[str, Any]:
    from fdi.launcher import cpu_s

    n, keys, pay = cfg["n"], cfg["keys"], cfg["payloads"]
    cnt = _Counts(("cmd",))
    cmd_key = keys["tx_all"] if cfg["agent_out"] == "one" else keys["cmd_all"]
    cnt.subscribe(s, cmd_key, "cmd", cfg["decode"], cfg["wake_every"], ents)
    pub_truth = _publisher(s, keys["truth"], ents, cfg["express"])
    pub_sense = [_publisher(s, k, ents, cfg["express"]) for k in keys["sense"]]
    # Wait for every other node's liveliness token: each is declared after that node's
    # subscriptions, so the router routes to all of them once we see it.
    want = n + 2
    t0 = time.monotonic()
    while True:
        got = {str(r.ok.key_expr) for r in s.liveliness().get(keys["alive_all"], timeout=1.0)
               if r.ok is not None}
        if len(got) >= want:
            break
        if stop():
            raise RuntimeError("stopped before every node joined")
        if time.monotonic() - t0 > JOIN_S:
            raise RuntimeError(f"only {len(got)}/{want} nodes joined in {JOIN_S:g} s")
        time.sleep(POLL_S)
    joined_s = time.monotonic() - t0
    pids: dict[str, int] = dict(cfg["pids"])
    pids[WORLD] = os.getpid()
    warmup, seconds = cfg["warmup"], cfg["seconds"]
    truth, sense = pay["truth"], pay["sense"]
    cpu0: dict[str, float | None] = {}
    busy0: tuple[float, float] | None = None
    t_start = 0.0
    tick_s: list[float] = []
    k = 0
    t_prev = time.perf_counter()
    while True:
        if k == warmup:
            cpu0 = {name: cpu_s(pid) for name, pid in pids.items()}
            busy0 = _machine_cpu_s()
            t_start = time.perf_counter()
            t_prev = t_start
        elif k > warmup and time.perf_counter() - t_start >= seconds:
            break
        pub_truth.put(truth)
        for i in range(n):
            pub_sense[i].put(sense[i])
        need = n * (k + 1)
        if not cnt.wait(lambda need=need: cnt.c["cmd"] >= need, stop, STALL_S):
            if stop():
                raise RuntimeError(f"stopped at tick {k}")
            raise RuntimeError(f"tick {k}: only {cnt.c['cmd'] - n * k}/{n} cmds within "
                               f"{STALL_S:g} s")
        k += 1
        if k > warmup:
            now = time.perf_counter()
            tick_s.append(now - t_prev)
            t_prev = now
    wall = time.perf_counter() - t_start
    cpu1 = {name: cpu_s(pid) for name, pid in pids.items()}
    busy1 = _machine_cpu_s()
    ticks = k - warmup
    cpu_ms = {name: 1e3 * (b - a) / ticks for name, a in cpu0.items()
              if a is not None and (b := cpu1.get(name)) is not None}
    q = statistics.quantiles(tick_s, n=100) if len(tick_s) >= 2 else [float("nan")] * 99
    return {"ticks": ticks, "wall_s": wall, "ticks_per_s": ticks / wall,
            "tick_ms_median": 1e3 * statistics.median(tick_s), "tick_ms_p99": 1e3 * q[98],
            "tick_ms_max": 1e3 * max(tick_s), "warmup_ticks": warmup, "join_s": joined_s,
            "cpu_ms_per_tick": cpu_ms,
            "machine_busy_ms_per_tick": (None if busy0 is None or busy1 is None
                                         else 1e3 * (busy1[0] - busy0[0]) / ticks),
            "steal_ms_per_tick": (None if busy0 is None or busy1 is None
                                  else 1e3 * (busy1[1] - busy0[1]) / ticks)}


def _agent(s: zenoh.Session, cfg: dict[str, Any], stop: Callable[[], bool],
           ents: list[Any]) -> None:
    i, keys, pay = cfg["idx"], cfg["keys"], cfg["payloads"]
    cnt = _Counts(("sense", "rx"))
    for kind in ("sense", "rx"):
        cnt.subscribe(s, keys[kind][i], kind, cfg["decode"], cfg["wake_every"], ents)
    pub_tx = _publisher(s, keys["tx"][i], ents, cfg["express"])
    one = cfg["agent_out"] == "one"
    if not one:
        pub_diag = _publisher(s, keys["diag"][i], ents, cfg["express"])
        pub_cmd = _publisher(s, keys["cmd"][i], ents, cfg["express"])
    ents.append(s.liveliness().declare_token(keys["alive_agent"][i]))
    tx, diag, cmd, out = pay["tx"][i], pay["diag"][i], pay["cmd"][i], pay["out"][i]
    c = cnt.c
    k = 0
    while cnt.wait(lambda k=k: c["sense"] > k and c["rx"] >= k, stop, None):
        if one:
            pub_tx.put(out)
        else:
            pub_tx.put(tx)
            pub_diag.put(diag)
            pub_cmd.put(cmd)
        k += 1


def _relay(s: zenoh.Session, cfg: dict[str, Any], stop: Callable[[], bool],
           ents: list[Any]) -> None:
    n, keys, pay = cfg["n"], cfg["keys"], cfg["payloads"]
    cnt = _Counts(("truth", "tx"))
    cnt.subscribe(s, keys["tx_all"], "tx", cfg["decode"], cfg["wake_every"], ents)
    cnt.subscribe(s, keys["truth"], "truth", cfg["decode"], cfg["wake_every"], ents)
    pub_rx = [_publisher(s, k, ents, cfg["express"]) for k in keys["rx"]]
    pub_stats = _publisher(s, keys["stats"], ents, cfg["express"])
    ents.append(s.liveliness().declare_token(keys["alive_relay"]))
    rx, stats = pay["rx"], pay["stats"]
    c = cnt.c
    k = 0
    while cnt.wait(lambda k=k: c["truth"] > k and c["tx"] >= n * (k + 1), stop, None):
        for j in range(n):
            pub_rx[j].put(rx[j])
        if (k + 1) % STATS_EVERY == 0:
            pub_stats.put(stats)
        k += 1


def _recorder(s: zenoh.Session, cfg: dict[str, Any], stop: Callable[[], bool],
              ents: list[Any]) -> None:
    keys = cfg["keys"]
    cnt = _Counts(("truth", "diag", "stats"))
    diag_key = keys["tx_all"] if cfg["agent_out"] == "one" else keys["diag_all"]
    for key, kind in ((keys["truth"], "truth"), (diag_key, "diag"),
                      (keys["stats"], "stats")):
        cnt.subscribe(s, key, kind, cfg["decode"], cfg["wake_every"], ents)
    ents.append(s.liveliness().declare_token(keys["alive_recorder"]))
    # Like the launcher's loop: wake on every message (or every 50 ms), look, sleep again;
    # with "--wake ready" it has nothing to wait for and only wakes every 50 ms.
    cnt.ready = lambda: False
    with cnt.cond:
        while not stop():
            cnt.cond.wait(0.05)


ROLE_MAIN: dict[str, Callable[..., Any]] = {"world": _world, "agent": _agent,
                                            "relay": _relay, "recorder": _recorder}


def _child(role: str, cfg: dict[str, Any], stop_ev: Any, results: Any) -> None:
    """A spawned child: one node (or the router) until the stop event, a signal or the
    parent's exit. The world puts its measurement (or error) on ``results``."""
    code = 0
    parent = os.getppid()
    try:
        if role == "router":
            from fdi import router
            from fdi.node_base import NodeOptions

            router.main(NodeOptions(run_id=cfg["run_id"], zenoh=ZenohOptions(
                listen=[cfg["endpoint"]], multicast=False), quiet=True, parent_pid=parent))
        else:
            with ShutdownFlag() as flag:
                def stop() -> bool:
                    return flag.is_set() or stop_ev.is_set() or os.getppid() != parent

                session = open_session(ZenohOptions(connect=[cfg["endpoint"]], mode="client",
                                                    multicast=False))
                ents: list[Any] = []
                try:
                    out = ROLE_MAIN[role](session, cfg, stop, ents)
                    if role == "world":
                        results.put({"ok": out})
                finally:
                    for e in reversed(ents):
                        with contextlib.suppress(Exception):
                            e.undeclare()
                    session.close()
    except KeyboardInterrupt:
        code = 130
    except BaseException as exc:
        code = 1
        print(f"[floor {role}] error: {type(exc).__name__}: {exc}", file=sys.stderr,
              flush=True)
        if role == "world":
            with contextlib.suppress(Exception):
                results.put({"error": f"{type(exc).__name__}: {exc}"})
    if role == "world":  # the result must be in the pipe before os._exit
        with contextlib.suppress(Exception):
            results.close()
            results.join_thread()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # as fdi.launcher's children: skip a slow interpreter teardown


# --------------------------------------------------------------------------- parent


def _bench_module(name: str) -> ModuleType:
    """A sibling benchmark script (bench/ is not a package), to reuse its helpers."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    return importlib.import_module(name)


def say(msg: str) -> None:
    print(f"[zenoh_floor] {msg}", file=sys.stderr, flush=True)


def real_payloads(n: int, sim_steps: int) -> dict[str, Any]:
    """The payloads of one tick of ``fdi sim`` (bench/emulator.py's configuration of n
    robots) after ``sim_steps`` steps, encoded by fdi.wire as the real nodes do."""
    import numpy as np

    from fdi import wire
    from fdi.sim import Simulator

    emu = _bench_module("emulator")
    cfg = emu.config(n, max(1.0, (sim_steps + 2) * 0.01 + 1.0))
    sim = Simulator(cfg)
    for _ in range(sim_steps):
        sim.step()
    w = sim.world
    k = sim_steps
    obs = w.observe()
    u_prev = w.u_applied.copy()
    lp, lv = w.leader_state()
    truth = wire.encode_truth(k, w.t, w.p, w.v, u_prev, lp, lv, u_prev)
    sense = wire.observation_to_senses(obs, k - 1)
    p, t = w.p.copy(), w.t
    out = sim.agents.act(obs, sim.inbox)
    tx = [wire.packets_to_tx(out.packets, e) for e in range(out.packets.src.size)]
    src_of = [int(s) for s in out.packets.src]
    d = sim.relay.deliver(out.packets, p, t)
    rx = [wire.encode_rx_raw(j, k, [tx[e] for e in d.inbox.pkt[d.inbox.dst == j]])
          for j in range(n)]
    lk = out.links
    cmd, diag = [], []
    for row, i in enumerate(int(r) for r in out.robots):
        cmd.append(wire.encode_cmd(i, k, out.u[row]))
        sel = lk.owner == i
        flagged = sorted(int(b) for a, b in out.alarms if int(a) == i)
        diag.append(wire.encode_diag(i, k, flagged, lk.nbr[sel], lk.mode[sel], lk.plr[sel],
                                     lk.j_packet[sel], lk.j_sensor[sel],
                                     dict(out.rejected)))
    tx = [tx[src_of.index(i)] for i in range(n)]  # by robot id
    out_one = [msgpack.packb({"v": 1, "type": "out", **{
        kind: msgpack.unpackb(b) for kind, b in (("tx", tx[i]), ("cmd", cmd[i]),
                                                 ("diag", diag[i]))}}) for i in range(n)]
    src, dst, dl, dr = sim.relay.counts()
    stats = wire.encode_netem_stats(k, src, dst, dl, dr, {})
    sizes = {kind: [len(b) for b in v] for kind, v in
             (("sense", sense), ("tx", tx), ("rx", rx), ("cmd", cmd), ("diag", diag))}
    sizes["truth"] = [len(truth)]
    sizes["stats"] = [len(stats)]
    rx_pkts = [int(np.sum(d.inbox.dst == j)) for j in range(n)]
    return {"truth": truth, "sense": sense, "tx": tx, "rx": rx, "cmd": cmd, "diag": diag,
            "out": out_one,
            "stats": stats, "sizes": sizes, "rx_packets_mean": float(np.mean(rx_pkts)),
            "sim_steps": sim_steps}


def size_summary(p: dict[str, Any], n: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind, v in p["sizes"].items():
        out[kind] = {"count_per_tick": (len(v) if kind != "stats" else 1 / STATS_EVERY),
                     "bytes_min": min(v), "bytes_mean": sum(v) / len(v), "bytes_max": max(v)}
    out["rx_packets_per_batch_mean"] = p["rx_packets_mean"]
    # bytes published per tick (each once to the router) and delivered (router -> clients):
    # truth to relay + recorder, diag and stats to the recorder, the rest to one node.
    pub = sum(sum(v) for k, v in p["sizes"].items() if k != "stats") + \
        p["sizes"]["stats"][0] / STATS_EVERY
    out["bytes_published_per_tick"] = pub
    out["bytes_delivered_per_tick"] = pub + p["sizes"]["truth"][0]
    out["messages_published_per_tick"] = 1 + 5 * n + 1 / STATS_EVERY
    out["messages_delivered_per_tick"] = 2 + 5 * n + 1 / STATS_EVERY
    return out


def print_sizes(n: int, s: dict[str, Any]) -> None:
    parts = []
    for kind in ("truth", "sense", "tx", "rx", "cmd", "diag", "stats"):
        d = s[kind]
        rng = (f"{d['bytes_mean']:.0f}" if d["bytes_min"] == d["bytes_max"] else
               f"{d['bytes_mean']:.0f} ({d['bytes_min']}-{d['bytes_max']})")
        parts.append(f"{kind} {rng}")
    say(f"n={n} message sizes, bytes (mean (min-max)): " + ", ".join(parts)
        + f"; rx batch {s['rx_packets_per_batch_mean']:.1f} packets; "
        f"{s['bytes_published_per_tick'] / 1024:.1f} KiB and "
        f"{s['messages_published_per_tick']:.1f} messages published per tick")


def run_case(n: int, args: argparse.Namespace, payloads: dict[str, Any]) -> dict[str, Any]:
    """One n: router + world + relay + recorder + n agents; the world's measurement."""
    from fdi import wire
    from fdi.launcher import Children, rss_mb, wait_tcp
    from fdi.zenoh_util import free_tcp_endpoint

    run = f"floor{os.getpid()}n{n}"
    endpoint = free_tcp_endpoint()
    while endpoint.endswith(":7447"):
        endpoint = free_tcp_endpoint()
    keys = {
        "truth": wire.key_truth(run), "cmd_all": wire.key_cmd_all(run),
        "tx_all": wire.key_tx_all(run), "diag_all": wire.key_diag_all(run),
        "stats": wire.key_netem_stats(run), "alive_all": wire.key_alive_all(run),
        "alive_relay": wire.key_alive(run, "netem"),
        "alive_recorder": wire.key_alive(run, "recorder"),
        "alive_agent": [wire.key_alive(run, "agent", i) for i in range(n)],
        **{kind: [getattr(wire, f"key_{kind}")(run, i) for i in range(n)]
           for kind in ("sense", "tx", "rx", "cmd", "diag")},
    }
    base = {"n": n, "run_id": run, "endpoint": endpoint, "keys": keys,
            "payloads": {k: payloads[k] for k in
                         ("truth", "sense", "tx", "rx", "cmd", "diag", "out", "stats")},
            "agent_out": args.agent_out,
            "decode": args.decode, "wake_every": args.wake == "every",
            "express": args.express}
    kids = Children("spawn")
    stop_ev = kids.ctx.Event()
    results = kids.ctx.Queue()

    def start(name: str, role: str, **extra: Any) -> None:
        p = kids.ctx.Process(target=_child, args=(role, {**base, **extra}, stop_ev, results),
                             name=name, daemon=False)
        p.start()
        kids.procs[name] = p

    t0 = time.monotonic()
    try:
        start(ROUTER, "router")
        if not wait_tcp(endpoint, 15.0, kids.procs[ROUTER].is_alive):
            raise RuntimeError(f"the router did not come up on {endpoint}")
        start(RECORDER, "recorder")
        start(RELAY, "relay")
        for i in range(n):
            start(f"agent-{i}", "agent", idx=i)
        pids = {name: p.pid for name, p in kids.procs.items()}
        start(WORLD, "world", pids=pids, warmup=args.warmup, seconds=args.seconds)
        say(f"n={n}: started {len(kids.procs)} processes (router on {endpoint}, run {run}); "
            f"waiting for {args.warmup} warm-up + {args.seconds:g} s of ticks")
        deadline = time.monotonic() + JOIN_S + STALL_S * 2 + args.seconds + 60.0
        got: dict[str, Any] | None = None
        while got is None:
            with contextlib.suppress(queue.Empty):
                got = results.get(timeout=0.5)
            dead = [name for name, p in kids.procs.items() if not p.is_alive()]
            if got is None and dead:
                with contextlib.suppress(queue.Empty):
                    got = results.get(timeout=1.0)  # the world's last word, if any
                if got is None:
                    raise RuntimeError(f"child(ren) {dead} exited early")
            if got is None and time.monotonic() > deadline:
                raise RuntimeError("no result from the world in time")
        if "error" in got:
            raise RuntimeError(f"world: {got['error']}")
        res = dict(got["ok"])
        rss = {name: rss_mb(p.pid) for name, p in kids.procs.items() if p.is_alive()}
        agents_rss = [v for name, v in rss.items() if name.startswith("agent-") and v is not None]
        res["rss_mb"] = {"router": rss.get(ROUTER),
                         "agent_mean": statistics.mean(agents_rss) if agents_rss else None}
        res["startup_s"] = time.monotonic() - t0 - res["wall_s"]
        return res
    finally:
        stop_ev.set()
        kids.wait([x for x in kids.procs if x != ROUTER], 3.0)
        kids.stop([x for x in kids.procs if x != ROUTER])
        kids.stop([ROUTER])
        left = [name for name, p in kids.procs.items() if p.is_alive()]
        if left:
            say(f"n={n}: still alive after stop: {left}")
        with contextlib.suppress(Exception):
            results.close()
            results.join_thread()


def measure(n: int, agent_out: str, rnd: int, args: argparse.Namespace,
            pay: dict[str, Any], sizes: dict[str, Any], cores: int) -> dict[str, Any]:
    """One case: n agents whose ticks go out as ``agent_out``, round ``rnd``."""
    load = _bench_module("sim_scaling").load_average()
    case: dict[str, Any] = {"n": n, "agent_out": agent_out, "round": rnd,
                            "message_sizes": sizes, "load_average_before": load}
    tag = f"n={n} {agent_out}" + (f" round {rnd + 1}" if args.rounds > 1 else "")
    try:
        res = run_case(n, argparse.Namespace(**{**vars(args), "agent_out": agent_out}), pay)
    except RuntimeError as exc:
        say(f"{tag}: failed: {exc}")
        case["error"] = str(exc)
        return case
    case.update(res)
    case["cpu_by_role"] = by_role = roles(res["cpu_ms_per_tick"])
    total = by_role.get("total")
    busy = res.get("machine_busy_ms_per_tick")
    case["other_cpu_ms_per_tick"] = busy - total if busy is not None and total else None
    case["cpu_bound_ceiling"] = 1000.0 * cores / total if total else None
    say(f"{tag}: {res['ticks_per_s']:.1f} ticks/s over {res['ticks']} ticks "
        f"(startup {res['startup_s']:.1f} s); CPU ms/tick "
        + ", ".join(f"{k} {v:.2f}" for k, v in by_role.items())
        + f"; other processes {fmt(case['other_cpu_ms_per_tick'])}, steal "
        + fmt(res.get("steal_ms_per_tick")))
    return case


def roles(cpu_ms: dict[str, float]) -> dict[str, float]:
    """CPU ms per tick by role (bench/emulator.py's grouping, recorder named)."""
    out: dict[str, float] = _bench_module("emulator").cpu_by_role(cpu_ms)
    return out


def fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def print_table(cases: list[dict[str, Any]], cores: int) -> None:
    cols = ["n", "agent out", "ticks/s", "tick ms p50", "p99", "world", "relay", "recorder",
            "agents", "agent mean", "router", "total", "ceiling t/s", "other", "steal"]
    widths = [4, 9, 8, 11, 6, 6, 6, 8, 7, 10, 6, 6, 11, 6, 6]
    print("lock-step ticks/s, and CPU ms per tick by role (utime + stime over the window):")
    print(" ".join(f"{c:>{w}}" for c, w in zip(cols, widths, strict=True)))
    for c in cases:
        if "error" in c:
            print(f"{c['n']:>4} {c['agent_out']:>9} error: {c['error']}")
            continue
        r = c["cpu_by_role"]
        row = [str(c["n"]), c["agent_out"], fmt(c["ticks_per_s"], ".1f"), fmt(c["tick_ms_median"]),
               fmt(c["tick_ms_p99"]), fmt(r.get(WORLD)), fmt(r.get(RELAY)),
               fmt(r.get(RECORDER)), fmt(r.get("agents")), fmt(r.get("per_agent")),
               fmt(r.get(ROUTER)), fmt(r.get("total")), fmt(c["cpu_bound_ceiling"], ".0f"),
               fmt(c.get("other_cpu_ms_per_tick")), fmt(c.get("steal_ms_per_tick"))]
        print(" ".join(f"{x:>{w}}" for x, w in zip(row, widths, strict=True)))
    print(f"ceiling = {1000 * cores} ms / total CPU ms per tick ({cores} cores): the rate at "
          "which this CPU would fill every core; other = CPU ms per tick the rest of the "
          "machine used meanwhile (/proc/stat busy minus ours; > ~1 means contention), "
          "steal = CPU ms per tick the hypervisor took from this VM")


def _agent_outs(text: str) -> list[str]:
    outs = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in outs if x not in AGENT_OUTS]
    if bad or not outs:
        raise argparse.ArgumentTypeError(
            f"--agent-out takes {' and '.join(AGENT_OUTS)}, comma-separated; got {text!r}")
    return outs


def _interrupt(signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=_bench_module("sim_scaling").parse_sizes, default=[10, 30],
                    help="comma-separated agent counts (default 10,30)")
    ap.add_argument("--seconds", type=float, default=5.0,
                    help="measured wall time per n (default 5)")
    ap.add_argument("--warmup", type=int, default=100, help="warm-up ticks (default 100)")
    ap.add_argument("--decode", action=argparse.BooleanOptionalAction, default=True,
                    help="receivers msgpack-unpack every payload (default on)")
    ap.add_argument("--express", action=argparse.BooleanOptionalAction, default=False,
                    help="declare publishers express (each put written on its own; "
                    "default off, as the real nodes)")
    ap.add_argument("--wake", choices=("ready", "every"), default="ready",
                    help="notify a node's main thread only when its wait is over (default, "
                    "as the real nodes) or on every message")
    ap.add_argument("--agent-out", type=_agent_outs, default=["split"],
                    help="comma-separated: an agent's tick as tx + diag + cmd ('split', the "
                    "default, as the real agents) or as one message that the world, the "
                    "relay and the recorder all read ('one'); several are run in "
                    "alternating rounds, side by side")
    ap.add_argument("--rounds", type=int, default=1,
                    help="rounds of the --agent-out patterns per n (default 1)")
    ap.add_argument("--sim-steps", type=int, default=300,
                    help="fdi sim steps before the tick whose messages are used (default 300)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help="JSON output (default bench/results/zenoh_floor.json)")
    args = ap.parse_args(argv)
    args.seconds = max(0.1, args.seconds)
    args.warmup = max(1, args.warmup)
    args.rounds = max(1, args.rounds)

    # SIGTERM (and SIGINT, even where a shell started us with it ignored) as Ctrl-C: the
    # children are stopped and what was measured is reported.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt)
    sim_scaling = _bench_module("sim_scaling")
    info = sim_scaling.machine_info()
    info["zenoh"] = importlib.metadata.version("eclipse-zenoh")
    info["msgpack"] = importlib.metadata.version("msgpack")
    info["nproc"] = len(os.sched_getaffinity(0))
    info["load_average_before"] = sim_scaling.load_average()
    cores = info["nproc"]
    say(f"sizes {args.sizes}, {args.warmup} warm-up ticks + {args.seconds:g} s each, decode "
        f"{'on' if args.decode else 'off'}, wake {args.wake}; {cores} CPUs, zenoh "
        f"{info['zenoh']}, load average {info['load_average_before']}")
    cases: list[dict[str, Any]] = []
    interrupted = False
    try:
        for n in args.sizes:
            say(f"n={n}: encoding one tick of fdi sim ({args.sim_steps} steps) ...")
            pay = real_payloads(n, args.sim_steps)
            sizes = size_summary(pay, n)
            print_sizes(n, sizes)
            for rnd in range(args.rounds):
                for out in args.agent_out:
                    cases.append(measure(n, out, rnd, args, pay, sizes, cores))
    except KeyboardInterrupt:
        interrupted = True
        say("interrupted: reporting what was measured")
    print()
    print_table(cases, cores)
    info["load_average_after"] = sim_scaling.load_average()
    report = {
        "benchmark": "zenoh_floor",
        "machine": info,
        "settings": {"sizes": args.sizes, "seconds": args.seconds, "warmup_ticks": args.warmup,
                     "decode": args.decode, "wake": args.wake, "sim_steps": args.sim_steps,
                     "agent_out": args.agent_out, "rounds": args.rounds,
                     "start_method": "spawn", "stats_every": STATS_EVERY,
                     "transport": "tcp/127.0.0.1, every node a client of one router",
                     "congestion_control": "BLOCK", "express": args.express},
        "target": {"lockstep_ticks_per_s_n10": 200},
        "interrupted": interrupted,
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
