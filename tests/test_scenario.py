"""Scenario files say what flags say; flags override; typos are errors."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from fdi.core.faults import parse_fault
from fdi.scenario import RunConfig, ScenarioError, apply_overrides, config_from_dict, load_scenario


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def test_scenario_sets_everything_flags_set(tmp_path: Path) -> None:
    cfg = load_scenario(write(tmp_path, """
n = 12
seed = 4
duration = 7.5
dt = 0.005
leader = "circle:80"
faults = ["3:stop@0.75", {robot = 7, kind = "bias", args = [3, 0], onset_s = 2}]
[noise]
pos_sigma = 0.05
[flock]
c1_alpha = 10
"""))
    assert (cfg.n, cfg.seed, cfg.duration, cfg.dt, cfg.leader) == (12, 4, 7.5, 0.005, "circle:80")
    assert cfg.faults == (parse_fault("3:stop@0.75"), parse_fault("7:bias=3,0@2"))
    assert cfg.noise.pos_sigma == 0.05 and cfg.noise.vel_sigma == 0.02
    assert cfg.flock.c1_alpha == 10


def test_flags_override_the_file(tmp_path: Path) -> None:
    cfg = load_scenario(write(tmp_path, "n = 12\nseed = 4\n"))
    cfg = apply_overrides(cfg, n=None, seed=9)
    assert (cfg.n, cfg.seed) == (12, 9)


@pytest.mark.parametrize("text,needle", [
    ("durration = 3", "did you mean 'duration'"),
    ("[noise]\npos_sigm = 0.1", "did you mean 'pos_sigma'"),
    ("n = 'ten'", "n must be an integer"),
    ("duration = -1", "duration must be > 0"),
    ("leader = 'spiral'", "leader path is one of"),
    ("faults = ['3:stop']", "@ONSET_S"),
    ("n = 5\nfaults = ['7:stop@1']", "robots 0..4"),
    ("n = [", "not valid TOML"),
    ("[detection]\nsensor_windw = 100", "did you mean 'sensor_window'"),
    ("[detection]\nplr = 3", "unknown key 'plr' in"),
    ("[detection]\nthreshold_packet = 0", "leave it out to take it from the calibration"),
    ("[detection]\ndetect = 'both'", "detect must be one of"),
    ("[plr]\nrandom_state = 1", "unknown key 'random_state'"),
])
def test_scenario_errors_are_clear(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ScenarioError, match=None) as exc:
        load_scenario(write(tmp_path, text))
    assert needle in str(exc.value)


def test_missing_file() -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario("/nonexistent/s.toml")


def test_config_round_trips_through_its_dict() -> None:
    cfg = RunConfig(n=7, seed=3, leader="zigzag:5,4", faults=(parse_fault("2:scale=0.5@3"),))
    assert config_from_dict(cfg.to_dict()) == cfg


def test_detection_keys_the_readme_lists_reach_the_agent(tmp_path: Path) -> None:
    """Every ``[detection]`` key the README's scenario example names is accepted and
    lands in the agents' FDIParams."""
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    start = readme.index("\n[detection]        #")
    block = readme[start:readme.index("\n[plr]", start)]
    comments = " ".join(line.split("#", 1)[-1] for line in block.splitlines())
    names = set(re.findall(r"\b[a-z]+(?:_[a-z0-9]+)+\b", comments))  # snake_case keys
    assert {"manoeuvre_mps2", "lag_nis", "sensor_margin_m", "manoeuvre_hold_ticks"} <= names
    cfg = load_scenario(write(tmp_path, """
[detection]
sensor_margin_m = 1.5
manoeuvre_mps2 = 20.0
manoeuvre_hold_ticks = 10
lag_nis = 8.0
"""))
    fdi = cfg.agent_params().fdi
    assert (fdi.sensor_margin_m, fdi.manoeuvre_mps2, fdi.manoeuvre_hold_ticks, fdi.lag_nis) == (
        1.5, 20.0, 10, 8.0)
    for name in names:
        assert hasattr(cfg.detection, name), name


def test_detection_and_plr_load_straight_into_fdiparams(tmp_path: Path) -> None:
    cfg = load_scenario(write(tmp_path, """
[detection]
packet_window = 40
min_fill = 0.25
threshold_sensor = 7.5
[plr]
window_ticks = 25
"""))
    det = cfg.detection
    assert (det.packet_window, det.sensor_window, det.min_fill) == (40, 200, 0.25)
    assert det.window("packet").window == 40 and det.window("sensor").min_fill == 0.25
    assert det.plr.window_ticks == 25
    fdi = cfg.agent_params().fdi
    # an explicit threshold wins, the others come from the shipped calibration
    shipped = RunConfig().thresholds_used()
    assert fdi.threshold_sensor == 7.5 and fdi.threshold_packet == shipped["packet"]
    assert fdi.threshold_sensor_energy == shipped["sensor_energy"]
    assert cfg.thresholds_used()["sensor"] == 7.5
    assert config_from_dict(cfg.to_dict()) == cfg
