"""Double-integrator dynamics (paper eq. 2), semi-implicit Euler (docs/design.md §4.1)."""

from __future__ import annotations

import numpy as np


def step(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One step: v(k+1) = v(k) + T u(k), then p(k+1) = p(k) + T v(k+1).

    With this ordering (p(k+1) - 2 p(k) + p(k-1)) / T^2 == u(k) up to rounding, which is
    the measured input of eq. (13) written with the sample time in the right place.
    """
    v_next = v + dt * u
    p_next = p + dt * v_next
    return p_next, v_next


def measured_input(p_next: np.ndarray, p: np.ndarray, p_prev: np.ndarray, dt: float) -> np.ndarray:
    """Eq. (13) with consistent units: u^m(k) = (p(k+1) - 2 p(k) + p(k-1)) / T^2."""
    return ((p_next - p) - (p - p_prev)) / (dt * dt)
