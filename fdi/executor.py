"""Where sweeps run: local processes or a Dask distributed cluster, one interface.

``make_executor(jobs=J)`` runs tasks on J local processes (``spawn``: fresh interpreters,
never forked from a process that may hold a Zenoh session), or in this process for
J = 1; ``make_executor(scheduler="tcp://HOST:PORT")`` sends the very same tasks to a
Dask distributed scheduler (``pip install 'fdi[dask]'``). ``map`` returns results in
task order whatever the order they finish in, so a sweep's output does not depend on
where it ran. Tasks are module-level functions of picklable arguments, each seeded by
its arguments: the same tasks give the same results anywhere.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from fdi.runtime import tune_allocator

Progress = Callable[[int, int], None]


class Executor(Protocol):
    """Runs ``fn`` over ``tasks``; results in task order; ``progress(done, total)``."""

    description: str

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any],
            progress: Progress | None = None) -> list[Any]: ...

    def close(self) -> None: ...


def _indexed(args: tuple[Callable[[Any], Any], int, Any]) -> tuple[int, Any]:
    fn, i, task = args
    return i, fn(task)


class LocalExecutor:
    """``jobs`` spawned worker processes (each tunes its allocator as every fdi process
    does), or the calling process itself for ``jobs = 1``."""

    def __init__(self, jobs: int = 1) -> None:
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = int(jobs)
        self.description = f"{self.jobs} local process{'es' if self.jobs > 1 else ''}"

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any],
            progress: Progress | None = None) -> list[Any]:
        tasks = list(tasks)
        out: list[Any] = [None] * len(tasks)
        if self.jobs == 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                out[i] = fn(task)
                if progress:
                    progress(i + 1, len(tasks))
            return out
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(self.jobs, len(tasks)), initializer=tune_allocator) as pool:
            for done, (i, res) in enumerate(pool.imap_unordered(
                    _indexed, [(fn, i, t) for i, t in enumerate(tasks)]), 1):
                out[i] = res
                if progress:
                    progress(done, len(tasks))
        return out

    def close(self) -> None:
        pass


class DaskExecutor:
    """Tasks on a Dask distributed cluster whose scheduler is at ``address``
    (``tcp://HOST:PORT``). The workers need fdi installed, at the same version."""

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - the test extra installs it
            raise RuntimeError("--scheduler needs Dask distributed: pip install "
                               "'fdi[dask]'") from None
        try:
            self.client = Client(address, timeout="20s")
        except OSError as exc:
            raise RuntimeError(f"cannot reach the Dask scheduler at {address}: {exc}"
                               ) from None
        workers = len(self.client.scheduler_info().get("workers", {}))
        self.description = f"Dask scheduler {address} ({workers} workers)"

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any],
            progress: Progress | None = None) -> list[Any]:
        from distributed import as_completed

        tasks = list(tasks)
        if not tasks:
            return []
        futures = self.client.map(fn, tasks, pure=False)
        for done, _ in enumerate(as_completed(futures), 1):
            if progress:
                progress(done, len(tasks))
        return self.client.gather(futures)

    def close(self) -> None:
        self.client.close()


def make_executor(jobs: int = 1, scheduler: str | None = None) -> Executor:
    """A Dask executor if ``scheduler`` is given, else ``jobs`` local processes."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(jobs)
