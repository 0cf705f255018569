"""One robot's process (``fdi agent --id 4``): an ``AgentGroup`` of one behind Zenoh.

It reads only ``sense/<i>`` (its own readings) and ``rx/<i>`` (the packets that reached
it), runs exactly the code ``fdi sim`` runs for that robot, and publishes ``tx/<i>``,
``cmd/<i>`` and ``diag/<i>``. It never reads ``truth``. See ``fdi.node_base`` for the clock
protocol.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

from fdi import wire
from fdi.agent.agent import AgentGroup, AgentOutput
from fdi.agent.params import AgentParams
from fdi.agent.warmup import warm_up
from fdi.core.packets import Inbox, Packets
from fdi.core.sensing import Observation
from fdi.node_base import (
    KEEP_STEP,
    TICK_WINDOW,
    BusWait,
    NodeError,
    NodeOptions,
    WorldFollower,
    run_node,
)


@dataclass(frozen=True)
class _Publishers:
    """An agent's publishers: ``tx/<i>``, ``cmd/<i>`` and ``diag/<i>``."""

    tx: Any
    cmd: Any
    diag: Any


class _Act(NamedTuple):
    """Act on tick k: its observation, and the packets of tick k-1 (None: no batch)."""

    k: int
    obs: Observation
    packets: Packets | None


class _Prepare(NamedTuple):
    """Real time: the packets of tick ``tick`` came before the readings of tick + 1."""

    tick: int
    packets: Packets


@dataclass
class _RxWait(BusWait):
    """Lock-step: tick ``tick``'s readings are in and wait for the rx batch of tick - 1;
    ``epoch``: the relay's liveliness epoch when the wait began (a departure ends it)."""

    epoch: int = 0


@dataclass(frozen=True)
class _Ticking:
    """What acting needs, once the agent has joined: its group of one robot, its
    publishers, every robot it has flagged so far, and the clock."""

    group: AgentGroup
    pubs: _Publishers
    flagged: set[int]
    realtime: bool


