"""The agent, the relay, the lock-step world and the recorder do a tick's work in the
callback whose message completes it
(docs/design.md §9.8): the same commands and batches as the pure classes fed directly,
their main threads not woken by the ticks, and the lock-step waits kept (a departure
ends one, a stall gives it up), a failure raised by the main thread."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from fdi import wire
from fdi.agent.agent import AgentGroup
from fdi.agent.node import AgentNode, _Publishers, _Ticking
from fdi.core.packets import Inbox
from fdi.monitor import RunObserver
from fdi.netem.node import RelayNode, _Serving
from fdi.netem.relay import Relay
from fdi.node_base import NodeOptions
from fdi.recorder import AlarmLog, RecorderNode
from fdi.scenario import RunConfig
from fdi.world.node import WorldNode
from fdi.world.world import World

RUN = "agentnode"
ROBOT = 2
WAIT_S = 10.0  # bound on every wait for the node's threads


class _Pub:
    """A publisher that keeps what is put on it and signals each put."""

    def __init__(self) -> None:
        self.puts: list[bytes] = []
        self.put_event = threading.Event()

    def put(self, payload: bytes) -> None:
        self.puts.append(payload)
        self.put_event.set()


def _feed(ticks: int) -> tuple[RunConfig, list[tuple[bytes, bytes | None]], list[Any]]:
    """A 5-robot lock-step run from the world, the flock's group and the relay: robot
    ROBOT's sense payload of each tick (saying the relay serves tick k-1) and its rx
    payload of tick k-1 (None at tick 0), and the observations and inboxes behind them."""
    cfg = RunConfig(n=5, seed=4, duration=ticks * 0.01 + 0.01, init_side=15.0,
                    loss=("bernoulli:0.2",))
    w = World(cfg.world_params())
    flock = AgentGroup(np.arange(cfg.n), cfg.agent_params())
    relay = Relay(cfg.loss_model(), cfg.flock.r)
    inbox = Inbox.empty()
    payloads: list[tuple[bytes, bytes | None]] = []
    inputs: list[Any] = []
    for k in range(ticks):
        obs = w.observe()
        mine = inbox.packets.take(inbox.pkt[inbox.dst == ROBOT])
        rx = (None if k == 0 else wire.encode_rx_raw(
            ROBOT, k - 1, [wire.packets_to_tx(mine, e) for e in range(mine.size)]))
        payloads.append((wire.observation_to_sense(obs, ROBOT, k - 1 if k else None), rx))
        inputs.append((obs.for_robots([ROBOT]), Inbox.for_one(ROBOT, mine)))
        out = flock.act(obs, inbox)
        inbox = relay.deliver(out.packets, w.p, w.t).inbox
        w.step(out.u)
    return cfg, payloads, inputs


def _node(cfg: RunConfig, stall_timeout: float = 10.0) -> tuple[AgentNode, _Pub]:
    node = AgentNode(ROBOT, NodeOptions(run_id=RUN, stall_timeout=stall_timeout))
    node.n, node.ticks = cfg.n, cfg.ticks
    node._sense_key, node._rx_key = wire.key_sense(RUN, ROBOT), wire.key_rx(RUN, ROBOT)
    cmd = _Pub()
    node._ticking = _Ticking(AgentGroup([ROBOT], cfg.agent_params()),
                             _Publishers(_Pub(), cmd, _Pub()), set(), False)
    return node, cmd


def _deliver(node: AgentNode | RelayNode, key: str, payload: bytes) -> None:
    """What the node's subscriber callback does with a message."""
    with node.cond:
        if isinstance(node, RelayNode):
            (node._on_truth if key == wire.key_truth(RUN) else node._on_tx)(key, payload)
        elif key == node._sense_key:
            node._on_sense(key, payload)
        else:
            node._on_rx(key, payload)
        node._wake()


def _raising(message: str) -> Callable[..., Any]:
    """A stand-in for a method of a pure class, with a bug."""

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError(message)

    return broken


def _failure_raised(node: AgentNode | RelayNode, ticks: int) -> list[str]:
    """Run the node's main thread for a while after a failure in a callback: what it
    raised."""
    supervising, raised = _supervising(node, ticks)
    supervising.join(WAIT_S)
    _end(node, supervising)  # (if it did not raise: let it go)
    return [str(e) for e in raised]


def _supervising(node: AgentNode | RelayNode, ticks: int
                 ) -> tuple[threading.Thread, list[BaseException]]:
    """The node's main thread after joining, started; what it raises is collected."""
    raised: list[BaseException] = []

    def supervise() -> None:
        try:
            node._supervise(ticks)
        except Exception as exc:
            raised.append(exc)

    thread = threading.Thread(target=supervise)
    thread.start()
    return thread, raised


