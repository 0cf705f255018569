"""Packet-loss models for the network emulator (DESIGN.md §3, §6).

Pure numpy, no I/O. The one rule everything here obeys is DESIGN.md §3: *a loss decision
is a pure function of* ``(seed, src, dst, seq)``. Nothing draws from a stateful generator;
every random number is a counter-based draw :func:`link_uniform` — an integer hash of the
counters — so ``fdi sim`` and the multi-process emulator drop exactly the same packets for
a given seed, whatever order or timing the packets are looked at in.

Layers, bottom up:

- :func:`link_uniform` — the counter-based uniform draw in ``[0, 1)``.
- Link models (frozen dataclasses): :class:`NoLoss`, :class:`Bernoulli`,
  :class:`GilbertElliott` (two-state Markov chain per directed link, with
  :class:`GEChainCache` to make in-order evaluation O(1) per packet) and
  :class:`DistanceLoss`. Each has ``drop(seed, src, dst, seq, dist)``,
  ``state_loss(seed, src, dst, seq, dist)`` and ``mean_loss(dist)``.
- :class:`LossSchedule` — which model is in force at time ``t`` (none before the first
  entry's start).
- :class:`LossModel` — a default schedule, per-directed-link override schedules and a seed:
  what the relay and the in-process simulator call.
- Parsing of the CLI / scenario-file grammar ``MODEL[:ARGS][@START_S]``
  (:func:`parse_loss_spec`, :func:`parse_loss_specs`, :func:`parse_link_key`,
  :func:`parse_link_overrides`).

Streams: stream 0 is the per-packet loss draw (shared by all models, so e.g. raising a
Bernoulli ``p`` only ever adds drops); stream 1 drives the Gilbert-Elliott transitions.
"""

from __future__ import annotations

import bisect
import itertools
import math
import operator
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeAlias, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

FloatArray: TypeAlias = np.ndarray
BoolArray: TypeAlias = np.ndarray
IntArray: TypeAlias = np.ndarray

__all__ = [
    "GRAMMAR",
    "Bernoulli",
    "DistanceLoss",
    "GEChainCache",
    "GilbertElliott",
    "LinkLossModel",
    "LossModel",
    "LossSchedule",
    "NoLoss",
    "format_link_key",
    "link_uniform",
    "parse_link_key",
    "parse_link_overrides",
    "parse_loss_spec",
    "parse_loss_specs",
]

# --------------------------------------------------------------------------------------
# Counter-based randomness
# --------------------------------------------------------------------------------------

_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_MIX1 = _U64(0xBF58476D1CE4E5B9)
_MIX2 = _U64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = _U64(30), _U64(27), _U64(31), _U64(11)
_TWO_M53 = 2.0**-53
_MASK64 = (1 << 64) - 1
_MAX_ID = 1 << 32  # robot ids must fit in 32 bits (link keys pack src and dst in a uint64)


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """The splitmix64 output function (Steele, Lea & Flood 2014) on uint64, wrapping."""
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


def _as_u64(name: str, x: ArrayLike) -> np.ndarray:
    """Integer array -> uint64 bit pattern (two's complement for negatives)."""
    a = np.asarray(x)
    if a.dtype.kind == "u":
        return a.astype(np.uint64)
    if a.dtype.kind == "i":
        return a.astype(np.int64).view(np.uint64)
    raise TypeError(f"{name} must be an integer or integer array, got dtype {a.dtype}")


def _seed_u64(seed: int) -> np.uint64:
    try:
        s = operator.index(seed)
    except TypeError:
        raise TypeError(f"seed must be an integer, got {seed!r}") from None
    return _U64(s & _MASK64)


