"""Per-link state kept in arrays keyed by sorted int64 keys (observer, other robot)."""

from __future__ import annotations

import numpy as np

KEY_SHIFT = np.int64(1 << 32)


def pair_keys(observer: np.ndarray, other: np.ndarray) -> np.ndarray:
    """A sortable int64 key per (observer, other) pair."""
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
    if old_keys.size == 0:
        return np.zeros(new_keys.size, dtype=np.intp), np.zeros(new_keys.size, dtype=bool)
    idx = np.minimum(np.searchsorted(old_keys, new_keys), old_keys.size - 1)
    known = old_keys[idx] == new_keys
    return np.where(known, idx, 0), known
