"""Figures from a run record (PNG files in the run directory).

``plot_run(DIR)`` draws velocities, trajectories and, from the FDI diagnostics, the
detection timeline, link modes, PLR estimate against the true loss and the residuals.
``plot_compare(with_fdi, without_fdi, out)`` sets two runs side by side (Figs. 3-4).
Per-tick series are reduced to at most ``MAX_POINTS`` points (block means, or block
maxima for maxima) so a long run still draws quickly.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from fdi.record import LINK_COLUMNS, Record, load

MAX_POINTS = 2000
_COL = {name: i for i, name in enumerate(LINK_COLUMNS)}
_MODE_NAMES = ("packet", "sensor")
_FAULTY_COLORS = ("C3", "C1", "C4", "C6", "C8")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_velocities(rec: Record, path: Path) -> Path:
    """Every robot's speed over time (the paper's Figs. 3-4) and the velocity spread."""
    plt = _pyplot()
    faulty = {f["robot"]: f for f in rec.faults}
    speed = np.linalg.norm(rec.v, axis=2)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    for i in range(rec.n):
        style = {"ls": "--", "lw": 1.6} if i in faulty else {"ls": "-", "lw": 0.9}
        label = f"robot {i} ({faulty[i]['kind']})" if i in faulty else None
        ax.plot(rec.t, speed[:, i], label=label, **style)
    for f in faulty.values():
        for a in (ax, ax2):
            a.axvline(f["onset_s"], color="k", lw=0.7, ls=":")
    healthy = np.array([i not in faulty for i in range(rec.n)])
    vh = rec.v[:, healthy]
    spread = np.linalg.norm(vh - vh.mean(axis=1, keepdims=True), axis=2).max(axis=1) \
        if healthy.any() else np.zeros_like(rec.t)
    ax.set_ylabel("speed |v_i| (m/s)")
    ax.set_title(f"Robot velocities ({rec.n} robots, seed {rec.config.get('seed')})")
    if faulty:
        ax.legend(loc="best", fontsize=8)
    ax2.plot(rec.t, spread, color="C3")
    ax2.set_ylabel("spread (m/s)")
    ax2.set_xlabel("time (s)")
    ax2.set_yscale("symlog", linthresh=0.1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(rec: Record, path: Path) -> Path:
    """Robot paths in the plane, start (o) and end (x) marked."""
    plt = _pyplot()
    faulty = {f["robot"] for f in rec.faults}
    fig, ax = plt.subplots(figsize=(9, 5))
    for i in range(rec.n):
        xy = rec.p[:, i]
        ax.plot(xy[:, 0], xy[:, 1], lw=1.4 if i in faulty else 0.8,
                ls="--" if i in faulty else "-")
        if len(xy):
            ax.plot(*xy[0], "o", ms=3, color="gray")
            ax.plot(*xy[-1], "x", ms=4, color="k")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectories (o start, x end; dashed: faulty)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _note(ax: Any, text: str) -> None:
    """An empty panel's explanation, centred."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes,
            fontsize=10, color="0.35")


def _faulty(rec: Record) -> dict[int, dict[str, Any]]:
    return {f["robot"]: f for f in rec.faults}


def _healthy_mask(rec: Record) -> np.ndarray:
    healthy = np.ones(rec.n, dtype=bool)
    for r in _faulty(rec):
        if 0 <= r < rec.n:
            healthy[r] = False
    return healthy


def _dt(rec: Record) -> float:
    dt = rec.config.get("dt")
    if dt:
        return float(dt)
    return float(np.median(np.diff(rec.t))) if rec.t.size > 1 else 0.01


def _tick_axis(rec: Record) -> tuple[np.ndarray, np.ndarray]:
    """The link rows' tick index (0..K-1 over the frames' ticks) and the ticks' times."""
    k = rec.links[:, _COL["k"]].astype(np.int64)
    k_all = rec.k if rec.k.size else np.zeros(0, dtype=np.int64)
    k_max = int(max(k.max(initial=-1), k_all.max(initial=-1)))
    t = np.arange(k_max + 1) * _dt(rec)
    if k_all.size:  # times as recorded where there is a frame
        t[k_all] = rec.t
    return k, t