def link_uniform(
    seed: int, src: ArrayLike, dst: ArrayLike, seq: ArrayLike, stream: int = 0
) -> FloatArray:
    """Counter-based uniform draws in ``[0, 1)`` (DESIGN.md §3).

    The value is a pure function of ``(seed, src, dst, seq, stream)``: a chain of splitmix64
    mixes, ``h = mix(seed); h = mix(h ^ src); h = mix(h ^ dst); h = mix(h ^ seq);
    h = mix(h ^ stream)``, in wrapping uint64 arithmetic, whose top 53 bits become the
    float. Each mix is a bijection, so two counter tuples differing in one field never
    share the intermediate hash. ``src``, ``dst`` and ``seq`` are integer scalars or arrays
    and broadcast against each other; the result has the broadcast shape (0-d for all
    scalars) and the same element values whatever the shape of the call.
    """
    s = _as_u64("src", src)
    d = _as_u64("dst", dst)
    q = _as_u64("seq", seq)
    st = _U64(int(stream) & _MASK64)
    shape = np.broadcast_shapes(s.shape, d.shape, q.shape)
    with np.errstate(over="ignore"):
        # Same values as mixing the fully broadcast arrays, but each stage only runs over
        # the shape its inputs broadcast to (e.g. the per-link prefix of a links x seqs
        # grid is computed once per link).
        h = _splitmix64(np.asarray(_seed_u64(seed), dtype=np.uint64))
        h = _splitmix64(h ^ s)
        h = _splitmix64(h ^ d)
        h = _splitmix64(h ^ q)
        h = _splitmix64(h ^ st)
        out = (h >> _S11).astype(np.float64) * _TWO_M53
    return np.broadcast_to(np.asarray(out, dtype=np.float64), shape).copy()


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def _shape(*xs: ArrayLike | None) -> tuple[int, ...]:
    return np.broadcast_shapes(*(np.shape(x) for x in xs if x is not None))


def _check_prob(name: str, p: float) -> None:
    if not (isinstance(p, int | float) and 0.0 <= p <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")


def _ids(name: str, x: ArrayLike) -> IntArray:
    """Validate robot ids (or sequence numbers): non-negative integers below 2**32."""
    a = np.asarray(x)
    if a.dtype.kind not in "iu":
        raise TypeError(f"{name} must be an integer or integer array, got dtype {a.dtype}")
    a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= _MAX_ID):
        raise ValueError(f"{name} must be in [0, 2**32), got values in [{a.min()}, {a.max()}]")
    return a


def _link_keys(src: IntArray, dst: IntArray) -> np.ndarray:
    """Pack validated (src, dst) int64 arrays into one uint64 key per directed link."""
    return (src.astype(np.uint64) << _U64(32)) | dst.astype(np.uint64)


def _dist_array(dist: ArrayLike | None, shape: tuple[int, ...]) -> FloatArray:
    if dist is None:
        raise ValueError("DistanceLoss needs the sender-receiver distance (dist), got None")
    d = np.broadcast_to(np.asarray(dist, dtype=np.float64), shape)
    if d.size and not np.all(d >= 0.0):  # also rejects NaN
        raise ValueError("dist must be non-negative metres (no NaN)")
    return d


# --------------------------------------------------------------------------------------
# Link models
# --------------------------------------------------------------------------------------


@runtime_checkable
class LinkLossModel(Protocol):
    """What every link loss model provides (all vectorised, all pure; DESIGN.md §3)."""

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
        """Drop decisions, a pure function of ``(seed, src, dst, seq)`` (DESIGN.md §3)."""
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
    and the geometry (DESIGN.md §3).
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
        d = _dist_array(dist, np.shape(dist))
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
        return np.broadcast_to(u, shape) < self.prob(_dist_array(dist, shape))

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
        return self.prob(_dist_array(dist, shape))

    def mean_loss(self, dist: ArrayLike | None = None) -> FloatArray:
        """The loss probability at ``dist``."""
        return self.prob(_dist_array(dist, np.shape(dist)))

    def spec(self) -> str:
        """The CLI spec that parses back to this model."""
        return f"distance:{self.p0!r},{self.p1!r},{self.exponent!r},{self.r!r}"


