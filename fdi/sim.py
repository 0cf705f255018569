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
from fdi.monitor import FDIMonitor, FlockMonitor, link_rows, link_true_loss
from fdi.netem.relay import Relay
from fdi.record import RecordWriter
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
        flock = FlockMonitor(cfg, every=metric_every)
        fdi = FDIMonitor(cfg)
        writer = RecordWriter(out_dir, cfg.n, cfg.to_dict()) if out_dir is not None else None
        t0 = time.perf_counter()
        try:
            for k in range(ticks):
                t = self.world.t
                p, v, u, u_cmd = self.step()
                out = self.last
                assert out is not None
                flock.sample(k, t, p, v)
                true_loss = link_true_loss(self.loss, out.links, p, t, cfg.flock.r)
                events = fdi.on_tick(t, p, out.alarms, out.links, true_loss)
                if writer is not None:
                    writer.frame(k, t, p, v, u, u_cmd)
                    writer.links(link_rows(k, out.links, true_loss))
                    for ev in events:
                        writer.event(ev)
                if progress is not None:
                    progress(k + 1, ticks)
            wall = time.perf_counter() - t0
            summary = {
                "backend": "sim",
                "n": cfg.n,
                "seed": cfg.seed,
                "duration_s": cfg.duration,
                "ticks": ticks,
                "wall_s": wall,
                "steps_per_s": ticks / wall if wall > 0 else None,
                "thresholds": cfg.thresholds_used() if cfg.detection.enabled else None,
                **fdi.summary(),
                **flock.summary(self.world.p, self.world.v),
                "rejected_inputs": self.agents.rejected,
            }
            if writer is not None:
                writer.summary(summary)
            return summary
        finally:
            if writer is not None:
                writer.close()
