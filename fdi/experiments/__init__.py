"""``fdi experiment NAME``: the paper's Figs. 3-6 and the sweeps it lacks, one command each.

Each experiment plans seeded tasks, runs them on an :mod:`fdi.executor` (local processes
or a Dask cluster), and writes into ``--out``: ``results.csv`` (one row per run and
method, :mod:`fdi.experiments.results`), its PNG figures, and ``experiment.json`` (the
settings, the calibrated thresholds where there are any, and the wall time).
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdi.executor import Executor, Progress
from fdi.experiments.results import write_csv

ProgressFactory = Callable[[str, int], Progress]


@dataclass
class Context:
    """What an experiment is run with, and where its output goes."""

    name: str
    out: Path
    executor: Executor
    runs: int
    seed: int = 0
    values: list[float] | None = None
    backend: str = "sim"
    fault: str | None = None
    loss: tuple[str, ...] | None = None
    alpha: float = 0.05
    progress: ProgressFactory | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)

    def map(self, label: str, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> list[Any]:
        bar = self.progress(label, len(tasks)) if self.progress else None
        return self.executor.map(fn, tasks, bar)

    def pick(self, default: Sequence[float]) -> list[float]:
        """The swept values: ``--values`` if given (each must be one the experiment
        knows how to run), else the default."""
        if self.values is None:
            return list(default)
        return list(self.values)

    def write_rows(self, rows: Sequence[dict[str, Any]], extra: Sequence[str] = (),
                   name: str = "results.csv") -> Path:
        path = write_csv(self.out / name, rows, extra)
        self.files.append(path)
        return path

    def figure(self, path: Path) -> None:
        self.files.append(path)


@dataclass(frozen=True)
class Experiment:
    """A named experiment: ``run(ctx)`` does the work; ``runs`` is the paper's count."""

    name: str
    help: str
    run: Callable[[Context], None]
    runs: int
    backends: tuple[str, ...] = ("sim",)


def registry() -> dict[str, Experiment]:
    from fdi.experiments import compare, flock, sweeps

    exps = [*flock.EXPERIMENTS, *compare.EXPERIMENTS, *sweeps.EXPERIMENTS]
    return {e.name: e for e in exps}


def _cpu_s() -> float:
    """CPU seconds of this process and of its finished children (the local workers; a
    Dask cluster's work is not counted)."""
    import resource

    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


class ExperimentError(ValueError):
    """A bad experiment name or option; the message says which and what is valid."""


def run_experiment(name: str, out: Path, executor: Executor, runs: int | None = None,
                   seed: int = 0, values: list[float] | None = None, backend: str = "sim",
                   fault: str | None = None, loss: tuple[str, ...] | None = None,
                   alpha: float = 0.05, progress: ProgressFactory | None = None,
                   command: str | None = None) -> Context:
    """Run experiment ``name`` into ``out``; returns its context (files, metadata)."""
    exps = registry()
    if name not in exps:
        raise ExperimentError(f"unknown experiment {name!r}; one of {', '.join(exps)}")
    exp = exps[name]
    if backend not in exp.backends:
        raise ExperimentError(f"experiment {name} runs on the backends "
                              f"{', '.join(exp.backends)}, not {backend!r}")
    if runs is not None and runs < 1:
        raise ExperimentError("--runs must be >= 1")
    if not 0 <= alpha < 1:
        raise ExperimentError("the false-alarm rate must be in [0, 1)")
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(name=name, out=out, executor=executor, runs=runs or exp.runs, seed=seed,
                  values=values, backend=backend, fault=fault, loss=loss, alpha=alpha,
                  progress=progress)
    t0, c0 = time.perf_counter(), _cpu_s()
    exp.run(ctx)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    meta = {"experiment": name, "command": command, "runs": ctx.runs, "seed": seed,
            "values": values, "backend": backend, "executor": executor.description,
            "wall_s": wall, "cpu_s": cpu, "python": platform.python_version(),
            "platform": platform.platform(), **ctx.meta,
            "files": [str(p.relative_to(out)) for p in ctx.files]}
    (out / "experiment.json").write_text(json.dumps(meta, indent=1, default=str) + "\n")
    ctx.meta = meta
    print(f"[fdi experiment] {name}: {wall:.0f} s on {executor.description} (CPU "
          f"{cpu:.0f} s here)", file=sys.stderr)
    return ctx
