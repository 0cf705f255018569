"""Tests of the per-link packet-loss-rate estimator (paper §3.3, fdi/core/plr.py).

With the default PLRParams and fixed seeds: the estimate tracks Bernoulli and
Gilbert-Elliott links and steps of the loss rate within asserted bounds (``-s`` prints
the figures; docs/design.md §6.1 reports them); the MAP is the argmax of likelihood times
prior (scipy as the oracle); refits are deterministic, bounded and FIFO; degenerate links
and bad input; SeqCounter's invariants by hypothesis, and its counts against a
dict-and-set reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, stats

from fdi.core import plr
from fdi.core.plr import (
    PLREstimator,
    PLRParams,
    fit_mixture,
    log_prior_on_grid,
    make_grid,
    map_estimate,
    mixture_log_density,
)
from fdi.core.seqcount import SeqCounter

N = 20  # packets per window (PLRParams().window_ticks, one broadcast per tick)


def feed(est: PLREstimator, keys: np.ndarray, lost: np.ndarray) -> np.ndarray:
    """Feed windows (lost counts, shape links x windows); return estimates per window."""
    out = np.empty(lost.shape)
    for w in range(lost.shape[1]):
        est.observe(keys, np.full(keys.size, N), N - lost[:, w])
        est.refit_pending()
        out[:, w] = est.estimate(keys)
    return out


def gilbert_elliott(rng: np.random.Generator, links: int, n: int, p_gb: float, p_bg: float):
    """Drops (links x n) of a two-state channel: lose every packet in bad, none in good."""
    bad = rng.random(links) < p_gb / (p_gb + p_bg)  # start in the stationary law
    drops = np.empty((links, n), dtype=bool)
    u = rng.random((links, n))
    for t in range(n):
        drops[:, t] = bad
        bad = np.where(bad, u[:, t] >= p_bg, u[:, t] < p_gb)
    return drops


# --------------------------------------------------------------------- tracking
@pytest.mark.parametrize("p", [0.1, 0.5, 0.8])
def test_bernoulli_rate_is_tracked(p: float) -> None:
    rng = np.random.default_rng(int(p * 100))
    links, windows, warm = 10, 100, 20
    lost = rng.binomial(N, p, size=(links, windows))
    est = feed(PLREstimator(), np.arange(links), lost)
    mae = np.mean(np.abs(est[:, warm:] - p))
    raw = np.mean(np.abs(lost[:, warm:] / N - p))
    print(f"Bernoulli p={p}: MAP MAE {mae:.3f}, raw-sample MAE {raw:.3f}")
    assert mae < 0.06
    assert mae < 0.8 * raw  # the GMM prior actually helps


def test_gilbert_elliott_fast_channel() -> None:
    rng = np.random.default_rng(7)
    links, windows, warm = 10, 200, 20
    drops = gilbert_elliott(rng, links, windows * N, 0.05, 0.2).reshape(links, windows, N)
    lost = drops.sum(axis=2)
    rate = lost / N
    est = feed(PLREstimator(), np.arange(links), lost)
    e, r = est[:, warm:], rate[:, warm:]
    mae_same = np.mean(np.abs(e - r))
    print(
        f"GE fast: MAE vs window {mae_same:.3f}, mean est {e.mean():.3f} vs drawn "
        f"{drops.mean():.3f}; imperfect {np.mean(e > 0.3):.3f} vs true {np.mean(r > 0.3):.3f}"
    )
    assert mae_same < 0.05
    assert abs(e.mean() - 0.2) < 0.05
    assert abs(e.mean() - drops.mean()) < 0.03
    assert abs(np.mean(e > 0.3) - np.mean(r > 0.3)) < 0.05


def test_gilbert_elliott_slow_channel_predicts_next_window() -> None:
    rng = np.random.default_rng(1)
    links, windows, warm = 10, 200, 20
    drops = gilbert_elliott(rng, links, windows * N, 0.005, 0.02).reshape(links, windows, N)
    rate = drops.mean(axis=2)
    est = feed(PLREstimator(), np.arange(links), drops.sum(axis=2))
    pred, nxt = est[:, warm:-1], rate[:, warm + 1 :]
    mae_next = np.mean(np.abs(pred - nxt))
    mae_const = np.mean(np.abs(drops.mean() - nxt))
    agree = np.mean((pred > 0.3) == (nxt > 0.3))
    print(f"GE slow: next-window MAE {mae_next:.3f} vs constant {mae_const:.3f}, agree {agree:.3f}")
    assert mae_next < 0.6 * mae_const
    assert agree > 0.8


def step_windows(p0: float, p1: float, seed: int, up: bool) -> np.ndarray:
    """Windows after a step p0 -> p1 (60 windows in) until each link's flag flips."""
    rng = np.random.default_rng(seed)
    links, pre, post = 10, 60, 20
    p = np.r_[np.full(pre, p0), np.full(post, p1)]
    lost = rng.binomial(N, p, size=(links, pre + post))
    e = PLREstimator()
    keys = np.arange(links)
    first = np.full(links, -1)
    for w in range(pre + post):
        e.observe(keys, np.full(links, N), N - lost[:, w])
        e.refit_pending()
        flag = e.imperfect(keys)
        np.testing.assert_array_equal(flag, e.estimate(keys) > e.params.threshold_m)
        if 20 <= w < pre:
            assert np.all(flag != up)  # settled on the pre-step side
        if w >= pre:
            first[(first < 0) & (flag == up)] = w - pre + 1
    assert np.all(first > 0), "the flag never flipped"
    return first


