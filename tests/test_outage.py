"""Router outages (docs/design.md §3.8).

How a node reads tokens (no processes): a vanished token followed by our own is an
outage, not a departure; alone, it is a departure after DEPART_GRACE_S; after an outage
whoever does not come back within the stall timeout has left; stale copies count
``resent``. On processes started by hand on loopback:

- the router SIGKILLed mid-run in lock-step and restarted on the same port within 3 s:
  the run completes and its record equals the undisturbed run's (``fdi sim``'s);
- the router killed for good: the world stops within its stall timeout (plus a small
  bound), says why and exits non-zero, and so does every other node; so does the world
  whose every agent is SIGKILLed (the router fine);
- a node that really leaves (an agent SIGKILLed while the router is fine) is still seen
  leaving at once.

Every process is started with a bounded wait and stopped in a finally block.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from test_hosts import RUN_TIMEOUT, WORLD, HandRun, N, _same_run_dir, sim_dir  # noqa: F401

from fdi import node_base, wire
from fdi.node_base import DEPART_GRACE_S, Node, NodeOptions, UnreachableError
from fdi.record import load
from fdi.zenoh_util import ZenohOptions, free_tcp_endpoint, open_session, tcp_accepts

slow = pytest.mark.slow  # process trees started by hand

KILL_AT = 60  # the tick at which the router is killed
RESTART_AFTER_S = 0.5  # s between the kill and the restart (the router takes ~1 s to start)
STALL_S = 4.0  # the stall timeout of the run killed for good
EXIT_BOUND_S = 6.0  # s beyond the stall timeout within which every node must have left
RT_DURATION_S = 5.0  # s of the real-time run
RT_SHORT_S = 1.2  # s of the real-time run that ends while the router is away


# ------------------------------------------------------------------ tokens, no processes


class Probe(Node):
    """A node without a session: tokens are fed to it by hand."""

    role = "agent"

    def __init__(self, stall: float = 10.0) -> None:
        super().__init__(NodeOptions(run_id="probe", stall_timeout=stall, quiet=True),
                         ident=1)
        self.events: list[tuple[str, int, bool]] = []
        self._own_declared = True
        self.token("agent", 1, True)  # our own token, seen

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        self.events.append((role, i, alive))

    def token(self, role: str, i: int, put: bool) -> None:
        with self.cond:
            self._on_token(role, i, put)

    def settle(self, after: float) -> None:
        """The keeper's step as if ``after`` s had passed."""
        with self.cond:
            self._gone = {k: t - after for k, t in self._gone.items()}
            self._unconfirmed = {k: t - after for k, t in self._unconfirmed.items()}
        self._keeper_step()


def test_a_token_gone_alone_is_a_departure_after_the_grace() -> None:
    node = Probe()
    for i in (0, 2):
        node.token("agent", i, True)
    node.token("world", 0, True)
    node.token("agent", 2, False)
    node.settle(0.0)
    assert node.alive.has("agent", 2), "departed before the grace"
    node.settle(DEPART_GRACE_S)
    assert not node.alive.has("agent", 2) and node.alive.has("agent", 0)
    assert node.events[-1] == ("agent", 2, False) and not node.cut_off


@pytest.mark.parametrize("own_first", [False, True])
def test_every_token_gone_with_our_own_is_an_outage(own_first: bool) -> None:
    node = Probe(stall=5.0)
    for i in (0, 2):
        node.token("agent", i, True)
    node.token("world", 0, True)
    n_events = len(node.events)
    gone = [("agent", 0), ("world", 0), ("agent", 2)]
    order = [("agent", 1), *gone] if own_first else [*gone, ("agent", 1)]
    for role, i in order:
        node.token(role, i, False)
    node.settle(10 * DEPART_GRACE_S)
    assert node.cut_off and len(node.events) == n_events, node.events
    assert node.alive.has("world") and node.alive.has("agent", 0)
    # back: the world returns, agent 2 never does
    node.token("world", 0, True)
    node.token("agent", 1, True)
    assert not node.cut_off and node.outages == 1 and node._send_resync
    node.token("agent", 0, True)
    node.settle(1.0)
    assert node.alive.has("agent", 2), "taken for gone before the stall timeout"
    node.settle(5.0)
    assert node.events[n_events:] == [("agent", 2, False)]
    assert node.alive.has("world") and node.alive.has("agent", 0)


def test_cut_off_waits_pause_then_give_up() -> None:
    node = Probe(stall=0.3)
    node.token("agent", 1, False)  # our own token: cut off
    assert node.cut_off
    with node.cond:
        t0 = time.monotonic()
        with pytest.raises(UnreachableError, match="router unreachable"):
            node.wait_until(lambda: False, 0.05)
        # the 0.05 s timeout did not run while cut off
        assert time.monotonic() - t0 >= 0.3


