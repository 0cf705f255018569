"""Run records: parameters, frames written as the run goes, and a summary.

A run directory holds ``params.json`` (the configuration used, written first),
``frames.f64`` (one fixed-size row of float64 per tick: k, t, p, v, u applied, u
commanded; flushed every few frames, so a killed run leaves a readable prefix) and, once
the run ends, ``summary.json``. ``load(DIR)`` reads any of these states.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "fdi-record/1"
FRAMES = "frames.f64"
LINKS = "links.f64"
EVENTS = "events.jsonl"
LINK_COLUMNS = ("k", "owner", "nbr", "mode", "plr", "j_packet", "j_sensor", "flagged",
                "true_loss")
PARAMS = "params.json"
SUMMARY = "summary.json"


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(obj: Any) -> Any:
    """JSON has no inf/nan: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (a reader never sees half a file)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


class RecordWriter:
    """Writes a run directory. Use as a context manager or call ``close``."""

    def __init__(self, out_dir: str | Path, n: int, params: dict[str, Any],
                 flush_every: int = 50) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.n = n
        self.row = 2 + 8 * n
        for stale in (SUMMARY, FRAMES, LINKS, EVENTS):
            (self.dir / stale).unlink(missing_ok=True)
        write_json(self.dir / PARAMS, {"format": FORMAT, "n": n, "config": params})
        self._f = open(self.dir / FRAMES, "wb")  # noqa: SIM115 - closed in close()
        self._lf = open(self.dir / LINKS, "wb")  # noqa: SIM115 - closed in close()
        self._ef = open(self.dir / EVENTS, "w")  # noqa: SIM115 - closed in close()
        self._buf: list[np.ndarray] = []
        self._lbuf: list[np.ndarray] = []
        self._flush_every = flush_every

    def frame(self, k: int, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray,
              u_cmd: np.ndarray) -> None:
        row = np.empty(self.row)
        row[0], row[1] = k, t
        n2 = 2 * self.n
        row[2:2 + n2] = p.ravel()
        row[2 + n2:2 + 2 * n2] = v.ravel()
        row[2 + 2 * n2:2 + 3 * n2] = u.ravel()
        row[2 + 3 * n2:] = u_cmd.ravel()
        self._buf.append(row)
        if len(self._buf) >= self._flush_every:
            self.flush()

    def links(self, rows: np.ndarray) -> None:
        """Per-link diagnostics of one tick: rows of ``LINK_COLUMNS``."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(LINK_COLUMNS))
        if rows.size:
            self._lbuf.append(rows)

    def event(self, data: dict[str, Any]) -> None:
        """One event (an alarm): a JSON line, flushed with the frames."""
        self._ef.write(json.dumps(_clean(data), default=_json_default) + "\n")

    def flush(self) -> None:
        if self._buf and not self._f.closed:
            self._f.write(np.concatenate(self._buf).tobytes())
            self._f.flush()
            self._buf.clear()
        if self._lbuf and not self._lf.closed:
            self._lf.write(np.concatenate(self._lbuf).tobytes())
            self._lf.flush()
            self._lbuf.clear()
        if not self._ef.closed:
            self._ef.flush()

    def summary(self, data: dict[str, Any]) -> None:
        self.flush()
        write_json(self.dir / SUMMARY, data)

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
            self._lf.close()
            self._ef.close()

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Record:
    """A loaded run: arrays ``t (K,)``, ``p, v, u, u_cmd (K, n, 2)``; ``u`` is the input
    the actuators applied, ``u_cmd`` what the robot's software commanded."""

    dir: Path
    config: dict[str, Any]
    t: np.ndarray
    k: np.ndarray
    p: np.ndarray
    v: np.ndarray
    u: np.ndarray
    u_cmd: np.ndarray
    summary: dict[str, Any] | None
    links: np.ndarray
    events: list[dict[str, Any]]

    @property
    def n(self) -> int:
        return int(self.p.shape[1])

    @property
    def faults(self) -> list[dict[str, Any]]:
        from fdi.core.faults import parse_fault

        return [parse_fault(s).to_dict() for s in self.config.get("faults", [])]

    @property
    def complete(self) -> bool:
        """True when the run finished and wrote its summary."""
        return self.summary is not None


def load(run_dir: str | Path) -> Record:
    """Read a run directory, finished or cut short (a partial last frame is dropped)."""
    run_dir = Path(run_dir)
    params_path = run_dir / PARAMS
    if not params_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory: no {PARAMS}")
    meta = json.loads(params_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{params_path}: unknown record format {meta.get('format')!r}")
    n = int(meta["n"])
    row = 2 + 8 * n
    raw = np.fromfile(run_dir / FRAMES, dtype=np.float64) if (run_dir / FRAMES).exists() \
        else np.zeros(0)
    K = raw.size // row
    data = raw[: K * row].reshape(K, row)
    n2 = 2 * n
    summary_path = run_dir / SUMMARY
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    lraw = np.fromfile(run_dir / LINKS, dtype=np.float64) if (run_dir / LINKS).exists() \
        else np.zeros(0)
    nl = len(LINK_COLUMNS)
    links = lraw[: (lraw.size // nl) * nl].reshape(-1, nl)
    events = []
    if (run_dir / EVENTS).exists():
        for line in (run_dir / EVENTS).read_text().splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: the prefix stands
    return Record(
        dir=run_dir,
        config=meta["config"],
        k=data[:, 0].astype(np.int64),
        t=data[:, 1].copy(),
        p=data[:, 2:2 + n2].reshape(K, n, 2),
        v=data[:, 2 + n2:2 + 2 * n2].reshape(K, n, 2),
        u=data[:, 2 + 2 * n2:2 + 3 * n2].reshape(K, n, 2),
        u_cmd=data[:, 2 + 3 * n2:].reshape(K, n, 2),
        summary=summary,
        links=links,
        events=events,
    )
