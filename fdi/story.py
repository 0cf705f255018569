"""What a run showed, in a few closing lines: detections, by whom, how fast, and modes.

``closing_lines(run_dir)`` reads a run's record (``fdi.record.load``) and says, per
injected fault, whether the healthy robots detected it, who did, how long after the onset,
and in which mode the first detecting link was; then when the links switched to sensor
mode after each loss step and how many false alarms the run had. ``fdi sim`` and
``fdi run`` print it after their summary, from the same record.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fdi.netem.spec import parse_loss_spec
from fdi.record import LINK_COLUMNS, Record, load

_C = {name: i for i, name in enumerate(LINK_COLUMNS)}
MODE_NAMES = ("packet", "sensor")


def _mode_at(rec: Record, k: int, by: int, on: int) -> str | None:
    lk = rec.links
    rows = (lk[:, _C["k"]] == k) & (lk[:, _C["owner"]] == by) & (lk[:, _C["nbr"]] == on)
    if not rows.any():
        return None
    return MODE_NAMES[int(lk[rows][0, _C["mode"]])]


def _sensor_share(rec: Record, healthy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tick with links: (t, share of the healthy robots' links in sensor mode)."""
    lk = rec.links
    if lk.size == 0:
        return np.zeros(0), np.zeros(0)
    own = lk[:, _C["owner"]].astype(np.intp)
    keep = healthy[np.clip(own, 0, healthy.size - 1)]
    k = lk[keep, _C["k"]].astype(np.intp)
    sensor = lk[keep, _C["mode"]] == 1
    ticks = np.unique(k)
    pos = np.searchsorted(ticks, k)
    total = np.bincount(pos, minlength=ticks.size)
    sens = np.bincount(pos, weights=sensor, minlength=ticks.size)
    dt = float(rec.t[1] - rec.t[0]) if rec.t.size > 1 else 0.01
    return ticks * dt, sens / np.maximum(total, 1)


def closing_lines(run: str | Path | Record) -> list[str]:
    """The closing lines of a run (a directory or a loaded record)."""
    rec = run if isinstance(run, Record) else load(run)
    lines: list[str] = []
    faults = rec.faults
    healthy = np.ones(rec.n, dtype=bool)
    for f in faults:
        healthy[f["robot"]] = False
    dt = float(rec.t[1] - rec.t[0]) if rec.t.size > 1 else 0.01
    for f in faults:
        alarms = sorted((e["t_s"], e["by"]) for e in rec.events
                        if e["on"] == f["robot"] and healthy[e["by"]]
                        and e["t_s"] >= f["onset_s"] - 1e-9)
        head = f"robot {f['robot']} {f['spec'].split(':', 1)[1].split('@')[0]} at " \
               f"{f['onset_s']:g} s"
        if not alarms:
            lines.append(f"{head}: NOT detected by any healthy robot")
            continue
        t0, by0 = alarms[0]
        mode = _mode_at(rec, round(t0 / dt), by0, f["robot"])
        who = sorted({b for _, b in alarms})
        last = alarms[-1][0] - f["onset_s"]
        lines.append(f"{head}: detected {t0 - f['onset_s']:.2f} s after the onset by robot "
                     f"{by0}" + (f" in {mode} mode" if mode else "") + f"; {len(who)} "
                     f"robots flagged it ({', '.join(map(str, who))}) within {last:.2f} s")
    t, share = _sensor_share(rec, healthy)
    for spec in rec.config.get("loss", []):
        start, _ = parse_loss_spec(spec)
        after = t >= start - 1e-9
        if not after.any():
            continue
        half = np.flatnonzero(after & (share >= 0.5))
        full = np.flatnonzero(after & (share >= 0.999))
        when = (f"half of the healthy robots' links in sensor mode "
                f"{t[half[0]] - start:.2f} s later" if half.size else
                "the links stayed in packet mode")
        if full.size:
            when += f", all of them {t[full[0]] - start:.2f} s later"
        lines.append(f"loss {spec}: {when} (sensor share at the end "
                     f"{share[after][-1]:.0%})")
    s = rec.summary or {}
    fa = s.get("false_alarms")
    if fa is not None:
        lines.append(f"false alarms (healthy robots flagged by healthy ones): {len(fa)}")
    return lines
