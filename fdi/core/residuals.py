"""Residual evaluation over a sliding window (paper eqs. 8-12).

Each monitored link (observer i, neighbour j) gets residual vectors
``r_j(k) = u'_j(k) - u^m_j(k)`` (eq. 8) at the ticks where they can be formed. Two
evaluations of the last ``window`` ticks are kept:

- ``energy`` — eq. (9) read literally, the RMS of ``||r||`` over the window (m/s^2).
- ``mean`` — the norm of the windowed mean of the residual *vector* (m/s^2).

Both are kept for every link; the detector's ``combined`` evaluation (the default)
alarms when either exceeds its own threshold, and ``fdi calibrate`` prints both side by
side. What each sees and misses: docs/design.md §5.1.

Windows slide in ticks, not samples: a tick without a sample (a lost packet, a robot just
seen) leaves a hole, and an evaluation is only valid once at least ``min_fill`` of the
window holds samples. Holes never create residuals. One evaluation needs no fill:
``energy_tau``, eq. (9) as written, ``sqrt(sum ||r||^2 / tau)`` over the whole window with
its holes counting zero. It is a lower bound on the energy of every way the holes could
have been filled, and at most the ``energy`` evaluation of the same samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from fdi.core.flocking import finite_rows, sq_norm
from fdi.core.kernels import SMALL_ROWS, compiled
from fdi.core.keyed import align, contains, same_keys

EVALUATIONS = ("mean", "energy")
ENERGY_TAU = "energy_tau"
_CODES = {"mean": 0, "energy": 1, ENERGY_TAU: 2}  # the kernel's evaluation codes


@dataclass(frozen=True)
class WindowParams:
    """A sliding evaluation window of the residual (eq. 9).

    Attributes
    ----------
    window : int
        Length tau of eq. (9) (ticks).
    min_fill : float
        Fraction of the window that must hold residuals before it is evaluated.
    """

    window: int = 50
    min_fill: float = 0.5

    def __post_init__(self) -> None:
        if self.window < 1 or not (0 < self.min_fill <= 1):
            raise ValueError("window must be >= 1 and min_fill in (0, 1]")

    @property
    def min_count(self) -> int:
        return max(1, int(np.ceil(self.min_fill * self.window)))


def _code(evaluation: str) -> int:
    """The kernel's code of ``evaluation`` (ValueError for an unknown one)."""
    if evaluation not in _CODES:
        raise ValueError(f"unknown evaluation {evaluation!r}; one of {EVALUATIONS}")
    return _CODES[evaluation]


@lru_cache(maxsize=16)
def _codes(evaluations: tuple[str, ...]) -> np.ndarray:
    """The kernel's codes of ``evaluations``, formed once per tuple."""
    codes = np.array([_code(e) for e in evaluations], dtype=np.int64)
    codes.flags.writeable = False
    return codes


