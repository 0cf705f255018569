"""Sensor model: localisation and range/bearing readings (paper §3.2, eq. 15).

Each robot gets its own position and velocity with localisation noise and, for every
robot within the sensing range 2r, that robot's id, range and bearing with noise.
Bearings are world-frame angles of ``p_j - p_i`` (the robots know their heading from a
compass/IMU; the paper's beta_ij of eq. 15 is the same angle, measured from j to i).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from fdi.core.flocking import neighbour_pairs, sq_norm


def standard_normals(rng: np.random.Generator, size: int) -> np.ndarray:
    """``size`` independent N(0, 1) draws (float64) by the Box-Muller transform on
    float32 uniforms: z = sqrt(-2 ln u1) (cos 2 pi u2, sin 2 pi u2).

    The uniforms lie on a 2^-24 grid, so |z| <= sqrt(2 ln 2^24) = 5.77, and each draw
    carries a relative rounding error of ~1e-7. Deterministic for a seeded ``rng``.
    Why Box-Muller in float32 instead of ``rng.standard_normal``: docs/design.md §9.5.
    """
    half = (size + 1) // 2
    u = _uniforms_f32(rng, 2 * half)
    radius = np.sqrt(np.float32(-2.0) * np.log1p(-u[:half]))  # 1 - u in (0, 1]
    angle = np.float32(2.0 * np.pi) * u[half:]
    out = np.empty(2 * half)
    np.multiply(radius, np.cos(angle), out=out[:half])
    np.multiply(radius, np.sin(angle), out=out[half:])
    return out[:size]


_INV_2_24 = np.float32(1.0 / 16777216.0)


def _uniforms_f32(rng: np.random.Generator, size: int) -> np.ndarray:
    """``rng.random(size, dtype=np.float32)``: the same numbers, and the same stream after
    them (docs/design.md §9.5). numpy makes a float32 uniform from 32 random bits as
    (b >> 8) 2^-24, taking a PCG64 output's low half, then its high half; on a
    little-endian machine that is the outputs' uint32 view, drawn in one call. Anything
    else (an odd ``size``, another bit generator, a half output pending) goes to numpy."""
    bitgen = rng.bit_generator
    if (size % 2 or sys.byteorder != "little" or not isinstance(bitgen, np.random.PCG64)
            or bitgen.state["has_uint32"]):
        return rng.random(size, dtype=np.float32)
    bits = bitgen.random_raw(size // 2).view(np.uint32)
    bits >>= np.uint32(8)
    out = bits.astype(np.float32)
    out *= _INV_2_24
    return out


@dataclass(frozen=True)
class NoiseParams:
    """One-sigma sensor noise, white per tick; zero everywhere is the paper's noise-free
    setting. The values are datasheet figures (docs/design.md §8.2).

    Attributes
    ----------
    pos_sigma : float
        A robot's own localisation (m), RTK-GNSS / UWB class.
    vel_sigma : float
        Its own velocity (m/s), odometry fused with the localisation.
    range_sigma : float
        Range of a reading of another robot (m), 2-D lidar class.
    bearing_sigma_deg : float
        Bearing of that reading (degrees).
    """

    pos_sigma: float = 0.02
    vel_sigma: float = 0.02
    range_sigma: float = 0.02
    bearing_sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        for name in ("pos_sigma", "vel_sigma", "range_sigma", "bearing_sigma_deg"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"noise {name} must be finite and >= 0, got {val}")

    @property
    def bearing_sigma(self) -> float:
        """Bearing noise in radians."""
        return math.radians(self.bearing_sigma_deg)

    @classmethod
    def zero(cls) -> NoiseParams:
        return cls(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Observation:
    """What a set of robots sensed at one tick.

    ``robots`` (q,) are the observing robots, with ``own_p``/``own_v`` (q, 2) their
    localisation. The readings are a table sorted by (observer, target): ``observer`` (m,)
    holds robot ids (members of ``robots``), ``target`` (m,) the sensed robot's id,
    ``range_m`` and ``bearing_rad`` the readings. ``leader_p``/``leader_v`` is the virtual
    leader's reference state, which every robot knows (it is the mission, not a sensed
    quantity).
    """

    tick: int
    t: float
    robots: np.ndarray
    own_p: np.ndarray
    own_v: np.ndarray
    observer: np.ndarray
    target: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    leader_p: np.ndarray
    leader_v: np.ndarray
    applied: np.ndarray | None = None

    def for_robots(self, ids: np.ndarray | list[int]) -> Observation:
        """The sub-observation of robots ``ids`` (in the order given)."""
        ids = np.asarray(ids, dtype=np.intp)
        pos = self.robots.searchsorted(ids)
        clipped = np.minimum(pos, max(self.robots.size - 1, 0))
        if self.robots.size == 0 or np.any(self.robots[clipped] != ids):
            raise KeyError(f"robots {ids.tolist()} not all in this observation")
        # The readings are sorted by observer, so each robot's rows are one slice.
        lo = self.observer.searchsorted(ids, side="left")
        hi = self.observer.searchsorted(ids, side="right")
        rows = (
            np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)])
            if ids.size
            else np.zeros(0, dtype=np.intp)
        ).astype(np.intp)
        return Observation(
            tick=self.tick,
            t=self.t,
            robots=ids,
            own_p=self.own_p[pos],
            own_v=self.own_v[pos],
            observer=self.observer[rows],
            target=self.target[rows],
            range_m=self.range_m[rows],
            bearing_rad=self.bearing_rad[rows],
            leader_p=self.leader_p,
            leader_v=self.leader_v,
            applied=None if self.applied is None else self.applied[pos],
        )

    def applied_ticks(self) -> np.ndarray:
        """(q,) int64: ``applied``, or k - 1 for every robot when it is ``None``."""
        if self.applied is None:
            return np.full(self.robots.size, self.tick - 1, dtype=np.int64)
        return np.asarray(self.applied, dtype=np.int64)

    def relative_positions(self) -> np.ndarray:
        """Eq. (15) with the sign of p_j - p_i: (m, 2) relative positions from readings.

        The cosine and sine of the bearing are taken in float32 (error < 3e-7 rad,
        including the rounding of the bearing itself), then scaled by the range in
        float64 (docs/design.md §9.5). Every robot, in ``fdi sim`` and in an agent
        process alike, runs this very function on the same float64 readings, so the two
        backends stay bit-identical.
        """
        b = self.bearing_rad.astype(np.float32)
        out = np.empty((self.range_m.size, 2))
        out[:, 0] = np.cos(b)
        out[:, 1] = np.sin(b)
        # One axis at a time, not range_m[:, None] broadcast (docs/design.md §9.4).
        np.multiply(out[:, 0], self.range_m, out=out[:, 0])
        np.multiply(out[:, 1], self.range_m, out=out[:, 1])
        return out


def sense(
    tick: int,
    t: float,
    p: np.ndarray,
    v: np.ndarray,
    leader_p: np.ndarray,
    leader_v: np.ndarray,
    sensing_range: float,
    noise: NoiseParams,
    rng: np.random.Generator,
    neighbours: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Observation:
    """Every robot's noisy localisation and range/bearing readings of all robots within
    ``sensing_range``. The draws are made in a fixed order (localisation, then readings in
    (observer, target) order) so a seed reproduces them exactly. ``neighbours``: the
    pairs within ``sensing_range`` with their offsets, ``(i, j, p_j - p_i,
    ||p_j - p_i||^2)``, if the caller has them already
    (:meth:`fdi.core.flocking.NeighbourList.pairs_with_offsets`)."""
    n = p.shape[0]
    if neighbours is None:
        obs_i, tgt_j = neighbour_pairs(p, sensing_range)
        # take(): the row gather of docs/design.md §9.4.
        d = p.take(tgt_j, axis=0) - p.take(obs_i, axis=0)
        sq = sq_norm(d)
    else:
        obs_i, tgt_j, d, sq = neighbours
    m = obs_i.size
    # One draw for the tick, in the order localisation p, v, then readings.
    w = standard_normals(rng, 4 * n + 2 * m)
    own_p = p + w[: 2 * n].reshape(n, 2) * noise.pos_sigma
    own_v = v + w[2 * n: 4 * n].reshape(n, 2) * noise.vel_sigma
    rng_true = np.sqrt(sq)
    # arctan2 on contiguous copies of d's columns (docs/design.md §9.5).
    brg_true = np.arctan2(np.ascontiguousarray(d[:, 1]), np.ascontiguousarray(d[:, 0]))
    z = w[4 * n:].reshape(m, 2)
    range_m = np.abs(rng_true + z[:, 0] * noise.range_sigma)
    bearing = brg_true + z[:, 1] * noise.bearing_sigma
    return Observation(
        tick=tick,
        t=t,
        robots=np.arange(n, dtype=np.intp),
        own_p=own_p,
        own_v=own_v,
        observer=obs_i,
        target=tgt_j,
        range_m=range_m,
        bearing_rad=bearing,
        leader_p=np.asarray(leader_p, dtype=float),
        leader_v=np.asarray(leader_v, dtype=float),
    )
