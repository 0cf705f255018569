"""The robot's software as a pure state machine: observation in, command out.

``AgentGroup`` holds any set of robots. The simulator runs every robot in one group (so
a tick is a handful of vector operations), an agent process runs a group of one; each
robot only ever uses its own readings, and every reduction runs per robot in table
order, so a robot's numbers do not depend on which group it is in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fdi.core.flocking import FlockParams, table_input
from fdi.core.sensing import NoiseParams, Observation
from fdi.core.tracking import RelativeTracker, TrackerParams, reading_variance


@dataclass(frozen=True)
class AgentParams:
    """What a robot's software is configured with: the flocking law, its sensors'
    datasheet noise (to weight readings), its tracker, and the sample time."""

    flock: FlockParams = field(default_factory=FlockParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    dt: float = 0.01


@dataclass(frozen=True)
class NeighbourTable:
    """Each robot's view of its alpha-neighbours (within r), in absolute terms.

    ``owner`` (m,) indexes the group's robots, ``nbr`` (m,) is the neighbour id,
    ``p``/``v`` (m, 2) its estimated state. This is the content of the reconstructed
    packet of §3.1, and the robot computes its own input from exactly these numbers, so
    a receiver that has the packet can reproduce that input bit for bit.
    """

    owner: np.ndarray
    nbr: np.ndarray
    p: np.ndarray
    v: np.ndarray


@dataclass(frozen=True)
class AgentOutput:
    """One tick's output of a group: commands (q, 2) in the group's robot order, and
    the state each robot used (its own localisation and its neighbour table)."""

    robots: np.ndarray
    u: np.ndarray
    own_p: np.ndarray
    own_v: np.ndarray
    table: NeighbourTable


class AgentGroup:
    """Robots ``ids`` (sorted, unique). Never sees ground truth: only ``Observation``."""

    def __init__(self, ids: list[int] | np.ndarray, params: AgentParams | None = None) -> None:
        ids = np.asarray(ids, dtype=np.intp)
        if ids.ndim != 1 or np.any(np.diff(ids) <= 0):
            raise ValueError("agent ids must be a sorted list of unique ints")
        self.ids = ids
        self.params = params or AgentParams()
        self.tracker = RelativeTracker(self.params.tracker)
        self.u_prev = np.zeros((ids.size, 2))

    def local_index(self, robot_ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.ids, robot_ids)

    def act(self, obs: Observation) -> AgentOutput:
        """Track what was sensed, build the neighbour table, compute eq. (7)."""
        prm = self.params
        if obs.robots.shape != self.ids.shape or np.any(obs.robots != self.ids):
            obs = obs.for_robots(self.ids)
        owner = self.local_index(obs.observer)
        z = obs.relative_positions()
        var = reading_variance(obs.range_m, prm.noise.range_sigma, prm.noise.bearing_sigma)
        self.tracker.update(owner, obs.target, z, var, self.u_prev[owner], prm.dt)

        # Alpha-neighbours: tracked robots estimated within r (eq. 3).
        tr = self.tracker
        near = np.einsum("ik,ik->i", tr.dp, tr.dp) < prm.flock.r**2
        t_owner = tr.observer[near]
        table = NeighbourTable(
            owner=t_owner,
            nbr=tr.target[near],
            p=obs.own_p[t_owner] + tr.dp[near],
            v=obs.own_v[t_owner] + tr.dv[near],
        )
        u = table_input(
            table.owner,
            table.p - obs.own_p[table.owner],
            table.v - obs.own_v[table.owner],
            obs.own_p,
            obs.own_v,
            obs.leader_p,
            obs.leader_v,
            prm.flock,
        )
        self.u_prev = u
        return AgentOutput(self.ids, u, obs.own_p, obs.own_v, table)
