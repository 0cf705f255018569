"""Records: written as the run goes, readable after a kill, loadable arrays."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fdi.record import FRAMES, load
from fdi.scenario import RunConfig
from fdi.sim import Simulator


def test_load_returns_arrays_and_faults(tmp_path: Path) -> None:
    cfg = RunConfig(duration=1.0, faults=())
    Simulator(cfg).run(tmp_path / "r")
    rec = load(tmp_path / "r")
    assert rec.t.shape == (100,)
    assert rec.p.shape == rec.v.shape == rec.u.shape == (100, 10, 2)
    np.testing.assert_allclose(rec.t, np.arange(100) * 0.01)
    assert rec.complete and rec.faults == []


def test_partial_last_frame_is_dropped(tmp_path: Path) -> None:
    Simulator(RunConfig(duration=0.5)).run(tmp_path / "r")
    frames = tmp_path / "r" / FRAMES
    data = frames.read_bytes()
    frames.write_bytes(data[: len(data) - 100])  # cut inside the last frame
    rec = load(tmp_path / "r")
    assert rec.t.shape == (49,)


def test_not_a_run_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        load(tmp_path)


def test_killed_run_leaves_a_readable_record(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fdi.cli", "sim", "--duration", "600", "--no-plots",
         "--fault", "2:stop@1", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        frames = out / FRAMES
        # wait for the event "a few hundred frames are on disk", bounded
        while time.monotonic() < deadline and proc.poll() is None:
            if frames.exists() and frames.stat().st_size > 200 * (2 + 8 * 10) * 8:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    rec = load(out)
    assert not rec.complete
    assert rec.t.size >= 200
    np.testing.assert_allclose(np.diff(rec.t), 0.01, atol=1e-12)
    assert rec.faults[0]["kind"] == "stop"
    assert np.all(np.isfinite(rec.p))
