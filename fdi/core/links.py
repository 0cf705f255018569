"""Per-link diagnostics of a robot's FDI: the mode in force on each monitored link.

A link is a robot ``owner`` watching a neighbour ``nbr``. Each tick the owner judges the
neighbour in packet mode (§3.1) or in sensor mode (§3.2), chosen by the link's PLR
estimate (§3.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODE_PACKET = 0
"""The link is judged from the neighbour's packets (§3.1)."""
MODE_SENSOR = 1
"""The link is judged from the owner's own range/bearing readings (§3.2)."""


@dataclass(frozen=True)
class LinkDiag:
    """One tick's monitored links of a group of robots, sorted by (owner, nbr).

    Attributes
    ----------
    owner, nbr : (m,) int arrays
        Robot ids: ``owner`` watches ``nbr``.
    mode : (m,) int array
        ``MODE_PACKET`` or ``MODE_SENSOR``.
    plr : (m,) float array
        The link's PLR estimate (§3.3), nan where the owner has none yet.
    j_packet, j_sensor : (m,) float arrays
        The evaluation of the residual (eq. 9) in each mode (m/s^2), ``-1`` where the
        window is not yet valid.
    flagged : (m,) bool array
        Whether the owner has flagged ``nbr`` as faulty (eq. 12).
    """

    owner: np.ndarray
    nbr: np.ndarray
    mode: np.ndarray
    plr: np.ndarray
    j_packet: np.ndarray
    j_sensor: np.ndarray
    flagged: np.ndarray

    @staticmethod
    def empty() -> LinkDiag:
        z = np.zeros(0, dtype=np.intp)
        f = np.zeros(0)
        return LinkDiag(z, z.copy(), z.copy(), f, f.copy(), f.copy(), np.zeros(0, dtype=bool))
