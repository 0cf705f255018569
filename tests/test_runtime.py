"""fdi/runtime.py: the allocator setting every fdi process applies at start."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from fdi import runtime
from fdi.runtime import tune_allocator

# A fresh process (malloc's state is per process): n = 1,000 robots at the paper's start
# density, 20 warm-up ticks, then the minor page faults of 200 ticks.
CHILD = r"""
import json, math, resource, sys
from fdi import runtime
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


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_stops_the_per_tick_page_faults() -> None:
    tuned = _child(True, _clean_env())
    assert tuned["tuned"] is True
    # Untuned, glibc trims the heap's top and the next tick faults it back in, by a count
    # that depends on the process's allocation history (docs/design.md §9.6), so it is
    # not compared here. Tuned, the heap stays.
    assert tuned["faults_per_tick"] < 2.0, tuned


@pytest.mark.slow
def test_user_malloc_settings_are_left_alone() -> None:
    env = {**_clean_env(), "MALLOC_ARENA_MAX": "2"}
    assert _child(True, env)["tuned"] is False


def test_tune_allocator_sets_the_thresholds_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every fdi command and node calls it; only the first call reaches mallopt."""
    calls: list[tuple[int, int]] = []

    class FakeMallopt:
        argtypes: tuple = ()
        restype: object = None

        def __call__(self, param: int, value: int) -> int:
            calls.append((param, value))
            return 1

    class FakeLibc:
        mallopt = FakeMallopt()

    monkeypatch.setattr(runtime, "_tuned", None)
    monkeypatch.setattr(runtime.ctypes, "CDLL", lambda _name: FakeLibc())
    for k in [k for k in os.environ if k.startswith("MALLOC_")]:
        monkeypatch.delenv(k)
    assert tune_allocator() is True and tune_allocator() is True
    assert calls == [(runtime.M_TRIM_THRESHOLD, runtime.TRIM_THRESHOLD_BYTES),
                     (runtime.M_MMAP_THRESHOLD, runtime.MMAP_THRESHOLD_BYTES)]
    assert runtime.allocator_tuned()
