"""The experiments' figures: PNG, error bars (mean +- sd, Wilson 95 % intervals for rates)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fdi.experiments.results import mean_sd, wilson

COLORS = {"proposed": "C0", "uio": "C1", "hinf": "C2", "packet": "C3", "sensor": "C4",
          "adaptive": "C0"}
MARKERS = {"proposed": "o", "uio": "s", "hinf": "^", "packet": "v", "sensor": "D",
           "adaptive": "o"}


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    pyplot().close(fig)
    return path


def groups(rows: Sequence[dict[str, Any]], method: str, key: str = "value"
           ) -> list[tuple[float, list[dict[str, Any]]]]:
    """A method's rows grouped by ``key``, in increasing order of it."""
    out: dict[float, list[dict[str, Any]]] = {}
    for r in rows:
        if r["method"] == method:
            out.setdefault(float(r[key]), []).append(r)
    return sorted(out.items())


def mean_sd_series(rows: Sequence[dict[str, Any]], method: str,
                   get: Callable[[dict[str, Any]], float | None], key: str = "value"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x, mean, sd, count)`` of ``get(row)`` per value of ``key``."""
    xs, ms, sds, ns = [], [], [], []
    for x, rs in groups(rows, method, key):
        m, sd, c = mean_sd(get(r) for r in rs)
        xs.append(x)
        ms.append(m)
        sds.append(sd)
        ns.append(c)
    return np.array(xs), np.array(ms), np.array(sds), np.array(ns)


def rate_series(rows: Sequence[dict[str, Any]], method: str,
                count: Callable[[dict[str, Any]], tuple[int, int]], key: str = "value"
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x, rate, lo, hi)``: pooled successes / trials per value, Wilson interval."""
    xs, ps, los, his = [], [], [], []
    for x, rs in groups(rows, method, key):
        s = sum(count(r)[0] for r in rs)
        t = sum(count(r)[1] for r in rs)
        p, lo, hi = wilson(s, t)
        xs.append(x)
        ps.append(p)
        los.append(lo)
        his.append(hi)
    return np.array(xs), np.array(ps), np.array(los), np.array(his)


def errorbars(ax: Any, x: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              method: str, offset: float = 0.0, label: str | None = None) -> None:
    """Points with asymmetric error bars (``lo``/``hi`` absolute), nan-safe."""
    ok = np.isfinite(y)
    if not ok.any():
        ax.plot([], [], marker=MARKERS.get(method, "o"), color=COLORS.get(method),
                label=f"{label or method} (none)")
        return
    yerr = np.vstack([np.where(ok, y - lo, 0), np.where(ok, hi - y, 0)])[:, ok]
    ax.errorbar(x[ok] + offset, y[ok], yerr=np.maximum(yerr, 0), marker=MARKERS.get(
        method, "o"), color=COLORS.get(method), capsize=3, lw=1.2, label=label or method)


def method_offsets(methods: Sequence[str], spread: float) -> dict[str, float]:
    k = len(methods)
    return {m: (i - (k - 1) / 2) * spread for i, m in enumerate(methods)}


def note(ax: Any, text: str) -> None:
    ax.annotate(text, xy=(0.0, -0.2), xycoords="axes fraction", fontsize=7, va="top",
                color="0.3")


def finite_max(*arrays: np.ndarray) -> float:
    vals = [float(np.nanmax(a)) for a in arrays if a.size and np.isfinite(a).any()]
    return max(vals) if vals else 1.0


def nan_if_none(x: float | None) -> float:
    return math.nan if x is None else float(x)