def test_step_up_flips_imperfect_within_two_windows() -> None:
    first = step_windows(0.05, 0.8, seed=3, up=True)
    print("step 0.05 -> 0.8: windows to imperfect", first)
    assert first.max() <= 2


def test_step_down_flips_back_within_two_windows() -> None:
    first = step_windows(0.8, 0.05, seed=4, up=False)
    print("step 0.8 -> 0.05: windows to perfect", first)
    assert first.max() <= 2


def test_mild_step_is_followed_after_one_refit() -> None:
    first = step_windows(0.05, 0.4, seed=5, up=True)
    print("step 0.05 -> 0.4: windows to imperfect", first)
    assert first.max() <= PLRParams().refit_every + 1


# --------------------------------------------------------------------- MAP == argmax
def test_map_is_argmax_of_likelihood_times_prior() -> None:
    rng = np.random.default_rng(11)
    samples = np.r_[rng.binomial(N, 0.05, 35), rng.binomial(N, 0.6, 15)] / N
    params = PLRParams(grid_points=1001)
    mix = fit_mixture(samples, params)
    assert mix.weights.size == 2  # BIC sees the two regimes
    assert sorted(np.round(mix.means, 1)) == pytest.approx([0.1, 0.6], abs=0.1)

    def gmm(x):
        return np.sum(mix.weights * stats.norm.pdf(x, mix.means, np.sqrt(mix.variances)))

    mass = integrate.quad(gmm, 0.0, 1.0, points=list(mix.means))[0]
    w = params.flat_weight

    def neg_post(x: float, s: int, r: int) -> float:
        return -stats.binom.pmf(r, s, 1.0 - x) * ((1 - w) * gmm(x) / mass + w)

    grid = make_grid(params)
    lp = log_prior_on_grid(mix, grid, w)
    # the numpy prior is the scipy density, up to nothing (it is normalised)
    fine = np.linspace(0.0, 1.0, 2001)
    np.testing.assert_allclose(
        np.exp(log_prior_on_grid(mix, fine, w)),
        [(1 - w) * gmm(x) / mass + w for x in fine],
        rtol=1e-4,
    )
    sent = np.array([20, 20, 20, 20, 20, 7, 40, 1])
    recv = np.array([20, 19, 12, 8, 0, 3, 30, 1])
    ours = map_estimate(sent, recv, lp, grid)
    for s, r, x_map in zip(sent, recv, ours, strict=True):
        brute = np.array([-neg_post(x, s, r) for x in fine])
        x0 = fine[np.argmax(brute)]
        lo, hi = max(0.0, x0 - 1e-3), min(1.0, x0 + 1e-3)
        res = optimize.minimize_scalar(neg_post, bounds=(lo, hi), args=(s, r), method="bounded")
        x_star = res.x if -res.fun >= brute.max() else x0
        assert abs(x_map - x_star) <= 1.0 / (params.grid_points - 1), (s, r, x_map, x_star)
        # and it is the best grid point of the scipy posterior
        on_grid = np.array([-neg_post(x, s, r) for x in grid])
        assert -neg_post(x_map, s, r) >= on_grid.max() * (1 - 1e-9)


