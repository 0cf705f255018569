"""Same seed, same record bit for bit; a different seed, a different start."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fdi.core.faults import parse_fault
from fdi.record import load
from fdi.scenario import RunConfig
from fdi.sim import Simulator

FAULTS = (parse_fault("3:random=2@1"), parse_fault("5:bias=1,2@2"))


def record(tmp_path: Path, name: str, seed: int) -> Path:
    out = tmp_path / name
    # Gilbert-Elliott loss from 1 s: the drop decisions enter the record through the
    # per-link diagnostics (PLR estimates, modes) and through the alarms.
    Simulator(RunConfig(seed=seed, duration=3.0, faults=FAULTS,
                        loss=("ge:0.1,0.3@1",))).run(out)
    return out


def test_same_seed_same_record_bit_for_bit(tmp_path: Path) -> None:
    a, b = record(tmp_path, "a", 5), record(tmp_path, "b", 5)
    for name in ("frames.f64", "links.f64", "events.jsonl"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    links = load(a).links
    assert links.shape[0] > 1000 and np.isfinite(links[:, 4]).any()
    sa, sb = load(a).summary, load(b).summary
    assert sa is not None and sb is not None
    for key in ("wall_s", "steps_per_s"):
        sa.pop(key)
        sb.pop(key)
    assert sa == sb


def test_different_seed_different_start(tmp_path: Path) -> None:
    a, c = load(record(tmp_path, "a", 5)), load(record(tmp_path, "c", 6))
    assert not np.allclose(a.p[0], c.p[0])
    assert np.all((a.p[0] >= 0) & (a.p[0] <= 50)) and np.all(a.v[0] == 0)
