"""What the tests share: the session's clean-up of Zenoh shared-memory files of killed
processes, and a counter of a node's main-thread wake-ups.

A Zenoh session unlinks its ``/dev/shm/*.zenoh`` segments when it closes; a router or
node the tests kill with SIGKILL cannot. Each test session (each xdist worker) removes
the segments that appeared while it ran and that no other live process has open or
mapped (its own in-process sessions' segments have no one left to share them with), so
a worker never touches a segment another worker's processes still use.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

SHM = Path("/dev/shm")


def _zenoh_segments() -> set[Path]:
    return set(SHM.glob("*.zenoh")) if SHM.is_dir() else set()


def _in_use() -> set[str]:
    """Paths of the files some other live process has open or mapped."""
    used: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            for fd in (proc / "fd").iterdir():
                try:
                    used.add(os.readlink(fd))
                except OSError:
                    continue
            with open(proc / "maps") as maps:
                used.update(line.split(maxsplit=5)[-1].strip() for line in maps
                            if ".zenoh" in line)
        except OSError:
            continue
    return used


@pytest.fixture(scope="session", autouse=True)
def _remove_orphaned_zenoh_segments() -> Iterator[None]:
    before = _zenoh_segments()
    yield
    left = _zenoh_segments() - before
    if left:
        used = _in_use()
        for path in left - {Path(p) for p in used}:
            path.unlink(missing_ok=True)


@pytest.fixture
def count_notifies() -> Callable[[Any], list[int]]:
    """``count(node)``: from now on, count ``node.cond.notify_all`` calls (the wake-ups
    of its main thread) in the one-element list it returns."""

    def count(node: Any) -> list[int]:
        calls = [0]
        notify = node.cond.notify_all

        def counted() -> None:
            calls[0] += 1
            notify()

        node.cond.notify_all = counted
        return calls

    return count
