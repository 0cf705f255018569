"""The command line: runs, writes records and figures, and fails clearly."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from fdi.cli import app
from fdi.record import load

runner = CliRunner()


def test_sim_writes_record_summary_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = runner.invoke(app, ["sim", "--duration", "2", "--seed", "3", "--fault",
                              "2:stop@1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "final velocity spread" in res.output
    rec = load(out)
    assert rec.t.size == 200 and rec.config["seed"] == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["faults"][0]["spec"] == "2:stop@1"
    for png in ("velocities.png", "trajectories.png"):
        assert (out / png).stat().st_size > 10_000


def test_plot_command_redraws(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert runner.invoke(app, ["sim", "--duration", "1", "--no-plots", "--out",
                               str(out)]).exit_code == 0
    assert not (out / "velocities.png").exists()
    res = runner.invoke(app, ["plot", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "velocities.png").exists()


def test_bad_fault_is_a_clear_error(tmp_path: Path) -> None:
    res = runner.invoke(app, ["sim", "--fault", "3:explode@1", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert "unknown kind 'explode'" in res.output
    assert not (tmp_path / "x").exists()


def test_scenario_file_with_flag_override(tmp_path: Path) -> None:
    scen = tmp_path / "s.toml"
    scen.write_text('n = 4\nduration = 0.5\nleader = "circle:50"\n')
    out = tmp_path / "run"
    res = runner.invoke(app, ["sim", "--scenario", str(scen), "--n", "5", "--no-plots",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    rec = load(out)
    assert rec.n == 5 and rec.config["leader"] == "circle:50"
