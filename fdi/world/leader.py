"""Paths of the virtual leader (the gamma agent of eq. 6).

The leader moves at constant speed (16 m/s in the paper, §5) from the centre of the
start box, heading +x. ``line`` is the paper's case; ``circle:RADIUS`` and
``zigzag:AMPLITUDE,PERIOD`` exist because a flock that only cruises straight commands
almost nothing, which leaves faults such as ``stuck`` or ``scale`` unobservable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LEADER_GRAMMAR = "leader path is one of: line, circle:RADIUS, zigzag:AMPLITUDE,PERIOD"


@dataclass(frozen=True)
class LeaderPath:
    """A constant-speed path; ``state(t)`` gives the leader's position and velocity."""

    kind: str = "line"
    speed: float = 16.0
    start: tuple[float, float] = (25.0, 25.0)
    radius: float = 0.0
    amplitude: float = 0.0
    period: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("line", "circle", "zigzag"):
            raise ValueError(f"unknown leader path {self.kind!r}; {LEADER_GRAMMAR}")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"leader speed must be finite and >= 0, got {self.speed}")
        if self.kind == "circle" and not (self.radius > 0):
            raise ValueError(f"circle radius must be > 0, got {self.radius}; {LEADER_GRAMMAR}")
        if self.kind == "zigzag":
            if not (self.amplitude > 0 and self.period > 0):
                raise ValueError(
                    f"zigzag needs amplitude > 0 and period > 0; {LEADER_GRAMMAR}"
                )
            if 4.0 * self.amplitude / self.period > self.speed:
                raise ValueError(
                    f"zigzag:{self.amplitude:g},{self.period:g} needs a lateral speed "
                    f"4A/P = {4 * self.amplitude / self.period:g} m/s above the leader "
                    f"speed {self.speed:g} m/s: use a smaller amplitude or a longer period"
                )

    @property
    def spec(self) -> str:
        if self.kind == "circle":
            return f"circle:{self.radius:g}"
        if self.kind == "zigzag":
            return f"zigzag:{self.amplitude:g},{self.period:g}"
        return "line"

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Leader position and velocity at time t (s)."""
        x0, y0 = self.start
        s = self.speed
        if self.kind == "circle":
            # Turning left about (x0, y0 + R); angular rate s / R.
            w = s / self.radius
            c, sn = math.cos(w * t), math.sin(w * t)
            p = np.array([x0 + self.radius * sn, y0 + self.radius * (1.0 - c)])
            v = np.array([s * c, s * sn])
            return p, v
        if self.kind == "zigzag":
            # Triangle wave in y (amplitude A, period P), constant speed overall.
            vy_mag = 4.0 * self.amplitude / self.period
            vx = math.sqrt(s * s - vy_mag * vy_mag)
            ph = (t / self.period) % 1.0
            if ph < 0.25:
                y, vy = 4.0 * self.amplitude * ph, vy_mag
            elif ph < 0.75:
                y, vy = self.amplitude * (2.0 - 4.0 * ph), -vy_mag
            else:
                y, vy = self.amplitude * (4.0 * ph - 4.0), vy_mag
            return np.array([x0 + vx * t, y0 + y]), np.array([vx, vy])
        return np.array([x0 + s * t, y0]), np.array([s, 0.0])


def parse_leader(spec: str, speed: float = 16.0,
                 start: tuple[float, float] = (25.0, 25.0)) -> LeaderPath:
    """Parse ``line``, ``circle:RADIUS`` or ``zigzag:AMPLITUDE,PERIOD``."""
    kind, _, args = spec.strip().partition(":")
    try:
        vals = [float(a) for a in args.split(",")] if args else []
    except ValueError:
        raise ValueError(f"leader {spec!r}: arguments are not numbers; {LEADER_GRAMMAR}") from None
    if kind == "line" and not vals:
        return LeaderPath("line", speed, start)
    if kind == "circle" and len(vals) == 1:
        return LeaderPath("circle", speed, start, radius=vals[0])
    if kind == "zigzag" and len(vals) == 2:
        return LeaderPath("zigzag", speed, start, amplitude=vals[0], period=vals[1])
    raise ValueError(f"leader {spec!r} does not parse; {LEADER_GRAMMAR}")
