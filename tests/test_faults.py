"""Each fault kind changes the faulty robot's motion as specified, from its onset."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fdi.core.faults import Fault, FaultSpecError, onset_tick, parse_fault
from fdi.scenario import RunConfig, ScenarioError
from fdi.sim import Simulator

ONSET = 10.0
ROBOT = 3


def run(spec: str | None, duration: float = 12.0) -> dict[str, np.ndarray]:
    faults = (parse_fault(spec),) if spec else ()
    # Faults act on the actuators in the world; no robot's software takes part, so FDI is off.
    cfg = RunConfig(seed=1, duration=duration, faults=faults)
    sim = Simulator(replace(cfg, detection=replace(cfg.detection, enabled=False)))
    rows: dict[str, list[np.ndarray]] = {"p": [], "v": [], "u": [], "u_cmd": []}
    for _ in range(sim.config.ticks):
        p, v, u, u_cmd = sim.step()
        for key, val in zip(rows, (p, v, u, u_cmd), strict=True):
            rows[key].append(val)
    return {k: np.array(v) for k, v in rows.items()}


K0 = onset_tick(ONSET, 0.01)


@pytest.fixture(scope="module")
def healthy() -> dict[str, np.ndarray]:
    return run(None)


@pytest.mark.parametrize("spec", [
    f"{ROBOT}:stop@{ONSET}", f"{ROBOT}:stuck@{ONSET}", f"{ROBOT}:bias=3,0@{ONSET}",
    f"{ROBOT}:scale=0.3@{ONSET}", f"{ROBOT}:random=5@{ONSET}",
])
def test_nothing_changes_before_onset(spec: str, healthy: dict[str, np.ndarray]) -> None:
    faulty = run(spec)
    for key in ("p", "v", "u"):
        np.testing.assert_array_equal(faulty[key][:K0], healthy[key][:K0])
    assert not np.array_equal(faulty["p"][K0 + 2:], healthy["p"][K0 + 2:])


def test_stop_halts_and_stays() -> None:
    r = run(f"{ROBOT}:stop@{ONSET}")
    assert np.linalg.norm(r["v"][K0 - 1, ROBOT]) > 10  # it was moving
    v_after = np.linalg.norm(r["v"][K0 + 1:, ROBOT], axis=1)
    assert v_after.max() < 1e-12
    p_after = r["p"][K0 + 1:, ROBOT]
    assert np.abs(p_after - p_after[0]).max() < 1e-12


def test_stuck_freezes_input_at_zero() -> None:
    r = run(f"{ROBOT}:stuck@{ONSET}")
    np.testing.assert_array_equal(r["u"][K0:, ROBOT], 0.0)
    assert np.abs(r["u_cmd"][K0:, ROBOT]).max() > 0  # the software still commands
    v = r["v"][K0 + 1:, ROBOT]
    np.testing.assert_array_equal(v, np.broadcast_to(v[0], v.shape))


def test_bias_adds_a_constant_acceleration() -> None:
    r = run(f"{ROBOT}:bias=3,-1@{ONSET}")
    diff = r["u"][:, ROBOT] - r["u_cmd"][:, ROBOT]
    np.testing.assert_array_equal(diff[:K0], 0.0)
    np.testing.assert_allclose(diff[K0:], np.broadcast_to([3.0, -1.0], diff[K0:].shape),
                               atol=1e-12)


def test_scale_multiplies_the_input() -> None:
    r = run(f"{ROBOT}:scale=0.3@{ONSET}")
    np.testing.assert_array_equal(r["u"][K0:, ROBOT], 0.3 * r["u_cmd"][K0:, ROBOT])
    np.testing.assert_array_equal(r["u"][:K0, ROBOT], r["u_cmd"][:K0, ROBOT])


def test_random_adds_white_noise_of_the_given_sigma() -> None:
    r = run(f"{ROBOT}:random=5@{ONSET}", duration=30.0)
    noise = r["u"][K0:, ROBOT] - r["u_cmd"][K0:, ROBOT]
    assert abs(noise.std() - 5.0) < 0.3
    assert abs(noise.mean()) < 0.4
    lag1 = np.corrcoef(noise[:-1, 0], noise[1:, 0])[0, 1]
    assert abs(lag1) < 0.1


def test_other_robots_unaffected_by_fault_directly() -> None:
    r = run(f"{ROBOT}:bias=3,0@{ONSET}")
    others = [i for i in range(10) if i != ROBOT]
    np.testing.assert_array_equal(r["u"][:, others], r["u_cmd"][:, others])


@pytest.mark.parametrize("spec,needle", [
    ("3stop@1", "ROBOT:"),
    ("3:stop", "@ONSET_S"),
    ("x:stop@1", "not an integer"),
    ("3:halt@1", "unknown kind 'halt'"),
    ("3:bias=3@1", "takes 2 argument"),
    ("3:bias=a,b@1", "not numbers"),
    ("3:stop@soon", "not a number of seconds"),
    ("3:stop@-1", "onset must be"),
    ("3:random=-1@1", "sigma must be"),
])
def test_bad_specs_say_what_is_wrong_and_the_grammar(spec: str, needle: str) -> None:
    with pytest.raises(FaultSpecError) as exc:
        parse_fault(spec)
    assert needle in str(exc.value)
    assert "ROBOT:KIND[=ARGS]@ONSET_S" in str(exc.value)


def test_spec_round_trip() -> None:
    for spec in ("3:stop@0.75", "7:bias=3,0@2", "2:scale=0.3@5", "4:random=5@1", "1:stuck@0"):
        assert parse_fault(spec).spec == spec
        assert parse_fault(parse_fault(spec).spec) == parse_fault(spec)


def test_fault_on_unknown_robot_is_rejected() -> None:
    with pytest.raises(ScenarioError, match=r"robots 0\.\.9"):
        RunConfig(faults=(Fault(12, "stop", 1.0),))
