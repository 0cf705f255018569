"""Process-level settings every fdi process applies at start.

``tune_allocator`` raises glibc malloc's trim threshold to ``TRIM_THRESHOLD_BYTES`` and
pins its mmap threshold at ``MMAP_THRESHOLD_BYTES``, so the numpy temporaries a tick
allocates and frees stay on the process's heap: the freed top of the heap is not given
back to the kernel (trimmed) and faulted in again, page by page, by the next tick, and
temporaries below the mmap threshold do not get fresh ``mmap`` regions, which fault in
the same way. Up to the trim threshold of freed memory stays resident instead of going
back to the kernel. The page faults this saves and what they cost: docs/design.md §9.6.

Linux/glibc only; elsewhere (or with ``MALLOC_*`` environment variables set by the
user, who then decides) nothing is changed. ``bench/sim_scaling.py`` records whether it
took effect.
"""

from __future__ import annotations

import ctypes
import os

# mallopt(3) parameter numbers (malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
TRIM_THRESHOLD_BYTES = 256 << 20
# glibc's largest allowed value on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX): arrays above it
# (a few at n >= 100,000) still get their own mapping.
MMAP_THRESHOLD_BYTES = 32 << 20

_tuned: bool | None = None


def tune_allocator() -> bool:
    """Set glibc's trim and mmap thresholds once per process; True if they are set."""
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if any(k.startswith("MALLOC_") for k in os.environ):
        return False  # the user tunes malloc by hand: leave it to them
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl, Windows)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _tuned = bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)) and bool(
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    return _tuned


def allocator_tuned() -> bool:
    """Whether ``tune_allocator`` has set the thresholds in this process."""
    return bool(_tuned)
