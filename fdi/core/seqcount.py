"""Sequence counting per link: how many packets were sent and received (paper §3.3).

A receiver learns how many packets a sender transmitted from the advance of its sequence
numbers. :class:`SeqCounter` turns the (link, seq) pairs that reached a group of robots
into one ``(sent, received)`` pair per link and window, the PLR sample
``x(t) = 1 - received / sent`` that :class:`fdi.core.plr.PLREstimator` consumes.
"""

from __future__ import annotations

import numpy as np

from fdi.core.kernels import SMALL_ROWS, compiled
from fdi.core.keyed import increasing

IntArray = np.ndarray


class SeqCounter:
    """Per-link (sent, received) counts per window from sequence numbers (paper §3.3).

    Each sender numbers its packets with consecutive integers (no wrap-around). Call
    :meth:`on_packets` once per tick with the (key, seq) pairs that arrived that tick (empty
    arrays if none), and :meth:`close_window` every ``window_ticks`` ticks.

    Per link, ``sent`` of a window = highest seq seen by its end - highest seq seen by the
    end of the previous window, and ``received`` = distinct seqs in that range received in
    the window. Duplicates and late packets (seq at or below the previous window's
    highest) are ignored; a gap spanning windows is charged to the window in which the
    sender is next heard. The first packet of a new link counts as its first send (losses
    before it cannot be known).

    A link heard before but silent for a whole window cannot reveal what it sent. With
    ``silent_rate`` (packets a live sender sends per tick, 1.0 in this project) such a
    window reports ``sent = round(silent_rate * ticks)``, ``received = 0``, so a crashed or
    out-of-range sender shows as PLR 1 instead of freezing its last estimate; when the
    sender is heard again the sends already charged are deducted. ``silent_rate=None``
    reports ``sent = 0`` (no information) instead.

    Every link of a group of robots is kept in arrays, keyed by any distinct int64 per
    link (the agents use ``pair_keys(robot, sender)``): per link, base, top, debt and the
    distinct seqs received this window, one row of ``got`` (a window holds at most one
    packet per link per tick after the agent's de-duplication; rows grow if ever
    needed). Several packets of one link in a call are taken in order.
    """

    def __init__(self, silent_rate: float | None = 1.0, capacity: int = 32) -> None:
        self.silent_rate = silent_rate
        self.keys = np.zeros(0, dtype=np.int64)
        self._base = np.zeros(0, dtype=np.int64)
        self._top = np.zeros(0, dtype=np.int64)
        self._debt = np.zeros(0, dtype=np.int64)
        self._got = np.zeros((0, capacity), dtype=np.int64)
        self._n_got = np.zeros(0, dtype=np.int64)
        self._ticks = 0

    def on_packets(self, keys: IntArray, seqs: IntArray) -> None:
        ks = np.asarray(keys, dtype=np.int64).reshape(-1)
        ss = np.asarray(seqs, dtype=np.int64).reshape(-1)
        if ks.size != ss.size:
            raise ValueError("keys and seqs must have the same length")
        self._ticks += 1
        if ks.size == 0:
            return
        if increasing(ks):  # one packet per link, in link order: the agents' case
            self._take(ks, ss)
            return
        # k-th packet of each link in this call, in the call's order
        order = np.argsort(ks, kind="stable")
        sk = ks[order]
        first = np.ones(sk.size, dtype=bool)
        first[1:] = sk[1:] != sk[:-1]
        if first.all():  # one packet per link
            self._take(ks, ss)
            return
        start = np.maximum.accumulate(np.where(first, np.arange(sk.size), 0))
        rank = np.empty(ks.size, dtype=np.int64)
        rank[order] = np.arange(sk.size) - start
        for r in range(int(rank.max()) + 1):
            sel = rank == r
            self._take(ks[sel], ss[sel])

    def _take(self, ks: IntArray, ss: IntArray) -> None:
        """Packets of distinct links."""
        if (compiled is not None and self.keys.size > 0 and ks.size <= SMALL_ROWS
                and compiled.seq_take(self.keys, self._base, self._top, self._got,
                                      self._n_got, ks, ss)):
            return
        at = self.keys.searchsorted(ks)
        new = (at >= self.keys.size) | (self.keys[np.minimum(at, self.keys.size - 1)] != ks) \
            if self.keys.size else np.ones(ks.size, dtype=bool)
        if np.count_nonzero(new) > 0:
            # a link's first packet counts as its first send: base = top = seq - 1
            nk = ks[new]
            order = np.argsort(nk)
            nk, q0 = nk[order], ss[new][order] - 1
            pos = self.keys.searchsorted(nk)
            self.keys = np.insert(self.keys, pos, nk)
            self._base = np.insert(self._base, pos, q0)
            self._top = np.insert(self._top, pos, q0)
            self._debt = np.insert(self._debt, pos, 0)
            self._n_got = np.insert(self._n_got, pos, 0)
            self._got = np.insert(self._got, pos, 0, axis=0)
            at = self.keys.searchsorted(ks)
        live = ss > self._base[at]  # late or duplicate of an accounted seq: ignored
        at, q = at[live], ss[live]
        if at.size == 0:
            return
        # Only a seq at or below the link's top can have been received already.
        seen = np.zeros(at.size, dtype=bool)
        old = (q <= self._top[at]).nonzero()[0]
        if old.size:
            cols = np.arange(self._got.shape[1])
            o_at = at[old]
            seen[old] = ((self._got[o_at] == q[old, None])
                         & (cols < self._n_got[o_at][:, None])).any(axis=1)
        add_at, add_q = at[~seen], q[~seen]
        if add_at.size and int(self._n_got[add_at].max()) >= self._got.shape[1]:
            grow = self._got.shape[1]
            self._got = np.concatenate([self._got, np.zeros_like(self._got[:, :grow])], axis=1)
        self._got[add_at, self._n_got[add_at]] = add_q
        self._n_got[add_at] += 1
        self._top[at] = np.maximum(self._top[at], q)

    def close_window(self) -> tuple[IntArray, IntArray, IntArray]:
        """End the window: (keys sorted, sent, received) for every link heard so far."""
        heard = self._n_got > 0
        recv = np.where(heard, self._n_got, 0)
        sent = np.where(heard, np.maximum(self._top - self._base - self._debt, self._n_got), 0)
        self._debt[heard] = 0
        self._base[heard] = self._top[heard]
        self._n_got[heard] = 0
        if self.silent_rate is not None:
            charged = round(self.silent_rate * self._ticks)
            sent[~heard] = charged
            self._debt[~heard] += charged
        self._ticks = 0
        return self.keys.copy(), sent, recv

    def drop(self, keys: IntArray) -> None:
        """Forget these links; unknown keys are ignored."""
        keep = ~np.isin(self.keys, np.asarray(keys, dtype=np.int64).reshape(-1))
        self.keys, self._base, self._top = self.keys[keep], self._base[keep], self._top[keep]
        self._debt, self._n_got, self._got = self._debt[keep], self._n_got[keep], self._got[keep]
