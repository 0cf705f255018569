"""The paper's setup flocks: 10 robots, seed-drawn start in [0, 50]^2, leader at 16 m/s."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.agent.params import FDIParams
from fdi.core.metrics import nearest_neighbour_distances, velocity_spread
from fdi.scenario import RunConfig
from fdi.sim import Simulator

pytestmark = [pytest.mark.slow, pytest.mark.regression]  # ten 30-s runs

SEEDS = range(10)


@pytest.fixture(scope="module")
def runs() -> list[tuple[Simulator, dict]]:
    out = []
    for seed in SEEDS:
        # The flocking law itself (the foundation): no faults, so FDI would only add cost;
        # fault-free runs with FDI on are in tests/test_fdi_runs.py.
        sim = Simulator(RunConfig(seed=seed, duration=30.0,
                                  detection=FDIParams(enabled=False)))
        out.append((sim, sim.run()))
    return out


def test_flock_forms_within_30_s(runs: list[tuple[Simulator, dict]]) -> None:
    for sim, summary in runs:
        w = sim.world
        seed = sim.config.seed
        assert velocity_spread(w.v) < 0.5, seed
        assert abs(np.linalg.norm(w.v.mean(axis=0)) - 16.0) < 0.05 * 16.0, seed
        assert abs(nearest_neighbour_distances(w.p).mean() - 7.0) < 0.1 * 7.0, seed
        assert summary["min_pair_distance_after_5s_m"] > 3.0, seed


def test_flocking_time(runs: list[tuple[Simulator, dict]]) -> None:
    """How long flocking takes (spread < 0.5 m/s and spacing within 10 % of d)."""
    times = [s["flocked_at_s"] for _, s in runs]
    assert all(t is not None for t in times), times
    assert max(times) < 20.0, times
    print("flocked at (s), seeds 0-9:", times)


def test_summary_matches_the_final_state(runs: list[tuple[Simulator, dict]]) -> None:
    sim, summary = runs[0]
    assert summary["final_velocity_spread_mps"] == velocity_spread(sim.world.v)
    assert summary["n"] == 10 and summary["ticks"] == 3000