@dataclass(frozen=True)
class GilbertElliott:
    """Gilbert-Elliott bursty loss: a two-state (good/bad) Markov chain per directed link.

    ``p_gb`` = P(good -> bad) and ``p_bg`` = P(bad -> good) per packet; a packet is lost
    with probability ``loss_good`` / ``loss_bad`` in the good / bad state.

    To keep every decision a pure function of ``(seed, src, dst, seq)`` (DESIGN.md §3) the
    chain is *defined* by counter draws: with ``v_s = link_uniform(seed, src, dst, s, 1)``,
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
        """Drop decisions, a pure function of ``(seed, src, dst, seq)`` (DESIGN.md §3)."""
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
    (DESIGN.md §3). For each distinct link in a call the chain is advanced from the cached
    seq when every queried seq is at or after it, and recomputed from seq 0 otherwise;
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
        s, d = np.broadcast_arrays(_ids("src", src), _ids("dst", dst))
        keys = _link_keys(s.ravel(), d.ravel())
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
        s, d, q = np.broadcast_arrays(_ids("src", src), _ids("dst", dst), _ids("seq", seq))
        shape = s.shape
        s, d, q = s.ravel(), d.ravel(), q.ravel()
        if q.size == 0:
            return np.zeros(shape, dtype=bool)
        ukeys, inv = np.unique(_link_keys(s, d), return_inverse=True)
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

        lsrc = (ukeys >> _U64(32)).astype(np.int64)
        ldst = (ukeys & _U64(0xFFFFFFFF)).astype(np.int64)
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


# --------------------------------------------------------------------------------------
# Schedules
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# The channel: default schedule + per-link overrides + seed
# --------------------------------------------------------------------------------------


def _as_schedule(x: LossSchedule | LinkLossModel | None) -> LossSchedule:
    if x is None:
        return LossSchedule()
    if isinstance(x, LossSchedule):
        return x
    return LossSchedule.constant(x)


class LossModel:
    """The emulated radio channel's losses: a default schedule, per-link overrides, a seed.

    ``overrides`` maps a directed link ``(src, dst)`` to the schedule that replaces the
    default for that link (a bare model means "from t = 0"). Every decision is a pure
    function of ``(seed, src, dst, seq)``, the time ``t`` (which picks the model) and the
    distance (DESIGN.md §3); the only state kept is :class:`GEChainCache` memos, which
    never change a result.
    """

    def __init__(
        self,
        default: LossSchedule | LinkLossModel | None = None,
        overrides: Mapping[tuple[int, int], LossSchedule | LinkLossModel] | None = None,
        seed: int = 0,
    ) -> None:
        self.seed = int(seed)
        _seed_u64(self.seed)
        self.default = _as_schedule(default)
        self.overrides: dict[tuple[int, int], LossSchedule] = {}
        for link, sched in (overrides or {}).items():
            try:
                src, dst = (int(v) for v in link)
            except (TypeError, ValueError):
                raise ValueError(f"override key must be a (src, dst) pair, got {link!r}") from None
            if not (0 <= src < _MAX_ID and 0 <= dst < _MAX_ID) or src == dst:
                raise ValueError(f"override key {link!r} is not a link between two robot ids")
            self.overrides[(src, dst)] = _as_schedule(sched)
        links = sorted(self.overrides)
        self._ov_links = links
        self._ov_keys = _link_keys(
            np.array([s for s, _ in links], dtype=np.int64),
            np.array([d for _, d in links], dtype=np.int64),
        )
        self._caches: dict[tuple[GilbertElliott, int], GEChainCache] = {}

    @classmethod
    def from_specs(
        cls,
        default: Sequence[str] = (),
        links: Mapping[str, str | Sequence[str]] | None = None,
        seed: int = 0,
    ) -> LossModel:
        """Build from CLI specs and a scenario-file ``{"SRC->DST": [specs]}`` mapping."""
        return cls(parse_loss_specs(default), parse_link_overrides(links or {}), seed)

    def describe(self) -> dict[str, Any]:
        """The parameters as plain data (specs), for writing beside a run's record."""
        return {
            "seed": self.seed,
            "default": self.default.specs(),
            "links": {format_link_key(s, d): v.specs() for (s, d), v in self.overrides.items()},
        }

    def cache_for(self, model: GilbertElliott) -> GEChainCache:
        """The chain memo this channel uses for ``model``."""
        key = (model, self.seed)
        cache = self._caches.get(key)
        if cache is None:
            cache = self._caches[key] = GEChainCache(model, self.seed)
        return cache

    def schedule_for(self, src: int, dst: int) -> LossSchedule:
        """The schedule governing the directed link ``src -> dst``."""
        return self.overrides.get((int(src), int(dst)), self.default)

    def model_at(self, src: int, dst: int, t: float) -> LinkLossModel:
        """The link model in force on ``src -> dst`` at time ``t``."""
        return self.schedule_for(src, dst).model_at(t)

    def _groups(
        self, src: IntArray, dst: IntArray, t: float
    ) -> list[tuple[LinkLossModel, BoolArray]]:
        """(model, row mask) for each model in force at ``t`` across the given links."""
        if not (isinstance(t, int | float | np.floating | np.integer) and math.isfinite(t)):
            raise ValueError(f"t must be a finite time in seconds, got {t!r}")
        if not self._ov_links:
            return [(self.default.model_at(t), np.ones(src.shape, dtype=bool))]
        keys = _link_keys(src, dst)
        by_model: dict[LinkLossModel, list[int]] = {}
        for i, link in enumerate(self._ov_links):
            by_model.setdefault(self.overrides[link].model_at(t), []).append(i)
        out = [(self.default.model_at(t), ~np.isin(keys, self._ov_keys))]
        for model, idx in by_model.items():
            out.append((model, np.isin(keys, self._ov_keys[idx])))
        return [(m, mask) for m, mask in out if mask.any()]

    def _prep(
        self, src: ArrayLike, dst: ArrayLike, seq: ArrayLike | None, dist: ArrayLike | None
    ) -> tuple[tuple[int, ...], IntArray, IntArray, IntArray | None, FloatArray | None]:
        arrs: list[np.ndarray] = [_ids("src", src), _ids("dst", dst)]
        if seq is not None:
            arrs.append(_ids("seq", seq))
        if dist is not None:
            arrs.append(np.asarray(dist, dtype=np.float64))
        b = np.broadcast_arrays(*arrs)
        shape = b[0].shape
        flat = [x.ravel() for x in b]
        s, d = flat[0], flat[1]
        q = flat[2] if seq is not None else None
        r = flat[-1] if dist is not None else None
        return shape, s, d, q, r

    def drop(
        self,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        t: float,
        dist: ArrayLike | None = None,
    ) -> BoolArray:
        """Whether each packet ``seq`` on link ``src -> dst`` is lost, at time ``t``.

        Arrays broadcast; ``dist`` (metres) is needed only if a :class:`DistanceLoss` is
        in force. A pure function of ``(seed, src, dst, seq)``, ``t`` and ``dist``
        (DESIGN.md §3).
        """
        shape, s, d, q, r = self._prep(src, dst, seq, dist)
        assert q is not None
        out = np.zeros(s.shape, dtype=bool)
        for model, mask in self._groups(s, d, t):
            if isinstance(model, NoLoss):
                continue
            rm = None if r is None else r[mask]
            if isinstance(model, GilbertElliott):
                res = model.drop(self.seed, s[mask], d[mask], q[mask], rm, self.cache_for(model))
            else:
                res = model.drop(self.seed, s[mask], d[mask], q[mask], rm)
            out[mask] = res
        return out.reshape(shape)

    def true_loss(
        self,
        src: ArrayLike,
        dst: ArrayLike,
        t: float,
        dist: ArrayLike | None = None,
        seq: ArrayLike | None = None,
    ) -> FloatArray:
        """The loss probability each link has at time ``t`` (what a PLR estimate targets).

        The model's probability for Bernoulli / distance / none. For Gilbert-Elliott, the
        loss probability of the chain's state at ``seq`` if given; otherwise of the state
        at the last packet :meth:`drop` evaluated on that link, or the stationary mean
        loss for a link not seen yet.
        """
        shape, s, d, q, r = self._prep(src, dst, seq, dist)
        out = np.zeros(s.shape, dtype=np.float64)
        for model, mask in self._groups(s, d, t):
            rm = None if r is None else r[mask]
            if isinstance(model, GilbertElliott):
                cache = self.cache_for(model)
                if q is not None:
                    out[mask] = model.state_loss(self.seed, s[mask], d[mask], q[mask], rm, cache)
                else:
                    last_seq, bad = cache.lookup(s[mask], d[mask])
                    vals = np.where(bad, model.loss_bad, model.loss_good)
                    out[mask] = np.where(last_seq >= 0, vals, model.mean_loss())
            elif isinstance(model, DistanceLoss):
                out[mask] = model.prob(_dist_array(rm, (int(mask.sum()),)))
            else:
                out[mask] = model.mean_loss()
        return out.reshape(shape)

    def mean_loss(
        self, src: ArrayLike, dst: ArrayLike, t: float, dist: ArrayLike | None = None
    ) -> FloatArray:
        """Long-run loss probability of the model in force on each link at time ``t``."""
        shape, s, d, _, r = self._prep(src, dst, None, dist)
        out = np.zeros(s.shape, dtype=np.float64)
        for model, mask in self._groups(s, d, t):
            if isinstance(model, DistanceLoss):
                rm = None if r is None else r[mask]
                out[mask] = model.mean_loss(_dist_array(rm, (int(mask.sum()),)))
            else:
                out[mask] = model.mean_loss()
        return out.reshape(shape)


