"""1-D Gaussian mixture fitted by EM, in numpy only (paper §3.3, eqs. 18-22).

A port of scikit-learn's ``GaussianMixture(covariance_type="spherical", n_init=1,
reg_covar=R, max_iter=M, tol=TOL, weights_init=W, means_init=MU, precisions_init=P)``
``.fit(X)`` followed by ``.bic(X)``, for ``X`` of shape (n, 1) (scikit-learn 1.9.1,
``sklearn/mixture/_base.py`` and ``_gaussian_mixture.py``). The same operations are done
in the same order on arrays of the same shapes, so the results agree with scikit-learn's
to rounding (``tests/test_gmm.py`` checks 1e-9 on weights, means, variances and BIC),
without importing scikit-learn or scipy (why: docs/design.md §6.5).

**1-D only**: one feature, so "spherical" is just "one variance per component".

The algorithm, as scikit-learn runs it when all three initial parameters are given:

* No responsibility-based initialisation runs (``init_params`` and ``random_state`` are
  unused): the initial state is ``weights0``, ``means0`` and the precision Cholesky factors
  ``sqrt(1 / var0)``; nothing of it survives but through the first E-step.
* Iteration t = 1..max_iter: E-step (eqs. 19-20): per sample, the log of the weighted
  component densities, their logsumexp ``log p(x_n)`` and the log-responsibilities; the
  lower bound L_t is the mean of ``log p(x_n)`` *under the parameters before this
  iteration's M-step*. M-step (eqs. 21-22): ``N_k = sum_n r_nk + 10 eps``,
  ``mu_k = sum_n r_nk x_n / N_k``, ``lambda_k = sum_n r_nk x_n^2 / N_k - mu_k^2 + reg_covar``,
  ``rho_k = N_k / sum_j N_j``. Stop (converged) at the first t with ``|L_t - L_{t-1}| < tol``
  (``L_0 = -inf``), otherwise after ``max_iter`` iterations (not converged).
* The parameters kept are those of the last M-step (so one step past the parameters
  L_t was computed with). The BIC is ``-2 n mean_n log p(x_n) + (3k - 1) log n`` with
  those parameters.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

FloatArray = np.ndarray

_EPS = float(np.finfo(np.float64).eps)
_LOG_2PI = math.log(2 * math.pi)


class EMResult(NamedTuple):
    """Outcome of :func:`em_fit` (sklearn names in brackets)."""

    weights: FloatArray  # (k,) rho_k [weights_]
    means: FloatArray  # (k,) mu_k [means_[:, 0]]
    variances: FloatArray  # (k,) lambda_k, >= reg_covar up to rounding [covariances_]
    bic: float  # [bic(X)]
    converged: bool  # [converged_]
    n_iter: int  # iterations run [n_iter_]
    lower_bounds: FloatArray  # (n_iter,) L_1..L_n_iter [lower_bounds_]


def logsumexp(a: FloatArray, axis: int = -1) -> FloatArray:
    """log(sum(exp(a))) along ``axis``, the way scipy / scikit-learn compute it.

    The maximum is shifted out and its ties are counted (``log1p(rest / m) + log(m) +
    max``); a slice that is all -inf gives -inf, without warnings.
    """
    a = np.asarray(a, dtype=float)
    a_max = a.max(axis=axis, keepdims=True)
    is_max = a == a_max
    m = is_max.sum(axis=axis, keepdims=True, dtype=float)
    shift = np.where(np.isfinite(a_max), a_max, 0.0)
    s = np.exp(np.where(is_max, -np.inf, a) - shift).sum(axis=axis, keepdims=True)
    s = np.where(s == 0, s, s / m)
    return np.squeeze(np.log1p(s) + np.log(m) + a_max, axis=axis)


def _logsumexp_rows(a: FloatArray) -> FloatArray:
    """:func:`logsumexp` along axis 1 of a *finite* (n, k) array, the same operations
    minus the two that only matter for infinite maxima or empty sums (s == 0 gives
    s / m == 0 anyway)."""
    a_max = a.max(axis=1, keepdims=True)
    is_max = a == a_max
    m = is_max.sum(axis=1, keepdims=True, dtype=float)
    s = np.exp(np.where(is_max, -np.inf, a) - a_max).sum(axis=1, keepdims=True)
    return (np.log1p(s / m) + np.log(m) + a_max)[:, 0]


def _log_prob_resp(
    X: FloatArray, X2: FloatArray, weights: FloatArray, means: FloatArray, prec_chol: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eqs. (19)-(20): log p(x_n) (n,) and log-responsibilities (n, k).

    ``_estimate_log_gaussian_prob`` (spherical, one feature) + log weights, then
    ``_estimate_log_prob_resp``, operation for operation (``sum(means**2, axis=1)`` of a
    (k, 1) array is ``means[:, 0]**2``; ``outer(X2, p)`` is ``X2[:, None] * p``).
    ``X`` is (n, 1), ``X2`` (n, 1) its squares, ``means`` (k, 1). Every row has a finite
    maximum: the precisions are finite and > 0, and the weights > 0 after the first
    M-step (``N_k`` >= 10 eps); only a zero initial weight gives an infinite column.
    """
    precisions = prec_chol**2
    log_prob = means[:, 0] ** 2 * precisions - 2 * (X @ means.T * precisions) + X2 * precisions
    weighted = -0.5 * (_LOG_2PI + log_prob) + np.log(prec_chol) + np.log(weights)
    log_norm = _logsumexp_rows(weighted)
    with np.errstate(under="ignore"):
        log_resp = weighted - log_norm[:, None]
    return log_norm, log_resp


