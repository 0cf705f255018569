"""Per-link state kept in arrays keyed by sorted int64 keys (observer, other robot)."""

from __future__ import annotations

import numpy as np

from fdi.core.kernels import SMALL_ROWS, compiled

KEY_SHIFT = np.int64(1 << 32)


def pair_keys(observer: np.ndarray, other: np.ndarray) -> np.ndarray:
    """A sortable int64 key per (observer, other) pair (a compiled kernel for a few
    int64 pairs, the same keys)."""
    if compiled is not None and np.size(observer) <= SMALL_ROWS:
        out = np.empty(np.size(observer), dtype=np.int64)
        if compiled.key_pairs(observer, other, out):
            return out
    return np.asarray(observer, dtype=np.int64) * KEY_SHIFT + np.asarray(other, dtype=np.int64)


def key_observer(keys: np.ndarray) -> np.ndarray:
    return (keys // KEY_SHIFT).astype(np.intp)


def key_other(keys: np.ndarray) -> np.ndarray:
    return (keys % KEY_SHIFT).astype(np.intp)


def align(old_keys: np.ndarray, new_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``new_keys`` sits in sorted ``old_keys``: ``(index, known)``.

    ``index`` is only meaningful where ``known``; elsewhere it is 0, so gathers with it
    never go out of bounds and the caller overwrites those rows.
    """
    m_old = old_keys.size
    if m_old == 0:
        return np.zeros(new_keys.size, dtype=np.intp), np.zeros(new_keys.size, dtype=bool)
    if compiled is not None and max(m_old, new_keys.size) <= SMALL_ROWS:
        idx, known = np.empty(new_keys.size, dtype=np.intp), np.empty(new_keys.size, dtype=bool)
        if compiled.key_search(old_keys, new_keys, idx, known):
            return idx, known
    if new_keys.size >= _GUESS_MIN and increasing(old_keys):
        return _align_by_offsets(old_keys, new_keys)
    idx = old_keys.searchsorted(new_keys)
    np.minimum(idx, m_old - 1, out=idx)
    known = old_keys.take(idx) == new_keys
    return np.where(known, idx, 0), known


def contains(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """(m,) bool: which of ``keys`` are in ``sorted_keys`` (``align``'s ``known``)."""
    m_old = sorted_keys.size
    if m_old == 0 or keys.size == 0:
        return np.zeros(keys.size, dtype=bool)
    if compiled is not None and max(m_old, keys.size) <= SMALL_ROWS:
        known = np.empty(keys.size, dtype=bool)
        if compiled.key_search(sorted_keys, keys, None, known):
            return known
    idx = sorted_keys.searchsorted(keys)
    np.minimum(idx, m_old - 1, out=idx)
    return sorted_keys.take(idx) == keys


# Below this many keys a binary search per key is as fast as the guesses.
_GUESS_MIN = 512
_GUESS_STRIDE = 64


def _align_by_offsets(old_keys: np.ndarray, new_keys: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``align`` for distinct ``old_keys``, by guessing. Two ticks' link or track keys
    differ by a few pairs, so a new key's index in ``old_keys`` is its own index plus
    an offset that changes only where a pair came or went. One binary search every
    ``_GUESS_STRIDE`` keys gives the offsets, a gather checks every guess, and only the
    keys guessed wrong (at most a stride after each change) are searched for. A key
    matches at most one distinct old key, so the answer is ``align``'s (its speed:
    docs/design.md §9.3)."""
    m, m_old = new_keys.size, old_keys.size
    at = np.arange(0, m, _GUESS_STRIDE)
    offset = old_keys.searchsorted(new_keys.take(at)) - at
    idx = np.arange(m)
    idx += np.repeat(offset, _GUESS_STRIDE)[:m]
    np.clip(idx, 0, m_old - 1, out=idx)
    known = old_keys.take(idx) == new_keys
    miss = (~known).nonzero()[0]
    if miss.size:
        keys = new_keys.take(miss)
        found = np.minimum(old_keys.searchsorted(keys), m_old - 1)
        hit = old_keys.take(found) == keys
        idx[miss] = np.where(hit, found, 0)
        known[miss] = hit
    return idx, known


def block_pairs(starts: np.ndarray, sizes: np.ndarray, owners_block: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """For each owner (in ``owners_block`` order, a block index each), every member
    index of its block: ``(owner_rep, member)`` with owners in order, members ascending."""
    counts = sizes[owners_block]
    total = int(counts.sum())
    owner_rep = np.arange(owners_block.size).repeat(counts)
    first = counts.cumsum() - counts
    member = np.arange(total) - first.repeat(counts) + starts[owners_block].repeat(counts)
    return owner_rep, member


def same_keys(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether 1-D key arrays ``a`` and ``b`` are equal (``np.array_equal``, at a
    fraction of its cost on a few keys)."""
    if compiled is not None and a.size <= SMALL_ROWS:
        bits = compiled.key_order(a, b)
        if bits is not None:
            return a.shape == b.shape and bool(bits & 4)
    return a.shape == b.shape and np.count_nonzero(a != b) == 0


def increasing(a: np.ndarray) -> bool:
    """Whether 1-D ``a`` is strictly increasing."""
    if compiled is not None and a.size <= SMALL_ROWS:
        bits = compiled.key_order(a, None)
        if bits is not None:
            return bool(bits & 1)
    return a.size < 2 or np.count_nonzero(a[1:] <= a[:-1]) == 0


def union_keys(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.union1d(a, b)``, the same array, without its sort when ``a`` and ``b`` are
    int64 and one is empty or both are equal, the other strictly increasing (the
    per-link key sets)."""
    if a.dtype == b.dtype == np.int64:
        if b.size == 0 or same_keys(a, b):
            if increasing(a):
                return a.copy()
        elif a.size == 0 and increasing(b):
            return b.copy()
    return np.union1d(a, b)