def test_a_wait_without_news_after_an_outage_asks_for_a_resync() -> None:
    node = Probe()
    with node.cond:
        node.wait_until(lambda: False, 1.2 * node_base.RESYNC_S)
    assert node.resyncs_asked == 0 and not node._send_resync  # no outage: no resync
    node.token("agent", 1, False)
    node.token("agent", 1, True)
    node._send_resync = False  # (the keeper would have sent the one of the return)
    with node.cond:
        node.wait_until(lambda: False, 1.2 * node_base.RESYNC_S)
    assert node.resyncs_asked == 1 and node._send_resync


def test_stale_copies_after_an_outage_count_as_resent() -> None:
    node = Probe()
    node._count("stale_tick")
    node.token("agent", 1, False)
    node.token("agent", 1, True)
    node._count("stale_tick")
    node._count("duplicate")
    assert node.rejects.as_dict() == {"stale_tick": 1, "resent": 2}


def test_kept_resends_from_a_tick() -> None:
    class Pub:
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.sent.append(payload)

    kept = node_base.Kept(depth=3)
    a, b = Pub(), Pub()
    for k in range(5):
        kept.put(a, k, b"a%d" % k)
    kept.put(b, 4, b"b4", depth=10)
    assert a.sent == [b"a%d" % k for k in range(5)]
    assert sorted(p for _, p in kept.since(3)) == [b"a3", b"a4", b"b4"]
    assert [p for _, p in kept.since(0) if _ is a] == [b"a2", b"a3", b"a4"]


# ------------------------------------------------------------------ processes