@contextlib.contextmanager
def _main_thread_asleep(node: AgentNode | RelayNode,
                        count_notifies: Callable[[Any], list[int]]) -> Iterator[None]:
    """The node's main thread supervises while the block feeds the node messages; then
    the run ends: the main thread raised nothing and was woken at most twice (the last
    tick, the run's end), not by the block's messages."""
    notified = count_notifies(node)
    assert node.ticks is not None
    supervising, raised = _supervising(node, node.ticks)
    try:
        yield
    finally:
        _end(node, supervising)
    assert raised == []
    assert notified[0] <= 2


def _end(node: AgentNode | RelayNode, thread: threading.Thread) -> None:
    """The world's end of the run; the main thread then returns."""
    with node.cond:
        node.run_over = True
        node._wake()
    thread.join(WAIT_S)
    assert not thread.is_alive()


def _reference_cmds(cfg: RunConfig, inputs: list[Any], empty_at: int | None = None
                    ) -> list[bytes]:
    group = AgentGroup([ROBOT], cfg.agent_params())
    return [wire.encode_cmd(ROBOT, k, group.act(obs, Inbox.empty() if k == empty_at
                                                 else inbox).u[0], check=False)
            for k, (obs, inbox) in enumerate(inputs)]


def test_the_message_that_completes_a_tick_acts_on_it_and_the_main_thread_sleeps(
        count_notifies: Callable[[Any], list[int]]) -> None:
    ticks = 30
    cfg, payloads, inputs = _feed(ticks)
    node, cmd = _node(cfg)
    with _main_thread_asleep(node, count_notifies):
        for k, (sense, rx) in enumerate(payloads):
            if rx is not None and k % 2:  # the batch before the readings ...
                _deliver(node, node._rx_key, rx)
            _deliver(node, node._sense_key, sense)
            if rx is not None and k % 2 == 0:
                assert len(cmd.puts) == k  # ... or the readings wait for the batch
                _deliver(node, node._rx_key, rx)
            assert len(cmd.puts) == k + 1  # acted in this thread, in the callback
    assert cmd.puts == _reference_cmds(cfg, inputs)[:ticks]
    assert node.rejects.as_dict() == {}


def test_a_tick_waiting_on_its_batch_goes_on_when_the_relay_leaves() -> None:
    cfg, payloads, inputs = _feed(3)
    node, cmd = _node(cfg)
    with node.cond:
        node._apply("netem", 0, True)
    _deliver(node, node._sense_key, payloads[0][0])
    _deliver(node, node._sense_key, payloads[1][0])
    assert len(cmd.puts) == 1  # tick 1 waits for rx(0)
    with node.cond:
        node._apply("netem", 0, False)  # the relay's departure (after its grace)
    assert len(cmd.puts) == 2
    assert cmd.puts == _reference_cmds(cfg, inputs[:2], empty_at=1)
    assert "stall" not in node.rejects.as_dict()


def test_an_overdue_batch_is_a_stall_and_the_tick_goes_on_without_it() -> None:
    cfg, payloads, inputs = _feed(3)
    node, cmd = _node(cfg, stall_timeout=0.2)
    supervising, raised = _supervising(node, cfg.ticks)
    try:
        _deliver(node, node._sense_key, payloads[0][0])
        cmd.put_event.clear()
        _deliver(node, node._sense_key, payloads[1][0])
        assert cmd.put_event.wait(WAIT_S)  # the main thread gave up on rx(0)
    finally:
        _end(node, supervising)
    assert raised == []
    assert cmd.puts == _reference_cmds(cfg, inputs[:2], empty_at=1)
    assert node.rejects.as_dict() == {"stall": 1}


def test_a_failure_while_acting_reaches_the_main_thread() -> None:
    cfg, payloads, _ = _feed(2)
    node, cmd = _node(cfg)
    assert node._ticking is not None
    node._ticking.group.act = _raising("a bug in act")  # type: ignore[method-assign]
    _deliver(node, node._sense_key, payloads[0][0])  # the callback does not raise
    assert cmd.puts == []
    assert _failure_raised(node, cfg.ticks) == ["a bug in act"]
    _deliver(node, node._sense_key, payloads[1][0])  # and nothing acts any more
    assert cmd.puts == []


