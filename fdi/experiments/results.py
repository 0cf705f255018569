"""An experiment's table: one row per run and method, written as ``results.csv``.

Every column but ``wall_s`` is a function of the seeds, so the same sweep gives the same
file wherever it ran. Numbers are written with ``repr`` (the shortest string that reads
back to the same float); a missing value is an empty cell.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# The columns every experiment writes, in this order; an experiment may add its own.
COLUMNS = ("experiment", "method", "seed", "n", "q", "loss", "value", "detected",
           "detection_time_s", "false_alarms", "correct_detection_rate", "wall_s")
# Columns that measure the machine, not the runs: left out when two tables are compared.
TIMING_COLUMNS = ("wall_s",)


def _cell(x: Any) -> str:
    if x is None:
        return ""
    if isinstance(x, bool | np.bool_):
        return str(int(x))
    if isinstance(x, float | np.floating):
        return "" if not math.isfinite(float(x)) else repr(float(x))
    if isinstance(x, np.integer):
        return str(int(x))
    return str(x)


def write_csv(path: Path, rows: Sequence[dict[str, Any]], extra: Sequence[str] = ()) -> Path:
    """Rows (dicts with at least ``COLUMNS``) sorted by (method, value, seed)."""
    cols = [*COLUMNS, *[c for c in extra if c not in COLUMNS]]
    missing = [c for c in COLUMNS if rows and c not in rows[0]]
    if missing:
        raise ValueError(f"rows lack the columns {missing}")
    order = sorted(rows, key=lambda r: (str(r["method"]), _key(r["value"]), int(r["seed"])))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for r in order:
            w.writerow([_cell(r.get(c)) for c in cols])
    return path


def _key(v: Any) -> tuple[int, float | str]:
    try:
        return (0, float(v))
    except (TypeError, ValueError):
        return (1, str(v))


def read_csv(path: Path, drop: Iterable[str] = ()) -> list[dict[str, str]]:
    """The rows of a ``results.csv`` as strings, without the columns in ``drop``."""
    drop = set(drop)
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(f)]


def wilson(successes: int, trials: int, z: float = 1.96) -> tuple[float, float, float]:
    """A rate and its Wilson score interval (95 % for z = 1.96): ``(p, lo, hi)``."""
    if trials <= 0:
        return (math.nan, math.nan, math.nan)
    p = successes / trials
    d = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / d
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / d
    return (p, max(0.0, centre - half), min(1.0, centre + half))


def mean_sd(xs: Iterable[float | None]) -> tuple[float, float, int]:
    """Mean and sample standard deviation of the finite values, and how many there were."""
    a = np.array([x for x in xs if x is not None and math.isfinite(x)], dtype=float)
    if a.size == 0:
        return (math.nan, math.nan, 0)
    return (float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0, int(a.size))
