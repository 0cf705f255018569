"""A throwaway rehearsal of a robot's tick, which an agent process runs before it joins.

``warm_up`` makes the first calls of the agent's code (numpy routines, the interpreter's
lazily built caches) on a synthetic three-robot scene with groups of its own, so the
real robot's first tick costs what any tick costs while its ``AgentGroup`` is never
touched: its state, and the run's record, stay what they are without it
(docs/design.md §3.3).
"""

from __future__ import annotations

import time

import numpy as np

from fdi.agent.agent import AgentGroup, AgentOutput
from fdi.agent.params import AgentParams
from fdi.core.packets import Inbox
from fdi.core.sensing import sense

WARM_TICKS = 3  # ticks of the rehearsal: the second and later carry packets


def warm_up(params: AgentParams, ticks: int = WARM_TICKS) -> tuple[AgentOutput, float]:
    """Run robot 0 of a synthetic scene (robots 0, 1, 2 at 5 m of one another, moving
    at 1 m/s) for ``ticks`` ticks, robot 0 alone in its group as in an agent process and
    fed the packets of the other two; returns its last output and the wall time (s).

    Everything it uses is created here (groups, positions, its own generator seeded 0),
    so nothing outside changes.
    """
    t0 = time.perf_counter()
    me, others = AgentGroup([0], params), AgentGroup([1, 2], params)
    rng = np.random.default_rng(0)
    p = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    v = np.ones((3, 2)) / np.sqrt(2.0)
    lp, lv = np.array([10.0, 10.0]), v[0].copy()
    inbox = Inbox.empty()
    out: AgentOutput | None = None
    # Every robot senses the other two; handed to sense() so that no neighbour search
    # (and no scipy) is loaded into an agent process.
    obs_i = np.array([0, 0, 1, 1, 2, 2], dtype=np.intp)
    tgt_j = np.array([1, 2, 0, 2, 0, 1], dtype=np.intp)
    for k in range(max(1, ticks)):
        d = p[tgt_j] - p[obs_i]
        pairs = (obs_i, tgt_j, d, np.einsum("ij,ij->i", d, d))
        obs = sense(k, k * params.dt, p, v, lp, lv, 2.0 * params.flock.r, params.noise, rng,
                    neighbours=pairs)
        out = me.act(obs.for_robots([0]), inbox)
        inbox = Inbox.for_one(0, others.act(obs.for_robots([1, 2]), Inbox.empty()).packets)
        p = p + v * params.dt
        lp = lp + lv * params.dt
    assert out is not None
    return out, time.perf_counter() - t0