def test_mixture_log_density_matches_scipy() -> None:
    x = np.linspace(-0.5, 1.5, 41)
    w, mu, var = np.array([0.3, 0.7]), np.array([0.1, 0.8]), np.array([0.01, 0.002])
    ref = np.log(
        w[0] * stats.norm.pdf(x, mu[0], 0.1) + w[1] * stats.norm.pdf(x, mu[1], var[1] ** 0.5)
    )
    np.testing.assert_allclose(mixture_log_density(x, w, mu, var), ref, rtol=1e-10)


def test_bic_picks_one_component_for_one_regime() -> None:
    rng = np.random.default_rng(2)
    mix = fit_mixture(rng.binomial(N, 0.3, 50) / N, PLRParams())
    assert mix.weights.size == 1
    assert mix.means[0] == pytest.approx(0.3, abs=0.05)


# --------------------------------------------------------------------- determinism
def run_sequence(order_seed: int | None) -> tuple[np.ndarray, list]:
    rng = np.random.default_rng(5)
    est = PLREstimator(PLRParams(refit_budget=1))
    keys = np.array([907, 3, 55, 12, 40001, 8])
    rates = np.array([0.0, 0.1, 0.35, 0.6, 0.9, 0.2])
    shuffle = np.random.default_rng(order_seed) if order_seed is not None else None
    out = []
    for w in range(40):
        lost = rng.binomial(N, rates)
        idx = np.arange(keys.size) if shuffle is None else shuffle.permutation(keys.size)
        est.observe(keys[idx], np.full(keys.size, N)[idx], (N - lost)[idx])
        if w % 3 == 0:
            est.refit_pending(1)
        out.append(est.estimate(keys))
    return np.array(out), [est.mixture(int(k)) for k in keys]


def test_deterministic_and_independent_of_key_order() -> None:
    a, mix_a = run_sequence(None)
    b, mix_b = run_sequence(None)
    c, mix_c = run_sequence(99)  # same windows, keys in another order in each call
    assert a.tobytes() == b.tobytes() == c.tobytes()
    for ma, mb, mc in zip(mix_a, mix_b, mix_c, strict=True):
        assert ma is not None
        for f in ("weights", "means", "variances"):
            ga, gb, gc = (getattr(m, f) for m in (ma, mb, mc))
            assert ga.tobytes() == gb.tobytes() == gc.tobytes()


def test_refits_are_bounded_fifo_and_scoring_never_fits(monkeypatch) -> None:
    params = PLRParams(refit_budget=0)
    est = PLREstimator(params)
    keys = np.array([9, 2, 5, 7, 1])

    def forbidden(*args, **kwargs):
        raise AssertionError("EM run on the hot path")

    import sklearn.mixture

    monkeypatch.setattr(sklearn.mixture, "GaussianMixture", forbidden)
    monkeypatch.setattr(plr.gmm, "em_fit", forbidden)
    for _ in range(params.min_samples):
        est.observe(keys, np.full(5, N), np.full(5, N - 2))
        est.estimate(keys)
        est.imperfect(keys)
    assert est.pending_refits == 5
    monkeypatch.undo()
    order = []
    real = plr.fit_mixture

    def spy(samples, p):
        order.append(samples.size)
        return real(samples, p)

    monkeypatch.setattr(plr, "fit_mixture", spy)
    assert est.refit_pending(2) == 2
    assert est.pending_refits == 3
    assert [k for k in keys if est.mixture(int(k)) is not None] == [2, 1]  # lowest keys first
    assert est.refit_pending() == 3 and est.pending_refits == 0
    # refit_budget = 1: one refit per observe call, at most
    est2 = PLREstimator(PLRParams(refit_budget=1))
    for _ in range(params.min_samples):
        est2.observe(keys, np.full(5, N), np.full(5, N - 2))
    assert est2.pending_refits == 4
    assert len(order) == 5 + 1