def _relay_feed(ticks: int) -> tuple[RunConfig, list[tuple[bytes, list[bytes]]],
                                     list[dict[int, bytes]]]:
    """A 5-robot run: each tick's truth payload and every robot's tx payload, and the rx
    payload each receiver gets from ``fdi sim``'s relay (its ``deliver``)."""
    cfg = RunConfig(n=5, seed=6, duration=ticks * 0.01 + 0.01, init_side=15.0,
                    loss=("bernoulli:0.3",))
    w = World(cfg.world_params())
    flock = AgentGroup(np.arange(cfg.n), cfg.agent_params())
    relay = Relay(cfg.loss_model(), cfg.flock.r)
    inbox = Inbox.empty()
    sent: list[tuple[bytes, list[bytes]]] = []
    want: list[dict[int, bytes]] = []
    zero = np.zeros((cfg.n, 2))
    for k in range(ticks):
        obs = w.observe()
        out = flock.act(obs, inbox)
        lp, lv = w.leader_state()
        tx = [wire.packets_to_tx(out.packets, e) for e in range(out.packets.size)]
        assert out.packets.src.tolist() == list(range(cfg.n))
        sent.append((wire.encode_truth(k, w.t, w.p, w.v, zero, lp, lv), tx))
        inbox = relay.deliver(out.packets, w.p, w.t).inbox
        want.append({j: wire.encode_rx_raw(j, k, [tx[e] for e in inbox.pkt[inbox.dst == j]])
                     for j in range(cfg.n)})
        w.step(out.u)
    return cfg, sent, want


def _relay(cfg: RunConfig, stall_timeout: float = 10.0) -> tuple[RelayNode, list[_Pub]]:
    node = RelayNode(NodeOptions(run_id=RUN, stall_timeout=stall_timeout))
    node.n, node.ticks = cfg.n, cfg.ticks
    node._tx_ids = {wire.key_tx(RUN, j): j for j in range(cfg.n)}
    with node.cond:
        for j in range(cfg.n):
            node._apply("agent", j, True)
    rx = [_Pub() for _ in range(cfg.n)]
    node._serving = _Serving(Relay(cfg.loss_model(), cfg.flock.r), rx, _Pub(), cfg.ticks)
    return node, rx


def _batches(rx: list[_Pub], k: int) -> dict[int, bytes]:
    """The rx payloads of tick k each receiver was sent."""
    return {j: p for j, pub in enumerate(rx) for p in pub.puts
            if wire.decode_rx(p).tick == k}


def test_the_last_packet_of_a_tick_delivers_it_and_the_main_thread_sleeps(
        count_notifies: Callable[[Any], list[int]]) -> None:
    ticks = 20
    cfg, sent, want = _relay_feed(ticks)
    node, rx = _relay(cfg)
    with _main_thread_asleep(node, count_notifies):
        for k, (truth, tx) in enumerate(sent):
            order = list(range(cfg.n))[::-1 if k % 2 else 1]
            truth_first = k == 0 or k % 3  # (before the first truth a packet is stray)
            if truth_first:  # truth first, or after the packets
                _deliver(node, wire.key_truth(RUN), truth)
            for e in order:
                assert _batches(rx, k) == {}
                _deliver(node, wire.key_tx(RUN, e), tx[e])
            if not truth_first:
                assert _batches(rx, k) == {}
                _deliver(node, wire.key_truth(RUN), truth)
            assert _batches(rx, k) == want[k]  # delivered in this thread, as fdi sim does
    assert node.rejects.as_dict() == {}


def test_a_tick_waiting_on_a_packet_is_delivered_when_its_sender_leaves() -> None:
    cfg, sent, _ = _relay_feed(1)
    node, rx = _relay(cfg)
    truth, tx = sent[0]
    _deliver(node, wire.key_truth(RUN), truth)
    for e in range(cfg.n - 1):
        _deliver(node, wire.key_tx(RUN, e), tx[e])
    assert _batches(rx, 0) == {}
    with node.cond:
        node._apply("agent", cfg.n - 1, False)  # its departure (after the grace)
    got = _batches(rx, 0)
    assert sorted(got) == list(range(cfg.n - 1))  # the live receivers
    senders = {int(s) for p in got.values() for s in wire.decode_rx(p).packets.src}
    assert cfg.n - 1 not in senders


def test_a_stalled_tick_is_skipped_for_a_later_one() -> None:
    cfg, sent, _ = _relay_feed(2)
    node, rx = _relay(cfg, stall_timeout=0.2)
    supervising, raised = _supervising(node, cfg.ticks)
    try:
        _deliver(node, wire.key_truth(RUN), sent[0][0])
        for e in range(cfg.n - 1):  # the last packet of tick 0 is lost
            _deliver(node, wire.key_tx(RUN, e), sent[0][1][e])
        rx[0].put_event.clear()
        _deliver(node, wire.key_truth(RUN), sent[1][0])
        for e in range(cfg.n):
            _deliver(node, wire.key_tx(RUN, e), sent[1][1][e])
        assert rx[0].put_event.wait(WAIT_S)  # tick 0 skipped, tick 1 delivered
    finally:
        _end(node, supervising)
    assert raised == []
    assert _batches(rx, 0) == {}
    assert node.rejects.as_dict() == {"stall": 1}
    assert node.next_tick == 2


