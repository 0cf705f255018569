"""The network-emulator relay (``fdi netem``): the pure ``Relay`` behind Zenoh.

Subscribes to every ``tx/*`` and to ``truth`` (a radio channel "knows" geometry), and once
tick k is complete (``truth(k)`` and the packet of every live sender) runs the very
``Relay.deliver`` that ``fdi sim`` runs and publishes one ``rx/<j>`` batch per live
receiver, empty ones included, plus the per-link counts on ``netem/stats``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi import wire
from fdi.core.packets import Packets
from fdi.netem.relay import Relay
from fdi.node_base import (
    KEEP_STEP,
    TICK_WINDOW,
    NodeOptions,
    WorldFollower,
    run_node,
)

STATS_EVERY = 10  # ticks between netem/stats messages


@dataclass(frozen=True)
class _Serving:
    """What delivering needs, once the relay has joined: the loss model's relay, the
    publishers, the run's length in ticks."""

    relay: Relay
    pub_rx: list[Any]
    pub_stats: Any
    ticks: int


class RelayNode(WorldFollower):
    """The relay behind Zenoh. It delivers a tick in the callback whose message
    completes it (truth, the last packet, a sender's departure), on Zenoh's receive
    thread (docs/design.md §9.8); the main thread joins, then supervises (the run's
    end, a stalled tick, a failure)."""

    role = "netem"

    def __init__(self, options: NodeOptions, stop_event: threading.Event | None = None
                 ) -> None:
        super().__init__(options, stop_event)
        self.n: int | None = None
        self.ticks: int | None = None
        self.realtime = False
        # Shared with the callbacks (under self.cond):
        self.next_tick: int | None = None  # the next tick to deliver (first truth seen)
        self.truths: dict[int, tuple[np.ndarray, float, frozenset[int]]] = {}
        # tick -> sender -> (its packet's seq, its payload)
        self.txs: dict[int, dict[int, tuple[int, bytes]]] = {}
        self._tx_ids: dict[str, int] = {}  # tx key -> sender, once the config is known
        self.run_over = False
        self.world_seen = False
        self.delivered_ticks = 0
        self.copies = 0
        self._serving: _Serving | None = None  # set once joined; None: store, do not deliver
        self.t_first: float | None = None  # perf_counter s of the first delivery
        self.last_k = -1  # the last tick delivered

    # ------------------------------------------------------------------ callbacks
    def _in_window(self, tick: int) -> bool:
        assert self.next_tick is not None
        if self.next_tick <= tick < self.next_tick + TICK_WINDOW:
            return True
        self._count("stale_tick" if tick < self.next_tick else "wrong_tick")
        return False

    def _on_truth(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "truth", self.n)
        if got is None:
            return
        msg = got[1]
        if self.next_tick is None:
            if self.ticks is not None and msg.tick > self.ticks:
                self._count("wrong_tick")  # a forged first truth must not set our origin
                return
            self.next_tick = msg.tick
            self.log(f"serving from tick {msg.tick}")
        if self._in_window(msg.tick):
            # The senders expected for this tick: the agents alive when its first copy
            # came (one that joins later has not seen this tick's readings).
            prev = self.truths.get(msg.tick)
            senders = prev[2] if prev is not None else frozenset(self.alive.ids["agent"])
            self.truths[msg.tick] = (msg.p, msg.t, senders)
            self._drain()

    def _on_tx(self, key: str, payload: bytes) -> None:
        i = self._tx_ids.get(key)
        got = wire.fast_tx_seq(payload, i, self.n) if i is not None else None
        if got is None:
            dec = self.decode(key, payload, "tx", self.n)
            if dec is None:
                return
            assert dec[0] is not None
            i, got = dec[0], (dec[1].seq, dec[1].tick)
        seq, tick = got
        if self.next_tick is None:
            self._count("before_start")
            return
        if self._in_window(tick):
            # A later copy wins (see the agent); the payload is kept to be forwarded as is.
            self.txs.setdefault(tick, {})[i] = (seq, payload)
            self._drain()

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        super().on_alive(role, i, alive)
        if role == "agent" and not alive:
            self._drain()  # a tick that waited on its packet is complete without it

    # ------------------------------------------------------------------ run
    def _complete(self) -> bool:
        k = self.next_tick
        if k is None or k not in self.truths:
            return False
        have = self.txs.get(k, {})
        live = self.alive.ids["agent"]
        if all(i in have or i not in live for i in self.truths[k][2]):
            return True
        # Real time: an agent may skip a tick it is late for; once the world is two ticks
        # further on, deliver what came (a later packet would be too late to use anyway).
        return self.realtime and (k + 2) in self.truths

    def run(self) -> dict[str, Any]:
        self.open()
        try:
            run = self.run_id
            served = self.fetch_config()
            cfg = served.config
            n = self.n = cfg.n
            ticks = self.ticks = cfg.ticks
            block = served.clock != "realtime"
            self.realtime = not block
            relay = Relay(cfg.loss_model(), cfg.flock.r)
            self._tx_ids = {wire.key_tx(run, j): j for j in range(n)}
            pub_rx = [self.publisher(wire.key_rx(run, j), block=block) for j in range(n)]
            pub_stats = self.publisher(wire.key_netem_stats(run), block=block)
            # Order matters: the agents we will expect, then our subscriptions, then our
            # token (whoever sees it can rely on the subscriptions being in place).
            self.watch_alive(n, sync=True)
            self.subscribe(wire.key_tx_all(run), self._on_tx)
            self.subscribe(wire.key_truth(run), self._on_truth)
            self.subscribe(wire.key_ctl_all(run), self._on_ctl)
            self.declare_alive()
            self.log(f"joined run {run!r} ({n} robots, loss {list(cfg.loss) or 'none'})")
            with self.cond:
                self._serving = _Serving(relay, pub_rx, pub_stats, ticks)
            self._supervise(ticks)
            with self.cond:
                self._serving = None
                last_k = self.last_k
            if last_k >= 0:
                self._publish_stats(pub_stats, relay, last_k)
            wall = (time.perf_counter() - self.t_first if self.t_first is not None
                    else 0.0)
            _, _, dl, dr = relay.counts()
            return {"role": "netem", "ticks": self.delivered_ticks, "wall_s": wall,
                    "copies": self.copies, "delivered": int(dl.sum()),
                    "dropped": int(dr.sum()),
                    "copies_per_s": self.copies / wall if wall > 0 else 0.0,
                    "rejected": self.rejects.as_dict()}
        finally:
            with self.cond:
                self._serving = None
            self.close()

    def _supervise(self, ticks: int) -> None:
        """The main thread while the callbacks deliver: wait for the last tick, the
        run's end or a failure (raised here); a tick incomplete for ``stall_timeout``
        is skipped (:meth:`_skip_stalled`)."""
        with self.cond:
            self._drain()  # what came while joining

            def finished() -> bool:
                return self.next_tick is not None and self.next_tick >= ticks

            while self.wait_until(lambda: self.failure is not None or self.run_over
                                  or finished() or self.tick_overdue(self.next_tick), None):
                self.raise_failure()
                if self.run_over or finished():
                    return
                self.forget_overdue()  # a new wait of stall_timeout, skipped or not
                self._skip_stalled()
                self._drain()

    def _drain(self) -> None:
        """Deliver every complete tick (under self.cond, by whichever thread completed
        it)."""
        s = self._serving
        if s is not None:
            self.act_on_message(lambda: self._deliver_complete(s))

    def _deliver_complete(self, s: _Serving) -> None:
        while (self.next_tick is not None and self.next_tick < s.ticks
               and self._complete()):
            self._deliver(s)

    def _deliver(self, s: _Serving) -> None:
        """Deliver tick ``next_tick``: ``Relay.route`` of its packets, one rx batch to
        every live receiver, and every STATS_EVERY ticks the counts."""
        k = self.next_tick
        assert k is not None
        p, t, _ = self.truths.pop(k)
        have = self.txs.pop(k, {})
        receivers = sorted(self.alive.ids["agent"])
        self.next_tick = k + 1
        for old in [x for x in self.txs if x <= k]:
            del self.txs[old]
        for old in [x for x in self.truths if x <= k]:
            del self.truths[old]
        srcs = sorted(have)
        raw = [have[j][1] for j in srcs]
        if srcs:
            dst, pkt, d = s.relay.route(np.array(srcs, dtype=np.int64),
                                        np.array([have[j][0] for j in srcs],
                                                 dtype=np.int64), p, t)
        else:
            d = s.relay.deliver(Packets.empty(), p, t)
            dst, pkt = d.inbox.dst, d.inbox.pkt
        for j in receivers:
            sel = pkt[dst == j]
            self.kept.put(s.pub_rx[j], k, wire.encode_rx_raw(j, k, [raw[e] for e in sel]),
                          KEEP_STEP)
        if self.t_first is None:
            self.t_first = time.perf_counter()
        self.delivered_ticks += 1
        self.copies += int(d.src.size)
        self.last_k = k
        if (k + 1) % STATS_EVERY == 0 and k + 1 < s.ticks:
            self._publish_stats(s.pub_stats, s.relay, k)
        if k + 1 >= s.ticks:
            self.cond.notify_all()  # the last tick: the main thread waits for it

    def resync_tick(self) -> int:
        return 0 if self.next_tick is None else self.next_tick

    def _skip_stalled(self) -> None:
        """Called under self.cond after a stall: give up the incomplete tick (a sender
        that never sent, a truth we missed) and move to the oldest tick we know."""
        k = self.next_tick
        if k is None:
            return
        known = [x for x in (*self.truths, *self.txs) if x > k]
        if not known:
            return  # nothing later either: the run is just slow (or paused); keep waiting
        self._count("stall")
        self.log(f"tick {k} incomplete after {self.opts.stall_timeout:g} s: skipped",
                 every=5.0, key="stall")
        self.truths.pop(k, None)
        self.txs.pop(k, None)
        self.next_tick = min(known)

    def _publish_stats(self, pub: Any, relay: Relay, k: int) -> None:
        src, dst, dl, dr = relay.counts()
        rej = self.rejects.as_dict()
        self.kept.put(pub, k, wire.encode_netem_stats(k, src, dst, dl, dr,
                                                      dict(list(rej.items())[:wire.MAX_INFO])))


def main(options: NodeOptions | None = None, stop_event: threading.Event | None = None
         ) -> dict[str, Any]:
    """Run the relay until the run ends or it is stopped."""
    opts = options or NodeOptions()

    def body(stop: threading.Event) -> dict[str, Any]:
        return RelayNode(opts, stop).run()

    return run_node(body, stop_event)
