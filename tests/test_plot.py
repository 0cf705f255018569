"""Figures: every PNG of a run is written and valid, with FDI and without."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fdi.agent.params import FDIParams
from fdi.core.faults import parse_fault
from fdi.plot import MAX_POINTS, _reduce, plot_compare, plot_run
from fdi.record import load
from fdi.scenario import RunConfig
from fdi.sim import Simulator

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPECTED = ("velocities.png", "trajectories.png", "detection.png", "modes.png", "plr.png",
            "residuals.png")


def _assert_png(path: Path) -> None:
    assert path.exists(), path
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 5_000, (path, len(data))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("plot")
    faults = (parse_fault("3:stop@2"),)
    with_fdi, without = base / "fdi", base / "nofdi"
    Simulator(RunConfig(duration=4.0, faults=faults, loss=("bernoulli:0.5",))).run(with_fdi)
    Simulator(RunConfig(duration=4.0, faults=faults, loss=("bernoulli:0.5",),
                        detection=FDIParams(enabled=False))).run(without)
    return with_fdi, without


def test_plot_run_with_fdi(runs: tuple[Path, Path]) -> None:
    run = runs[0]
    rec = load(run)
    assert rec.links.shape[0] > 0  # the FDI figures draw real data here
    paths = plot_run(run)
    assert [p.name for p in paths] == list(EXPECTED)
    for p in paths:
        assert p.parent == run
        _assert_png(p)


def test_plot_run_without_fdi(runs: tuple[Path, Path]) -> None:
    run = runs[1]
    rec = load(run)
    assert rec.links.shape[0] == 0 and rec.events == []
    paths = plot_run(run)
    assert [p.name for p in paths] == list(EXPECTED)
    for p in paths:
        _assert_png(p)


def test_plot_run_without_summary(runs: tuple[Path, Path], tmp_path: Path) -> None:
    """A killed run (no summary.json) still plots."""
    import shutil

    run = tmp_path / "killed"
    shutil.copytree(runs[0], run)
    (run / "summary.json").unlink()
    for p in plot_run(run):
        _assert_png(p)


def test_plot_compare(runs: tuple[Path, Path], tmp_path: Path) -> None:
    out = plot_compare(runs[0], runs[1], tmp_path / "compare.png")
    assert out == tmp_path / "compare.png"
    _assert_png(out)
    # Records work as well as directories
    _assert_png(plot_compare(load(runs[0]), load(runs[1]), tmp_path / "c2.png"))


def test_reduce_caps_points() -> None:
    x = np.arange(10_001, dtype=float)
    y = _reduce(x)
    assert y.shape[0] <= MAX_POINTS
    assert y[0] == pytest.approx(x[: -(-x.size // MAX_POINTS)].mean())
    m = _reduce(np.column_stack([x, -x]), "max")
    assert m.shape == (y.shape[0], 2) and m[-1, 0] == x[-1]
    short = np.arange(5.0)
    assert _reduce(short) is short
