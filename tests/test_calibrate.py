"""Threshold calibration (eq. 10): what the sup is taken over."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.calibrate import judged
from fdi.core.residuals import WindowBank, WindowParams


def _bank() -> WindowBank:
    """Link 1: two samples of norm 100 in a 10-tick window (short of min_fill 0.5);
    link 2: ten samples of norm 1 (a valid window)."""
    bank = WindowBank(WindowParams(window=10, min_fill=0.5))
    bank.align(np.array([1, 2], dtype=np.int64))
    for k in range(10):
        r = np.array([[100.0, 0.0], [0.0, 1.0]])
        bank.push(k, np.array([k < 2, True]), r)
    return bank


def test_the_energy_sup_covers_windows_short_of_min_fill() -> None:
    """The agent alarms on eq. (9) over the whole window before min_fill
    (docs/design.md §5.2), so the calibration's energy sup must see those windows."""
    j, ok = judged(_bank(), "energy")
    assert ok.tolist() == [True, True]
    assert j[0] == pytest.approx(np.sqrt(2 * 100.0**2 / 10))
    assert j[1] == pytest.approx(1.0)


def test_the_mean_sup_covers_valid_windows_only() -> None:
    j, ok = judged(_bank(), "mean")
    assert ok.tolist() == [False, True]
    assert j[1] == pytest.approx(1.0)
