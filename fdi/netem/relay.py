"""The radio channel as a pure class: range gate by r, loss model, one batch per receiver.

``Relay.deliver`` takes every packet broadcast at tick k and the true positions at tick k
and returns what reaches whom (used by the receivers at tick k+1, docs/design.md §3.1). Only
robots within the communication range r of the sender receive at all (eq. 3); each
remaining copy is dropped by the loss model's pure ``(seed, src, dst, seq)`` decision. The
in-process simulator and the ``fdi netem`` node both call this, so both drop the same
packets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fdi.core.flocking import NeighbourList
from fdi.core.keyed import key_observer, key_other, pair_keys
from fdi.core.packets import Inbox, Packets
from fdi.netem.channel import LossModel


@dataclass(frozen=True)
class Delivery:
    """One tick's channel outcome: the inbox and, per candidate copy (sender within r of
    receiver), ``src``/``dst``/``dropped``/``dist`` for the counters and the true loss."""

    inbox: Inbox
    src: np.ndarray
    dst: np.ndarray
    dropped: np.ndarray
    dist: np.ndarray


class Relay:
    """Counts delivered and dropped copies per directed link (src, dst)."""

    def __init__(self, loss: LossModel, r: float) -> None:
        self.loss = loss
        self.r = float(r)
        self._in_range = NeighbourList(self.r)  # who can hear whom, kept tick to tick
        self.keys = np.zeros(0, dtype=np.int64)
        self.delivered = np.zeros(0, dtype=np.int64)
        self.dropped = np.zeros(0, dtype=np.int64)

    def deliver(self, packets: Packets, p_true: np.ndarray, t: float) -> Delivery:
        """Packets broadcast at time ``t`` with the true positions ``p_true`` (n, 2)."""
        if packets.size == 0:
            z = np.zeros(0, dtype=np.intp)
            return Delivery(Inbox.empty(), z, z.copy(), np.zeros(0, dtype=bool), np.zeros(0))
        dst, pkt, d = self.route(packets.src, packets.seq, p_true, t)
        return Delivery(Inbox(packets, dst, pkt), d.src, d.dst, d.dropped, d.dist)

    def route(self, src: np.ndarray, seq: np.ndarray, p_true: np.ndarray, t: float
              ) -> tuple[np.ndarray, np.ndarray, Delivery]:
        """``deliver`` of packets known only by their senders ``src`` (q,) and sequence
        numbers ``seq`` (q,), at least one: the inbox's ``(dst, pkt)``, and the Delivery
        whose inbox holds no packets (the relay node forwards their bytes)."""
        a, b = self._in_range.pairs(p_true)
        # Candidate copies: pairs (a -> b) whose sender a broadcast this tick.
        order = np.argsort(src, kind="stable")
        srcs = src[order]
        pos = np.minimum(np.searchsorted(srcs, a), srcs.size - 1)
        sent = srcs[pos] == a
        a, b, pkt = a[sent], b[sent], order[pos[sent]]
        seq = seq[pkt]
        dvec = p_true[b] - p_true[a]
        dist = np.hypot(dvec[:, 0], dvec[:, 1])
        lost = self.loss.drop(a, b, seq, t, dist)
        self._count(a, b, lost)
        ok = ~lost
        # Receivers in id order, each receiver's packets in sender order (pairs are sorted
        # by (a, b); re-sort by (b, a)).
        keys = pair_keys(b[ok], a[ok])
        o = np.argsort(keys, kind="stable")
        return (b[ok][o].astype(np.intp), pkt[ok][o].astype(np.intp),
                Delivery(Inbox.empty(), a, b, lost, dist))

    def _count(self, src: np.ndarray, dst: np.ndarray, lost: np.ndarray) -> None:
        keys = pair_keys(src, dst)
        allk = np.union1d(self.keys, keys)
        if allk.size != self.keys.size:
            grow_d = np.zeros(allk.size, dtype=np.int64)
            grow_x = np.zeros(allk.size, dtype=np.int64)
            at = np.searchsorted(allk, self.keys)
            grow_d[at], grow_x[at] = self.delivered, self.dropped
            self.keys, self.delivered, self.dropped = allk, grow_d, grow_x
        at = np.searchsorted(self.keys, keys)
        np.add.at(self.delivered, at, (~lost).astype(np.int64))
        np.add.at(self.dropped, at, lost.astype(np.int64))

    def counts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(src, dst, delivered, dropped)`` per link seen so far, sorted by (src, dst)."""
        return (key_observer(self.keys), key_other(self.keys), self.delivered.copy(),
                self.dropped.copy())