def _block(n: int, max_points: int = MAX_POINTS) -> int:
    return max(1, -(-n // max_points))


def _reduce(x: np.ndarray, how: str = "mean", max_points: int = MAX_POINTS) -> np.ndarray:
    """Shorten a per-tick series to at most ``max_points`` by block mean/max (NaN-aware)."""
    b = _block(x.shape[0], max_points)
    if b == 1:
        return x
    m = -(-x.shape[0] // b) * b
    pad = np.full((m - x.shape[0], *x.shape[1:]), np.nan)
    xb = np.concatenate([x.astype(float), pad]).reshape((m // b, b, *x.shape[1:]))
    with warnings.catch_warnings():  # all-NaN blocks stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmax(xb, axis=1) if how == "max" else np.nanmean(xb, axis=1)


def _group_sum(k: np.ndarray, w: np.ndarray, size: int) -> np.ndarray:
    return np.bincount(k, weights=w, minlength=size).astype(float)


def _group_max(k: np.ndarray, w: np.ndarray, size: int) -> np.ndarray:
    out = np.full(size, -np.inf)
    np.maximum.at(out, k, w)
    out[~np.isfinite(out)] = np.nan
    return out


def _save(fig: Any, path: Path) -> Path:
    plt = _pyplot()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _end_time(rec: Record) -> float:
    if rec.t.size:
        return float(rec.t[-1])
    return float(rec.config.get("duration", 1.0))


def _detection_facts(rec: Record) -> list[dict[str, Any]]:
    """Per fault: onset, first detection (from the summary, else from the events)."""
    if rec.summary and rec.summary.get("faults") is not None:
        return list(rec.summary["faults"])
    out = []
    for f in rec.faults:
        times = [e["t_s"] for e in rec.events if e.get("on") == f["robot"]
                 and e.get("kind") == "detection" and e.get("by_healthy", True)]
        first = min(times) if times else None
        out.append({**f, "detected": first is not None, "first_alarm_s": first,
                    "detection_time_s": None if first is None else first - f["onset_s"]})
    return out


def plot_detection(rec: Record, path: Path) -> Path:
    """Detection timeline: a row per robot, fault onsets shaded, alarms as markers."""
    plt = _pyplot()
    faulty = _faulty(rec)
    t_end = _end_time(rec)
    fig, ax = plt.subplots(figsize=(10, max(3.5, 0.45 * rec.n + 1.8)))
    for r, f in faulty.items():
        ax.axhspan(r - 0.4, r + 0.4, xmin=0, xmax=1, color="0.93", zorder=0)
        ax.broken_barh([(f["onset_s"], max(t_end - f["onset_s"], 0.0))], (r - 0.4, 0.8),
                       color="C3", alpha=0.18, zorder=1)
        ax.plot(f["onset_s"], r, marker="|", ms=18, mew=2.2, color="C3", zorder=3)
        ax.annotate(f["kind"], (f["onset_s"], r + 0.42), fontsize=7, color="C3",
                    ha="left", va="bottom")
    _onset_lines(rec, ax, label_at_top=False)
    enabled = rec.config.get("detection", {}).get("enabled", True)
    ev = rec.events
    styles = {"detection": ("C2", "detection"), "false_alarm": ("C1", "false alarm")}
    if ev:
        t = np.array([e["t_s"] for e in ev], dtype=float)
        on = np.array([e["on"] for e in ev], dtype=float)
        by = np.array([e["by"] for e in ev], dtype=int)
        kind = np.array([e.get("kind", "false_alarm") for e in ev])
        healthy = np.array([bool(e.get("by_healthy", True)) for e in ev])
        # several alarms on one robot at one tick: spread them vertically a little
        offs = np.zeros(len(ev))
        seen: dict[tuple[float, float], int] = {}
        for i, key in enumerate(zip(np.round(t, 3), on, strict=True)):
            j = seen.get(key, 0)
            seen[key] = j + 1
            offs[i] = 0.12 * ((j + 1) // 2) * (1 if j % 2 else -1)
        y = on + np.clip(offs, -0.36, 0.36)
        for kd, (color, label) in styles.items():
            for hb, face, suffix in ((True, color, ""), (False, "none", " (by faulty)")):
                m = (kind == kd) & (healthy == hb)
                if m.any():
                    ax.scatter(t[m], y[m], s=34, marker="o" if kd == "detection" else "X",
                               facecolors=face, edgecolors=color, linewidths=1.1,
                               label=f"{label}{suffix} ({int(m.sum())})", zorder=4)
        if len(ev) <= 200:
            for ti, yi, b in zip(t, y, by, strict=True):
                ax.annotate(str(b), (ti, yi), xytext=(3, 2), textcoords="offset points",
                            fontsize=6, color="0.25", zorder=5)
        ax.legend(loc="upper left", fontsize=8, ncol=3, framealpha=0.85)
    else:
        _note(ax, "no alarms raised" if enabled else "no alarms (run without FDI)")
    facts = _detection_facts(rec)
    for f in facts:
        if f.get("first_alarm_s") is not None:
            ax.plot(f["first_alarm_s"], f["robot"], marker="*", ms=15, color="C2",
                    mec="k", mew=0.6, zorder=6)
    parts = []
    for f in facts:
        dt = f.get("detection_time_s")
        by = f.get("detected_by") or []
        parts.append(f"robot {f['robot']} {f['kind']}@{f['onset_s']:g}s: "
                     + (f"detected after {dt:.2f} s" + (f" by {by}" if by else "")
                        if dt is not None else "not detected"))
    n_fa = len(rec.summary.get("false_alarms", [])) if rec.summary else \
        sum(1 for e in ev if e.get("kind") == "false_alarm" and e.get("by_healthy", True))
    title = "Detection timeline" + (f" ({n_fa} false alarms by healthy robots)" if ev else "")
    if not enabled:
        title += " (FDI disabled)"
    elif parts:
        title += "\n" + "; ".join(parts)
    ax.set_title(title, fontsize=10)
    ax.set_yticks(range(rec.n))
    ax.set_yticklabels([f"{i}" + (" (faulty)" if i in faulty else "") for i in range(rec.n)])
    ax.set_ylim(-0.7, rec.n + (0.6 if ev else -0.3))  # room for the legend
    ax.set_xlim(0, t_end if t_end > 0 else 1)
    ax.set_xlabel("time (s)   [small numbers: the alarming robot; star: first detection]")
    ax.set_ylabel("alarm on robot")
    ax.grid(axis="x", lw=0.4, alpha=0.5)
    return _save(fig, path)


def _no_links_figure(rec: Record, path: Path, title: str, n_panels: int = 1) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(n_panels, 1, figsize=(9, 3 + 1.5 * n_panels), squeeze=False)
    enabled = rec.config.get("detection", {}).get("enabled", True)
    for ax in axes[:, 0]:
        _note(ax, "no link diagnostics recorded" + ("" if enabled else " (run without FDI)"))
        ax.set_xlim(0, _end_time(rec) or 1)
        ax.set_yticks([])
        ax.set_xlabel("time (s)")
    axes[0, 0].set_title(title)
    return _save(fig, path)


def _loss_starts(rec: Record) -> list[tuple[float, str]]:
    """Start times of the configured loss models (``MODEL[:ARGS][@START_S]``) after 0."""
    out = []
    for spec in rec.config.get("loss", []) or []:
        body, _, start = str(spec).partition("@")
        try:
            t0 = float(start) if start else 0.0
        except ValueError:
            continue
        if t0 > 0:
            out.append((t0, body))
    return out


def _onset_lines(rec: Record, axes: Any, loss: bool = True, label_at_top: bool = True) -> None:
    """Dotted lines at fault onsets; dash-dotted grey at the loss models' starts."""
    for a in np.atleast_1d(axes):
        for f in rec.faults:
            a.axvline(f["onset_s"], color="k", lw=0.7, ls=":")
        if loss:
            for t0, body in _loss_starts(rec):
                a.axvline(t0, color="0.5", lw=0.9, ls="-.")
                y = 1.0 if label_at_top else 0.0
                a.annotate(f"loss {body}", (t0, y), xycoords=("data", "axes fraction"),
                           xytext=(2, -2 if label_at_top else 2), textcoords="offset points",
                           fontsize=7, color="0.4", ha="left",
                           va="top" if label_at_top else "bottom")


def plot_modes(rec: Record, path: Path) -> Path:
    """Monitored links in packet vs sensor mode per tick (stacked), mean true loss."""
    title = "Monitored links by detection mode"
    L = rec.links
    if L.shape[0] == 0:
        return _no_links_figure(rec, path, title)
    plt = _pyplot()
    k, t = _tick_axis(rec)
    K = t.size
    mode = L[:, _COL["mode"]]
    counts = np.stack([_group_sum(k, (mode == m).astype(float), K) for m in (0, 1)], axis=1)
    flagged = _group_sum(k, L[:, _COL["flagged"]], K)
    total = counts.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        true_mean = _group_sum(k, L[:, _COL["true_loss"]], K) / total
    has = total > 0
    true_mean[~has] = np.nan
    tr, cr, fr, lr = _reduce(t), _reduce(counts), _reduce(flagged), _reduce(true_mean)
    fig, ax = plt.subplots(figsize=(10, 4.8))
    ax.stackplot(tr, np.nan_to_num(cr[:, 0]), np.nan_to_num(cr[:, 1]),
                 labels=("packet mode", "sensor mode"), colors=("C0", "C1"), alpha=0.75)
    ax.plot(tr, fr, color="k", lw=0.9, ls="--", label="flagged links")
    ax.set_ylabel("monitored links (all owners)")
    ax.set_xlabel("time (s)")
    ax.set_xlim(tr[0], tr[-1])
    ax.set_ylim(0, max(1.0, float(np.nanmax(cr.sum(axis=1)))) * 1.25)  # legend room
    _onset_lines(rec, ax)
    ax2 = ax.twinx()
    ax2.plot(tr, lr, color="C3", lw=1.1, label="mean true loss")
    ax2.set_ylim(0, 1.25)
    ax2.set_yticks(np.linspace(0, 1, 6))
    ax2.set_ylabel("mean true loss of the links", color="C3")
    ax2.tick_params(axis="y", colors="C3")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8, framealpha=0.85, ncol=4)
    frac = rec.summary.get("mode_fraction") if rec.summary else None
    if frac and frac.get("packet") is not None:
        title += (f" (healthy owners: packet {100 * frac['packet']:.1f} %, "
                  f"sensor {100 * frac['sensor']:.1f} %)")
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_plr(rec: Record, path: Path, n_traces: int = 3) -> Path:
    """PLR estimate against the channel's true loss: per-tick means, a band of the
    estimate's spread, a few links' traces, and estimate vs truth as a hexbin."""
    title = "PLR estimate vs true loss"
    L = rec.links
    plr = L[:, _COL["plr"]] if L.shape[0] else np.zeros(0)
    ok = np.isfinite(plr)
    if not ok.any():
        return _no_links_figure(rec, path, title)
    plt = _pyplot()
    k_all, t = _tick_axis(rec)
    K = t.size
    Lk = L[ok]
    k = k_all[ok]
    est = Lk[:, _COL["plr"]]
    true = Lk[:, _COL["true_loss"]]
    cnt = _group_sum(k, np.ones_like(est), K)
    with np.errstate(invalid="ignore", divide="ignore"):
        m_est = _group_sum(k, est, K) / cnt
        sd = np.sqrt(np.maximum(_group_sum(k, est ** 2, K) / cnt - m_est ** 2, 0.0))
        m_true = _group_sum(k, true, K) / cnt
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(12.5, 5),
                                  gridspec_kw={"width_ratios": [2.3, 1]})
    tr = _reduce(t)
    lo, hi = _reduce(np.clip(m_est - sd, 0, 1)), _reduce(np.clip(m_est + sd, 0, 1))
    ax.fill_between(tr, lo, hi, color="C0", alpha=0.2, lw=0, label="estimate ± 1 sd")
    ax.plot(tr, _reduce(m_est), color="C0", lw=1.4, label="mean estimate")
    ax.plot(tr, _reduce(m_true), color="k", lw=1.2, ls="--", label="mean true loss")
    # a few individual links: the ones with the most estimates
    pair = Lk[:, _COL["owner"]].astype(np.int64) * 10_000 + Lk[:, _COL["nbr"]].astype(np.int64)
    ids, n_est = np.unique(pair, return_counts=True)
    for j, pid in enumerate(ids[np.argsort(-n_est, kind="stable")][:n_traces]):
        m = pair == pid
        kk = k[m]
        x = np.full(K, np.nan)
        x[kk] = est[m]
        ax.plot(tr, _reduce(x), lw=0.6, alpha=0.7, color=f"C{2 + j}",
                label=f"link {pid // 10_000}←{pid % 10_000}")
    _onset_lines(rec, ax)
    ax.set_ylim(-0.03, 1.05)
    ax.set_xlim(tr[0], tr[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("packet loss rate")
    ax.legend(loc="upper left", fontsize=7, ncol=2, framealpha=0.85)
    err = rec.summary.get("plr_estimate_error") if rec.summary else None
    ax.set_title(title + (f" (mean |error| {err:.3f})" if err is not None else ""),
                 fontsize=10)
    # estimate vs truth
    step = _block(est.size, 200_000)
    hb = axh.hexbin(true[::step], est[::step], gridsize=30, bins="log", cmap="viridis",
                    extent=(-0.02, 1.02, -0.02, 1.02), mincnt=1)
    axh.plot([0, 1], [0, 1], color="w", lw=1.0, ls="--")
    axh.plot([0, 1], [0, 1], color="k", lw=0.6, ls="--")
    axh.set_xlabel("true loss")
    axh.set_ylabel("estimate")
    axh.set_title("estimate vs true (per link-tick)", fontsize=9)
    fig.colorbar(hb, ax=axh, label="link-ticks (log)")
    return _save(fig, path)


def plot_residuals(rec: Record, path: Path) -> Path:
    """Residual J per mode over time: links watching faulty robots (max over watchers, per
    faulty robot) vs the max over links watching healthy robots; thresholds dashed."""
    title = "Residuals J (watched by healthy robots)"
    L = rec.links
    if L.shape[0] == 0:
        return _no_links_figure(rec, path, title, n_panels=2)
    plt = _pyplot()
    k, t = _tick_axis(rec)
    K = t.size
    healthy = _healthy_mask(rec)
    owner = L[:, _COL["owner"]].astype(np.int64)
    nbr = L[:, _COL["nbr"]].astype(np.int64)
    ok_owner = healthy[np.clip(owner, 0, rec.n - 1)]
    thr = rec.summary.get("thresholds") if rec.summary else None
    faulty = sorted(_faulty(rec))
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    tr = _reduce(t)
    for ax, mname in zip(axes, _MODE_NAMES, strict=True):
        j = L[:, _COL[f"j_{mname}"]]
        valid = (j >= 0) & ok_owner
        nbr_healthy = healthy[np.clip(nbr, 0, rec.n - 1)]
        drawn = False
        m = valid & nbr_healthy
        if m.any():
            y = _reduce(_group_max(k[m], j[m], K), "max")
            ax.plot(tr, y, color="0.45", lw=0.9, label="max over links watching healthy")
            drawn = True
        for i, r in enumerate(faulty):
            m = valid & (nbr == r)
            if m.any():
                y = _reduce(_group_max(k[m], j[m], K), "max")
                ax.plot(tr, y, color=_FAULTY_COLORS[i % len(_FAULTY_COLORS)], lw=1.3,
                        label=f"links watching faulty {r}")
                drawn = True
        if thr and thr.get(mname) is not None:
            ax.axhline(thr[mname], color="k", ls="--", lw=1.0,
                       label=f"threshold {thr[mname]:g}")
        _onset_lines(rec, ax)
        if drawn:
            jv = j[valid]
            ref = float(thr[mname]) if thr and thr.get(mname) else float(np.nanmedian(jv))
            if jv.size and np.nanmax(jv) > 20 * max(ref, 1e-9):
                ax.set_yscale("symlog", linthresh=max(ref, 1e-3))
                ax.set_ylim(bottom=0)
                ax.set_ylabel(f"J_{mname} (symlog)")
            ax.legend(loc="best", fontsize=8, framealpha=0.85)
        else:
            _note(ax, f"no valid {mname}-mode window")
            ax.set_yticks([])
        if ax.get_yscale() == "linear":
            ax.set_ylabel(f"J_{mname}")
        ax.set_title(f"{mname} mode", fontsize=9, loc="right")
    if thr is None:
        title += " (no thresholds in the summary)"
    axes[0].set_title(title, fontsize=10, loc="left")
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(tr[0], tr[-1])
    return _save(fig, path)


def _as_record(run: str | Path | Record) -> Record:
    return run if isinstance(run, Record) else load(run)


def _spread_series(rec: Record) -> np.ndarray:
    vh = rec.v[:, _healthy_mask(rec)]
    if vh.shape[1] == 0:
        return np.zeros_like(rec.t)
    return np.linalg.norm(vh - vh.mean(axis=1, keepdims=True), axis=2).max(axis=1)


def plot_compare(run_with_fdi: str | Path | Record, run_without_fdi: str | Path | Record,
                 out_path: str | Path) -> Path:
    """The paper's Figs. 3-4: every robot's speed with FDI and without (same axes), and
    the healthy robots' velocity spread of both runs. Runs are directories or Records."""
    plt = _pyplot()
    recs = (_as_record(run_with_fdi), _as_record(run_without_fdi))
    names = ("with FDI", "without FDI")
    out_path = Path(out_path)
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                             gridspec_kw={"height_ratios": [2.2, 2.2, 1.3]})
    y_max = 0.0
    for ax, rec, name in zip(axes[:2], recs, names, strict=True):
        faulty = _faulty(rec)
        if rec.t.size == 0:
            _note(ax, f"{name}: no frames")
            continue
        speed = np.linalg.norm(rec.v, axis=2)
        tr, sr = _reduce(rec.t), _reduce(speed)
        y_max = max(y_max, float(np.nanmax(sr)))
        for i in range(rec.n):
            if i in faulty:
                ax.plot(tr, sr[:, i], ls="--", lw=1.7, color="k",
                        label=f"robot {i} ({faulty[i]['kind']}, faulty)")
            else:
                ax.plot(tr, sr[:, i], lw=0.8, color=f"C{i % 10}")
        _onset_lines(rec, ax)
        ax.set_ylabel("speed |v_i| (m/s)")
        if not rec.config.get("detection", {}).get("enabled", True) and name == "with FDI":
            ax.text(0.01, 0.03, "note: this run has FDI disabled", transform=ax.transAxes,
                    fontsize=8, color="C3")
        s = rec.summary or {}
        extra = "" if s.get("flocked_at_s") is None else f", flocked at {s['flocked_at_s']:.1f} s"
        ax.set_title(f"{name}: {rec.n} robots, seed {rec.config.get('seed')}{extra}",
                     fontsize=10)
        if faulty:
            ax.legend(loc="lower right", fontsize=8)
    for ax in axes[:2]:
        ax.set_ylim(0, max(y_max, 1e-3) * 1.05)
    ax3 = axes[2]
    for rec, name, color in zip(recs, names, ("C0", "C3"), strict=True):
        if rec.t.size:
            ax3.plot(_reduce(rec.t), _reduce(_spread_series(rec)), color=color, label=name)
    ax3.set_yscale("symlog", linthresh=0.1)
    ax3.set_ylabel("healthy spread (m/s)")
    ax3.set_xlabel("time (s)")
    ax3.legend(loc="upper right", fontsize=8)
    return _save(fig, out_path)


def plot_run(run_dir: str | Path) -> list[Path]:
    """Draw every figure for a run directory; return the files written."""
    run_dir = Path(run_dir)
    rec = load(run_dir)
    if rec.t.size == 0:
        raise ValueError(f"{run_dir} has no frames to plot")
    return [
        plot_velocities(rec, run_dir / "velocities.png"),
        plot_trajectories(rec, run_dir / "trajectories.png"),
        plot_detection(rec, run_dir / "detection.png"),
        plot_modes(rec, run_dir / "modes.png"),
        plot_plr(rec, run_dir / "plr.png"),
        plot_residuals(rec, run_dir / "residuals.png"),
    ]
