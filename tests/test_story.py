"""The built-in paper scenario and the closing lines `fdi sim` / `fdi run` print."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fdi.cli import app, scenario_path
from fdi.scenario import ScenarioError, load_scenario
from fdi.story import closing_lines

runner = CliRunner()


def test_paper_scenario_is_built_in() -> None:
    cfg = load_scenario(scenario_path("paper"))
    assert cfg.n == 10 and [f.spec for f in cfg.faults] == ["0:stop@12", "8:stop@22"]
    assert cfg.loss == ("bernoulli:0.7@16",)
    try:
        scenario_path("no-such-scenario")
    except ScenarioError as exc:
        assert "paper" in str(exc)
    else:
        raise AssertionError("an unknown scenario name must fail")


@pytest.mark.slow  # the paper scenario's whole 30-s run
def test_sim_paper_scenario_says_what_was_detected_by_whom_and_when_modes_switched(
        tmp_path: Path) -> None:
    out = tmp_path / "paper"
    res = runner.invoke(app, ["sim", "--scenario", "paper", "--duration", "24",
                              "--no-plots", "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = closing_lines(out)
    assert [ln for ln in lines if ln in res.output] == lines  # printed as they are
    first, second, loss = lines[0], lines[1], lines[2]
    assert first.startswith("robot 0 stop at 12 s: detected") and "in packet mode" in first
    assert second.startswith("robot 8 stop at 22 s: detected") and "in sensor mode" in second
    assert "by robot" in first and "robots flagged it" in first
    assert loss.startswith("loss bernoulli:0.7@16: half of the healthy robots' links in "
                           "sensor mode")
    assert lines[-1].startswith("false alarms")


def test_closing_lines_without_faults_or_loss(tmp_path: Path) -> None:
    out = tmp_path / "plain"
    res = runner.invoke(app, ["sim", "--n", "4", "--duration", "2", "--no-plots", "--out",
                              str(out)])
    assert res.exit_code == 0, res.output
    assert closing_lines(out) == ["false alarms (healthy robots flagged by healthy ones): 0"]
