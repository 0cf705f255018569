"""fdi/core/gmm.py (numpy EM, paper eqs. 19-22) against scikit-learn's GaussianMixture.

The numpy port does scikit-learn's operations in scikit-learn's order on arrays of the same
shapes; the tests allow 1e-9 in weights, means, variances, BIC and lower bounds, which a
different BLAS summation order could need (the agreement measured: docs/design.md §6.5).

Sample sets are of the kind PLR produces (fdi/core/plr.py): 10..50 values in [0, 1],
multiples of 1/20 (some of 1/sent, 5 <= sent <= 20) with many ties, all-identical sets,
two or three regimes, good links with a few outliers.

EM's lower bound (the mean log-likelihood) is not monotone in scikit-learn's EM with
``reg_covar > 0``: adding ``reg_covar`` to the M-step's variance makes it no longer the
maximiser, and the bound drops in some fits of mixed sets, in both implementations alike
(docs/design.md §6.5). Monotonicity is therefore checked for exact EM (``reg_covar = 0``)
on continuous data, to rounding (1e-9 on a bound of order 1), excluding runs where a
component collapsed onto one point (variance ~1e-17: there ``E[x^2] - mu^2`` is rounding
noise).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings

import numpy as np
import pytest

from fdi.core import gmm
from fdi.core.plr import PLRParams, fit_mixture, initial_state, xlogy

N_SETS = 120
# (reg_covar, max_iter, tol): PLR's defaults, plus a run cut short (not converged) and a
# tight one
SETTINGS = [(1e-3, 50, 1e-4), (1e-4, 5, 1e-6), (1e-2, 100, 1e-8)]


def plr_like_sets(seed: int = 2024, count: int = N_SETS) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        n = int(rng.integers(10, 51))
        kind = i % 6
        if kind == 0:  # one regime
            x = rng.binomial(20, rng.uniform(0.0, 1.0), n) / 20
        elif kind == 1:  # two regimes
            good = rng.binomial(20, rng.uniform(0.0, 0.2), n)
            bad = rng.binomial(20, rng.uniform(0.4, 1.0), n)
            x = np.where(rng.uniform(size=n) < rng.uniform(0.1, 0.9), good, bad) / 20
        elif kind == 2:  # all identical (a perfect link: all 0; or a constant loss)
            x = np.full(n, 0.0 if i % 12 == 2 else rng.integers(0, 21) / 20)
        elif kind == 3:  # good link, a few outliers
            x = rng.binomial(20, 0.03, n) / 20
            x[rng.choice(n, int(rng.integers(1, 4)), replace=False)] = rng.uniform(0.5, 1.0)
            x = np.round(x * 20) / 20
        elif kind == 4:  # windows of 5..20 packets sent
            sent = rng.integers(5, 21, n)
            x = 1.0 - rng.binomial(sent, rng.uniform(0.3, 1.0)) / sent
        else:  # three regimes
            p = rng.choice([0.02, 0.35, 0.9], n, p=rng.dirichlet([2.0, 2.0, 2.0]))
            x = rng.binomial(20, p) / 20
        out.append(x.astype(float))
    return out


SETS = plr_like_sets()


def sk_fit(x: np.ndarray, k: int, reg: float, max_iter: int, tol: float, **kw) -> dict:
    """scikit-learn's fit from fdi.core.plr's deterministic start, as fit_mixture's."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    w0, mu0, var0 = initial_state(x, k, reg)
    X = x.reshape(-1, 1)
    opts = {"init_params": "random_from_data", "random_state": 0, **kw}
    gm = GaussianMixture(
        n_components=k,
        covariance_type="spherical",
        reg_covar=reg,
        max_iter=max_iter,
        tol=tol,
        n_init=1,
        weights_init=w0,
        means_init=mu0.reshape(k, 1),
        precisions_init=1.0 / var0,
        **opts,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(X)
    return {
        "weights": gm.weights_,
        "means": gm.means_[:, 0],
        "variances": gm.covariances_,
        "bic": float(gm.bic(X)),
        "converged": bool(gm.converged_),
        "n_iter": int(gm.n_iter_),
        "lower_bounds": np.asarray(gm.lower_bounds_),
    }


def np_fit(x: np.ndarray, k: int, reg: float, max_iter: int, tol: float) -> gmm.EMResult:
    return gmm.em_fit(x, *initial_state(x, k, reg), reg, max_iter, tol)


def test_em_fit_matches_sklearn() -> None:
    fields = ("weights", "means", "variances", "bic", "lower_bounds")
    worst = dict.fromkeys(fields, 0.0)
    fits = identical = unconverged = 0
    for i, x in enumerate(SETS):
        reg, max_iter, tol = SETTINGS[i % len(SETTINGS)]
        for k in (1, 2, 3):
            ours, ref = np_fit(x, k, reg, max_iter, tol), sk_fit(x, k, reg, max_iter, tol)
            where = (i, k, x.tolist())
            assert ours.converged == ref["converged"], where
            assert ours.n_iter == ref["n_iter"] == ours.lower_bounds.size, where
            unconverged += not ours.converged
            same = True
            for f in fields:
                a = np.atleast_1d(np.asarray(getattr(ours, f), dtype=float))
                b = np.atleast_1d(np.asarray(ref[f], dtype=float))
                assert a.shape == b.shape, (f, *where)
                scale = np.maximum(1.0, np.abs(b)) if f in ("bic", "lower_bounds") else 1.0
                err = float(np.max(np.abs(a - b) / scale))
                worst[f] = max(worst[f], err)
                assert err <= 1e-9, (f, a, b, *where)
                same &= a.tobytes() == b.tobytes()
            fits += 1
            identical += same
    print(f"{fits} fits ({unconverged} not converged), {identical} bit-identical; max diff", worst)
    assert unconverged > 0  # the max_iter cut-off path is exercised too


def test_fit_mixture_numpy_equals_sklearn() -> None:
    worst = 0.0
    ks = []
    for x in SETS:
        a = fit_mixture(x, PLRParams(em="numpy"))
        b = fit_mixture(x, PLRParams(em="sklearn"))
        assert a.weights.size == b.weights.size, x.tolist()
        ks.append(a.weights.size)
        for f in ("weights", "means", "variances"):
            err = float(np.max(np.abs(getattr(a, f) - getattr(b, f))))
            worst = max(worst, err)
            assert err <= 1e-9, (f, x.tolist())
        assert a.bic == pytest.approx(b.bic, rel=1e-9, abs=1e-9)
    counts = np.bincount(ks, minlength=4)[1:]
    print("components chosen (k = 1, 2, 3):", counts.tolist(), "max diff", worst)
    assert np.all(counts > 0)  # every k is chosen for some set


def test_em_properties() -> None:
    for i, x in enumerate(SETS):
        reg, max_iter, tol = SETTINGS[i % len(SETTINGS)]
        for k in (1, 2, 3):
            r = np_fit(x, k, reg, max_iter, tol)
            assert r.weights.shape == r.means.shape == r.variances.shape == (k,)
            assert abs(float(np.sum(r.weights)) - 1.0) <= 1e-12
            assert np.all(r.weights > 0.0)
            # reg_covar + (E[x^2] - mu^2), the latter >= 0 up to rounding (~1e-16)
            assert np.all(r.variances >= reg - 1e-12), (r.variances, reg)
            assert np.all((r.means >= x.min() - 1e-12) & (r.means <= x.max() + 1e-12))
            assert np.isfinite(r.bic) and r.n_iter <= max_iter
            if r.converged:
                assert abs(r.lower_bounds[-1] - r.lower_bounds[-2 if r.n_iter > 1 else -1]) < tol


def test_lower_bound_never_decreases_for_exact_em() -> None:
    rng = np.random.default_rng(7)
    checked = 0
    for base in SETS:
        x = base + rng.normal(0.0, 0.01, base.size)  # continuous: no ties
        for k in (1, 2, 3):
            r = np_fit(x, k, 0.0, 100, 1e-10)
            if r.variances.min() < 1e-8:
                continue  # a component collapsed onto one sample: rounding noise
            checked += 1
            steps = np.diff(r.lower_bounds)
            # rounding only: E[x^2] - mu^2 of a variance ~1e-6 carries ~1e-10 relative error
            assert np.all(steps >= -1e-9), (k, steps.min(), x.tolist())
    assert checked > 0.75 * 3 * len(SETS)


def test_regularised_lower_bound_drops_like_sklearn() -> None:
    """With reg_covar > 0 the bound can drop, and scikit-learn's drops identically."""
    drops = 0
    for x in SETS[1::6][:20]:  # two-regime sets
        for k in (2, 3):
            ours = np_fit(x, k, 1e-3, 50, 1e-4)
            ref = sk_fit(x, k, 1e-3, 50, 1e-4)
            np.testing.assert_allclose(ours.lower_bounds, ref["lower_bounds"], rtol=1e-12)
            drops += bool(np.any(np.diff(ours.lower_bounds) < 0))
    print("fits whose lower bound dropped:", drops, "of 40")
    assert drops > 0


def test_sklearn_ignores_init_params_and_random_state() -> None:
    """All three initial parameters given: scikit-learn computes no responsibility-based
    initialisation (init_params, random_state unused), so em_fit needs neither."""
    x = SETS[1]
    base = sk_fit(x, 3, 1e-3, 50, 1e-4)
    for init in ("kmeans", "k-means++", "random"):
        for seed in (0, 1, 12345):
            other = sk_fit(x, 3, 1e-3, 50, 1e-4, init_params=init, random_state=seed)
            for f in ("weights", "means", "variances", "lower_bounds"):
                assert np.array_equal(base[f], other[f]), (init, seed, f)


def test_em_fit_input_checks() -> None:
    x = SETS[0]
    w, mu, var = initial_state(x, 2, 1e-3)
    with pytest.raises(ValueError):
        gmm.em_fit(x[:1], w, mu, var, 1e-3, 50, 1e-4)  # n < k
    with pytest.raises(ValueError):
        gmm.em_fit(x, np.array([0.7, 0.7]), mu, var, 1e-3, 50, 1e-4)
    with pytest.raises(ValueError):
        gmm.em_fit(x, w, mu, -var, 1e-3, 50, 1e-4)
    with pytest.raises(ValueError):
        gmm.em_fit(x, w, mu[:1], var, 1e-3, 50, 1e-4)
    with pytest.raises(ValueError):
        gmm.em_fit(x, w, mu, var, 1e-3, 0, 1e-4)
    with pytest.raises(ValueError):
        PLRParams(em="scipy")
    one = gmm.em_fit(np.array([0.25]), [1.0], [0.25], [1e-3], 1e-3, 50, 1e-4)  # n = 1 works
    assert one.means[0] == pytest.approx(0.25, rel=1e-14)  # N_k = 1 + 10 eps
    assert one.variances[0] == pytest.approx(1e-3) and one.weights[0] == 1.0


def test_logsumexp_and_xlogy_match_scipy() -> None:
    from scipy import special

    rng = np.random.default_rng(3)
    a = rng.normal(0.0, 300.0, (40, 4))
    a[rng.uniform(size=a.shape) < 0.3] = -np.inf
    a[0] = -np.inf  # an all -inf row
    a[1] = [2.0, 2.0, 2.0, -1.0]  # tied maxima
    a[2] = [-800.0, -1500.0, -900.0, -np.inf]  # exp underflows without the shift
    with np.errstate(divide="raise", invalid="raise", over="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        for axis in (0, 1, -1):
            ours = gmm.logsumexp(a, axis=axis)
            np.testing.assert_allclose(ours, special.logsumexp(a, axis=axis), rtol=1e-14)
        assert gmm.logsumexp(a, axis=1)[0] == -np.inf
        xs = np.array([0.0, 0.0, 0.0, 1.0, 3.5, 2.0, 0.0])[:, None]
        ys = np.array([0.0, 0.3, 1.0, 0.0, 0.2, np.nan, np.nan])[:, None]
        np.testing.assert_array_equal(xlogy(xs, ys.T), special.xlogy(xs, ys.T))


def test_plr_and_gmm_import_neither_sklearn_nor_scipy() -> None:
    code = (
        "import sys\n"
        "import numpy as np\n"
        "import fdi.core.gmm, fdi.core.plr as plr\n"
        "est = plr.PLREstimator()\n"
        "rng = np.random.default_rng(0)\n"
        "keys = np.arange(4)\n"
        "for _ in range(30):\n"
        "    est.observe(keys, np.full(4, 20), 20 - rng.binomial(20, [0.0, 0.1, 0.5, 0.9]))\n"
        "est.refit_pending()\n"
        "assert all(est.mixture(k) is not None for k in range(4))\n"
    )
    assert heavy_modules_after(code) == [], "plr/gmm pulled in scipy or scikit-learn"


def test_agent_process_imports_neither_sklearn_nor_scipy() -> None:
    # What a robot process loads: the agent node and everything it runs.
    assert heavy_modules_after("import fdi.agent.node\n") == []


def heavy_modules_after(code: str) -> list[str]:
    """The top-level packages among scipy / sklearn that a fresh interpreter has loaded
    after running ``code``."""
    probe = code + (
        "import sys\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'sklearn', 'scipy'}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True
    )
    return ast.literal_eval(out.stdout.strip().splitlines()[-1])


def test_sim_with_numpy_em_equals_sim_with_sklearn_em(tmp_path) -> None:
    # End to end: lossy links, so every robot refits its links' priors many times; the two
    # EM implementations must give the very same run (same PLR, modes, alarms, motion).
    import dataclasses

    from fdi.core.faults import parse_fault
    from fdi.record import load
    from fdi.scenario import RunConfig
    from fdi.sim import Simulator

    base = RunConfig(n=6, seed=3, duration=4.0, init_side=25.0, loss=("ge:0.1,0.3",),
                     faults=(parse_fault("2:stop@3"),))
    runs = {}
    for em in ("numpy", "sklearn"):
        cfg = dataclasses.replace(base, detection=dataclasses.replace(
            base.detection, plr=dataclasses.replace(base.detection.plr, em=em)))
        runs[em] = Simulator(cfg).run(tmp_path / em)
    a, b = load(tmp_path / "numpy"), load(tmp_path / "sklearn")
    assert np.array_equal(a.p, b.p) and np.array_equal(a.u_cmd, b.u_cmd)
    assert np.array_equal(a.links, b.links, equal_nan=True)
    plr_col = a.links[:, 4]
    assert np.isfinite(plr_col).sum() > 100  # estimates were made (priors were fitted)
    assert runs["numpy"]["faults"] == runs["sklearn"]["faults"]