class AgentNode(WorldFollower):
    """Robot ``robot``'s agent behind Zenoh. It acts on a tick in the callback whose
    message completes that tick's inputs, on Zenoh's receive thread (docs/design.md
    §9.8): the main thread joins, then only supervises (the end of the run, an rx batch
    overdue by ``stall_timeout``, a failure) and is not woken by the ticks."""

    role = "agent"

    def __init__(self, robot: int, options: NodeOptions,
                 stop_event: threading.Event | None = None) -> None:
        if robot < 0:
            raise ValueError(f"robot id must be >= 0, got {robot}")
        super().__init__(options, stop_event, ident=robot)
        self.robot = robot
        self.n: int | None = None
        self.ticks: int | None = None
        # Shared with the callbacks (under self.cond):
        self.last_tick = -1  # the last tick acted on
        # tick -> (its observation, the rx tick its sense says to wait for)
        self.senses: dict[int, tuple[Observation, int | None]] = {}
        self.rxs: dict[int, Packets] = {}  # tick -> the packets of that tick that came
        self._sense_key = self._rx_key = ""
        self._ticking: _Ticking | None = None  # set once joined; None: store, do not act
        self._rx_wait: _RxWait | None = None
        self.world_seen = False
        self.run_over = False
        self.ticks_done = 0
        self.waited_rx_s = 0.0
        self.warm_s = 0.0  # s, the warm-up before the token (fdi.agent.warmup)
        self.act_cpu_s = 0.0  # CPU s of the acting thread in AgentGroup.act
        self.tick_cpu_s = 0.0  # ... from a tick's inbox to its last put
        self.prepare_cpu_s = 0.0  # ... in AgentGroup.prepare, its rx decoded (real time)
        self.prepared_ticks = 0  # ticks whose packets came, and were used, before readings
        self.prepared_tick = -1  # real time: the last tick prepared (AgentGroup.prepare)

    # ------------------------------------------------------------------ callbacks
    def _in_window(self, tick: int, lo: int) -> bool:
        if lo <= tick < self.last_tick + TICK_WINDOW:
            return True
        self._count("stale_tick" if tick < lo else "wrong_tick")
        return False

    def _on_sense(self, key: str, payload: bytes) -> None:
        got = (wire.fast_sense_observation(payload, self.robot, self.n)
               if key == self._sense_key else None)
        if got is None:
            dec = self.decode(key, payload, "sense", self.n)
            if dec is None:
                return
            got = wire.sense_to_observation(dec[1]), dec[1].rx_tick
        tick = got[0].tick
        if self._in_window(tick, self.last_tick + 1):
            # A later copy replaces an earlier one: the world's own message for a tick
            # overrides anything a stranger sent ahead of it.
            self.senses[tick] = got
            self._drain()

    def _on_rx(self, key: str, payload: bytes) -> None:
        got = (wire.fast_rx_packets(payload, self.robot, self.n)
               if key == self._rx_key else None)
        if got is None:
            dec = self.decode(key, payload, "rx", self.n)
            if dec is None:
                return
            got = dec[1].tick, wire.tx_to_packets(dec[1].packets)
        if self._in_window(got[0], self.last_tick):
            self.rxs[got[0]] = got[1]
            self._drain()

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        super().on_alive(role, i, alive)
        if role == "netem" and not alive:
            self._drain()  # a tick waiting on the relay's batch goes on without it

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        self.open()
        try:
            run, i = self.run_id, self.robot
            self.watch_alive()
            served = self.fetch_config()
            cfg = served.agent_config()
            if i >= cfg.n:
                raise NodeError(f"robot {i} is not in this run (robots 0..{cfg.n - 1})")
            self.n, self.ticks = cfg.n, cfg.ticks
            realtime = served.clock == "realtime"
            group = AgentGroup([i], cfg.agent_params())
            # cmd blocks in both clocks: the world waits for it (docs/design.md §3.3).
            pubs = _Publishers(self.publisher(wire.key_tx(run, i), block=not realtime),
                               self.publisher(wire.key_cmd(run, i)),
                               self.publisher(wire.key_diag(run, i), block=not realtime))
            self._sense_key, self._rx_key = wire.key_sense(run, i), wire.key_rx(run, i)
            self.subscribe(self._sense_key, self._on_sense)
            self.subscribe(self._rx_key, self._on_rx)
            self.subscribe(wire.key_ctl_all(run), self._on_ctl)
            self.warm_s = self._warm_up(cfg.agent_params())
            with self.cond:
                self._ticking = _Ticking(group, pubs, set(), realtime)
            self.declare_alive()
            self.log(f"joined run {run!r} ({cfg.n} robots, {served.clock})")
            self._supervise(cfg.ticks)
            if realtime:
                self.log(f"{self.prepared_ticks} of {self.ticks_done} ticks had their packets "
                         "before their readings (prepared ahead)")
            return {"role": "agent", "robot": i, "ticks": self.ticks_done,
                    "warm_up_s": self.warm_s,
                    "act_cpu_s": self.act_cpu_s, "tick_cpu_s": self.tick_cpu_s,
                    "prepare_cpu_s": self.prepare_cpu_s, "prepared_ticks": self.prepared_ticks,
                    "rx_wait_s": self.waited_rx_s, "rejected": self.rejects.as_dict(),
                    "core_rejected": dict(group.rejected)}
        finally:
            with self.cond:
                self._ticking = None
            self.close()

    def _supervise(self, ticks: int) -> None:
        """The main thread while the callbacks act: wait for the run's end, for a
        failure of acting (raised here), or for an rx batch overdue by ``stall_timeout``
        (counted ``stall``; the tick goes on without it)."""
        with self.cond:
            self._drain()  # what came while joining

            def finished() -> bool:
                return self.last_tick + 1 >= ticks

            while self.wait_until(lambda: self.failure is not None or self.run_over
                                  or finished() or self._rx_overdue(), None):
                self.raise_failure()
                if self.run_over:
                    return
                if finished():
                    # That was the last tick. Stay until the world says the run is over:
                    # our token's disappearance can overtake our last cmd in Zenoh, and
                    # the world would then step our robot without it.
                    self.wait_until(lambda: self.run_over, self.stall_limit())
                    return
                assert self._rx_wait is not None
                self._count("stall")
                self.log(f"tick {self._rx_wait.tick}: no rx batch within "
                         f"{self.opts.stall_timeout:g} s", every=5.0, key="rxstall")
                self._drain(give_up_rx=True)

    def _rx_overdue(self) -> bool:
        """Whether the tick waiting on its rx batch has waited ``stall_timeout`` on the
        bus (called under self.cond)."""
        w = self._rx_wait
        return (w is not None and self.opts.stall_timeout > 0
                and w.overdue(self.cut_off, self.opts.stall_timeout))

    def _drain(self, give_up_rx: bool = False) -> None:
        """Do all the work that is ready (called under self.cond, by whichever thread
        made it ready): act on ticks, and in real time prepare with packets that came
        before their readings. ``give_up_rx``: the tick waiting on its rx batch acts
        without it."""
        t = self._ticking
        if t is None:
            return

        def work() -> None:
            give_up = give_up_rx
            while (ready := self._ready_work(t.realtime, give_up)) is not None:
                give_up = False
                if isinstance(ready, _Prepare):
                    self._prepare(t, ready)
                else:
                    self._act(t, ready)

        self.act_on_message(work)

    def _ready_work(self, realtime: bool, give_up_rx: bool) -> _Act | _Prepare | None:
        """The next thing to do, if it can be done now (called under self.cond): act on
        tick k; in real time, prepare with the packets of tick k-1 when they come before
        the readings of tick k; None: nothing yet."""
        if not self.senses:
            if (realtime and self.prepared_tick <= self.last_tick
                    and self.last_tick in self.rxs):
                return _Prepare(self.last_tick, self.rxs.pop(self.last_tick))
            return None
        # Lock-step: the next tick in order; real-time: the newest (skip what we are too
        # late for).
        k = max(self.senses) if realtime else min(self.senses)
        rx_tick = self.senses[k][1]
        if (not realtime and self.prepared_tick != k and rx_tick is not None
                and rx_tick == k - 1 and self.last_tick == k - 1
                and not self._rx_in(rx_tick, k, give_up_rx)):
            return None
        obs = self.senses.pop(k)[0]
        for old in [t for t in self.senses if t < k]:
            del self.senses[old]
            self._count("skipped_tick")
        packets = None if self.prepared_tick == k else self._take_rx(k, realtime)
        return _Act(k, obs, packets)

    def _rx_in(self, want: int, k: int, give_up: bool) -> bool:
        """Lock-step: whether tick k may act, its sense saying the relay serves tick
        ``want`` = k-1: the batch is in, the relay has left since the wait began, the run
        is over, or the wait is given up (called under self.cond)."""
        w = self._rx_wait
        epoch = self.alive.epoch["netem"]
        if w is None or w.tick != k:
            w = self._rx_wait = _RxWait(k, time.monotonic(), epoch=epoch)
        if want in self.rxs or epoch != w.epoch or self.run_over or give_up:
            self.waited_rx_s += time.monotonic() - w.since
            self._rx_wait = None
            return True
        return False

    def _prepare(self, t: _Ticking, work: _Prepare) -> None:
        """Real time: the packets of tick k-1 came before the readings of tick k: the
        packet side of tick k is done now, off the deadline's path."""
        c0 = time.thread_time()
        self.prepared_tick = work.tick + 1
        self.prepared_ticks += 1
        t.group.prepare(self.prepared_tick, Inbox.for_one(self.robot, work.packets))
        self.prepare_cpu_s += time.thread_time() - c0

    def _act(self, t: _Ticking, work: _Act) -> None:
        """Act on tick k and publish (called under self.cond)."""
        k, obs, packets = work
        c0 = time.thread_time()
        inbox = Inbox.for_one(self.robot, packets) if packets is not None else Inbox.empty()
        c1 = time.thread_time()
        out = t.group.act(obs, inbox)
        c2 = time.thread_time()
        t.flagged.update(int(x) for x in out.alarms[:, 1])
        self._publish(k, out, sorted(t.flagged), t.pubs, t.realtime)
        self.act_cpu_s += c2 - c1
        self.tick_cpu_s += time.thread_time() - c0
        self._acted(k)
        if k + 1 >= (self.ticks or 0):
            self.cond.notify_all()  # the last tick: the main thread waits for the end

    def _publish(self, k: int, out: AgentOutput, flagged: list[int], pubs: _Publishers,
                 realtime: bool) -> None:
        """Tick k's cmd, tx and diag (``flagged``: every robot flagged so far)."""
        i, kept = self.robot, self.kept
        cmd = wire.encode_cmd(i, k, out.u[0], check=False)
        if realtime:
            # The deadline is the world's: cmd first (the recorder waits for a diag that
            # comes after the next truth, docs/design.md §3.3).
            kept.put(pubs.cmd, k, cmd, KEEP_STEP)
        kept.put(pubs.tx, k, wire.packets_to_tx(out.packets, 0), KEEP_STEP)
        lk = out.links
        rej: dict[str, Any] = dict(out.rejected)
        rej.update({f"wire.{r}": c for r, c in self.rejects.as_dict().items()})
        kept.put(pubs.diag, k, wire.encode_diag(i, k, flagged, lk.nbr, lk.mode, lk.plr,
                                                lk.j_packet, lk.j_sensor,
                                                dict(list(rej.items())[:wire.MAX_INFO]),
                                                check=False))
        if not realtime:
            # Lock-step: cmd last, as the world's next truth follows it, whoever sees
            # truth(k+1) has already seen this diag(k) (Zenoh keeps a session's order).
            kept.put(pubs.cmd, k, cmd, KEEP_STEP)

    def _acted(self, k: int) -> None:
        """Tick k is done (called under self.cond): forget what it makes stale."""
        self.last_tick = k
        self.ticks_done += 1
        for old in [t for t in self.rxs if t < k]:
            del self.rxs[old]
        # A copy of sense(k) put again (a resync) while we acted on it.
        for old in [t for t in self.senses if t <= k]:
            del self.senses[old]

    @staticmethod
    def _warm_up(params: AgentParams) -> float:
        """A rehearsal of one tick's work (``fdi.agent.warmup``) and of its wire encoding,
        on throwaway objects, so the first real tick costs what any tick costs; seconds."""
        t0 = time.perf_counter()
        out: AgentOutput = warm_up(params)[0]
        lk = out.links
        tx = wire.packets_to_tx(out.packets, 0)
        wire.tx_to_packets(wire.decode_rx(wire.encode_rx_raw(0, out.tick, [tx])).packets)
        wire.encode_diag(0, out.tick, [], lk.nbr, lk.mode, lk.plr, lk.j_packet, lk.j_sensor, {})
        wire.decode_cmd(wire.encode_cmd(0, out.tick, out.u[0]))
        return time.perf_counter() - t0

    def resync_tick(self) -> int:
        return max(0, self.last_tick)

    def _take_rx(self, k: int, realtime: bool) -> Packets | None:
        """The packets to use at tick k (called under self.cond): real time, the newest
        batch of an earlier tick; lock-step, tick k-1's (None: it did not come)."""
        if realtime:
            older = [t for t in self.rxs if t < k]
            return self.rxs.pop(max(older)) if older else None
        return self.rxs.pop(k - 1, None)


def main(robot: int, options: NodeOptions | None = None,
         stop_event: threading.Event | None = None) -> dict[str, Any]:
    """Run robot ``robot``'s agent until the run ends or it is stopped."""
    opts = options or NodeOptions()

    def body(stop: threading.Event) -> dict[str, Any]:
        return AgentNode(robot, opts, stop).run()

    return run_node(body, stop_event)