def _m_step(
    X: FloatArray, log_resp: FloatArray, reg_covar: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eqs. (21)-(22): new weights (k,), means (k, 1), variances (k,), precision Cholesky.

    ``_estimate_gaussian_parameters`` (spherical: the mean over one feature is that
    feature), weights normalised, ``_compute_precision_cholesky``.
    """
    resp = np.exp(log_resp)
    nk = resp.sum(axis=0) + 10 * _EPS
    resp_t = resp.T
    means = (resp_t @ X) / nk[:, None]
    variances = ((resp_t @ (X * X)) / nk[:, None] - means**2 + reg_covar)[:, 0]
    weights = nk / nk.sum()
    if (variances <= 0.0).any():
        raise ValueError("a component has a non-positive variance: increase reg_covar")
    return weights, means, variances, 1.0 / np.sqrt(variances)


def em_fit(
    x: FloatArray,
    weights0: FloatArray,
    means0: FloatArray,
    var0: FloatArray,
    reg_covar: float,
    max_iter: int,
    tol: float,
) -> EMResult:
    """EM fit (eqs. 19-22) of a k-component 1-D Gaussian mixture to the samples ``x``.

    ``x``: (n,) samples; ``weights0`` (k,, summing to 1), ``means0`` (k,) and ``var0``
    (k,, > 0): the initial state (the precisions ``1 / var0`` of scikit-learn's
    ``precisions_init``). ``reg_covar`` is added to every variance in every M-step.
    Mirrors scikit-learn's ``GaussianMixture`` (see the module docstring), so the result
    is sklearn's to rounding. Unlike scikit-learn, n = 1 is accepted (n >= k is required).
    """
    X = np.asarray(x, dtype=float).reshape(-1, 1)
    weights = np.asarray(weights0, dtype=float).reshape(-1)
    means = np.asarray(means0, dtype=float).reshape(-1, 1)
    var = np.asarray(var0, dtype=float).reshape(-1)
    n, k = X.shape[0], weights.size
    if not means.shape[0] == var.size == k >= 1:
        raise ValueError("weights0, means0 and var0 must have the same length k >= 1")
    if n < k:
        raise ValueError(f"need at least as many samples as components ({n} < {k})")
    if np.any(weights < 0.0) or np.any(weights > 1.0) or abs(1.0 - np.sum(weights)) > 1e-8:
        raise ValueError("weights0 must lie in [0, 1] and sum to 1")
    if np.any(var <= 0.0):
        raise ValueError("var0 must be > 0")
    if max_iter < 1 or tol < 0.0 or reg_covar < 0.0:
        raise ValueError("max_iter >= 1, tol >= 0 and reg_covar >= 0 required")
    X2 = X**2
    prec_chol = np.sqrt(1.0 / var)
    lower_bound = -np.inf
    bounds: list[float] = []
    converged = False
    for _ in range(max_iter):
        prev = lower_bound
        log_norm, log_resp = _log_prob_resp(X, X2, weights, means, prec_chol)
        weights, means, var, prec_chol = _m_step(X, log_resp, reg_covar)
        lower_bound = log_norm.mean()
        bounds.append(float(lower_bound))
        if abs(lower_bound - prev) < tol:
            converged = True
            break
    log_norm, _ = _log_prob_resp(X, X2, weights, means, prec_chol)  # sklearn's bic(X)
    score = float(log_norm.mean())
    bic = -2 * score * n + (3 * k - 1) * math.log(n)
    return EMResult(
        weights=weights,
        means=means[:, 0].copy(),
        variances=var,
        bic=float(bic),
        converged=converged,
        n_iter=len(bounds),
        lower_bounds=np.array(bounds),
    )
