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
        # Predict every row from its track (fresh rows read row 0 and are overwritten
        # below): dv' = dv - T u_i, dp' = dp + T dv' (semi-implicit, as the dynamics),
        # white relative acceleration q entering as B = [T^2, T].
        src = pos_c
        if self.keys.size:
            dv = self.dv[src] - dt * own_accel
            dp = self.dp[src] + dt * dv
            Pk = self.P[src]
            age = self.age[src] + 1
        else:
            dv = np.zeros_like(z)
            dp = np.zeros_like(z)
            Pk = np.zeros((new_keys.size, 3))
            age = np.zeros(new_keys.size, dtype=np.int64)
        q = params.accel_sigma**2
        P11 = Pk[:, 0] + 2 * dt * Pk[:, 1] + dt * dt * Pk[:, 2] + q * dt**4
        P12 = Pk[:, 1] + dt * Pk[:, 2] + q * dt**3
        P22 = Pk[:, 2] + q * dt * dt

        # New tracks: position from the reading, relative velocity unknown around zero.
        R = np.maximum(meas_var, params.min_meas_var)
        fresh = ~known
        if fresh.any():
            dp[fresh] = z[fresh]
            dv[fresh] = 0.0
            P11[fresh] = R[fresh]
            P12[fresh] = 0.0
            P22[fresh] = params.init_vel_sigma**2
            age[fresh] = 0

        # Correct the known tracks with the reading; a fresh track already is the reading.
        S = P11 + R
        k1 = np.where(known, P11 / S, 0.0)
        k2 = np.where(known, P12 / S, 0.0)
        innov = z - dp
        dp = dp + k1[:, None] * innov
        dv = dv + k2[:, None] * innov
        P = np.stack([(1 - k1) * P11, (1 - k1) * P12, P22 - k2 * P12], axis=1)

        self.keys, self.dp, self.dv, self.P, self.age = new_keys, dp, dv, P, age


def reading_variance(range_m: np.ndarray, range_sigma: float, bearing_sigma: float,
                     own_pos_sigma: float = 0.0) -> np.ndarray:
    """Per-axis variance of a relative position from range/bearing, made isotropic.

    The reading's error is sigma_r along the line of sight and range * sigma_b across it;
    averaged over orientation each world axis carries half the sum. Localisation noise
    does not enter a *relative* reading (``own_pos_sigma`` is for absolute fixes).
    """
    return 0.5 * (range_sigma**2 + (range_m * bearing_sigma) ** 2) + own_pos_sigma**2
