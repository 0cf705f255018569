"""Link loss models and the schedules that switch between them.

Pure numpy, no I/O: :class:`NoLoss`, :class:`Bernoulli`, :class:`GilbertElliott` (a
two-state Markov chain per directed link, with :class:`GEChainCache` to make in-order
evaluation O(1) per packet) and :class:`DistanceLoss`. Each has ``drop(seed, src, dst,
seq, dist)``, ``state_loss(seed, src, dst, seq, dist)`` and ``mean_loss(dist)``, every
decision a pure function of ``(seed, src, dst, seq)`` through
:func:`fdi.core.stream.link_uniform`. :class:`LossSchedule` says which model is in force
at time ``t``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass, field
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from fdi.core.stream import check_ids, link_keys, link_uniform

FloatArray: TypeAlias = np.ndarray
BoolArray: TypeAlias = np.ndarray
IntArray: TypeAlias = np.ndarray


def _shape(*xs: ArrayLike | None) -> tuple[int, ...]:
    return np.broadcast_shapes(*(np.shape(x) for x in xs if x is not None))



def _check_prob(name: str, p: float) -> None:
    if not (isinstance(p, int | float) and 0.0 <= p <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")



def dist_array(dist: ArrayLike | None, shape: tuple[int, ...]) -> FloatArray:
    if dist is None:
        raise ValueError("DistanceLoss needs the sender-receiver distance (dist), got None")
    d = np.broadcast_to(np.asarray(dist, dtype=np.float64), shape)
    if d.size and not np.all(d >= 0.0):  # also rejects NaN
        raise ValueError("dist must be non-negative metres (no NaN)")
    return d


@runtime_checkable
class LinkLossModel(Protocol):
    """What every link loss model provides (all vectorised, all pure; docs/design.md §3.6)."""

    def drop(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> BoolArray: ...

    def state_loss(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> FloatArray: ...

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray: ...

    def spec(self) -> str: ...


@dataclass(frozen=True)
class NoLoss:
    """Every packet gets through."""

    def drop(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> BoolArray:
        """All-False array of the broadcast shape of the arguments."""
        return np.zeros(_shape(src, dst, seq, dist), dtype=bool)

    def state_loss(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> FloatArray:
        """Zero loss probability."""
        return np.zeros(_shape(src, dst, seq, dist))

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray:
        """Zero loss probability, shaped like ``dist``."""
        return np.zeros(np.shape(dist))

    def spec(self) -> str:
        """The CLI spec that parses back to this model."""
        return "none"


@dataclass(frozen=True)
class Bernoulli:
    """Independent losses with probability ``p``: drop iff ``link_uniform(stream 0) < p``."""

    p: float

    def __post_init__(self) -> None:
        _check_prob("p", self.p)

    def drop(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> BoolArray:
        """Drop decisions, a pure function of ``(seed, src, dst, seq)`` (docs/design.md §3.6)."""
        u = link_uniform(seed, src, dst, seq, 0)
        return np.broadcast_to(u < self.p, _shape(u, dist)).copy()

    def state_loss(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> FloatArray:
        """The loss probability ``p``."""
        return np.full(_shape(src, dst, seq, dist), float(self.p))

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray:
        """The loss probability ``p``, shaped like ``dist``."""
        return np.full(np.shape(dist), float(self.p))

    def spec(self) -> str:
        """The CLI spec that parses back to this model."""
        return f"bernoulli:{self.p!r}"


@dataclass(frozen=True)
class DistanceLoss:
    """Loss probability rising with distance: ``p0 + (p1 - p0) * min(dist / r, 1)**exponent``.

    ``p0`` at distance 0, ``p1`` at the communication range ``r`` (8.4 m, paper §5) and
    beyond (the relay drops out-of-range packets anyway). Drop iff
    ``link_uniform(stream 0) < p(dist)`` — a pure function of ``(seed, src, dst, seq)``
    and the geometry (docs/design.md §3.6).
    """

    p0: float
    p1: float
    exponent: float = 2.0
    r: float = 8.4

    def __post_init__(self) -> None:
        _check_prob("p0", self.p0)
        _check_prob("p1", self.p1)
        if not (isinstance(self.exponent, int | float) and 0 < self.exponent < math.inf):
            raise ValueError(f"exponent must be a positive number, got {self.exponent!r}")
        if not (isinstance(self.r, int | float) and 0 < self.r < math.inf):
            raise ValueError(f"r must be a positive distance in metres, got {self.r!r}")

    def prob(self, dist: ArrayLike) -> FloatArray:
        """Loss probability at distance ``dist`` (metres; must be >= 0)."""
        d = dist_array(dist, np.shape(dist))
        x = np.minimum(d / self.r, 1.0) ** self.exponent
        return np.clip(self.p0 + (self.p1 - self.p0) * x, 0.0, 1.0)

    def drop(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> BoolArray:
        """Drop decisions; ``dist`` is required."""
        u = link_uniform(seed, src, dst, seq, 0)
        shape = _shape(u, dist)
        return np.broadcast_to(u, shape) < self.prob(dist_array(dist, shape))

    def state_loss(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
    ) -> FloatArray:
        """The loss probability at ``dist``."""
        shape = _shape(src, dst, seq, dist)
        return self.prob(dist_array(dist, shape))

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray:
        """The loss probability at ``dist``."""
        return self.prob(dist_array(dist, np.shape(dist)))

    def spec(self) -> str:
        """The CLI spec that parses back to this model."""
        return f"distance:{self.p0!r},{self.p1!r},{self.exponent!r},{self.r!r}"


@dataclass(frozen=True)
class GilbertElliott:
    """Gilbert-Elliott bursty loss: a two-state (good/bad) Markov chain per directed link.

    ``p_gb`` = P(good -> bad) and ``p_bg`` = P(bad -> good) per packet; a packet is lost
    with probability ``loss_good`` / ``loss_bad`` in the good / bad state.

    To keep every decision a pure function of ``(seed, src, dst, seq)``
    (docs/design.md §3.6) the chain is *defined* by counter draws: with
    ``v_s = link_uniform(seed, src, dst, s, 1)``,
    the state at seq 0 is bad iff ``v_0 < pi_bad`` (the stationary distribution), and at
    seq ``s > 0`` a good link turns bad iff ``v_s < p_gb`` and a bad link turns good iff
    ``v_s < p_bg``. Packet ``seq`` is dropped iff
    ``link_uniform(seed, src, dst, seq, 0) < loss(state_seq)``.

    The state at ``seq`` thus depends on the draws at seqs ``0..seq``; :class:`GEChainCache`
    remembers each link's last state so advancing one seq per tick is O(1). Pass one as
    ``cache=`` (a throw-away one is used otherwise: correct, but O(seq)).
    """

    p_gb: float
    p_bg: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        _check_prob("p_gb", self.p_gb)
        _check_prob("p_bg", self.p_bg)
        _check_prob("loss_good", self.loss_good)
        _check_prob("loss_bad", self.loss_bad)
        if self.p_gb + self.p_bg <= 0.0:
            raise ValueError(
                "p_gb and p_bg cannot both be 0 (the chain would never move and has no "
                "stationary distribution)"
            )

    @property
    def pi_bad(self) -> float:
        """Stationary probability of the bad state, ``p_gb / (p_gb + p_bg)``."""
        return self.p_gb / (self.p_gb + self.p_bg)

    @property
    def mean_bad_burst(self) -> float:
        """Mean number of consecutive packets spent in the bad state, ``1 / p_bg``."""
        return math.inf if self.p_bg == 0 else 1.0 / self.p_bg

    @property
    def mean_good_burst(self) -> float:
        """Mean number of consecutive packets spent in the good state, ``1 / p_gb``."""
        return math.inf if self.p_gb == 0 else 1.0 / self.p_gb

    def _cache(self, seed: int, cache: GEChainCache | None) -> GEChainCache:
        if cache is None:
            return GEChainCache(self, seed)
        if cache.model != self or cache.seed != int(seed):
            raise ValueError(
                f"GEChainCache is for {cache.model} with seed {cache.seed}, "
                f"not {self} with seed {seed}"
            )
        return cache

    def is_bad(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        cache: GEChainCache | None = None,
    ) -> BoolArray:
        """The chain's state (True = bad) at ``seq`` on each link ``src -> dst``."""
        return self._cache(seed, cache).is_bad(src, dst, seq)

    def drop(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
        cache: GEChainCache | None = None,
    ) -> BoolArray:
        """Drop decisions, a pure function of ``(seed, src, dst, seq)`` (docs/design.md §3.6)."""
        bad = self.is_bad(seed, src, dst, seq, cache)
        u = link_uniform(seed, src, dst, seq, 0)
        out = u < np.where(bad, self.loss_bad, self.loss_good)
        return np.broadcast_to(out, _shape(out, dist)).copy()

    def state_loss(
        self,
        seed: int,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        dist: ArrayLike | None = None,
        cache: GEChainCache | None = None,
    ) -> FloatArray:
        """Loss probability of the link's current state at ``seq`` (the "true loss")."""
        bad = self.is_bad(seed, src, dst, seq, cache)
        out = np.where(bad, float(self.loss_bad), float(self.loss_good))
        return np.broadcast_to(out, _shape(out, dist)).copy()

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray:
        """Long-run loss, ``pi_bad * loss_bad + pi_good * loss_good``, shaped like ``dist``."""
        pb = self.pi_bad
        return np.full(np.shape(dist), pb * self.loss_bad + (1.0 - pb) * self.loss_good)

    def spec(self) -> str:
        """The CLI spec that parses back to this model."""
        return f"ge:{self.p_gb!r},{self.p_bg!r},{self.loss_good!r},{self.loss_bad!r}"


