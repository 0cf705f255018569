"""Relative-state tracking of sensed robots: one Kalman filter per (observer, target).

Range/bearing readings (eq. 15) give a noisy relative position ``p_j - p_i`` each tick;
eq. (16)'s raw difference of two of them gives a velocity with ~sqrt(2) sigma / T noise
(several m/s at T = 0.01 s), useless for the velocity-consensus term of eq. (5). Each
observer instead runs a constant-velocity Kalman filter per sensed robot on the relative
state (dp, dv), predicting with its own last command (the relative acceleration is
u_j - u_i, and u_i is known to robot i) and treating u_j as white process noise. The two
axes share one covariance (the measurement noise is taken isotropic, see ``update``), so a
filter is three covariance numbers per pair and the whole bank is a few vector ops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KEY_SHIFT = np.int64(1 << 32)


@dataclass(frozen=True)
class TrackerParams:
    """Relative-state Kalman filter settings.

    ``accel_sigma = 3 m/s^2``: spread of a neighbour's unknown acceleration (white process
    noise). A formed flock accelerates well under that; a larger value tracks manoeuvres
    with less lag and more velocity noise. ``init_vel_sigma = 5 m/s``: prior spread of the
    relative velocity of a robot seen for the first time (neighbours in a flock move within
    a few m/s of each other).
    """

    accel_sigma: float = 3.0
    init_vel_sigma: float = 5.0
    min_meas_var: float = 1e-12


def pair_keys(observer: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A sortable int64 key per (observer, target) pair."""
    return np.asarray(observer, dtype=np.int64) * KEY_SHIFT + np.asarray(target, dtype=np.int64)


class RelativeTracker:
    """A bank of relative-state filters; rows stay sorted by (observer, target) key."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params or TrackerParams()
        self.keys = np.zeros(0, dtype=np.int64)
        self.dp = np.zeros((0, 2))
        self.dv = np.zeros((0, 2))
        self.P = np.zeros((0, 3))  # P11 (pos), P12, P22 (vel); same for both axes
        self.age = np.zeros(0, dtype=np.int64)

    @property
    def observer(self) -> np.ndarray:
        return (self.keys // KEY_SHIFT).astype(np.intp)

    @property
    def target(self) -> np.ndarray:
        return (self.keys % KEY_SHIFT).astype(np.intp)

    def update(
        self,
        observer: np.ndarray,
        target: np.ndarray,
        z: np.ndarray,
        meas_var: np.ndarray,
        own_accel: np.ndarray,
        dt: float,
    ) -> None:
        """One tick: predict every live track, then correct it with this tick's reading.

        ``observer``/``target``/``z`` (m,), (m,), (m, 2) are this tick's readings, sorted by
        (observer, target); ``meas_var`` (m,) the per-axis variance of ``z``; ``own_accel``
        (m, 2) the observer's own last command for each reading's pair. Tracks with no
        reading this tick are dropped (the target left sensing range); readings with no
        track start one.
        """
        params = self.params
        new_keys = pair_keys(observer, target)
        if self.keys.size:
            pos_c = np.minimum(np.searchsorted(self.keys, new_keys), self.keys.size - 1)
            known = self.keys[pos_c] == new_keys
        else:
            pos_c = np.zeros(new_keys.size, dtype=np.intp)
            known = np.zeros(new_keys.size, dtype=bool)
        m = new_keys.size
        dp = np.empty((m, 2))
        dv = np.empty((m, 2))
        P = np.empty((m, 3))
        age = np.zeros(m, dtype=np.int64)

        # Predict the known tracks: dv' = dv - T u_i, dp' = dp + T dv' (semi-implicit,
        # as the dynamics), with white relative acceleration q entering as B = [T^2, T].
        src = pos_c[known]
        q = params.accel_sigma**2
        dv_k = self.dv[src] - dt * own_accel[known]
        dp_k = self.dp[src] + dt * dv_k
        P11, P12, P22 = self.P[src, 0], self.P[src, 1], self.P[src, 2]
        n11 = P11 + 2 * dt * P12 + dt * dt * P22 + q * dt**4
        n12 = P12 + dt * P22 + q * dt**3
        n22 = P22 + q * dt * dt
        dp[known], dv[known] = dp_k, dv_k
        P[known] = np.stack([n11, n12, n22], axis=1)
        age[known] = self.age[src] + 1

        # New tracks: position from the reading, relative velocity unknown around zero.
        fresh = ~known
        dp[fresh] = z[fresh]
        dv[fresh] = 0.0
        P[fresh, 0] = np.maximum(meas_var[fresh], params.min_meas_var)
        P[fresh, 1] = 0.0
        P[fresh, 2] = params.init_vel_sigma**2

        # Correct the known tracks with the reading.
        R = np.maximum(meas_var[known], params.min_meas_var)
        S = P[known, 0] + R
        k1 = P[known, 0] / S
        k2 = P[known, 1] / S
        innov = z[known] - dp[known]
        dp[known] = dp[known] + k1[:, None] * innov
        dv[known] = dv[known] + k2[:, None] * innov
        p11, p12, p22 = P[known, 0], P[known, 1], P[known, 2]
        P[known] = np.stack([(1 - k1) * p11, (1 - k1) * p12, p22 - k2 * p12], axis=1)

        self.keys, self.dp, self.dv, self.P, self.age = new_keys, dp, dv, P, age


def reading_variance(range_m: np.ndarray, range_sigma: float, bearing_sigma: float,
                     own_pos_sigma: float = 0.0) -> np.ndarray:
    """Per-axis variance of a relative position from range/bearing, made isotropic.

    The reading's error is sigma_r along the line of sight and range * sigma_b across it;
    averaged over orientation each world axis carries half the sum. Localisation noise
    does not enter a *relative* reading (``own_pos_sigma`` is for absolute fixes).
    """
    return 0.5 * (range_sigma**2 + (range_m * bearing_sigma) ** 2) + own_pos_sigma**2
