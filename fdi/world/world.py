"""The world: ground truth, physics, actuator faults and the sensor model (pure class)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from fdi.core.dynamics import step
from fdi.core.faults import Fault, FaultInjector
from fdi.core.flocking import FlockParams, NeighbourList
from fdi.core.sensing import NoiseParams, Observation, sense
from fdi.core.stream import LATE_STREAM, link_uniform
from fdi.world.leader import LeaderPath, parse_leader


@dataclass(frozen=True)
class WorldParams:
    """The world's setup (paper §5). Robots start at rest, uniform in the start box; the
    sensing range is 2 r (§3.2).

    Attributes
    ----------
    n : int
        Number of robots, 10.
    dt : float
        Sample time T (s), 0.01.
    seed : int
        Seed of the start positions, the sensor noise and the faults' randomness.
    leader : str
        The virtual leader's path (``line``, ``circle:R``, ``zigzag:A,P``), from the
        centre of the start box.
    leader_speed : float
        The leader's speed (m/s), 16.
    init_side : float
        Side of the square start box ``[0, init_side]^2`` (m), 50.
    noise : NoiseParams
        The sensors' noise.
    flock : FlockParams
        The flocking law (the world needs r for the sensing range).
    faults : tuple of Fault
        Actuator faults injected during the run.
    late : float
        Probability in [0, 1) that a robot's command of a tick misses its deadline, drawn
        per (robot, tick) from the counter-based stream; the actuator then holds its last
        command (docs/design.md §3.7). 0: every command is on time.
    hold_limit_s : float
        The actuator's watchdog (s), 0.5: a held command older than this is dropped and
        the actuator applies zero (the robot coasts) until a new command arrives; the
        applied tick it reports is then -1, "no command". ``inf``: it holds for ever.
    """

    n: int = 10
    dt: float = 0.01
    seed: int = 0
    leader: str = "line"
    leader_speed: float = 16.0
    init_side: float = 50.0
    noise: NoiseParams = field(default_factory=NoiseParams)
    flock: FlockParams = field(default_factory=FlockParams)
    faults: tuple[Fault, ...] = ()
    late: float = 0.0
    hold_limit_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.late) and 0.0 <= self.late < 1.0):
            raise ValueError(f"late must be in [0, 1), got {self.late}")
        if not self.hold_limit_s > 0.0:
            raise ValueError(f"hold_limit_s must be > 0 s (inf: no limit), "
                             f"got {self.hold_limit_s}")
        if self.n < 1:
            raise ValueError(f"need at least one robot, got n={self.n}")
        if not (self.dt > 0):
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if not (self.init_side > 0):
            raise ValueError(f"init_side must be > 0, got {self.init_side}")

    @property
    def sensing_range(self) -> float:
        """Sensing range 2r (§3.2: twice the communication range)."""
        return 2.0 * self.flock.r

    def leader_path(self) -> LeaderPath:
        half = self.init_side / 2.0
        return parse_leader(self.leader, self.leader_speed, (half, half))


class World:
    """Owns the true state. ``observe()`` gives tick k's sensor readings, ``step(u)``
    applies the commanded inputs through the (possibly faulty) actuators.

    Each actuator is a zero-order hold (docs/design.md §3.7): it keeps the last command
    that arrived in time and the tick of that command. A robot whose command of tick k is
    late applies its held command in the step k -> k+1 (zeros before any command arrived),
    and the fault, if any, acts on that. A late command that still comes, after its own
    step (``step``'s ``delayed``; ``hold_late`` in real time), is held from the next step
    on, if it is newer than the held one. A held command older than ``hold_limit_s``
    expires: the actuator applies zero until a new command arrives (``hold_expired``
    counts the holds that expired). ``applied_tick`` (n,) is the tick of the command each
    actuator applied in the last step (-1: none, zero; k - 1 when on time); the
    observation of the next tick carries it.
    """

    def __init__(self, params: WorldParams) -> None:
        self.params = params
        self.path = params.leader_path()
        init_rng = np.random.default_rng([params.seed, 0])
        self._sense_rng = np.random.default_rng([params.seed, 1])
        self.faults = FaultInjector(
            params.faults, params.n, params.dt, np.random.default_rng([params.seed, 2])
        )
        self.p = init_rng.uniform(0.0, params.init_side, size=(params.n, 2))
        self.v = np.zeros((params.n, 2))
        self.u_applied = np.zeros((params.n, 2))
        self.u_held = np.zeros((params.n, 2))  # the actuators' held commands
        self.held_tick = np.full(params.n, -1, dtype=np.int64)  # their ticks
        self.applied_tick = self.held_tick.copy()  # of the step k-1 -> k
        limit = params.hold_limit_s / params.dt
        self._hold_ticks = math.floor(limit + 1e-9) if math.isfinite(limit) else None
        self.hold_expired = 0  # holds that expired
        self.k = 0
        self._obs: Observation | None = None
        self._sensed = NeighbourList(params.sensing_range)  # who senses whom, kept per tick

    def inject(self, fault: Fault) -> None:
        """Add a fault to the running world (its onset may be now or later). The fault
        stream is the same generator, so this equals a world built with the fault."""
        faults = (*self.faults.faults, fault)
        self.faults = FaultInjector(faults, self.params.n, self.params.dt, self.faults._rng)

    @property
    def t(self) -> float:
        return self.k * self.params.dt

    def leader_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.path.state(self.t)

    def observe(self) -> Observation:
        """Tick k's readings for every robot (drawn once per tick), with the tick of the
        command each actuator applied in the step k-1 -> k."""
        if self._obs is None or self._obs.tick != self.k:
            lp, lv = self.leader_state()
            obs = sense(
                self.k, self.t, self.p, self.v, lp, lv,
                self.params.sensing_range, self.params.noise, self._sense_rng,
                neighbours=self._sensed.pairs_with_offsets(self.p),
            )
            self._obs = dataclasses.replace(obs, applied=self.applied_tick.copy())
        return self._obs

    def late_mask(self, k: int) -> np.ndarray:
        """(n,) bool: whose command of tick ``k`` misses its deadline under ``late`` = P.

        Robot i misses when ``link_uniform(seed, i, i, k, LATE_STREAM) < P``, a pure
        function of (seed, robot, tick), so every backend draws the same misses.
        """
        n = self.params.n
        if self.params.late <= 0.0:
            return np.zeros(n, dtype=bool)
        ids = np.arange(n, dtype=np.int64)
        return link_uniform(self.params.seed, ids, ids, np.int64(k),
                            stream=LATE_STREAM) < self.params.late

    def hold_late(self, robot: int, tick: int, u_cmd: np.ndarray) -> bool:
        """Robot ``robot``'s command ``u_cmd`` (2,) of ``tick``, which arrived after the
        step tick -> tick + 1 was taken without it: its actuator holds it from the next
        step on, if it is newer than the command it holds (the zero-order hold keeps the
        last command received, docs/design.md §3.7). Returns whether it is held now."""
        u_cmd = np.asarray(u_cmd, dtype=float).reshape(2)
        if not (0 <= tick < self.k and tick > self.held_tick[robot]):
            return False
        if not np.all(np.isfinite(u_cmd)):
            raise ValueError("commands must be finite")
        self.u_held[robot] = u_cmd
        self.held_tick[robot] = tick
        return True

    def step(self, u_cmd: np.ndarray, late: np.ndarray | None = None,
             delayed: np.ndarray | None = None) -> None:
        """Apply commanded inputs (n, 2) through the actuators and advance one tick.

        ``late`` (n,) bool marks the robots whose command missed the tick: their actuator
        holds its last command. ``None``: the misses of ``late_mask(k)``. ``delayed`` (n,)
        bool marks the late commands of ``u_cmd`` that still arrive, after the step: each
        is held from the next step on (``hold_late``). ``None``: every late one (a draw
        of ``late_mask`` delays a command by a tick; it is not lost). Non-finite commands
        are the caller's bug, not a physical event: they raise.
        """
        n = self.params.n
        u_cmd = np.asarray(u_cmd, dtype=float)
        if u_cmd.shape != (n, 2):
            raise ValueError(f"commands must have shape ({n}, 2), got {u_cmd.shape}")
        if not np.all(np.isfinite(u_cmd)):
            raise ValueError("commands must be finite")
        late = self.late_mask(self.k) if late is None else np.asarray(late, dtype=bool)
        if late.shape != (n,):
            raise ValueError(f"late must have shape ({n},), got {late.shape}")
        delayed = late if delayed is None else late & np.asarray(delayed, dtype=bool)
        if delayed.shape != (n,):
            raise ValueError(f"delayed must have shape ({n},), got {delayed.shape}")
        self.observe()  # the readings of tick k exist before the state moves on
        on_time = ~late
        self.u_held[on_time] = u_cmd[on_time]
        self.held_tick[on_time] = self.k
        if self._hold_ticks is not None:
            expired = (self.held_tick >= 0) & (self.k - self.held_tick > self._hold_ticks)
            if np.count_nonzero(expired):
                self.u_held[expired] = 0.0
                self.held_tick[expired] = -1
                self.hold_expired += int(np.count_nonzero(expired))
        self.applied_tick = self.held_tick.copy()
        self.u_applied = self.faults.apply(self.k, self.u_held, self.v)
        self.p, self.v = step(self.p, self.v, self.u_applied, self.params.dt)
        self.u_held[delayed] = u_cmd[delayed]  # arrived during the step: held from the next
        self.held_tick[delayed] = self.k
        self.k += 1
