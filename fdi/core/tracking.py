"""Relative-state tracking of sensed robots: one Kalman filter per (observer, target).

Range/bearing readings (eq. 15) give a noisy relative position ``p_j - p_i`` each tick.
In place of eq. (16)'s raw difference of two readings, each observer runs a Kalman
filter per sensed robot with state (dp, dv, a_j): relative position and velocity and the
*target's own* acceleration a_j, a random walk driven by jerk noise (a type-2 tracker:
no steady lag behind a constant acceleration). Robot i knows its own command u_i, so the
relative acceleration is a_j - u_i exactly as the dynamics have it. The two axes share
one covariance (the measurement noise is taken isotropic, see ``reading_variance``), so
a filter is six covariance numbers per pair and the whole bank is a few vector ops.
The filter: docs/design.md §4.4; why an acceleration state: docs/design.md §5.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fdi.core.flocking import sq_norm, times_rows
from fdi.core.kernels import SMALL_ROWS, compiled
from fdi.core.keyed import align, key_observer, key_other, pair_keys, same_keys

# Weight of the newest tick in ``nis``, an exponential average over ~20 ticks (0.2 s).
NIS_SMOOTHING = 0.05

# Packed symmetric 3x3 covariance per track: P00, P01, P02, P11, P12, P22 (0 = dp,
# 1 = dv, 2 = a_j).


@dataclass(frozen=True)
class TrackerParams:
    """Relative-state Kalman filter settings (docs/design.md §5.5).

    Attributes
    ----------
    accel_sigma : float
        White acceleration noise of a tracked robot (m/s^2): the tick-to-tick jitter of
        its command.
    jerk_sigma : float
        Spread of the rate of change of its acceleration (m/s^3), the random walk of the
        acceleration state.
    init_vel_sigma : float
        Prior spread of the velocity of a robot seen for the first time (m/s).
    init_acc_sigma : float
        Prior spread of its acceleration (m/s^2).
    min_meas_var : float
        Floor of a reading's variance (m^2), so a noise-free sensor keeps the filter
        proper.
    """

    accel_sigma: float = 1.0
    jerk_sigma: float = 20.0
    init_vel_sigma: float = 5.0
    init_acc_sigma: float = 5.0
    min_meas_var: float = 1e-12


def _predict_covariance(P: np.ndarray, T: float, q: np.ndarray) -> np.ndarray:
    """packed(F P F^T + Q) for every track, written out on the packed rows: A = F P (the
    rows a00..a12), then A F^T, entry by entry with no matmul (docs/design.md §9.4)."""
    T2 = T * T
    a = np.empty((5, P.shape[1]))
    # Each product into a scratch row and each sum straight into its destination (out=):
    # one pass less per line than ``a[...] = x + T * y``, the same arithmetic.
    # a00, a01, a02 = p0x + T p1x + T^2 p2x (first row of F P)
    t = P.take(_ROW1, axis=0)
    t *= T
    np.add(P[0:3], t, out=a[0:3])
    t = P.take(_ROW2, axis=0)
    t *= T2
    a[0:3] += t
    np.add(P[3:5], T * P[4:6], out=a[3:5])  # a11, a12 = p1x + T p2x
    out = np.empty_like(P)
    np.add(a[0:2], T * a[1:3], out=out[0:2])  # a00 + T a01 (+ T^2 a02 below), a01 + T a02
    out[0] += T2 * a[2]
    out[2] = a[2]
    np.add(a[3], T * a[4], out=out[3])
    out[4] = a[4]
    out[5] = P[5]
    out += q
    return out


def _predict_state(X: np.ndarray, own_accel: np.ndarray, T: float) -> None:
    """In place, semi-implicit as the dynamics: dv' = dv + T (a_j - u_i), dp' = dp + T dv'."""
    X[1] += T * (X[2] - own_accel)
    X[0] += T * X[1]


_ROW1 = np.array([1, 3, 4])  # p01, p11, p12
_ROW2 = np.array([2, 4, 5])  # p02, p12, p22