class WindowBank:
    """Sliding windows of residual vectors for a changing set of links (sorted keys)."""

    def __init__(self, params: WindowParams) -> None:
        self.params = params
        W = params.window
        self.keys = np.zeros(0, dtype=np.int64)
        self.buf = np.zeros((0, W, 2))
        self.has = np.zeros((0, W), dtype=bool)
        self.sum = np.zeros((0, 2))
        self.sumsq = np.zeros(0)
        self.count = np.zeros(0, dtype=np.int64)

    def align(self, keys: np.ndarray) -> None:
        """Carry state over to ``keys`` (sorted); new links start empty."""
        if same_keys(keys, self.keys):
            return
        idx, known = align(self.keys, keys)
        W = self.params.window
        m = keys.size
        if self.keys.size:
            buf, has = self.buf[idx], self.has[idx]
            s, sq, c = self.sum[idx], self.sumsq[idx], self.count[idx]
            buf[~known] = 0.0
            has[~known] = False
            s[~known] = 0.0
            sq[~known] = 0.0
            c[~known] = 0
        else:
            buf, has = np.zeros((m, W, 2)), np.zeros((m, W), dtype=bool)
            s, sq, c = np.zeros((m, 2)), np.zeros(m), np.zeros(m, dtype=np.int64)
        self.keys, self.buf, self.has = keys, buf, has
        self.sum, self.sumsq, self.count = s, sq, c

    def push(self, sample_tick: int, present: np.ndarray, r: np.ndarray) -> None:
        """Slide every window to ``sample_tick``: rows with ``present`` store ``r``,
        the others a hole. Call once per tick, for ticks in increasing order."""
        slot = sample_tick % self.params.window
        if compiled is not None and self.keys.size <= SMALL_ROWS:
            compiled.window_push(self.buf, self.has, self.sum, self.sumsq, self.count, slot,
                                 present, r)
            return
        old = self.has[:, slot]
        oldv = self.buf[:, slot]  # +0.0 in a hole, so it can be taken off as it is
        self.sum -= oldv
        self.sumsq -= sq_norm(oldv)
        self.count -= old
        r = np.where(present[:, None], r, 0.0)
        self.buf[:, slot] = r
        self.has[:, slot] = present
        self.sum += r
        self.sumsq += sq_norm(r)
        self.count += present
        # Running sums drift by rounding; an empty window is exactly zero.
        empty = self.count == 0
        if np.count_nonzero(empty):
            self.sum[empty] = 0.0
            self.sumsq[empty] = 0.0

    def clear(self, rows: np.ndarray) -> None:
        """Empty the windows of ``rows`` (their samples are known to be unreliable)."""
        self.buf[rows] = 0.0
        self.has[rows] = False
        self.sum[rows] = 0.0
        self.sumsq[rows] = 0.0
        self.count[rows] = 0

    def evaluate(self, evaluation: str) -> tuple[np.ndarray, np.ndarray]:
        """``(J, valid)`` per link for ``mean`` or ``energy`` (eq. 9), or ``energy_tau``
        (eq. 9 over the whole window tau, valid from the first sample)."""
        return self._evaluations((evaluation,), self.count, self.sum, self.sumsq)[0]

    def evaluate_at(self, rows: np.ndarray, evaluations: Sequence[str]
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`evaluate` of each of ``evaluations`` on the links ``rows`` only (the
        window sums are gathered once)."""
        count, s, sumsq = self.count.take(rows), self.sum.take(rows, axis=0), self.sumsq.take(rows)
        return self._evaluations(evaluations, count, s, sumsq)

    def evaluate_known(self, rows: np.ndarray, known: np.ndarray, evaluations: Sequence[str]
                       ) -> np.ndarray:
        """(len(evaluations), links): each of ``evaluations`` per link, that of window
        ``rows[l]`` where ``known[l]`` and valid, -1 elsewhere (``rows, known`` as
        :func:`~fdi.core.keyed.align` gives them)."""
        out = np.empty((len(evaluations), rows.size))
        if compiled is not None and rows.size <= SMALL_ROWS:
            compiled.window_evaluate(self.count, self.sum, self.sumsq, rows, known,
                                     _codes(tuple(evaluations)), out,
                                     float(self.params.window), self.params.min_count)
            return out
        last, mask = None, known
        for e, (j, valid) in enumerate(self.evaluate_at(rows, evaluations)):
            if valid is not last:  # mean and energy share one mask
                last, mask = valid, known & valid
            out[e] = np.where(mask, j, -1.0)
        return out


    def _evaluations(self, evaluations: Sequence[str], count: np.ndarray, s: np.ndarray,
                     sumsq: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each of ``evaluations`` from the window sums, the terms they share formed
        once."""
        out = []
        energy = valid = c = None
        for evaluation in evaluations:
            _code(evaluation)
            if energy is None and evaluation != "mean":
                energy = np.maximum(sumsq, 0.0)
            if evaluation == ENERGY_TAU:
                tau_valid = count > 0
                J = np.sqrt(energy / self.params.window)
                out.append((np.where(tau_valid, J, 0.0), tau_valid))
                continue
            if valid is None:
                valid = count >= self.params.min_count
                c = np.maximum(count, 1)
            J = np.hypot(s[:, 0], s[:, 1]) / c if evaluation == "mean" else np.sqrt(energy / c)
            out.append((np.where(valid, J, 0.0), valid))
        return out


class ConsecutiveResidual:
    """Eq. (8) from consecutive states: r_j(k) = u'_j(a) - (v_j(k+1) - v_j(k)) / T, where
    a is the tick of the command j's actuator applied in the step k -> k+1: k when on
    time, an older tick when it held a command after a missed deadline (docs/design.md
    §3.7).

    Per link it keeps the last (tick, v_j) it was given and the model inputs u'_j of its
    last ``depth`` ticks. When the next call brings the same link at the very next tick,
    it yields the residual of the earlier tick, with the model input of tick a if that
    is still held; any gap (a lost packet, a track just started, a held command older
    than ``depth`` ticks or never received) only restarts the pair, so gaps never create
    residuals. Links not refreshed for ``horizon`` ticks are forgotten.
    """

    def __init__(self, dt: float, horizon: int = 100, depth: int = 1) -> None:
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.dt = dt
        self.horizon = horizon
        self.depth = depth
        self.keys = np.zeros(0, dtype=np.int64)
        self.tick = np.zeros(0, dtype=np.int64)
        self.v = np.zeros((0, 2))
        self.u = np.zeros((0, depth, 2))  # model input of tick t in slot t % depth
        self.u_tick = np.zeros((0, depth), dtype=np.int64)  # the tick in each slot

    def update(self, keys: np.ndarray, tick: int, v: np.ndarray, u_model: np.ndarray,
               applied: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """States of tick ``tick`` for ``keys`` (sorted, unique), and per key the tick of
        the command applied in the step ``tick - 1 -> tick`` (``None``: ``tick - 1``
        everywhere). Returns ``(present, r)`` over the links kept afterwards
        (``self.keys``): a residual of tick ``tick - 1`` where that link had its state of
        ``tick - 1`` and still holds the model input of the applied tick."""
        D = self.depth
        m = keys.size
        a = (np.full(m, tick - 1, dtype=np.int64) if applied is None
             else np.asarray(applied, dtype=np.int64))
        slot = a % D
        if self._unchanged(keys):
            # The links of the last call, in its order: no gather, no merge.
            if compiled is not None and m <= SMALL_ROWS:
                return self._step_compiled(tick, v, u_model, applied)
            rows = np.arange(m)
            held = ((self.tick == tick - 1) & (a >= 0) & (self.u_tick[rows, slot] == a))
            r = np.where(held[:, None], self.u[rows, slot] - (v - self.v) / self.dt, 0.0)
            self.u[:, tick % D] = u_model
            self.u_tick[:, tick % D] = tick
            self.tick = np.full(m, tick, dtype=np.int64)
            self.v = np.array(v, dtype=np.float64)
            return self._holes(held, r)
        idx, known = align(self.keys, keys)
        if self.keys.size:
            consecutive = known & (self.tick[idx] == tick - 1)
            held = consecutive & (a >= 0) & (self.u_tick[idx, slot] == a)
            r_new = np.where(held[:, None],
                             self.u[idx, slot] - (v - self.v[idx]) / self.dt, 0.0)
            hist_u = self.u[idx]  # an unknown link's rows are marked empty below
            hist_t = np.where(known[:, None], self.u_tick[idx], -1)
        else:
            held = known
            r_new = np.zeros((m, 2))
            hist_u = np.zeros((m, D, 2))
            hist_t = np.full((m, D), -1, dtype=np.int64)
        hist_u[:, tick % D] = u_model
        hist_t[:, tick % D] = tick
        return self._holes(*self._merge(keys, tick, v, hist_u, hist_t, held, r_new))

    def _step_compiled(self, tick: int, v: np.ndarray, u_model: np.ndarray,
                       applied: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` on the links of the last call in the compiled kernel
        (``fdi.core._kernels.residual_step``): the same operations in the same order."""
        m = self.keys.size
        present, r = np.empty(m, dtype=bool), np.empty((m, 2))
        compiled.residual_step(self.tick, self.v, self.u, self.u_tick,
                               None if applied is None else np.asarray(applied, dtype=np.int64),
                               v, u_model, present, r, (tick, self.dt))
        return present, r

    @staticmethod
    def _holes(present: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A model input given as NaN means "not reconstructible at that tick": a hole."""
        ok = finite_rows(r)
        return present & ok, np.where(ok[:, None], r, 0.0)

    def _unchanged(self, keys: np.ndarray) -> bool:
        """Whether ``keys`` are the links kept now (then ``update`` merges nothing)."""
        return same_keys(keys, self.keys)

    def _merge(self, keys: np.ndarray, tick: int, v: np.ndarray, hist_u: np.ndarray,
               hist_t: np.ndarray, held: np.ndarray, r_new: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Refreshed links take the new state, the others keep theirs until older than
        ``horizon``; returns ``(present, r)`` over the merged links."""
        m = keys.size
        stale_keep = ~contains(keys, self.keys) & (tick - self.tick <= self.horizon)
        all_keys = np.concatenate([self.keys[stale_keep], keys])
        order = np.argsort(all_keys, kind="stable")
        self.keys = all_keys[order]
        n_old = int(np.count_nonzero(stale_keep))
        self.tick = np.concatenate([self.tick[stale_keep],
                                    np.full(m, tick, dtype=np.int64)])[order]
        self.v = np.concatenate([self.v[stale_keep], v])[order]
        self.u = np.concatenate([self.u[stale_keep], hist_u])[order]
        self.u_tick = np.concatenate([self.u_tick[stale_keep], hist_t])[order]
        present = np.concatenate([np.zeros(n_old, dtype=bool), held])[order]
        r = np.concatenate([np.zeros((n_old, 2)), r_new])[order]
        return present, r
