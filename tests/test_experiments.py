"""`fdi experiment`: every experiment runs from one command with a few runs and writes a
results.csv with the common columns and one row per run and method; the CSV is the same
on local processes and on a Dask LocalCluster."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fdi.cli import app
from fdi.executor import LocalExecutor
from fdi.experiments import run_experiment
from fdi.experiments.results import COLUMNS, TIMING_COLUMNS, read_csv, wilson

runner = CliRunner()


def run_cli(*args: str) -> str:
    res = runner.invoke(app, ["experiment", *args])
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res.output


def rows_of(out: Path) -> list[dict[str, str]]:
    rows = read_csv(out / "results.csv")
    assert rows and list(rows[0])[:len(COLUMNS)] == list(COLUMNS)
    return rows


def test_wilson_interval() -> None:
    p, lo, hi = wilson(0, 10)
    assert p == 0 and lo == 0 and 0.2 < hi < 0.35
    p, lo, hi = wilson(10, 10)
    assert p == 1 and hi == 1 and 0.65 < lo < 0.8
    p, lo, hi = wilson(5, 10)
    assert lo < 0.5 < hi and abs((0.5 - lo) - (hi - 0.5)) < 1e-12


@pytest.mark.slow  # a whole experiment's runs
def test_fig5_rows_columns_figures_and_cpu(tmp_path: Path) -> None:
    out = tmp_path / "fig5"
    text = run_cli("fig5", "--runs", "2", "--values", "2,3", "--jobs", "2", "--out", str(out))
    rows = rows_of(out)
    assert len(rows) == 2 * 2 * 3  # runs x values x methods
    assert {r["method"] for r in rows} == {"proposed", "uio", "hinf"}
    assert {r["n"] for r in rows} == {"2", "3"} and {r["q"] for r in rows} == {"1"}
    for r in rows:
        assert r["detected"] in ("0", "1") and float(r["threshold"]) > 0
    meta = json.loads((out / "experiment.json").read_text())
    cal = meta["calibration"]["per_n"]["2"]
    assert set(cal) == {"proposed", "uio", "hinf"}
    assert all(c["false_alarm_rate"] <= meta["calibration"]["false_alarm_rate_target"]
               for c in cal.values())
    cpu = (out / "cpu.csv").read_text().splitlines()
    assert cpu[0] == "experiment,seed,n,value,proposed,uio,hinf" and len(cpu) == 1 + 4
    for name in ("fig5.png", "fig5_cpu.png"):
        assert (out / name).stat().st_size > 10_000 and name in text


@pytest.mark.slow  # a whole experiment's runs
def test_fig6_rows_and_roc(tmp_path: Path) -> None:
    out = tmp_path / "fig6"
    ctx = run_experiment("fig6", out, LocalExecutor(1), runs=1, values=[1.0, 2.0])
    rows = rows_of(out)
    assert len(rows) == 1 * 2 * 3
    assert sorted({r["q"] for r in rows}) == ["1", "2"]
    roc = (out / "roc.csv").read_text().splitlines()
    assert roc[0] == "method,threshold,false_alarm_rate,detection_rate" and len(roc) > 6
    assert (out / "fig6_roc.png").exists() and (out / "fig6.png").exists()
    assert ctx.meta["headline"]["proposed"]["1.0"]["runs"] == 1


@pytest.mark.slow  # a whole experiment's runs
def test_plr_sweep_rows_and_verdict(tmp_path: Path) -> None:
    out = tmp_path / "plr"
    text = run_cli("plr-sweep", "--runs", "1", "--values", "0.5", "--out", str(out))
    rows = rows_of(out)
    assert len(rows) == 1 * 1 * 2 * 3  # runs x rates x models x methods
    assert {(r["model"], r["method"]) for r in rows} == {
        (m, d) for m in ("bernoulli", "ge") for d in ("packet", "sensor", "adaptive")}
    assert "at least as good as the better fixed mode at every loss rate:" in text
    meta = json.loads((out / "experiment.json").read_text())
    assert isinstance(meta["verdict"]["all"], bool)


@pytest.mark.slow  # a whole experiment's runs
def test_noise_sweep_rows(tmp_path: Path) -> None:
    out = tmp_path / "noise"
    run_cli("noise-sweep", "--runs", "1", "--values", "0.2", "--out", str(out))
    rows = rows_of(out)
    assert len(rows) == 1 * 1 * 2  # runs x scales x faults
    assert {r["method"] for r in rows} == {"sensor-mean", "sensor-energy"}
    assert (out / "noise_sweep.png").exists()


@pytest.mark.slow  # a whole experiment's runs
@pytest.mark.parametrize("name", ["fig3", "fig4"])
def test_fig3_fig4_rows_and_safety(tmp_path: Path, name: str) -> None:
    out = tmp_path / name
    text = run_cli(name, "--runs", "1", "--seed", "3", "--out", str(out))
    rows = rows_of(out)
    assert len(rows) == 1
    r = rows[0]
    assert r["method"] == ("proposed" if name == "fig4" else "no-fdi") and r["q"] == "2"
    assert float(r["min_healthy_distance_m"]) > 0
    assert (out / f"{name}.png").exists() and (out / f"{name}_safety.png").exists()
    assert (out / "runs" / "seed3" / "summary.json").exists()
    assert "spread back under 1 m/s" in text


@pytest.mark.slow
def test_fig4_on_the_emulator(tmp_path: Path) -> None:
    out = tmp_path / "fig4e"
    run_cli("fig4", "--runs", "1", "--backend", "emulator", "--out", str(out))
    rows = rows_of(out)
    assert len(rows) == 1 and rows[0]["backend"] == "emulator"
    assert int(rows[0]["detected"]) == 2


def test_bad_options_are_clear_errors(tmp_path: Path) -> None:
    res = runner.invoke(app, ["experiment", "fig7", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "unknown experiment 'fig7'" in res.output
    res = runner.invoke(app, ["experiment", "fig6", "--backend", "emulator", "--out",
                              str(tmp_path)])
    assert res.exit_code == 2 and "backends sim" in res.output
    res = runner.invoke(app, ["experiment", "fig6", "--jobs", "2", "--scheduler",
                              "tcp://127.0.0.1:1", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "not both" in res.output


@pytest.mark.slow  # a whole experiment's runs
def test_same_csv_on_a_dask_local_cluster_as_on_local_processes(tmp_path: Path) -> None:
    from distributed import LocalCluster

    args = ["fig5", "--runs", "2", "--values", "2", "--seed", "7"]
    run_cli(*args, "--jobs", "2", "--out", str(tmp_path / "local"))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        text = run_cli(*args, "--scheduler", cluster.scheduler_address,
                       "--out", str(tmp_path / "dask"))
    meta = json.loads((tmp_path / "dask" / "experiment.json").read_text())
    assert meta["executor"].startswith("Dask scheduler")
    local = read_csv(tmp_path / "local" / "results.csv", drop=TIMING_COLUMNS)
    dask = read_csv(tmp_path / "dask" / "results.csv", drop=TIMING_COLUMNS)
    assert len(local) == 2 * 3 and local == dask
    assert "results.csv" in text