def test_a_failure_while_delivering_reaches_the_main_thread() -> None:
    cfg, sent, _ = _relay_feed(2)
    node, rx = _relay(cfg)
    assert node._serving is not None
    node._serving.relay.route = _raising("a bug in route")  # type: ignore[method-assign]
    truth, tx = sent[0]
    _deliver(node, wire.key_truth(RUN), truth)
    for e in range(cfg.n):
        _deliver(node, wire.key_tx(RUN, e), tx[e])  # the callbacks do not raise
    assert _failure_raised(node, cfg.ticks) == ["a bug in route"]
    assert all(pub.puts == [] for pub in rx)


def _world(cfg: RunConfig, stall_timeout: float = 10.0
           ) -> tuple[WorldNode, _Pub, list[_Pub]]:
    node = WorldNode(cfg, NodeOptions(run_id=RUN, stall_timeout=stall_timeout))
    with node.cond:
        for j in range(cfg.n):
            node._apply("agent", j, True)
    return node, _Pub(), [_Pub() for _ in range(cfg.n)]


def _looping(node: WorldNode, truth: _Pub, senses: list[_Pub]
             ) -> tuple[threading.Thread, list[Any]]:
    """The world's lock-step loop on a thread of its own; its result or exception."""
    result: list[Any] = []

    def loop() -> None:
        try:
            result.append(node._loop(truth, senses))  # type: ignore[arg-type]
        except Exception as exc:
            result.append(exc)

    thread = threading.Thread(target=loop)
    thread.start()
    return thread, result


def _commands(cfg: RunConfig, k: int) -> np.ndarray:
    return np.random.default_rng(k).normal(size=(cfg.n, 2))


def test_the_last_command_of_a_tick_steps_it_and_the_main_thread_sleeps(
        count_notifies: Callable[[Any], list[int]]) -> None:
    cfg = RunConfig(n=4, seed=3, duration=0.2, init_side=15.0)
    node, truth, senses = _world(cfg)
    notified = count_notifies(node)
    looping, result = _looping(node, truth, senses)
    for k in range(cfg.ticks):
        assert truth.put_event.wait(WAIT_S)  # tick k's truth is out
        assert len(truth.puts) == k + 1 and all(len(p.puts) == k + 1 for p in senses)
        truth.put_event.clear()
        for i in range(cfg.n):
            with node.cond:
                node._on_cmd(wire.key_cmd(RUN, i),
                             wire.encode_cmd(i, k, _commands(cfg, k)[i]))
                node._wake()
            # Stepped, and the next tick out, in the callback of the last command:
            assert len(truth.puts) == k + 1 + (i == cfg.n - 1)
    looping.join(WAIT_S)
    assert result == [(cfg.ticks, False)]
    assert notified[0] <= 2
    w = World(cfg.world_params())  # the same steps by hand
    want = []
    u_prev = ucmd = np.zeros((cfg.n, 2))
    for k in range(cfg.ticks + 1):
        if k < cfg.ticks:
            w.observe()
        lp, lv = w.leader_state()
        want.append(wire.encode_truth(k, w.t, w.p, w.v, u_prev, lp, lv, ucmd))
        if k < cfg.ticks:
            ucmd = _commands(cfg, k)
            w.step(ucmd, w.late_mask(k))
            u_prev = w.u_applied.copy()
    assert truth.puts == want


def test_a_tick_waiting_on_a_command_is_stepped_when_its_agent_leaves() -> None:
    cfg = RunConfig(n=3, seed=3, duration=0.02, init_side=15.0)
    node, truth, senses = _world(cfg)
    looping, result = _looping(node, truth, senses)
    assert truth.put_event.wait(WAIT_S)
    truth.put_event.clear()
    for i in range(cfg.n - 1):
        with node.cond:
            node._on_cmd(wire.key_cmd(RUN, i), wire.encode_cmd(i, 0, [1.0, 0.0]))
    assert len(truth.puts) == 1
    with node.cond:
        node._apply("agent", cfg.n - 1, False)
    assert len(truth.puts) == 2  # tick 1 is out
    with node.cond:
        for i in range(cfg.n - 1):
            node._on_cmd(wire.key_cmd(RUN, i), wire.encode_cmd(i, 1, [1.0, 0.0]))
    looping.join(WAIT_S)
    assert result == [(cfg.ticks, False)]
    assert node.departures == 1 and "stall" not in node.rejects.as_dict()


