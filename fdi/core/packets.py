"""Reconstructed packets (paper §3.1), as pure arrays.

Each tick robot j broadcasts one packet: its id, a sequence number, the tick, its own
position and velocity (from its own localisation), its neighbour table (id, position,
velocity, flagged) — exactly the numbers j computed its command from —, for each flagged
row how many robots away the alarm j avoids that robot on was raised, and the tick of
the command its actuator applied in the step to this tick (docs/design.md §3.7). A
receiver learns from the sequence numbers how many packets were sent. Packets sent at
tick k are used at tick k+1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fdi.core.control import Table

ROBOT_ID_LIMIT = 1 << 20
"""Robot ids are below this (the wire rejects larger ones; heard-flag keys pack three)."""


@dataclass(frozen=True)
class Packets:
    """q packets; ``table.owner`` indexes them (0..q-1). ``applied`` (q,) int64 is, per
    packet of tick k, the tick of the command the sender's actuator applied in the step
    k-1 -> k (k - 1 on time, older for a held command, -1 before any). ``hops`` (m,)
    int64, per table row: 0 where the sender flagged the robot by its own alarm (or not
    at all), h >= 1 where it avoids it on reports whose nearest own alarm is h robots
    away (docs/design.md §7.16); None: 0 everywhere."""

    src: np.ndarray
    seq: np.ndarray
    tick: np.ndarray
    p: np.ndarray
    v: np.ndarray
    table: Table
    applied: np.ndarray
    hops: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.src.size)

    @staticmethod
    def empty() -> Packets:
        z = np.zeros(0, dtype=np.int64)
        return Packets(z, z.copy(), z.copy(), np.zeros((0, 2)), np.zeros((0, 2)), Table.empty(),
                       z.copy())

    def take(self, idx: np.ndarray) -> Packets:
        """Packets ``idx`` (in that order), with their table rows re-indexed."""
        idx = np.asarray(idx, dtype=np.intp)
        new_of_old = np.full(self.size, -1, dtype=np.intp)
        new_of_old[idx] = np.arange(idx.size)
        # rows of packet idx[0], then idx[1], ... (table rows are sorted by owner)
        lo = self.table.owner.searchsorted(idx, side="left")
        hi = self.table.owner.searchsorted(idx, side="right")
        lengths = hi - lo
        rows = (np.arange(int(lengths.sum()), dtype=np.intp)
                + (lo - (lengths.cumsum() - lengths)).repeat(lengths)).astype(np.intp)
        t = self.table.take(rows)
        table = Table(new_of_old[t.owner], t.nbr, t.p, t.v, t.flagged)
        return Packets(self.src[idx], self.seq[idx], self.tick[idx], self.p[idx], self.v[idx],
                       table, self.applied[idx],
                       None if self.hops is None else self.hops[rows])

    @staticmethod
    def concat(parts: list[Packets]) -> Packets:
        parts = [p for p in parts if p.size]
        if not parts:
            return Packets.empty()
        offsets = np.cumsum([0] + [p.size for p in parts[:-1]])
        return Packets(
            src=np.concatenate([p.src for p in parts]),
            seq=np.concatenate([p.seq for p in parts]),
            tick=np.concatenate([p.tick for p in parts]),
            p=np.concatenate([p.p for p in parts]),
            v=np.concatenate([p.v for p in parts]),
            table=Table(
                owner=np.concatenate([p.table.owner + o for p, o in zip(parts, offsets,
                                                                          strict=True)]),
                nbr=np.concatenate([p.table.nbr for p in parts]),
                p=np.concatenate([p.table.p for p in parts]),
                v=np.concatenate([p.table.v for p in parts]),
                flagged=np.concatenate([p.table.flagged for p in parts]),
            ),
            applied=np.concatenate([p.applied for p in parts]),
            hops=(None if all(p.hops is None for p in parts) else np.concatenate(
                [np.zeros(p.table.nbr.size, dtype=np.int64) if p.hops is None else p.hops
                 for p in parts])),
        )


@dataclass(frozen=True)
class Inbox:
    """What reached a group of robots this tick: deliveries of ``packets``.

    ``dst`` (d,) robot ids and ``pkt`` (d,) indices into ``packets``: delivery e gave
    packet ``pkt[e]`` to robot ``dst[e]``. One packet reaching several robots is stored
    once.
    """

    packets: Packets
    dst: np.ndarray
    pkt: np.ndarray

    @staticmethod
    def empty() -> Inbox:
        z = np.zeros(0, dtype=np.intp)
        return Inbox(Packets.empty(), z, z.copy())

    @staticmethod
    def for_one(robot: int, packets: Packets) -> Inbox:
        """Everything in ``packets`` delivered to ``robot`` (the emulator's rx batch)."""
        return Inbox(packets, np.full(packets.size, robot, dtype=np.intp),
                     np.arange(packets.size, dtype=np.intp))
