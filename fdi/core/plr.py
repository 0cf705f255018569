"""Packet-loss-rate (PLR) estimation per link (paper §3.3, eqs. 18-24; docs/design.md §4.9).

For every directed link j -> i, as seen by the receiver i:

1. :class:`fdi.core.seqcount.SeqCounter` turns the sequence numbers of the packets that
   reached i into ``sent`` and ``received`` counts per window; one sample of the PLR is
   ``x(t) = 1 - received / sent`` (paper §3.3).
2. :class:`PLREstimator` keeps the last ``history`` samples of each link and fits their
   distribution with a Gaussian mixture by EM (eqs. 18-22; :mod:`fdi.core.gmm`, a numpy
   port of scikit-learn's ``GaussianMixture``, or that class itself with ``em="sklearn"``;
   1..``max_components`` components, the number chosen by BIC). That mixture is the prior
   ``g(x)``.
3. The PLR of the next window is the MAP estimate (eqs. 23-24): the argmax over a grid on
   [0, 1] of ``Binomial(received | sent, 1 - x) * g(x)`` for the window that just closed,
   vectorised over links in numpy. The link is *imperfect* when the estimate exceeds the
   threshold ``m`` (then its neighbour is checked in sensor mode, paper §3.2, otherwise
   in packet mode, paper §3.1).

Choices the paper leaves open (the reasons: docs/design.md §6):

* The prior is **per link**, fitted to that link's own history. Until a link has
  ``min_samples`` usable samples its prior is flat, so the MAP is the window's
  maximum-likelihood value ``1 - received / sent``.
* The prior is a *defensive* mixture ``(1 - flat_weight) * GMM + flat_weight * U[0, 1]``,
  the GMM part renormalised over [0, 1], so a window whose likelihood is overwhelming
  wins within that window when a link suddenly goes bad.
* Variances are floored by ``var_floor``. Samples from windows with fewer than
  ``min_sent_sample`` packets sent enter the likelihood but not the history. A window
  with ``sent == 0`` carries no information: the link's estimate is kept.
* A link becomes *due* for a refit ``refit_every`` windows after its last one (and at its
  first ``min_samples``-th sample); due links wait in a FIFO (ties in key order), at most
  ``refit_budget`` refits run per :meth:`PLREstimator.observe` call, and
  :meth:`PLREstimator.refit_pending` drains more on ticks where no window closes. EM is
  initialised deterministically (weights 1/k, means at quantiles of the distinct sample
  values, variance var/k + floor), so the same sequence of calls gives bit-identical
  estimates. Each link's log-prior is tabulated on the grid at refit time, so scoring
  needs no EM.
* The module imports neither scikit-learn nor scipy; ``PLRParams.em = "sklearn"`` runs
  the same EM with scikit-learn's ``GaussianMixture`` (imported on first use).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from fdi.core import gmm
from fdi.core.gmm import logsumexp

FloatArray = np.ndarray
IntArray = np.ndarray
BoolArray = np.ndarray

WINDOW_PHASES = ("aligned", "robot")


@dataclass(frozen=True)
class PLRParams:
    """Parameters of the per-link PLR estimator (paper §3.3, eqs. 18-24); why these
    values: docs/design.md §6.

    Attributes
    ----------
    window_ticks : int
        Ticks per PLR sample window (0.2 s at T = 0.01 s, ~20 packets).
    history : int
        Samples per link the prior is fitted to (50: 10 s of history).
    refit_every : int
        Windows between two refits of one link's mixture (5: 1 s).
    max_components : int
        Most Gaussian components (eq. 18), chosen among 1..3 by BIC.
    threshold_m : float
        The PLR threshold m of §3.3: a link whose estimate exceeds it is imperfect and
        checked in sensor mode, 0.3.
    grid_points : int
        Points of the MAP grid on [0, 1] (eq. 24), 201.
    min_samples : int
        Usable samples before a link's first fit (flat prior before).
    min_sent_sample : int
        A window with fewer packets sent enters the likelihood, not the history.
    var_floor : float
        Floor of a component's variance (scikit-learn's ``reg_covar``), 1e-3.
    flat_weight : float
        Weight of the uniform part of the defensive prior, 0.05.
    max_iter, tol : int, float
        The EM's iteration budget and convergence tolerance (eqs. 19-22).
    refit_budget : int
        Refits run per ``PLREstimator.observe`` call.
    unknown_imperfect : bool
        A link never observed (no estimate) counts as imperfect.
    em : str
        The EM implementation: ``numpy`` (:mod:`fdi.core.gmm`) or ``sklearn``
        (scikit-learn's ``GaussianMixture``), the same fits.
    window_phase : str
        When a robot's windows close: ``aligned``, every robot at the ticks k > 0 with
        k mod ``window_ticks`` = 0; ``robot``, robot i at the ticks k > 0 with
        (k - i) mod ``window_ticks`` = 0, so the robots' window work and EM refits fall
        on different ticks (docs/design.md §3.3).
    """

    window_ticks: int = 20
    history: int = 50
    refit_every: int = 5
    max_components: int = 3
    threshold_m: float = 0.3
    grid_points: int = 201
    min_samples: int = 10
    min_sent_sample: int = 5
    var_floor: float = 1e-3
    flat_weight: float = 0.05
    max_iter: int = 50
    tol: float = 1e-4
    refit_budget: int = 1
    unknown_imperfect: bool = True
    em: str = "numpy"
    window_phase: str = "aligned"

    def __post_init__(self) -> None:
        if self.window_ticks < 1:
            raise ValueError("window_ticks must be >= 1")
        if self.history < 1 or self.refit_every < 1 or self.max_components < 1:
            raise ValueError("history, refit_every and max_components must be >= 1")
        if not 0.0 <= self.threshold_m <= 1.0:
            raise ValueError("threshold_m must lie in [0, 1]")
        if self.grid_points < 2:
            raise ValueError("grid_points must be >= 2")
        if not 1 <= self.min_samples <= self.history:
            raise ValueError("min_samples must lie in [1, history]")
        if self.var_floor <= 0.0:
            raise ValueError("var_floor must be > 0")
        if not 0.0 <= self.flat_weight <= 1.0:
            raise ValueError("flat_weight must lie in [0, 1]")
        if self.max_iter < 1 or self.tol <= 0.0 or self.refit_budget < 0:
            raise ValueError("max_iter >= 1, tol > 0 and refit_budget >= 0 required")
        if self.em not in ("numpy", "sklearn"):
            raise ValueError('em must be "numpy" or "sklearn"')
        if self.window_phase not in WINDOW_PHASES:
            raise ValueError(f"window_phase must be one of {', '.join(WINDOW_PHASES)}")


@dataclass(frozen=True)
class Mixture:
    """A fitted 1-D Gaussian mixture (eq. 18): weights rho_i, means, variances lambda_i."""

    weights: FloatArray
    means: FloatArray
    variances: FloatArray
    bic: float


def make_grid(params: PLRParams) -> FloatArray:
    """The MAP grid: ``grid_points`` equally spaced values of x on [0, 1], ends included."""
    return np.linspace(0.0, 1.0, params.grid_points)


def mixture_log_density(
    x: FloatArray, weights: FloatArray, means: FloatArray, variances: FloatArray
) -> FloatArray:
    """log of eq. (18), sum_i rho_i N(x; mu_i, lambda_i), at every x (numpy only)."""
    x = np.asarray(x, dtype=float)[..., None]
    w = np.asarray(weights, dtype=float)
    mu = np.asarray(means, dtype=float)
    var = np.asarray(variances, dtype=float)
    with np.errstate(divide="ignore"):
        logw = np.log(w)
    comp = logw - 0.5 * np.log(2.0 * np.pi * var) - 0.5 * (x - mu) ** 2 / var
    return logsumexp(comp, axis=-1)


def _trapezoid_weights(grid: FloatArray) -> FloatArray:
    dx = np.diff(grid)
    tw = np.zeros_like(grid)
    tw[:-1] += 0.5 * dx
    tw[1:] += 0.5 * dx
    return tw


def log_prior_on_grid(mixture: Mixture | None, grid: FloatArray, flat_weight: float) -> FloatArray:
    """log g(x) on ``grid``: (1 - w) * GMM renormalised over [0, 1] + w * U[0, 1].

    ``mixture=None`` gives the flat prior Beta(1, 1) (all zeros).
    """
    if mixture is None or flat_weight >= 1.0:
        return np.zeros_like(grid)
    logg = mixture_log_density(grid, mixture.weights, mixture.means, mixture.variances)
    peak = float(np.max(logg))
    mass = float(np.dot(_trapezoid_weights(grid), np.exp(logg - peak)))
    logg = logg - peak - np.log(mass)  # integrates to 1 over [0, 1]
    if flat_weight <= 0.0:
        return logg
    return np.logaddexp(np.log1p(-flat_weight) + logg, np.log(flat_weight))


def _fit_sklearn(
    X: FloatArray, weights0: FloatArray, means0: FloatArray, var0: FloatArray, params: PLRParams
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """One EM fit with scikit-learn's ``GaussianMixture``: (weights, means, variances, BIC)."""
    # Imported here, not at module level: only this (non-default) path needs
    # scikit-learn, and a robot process does not load it (docs/design.md §6.5).
    import sklearn
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    k = weights0.size
    gm = GaussianMixture(
        n_components=k,
        covariance_type="spherical",
        reg_covar=params.var_floor,
        max_iter=params.max_iter,
        tol=params.tol,
        n_init=1,
        init_params="random_from_data",
        weights_init=weights0,
        means_init=means0.reshape(k, 1),
        precisions_init=1.0 / var0,
        random_state=0,
    )
    with (
        warnings.catch_warnings(),
        sklearn.config_context(assume_finite=True, skip_parameter_validation=True),
    ):
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(X)
        bic = float(gm.bic(X))
    return (
        np.asarray(gm.weights_, dtype=float).copy(),
        np.asarray(gm.means_, dtype=float).reshape(-1).copy(),
        np.asarray(gm.covariances_, dtype=float).reshape(-1).copy(),
        bic,
    )


def initial_state(
    x: FloatArray, k: int, var_floor: float, distinct: FloatArray | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """EM's deterministic start for k components: (weights0, means0, var0), each (k,).

    Weights 1/k; means at the quantiles (i + 1/2)/k of the *distinct* values of ``x``
    (``distinct``, ``np.unique(x)`` if not given; the mean of ``x`` for k = 1); variances
    var(x)/k + var_floor.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    if k == 1:
        means0 = np.array([float(np.mean(x))])
    else:
        means0 = np.quantile(
            np.unique(x) if distinct is None else distinct, (np.arange(k) + 0.5) / k
        )
    var0 = float(np.var(x)) / k + var_floor
    return np.full(k, 1.0 / k), means0, np.full(k, var0)


def fit_mixture(samples: FloatArray, params: PLRParams) -> Mixture:
    """EM fit of eqs. (19)-(22), 1..max_components chosen by BIC.

    The EM is :func:`fdi.core.gmm.em_fit` (``params.em == "numpy"``) or scikit-learn's
    ``GaussianMixture`` (``"sklearn"``); the two agree to rounding. k is increased from 1
    while BIC improves (the first k whose BIC is not lower than k - 1's ends the search),
    so a unimodal link costs two EM fits, not three.

    Deterministic initialisation (no k-means, :func:`initial_state`): weights 1/k, means
    at the quantiles (i + 1/2)/k of the *distinct* sample values (so a run of identical
    samples does not start two components on the same point), variances
    var(x)/k + var_floor.
    """
    x = np.asarray(samples, dtype=float).reshape(-1)
    if x.size == 0:
        raise ValueError("fit_mixture needs at least one sample")
    X = x.reshape(-1, 1)
    distinct = np.unique(x)
    k_max = max(1, min(params.max_components, distinct.size, x.size // 5))
    best: Mixture | None = None
    for k in range(1, k_max + 1):
        weights0, means0, var0 = initial_state(x, k, params.var_floor, distinct)
        if params.em == "sklearn":
            weights, means, variances, bic = _fit_sklearn(X, weights0, means0, var0, params)
        else:
            fit = gmm.em_fit(
                x, weights0, means0, var0, params.var_floor, params.max_iter, params.tol
            )
            weights, means, variances, bic = fit.weights, fit.means, fit.variances, fit.bic
        if best is not None and bic >= best.bic:
            break  # BIC stopped improving: more components will not pay off either
        best = Mixture(weights=weights, means=means, variances=variances, bic=bic)
    assert best is not None
    return best


def xlogy(x: FloatArray, y: FloatArray) -> FloatArray:
    """x * log(y), 0 where x == 0 (also for y == 0), as ``scipy.special.xlogy``."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = x * np.log(y)
    return np.where((x == 0) & ~np.isnan(y), 0.0, out)


def binomial_log_likelihood(sent: IntArray, received: IntArray, grid: FloatArray) -> FloatArray:
    """log Binomial(received | sent, 1 - x) up to a constant in x, shape (n_links, n_grid)."""
    s = np.asarray(sent, dtype=float)[:, None]
    r = np.asarray(received, dtype=float)[:, None]
    return xlogy(s - r, grid[None, :]) + xlogy(r, 1.0 - grid[None, :])


def map_estimate(
    sent: IntArray, received: IntArray, log_prior: FloatArray, grid: FloatArray
) -> FloatArray:
    """Eq. (24): argmax over the grid of Binomial(received | sent, 1 - x) g(x), per link.

    ``log_prior`` is (n_grid,) or (n_links, n_grid). Ties go to the smallest x.
    """
    post = binomial_log_likelihood(sent, received, grid) + log_prior
    return grid[np.argmax(post, axis=1)]


def imperfect_given(est: FloatArray, params: PLRParams) -> BoolArray:
    """est > threshold_m per link; nan (no estimate) gives ``unknown_imperfect``."""
    return np.where(np.isnan(est), params.unknown_imperfect, est > params.threshold_m)


class PLREstimator:
    """Per-link PLR state for a dynamic set of links keyed by opaque integers.

    Call :meth:`observe` whenever windows close (typically all of a receiver's links at
    once, every ``window_ticks`` ticks), then read :meth:`estimate` / :meth:`imperfect`
    on any tick (they are table look-ups). Links can appear at any time and be removed
    with :meth:`drop`.
    """

    def __init__(self, params: PLRParams | None = None) -> None:
        self.params = params if params is not None else PLRParams()
        self.grid = make_grid(self.params)
        self._flat = log_prior_on_grid(None, self.grid, self.params.flat_weight)
        self._rows: dict[int, int] = {}
        self._free: list[int] = []
        self._cap = 0
        self._hist = np.zeros((0, self.params.history))
        self._hlen = np.zeros(0, dtype=np.int64)
        self._hpos = np.zeros(0, dtype=np.int64)
        self._since_fit = np.zeros(0, dtype=np.int64)
        self._fitted = np.zeros(0, dtype=bool)
        self._last_sent = np.zeros(0, dtype=np.int64)
        self._last_recv = np.zeros(0, dtype=np.int64)
        self._est = np.zeros(0)
        self._logprior = np.zeros((0, self.grid.size))
        self._mixtures: dict[int, Mixture] = {}
        self._queue: dict[int, None] = {}  # insertion-ordered FIFO of keys due for a refit

    # ----------------------------------------------------------------- bookkeeping
    def _grow(self, need: int) -> None:
        cap = max(8, self._cap)
        while cap < need:
            cap *= 2
        if cap == self._cap:
            return
        extra = cap - self._cap

        def pad(a: np.ndarray, fill: float | int | bool) -> np.ndarray:
            shape = (extra, *a.shape[1:])
            return np.concatenate([a, np.full(shape, fill, dtype=a.dtype)])

        self._hist = pad(self._hist, 0.0)
        self._hlen = pad(self._hlen, 0)
        self._hpos = pad(self._hpos, 0)
        self._since_fit = pad(self._since_fit, 0)
        self._fitted = pad(self._fitted, False)
        self._last_sent = pad(self._last_sent, 0)
        self._last_recv = pad(self._last_recv, 0)
        self._est = pad(self._est, np.nan)
        self._logprior = np.concatenate(
            [self._logprior, np.broadcast_to(self._flat, (extra, self.grid.size))]
        )
        self._free.extend(range(cap - 1, self._cap - 1, -1))  # pop() gives lowest first
        self._cap = cap

    def _row_of(self, key: int, create: bool) -> int:
        row = self._rows.get(key, -1)
        if row >= 0 or not create:
            return row
        if not self._free:
            self._grow(self._cap + 1)
        row = self._free.pop()
        self._reset_row(row)
        self._rows[key] = row
        return row

    def _reset_row(self, row: int) -> None:
        self._hist[row] = 0.0
        self._hlen[row] = 0
        self._hpos[row] = 0
        self._since_fit[row] = 0
        self._fitted[row] = False
        self._last_sent[row] = 0
        self._last_recv[row] = 0
        self._est[row] = np.nan
        self._logprior[row] = self._flat

    def _lookup(self, keys: IntArray) -> IntArray:
        ks = np.asarray(keys, dtype=np.int64).reshape(-1)
        return np.fromiter((self._rows.get(int(k), -1) for k in ks), dtype=np.int64, count=ks.size)

    def samples(self, key: int) -> FloatArray:
        """The link's stored PLR samples, oldest first (empty if unknown)."""
        row = self._rows.get(int(key), -1)
        if row < 0:
            return np.zeros(0)
        n, h = int(self._hlen[row]), self.params.history
        if n < h:
            return self._hist[row, :n].copy()
        pos = int(self._hpos[row])
        return np.concatenate([self._hist[row, pos:], self._hist[row, :pos]])

    def mixture(self, key: int) -> Mixture | None:
        """The link's current GMM prior, or None while the prior is flat."""
        return self._mixtures.get(int(key))

    def log_prior(self, key: int) -> FloatArray:
        """The link's log-prior on :attr:`grid` (the flat prior for unknown links)."""
        row = self._rows.get(int(key), -1)
        return (self._logprior[row] if row >= 0 else self._flat).copy()

    def keys(self) -> IntArray:
        """Known link keys, sorted."""
        return np.array(sorted(self._rows), dtype=np.int64)

    def table(self) -> tuple[IntArray, FloatArray]:
        """Every known link's key (sorted) and current estimate: ``estimate(keys())``."""
        keys = sorted(self._rows)
        rows = np.fromiter((self._rows[k] for k in keys), dtype=np.int64, count=len(keys))
        return np.array(keys, dtype=np.int64), self._est[rows]

    @property
    def pending_refits(self) -> int:
        return len(self._queue)

    # ----------------------------------------------------------------- main API
    def observe(self, keys: IntArray, sent: IntArray, received: IntArray) -> None:
        """Counts of the window that just closed, for these links (vectorised).

        Links absent from the call simply had no window closing. ``received`` is clipped
        to [0, sent]; a link with ``sent == 0`` keeps its estimate and history.
        """
        ks = np.asarray(keys, dtype=np.int64).reshape(-1)
        s = np.asarray(sent, dtype=np.int64).reshape(-1)
        r = np.asarray(received, dtype=np.int64).reshape(-1)
        if not ks.size == s.size == r.size:
            raise ValueError("keys, sent and received must have the same length")
        if np.any(s < 0):
            raise ValueError("sent must be >= 0")
        if np.unique(ks).size != ks.size:
            raise ValueError("duplicate keys in one observe() call")
        r = np.clip(r, 0, s)
        order = np.argsort(ks, kind="stable")  # key order: independent of caller's order
        ks, s, r = ks[order], s[order], r[order]
        info = s > 0
        ks, s, r = ks[info], s[info], r[info]
        if ks.size == 0:
            self.refit_pending(self.params.refit_budget)
            return
        rows = np.fromiter((self._row_of(int(k), True) for k in ks), dtype=np.int64, count=ks.size)
        p = self.params
        self._last_sent[rows] = s
        self._last_recv[rows] = r
        # history (ring buffer) of usable samples
        use = s >= p.min_sent_sample
        urows = rows[use]
        self._hist[urows, self._hpos[urows]] = 1.0 - r[use] / s[use]
        self._hpos[urows] = (self._hpos[urows] + 1) % p.history
        self._hlen[urows] = np.minimum(self._hlen[urows] + 1, p.history)
        self._since_fit[urows] += 1
        due = (self._hlen[urows] >= p.min_samples) & (
            ~self._fitted[urows] | (self._since_fit[urows] >= p.refit_every)
        )
        for k in ks[use][due]:
            self._queue.setdefault(int(k), None)
        # refits first, so a prior that includes this window is used at once
        self.refit_pending(p.refit_budget)
        self._est[rows] = map_estimate(s, r, self._logprior[rows], self.grid)

    def refit_pending(self, max_refits: int | None = None) -> int:
        """Run up to ``max_refits`` due refits (all if None), oldest first. Returns how many.

        A refitted link's estimate is recomputed from its last window with the new prior.
        """
        done = 0
        while self._queue and (max_refits is None or done < max_refits):
            key = next(iter(self._queue))
            del self._queue[key]
            row = self._rows[key]
            mix = fit_mixture(self.samples(key), self.params)
            self._mixtures[key] = mix
            self._logprior[row] = log_prior_on_grid(mix, self.grid, self.params.flat_weight)
            self._fitted[row] = True
            self._since_fit[row] = 0
            if self._last_sent[row] > 0:
                self._est[row] = map_estimate(
                    self._last_sent[row : row + 1],
                    self._last_recv[row : row + 1],
                    self._logprior[row],
                    self.grid,
                )[0]
            done += 1
        return done

    def estimate(self, keys: IntArray) -> FloatArray:
        """Current MAP estimate of the next window's PLR per key; nan for unknown links."""
        rows = self._lookup(keys)
        out = np.full(rows.size, np.nan)
        known = rows >= 0
        out[known] = self._est[rows[known]]
        return out

    def imperfect(self, keys: IntArray) -> BoolArray:
        """estimate > threshold_m; links without an estimate give ``unknown_imperfect``."""
        return self.imperfect_given(self.estimate(keys))

    def imperfect_given(self, est: FloatArray) -> BoolArray:
        """``imperfect`` from estimates already read with :meth:`estimate`."""
        return imperfect_given(est, self.params)

    def drop(self, keys: IntArray) -> None:
        """Forget these links (e.g. a neighbour that left); unknown keys are ignored."""
        for k in np.asarray(keys, dtype=np.int64).reshape(-1):
            key = int(k)
            row = self._rows.pop(key, -1)
            if row < 0:
                continue
            self._queue.pop(key, None)
            self._mixtures.pop(key, None)
            self._reset_row(row)
            self._free.append(row)