_CHUNK = 1 << 20  # max elements per vectorised block when recomputing chain segments


class GEChainCache:
    """Per-link memo of a :class:`GilbertElliott` chain: the last evaluated (seq, state).

    Bound to one model and one seed. Results never depend on the cache's contents (it
    only saves work), so they are the same in order, out of order or from a fresh cache
    (docs/design.md §3.6). For each distinct link in a call the chain is advanced from the
    cached seq when every queried seq is at or after it, and recomputed from seq 0 otherwise;
    the skipped seqs are evaluated vectorised across links and seqs (the two-state step
    maps are composed with cumulative sums, no Python loop per packet), so advancing one
    seq per tick costs O(1) per link and a jump of ``m`` seqs costs O(m). The cache keeps
    the furthest seq evaluated per link.
    """

    def __init__(self, model: GilbertElliott, seed: int) -> None:
        if not isinstance(model, GilbertElliott):
            raise TypeError(f"GEChainCache needs a GilbertElliott model, got {model!r}")
        self.model = model
        self.seed = int(seed)
        self._keys = np.zeros(0, dtype=np.uint64)  # sorted link keys
        self._seq = np.zeros(0, dtype=np.int64)
        self._state = np.zeros(0, dtype=bool)

    def __len__(self) -> int:
        return int(self._keys.size)

    def clear(self) -> None:
        """Forget every link (results are unaffected)."""
        self._keys = np.zeros(0, dtype=np.uint64)
        self._seq = np.zeros(0, dtype=np.int64)
        self._state = np.zeros(0, dtype=bool)

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.searchsorted(self._keys, keys)
        found = pos < self._keys.size
        found[found] = self._keys[pos[found]] == keys[found]
        return pos, found

    def lookup(self, src: ArrayLike, dst: ArrayLike) -> tuple[IntArray, BoolArray]:
        """Last cached ``(seq, is_bad)`` per link; seq is -1 (and state False) if unseen."""
        s, d = np.broadcast_arrays(check_ids("src", src), check_ids("dst", dst))
        keys = link_keys(s.ravel(), d.ravel())
        pos, found = self._find(keys)
        seq = np.full(keys.shape, -1, dtype=np.int64)
        state = np.zeros(keys.shape, dtype=bool)
        seq[found] = self._seq[pos[found]]
        state[found] = self._state[pos[found]]
        return seq.reshape(s.shape), state.reshape(s.shape)

    def _store(self, keys: np.ndarray, seq: np.ndarray, state: np.ndarray) -> None:
        """Record (seq, state) for unique ``keys``, keeping the furthest seq per link."""
        pos, found = self._find(keys)
        fp = pos[found]
        newer = seq[found] >= self._seq[fp]
        self._seq[fp[newer]] = seq[found][newer]
        self._state[fp[newer]] = state[found][newer]
        if not found.all():
            k = np.concatenate([self._keys, keys[~found]])
            order = np.argsort(k, kind="stable")
            self._keys = k[order]
            self._seq = np.concatenate([self._seq, seq[~found]])[order]
            self._state = np.concatenate([self._state, state[~found]])[order]

    def is_bad(self, src: ArrayLike, dst: ArrayLike, seq: ArrayLike) -> BoolArray:
        """Chain state (True = bad) at ``seq`` on each link; arguments broadcast."""
        s, d, q = np.broadcast_arrays(check_ids("src", src), check_ids("dst", dst),
                                      check_ids("seq", seq))
        shape = s.shape
        s, d, q = s.ravel(), d.ravel(), q.ravel()
        if q.size == 0:
            return np.zeros(shape, dtype=bool)
        ukeys, inv = np.unique(link_keys(s, d), return_inverse=True)
        inv = inv.ravel()
        n = ukeys.size
        qmin = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
        qmax = np.full(n, -1, dtype=np.int64)
        np.minimum.at(qmin, inv, q)
        np.maximum.at(qmax, inv, q)

        pos, found = self._find(ukeys)
        cseq = np.full(n, -1, dtype=np.int64)
        cstate = np.zeros(n, dtype=bool)
        cseq[found] = self._seq[pos[found]]
        cstate[found] = self._state[pos[found]]
        usable = found & (cseq <= qmin)
        base = np.where(usable, cseq, -1)  # -1: nothing known, seq 0 draws the start
        carry = np.where(usable, cstate, False)

        out = np.zeros(q.size, dtype=bool)
        off = q - base[inv]  # >= 0; 0 only when the query is exactly the cached seq
        at_base = off == 0
        out[at_base] = carry[inv[at_base]]

        lsrc = (ukeys >> np.uint64(32)).astype(np.int64)
        ldst = (ukeys & np.uint64(0xFFFFFFFF)).astype(np.int64)
        span = qmax - base  # offsets 1..span[i] needed for link i
        total = int(span.max())
        order = np.argsort(off, kind="stable")
        off_sorted = off[order]
        m = self.model
        pi_bad = m.pi_bad
        rows = np.arange(n)[:, None]
        step = max(1, _CHUNK // n)
        c = 1
        while c <= total:
            k = min(total - c + 1, step)
            seqs = base[:, None] + np.arange(c, c + k, dtype=np.int64)[None, :]
            valid = seqs <= qmax[:, None]
            v = link_uniform(self.seed, lsrc[:, None], ldst[:, None], seqs, 1)
            nxt_if_good = v < m.p_gb  # next state is bad, coming from good
            nxt_if_bad = v >= m.p_bg  # next state is bad, coming from bad
            first = seqs == 0
            is_const = ((nxt_if_good == nxt_if_bad) | first) & valid
            const_val = np.where(first, v < pi_bad, nxt_if_good)
            is_swap = nxt_if_good & ~nxt_if_bad & ~first & valid
            # Compose the step maps: the state at j is the value of the last constant map at
            # or before j, flipped once per swap after it (or the carry-in, if none).
            j = np.arange(k)
            last = np.maximum.accumulate(np.where(is_const, j, -1), axis=1)
            swaps = np.cumsum(is_swap, axis=1, dtype=np.int64)
            lc = np.maximum(last, 0)
            from_const = const_val[rows, lc] ^ ((swaps - swaps[rows, lc]) & 1).astype(bool)
            from_carry = carry[:, None] ^ (swaps & 1).astype(bool)
            traj = np.where(last >= 0, from_const, from_carry)
            lo, hi = np.searchsorted(off_sorted, [c, c + k])
            sel = order[lo:hi]
            out[sel] = traj[inv[sel], off[sel] - c]
            carry = traj[:, -1]
            c += k
        self._store(ukeys, qmax, carry)
        return out.reshape(shape)


_MODEL_TYPES = (NoLoss, Bernoulli, GilbertElliott, DistanceLoss)


@dataclass(frozen=True)
class LossSchedule:
    """Which link model is in force when: an ordered list of ``(start_s, model)``.

    At time ``t`` the entry with the greatest ``start_s <= t`` applies; before the first
    entry's start there is no loss (so ``--loss bernoulli:0.7@3`` means none until 3 s,
    then 70 %). Entries are sorted by start on construction; two entries may not share a
    start. An empty schedule never drops.
    """

    entries: tuple[tuple[float, LinkLossModel], ...] = ()
    _starts: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        checked: list[tuple[float, LinkLossModel]] = []
        for entry in self.entries:
            try:
                start, model = entry
            except (TypeError, ValueError):
                raise ValueError(
                    f"schedule entries must be (start_s, model) pairs, got {entry!r}"
                ) from None
            if not (isinstance(start, int | float) and 0.0 <= start < math.inf):
                raise ValueError(f"schedule start must be a finite time >= 0 s, got {start!r}")
            if not isinstance(model, _MODEL_TYPES):
                raise TypeError(f"not a loss model: {model!r}")
            checked.append((float(start), model))
        checked.sort(key=lambda e: e[0])
        starts = tuple(s for s, _ in checked)
        for a, b in itertools.pairwise(starts):
            if a == b:
                raise ValueError(f"two loss schedule entries start at {a:g} s")
        object.__setattr__(self, "entries", tuple(checked))
        object.__setattr__(self, "_starts", starts)

    @classmethod
    def constant(cls, model: LinkLossModel) -> LossSchedule:
        """One model in force from t = 0."""
        return cls(((0.0, model),))

    def model_at(self, t: float) -> LinkLossModel:
        """The model in force at time ``t`` (seconds); :class:`NoLoss` before the first."""
        i = bisect.bisect_right(self._starts, float(t))
        return NoLoss() if i == 0 else self.entries[i - 1][1]

    def specs(self) -> list[str]:
        """CLI specs (``MODEL:ARGS@START``) that :func:`parse_loss_specs` turns back into this."""
        return [f"{m.spec()}@{s!r}" for s, m in self.entries]

    def __len__(self) -> int:
        return len(self.entries)
