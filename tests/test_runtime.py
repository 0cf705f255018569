"""fdi/runtime.py: the allocator setting every fdi process applies at start."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from fdi.runtime import tune_allocator

# A fresh process (malloc's state is per process): n = 1,000 robots at the paper's start
# density, 20 warm-up ticks, then the minor page faults of 200 ticks.
CHILD = r"""
import json, math, resource, sys
from fdi.runtime import tune_allocator
tuned = tune_allocator() if sys.argv[1] == "1" else False
from fdi.agent.params import FDIParams
from fdi.scenario import RunConfig
from fdi.sim import Simulator
n = 1000
sim = Simulator(RunConfig(n=n, seed=0, duration=10.0, init_side=50 * math.sqrt(n / 10),
                          detection=FDIParams(enabled=False)))
for _ in range(20):
    sim.step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(200):
    sim.step()
after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"tuned": tuned, "faults_per_tick": (after - before) / 200}))
"""


def _child(tune: bool, env: dict[str, str] | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, "1" if tune else "0"],
                         capture_output=True, text=True, timeout=120, check=True,
                         env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_stops_the_per_tick_page_faults() -> None:
    tuned = _child(True, _clean_env())
    assert tuned["tuned"] is True
    # Untuned, glibc trims the heap's top and the next tick faults it back in: 9 to 70
    # faults a tick at this size, depending on the process's allocation history (hash
    # seeds, import order), which is why it is not compared here. Tuned, the heap stays.
    assert tuned["faults_per_tick"] < 2.0, tuned


def test_user_malloc_settings_are_left_alone() -> None:
    env = {**_clean_env(), "MALLOC_ARENA_MAX": "2"}
    assert _child(True, env)["tuned"] is False


def test_tune_allocator_is_idempotent() -> None:
    assert tune_allocator() == tune_allocator()