def wait_for(cond: Callable[[], bool], timeout: float, what: str) -> float:
    """Poll ``cond`` every 20 ms until true; the seconds it took (fails after
    ``timeout``)."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"{what}: not within {timeout:g} s")
        time.sleep(0.02)
    return time.monotonic() - t0


class TickWatch:
    """A client of the router that sets ``reached`` once the world publishes truth of
    tick >= ``tick``."""

    def __init__(self, ep: str, run_id: str, tick: int) -> None:
        self.reached = threading.Event()
        self.session = open_session(ZenohOptions(connect=[ep], mode="client"))

        def cb(sample: zenoh.Sample) -> None:
            try:
                msg = wire.decode("truth", sample.payload.to_bytes())
            except wire.WireError:
                return
            if msg.tick >= tick:  # type: ignore[union-attr]
                self.reached.set()

        self.sub = self.session.declare_subscriber(wire.key_truth(run_id), cb)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _start_run(run: HandRun, ep: str, run_id: str, out: Path, stall: float = 10.0) -> None:
    common = ["--run-id", run_id, "--connect", ep, "--stall-timeout", str(stall)]
    run.start("world", "world", *WORLD, *common)
    run.start("netem", "netem", *common)
    run.start("recorder", "record", "--out", str(out), "--no-plots", *common)
    for i in range(N):
        run.start(f"agent-{i}", "agent", "--id", str(i), *common)


def _start_router(run: HandRun, ep: str, run_id: str, name: str = "router") -> None:
    run.start(name, "router", "--run-id", run_id, "--listen", ep)
    wait_for(lambda: tcp_accepts(ep, 0.2), 30.0, f"{name} listening on {ep}")


def _assert_all_exit_clean(run: HandRun) -> None:
    """The recorder ends the run, then every other node exits 0."""
    assert run.wait_for("recorder", RUN_TIMEOUT) == 0, run.log("recorder")[-2000:]
    for name in ["world", "netem", *(f"agent-{i}" for i in range(N))]:
        assert run.wait_for(name, 20.0) == 0, (name, run.log(name)[-1500:])


def _kill(run: HandRun, name: str) -> None:
    p = run.procs[name]
    p.kill()
    p.wait(10.0)


def _run_to_kill_tick(run: HandRun, ep: str, run_id: str, out: Path,
                      stall: float = 10.0) -> None:
    """Router, world, relay, recorder and agents on ``ep``; back at tick ``KILL_AT``."""
    _start_router(run, ep, run_id)
    _start_run(run, ep, run_id, out, stall=stall)
    _wait_tick(ep, run_id, KILL_AT)


def _wait_tick(ep: str, run_id: str, tick: int) -> None:
    watch = TickWatch(ep, run_id, tick)
    try:
        assert watch.reached.wait(RUN_TIMEOUT), f"the world never reached tick {tick}"
    finally:
        watch.close()


@slow
def test_router_restart_mid_run_keeps_the_record(tmp_path: Path, sim_dir: Path  # noqa: F811
                                                 ) -> None:
    ep, run_id = free_tcp_endpoint(), "outage"
    run = HandRun(tmp_path / "logs")
    try:
        _run_to_kill_tick(run, ep, run_id, tmp_path / "rec")
        _kill(run, "router")
        t_kill = time.monotonic()
        # Wait on the nodes noticing, then restart on the same port.
        wait_for(lambda: "cut off from the router" in run.log("world"), 5.0, "world cut off")
        wait_for(lambda: time.monotonic() - t_kill >= RESTART_AFTER_S, 5.0, "restart delay")
        _start_router(run, ep, run_id, "router2")
        t_up = time.monotonic() - t_kill
        assert t_up < 3.0, f"the router took {t_up:.1f} s to come back"
        _assert_all_exit_clean(run)
    finally:
        run.stop()
    world = run.log("world")
    back = [float(x) for x in re.findall(r"back on the bus after ([0-9.]+) s", world)]
    assert back, world[-1500:]
    print(f"\nrouter killed at tick >= {KILL_AT}, listening again after {t_up:.2f} s: "
          f"world cut off {back[0]:.2f} s, back {back[0] - t_up:.2f} s after the restart")
    _same_run_dir(tmp_path / "rec", sim_dir)
    summary = load(tmp_path / "rec").summary
    assert summary is not None and summary["completed"] and summary["faults"][0]["detected"]
    # nobody was taken for gone: no robot went without commands
    assert "left" not in world and "no commands" not in world, world[-1500:]


@slow
def test_router_gone_for_good_stops_the_world(tmp_path: Path) -> None:
    ep, run_id = free_tcp_endpoint(), "outage_gone"
    run = HandRun(tmp_path / "logs")
    try:
        _run_to_kill_tick(run, ep, run_id, tmp_path / "rec", stall=STALL_S)
        # A real departure while the router is fine is seen at once.
        _kill(run, f"agent-{N - 1}")
        took = wait_for(lambda: f"agent {N - 1} left" in run.log("world"), 2.0,
                        "the world seeing the agent leave")
        print(f"\nagent SIGKILLed: the world saw it leave after {took:.2f} s")
        _kill(run, "router")
        t_kill = time.monotonic()
        code = run.wait_for("world", STALL_S + EXIT_BOUND_S)
        took = time.monotonic() - t_kill
        world = run.log("world")
        assert code != 0, world[-1500:]
        assert STALL_S <= took <= STALL_S + EXIT_BOUND_S, took
        assert "router unreachable" in world, world[-1500:]
        assert '"interrupted": true' in world, world[-1500:]
        print(f"router killed for good: the world exited {code} after {took:.2f} s")
        for name in ["netem", "recorder", *(f"agent-{i}" for i in range(N - 1))]:
            left = STALL_S + EXIT_BOUND_S - (time.monotonic() - t_kill)
            assert run.wait_for(name, max(0.5, left)) != 0, (name, run.log(name)[-1500:])
            assert "router unreachable" in run.log(name), (name, run.log(name)[-1500:])
    finally:
        run.stop()



@slow
def test_every_agent_gone_stops_the_world(tmp_path: Path) -> None:
    """The router is fine but every agent is SIGKILLed: the world does not step robots
    without commands for the rest of the run; it stops within the stall timeout."""
    ep, run_id = free_tcp_endpoint(), "outage_noagent"
    run = HandRun(tmp_path / "logs")
    try:
        _run_to_kill_tick(run, ep, run_id, tmp_path / "rec", stall=STALL_S)
        for i in range(N):
            _kill(run, f"agent-{i}")
        t_kill = time.monotonic()
        code = run.wait_for("world", STALL_S + EXIT_BOUND_S)
        took = time.monotonic() - t_kill
        world = run.log("world")
        print(f"\nevery agent SIGKILLed: the world exited {code} after {took:.2f} s")
        assert code != 0 and STALL_S <= took <= STALL_S + EXIT_BOUND_S, (took, world[-1500:])
        assert "no agent reachable" in world and '"interrupted": true' in world, world[-1500:]
        res = json.loads([x for x in world.splitlines() if x.startswith("{")][-1])
        assert res["ticks"] < 250 - 10, res  # it did not step the rest of the run
    finally:
        run.stop()


@slow
@pytest.mark.parametrize("duration", [RT_DURATION_S, RT_SHORT_S])
def test_router_restart_in_real_time_coasts_and_counts_misses(tmp_path: Path,
                                                              duration: float) -> None:
    """Real time: the world ticks on through the outage on held commands, counting a
    deadline miss per robot and tick; the run completes and the record has every tick.
    The short one, killed 0.2 s before its end, mostly ends while the router is away:
    its final truth and stop are put again once it is back."""
    ep, run_id = free_tcp_endpoint(), "outage_rt"
    rt = [*WORLD, "--realtime"]
    rt[rt.index("--duration") + 1] = str(duration)
    run = HandRun(tmp_path / "logs")
    try:
        _start_router(run, ep, run_id)
        common = ["--run-id", run_id, "--connect", ep]
        run.start("world", "world", *rt, *common)
        run.start("netem", "netem", *common)
        run.start("recorder", "record", "--out", str(tmp_path / "rec"), "--no-plots",
                  *common)
        for i in range(N):
            run.start(f"agent-{i}", "agent", "--id", str(i), *common)
        ticks = round(duration / 0.01)
        kill_at = KILL_AT if duration == RT_DURATION_S else ticks - 20
        _wait_tick(ep, run_id, kill_at)
        _kill(run, "router")
        t_kill = time.monotonic()
        wait_for(lambda: time.monotonic() - t_kill >= RESTART_AFTER_S, 5.0, "restart delay")
        _start_router(run, ep, run_id, "router2")
        _assert_all_exit_clean(run)
    finally:
        run.stop()
    world = run.log("world")
    res = json.loads(world.strip().splitlines()[-1])
    back = [float(x) for x in re.findall(r"back on the bus after ([0-9.]+) s", world)]
    print(f"\nreal time {duration:g} s: world cut off {back} s, {res['deadline_misses']} "
          f"deadline misses ({res['deadline_miss_rate']:.1%}), ticks {res['ticks']}, cut "
          f"after the last tick: {res['outages'] == 0}")
    assert res["ticks"] == ticks
    if duration == RT_DURATION_S:
        assert res["outages"] == 1 and len(back) == 1, world[-1500:]
        # every robot missed (at least) every tick of the outage but the last few
        assert res["deadline_misses"] >= N * int((back[0] - 0.2) / 0.01), res
    rec = load(tmp_path / "rec")
    assert rec.summary is not None and rec.summary["completed"]
    assert rec.p.shape[0] == res["ticks"]


@slow
def test_every_node_may_resync_on_a_secured_bus(tmp_path: Path) -> None:
    """``fdi secure init``'s policy lets every node put and receive ``ctl/resync``."""
    from fdi import secure

    sdir = tmp_path / "secure"
    secure.init(sdir, 4)
    ep, run_id = free_tcp_endpoint(), "sresync"
    run = HandRun(tmp_path / "logs")
    nodes = ["world", "netem", "recorder", "agent-1", "agent-3"]
    sessions: dict[str, zenoh.Session] = {}
    heard: dict[str, set[tuple[str, int]]] = {n: set() for n in nodes}
    cond = threading.Condition()
    try:
        run.start("router", "router", "--run-id", run_id, "--listen", ep,
                  "--zenoh-config", str(sdir / "router.json5"))
        wait_for(lambda: tcp_accepts(ep, 0.2), 30.0, "router listening")
        for node in nodes:
            s = sessions[node] = open_session(ZenohOptions(
                connect=[ep], mode="client", config_file=str(sdir / f"{node}.json5")))

            def cb(sample: zenoh.Sample, node: str = node) -> None:
                msg = wire.decode("ctl", sample.payload.to_bytes())
                sender = wire.resync_sender(msg)  # type: ignore[arg-type]
                with cond:
                    if sender is not None:
                        heard[node].add(sender)
                    cond.notify_all()

            s.declare_subscriber(wire.key_ctl(run_id, "resync"), cb)
        senders = {"agent-3": ("agent", 3), "world": ("world", 0), "netem": ("netem", 0),
                   "recorder": ("recorder", 0)}
        for node, (role, i) in senders.items():
            pub = sessions[node].declare_publisher(wire.key_ctl(run_id, "resync"))
            end = time.monotonic() + 10.0

            def all_heard(who: tuple[str, int] = (role, i)) -> bool:
                return all(who in h for h in heard.values())

            while True:
                # (not under cond: the sender's own subscriber takes it on delivery)
                pub.put(wire.encode_resync(5, role, i))
                with cond:
                    if cond.wait_for(all_heard, 0.05):
                        break
                assert time.monotonic() < end, (node, heard)
    finally:
        for s in sessions.values():
            s.close()
        run.stop()