# --------------------------------------------------------------------------------------
# Parsing: MODEL[:ARGS][@START_S]
# --------------------------------------------------------------------------------------

GRAMMAR = (
    "loss spec grammar: MODEL[:ARGS][@START_S], MODEL one of\n"
    "  none\n"
    "  bernoulli:P\n"
    "  ge:P_GB,P_BG[,LOSS_GOOD,LOSS_BAD]   (Gilbert-Elliott; defaults 0,1)\n"
    "  distance:P0,P1[,EXPONENT[,R]]       (defaults EXPONENT=2, R=8.4 m)\n"
    "probabilities in [0, 1]; START_S = seconds >= 0 when it takes effect (default 0);\n"
    "e.g. bernoulli:0.7@3  ge:0.1,0.3  distance:0,0.5  none@10"
)

_KNOWN = ("none", "bernoulli", "ge", "distance")
_ARITY: dict[str, tuple[int, ...]] = {
    "none": (0,),
    "bernoulli": (1,),
    "ge": (2, 4),
    "distance": (2, 3, 4),
}
_PROB_ARGS: dict[str, tuple[str, ...]] = {
    "bernoulli": ("P",),
    "ge": ("P_GB", "P_BG", "LOSS_GOOD", "LOSS_BAD"),
    "distance": ("P0", "P1"),
}
_ARG_NAMES: dict[str, tuple[str, ...]] = {
    "none": (),
    "bernoulli": ("P",),
    "ge": ("P_GB", "P_BG", "LOSS_GOOD", "LOSS_BAD"),
    "distance": ("P0", "P1", "EXPONENT", "R"),
}


