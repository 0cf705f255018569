"""The counter-based random stream every loss decision and every deadline miss draws from
(docs/design.md §3.6).

Nothing here draws from a stateful generator: :func:`link_uniform` is an integer hash of
its counters ``(seed, src, dst, seq, stream)``, so ``fdi sim`` and the multi-process
emulator drop exactly the same packets for a given seed, whatever order or timing the
packets are looked at in. Stream 0 is the per-packet loss draw (shared by all models, so
raising a Bernoulli ``p`` only ever adds drops); stream 1 drives the Gilbert-Elliott
transitions; stream 2 is the world's deadline-miss draw of ``--late P``, keyed by
``(seed, robot, robot, tick)`` (:data:`LATE_STREAM`, docs/design.md §3.7).
"""

from __future__ import annotations

import operator
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike

FloatArray: TypeAlias = np.ndarray
IntArray: TypeAlias = np.ndarray

_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_MIX1 = _U64(0xBF58476D1CE4E5B9)
_MIX2 = _U64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = _U64(30), _U64(27), _U64(31), _U64(11)
_TWO_M53 = 2.0**-53
_MASK64 = (1 << 64) - 1
LATE_STREAM = 2
"""Stream number of the deadline-miss draws (``fdi.world.World``, docs/design.md §3.7)."""
ID_LIMIT = 1 << 32
"""Robot ids and sequence numbers are below this (a link key packs src and dst)."""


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


def check_seed(seed: int) -> np.uint64:
    try:
        s = operator.index(seed)
    except TypeError:
        raise TypeError(f"seed must be an integer, got {seed!r}") from None
    return _U64(s & _MASK64)


def link_uniform(
    seed: int, src: ArrayLike, dst: ArrayLike, seq: ArrayLike, stream: int = 0
) -> FloatArray:
    """Counter-based uniform draws in ``[0, 1)`` (docs/design.md §3.6).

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
        h = _splitmix64(np.asarray(check_seed(seed), dtype=np.uint64))
        h = _splitmix64(h ^ s)
        h = _splitmix64(h ^ d)
        h = _splitmix64(h ^ q)
        h = _splitmix64(h ^ st)
        out = (h >> _S11).astype(np.float64) * _TWO_M53
    return np.broadcast_to(np.asarray(out, dtype=np.float64), shape).copy()


def check_ids(name: str, x: ArrayLike) -> IntArray:
    """Validate robot ids (or sequence numbers): non-negative integers below 2**32."""
    a = np.asarray(x)
    if a.dtype.kind not in "iu":
        raise TypeError(f"{name} must be an integer or integer array, got dtype {a.dtype}")
    a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= ID_LIMIT):
        raise ValueError(f"{name} must be in [0, 2**32), got values in [{a.min()}, {a.max()}]")
    return a


def link_keys(src: IntArray, dst: IntArray) -> np.ndarray:
    """Pack validated (src, dst) int64 arrays into one uint64 key per directed link."""
    return (src.astype(np.uint64) << _U64(32)) | dst.astype(np.uint64)
