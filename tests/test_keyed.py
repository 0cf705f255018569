"""fdi/core/keyed.py: per-link keys and their alignment from one tick to the next."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.core.keyed import align, contains, key_observer, key_other, pair_keys, union_keys


def reference_align(old: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One binary search per key: the definition ``align`` must keep."""
    if old.size == 0:
        return np.zeros(new.size, dtype=np.intp), np.zeros(new.size, dtype=bool)
    idx = np.minimum(np.searchsorted(old, new), old.size - 1)
    known = old[idx] == new
    return np.where(known, idx, 0), known


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 3000), st.integers(0, 40),
       st.integers(0, 40), st.booleans(), st.booleans())
def test_align_is_the_binary_search_it_replaces(seed: int, m: int, gone: int, came: int,
                                                duplicates: bool, shuffled: bool) -> None:
    """Old keys a tick ago, new keys with some pairs gone and some come (the tracker's
    case, large enough for the guessing path); also old keys with repeats (the guess
    path must not be taken) and unsorted new keys."""
    rng = np.random.default_rng(seed)
    old = np.unique(rng.integers(0, 10**6, size=m)).astype(np.int64)
    keep = np.ones(old.size, dtype=bool)
    keep[rng.choice(old.size, size=min(gone, old.size), replace=False)] = False
    new = np.unique(np.concatenate([old[keep], rng.integers(0, 10**6, size=came)]))
    if duplicates and old.size:
        old = np.sort(np.concatenate([old, rng.choice(old, size=max(1, old.size // 10))]))
    if shuffled:
        new = rng.permutation(new)
    idx, known = align(old, new)
    want_idx, want_known = reference_align(old, new)
    assert idx.dtype == np.intp
    np.testing.assert_array_equal(known, want_known)
    np.testing.assert_array_equal(idx, want_idx)


def test_align_finds_every_kept_pair_of_a_large_tick() -> None:
    old = pair_keys(np.repeat(np.arange(1000), 6), np.tile(np.arange(6), 1000))
    new = np.sort(np.concatenate([np.delete(old, [5, 2000, 5999]),
                                  pair_keys(np.array([3, 700]), np.array([9, 9]))]))
    idx, known = align(old, new)
    assert known.sum() == old.size - 3 and (~known).sum() == 2
    np.testing.assert_array_equal(old[idx[known]], new[known])
    assert set(key_observer(new[~known]).tolist()) == {3, 700}
    assert set(key_other(new[~known]).tolist()) == {9}


key_arrays = st.lists(st.integers(-5, 5), max_size=6).map(lambda xs: np.array(xs, dtype=np.int64))


@settings(max_examples=300, deadline=None)
@given(key_arrays, key_arrays, st.booleans(), st.booleans(), st.booleans())
def test_union_keys_is_union1d(a: np.ndarray, b: np.ndarray, sort_a: bool, equal: bool,
                               float_b: bool) -> None:
    """Sorted or not, with repeats, empty, equal, or of another dtype: np.union1d's
    array, and never the caller's own."""
    if sort_a:
        a = np.unique(a)
    if equal:
        b = a.copy()
    if float_b:
        b = b.astype(np.float64)
    got, want = union_keys(a, b), np.union1d(a, b)
    assert got.dtype == want.dtype and np.array_equal(got, want)
    assert not np.shares_memory(got, a) and not np.shares_memory(got, b)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(-5, 40), max_size=12), st.lists(st.integers(-8, 45), max_size=12))
def test_contains_is_isin(members: list[int], keys: list[int]) -> None:
    """Membership in sorted keys (repeats allowed, empty either side) is ``np.isin`` and
    ``align``'s ``known``."""
    sorted_keys = np.sort(np.array(members, dtype=np.int64))
    k = np.array(keys, dtype=np.int64)
    got = contains(sorted_keys, k)
    assert got.dtype == bool and got.shape == k.shape
    assert got.tolist() == np.isin(k, sorted_keys).tolist() == align(sorted_keys, k)[1].tolist()
