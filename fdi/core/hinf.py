"""The centralised baseline ``hinf``: one FDI unit, every robot's state over a lossy network.

The paper's second baseline is an "H-infinity-based structured FDI method (Hinf-SFDI)"
[7] in which "all the information is sent to a central FDI unit through wireless
channels" (likely Meskin and Khorasani, "Fault detection and isolation of discrete-time
Markovian jump linear systems with application to a network of multi-agent systems
having imperfect communication channels", Automatica 2009). Here the unit receives each
robot's packet (its own localisation, position and velocity) through the *same* lossy
channel the robots use, and runs one residual generator on the stacked system.

Per robot j and axis, with T the sample time (semi-implicit Euler, as the dynamics)::

    x_j(k+1) = A x_j(k) + B (u_j(k) + f_j(k) + w_j(k)),   y_j(k) = Gamma_j(k) (C x_j(k) + v_j(k))
    A = [[1, T], [0, 1]],   B = [T^2, T]^T,   C = I

``u_j`` is the flocking law (eq. 7) that the unit evaluates on its own estimates,
``w_j`` what that model misses (the robots act on their own noisy perception, sigma
``accel_sigma``), ``v_j`` the localisation noise, and ``Gamma_j(k)`` is 1 when robot j's
packet of tick k reached the unit, 0 when it was lost (the Markovian-jump measurement
matrix). The residual generator is::

    x^(k+1) = A x^(k) + B u(x^(k)) + L Gamma(k) (y(k) - C x^(k))

run as a time and a measurement update (the flocking law is evaluated on the corrected
estimate ``x^(k) + Kf Gamma(k) e(k)``, ``L = A Kf``), with the steady-state gain
``L = A P C^T (C P C^T + R)^-1``, ``P`` the stabilising
solution of the discrete algebraic Riccati equation
``P = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + B Q B^T``
(``scipy.linalg.solve_discrete_are``), applied on the received rows only. For this
system the optimal H-/H-infinity residual generator and the Kalman innovation filter
coincide (Ding, *Model-Based Fault Diagnosis Techniques*, 2nd ed., Thm. 7.10: the
unified solution is the innovation of the Kalman filter), so the gain is the Riccati
one. A fixed gain on a jump channel is not the jump-optimal filter: with no loss this
baseline is as strong as it can be, and the loss is what makes the comparison fair.

Each received innovation ``e_j = y_j - C x^_j`` (2 per axis) gives the least-squares
estimate of the acceleration fault behind it,
``f^_j = (B^T S^-1 B)^-1 B^T S^-1 e_j`` (m/s^2, per axis), ``S = C P C^T + R``.

**Structured residuals.** Residual ``r^(S)`` for a set S of robots is the largest
windowed fault estimate of the robots *outside* S, so ``r^(S)`` is insensitive to the
faults of S (the generalised observer scheme: residual j is insensitive to f_j). A fault
is declared when ``r^(empty)`` exceeds the threshold and isolated as the smallest S with
``r^(S)`` under it, if S has at most ``max_faults`` robots (else: detected, not
isolated). Like the paper's baselines the unit does not steer anyone around a faulty
robot: it names it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from fdi.core.flocking import FlockParams, control_input


@dataclass(frozen=True)
class HinfParams:
    """The central unit's model.

    Attributes
    ----------
    flock : FlockParams
        The flocking law the unit evaluates on its estimates (eq. 7).
    dt : float
        Sample time T (s).
    accel_sigma : float
        What its model of a robot's input misses, one sigma per axis per tick (m/s^2):
        the robots act on their own noisy perception.
    pos_sigma, vel_sigma : float
        Localisation noise of the reported state (m, m/s).
    max_faults : int
        The largest fault set the structured residuals isolate.
    """

    flock: FlockParams = field(default_factory=FlockParams)
    dt: float = 0.01
    accel_sigma: float = 3.0
    pos_sigma: float = 0.02
    vel_sigma: float = 0.02
    max_faults: int = 3

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.accel_sigma > 0 and self.pos_sigma > 0
                and self.vel_sigma > 0 and self.max_faults >= 1):
            raise ValueError("hinf needs dt, accel_sigma, pos_sigma, vel_sigma > 0 and "
                             "max_faults >= 1")


def axis_model(dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of one robot along one axis: state (p, v), input acceleration."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt * dt], [dt]])
    return A, B, np.eye(2)


@dataclass(frozen=True)
class RiccatiGain:
    """``L`` (predictor gain), ``Kf = A^-1 L`` (the same gain before the time update),
    ``P`` (prior covariance), ``S`` (innovation covariance) and ``W`` (1 x 2: the fault
    estimate per unit of innovation), per axis."""

    L: np.ndarray
    Kf: np.ndarray
    P: np.ndarray
    S: np.ndarray
    W: np.ndarray


def riccati_gain(params: HinfParams) -> RiccatiGain:
    """The gain from the discrete algebraic Riccati equation (see the module docstring)."""
    A, B, C = axis_model(params.dt)
    Q = np.array([[params.accel_sigma ** 2]])
    R = np.diag([params.pos_sigma ** 2, params.vel_sigma ** 2])
    P = scipy.linalg.solve_discrete_are(A.T, C.T, B @ Q @ B.T, R)
    S = C @ P @ C.T + R
    Si = np.linalg.inv(S)
    Kf = P @ C.T @ Si
    W = np.linalg.inv(B.T @ Si @ B) @ B.T @ Si
    return RiccatiGain(A @ Kf, Kf, P, S, W)


class CentralFilter:
    """The unit's residual generator over n robots (state ``x`` (n, 2 axes, 2))."""

    def __init__(self, n: int, params: HinfParams | None = None) -> None:
        self.params = params or HinfParams()
        self.n = int(n)
        self.gain = riccati_gain(self.params)
        A, B, _ = axis_model(self.params.dt)
        self.A, self.B = A, B[:, 0]
        self.x = np.zeros((self.n, 2, 2))
        self.started = np.zeros(self.n, dtype=bool)

    @property
    def p(self) -> np.ndarray:
        return self.x[:, :, 0]

    @property
    def v(self) -> np.ndarray:
        return self.x[:, :, 1]

    def step(self, received: np.ndarray, y_p: np.ndarray, y_v: np.ndarray,
             leader_p: np.ndarray, leader_v: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """Tick k: the packets of tick k (``received`` (n,) and the reported ``y_p``,
        ``y_v`` (n, 2), ignored where not received). Returns ``(present, f_hat)``: which
        robots have an innovation this tick (received and already started) and the fault
        estimate (n, 2); then advances the estimate to k+1."""
        received = np.asarray(received, dtype=bool)
        y = np.stack([y_p, y_v], axis=2)  # (n, axis, [p, v])
        fresh = received & ~self.started
        self.x[fresh] = y[fresh]  # a robot first heard of starts at its report
        self.started |= received
        present = received & ~fresh
        e = np.where(present[:, None, None], y - self.x, 0.0)
        f_hat = e @ self.gain.W[0]  # (n, axis)
        x_post = self.x + e @ self.gain.Kf.T
        u = control_input(x_post[self.started, :, 0], x_post[self.started, :, 1],
                          leader_p, leader_v, self.params.flock)
        u_all = np.zeros((self.n, 2))
        u_all[self.started] = u
        self.x = x_post @ self.A.T + u_all[:, :, None] * self.B
        return present, f_hat


def structured_residual(scores: np.ndarray, excluded: np.ndarray) -> float:
    """``r^(S)``: the largest score of the robots not in S (``excluded``, a mask)."""
    rest = np.asarray(scores, dtype=float)[~np.asarray(excluded, dtype=bool)]
    return float(rest.max()) if rest.size else 0.0


def isolate(scores: np.ndarray, threshold: float, max_faults: int
            ) -> tuple[bool, np.ndarray]:
    """The generalised observer scheme's decision: ``(fault_declared, isolated)``.

    A fault is declared when ``r^(empty)`` exceeds ``threshold``; the isolated set is the
    smallest S whose residual ``r^(S)`` is at most the threshold. For the max-structured
    residuals that is exactly the set of robots whose own score exceeds it, which is
    named only if it has at most ``max_faults`` robots (a larger set is "detected, not
    isolated": the residual set holds no residual insensitive to so many faults).
    """
    scores = np.asarray(scores, dtype=float)
    over = scores > threshold
    declared = bool(over.any())
    if not declared:
        return False, over
    if int(over.sum()) > max_faults:
        return True, np.zeros_like(over)
    return True, over