def test_an_unanswered_tick_is_a_stall_and_steps_without_the_command() -> None:
    cfg = RunConfig(n=3, seed=3, duration=0.01, init_side=15.0)
    node, truth, senses = _world(cfg, stall_timeout=0.2)
    looping, result = _looping(node, truth, senses)
    assert truth.put_event.wait(WAIT_S)
    with node.cond:
        for i in range(cfg.n - 1):
            node._on_cmd(wire.key_cmd(RUN, i), wire.encode_cmd(i, 0, [1.0, 0.0]))
    looping.join(WAIT_S)
    assert result == [(cfg.ticks, False)]
    assert len(truth.puts) == 2
    assert node.rejects.as_dict() == {"stall": 1}
    assert wire.decode_truth(truth.puts[1]).u[cfg.n - 1].tolist() == [0.0, 0.0]


def test_the_message_that_completes_a_tick_records_it(tmp_path: Path,
        count_notifies: Callable[[Any], list[int]]) -> None:
    cfg = RunConfig(n=3, seed=3, duration=0.1, init_side=15.0)
    node = RecorderNode(tmp_path / "rec", NodeOptions(run_id=RUN))
    node.n, node.ticks, node.clock = cfg.n, cfg.ticks, "lockstep"
    node.alarms = AlarmLog(cfg.n)
    node.observer = RunObserver(cfg, tmp_path / "rec")
    node.recording = True
    notified = count_notifies(node)
    node._waiting_for = node._news  # what its main thread's step waits for
    w = World(cfg.world_params())
    zero = np.zeros((cfg.n, 2))
    empty_i, empty_f = np.zeros(0, dtype=np.int64), np.zeros(0)

    def truth(k: int) -> None:
        lp, lv = w.leader_state()
        with node.cond:
            node._on_truth(wire.key_truth(RUN), wire.encode_truth(k, w.t, w.p, w.v, zero,
                                                                  lp, lv, zero))
            node._wake()

    truth(0)
    for k in range(cfg.ticks):
        for i in range(cfg.n):
            with node.cond:
                node._on_diag(wire.key_diag(RUN, i), wire.encode_diag(
                    i, k, [], empty_i, empty_i, empty_f, empty_f, empty_f, {}))
                node._wake()
        w.observe()
        w.step(zero, w.late_mask(k))
        assert node.next_k == k  # tick k waits for truth(k + 1) ...
        truth(k + 1)
        assert node.next_k == k + 1  # ... whose callback records it
    assert node.final is not None
    assert notified[0] == 1  # the main thread (its step) woken by the run's end only
    node.close_record()
    frames = np.fromfile(tmp_path / "rec" / "frames.f64")
    assert frames.size > 0 and np.isfinite(frames).all()


def test_a_real_time_command_that_misses_its_step_is_held_from_the_next_one() -> None:
    """Real time: robot 1's command of tick 0 comes after tick 0 was stepped without it;
    when it misses tick 1 too, its actuator applies that late command, not the zeros it
    held, and the next readings say which tick it applied. Lock-step ignores it."""
    cfg = RunConfig(n=3, seed=3, duration=0.05, init_side=15.0)
    late_u = np.array([2.0, -1.0])
    for clock, want_u, want_tick in (("realtime", late_u, 0), ("lockstep", [0.0, 0.0], -1)):
        node = WorldNode(cfg, NodeOptions(run_id=RUN), clock=clock)
        with node.cond:
            for j in range(cfg.n):
                node._apply("agent", j, True)
            node._open_tick(0, True)
            for i in (0, 2):
                node._on_cmd(wire.key_cmd(RUN, i), wire.encode_cmd(i, 0, [1.0, 0.0]))
            node._close_tick(0, True)  # robot 1 missed tick 0: it holds zeros
            node._open_tick(1, True)
            node._on_cmd(wire.key_cmd(RUN, 1), wire.encode_cmd(1, 0, late_u))  # late
            for i in (0, 2):
                node._on_cmd(wire.key_cmd(RUN, i), wire.encode_cmd(i, 1, [1.0, 0.0]))
            node._close_tick(1, True)  # and it missed tick 1
        w = node.world
        assert w.applied_tick.tolist() == [1, want_tick, 1], clock
        np.testing.assert_array_equal(w.u_applied[1], want_u)
        assert node.late_cmds == 1 and node.held_late == int(clock == "realtime")
        assert w.observe().applied.tolist() == [1, want_tick, 1]