def test_refit_between_windows_updates_the_estimate() -> None:
    est = PLREstimator(PLRParams(refit_budget=0))
    k = np.array([6])
    lost = [2, 1, 3, 2, 2, 1, 2, 3, 2, 1, 2, 2, 4]  # ~0.1, then a 0.2 window
    for n_lost in lost:
        est.observe(k, np.array([N]), np.array([N - n_lost]))
    assert est.estimate(k)[0] == pytest.approx(0.2)  # flat prior: ML of the last window
    assert est.pending_refits == 1 and est.refit_pending() == 1
    after = est.estimate(k)[0]
    expected = map_estimate(np.array([N]), np.array([N - 4]), est.log_prior(6), est.grid)[0]
    assert after == expected
    assert 0.11 < after < 0.16  # pulled towards the link's history


# --------------------------------------------------------------------- degenerate cases
def test_perfect_link_estimates_zero_and_is_not_imperfect() -> None:
    est = PLREstimator()
    k = np.array([4])
    for _ in range(60):
        est.observe(k, np.array([N]), np.array([N]))
        est.refit_pending()
        assert est.estimate(k)[0] == 0.0
        assert not est.imperfect(k)[0]
    mix = est.mixture(4)
    assert mix is not None and mix.weights.size == 1
    assert mix.means[0] == 0.0
    assert mix.variances[0] == pytest.approx(est.params.var_floor)
    # one lossy window on a long-perfect link does not flip it
    est.observe(k, np.array([N]), np.array([N - 3]))
    assert 0.0 <= est.estimate(k)[0] < 0.1 and not est.imperfect(k)[0]


