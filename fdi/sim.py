"""The in-process backend: one World, every robot's agent and the radio relay in
lock-step, no Zenoh. Packets broadcast at tick k reach their receivers at tick k+1."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fdi.agent.agent import AgentGroup, AgentOutput
from fdi.core.packets import Inbox
from fdi.monitor import FlockMonitor, RunObserver
from fdi.netem.relay import Relay
from fdi.scenario import RunConfig
from fdi.world.world import World

Progress = Callable[[int, int], None]

__all__ = ["FlockMonitor", "Simulator"]


class Simulator:
    """World + an AgentGroup of every robot + the relay. ``step()`` advances one tick."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.world = World(config.world_params())
        self.agents = AgentGroup(np.arange(config.n), config.agent_params())
        self.loss = config.loss_model()
        self.relay = Relay(self.loss, config.flock.r)
        self.inbox = Inbox.empty()
        self.last: AgentOutput | None = None

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance one tick; return the state it started from and the inputs of the tick:
        ``(p(k), v(k), u_applied(k), u_cmd(k))``. ``self.last`` holds the agents' output."""
        w = self.world
        p, v, t = w.p, w.v, w.t
        out = self.agents.act(w.observe(), self.inbox)
        if self.config.detection.enabled:  # without FDI nobody reads a packet
            self.inbox = self.relay.deliver(out.packets, p, t).inbox
        w.step(out.u)
        self.last = out
        return p, v, w.u_applied, out.u

    def run(self, out_dir: str | Path | None = None, progress: Progress | None = None,
            metric_every: int = 10) -> dict[str, Any]:
        """Run the configured duration; write a record to ``out_dir`` if given."""
        cfg = self.config
        ticks = cfg.ticks
        obs = RunObserver(cfg, out_dir, metric_every=metric_every)
        t0 = time.perf_counter()
        try:
            for k in range(ticks):
                t = self.world.t
                p, v, u, u_cmd = self.step()
                out = self.last
                assert out is not None
                obs.tick(k, t, p, v, u, u_cmd, out.alarms, out.links)
                if progress is not None:
                    progress(k + 1, ticks)
            wall = time.perf_counter() - t0
            summary = obs.summary(self.world.p, self.world.v, backend="sim", wall_s=wall,
                                  steps_per_s=ticks / wall if wall > 0 else None,
                                  rejected_inputs=self.agents.rejected,
                                  hold_expired=self.world.hold_expired)
            obs.write_summary(summary)
            return summary
        finally:
            obs.close()
