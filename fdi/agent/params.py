"""What a robot's software is configured with: detection (§3) and the rest of its law.

:class:`FDIParams` is the ``[detection]`` section of a scenario file as it is (plus the
``[plr]`` section in ``plr``); :class:`AgentParams` gathers everything one robot runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fdi.core.control import ControlParams
from fdi.core.flocking import FlockParams
from fdi.core.isolation import IsolationParams
from fdi.core.plr import PLRParams
from fdi.core.residuals import EVALUATIONS, WindowParams
from fdi.core.sensing import NoiseParams
from fdi.core.tracking import TrackerParams

DETECT_MODES = ("adaptive", "packet", "sensor")
AGENT_EVALUATIONS = (*EVALUATIONS, "combined")
THRESHOLD_NAMES = ("packet", "sensor", "packet_energy", "sensor_energy")


@dataclass(frozen=True)
class FDIParams:
    """Fault detection settings of a robot (paper §3); why each value: docs/design.md §5.

    Attributes
    ----------
    enabled : bool
        Detection and isolation on; off, a robot only flocks (``--no-fdi``).
    detect : str
        ``adaptive`` (packet or sensor mode per link by its PLR estimate, §3.3), or
        ``packet`` / ``sensor`` on every link.
    evaluation : str
        The residual evaluation (eq. 9): ``mean`` (norm of the windowed mean residual
        vector), ``energy`` (the RMS of eq. 9), or ``combined`` (an alarm when either
        exceeds its own threshold).
    packet_window, sensor_window : int
        Evaluation window tau of eq. (9) per mode (ticks).
    min_fill : float
        Fraction of a window that must hold residuals before it is evaluated.
    threshold_packet, threshold_sensor : float or None
        J_th of eq. (10) per mode for the ``mean`` (or ``energy``) evaluation (m/s^2);
        None takes it from the calibration file.
    threshold_packet_energy, threshold_sensor_energy : float or None
        J_th of the energy evaluation under ``combined`` (m/s^2); None as above.
    min_track_age : int
        Ticks a sensor track lives before its residuals count.
    sensor_arm_after_s : float
        Sensor-mode alarms are raised from this time on (s).
    sensor_margin_m : float
        Sensor mode watches j while j is estimated within r minus this (m).
    manoeuvre_mps2 : float
        A neighbour of j estimated to accelerate harder than this makes the tick a
        sensor-mode hole (m/s^2).
    manoeuvre_hold_ticks : int
        Ticks a robot's own hard command counts as a manoeuvre of its own.
    lag_nis : float
        A neighbour of j whose track's smoothed NIS exceeds this makes the tick a hole.
    ringing_mps2 : float
        A robot whose track of a neighbour within r (not lost) accelerates harder than
        this from the leader's acceleration stands its sensor mode down: the flock
        around it rings (m/s^2; inf: never).
    sensor_rearm_s : float
        Sensor mode stands down this long after a new suspect, a hard command of the
        robot's own, a ringing neighbourhood, or a neighbour's newly reported flag (s).
    report_hops : int
        How far a report travels: a robot avoids a robot that ``avoid_quorum`` of its
        neighbours avoid only if one of them avoids it on an alarm fewer than
        ``report_hops`` robots away (0: its own), docs/design.md §7.16.
    lost_nis : float
        A link whose own track's smoothed NIS exceeds this stays armed in a stand-down.
    avoid_quorum : int
        A robot steers around (§4) a robot that this many of its trusted neighbours
        report flagged in their packets, as around one it flagged itself, and stands its
        sensor mode down for it; 2.
    unjudged_quorum : int
        A robot also steers around a robot it cannot judge yet (neither mode has a valid
        evaluation on the link: it has only just met it) that this many of its trusted
        neighbours report flagged, until its own windows can judge it; 1.
    plr : PLRParams
        The link PLR estimator (§3.3): the ``[plr]`` section.
    """

    enabled: bool = True
    detect: str = "adaptive"
    evaluation: str = "combined"
    packet_window: int = 50
    sensor_window: int = 200
    min_fill: float = 0.5
    threshold_packet: float | None = None
    threshold_sensor: float | None = None
    threshold_packet_energy: float | None = None
    threshold_sensor_energy: float | None = None
    min_track_age: int = 50
    sensor_arm_after_s: float = 10.0
    sensor_margin_m: float = 1.0
    manoeuvre_mps2: float = 15.0
    manoeuvre_hold_ticks: int = 30
    lag_nis: float = 6.0
    ringing_mps2: float = 8.0
    sensor_rearm_s: float = 5.0
    report_hops: int = 2
    lost_nis: float = 15.0
    avoid_quorum: int = 2
    unjudged_quorum: int = 1
    plr: PLRParams = field(default_factory=PLRParams)

    def __post_init__(self) -> None:
        if self.detect not in DETECT_MODES:
            raise ValueError(f"detect must be one of {DETECT_MODES}, got {self.detect!r}")
        if self.evaluation not in AGENT_EVALUATIONS:
            raise ValueError(
                f"evaluation must be one of {AGENT_EVALUATIONS}, got {self.evaluation!r}")
        if self.packet_window < 1 or self.sensor_window < 1 or self.min_track_age < 0:
            raise ValueError("windows must be >= 1 tick and min_track_age >= 0")
        WindowParams(self.packet_window, self.min_fill)  # checks min_fill
        if self.report_hops < 1:
            raise ValueError(f"report_hops must be >= 1, got {self.report_hops!r}")
        if self.avoid_quorum < 1 or self.unjudged_quorum < 1:
            raise ValueError(f"avoid_quorum and unjudged_quorum must be >= 1, got "
                             f"{self.avoid_quorum!r}, {self.unjudged_quorum!r}")
        for name in THRESHOLD_NAMES:
            val = self.threshold(name)
            if val is not None and not val > 0:
                raise ValueError(f"threshold_{name} must be > 0 (leave it out to take it "
                                 f"from the calibration file), got {val!r}")

    def threshold(self, name: str) -> float | None:
        """The threshold ``threshold_<name>`` (None: from the calibration file)."""
        return getattr(self, f"threshold_{name}")

    def window(self, mode: str) -> WindowParams:
        """The evaluation window of ``mode`` (``packet`` or ``sensor``)."""
        length = self.packet_window if mode == "packet" else self.sensor_window
        return WindowParams(length, self.min_fill)

    @property
    def primary_evaluation(self) -> str:
        """The evaluation ``threshold_packet``/``threshold_sensor`` apply to."""
        return "mean" if self.evaluation == "combined" else self.evaluation

    def threshold_sources(self) -> list[tuple[str, str, str]]:
        """``(name, evaluation, mode)`` of every threshold the evaluation uses."""
        out = [("packet", self.primary_evaluation, "packet"),
               ("sensor", self.primary_evaluation, "sensor")]
        if self.evaluation == "combined":
            out += [("packet_energy", "energy", "packet"), ("sensor_energy", "energy", "sensor")]
        return out

    def resolved(self) -> bool:
        """Whether every threshold the evaluation uses is set."""
        return all(self.threshold(name) is not None for name, _, _ in self.threshold_sources())

    def alarm_threshold(self, name: str) -> float:
        """``threshold_<name>`` as the agent compares with it (inf where none is set)."""
        val = self.threshold(name)
        return math.inf if val is None else float(val)


@dataclass(frozen=True)
class AgentParams:
    """Everything one robot's software runs with.

    Attributes
    ----------
    flock : FlockParams
        The flocking law (eqs. 4-7).
    noise : NoiseParams
        The datasheet noise of its sensors, to weight readings.
    tracker : TrackerParams
        Its relative-state tracker of every sensed robot.
    isolation : IsolationParams
        The isolation geometry (§4).
    fdi : FDIParams
        Detection (§3), with its thresholds resolved.
    dt : float
        Sample time T (s).
    """

    flock: FlockParams = field(default_factory=FlockParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    isolation: IsolationParams = field(default_factory=IsolationParams)
    fdi: FDIParams = field(default_factory=FDIParams)
    dt: float = 0.01

    @property
    def control(self) -> ControlParams:
        """The law the robot's command comes from."""
        return ControlParams(flock=self.flock, isolation=self.isolation, dt=self.dt,
                             isolate=self.fdi.enabled)
