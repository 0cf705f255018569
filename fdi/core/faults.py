"""Time-triggered actuator faults (docs/design.md §4.12).

A fault acts on the *actuator*: the faulty robot's software keeps computing and
reporting its nominal command, while the world applies a corrupted one. Specs read
``ROBOT:KIND[=ARGS]@ONSET_S``, for example ``3:stop@0.75`` or ``7:bias=3,0@2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAMMAR = (
    "a fault reads ROBOT:KIND[=ARGS]@ONSET_S, with KIND one of "
    "stop, stuck, bias=AX,AY (m/s^2), scale=K, random=SIGMA (m/s^2); "
    "e.g. 3:stop@0.75, 7:bias=3,0@2, 2:scale=0.3@5, 4:random=5@1"
)

# kind -> number of float arguments
KINDS: dict[str, int] = {"stop": 0, "stuck": 0, "bias": 2, "scale": 1, "random": 1}


class FaultSpecError(ValueError):
    """A fault spec that does not parse; the message says why and restates the grammar."""


@dataclass(frozen=True)
class Fault:
    """One actuator fault on ``robot`` from ``onset_s`` on.

    - ``stop``: the robot halts (the acceleration that zeroes its velocity in one step) and
      stays, an obstacle.
    - ``stuck``: the applied input is frozen at zero; the robot drifts at its last velocity.
    - ``bias``: a constant acceleration ``args = (ax, ay)`` is added.
    - ``scale``: loss of effectiveness, the input is multiplied by ``args[0]``.
    - ``random``: white Gaussian noise of standard deviation ``args[0]`` per axis is added.
    """

    robot: int
    kind: str
    onset_s: float
    args: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise FaultSpecError(f"unknown fault kind {self.kind!r}; {GRAMMAR}")
        if len(self.args) != KINDS[self.kind]:
            raise FaultSpecError(
                f"fault kind {self.kind!r} takes {KINDS[self.kind]} argument(s), "
                f"got {len(self.args)}; {GRAMMAR}"
            )
        if self.robot < 0:
            raise FaultSpecError(f"robot id must be >= 0, got {self.robot}; {GRAMMAR}")
        if not (math.isfinite(self.onset_s) and self.onset_s >= 0):
            raise FaultSpecError(
                f"onset must be a finite time >= 0 s, got {self.onset_s}; {GRAMMAR}"
            )
        if not all(math.isfinite(a) for a in self.args):
            raise FaultSpecError(f"fault arguments must be finite, got {self.args}; {GRAMMAR}")
        if self.kind == "random" and self.args[0] < 0:
            raise FaultSpecError(f"random fault sigma must be >= 0, got {self.args[0]}; {GRAMMAR}")

    @property
    def spec(self) -> str:
        """The canonical spec string that parses back to this fault."""
        args = "=" + ",".join(f"{a:g}" for a in self.args) if self.args else ""
        return f"{self.robot}:{self.kind}{args}@{self.onset_s:g}"

    def to_dict(self) -> dict[str, object]:
        return {
            "robot": self.robot,
            "kind": self.kind,
            "onset_s": self.onset_s,
            "args": list(self.args),
            "spec": self.spec,
        }


def parse_fault(spec: str) -> Fault:
    """Parse ``ROBOT:KIND[=ARGS]@ONSET_S``; raise FaultSpecError saying what is wrong."""
    text = spec.strip()
    if "@" not in text:
        raise FaultSpecError(f"fault {spec!r} has no '@ONSET_S'; {GRAMMAR}")
    head, onset_text = text.rsplit("@", 1)
    if ":" not in head:
        raise FaultSpecError(f"fault {spec!r} has no 'ROBOT:' prefix; {GRAMMAR}")
    robot_text, kind_text = head.split(":", 1)
    try:
        robot = int(robot_text)
    except ValueError:
        raise FaultSpecError(
            f"fault {spec!r}: robot id {robot_text!r} is not an integer; {GRAMMAR}"
        ) from None
    try:
        onset = float(onset_text)
    except ValueError:
        raise FaultSpecError(
            f"fault {spec!r}: onset {onset_text!r} is not a number of seconds; {GRAMMAR}"
        ) from None
    kind, _, arg_text = kind_text.partition("=")
    kind = kind.strip()
    if kind not in KINDS:
        raise FaultSpecError(f"fault {spec!r}: unknown kind {kind!r}; {GRAMMAR}")
    args: tuple[float, ...] = ()
    if arg_text:
        try:
            args = tuple(float(a) for a in arg_text.split(","))
        except ValueError:
            raise FaultSpecError(
                f"fault {spec!r}: arguments {arg_text!r} are not numbers; {GRAMMAR}"
            ) from None
    return Fault(robot=robot, kind=kind, onset_s=onset, args=args)


def onset_tick(onset_s: float, dt: float) -> int:
    """First tick k with k * dt >= onset_s (robust to the rounding of k * dt)."""
    return max(0, math.ceil(onset_s / dt - 1e-9))


class FaultInjector:
    """Applies a fault list to commanded inputs, tick by tick.

    The loop is over faults, not robots, and a run has a handful of faults.
    """

    def __init__(self, faults: list[Fault] | tuple[Fault, ...], n: int, dt: float,
                 rng: np.random.Generator) -> None:
        for f in faults:
            if f.robot >= n:
                raise FaultSpecError(
                    f"fault {f.spec!r} names robot {f.robot}, but the run has robots 0..{n - 1}"
                )
        robots = [f.robot for f in faults]
        if len(set(robots)) != len(robots):
            raise FaultSpecError(f"at most one fault per robot, got {sorted(robots)}")
        self.faults = tuple(faults)
        self.dt = dt
        self._onsets = [onset_tick(f.onset_s, dt) for f in self.faults]
        self._rng = rng

    def active(self, k: int) -> np.ndarray:
        """Ids of robots whose fault is active at tick k."""
        return np.array(
            [f.robot for f, k0 in zip(self.faults, self._onsets, strict=True) if k >= k0],
            dtype=np.intp,
        )

    def apply(self, k: int, u_cmd: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The input the actuators really apply at tick k, given commands and velocities."""
        u = np.array(u_cmd, dtype=float, copy=True)
        for f, k0 in zip(self.faults, self._onsets, strict=True):
            if k < k0:
                continue
            i = f.robot
            if f.kind == "stop":
                u[i] = -v[i] / self.dt
            elif f.kind == "stuck":
                u[i] = 0.0
            elif f.kind == "bias":
                u[i] = u[i] + np.asarray(f.args)
            elif f.kind == "scale":
                u[i] = f.args[0] * u[i]
            elif f.kind == "random":
                u[i] = u[i] + self._rng.normal(0.0, f.args[0], size=2)
        return u
