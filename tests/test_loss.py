"""Tests for fdi.netem: counter-based draws, loss models, schedules, parsing, the channel.

A loss decision is a pure function of (seed, src, dst, seq) (docs/design.md §3.6). Most
tests here check that property (same answer whatever the call pattern) or the models'
statistics against theory with fixed seeds and explicit tolerances.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from fdi.netem import (
    GRAMMAR,
    Bernoulli,
    DistanceLoss,
    GEChainCache,
    GilbertElliott,
    LossModel,
    LossSchedule,
    NoLoss,
    format_link_key,
    link_uniform,
    parse_link_key,
    parse_link_overrides,
    parse_loss_spec,
    parse_loss_specs,
)

M64 = (1 << 64) - 1


# ------------------------------------------------------------------ reference hash


def _ref_splitmix(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def _ref_uniform(seed: int, src: int, dst: int, seq: int, stream: int) -> float:
    h = _ref_splitmix(seed & M64)
    for c in (src, dst, seq, stream):
        h = _ref_splitmix(h ^ (c & M64))
    return (h >> 11) * 2.0**-53


def _ref_ge_states(model: GilbertElliott, seed: int, src: int, dst: int, n: int) -> np.ndarray:
    """Brute-force, one packet at a time, straight from the GilbertElliott docstring."""
    out = np.zeros(n, dtype=bool)
    bad = False
    for s in range(n):
        v = _ref_uniform(seed, src, dst, s, 1)
        if s == 0:
            bad = v < model.pi_bad
        elif bad:
            bad = not (v < model.p_bg)
        else:
            bad = v < model.p_gb
        out[s] = bad
    return out


def _all_links(n: int) -> tuple[np.ndarray, np.ndarray]:
    src, dst = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = src != dst
    return src[keep], dst[keep]


def _runs(x: np.ndarray, value: bool) -> np.ndarray:
    """Lengths of the maximal runs equal to ``value`` in the 1-d bool array ``x``."""
    y = np.concatenate([[False], x == value, [False]]).astype(np.int8)
    d = np.diff(y)
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


# ------------------------------------------------------------------ link_uniform


def test_link_uniform_matches_pure_python_reference() -> None:
    cases = [
        (0, 0, 0, 0, 0),
        (1, 3, 4, 17, 0),
        (2**64 - 1, 2**32 - 1, 0, 10**9, 1),
        (-5, 1, 2, 3, 1),
    ]
    for seed, s, d, q, stm in cases:
        assert float(link_uniform(seed, s, d, q, stm)) == _ref_uniform(seed, s, d, q, stm)


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(-(2**63), 2**64 - 1),
    src=st.integers(0, 2**32 - 1),
    dst=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 2**40),
    stream=st.integers(0, 3),
)
def test_link_uniform_reference_property(
    seed: int, src: int, dst: int, seq: int, stream: int
) -> None:
    u = link_uniform(seed, src, dst, seq, stream)
    assert u.shape == ()
    assert 0.0 <= float(u) < 1.0
    assert float(u) == _ref_uniform(seed, src, dst, seq, stream)


def test_link_uniform_array_equals_scalar_and_repeats() -> None:
    src = np.array([0, 1, 2, 7])
    dst = np.array([[1], [0], [9]])
    seq = 12345
    grid = link_uniform(42, src, dst, seq)
    assert grid.shape == (3, 4) and grid.dtype == np.float64
    for i in range(3):
        for j in range(4):
            assert grid[i, j] == float(link_uniform(42, int(src[j]), int(dst[i, 0]), seq))
    np.testing.assert_array_equal(grid, link_uniform(42, src, dst, seq))
    np.testing.assert_array_equal(
        link_uniform(42, src.astype(np.uint32), dst.astype(np.int16), np.int64(seq)), grid
    )
    # a different seed or stream gives different numbers
    assert not np.array_equal(grid, link_uniform(43, src, dst, seq))
    assert not np.array_equal(grid, link_uniform(42, src, dst, seq, stream=1))


def test_link_uniform_emits_no_overflow_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        link_uniform(2**64 - 1, 2**32 - 1, 2**32 - 1, 2**62, 7)
        link_uniform(-1, np.arange(1000), 3, np.arange(1000) * 2**40)


def test_link_uniform_rejects_non_integer_counters() -> None:
    with pytest.raises(TypeError, match="seq"):
        link_uniform(0, 1, 2, np.array([1.5]))
    with pytest.raises(TypeError, match="seed"):
        link_uniform(1.5, 1, 2, 3)  # type: ignore[arg-type]


def test_link_uniform_is_uniform() -> None:
    src, dst = _all_links(10)
    u = link_uniform(2014, src[:, None], dst[:, None], np.arange(2000)[None, :]).ravel()
    assert u.size == 180_000
    assert u.min() >= 0.0 and u.max() < 1.0
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    counts = np.bincount((u * 50).astype(int), minlength=50)
    assert stats.chisquare(counts).pvalue > 1e-3


def test_link_uniform_fails_ks_for_a_biased_sample() -> None:
    """Sanity check that the uniformity test above has power."""
    u = link_uniform(2014, 0, 1, np.arange(100_000)) ** 1.05
    assert stats.kstest(u, "uniform").pvalue < 1e-6


@pytest.mark.parametrize("axis", ["seq", "src", "dst", "stream", "seed"])
def test_link_uniform_neighbouring_counters_are_uncorrelated(axis: str) -> None:
    n = 100_000
    k = np.arange(n)
    if axis == "seq":
        a, b = link_uniform(7, 1, 2, k), link_uniform(7, 1, 2, k + 1)
    elif axis == "src":
        a, b = link_uniform(7, k, 2, 5), link_uniform(7, k + 1, 2, 5)
    elif axis == "dst":
        a, b = link_uniform(7, 3, k, 5), link_uniform(7, 3, k + 1, 5)
    elif axis == "stream":
        a, b = link_uniform(7, 3, 4, k, 0), link_uniform(7, 3, 4, k, 1)
    else:
        a, b = link_uniform(7, 3, 4, k), link_uniform(8, 3, 4, k)
    r = np.corrcoef(a, b)[0, 1]
    assert abs(r) < 5 / math.sqrt(n), r
    # joint uniformity of the pairs on a 10 x 10 grid (catches non-linear dependence)
    cells = (a * 10).astype(int) * 10 + (b * 10).astype(int)
    assert stats.chisquare(np.bincount(cells, minlength=100)).pvalue > 1e-3
    # swapping src and dst is a different link
    if axis == "src":
        assert not np.array_equal(link_uniform(7, k, 2, 5), link_uniform(7, 2, k, 5))


# ------------------------------------------------------------------ simple models


def _binom_tol(p: float, n: int, z: float = 5.0) -> float:
    return z * math.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-12


@pytest.mark.parametrize("p", [0.05, 0.3, 0.7])
def test_bernoulli_empirical_rate(p: float) -> None:
    src, dst = _all_links(10)
    seq = np.arange(2000)[None, :]
    dropped = Bernoulli(p).drop(3, src[:, None], dst[:, None], seq)
    assert dropped.shape == (90, 2000) and dropped.dtype == bool
    assert abs(dropped.mean() - p) < _binom_tol(p, dropped.size)
    # per link too (looser: 2000 packets each)
    per_link = dropped.mean(axis=1)
    assert np.all(np.abs(per_link - p) < _binom_tol(p, 2000, 5.5))
    np.testing.assert_array_equal(Bernoulli(p).mean_loss(np.zeros(4)), np.full(4, p))


def test_bernoulli_extremes_and_no_loss() -> None:
    seq = np.arange(5000)
    assert not Bernoulli(0.0).drop(1, 0, 1, seq).any()
    assert Bernoulli(1.0).drop(1, 0, 1, seq).all()
    assert not NoLoss().drop(1, 0, 1, seq).any()
    assert NoLoss().drop(1, 0, 1, seq).shape == (5000,)
    assert NoLoss().mean_loss(np.ones(3)).tolist() == [0.0, 0.0, 0.0]


@settings(max_examples=50, deadline=None)
@given(p1=st.floats(0, 1), p2=st.floats(0, 1), seed=st.integers(0, 2**32))
def test_bernoulli_drops_are_nested_in_p(p1: float, p2: float, seed: int) -> None:
    lo, hi = sorted((p1, p2))
    seq = np.arange(500)
    a = Bernoulli(lo).drop(seed, 2, 5, seq)
    b = Bernoulli(hi).drop(seed, 2, 5, seq)
    assert not np.any(a & ~b)  # same stream-0 draw: raising p only adds drops


@pytest.mark.parametrize("bad", [-0.1, 1.5, math.nan])
def test_models_reject_bad_probabilities(bad: float) -> None:
    with pytest.raises(ValueError, match="probability"):
        Bernoulli(bad)
    with pytest.raises(ValueError, match="probability"):
        GilbertElliott(0.1, bad)
    with pytest.raises(ValueError, match="probability"):
        DistanceLoss(bad, 0.5)
    with pytest.raises(ValueError, match="both be 0"):
        GilbertElliott(0.0, 0.0)
    with pytest.raises(ValueError, match="exponent"):
        DistanceLoss(0.0, 0.5, exponent=-1.0)


def test_distance_loss_profile_and_rate() -> None:
    m = DistanceLoss(0.1, 0.6, exponent=2.0, r=8.4)
    d = np.array([0.0, 4.2, 8.4, 20.0])
    np.testing.assert_allclose(m.prob(d), [0.1, 0.1 + 0.5 * 0.25, 0.6, 0.6])
    np.testing.assert_allclose(m.mean_loss(d), m.prob(d))
    grid = np.linspace(0, 10, 101)
    assert np.all(np.diff(m.prob(grid)) >= 0)
    seq = np.arange(100_000)
    for dist, p in zip(d[:3], m.prob(d[:3]), strict=True):
        rate = m.drop(9, 1, 2, seq, np.full(seq.shape, dist)).mean()
        assert abs(rate - p) < _binom_tol(float(p), seq.size)
    # scalar distance broadcasts against seq arrays
    assert m.drop(9, 1, 2, seq, 8.4).shape == seq.shape
    with pytest.raises(ValueError, match="dist"):
        m.drop(9, 1, 2, seq, None)
    with pytest.raises(ValueError, match="non-negative"):
        m.drop(9, 1, 2, seq[:2], np.array([1.0, math.nan]))
    with pytest.raises(ValueError, match="non-negative"):
        m.prob(-1.0)


# ------------------------------------------------------------------ Gilbert-Elliott


def test_ge_chain_matches_bruteforce_reference() -> None:
    model = GilbertElliott(0.1, 0.3)
    for seed, s, d in [(0, 0, 1), (5, 3, 4), (99, 9, 2)]:
        ref = _ref_ge_states(model, seed, s, d, 400)
        np.testing.assert_array_equal(model.is_bad(seed, s, d, np.arange(400)), ref)
        cache = GEChainCache(model, seed)
        stepped = np.array([bool(cache.is_bad(s, d, k)) for k in range(400)])
        np.testing.assert_array_equal(stepped, ref)


def test_ge_order_independence() -> None:
    model = GilbertElliott(0.08, 0.25, 0.05, 0.9)
    seed = 17
    src, dst = _all_links(5)
    n_seq = 300
    seqs = np.arange(n_seq)
    # one-shot, fresh cache, whole grid
    grid = model.drop(seed, src[:, None], dst[:, None], seqs[None, :])
    # in order, one tick at a time across all links (the relay's pattern)
    cache = GEChainCache(model, seed)
    ticks = np.stack([model.drop(seed, src, dst, np.full(src.shape, k), cache=cache) for k in seqs])
    np.testing.assert_array_equal(ticks.T, grid)
    # random order of single (link, seq) queries, with one cache throughout
    rng = np.random.default_rng(0)
    cache2 = GEChainCache(model, seed)
    li = rng.integers(0, src.size, 400)
    qi = rng.integers(0, n_seq, 400)
    got = np.array(
        [bool(model.drop(seed, src[i], dst[i], qi[j], cache=cache2)) for j, i in enumerate(li)]
    )
    np.testing.assert_array_equal(got, grid[li, qi])
    # batches mixing links and repeated links with different seqs
    got_batch = model.drop(seed, src[li], dst[li], qi, cache=cache2)
    np.testing.assert_array_equal(got_batch, grid[li, qi])
    # reverse order
    cache3 = GEChainCache(model, seed)
    rev = np.stack(
        [model.is_bad(seed, src, dst, np.full(src.shape, k), cache3) for k in seqs[::-1]]
    )[::-1]
    np.testing.assert_array_equal(rev.T, model.is_bad(seed, src[:, None], dst[:, None], seqs))


@settings(max_examples=40, deadline=None)
@given(
    p_gb=st.floats(0.01, 1.0),
    p_bg=st.floats(0.01, 1.0),
    seed=st.integers(0, 2**40),
    queries=st.lists(st.tuples(st.integers(0, 2), st.integers(0, 120)), min_size=1, max_size=30),
    batch=st.integers(1, 6),
)
def test_ge_cache_property(
    p_gb: float, p_bg: float, seed: int, queries: list[tuple[int, int]], batch: int
) -> None:
    model = GilbertElliott(p_gb, p_bg)
    ref = {link: _ref_ge_states(model, seed, link, link + 1, 121) for link in range(3)}
    cache = GEChainCache(model, seed)
    for i in range(0, len(queries), batch):
        chunk = queries[i : i + batch]
        links = np.array([q[0] for q in chunk])
        seqs = np.array([q[1] for q in chunk])
        got = cache.is_bad(links, links + 1, seqs)
        want = np.array([ref[link][s] for link, s in chunk])
        np.testing.assert_array_equal(got, want)


def test_ge_cache_keeps_frontier_and_lookup() -> None:
    model = GilbertElliott(0.2, 0.4)
    cache = GEChainCache(model, 3)
    seq, state = cache.lookup([0, 1], [1, 0])
    assert seq.tolist() == [-1, -1] and not state.any()
    cache.is_bad([0, 1], [1, 0], [50, 10])
    assert cache.lookup([0, 1], [1, 0])[0].tolist() == [50, 10]
    cache.is_bad(0, 1, 20)  # an earlier seq: recomputed, frontier kept
    seq, state = cache.lookup(0, 1)
    assert int(seq) == 50
    assert bool(state) == _ref_ge_states(model, 3, 0, 1, 51)[50]
    assert len(cache) == 2
    with pytest.raises(ValueError, match="GEChainCache"):
        GilbertElliott(0.2, 0.5).is_bad(3, 0, 1, 5, cache)
    with pytest.raises(ValueError, match="GEChainCache"):
        model.is_bad(4, 0, 1, 5, cache)


def test_ge_jump_ahead_is_exact() -> None:
    """A cache asked for seq 20,000 right after seq 0 gives the chain state a fresh cache
    and the uncached model give (the jump recomputes the segment in between)."""
    model = GilbertElliott(0.05, 0.2)
    src, dst = _all_links(10)
    cache = GEChainCache(model, 1)
    cache.is_bad(src, dst, np.zeros(src.shape, dtype=int))
    far = cache.is_bad(src, dst, np.full(src.shape, 20_000))
    fresh = GEChainCache(model, 1).is_bad(src, dst, np.full(src.shape, 20_000))
    np.testing.assert_array_equal(far, fresh)
    np.testing.assert_array_equal(cache.is_bad(0, 1, 20_001), model.is_bad(1, 0, 1, 20_001))


def _ge_grid(model: GilbertElliott, seed: int, n_links: int, n_seq: int) -> np.ndarray:
    src = np.arange(n_links)
    dst = src + 1000
    return model.drop(seed, src[:, None], dst[:, None], np.arange(n_seq)[None, :])


@pytest.mark.parametrize(("p_gb", "p_bg"), [(0.1, 0.3), (0.02, 0.1), (0.3, 0.6)])
def test_ge_loss_rate_and_burst_lengths_match_theory(p_gb: float, p_bg: float) -> None:
    model = GilbertElliott(p_gb, p_bg)  # loss_good = 0, loss_bad = 1: drops == bad state
    n_links, n_seq = 200, 2000
    drops = _ge_grid(model, 11, n_links, n_seq)
    np.testing.assert_array_equal(
        drops,
        model.is_bad(
            11,
            np.arange(n_links)[:, None],
            np.arange(n_links)[:, None] + 1000,
            np.arange(n_seq)[None, :],
        ),
    )
    pi = model.pi_bad
    lam = 1.0 - p_gb - p_bg  # lag-1 autocorrelation of the state
    # variance of a time average of a two-state chain: pi(1-pi)(1+lam)/(1-lam)/n
    sd = math.sqrt(pi * (1 - pi) * (1 + lam) / (1 - lam) / drops.size)
    assert abs(drops.mean() - pi) < 5 * sd
    np.testing.assert_allclose(model.mean_loss(), pi)

    # stationary start: the state at seq 0 is bad with probability pi
    assert abs(drops[:, 0].mean() - pi) < _binom_tol(pi, n_links, 5.0)

    bad_runs = np.concatenate([_runs(row[:-1], True) for row in drops])
    good_runs = np.concatenate([_runs(row[:-1], False) for row in drops])
    for runs, p, mean in (
        (bad_runs, p_bg, model.mean_bad_burst),
        (good_runs, p_gb, model.mean_good_burst),
    ):
        sd_mean = math.sqrt((1 - p) / p**2 / runs.size)
        assert abs(runs.mean() - mean) < 6 * sd_mean + 0.02 * mean, (runs.mean(), mean)
        # geometric: P(run length == 1) = p
        assert abs((runs == 1).mean() - p) < _binom_tol(p, runs.size, 6.0)

    # lag-1 autocorrelation of the state sequence
    x = drops.astype(float)
    r1 = np.corrcoef(x[:, :-1].ravel(), x[:, 1:].ravel())[0, 1]
    assert abs(r1 - lam) < 0.02


def test_ge_with_partial_losses_matches_stationary_mean() -> None:
    model = GilbertElliott(0.05, 0.2, loss_good=0.1, loss_bad=0.8)
    drops = _ge_grid(model, 4, 200, 2000)
    want = 0.2 * 0.8 + 0.8 * 0.1
    np.testing.assert_allclose(model.mean_loss(np.zeros(3)), want)
    assert abs(drops.mean() - want) < 0.01
    # state_loss reports the current state's loss probability
    src, dst, seq = np.arange(50), np.arange(50) + 1000, np.full(50, 777)
    bad = model.is_bad(4, src, dst, seq)
    np.testing.assert_array_equal(model.state_loss(4, src, dst, seq), np.where(bad, 0.8, 0.1))
    # drops in the bad state happen at loss_bad, in the good state at loss_good
    bad_grid = model.is_bad(
        4, np.arange(200)[:, None], np.arange(200)[:, None] + 1000, np.arange(2000)[None, :]
    )
    assert abs(drops[bad_grid].mean() - 0.8) < _binom_tol(0.8, int(bad_grid.sum()), 5)
    assert abs(drops[~bad_grid].mean() - 0.1) < _binom_tol(0.1, int((~bad_grid).sum()), 5)


# ------------------------------------------------------------------ schedules


def test_schedule_switches_at_start_times() -> None:
    sched = LossSchedule(((10.0, NoLoss()), (3.0, Bernoulli(0.7)), (5.0, GilbertElliott(0.1, 0.3))))
    assert [s for s, _ in sched.entries] == [3.0, 5.0, 10.0]
    assert sched.model_at(0.0) == NoLoss()
    assert sched.model_at(2.999) == NoLoss()
    assert sched.model_at(3.0) == Bernoulli(0.7)
    assert sched.model_at(4.99) == Bernoulli(0.7)
    assert sched.model_at(5.0) == GilbertElliott(0.1, 0.3)
    assert sched.model_at(1e9) == NoLoss()
    assert LossSchedule().model_at(100.0) == NoLoss()
    assert LossSchedule.constant(Bernoulli(0.2)).model_at(0.0) == Bernoulli(0.2)
    with pytest.raises(ValueError, match="start at 3"):
        LossSchedule(((3.0, NoLoss()), (3.0, Bernoulli(0.1))))
    with pytest.raises(ValueError, match=">= 0"):
        LossSchedule(((-1.0, NoLoss()),))
    with pytest.raises(TypeError, match="not a loss model"):
        LossSchedule(((0.0, "bernoulli:0.1"),))  # type: ignore[arg-type]


def test_loss_model_bernoulli_at_3_seconds() -> None:
    lm = LossModel(parse_loss_specs(["bernoulli:0.7@3"]), seed=5)
    src, dst = _all_links(10)
    seq = np.arange(1000)
    s, d, q = src[:, None], dst[:, None], seq[None, :]
    assert not lm.drop(s, d, q, t=2.99).any()
    at3 = lm.drop(s, d, q, t=3.0)
    assert at3.shape == (90, 1000)
    assert abs(at3.mean() - 0.7) < _binom_tol(0.7, at3.size)
    np.testing.assert_array_equal(at3, Bernoulli(0.7).drop(5, s, d, q))
    np.testing.assert_array_equal(lm.true_loss(src, dst, 2.0), np.zeros(90))
    np.testing.assert_array_equal(lm.true_loss(src, dst, 3.5), np.full(90, 0.7))
    np.testing.assert_array_equal(lm.mean_loss(src, dst, 3.5), np.full(90, 0.7))
    # a different seed drops different packets
    assert not np.array_equal(at3, LossModel(lm.default, seed=6).drop(s, d, q, t=3.0))


def test_loss_model_overrides_take_precedence() -> None:
    lm = LossModel.from_specs(
        ["bernoulli:0.2"],
        {"3->4": ["bernoulli:1"], "4->3": "none", "1->2": ["none", "bernoulli:0.9@5"]},
        seed=1,
    )
    assert lm.overrides[(3, 4)] == LossSchedule.constant(Bernoulli(1.0))
    src = np.array([3, 4, 1, 0, 2])
    dst = np.array([4, 3, 2, 1, 1])
    n = 4000
    s, d, q = src[:, None], dst[:, None], np.arange(n)[None, :]
    rate = lm.drop(s, d, q, t=1.0).mean(axis=1)
    assert rate[0] == 1.0  # overridden: always lost
    assert rate[1] == 0.0  # overridden to none (the reverse direction is its own link)
    assert rate[2] == 0.0  # override says none before 5 s, default not used
    assert abs(rate[3] - 0.2) < _binom_tol(0.2, n)
    assert abs(rate[4] - 0.2) < _binom_tol(0.2, n)
    later = lm.drop(s, d, q, t=6.0).mean(axis=1)
    assert abs(later[2] - 0.9) < _binom_tol(0.9, n)
    np.testing.assert_allclose(lm.true_loss(src, dst, 6.0), [1.0, 0.0, 0.9, 0.2, 0.2])
    assert lm.model_at(1, 2, 6.0) == Bernoulli(0.9)
    assert lm.model_at(2, 1, 6.0) == Bernoulli(0.2)
    desc = lm.describe()
    assert desc["seed"] == 1 and set(desc["links"]) == {"3->4", "4->3", "1->2"}
    rebuilt = LossModel.from_specs(desc["default"], desc["links"], desc["seed"])
    np.testing.assert_array_equal(rebuilt.drop(s, d, q, t=6.0), lm.drop(s, d, q, t=6.0))


def test_loss_model_ge_true_loss_and_determinism() -> None:
    lm = LossModel(parse_loss_specs(["ge:0.1,0.3"]), seed=8)
    src, dst = _all_links(6)
    model = GilbertElliott(0.1, 0.3)
    # unseen links: stationary mean
    np.testing.assert_allclose(lm.true_loss(src, dst, 0.0), np.full(src.size, 0.25))
    per_tick = []
    for k in range(200):
        per_tick.append(lm.drop(src, dst, np.full(src.shape, k), t=k * 0.01))
        bad = model.is_bad(8, src, dst, np.full(src.shape, k))
        np.testing.assert_array_equal(lm.true_loss(src, dst, k * 0.01), bad.astype(float))
    ticks = np.stack(per_tick, axis=1)
    # a fresh channel asked for everything at once, and one asked in reverse order, agree
    fresh = LossModel(parse_loss_specs(["ge:0.1,0.3"]), seed=8)
    np.testing.assert_array_equal(
        fresh.drop(src[:, None], dst[:, None], np.arange(200)[None, :], t=1.0), ticks
    )
    rev = LossModel(parse_loss_specs(["ge:0.1,0.3"]), seed=8)
    back = np.stack([rev.drop(src, dst, np.full(src.shape, k), t=0.5) for k in range(199, -1, -1)])
    np.testing.assert_array_equal(back[::-1].T, ticks)
    # explicit seq
    np.testing.assert_array_equal(
        lm.true_loss(src, dst, 1.0, seq=np.full(src.shape, 50)),
        model.is_bad(8, src, dst, np.full(src.shape, 50)).astype(float),
    )


def test_loss_model_distance_needs_dist() -> None:
    lm = LossModel(DistanceLoss(0.0, 0.5), seed=2)
    src, dst = np.array([0, 1]), np.array([1, 0])
    np.testing.assert_allclose(lm.true_loss(src, dst, 0.0, dist=[0.0, 8.4]), [0.0, 0.5])
    np.testing.assert_allclose(lm.mean_loss(src, dst, 0.0, dist=[4.2, 8.4]), [0.125, 0.5])
    with pytest.raises(ValueError, match="dist"):
        lm.drop(src, dst, [1, 2], t=0.0)
    out = lm.drop(
        src[:, None], dst[:, None], np.arange(20_000)[None, :], t=0.0, dist=np.array([[0.0], [8.4]])
    )
    assert not out[0].any()
    assert abs(out[1].mean() - 0.5) < _binom_tol(0.5, 20_000)


def test_loss_model_input_errors() -> None:
    lm = LossModel(Bernoulli(0.5))
    with pytest.raises(ValueError, match="src"):
        lm.drop([-1], [2], [0], t=0.0)
    with pytest.raises(TypeError, match="seq"):
        lm.drop([1], [2], [0.5], t=0.0)
    with pytest.raises(ValueError, match="finite time"):
        lm.drop([1], [2], [0], t=math.nan)
    with pytest.raises(ValueError, match="override key"):
        LossModel(Bernoulli(0.5), {(1, 1): NoLoss()})
    assert lm.drop(1, 2, 3, t=0.0).shape == ()


# ------------------------------------------------------------------ parsing


@pytest.mark.parametrize(
    ("spec", "start", "model"),
    [
        ("none", 0.0, NoLoss()),
        ("none@10", 10.0, NoLoss()),
        ("bernoulli:0.7@3", 3.0, Bernoulli(0.7)),
        (" Bernoulli : 0.25 ", 0.0, Bernoulli(0.25)),
        ("ge:0.1,0.3", 0.0, GilbertElliott(0.1, 0.3)),
        ("ge:0.1,0.3,0.05,0.9@2.5", 2.5, GilbertElliott(0.1, 0.3, 0.05, 0.9)),
        ("distance:0,0.5", 0.0, DistanceLoss(0.0, 0.5)),
        ("distance:0.1,0.9,3", 0.0, DistanceLoss(0.1, 0.9, 3.0)),
        ("distance:0.1,0.9,3,10@1", 1.0, DistanceLoss(0.1, 0.9, 3.0, 10.0)),
    ],
)
def test_parse_loss_spec_valid(spec: str, start: float, model: object) -> None:
    assert parse_loss_spec(spec) == (start, model)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("gauss:0.1", "unknown model 'gauss'; known models: none, bernoulli, ge, distance"),
        ("", "missing model name"),
        ("@3", "missing model name"),
        ("bernoulli", "takes 1 argument"),
        ("bernoulli:0.1,0.2", "takes 1 argument"),
        ("none:0.5", "takes 0 argument"),
        ("ge:0.1", "takes 2 or 4 argument"),
        ("ge:0.1,0.2,0.3", "takes 2 or 4 argument"),
        ("distance:0.1", "takes 2 or 3 or 4 argument"),
        ("bernoulli:1.5", "P = 1.5 is not a probability"),
        ("bernoulli:-0.1", "P = -0.1 is not a probability"),
        ("ge:0.1,2", "P_BG = 2 is not a probability"),
        ("ge:0,0", "both be 0"),
        ("bernoulli:abc", "P = 'abc' is not a number"),
        ("bernoulli:0.1@soon", "START_S = 'soon' is not a number"),
        ("bernoulli:0.1@-3", "START_S must be a finite time >= 0"),
        ("bernoulli:0.1@inf", "START_S must be a finite time >= 0"),
        ("bernoulli:nan", "not a probability"),
        ("ge:0.1,,0.3,0.4", "empty argument"),
        ("distance:0,0.5,-2", "exponent must be a positive"),
    ],
)
def test_parse_loss_spec_errors(spec: str, message: str) -> None:
    with pytest.raises(ValueError) as exc:
        parse_loss_spec(spec)
    text = str(exc.value)
    assert message in text
    assert GRAMMAR in text  # the grammar is restated
    assert repr(spec) in text


prob = st.floats(0.0, 1.0)
models = st.one_of(
    st.just(NoLoss()),
    st.builds(Bernoulli, prob),
    st.builds(GilbertElliott, st.floats(0.001, 1.0), st.floats(0.001, 1.0), prob, prob),
    st.builds(DistanceLoss, prob, prob, st.floats(0.1, 5.0), st.floats(0.5, 50.0)),
)


@settings(max_examples=100, deadline=None)
@given(model=models, start=st.floats(0.0, 1e6))
def test_spec_round_trip(model: object, start: float) -> None:
    spec = f"{model.spec()}@{start!r}"  # type: ignore[attr-defined]
    assert parse_loss_spec(spec) == (start, model)


def test_parse_loss_specs_schedule() -> None:
    sched = parse_loss_specs(["bernoulli:0.1", "ge:0.1,0.3@5", "none@10"])
    assert sched.model_at(0) == Bernoulli(0.1)
    assert sched.model_at(7) == GilbertElliott(0.1, 0.3)
    assert sched.model_at(10) == NoLoss()
    assert parse_loss_specs(sched.specs()) == sched
    assert parse_loss_specs([]) == LossSchedule()
    assert parse_loss_specs("bernoulli:0.5") == LossSchedule.constant(Bernoulli(0.5))
    with pytest.raises(ValueError, match="two loss schedule entries start at 3") as exc:
        parse_loss_specs(["bernoulli:0.1@3", "none@3"])
    assert GRAMMAR in str(exc.value)


def test_link_keys() -> None:
    assert parse_link_key("3->4") == (3, 4)
    assert parse_link_key(" 10 -> 2 ") == (10, 2)
    assert format_link_key(3, 4) == "3->4"
    for bad in ["3-4", "3->", "->4", "a->b", "-1->2", "3->4->5", "3 4", "1.5->2", ""]:
        with pytest.raises(ValueError, match="SRC->DST"):
            parse_link_key(bad)
    with pytest.raises(ValueError, match="two different robots"):
        parse_link_key("3->3")


def test_parse_link_overrides() -> None:
    ov = parse_link_overrides({"3->4": ["bernoulli:0.9"], "4->3": "ge:0.1,0.3@2"})
    assert ov == {
        (3, 4): LossSchedule.constant(Bernoulli(0.9)),
        (4, 3): LossSchedule(((2.0, GilbertElliott(0.1, 0.3)),)),
    }
    with pytest.raises(ValueError, match="bad link key '3-4'"):
        parse_link_overrides({"3-4": ["bernoulli:0.9"]})
    with pytest.raises(ValueError, match=r"link '3->4': bad loss spec 'bernoulli:2'"):
        parse_link_overrides({"3->4": ["bernoulli:2"]})
    with pytest.raises(ValueError, match=r"link '3->4': expected a loss spec string"):
        parse_link_overrides({"3->4": 0.9})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="more than once"):
        parse_link_overrides({"3->4": "none", " 3 -> 4": "none"})
    with pytest.raises(ValueError, match="mapping"):
        parse_link_overrides(["3->4"])  # type: ignore[arg-type]
