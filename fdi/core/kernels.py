"""The compiled kernels of fdi.core (``fdi/core/_kernels.c``), where the build made them.

Each kernel performs the operations of a Python reference in fdi/core in the same order
and gives its bits; fdi.core calls a kernel on small arrays (a single robot's tables and
tracks) and its vectorised numpy path otherwise (docs/design.md §9.8).
"""

from __future__ import annotations

try:
    from fdi.core import _kernels as compiled
except ImportError:  # built without a C compiler: the Python references run instead
    compiled = None

COMPILED = compiled is not None
"""Whether ``fdi.core._kernels`` is built."""

SMALL_ROWS = 32
"""Most rows (tracks, windows, links) a kernel takes in place of the numpy path."""