def test_constant_lossy_link() -> None:
    est = PLREstimator()
    k = np.array([1])
    for _ in range(30):
        est.observe(k, np.array([N]), np.array([N // 2]))
        est.refit_pending()
    assert est.estimate(k)[0] == pytest.approx(0.5)
    assert est.imperfect(k)[0]
    assert est.mixture(1).weights.size == 1


def test_flat_prior_before_enough_samples_gives_ml() -> None:
    est = PLREstimator()
    keys = np.array([10, 11, 12])
    est.observe(keys, np.array([20, 20, 8]), np.array([15, 4, 8]))
    assert est.mixture(10) is None
    np.testing.assert_allclose(est.estimate(keys), [0.25, 0.8, 0.0])
    np.testing.assert_array_equal(est.imperfect(keys), [False, True, False])


def test_sent_zero_keeps_estimate_and_history() -> None:
    est = PLREstimator()
    k = np.array([3])
    est.observe(k, np.array([20]), np.array([14]))
    before = est.estimate(k).copy()
    est.observe(k, np.array([0]), np.array([0]))
    np.testing.assert_array_equal(est.estimate(k), before)
    assert est.samples(3).tolist() == [pytest.approx(0.3)]
    # a link first seen with sent == 0 stays unknown
    est.observe(np.array([8]), np.array([0]), np.array([0]))
    assert np.isnan(est.estimate(np.array([8]))[0])


def test_unknown_and_late_links_and_drop() -> None:
    est = PLREstimator()
    keys = np.array([1, 2])
    assert np.all(np.isnan(est.estimate(keys)))
    assert np.all(est.imperfect(keys))  # never heard: packet mode impossible
    assert not np.any(PLREstimator(PLRParams(unknown_imperfect=False)).imperfect(keys))
    for w in range(30):
        if w < 15:
            est.observe(np.array([1]), np.array([N]), np.array([N]))
        else:  # link 2 appears later
            est.observe(keys, np.array([N, N]), np.array([N, N - 12]))
        est.refit_pending()
    assert est.estimate(np.array([1]))[0] == 0.0
    assert est.estimate(np.array([2]))[0] == pytest.approx(0.6, abs=0.1)
    assert est.imperfect(keys).tolist() == [False, True]
    est.drop(np.array([2, 77]))
    assert np.isnan(est.estimate(np.array([2]))[0])
    assert est.samples(2).size == 0 and est.mixture(2) is None
    est.observe(np.array([2]), np.array([N]), np.array([N]))
    assert est.estimate(np.array([2]))[0] == 0.0  # fresh state, flat prior
    assert est.samples(2).tolist() == [0.0]
    assert est.keys().tolist() == [1, 2]


def test_many_links_grow_storage() -> None:
    est = PLREstimator()
    keys = np.arange(0, 3000, 30)  # 100 links: several capacity doublings
    rng = np.random.default_rng(0)
    lost = rng.binomial(N, 0.5, size=100)
    est.observe(keys, np.full(100, N), N - lost)
    np.testing.assert_allclose(est.estimate(keys), lost / N)


def test_input_validation() -> None:
    est = PLREstimator()
    with pytest.raises(ValueError):
        est.observe(np.array([1]), np.array([-1]), np.array([0]))
    with pytest.raises(ValueError):
        est.observe(np.array([1, 1]), np.array([5, 5]), np.array([5, 5]))
    with pytest.raises(ValueError):
        est.observe(np.array([1]), np.array([5, 5]), np.array([5]))
    est.observe(np.array([1]), np.array([5]), np.array([9]))  # received > sent: clipped
    assert est.estimate(np.array([1]))[0] == 0.0
    with pytest.raises(ValueError):
        PLRParams(threshold_m=1.5)
    with pytest.raises(ValueError):
        PLRParams(min_samples=0)
    assert dataclasses.replace(PLRParams(), grid_points=11).grid_points == 11


def test_short_windows_do_not_enter_the_prior() -> None:
    est = PLREstimator()
    est.observe(np.array([1]), np.array([2]), np.array([0]))
    assert est.samples(1).size == 0
    assert est.estimate(np.array([1]))[0] == 1.0  # but the likelihood still counts


# --------------------------------------------------------------------- SeqCounter
def test_seqcounter_counts_losses_duplicates_and_reordering() -> None:
    sc = SeqCounter()
    sc.on_packets(np.array([5, 6]), np.array([100, 0]))  # first packets of two links
    sc.on_packets(np.array([5, 5]), np.array([102, 102]))  # 101 lost, 102 duplicated
    sc.on_packets(np.array([5, 6]), np.array([101, 2]))  # 101 arrives late, 6: 1 lost
    k, s, r = sc.close_window()
    assert k.tolist() == [5, 6]
    assert s.tolist() == [3, 3]  # 5: 100..102; 6: 0..2
    assert r.tolist() == [3, 2]
    sc.on_packets(np.array([5, 5]), np.array([101, 106]))  # 101 is from the last window
    sc.on_packets(np.array([6]), np.array([3]))
    k, s, r = sc.close_window()
    assert s.tolist() == [4, 1]  # 5: 103..106 sent, only 106 received
    assert r.tolist() == [1, 1]


def test_seqcounter_silent_window_and_gap_across_windows() -> None:
    sc = SeqCounter(silent_rate=1.0)
    for q in range(1, 6):
        sc.on_packets(np.array([1]), np.array([q]))
    assert [a.tolist() for a in sc.close_window()] == [[1], [5], [5]]
    for _ in range(5):  # nothing heard for a whole window: charged as 5 lost
        sc.on_packets(np.array([], dtype=np.int64), np.array([], dtype=np.int64))
    assert [a.tolist() for a in sc.close_window()] == [[1], [5], [0]]
    for q in (13, 14, 15):  # 6..12 lost; 6..10 already charged
        sc.on_packets(np.array([1]), np.array([q]))
    sc.on_packets(np.array([], dtype=np.int64), np.array([], dtype=np.int64))
    sc.on_packets(np.array([], dtype=np.int64), np.array([], dtype=np.int64))
    assert [a.tolist() for a in sc.close_window()] == [[1], [5], [3]]
    # without silent_rate a silent window carries no information
    sc2 = SeqCounter(silent_rate=None)
    sc2.on_packets(np.array([1]), np.array([0]))
    sc2.close_window()
    sc2.on_packets(np.array([], dtype=np.int64), np.array([], dtype=np.int64))
    assert [a.tolist() for a in sc2.close_window()] == [[1], [0], [0]]
    sc2.on_packets(np.array([1]), np.array([9]))
    assert [a.tolist() for a in sc2.close_window()] == [[1], [9], [1]]
    sc2.drop(np.array([1, 4]))
    assert sc2.close_window()[0].size == 0


def test_seqcounter_feeds_estimator_end_to_end() -> None:
    """Per-tick Bernoulli drops -> SeqCounter -> PLREstimator, and a sender that dies."""
    rng = np.random.default_rng(8)
    rates = np.array([0.0, 0.2, 0.6])
    senders = np.array([0, 1, 2])
    sc, est = SeqCounter(), PLREstimator()
    window = est.params.window_ticks
    for tick in range(1, 60 * window + 1):
        alive = senders != 2 if tick > 40 * window else np.ones(3, dtype=bool)
        got = alive & (rng.random(3) >= rates)
        sc.on_packets(senders[got], np.full(got.sum(), tick))
        if tick % window == 0:
            k, s, r = sc.close_window()
            est.observe(k, s, r)
            est.refit_pending()
            if tick == 40 * window:
                e = est.estimate(senders)
                assert e[0] == 0.0 and abs(e[1] - 0.2) < 0.1 and abs(e[2] - 0.6) < 0.15
                assert est.imperfect(senders).tolist() == [False, False, True]
    e = est.estimate(senders)
    assert e[2] == 1.0  # the dead sender shows as total loss, not a frozen estimate
    assert est.imperfect(senders).tolist() == [False, False, True]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(  # per tick: a list of (link, seq offset) arrivals, in any order, with repeats
        st.lists(st.tuples(st.integers(0, 2), st.integers(0, 40)), max_size=6),
        min_size=1,
        max_size=40,
    ),
    st.integers(1, 7),
)
def test_seqcounter_invariants(ticks, window) -> None:
    sc = SeqCounter(silent_rate=None)
    totals: dict[int, list[int]] = {}
    first: dict[int, int] = {}
    top: dict[int, int] = {}
    for t, arrivals in enumerate(ticks, start=1):
        ks = np.array([a[0] for a in arrivals], dtype=np.int64)
        qs = np.array([a[1] for a in arrivals], dtype=np.int64)
        for k, q in zip(ks.tolist(), qs.tolist(), strict=True):
            first.setdefault(k, q)
            if q >= first[k]:
                top[k] = max(top.get(k, q), q)
        sc.on_packets(ks, qs)
        if t % window == 0 or t == len(ticks):
            for k, s, r in zip(*sc.close_window(), strict=True):
                assert 0 <= r <= s
                tot = totals.setdefault(int(k), [0, 0])
                tot[0] += int(s)
                tot[1] += int(r)
    for k, (s_tot, r_tot) in totals.items():
        assert s_tot == top[k] - first[k] + 1  # every send is charged exactly once
        assert r_tot <= s_tot


class ReferenceSeqCounter:
    """The definition of ``SeqCounter``'s counts, link by link with dicts and sets: the
    oracle the vectorised class is checked against."""

    def __init__(self, silent_rate: float | None = 1.0) -> None:
        self.silent_rate = silent_rate
        self._base: dict[int, int] = {}  # highest seq accounted for at the last close
        self._top: dict[int, int] = {}  # highest seq seen so far
        self._got: dict[int, set[int]] = {}  # distinct seqs > base received this window
        self._debt: dict[int, int] = {}  # sends charged during silent windows
        self._ticks = 0

    def on_packets(self, keys: np.ndarray, seqs: np.ndarray) -> None:
        ks = np.asarray(keys, dtype=np.int64).reshape(-1)
        ss = np.asarray(seqs, dtype=np.int64).reshape(-1)
        self._ticks += 1
        for k, q in zip(ks.tolist(), ss.tolist(), strict=True):
            if k not in self._base:
                self._base[k] = q - 1
                self._top[k] = q - 1
                self._got[k] = set()
                self._debt[k] = 0
            if q <= self._base[k]:
                continue
            self._got[k].add(q)
            if q > self._top[k]:
                self._top[k] = q

    def close_window(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """End the window: (keys sorted, sent, received) for every link heard so far."""
        keys = sorted(self._base)
        sent = np.zeros(len(keys), dtype=np.int64)
        recv = np.zeros(len(keys), dtype=np.int64)
        for i, k in enumerate(keys):
            got = self._got[k]
            if got:
                n_recv = len(got)
                delta = self._top[k] - self._base[k]
                sent[i] = max(delta - self._debt[k], n_recv)
                recv[i] = n_recv
                self._debt[k] = 0
                self._base[k] = self._top[k]
                got.clear()
            elif self.silent_rate is not None:
                charged = round(self.silent_rate * self._ticks)
                sent[i] = charged
                self._debt[k] += charged
        self._ticks = 0
        return np.array(keys, dtype=np.int64), sent, recv

    def drop(self, keys: np.ndarray) -> None:
        """Forget these links; unknown keys are ignored."""
        for k in np.asarray(keys, dtype=np.int64).reshape(-1).tolist():
            for d in (self._base, self._top, self._got, self._debt):
                d.pop(k, None)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([1.0, None]), st.booleans())
def test_seqcounter_counts_as_the_reference_per_robot(seed: int, silent: float | None,
                                                     messy: bool) -> None:
    """Random traffic to 6 robots from 8 senders over 12 windows: losses, senders that
    start late or go silent, links that come and go, and (``messy``) duplicates,
    reordering, late seqs and several packets of a link in one tick. The counts
    equal, link by link, those of one ReferenceSeqCounter per robot fed that robot's
    packets."""
    rng = np.random.default_rng(seed)
    robots, senders, window = 6, 8, 5
    bank = SeqCounter(silent_rate=silent, capacity=2)  # tiny rows: growth is tested
    per_robot = [ReferenceSeqCounter(silent_rate=silent) for _ in range(robots)]
    seq = np.zeros(senders, dtype=np.int64)
    for tick in range(12 * window):
        seq += 1
        got_r, got_s, got_q = [], [], []
        for r in range(robots):
            for s in range(senders):
                if rng.random() < (0.5 if s % 3 else 0.05) and not (s == 2 and tick > 30):
                    got_r.append(r)
                    got_s.append(s)
                    got_q.append(int(seq[s]))
                    if messy and rng.random() < 0.2:  # a second, older or repeated one
                        got_r.append(r)
                        got_s.append(s)
                        got_q.append(int(seq[s] - rng.integers(0, 8)))
        order = rng.permutation(len(got_r)) if messy else np.arange(len(got_r))
        r_a = np.array(got_r, dtype=np.int64)[order]
        s_a = np.array(got_s, dtype=np.int64)[order]
        q_a = np.array(got_q, dtype=np.int64)[order]
        bank.on_packets(r_a * 100 + s_a, q_a)
        for r in range(robots):
            per_robot[r].on_packets(s_a[r_a == r], q_a[r_a == r])
        if tick % window == window - 1:
            keys, sent, recv = bank.close_window()
            want = [(r * 100 + k, s, v) for r in range(robots)
                    for k, s, v in zip(*(a.tolist() for a in per_robot[r].close_window()),
                                       strict=True)]
            assert list(zip(keys.tolist(), sent.tolist(), recv.tolist(), strict=True)) == want
        if tick == 40:
            bank.drop(np.array([103, 205, 999]))
            per_robot[1].drop(np.array([3]))
            per_robot[2].drop(np.array([5]))
