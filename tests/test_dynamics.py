"""Semi-implicit Euler: the measured input of eq. (13) equals the applied input."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.core.dynamics import measured_input
from fdi.core.sensing import NoiseParams
from fdi.scenario import RunConfig
from fdi.sim import Simulator


@pytest.mark.slow
def test_second_difference_equals_applied_input() -> None:
    sim = Simulator(RunConfig(noise=NoiseParams.zero(), duration=30.0))
    ps, us = [], []
    for _ in range(sim.config.ticks):
        p, _, u, u_cmd = sim.step()
        ps.append(p)
        us.append(u)
        np.testing.assert_array_equal(u, u_cmd)  # no fault: applied == commanded
    P, U = np.array(ps), np.array(us)
    um = measured_input(P[2:], P[1:-1], P[:-2], sim.config.dt)
    # positions reach ~500 m, where a float64 ulp is 1e-13; / T^2 that is ~1e-9
    assert np.abs(um - U[1:-1]).max() < 1e-9
    assert np.abs(U).max() > 1.0  # the inputs are not trivially zero
