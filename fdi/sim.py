"""The in-process backend: one World and all robots' agents in lock-step, no Zenoh."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fdi.agent.agent import AgentGroup
from fdi.core.metrics import min_pair_distance, nearest_neighbour_distances, velocity_spread
from fdi.record import RecordWriter
from fdi.scenario import RunConfig
from fdi.world.world import World

Progress = Callable[[int, int], None]

FLOCKED_SPREAD_MPS = 0.5
FLOCKED_SPACING_TOL = 0.10


class FlockMonitor:
    """Running flock metrics over healthy robots, sampled every ``every`` ticks.

    "Flocked" means: velocity spread under 0.5 m/s and mean nearest-neighbour distance
    within 10 % of d (the criteria of the foundation issue).
    """

    def __init__(self, config: RunConfig, every: int = 10) -> None:
        self.config = config
        self.every = every
        self.healthy = np.ones(config.n, dtype=bool)
        for f in config.faults:
            self.healthy[f.robot] = False
        self.flocked_at_s: float | None = None
        self.min_pair_after_5s = float("inf")
        self.spread_series: list[tuple[float, float]] = []

    def sample(self, k: int, t: float, p: np.ndarray, v: np.ndarray) -> None:
        if k % self.every:
            return
        spread = velocity_spread(v, self.healthy)
        self.spread_series.append((t, spread))
        if t >= 5.0 and self.config.n > 1:
            self.min_pair_after_5s = min(self.min_pair_after_5s, min_pair_distance(p))
        if self.flocked_at_s is None and self.config.n > 1:
            nn = nearest_neighbour_distances(p[self.healthy]).mean()
            d = self.config.flock.d
            if spread < FLOCKED_SPREAD_MPS and abs(nn - d) < FLOCKED_SPACING_TOL * d:
                self.flocked_at_s = t

    def summary(self, p: np.ndarray, v: np.ndarray) -> dict[str, Any]:
        h = self.healthy
        nn = nearest_neighbour_distances(p[h]) if h.sum() > 1 else np.array([np.inf])
        return {
            "final_velocity_spread_mps": velocity_spread(v, h),
            "final_mean_speed_mps": float(np.linalg.norm(v[h].mean(axis=0))),
            "final_mean_nn_distance_m": float(nn.mean()),
            "min_pair_distance_after_5s_m": self.min_pair_after_5s,
            "flocked_at_s": self.flocked_at_s,
        }


class Simulator:
    """World + an AgentGroup of every robot. ``step()`` advances one tick."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.world = World(config.world_params())
        self.agents = AgentGroup(np.arange(config.n), config.agent_params())

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance one tick; return the state it started from and the inputs of the tick:
        ``(p(k), v(k), u_applied(k), u_cmd(k))``."""
        w = self.world
        p, v = w.p, w.v
        out = self.agents.act(w.observe())
        w.step(out.u)
        return p, v, w.u_applied, out.u

    def run(self, out_dir: str | Path | None = None, progress: Progress | None = None,
            metric_every: int = 10) -> dict[str, Any]:
        """Run the configured duration; write a record to ``out_dir`` if given."""
        cfg = self.config
        ticks = cfg.ticks
        monitor = FlockMonitor(cfg, every=metric_every)
        writer = RecordWriter(out_dir, cfg.n, cfg.to_dict()) if out_dir is not None else None
        t0 = time.perf_counter()
        try:
            for k in range(ticks):
                t = self.world.t
                p, v, u, u_cmd = self.step()
                monitor.sample(k, t, p, v)
                if writer is not None:
                    writer.frame(k, t, p, v, u, u_cmd)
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
                "faults": [f.to_dict() for f in cfg.faults],
                **monitor.summary(self.world.p, self.world.v),
            }
            if writer is not None:
                writer.summary(summary)
            return summary
        finally:
            if writer is not None:
                writer.close()
