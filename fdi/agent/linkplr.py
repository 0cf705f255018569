"""The PLR estimate of every link of a group of robots (paper §3.3).

Each robot owns one :class:`~fdi.core.plr.PLREstimator`, so its refit queue, and with it
its estimates, do not depend on the group it runs in. :class:`GroupPLR` counts the
sequence numbers of every link of the group in one :class:`~fdi.core.seqcount.SeqCounter`,
feeds each robot's estimator its links when a window closes, and keeps a table of every
estimator's (link, estimate), so a tick reads all links' estimates in one vectorised
look-up. The table changes only when a window closes or a refit runs.
"""

from __future__ import annotations

import numpy as np

from fdi.core.keyed import align, key_observer, key_other, pair_keys
from fdi.core.plr import PLREstimator, PLRParams
from fdi.core.seqcount import SeqCounter


class GroupPLR:
    """Link PLR estimates of robots ``ids`` (sorted)."""

    def __init__(self, ids: np.ndarray, params: PLRParams) -> None:
        self.ids = ids
        self.params = params
        self.estimators = [PLREstimator(params) for _ in ids]
        # Robots of one window phase share a counter: ``aligned`` has one for all.
        self.phase = (np.asarray(ids, dtype=np.int64) % params.window_ticks
                      if params.window_phase == "robot" else np.zeros(len(ids), dtype=np.int64))
        self.members = {int(c): np.flatnonzero(self.phase == c) for c in np.unique(self.phase)}
        self.counters = {c: SeqCounter() for c in self.members}
        self._table: tuple[np.ndarray, np.ndarray] | None = None  # None: rebuild
        self._segment = np.zeros(1, dtype=np.int64)  # each robot's slice of the table

    def count(self, keys: np.ndarray, seq: np.ndarray) -> None:
        """The (link key, sequence number) of every packet that arrived this tick."""
        if len(self.counters) == 1:
            next(iter(self.counters.values())).on_packets(keys, seq)
            return
        cls = self.phase[self.ids.searchsorted(key_observer(keys))]
        for c, counter in self.counters.items():
            sel = cls == c
            counter.on_packets(keys[sel], seq[sel])

    def tick(self, k: int) -> None:
        """End of tick ``k``'s counting: close the windows that are due (robot i's at
        the ticks k > 0 with (k - phase_i) mod ``window_ticks`` = 0), and run the refits
        the other robots' estimators have queued."""
        w = self.params.window_ticks
        closed = np.zeros(len(self.estimators), dtype=bool)
        for c, counter in self.counters.items():
            if k == 0 or (k - c) % w:
                continue
            keys, sent, recv = counter.close_window()
            src = key_other(keys)
            q_keys = self.ids.searchsorted(key_observer(keys))
            members = self.members[c]
            lo = q_keys.searchsorted(members, side="left")
            hi = q_keys.searchsorted(members, side="right")
            for q, a, b in zip(members.tolist(), lo.tolist(), hi.tolist(), strict=True):
                self.estimators[q].observe(src[a:b], sent[a:b], recv[a:b])
            closed[members] = True
        changed = [q for q, est in enumerate(self.estimators)
                   if closed[q] or est.refit_pending(self.params.refit_budget)]
        if changed and self._table is not None:
            self._refresh(changed)

    def estimates(self, keys: np.ndarray) -> np.ndarray:
        """(m,) PLR estimate of each link ``keys`` (nan where its robot has none)."""
        if self._table is None:
            parts = [est.table() for est in self.estimators]
            self._segment = np.cumsum([0] + [p[0].size for p in parts])
            self._table = (
                np.concatenate([pair_keys(np.full(p[0].size, i), p[0])
                                for i, p in zip(self.ids.tolist(), parts, strict=True)]
                               + [np.zeros(0, dtype=np.int64)]),
                np.concatenate([p[1] for p in parts] + [np.zeros(0)]))
        table_keys, table_est = self._table
        idx, known = align(table_keys, keys)
        out = np.full(keys.size, np.nan)
        out[known] = table_est[idx[known]]
        return out

    def _refresh(self, robots: list[int]) -> None:
        """New estimates of ``robots`` (a window closed or a refit ran). An estimator
        only ever adds links, so a robot whose links changed has a new table size, and
        the table is then rebuilt."""
        assert self._table is not None
        table_est = self._table[1]
        for q in robots:
            _, est = self.estimators[q].table()
            a, b = self._segment[q], self._segment[q + 1]
            if est.size != b - a:
                self._table = None
                return
            table_est[a:b] = est