_PACKED = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class RelativeTracker:
    """A bank of relative-state filters; rows stay sorted by (observer, target) key.

    The state of every track is ``X`` (3, m, 2): relative position, relative velocity and
    the target's acceleration; the covariance ``P`` (6, m) is packed (see above).
    """

    def __init__(self, params: TrackerParams | None = None, with_nis: bool = True) -> None:
        """``with_nis=False``: no ``nis`` kept (only fault detection reads it;
        docs/design.md §9.3)."""
        self.params = params or TrackerParams()
        self.with_nis = with_nis
        self.keys = np.zeros(0, dtype=np.int64)
        self.X = np.zeros((3, 0, 2))
        self.P = np.zeros((6, 0))  # packed covariance, one contiguous row per entry
        self.age = np.zeros(0, dtype=np.int64)
        self._nis = np.zeros(0)  # smoothed normalised innovation squared, per track
        self._dt: float | None = None
        # observer / target of each row, as given to the last update (keys decoded lazily
        # otherwise)
        self._observer: np.ndarray | None = None
        self._target: np.ndarray | None = None
        self._q = np.zeros((6, 1))
        self._consts: tuple[float, ...] = ()

    @property
    def nis(self) -> np.ndarray:
        if not self.with_nis:
            raise RuntimeError("this tracker keeps no NIS (built with with_nis=False)")
        return self._nis

    @property
    def dp(self) -> np.ndarray:
        return self.X[0]

    @property
    def dv(self) -> np.ndarray:
        return self.X[1]

    @property
    def acc(self) -> np.ndarray:
        return self.X[2]

    @property
    def observer(self) -> np.ndarray:
        if self._observer is None:
            self._observer = key_observer(self.keys)
        return self._observer

    @property
    def target(self) -> np.ndarray:
        if self._target is None:
            self._target = key_other(self.keys)
        return self._target

    def _process_noise(self, T: float) -> np.ndarray:
        """packed(Q) as a (6, 1) column, cached per time step."""
        if self._dt != T:
            prm = self.params
            g = np.array([T**3, T**2, T])  # jerk enters a_j, then v, then p (semi-implicit)
            h = np.array([T**2, T, 0.0])   # white acceleration
            Q = prm.jerk_sigma**2 * np.outer(g, g) + prm.accel_sigma**2 * np.outer(h, h)
            self._q = np.array([Q[a, b] for a, b in _PACKED])[:, None]
            self._consts = (T, *self._q[:, 0].tolist(), prm.min_meas_var, NIS_SMOOTHING)
            self._dt = T
        return self._q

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
        prm = self.params
        T = dt
        q = self._process_noise(T)
        new_keys = pair_keys(observer, target)
        m = new_keys.size
        fresh = np.zeros(0, dtype=np.intp)
        same = same_keys(new_keys, self.keys)
        if same and compiled is not None and m <= SMALL_ROWS:
            self._step_compiled(z, meas_var, own_accel)
            self._observer = np.asarray(observer, dtype=np.intp)
            self._target = np.asarray(target, dtype=np.intp)
            return
        if same:
            # The same pairs as last tick: no alignment and no gather; the state is
            # predicted in place (docs/design.md §9.3).
            X, known = self.X, None
            _predict_state(X, own_accel, T)
            P = _predict_covariance(self.P, T, q)
            age = self.age + 1
            nis = self._nis
        elif self.keys.size:
            src, known = align(self.keys, new_keys)
            X = self.X.take(src, axis=1)  # take, not X[:, src] (docs/design.md §9.4)
            _predict_state(X, own_accel, T)
            P = _predict_covariance(self.P.take(src, axis=1), T, q)
            age = self.age.take(src) + 1
            nis = self._nis.take(src) if self.with_nis else self._nis
            fresh = (~known).nonzero()[0]
        else:
            known = np.zeros(m, dtype=bool)
            X = np.zeros((3, m, 2))
            P = np.zeros((6, m))
            age = np.zeros(m, dtype=np.int64)
            nis = np.zeros(m if self.with_nis else 0)
            fresh = np.arange(m)

        # New tracks: position from the reading, velocity and acceleration unknown.
        R = np.maximum(meas_var, prm.min_meas_var)
        if fresh.size:
            # integer rows, not a boolean mask along axis 1 (docs/design.md §9.4)
            X[0, fresh] = z.take(fresh, axis=0)
            X[1:, fresh] = 0.0
            P[:, fresh] = 0.0
            P[0, fresh] = R.take(fresh)
            P[3, fresh] = prm.init_vel_sigma**2
            P[5, fresh] = prm.init_acc_sigma**2
            age[fresh] = 0
            if self.with_nis:
                nis[fresh] = 2.0

        # Correct the known tracks with the reading (H = [1, 0, 0]); a fresh track
        # already is the reading (gain 0). P' = P - K P[0, :].
        S = P[0] + R
        K = P[:3] * (1.0 / S if known is None else known / S)
        innov = z - X[0]
        if self.with_nis:
            nis = (1.0 - NIS_SMOOTHING) * nis + NIS_SMOOTHING * (sq_norm(innov) / S)
        X += times_rows(K, innov)
        # Entry by entry, P'_ab = P_ab - K_a P_0b: rows 3-5 first, while P's first row is
        # still the prior; no (6, m) gathers of K and P.
        P[3:5] -= K[1] * P[1:3]  # P11 -= K1 P01, P12 -= K1 P02
        P[5] -= K[2] * P[2]  # P22 -= K2 P02
        P[0:3] -= K[0] * P[0:3]  # P0b -= K0 P0b
        self.keys, self.X, self.P, self.age, self._nis = new_keys, X, P, age, nis
        self._observer = np.asarray(observer, dtype=np.intp)
        self._target = np.asarray(target, dtype=np.intp)

    def _step_compiled(self, z: np.ndarray, meas_var: np.ndarray, own_accel: np.ndarray
                       ) -> None:
        """:meth:`update`'s tick for unchanged tracks in the compiled kernel
        (``fdi.core._kernels.tracker_step``): the same operations in the same order."""
        P = np.empty_like(self.P)
        nis = np.empty_like(self._nis) if self.with_nis else None
        compiled.tracker_step(self.X, self.P, P, self._nis if self.with_nis else None, nis,
                              own_accel, z, meas_var, self._consts)
        self.P, self.age = P, self.age + 1
        if nis is not None:
            self._nis = nis


def reading_variance(range_m: np.ndarray, range_sigma: float, bearing_sigma: float,
                     own_pos_sigma: float = 0.0) -> np.ndarray:
    """Per-axis variance of a relative position from range/bearing, made isotropic.

    The reading's error is sigma_r along the line of sight and range * sigma_b across it;
    averaged over orientation each world axis carries half the sum. Localisation noise
    does not enter a *relative* reading (``own_pos_sigma`` is for absolute fixes).
    """
    return 0.5 * (range_sigma**2 + (range_m * bearing_sigma) ** 2) + own_pos_sigma**2