def _spec_error(spec: str, what: str) -> ValueError:
    return ValueError(f"bad loss spec {spec!r}: {what}\n{GRAMMAR}")


def _number(spec: str, label: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise _spec_error(spec, f"{label} = {text.strip()!r} is not a number") from None


def parse_loss_spec(spec: str) -> tuple[float, LinkLossModel]:
    """Parse ``MODEL[:ARGS][@START_S]`` into ``(start_s, model)`` (see :data:`GRAMMAR`).

    Raises ``ValueError`` naming what is wrong (unknown model, wrong number of arguments,
    a probability outside [0, 1], a non-number, a negative start) and restating the
    grammar.
    """
    if not isinstance(spec, str):
        raise _spec_error(repr(spec), "a loss spec must be a string")
    body, at, start_text = spec.strip().partition("@")
    start = 0.0
    if at:
        start = _number(spec, "START_S", start_text)
        if not (0.0 <= start < math.inf):
            raise _spec_error(spec, f"START_S must be a finite time >= 0 s, got {start_text!r}")
    name, colon, arg_text = body.partition(":")
    name = name.strip().lower()
    if not name:
        raise _spec_error(spec, "missing model name")
    if name not in _KNOWN:
        raise _spec_error(spec, f"unknown model {name!r}; known models: {', '.join(_KNOWN)}")
    raw = arg_text.split(",") if colon else []
    if colon and any(not a.strip() for a in raw):
        raise _spec_error(spec, f"empty argument in {arg_text!r}")
    arity = _ARITY[name]
    if len(raw) not in arity:
        want = " or ".join(str(n) for n in arity)
        names = ",".join(_ARG_NAMES[name]) or "no arguments"
        raise _spec_error(
            spec, f"model {name!r} takes {want} argument(s) ({names}), got {len(raw)}"
        )
    labels = _ARG_NAMES[name]
    args = [_number(spec, labels[i], a) for i, a in enumerate(raw)]
    for i, a in enumerate(args):
        if labels[i] in _PROB_ARGS.get(name, ()) and not 0.0 <= a <= 1.0:
            raise _spec_error(
                spec, f"{labels[i]} = {raw[i].strip()} is not a probability in [0, 1]"
            )
    try:
        model: LinkLossModel
        if name == "none":
            model = NoLoss()
        elif name == "bernoulli":
            model = Bernoulli(args[0])
        elif name == "ge":
            model = GilbertElliott(*args)
        else:
            model = DistanceLoss(*args)
    except ValueError as e:
        raise _spec_error(spec, str(e)) from None
    return start, model


def parse_loss_specs(specs: Sequence[str]) -> LossSchedule:
    """Parse several specs (e.g. repeated ``--loss`` options) into a :class:`LossSchedule`."""
    if isinstance(specs, str):
        specs = [specs]
    entries = [parse_loss_spec(s) for s in specs]
    try:
        return LossSchedule(tuple(entries))
    except ValueError as e:
        raise ValueError(f"bad loss schedule {list(specs)!r}: {e}\n{GRAMMAR}") from None


_LINK_RE = re.compile(r"^\s*(\d+)\s*->\s*(\d+)\s*$")


def format_link_key(src: int, dst: int) -> str:
    """``"SRC->DST"``, the scenario-file key for a directed link."""
    return f"{int(src)}->{int(dst)}"


def parse_link_key(key: str) -> tuple[int, int]:
    """Parse a scenario-file link key ``"SRC->DST"`` (e.g. ``"3->4"``) into ``(src, dst)``."""
    m = _LINK_RE.match(key) if isinstance(key, str) else None
    if m is None:
        raise ValueError(
            f"bad link key {key!r}: expected SRC->DST with non-negative integer robot ids, "
            "e.g. '3->4'"
        )
    src, dst = int(m.group(1)), int(m.group(2))
    if src == dst:
        raise ValueError(f"bad link key {key!r}: a link needs two different robots")
    if src >= _MAX_ID or dst >= _MAX_ID:
        raise ValueError(f"bad link key {key!r}: robot ids must be below 2**32")
    return src, dst


def parse_link_overrides(
    mapping: Mapping[str, str | Sequence[str]],
) -> dict[tuple[int, int], LossSchedule]:
    """Per-link overrides from the scenario-file form ``{"3->4": ["bernoulli:0.9"]}``.

    A value may be one spec string or a list of them. Errors name the offending key.
    """
    if not isinstance(mapping, Mapping):
        raise ValueError(
            f"link loss overrides must be a mapping 'SRC->DST' -> specs, got {mapping!r}"
        )
    out: dict[tuple[int, int], LossSchedule] = {}
    for key, value in mapping.items():
        link = parse_link_key(key)
        if link in out:
            raise ValueError(f"link {key!r} is given more than once")
        specs = [value] if isinstance(value, str) else value
        if not isinstance(specs, Sequence) or not all(isinstance(s, str) for s in specs):
            raise ValueError(
                f"link {key!r}: expected a loss spec string or a list of them, got {value!r}"
            )
        try:
            out[link] = parse_loss_specs(list(specs))
        except ValueError as e:
            raise ValueError(f"link {key!r}: {e}") from None
    return out
