"""``fig5`` and ``fig6``: the proposed scheme against ``uio`` and ``hinf`` (paper §5.2).

``fig5``: detection time against n = 2..10 robots, one faulty robot, 20 runs, and each
method's CPU per robot per tick (``cpu.csv``, ``fig5_cpu.png``). ``fig6``: the
correct-detection rate r = f_s / f_t against q = 1..3 faulty robots among 10, 50 runs,
and ROC curves for q = 1 (``roc.csv``, ``fig6_roc.png``). f_s counts the faulty robots
detected within the horizon, f_t every judgement: the q faulty robots plus every healthy
robot wrongly flagged. Every method is calibrated to the same false-alarm rate first
(``fdi.experiments.detection``).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from typing import Any

import numpy as np

from fdi.experiments import Context, Experiment
from fdi.experiments.detection import (
    CALIBRATION_SEED_OFFSET,
    HORIZON_S,
    METHODS,
    ONSET_S,
    DetectTask,
    calibrate_threshold,
    detection_task,
)
from fdi.experiments.plots import (
    errorbars,
    mean_sd_series,
    method_offsets,
    note,
    pyplot,
    rate_series,
    save,
)

DEFAULT_FAULT = "bias=3,0"
DEFAULT_LOSS = ("bernoulli:0.2",)
EXTRA = ("fault", "threshold", "false_robots", "peak_faulty", "peak_healthy",
         "rank_failures")


def _calibrate(ctx: Context, ns: Sequence[int], fault: str, loss: tuple[str, ...]
               ) -> dict[int, dict[str, float]]:
    """Per n, each method's threshold from the same fault-free runs (their own seeds)."""
    tasks = [DetectTask(ctx.name, ctx.seed + CALIBRATION_SEED_OFFSET + i, n, (0,), (0,),
                        fault=fault, loss=loss)
             for n in ns for i in range(ctx.runs)]
    res = ctx.map("calibrating", detection_task, tasks)
    rows = [r for part in res for r in part["rows"]]
    out: dict[int, dict[str, float]] = {}
    cal: dict[str, Any] = {}
    for n in ns:
        out[n] = {}
        for m in METHODS:
            peaks = [r["peak_healthy"] or 0.0 for r in rows if r["n"] == n and r["method"] == m]
            th, rate = calibrate_threshold(peaks, ctx.alpha)
            out[n][m] = th
            cal.setdefault(str(n), {})[m] = {"threshold": th, "false_alarm_rate": rate,
                                              "runs": len(peaks), "peaks": sorted(peaks)}
    ctx.meta["calibration"] = {
        "false_alarm_rate_target": ctx.alpha,
        "definition": f"a run has a false alarm when any healthy unit's score exceeds the "
                      f"threshold within the {HORIZON_S:g}-s horizon after {ONSET_S:g} s; "
                      f"the threshold is the smallest value that at most "
                      f"floor(alpha x runs) of the fault-free runs' peaks exceed",
        "seeds": [ctx.seed + CALIBRATION_SEED_OFFSET + i for i in range(ctx.runs)],
        "units": {"proposed": "evaluation / shipped threshold (mode in force)",
                  "uio": "m/s^2, windowed mean of the position innovation / T^2",
                  "hinf": "m/s^2, windowed mean of the fault estimate"},
        "per_n": cal,
    }
    ctx.write_rows(rows, EXTRA, name="calibration.csv")
    return out


def _setting(ctx: Context) -> tuple[str, tuple[str, ...]]:
    fault = ctx.fault or DEFAULT_FAULT
    loss = ctx.loss if ctx.loss is not None else DEFAULT_LOSS
    ctx.meta.update(fault=fault, loss=list(loss), onset_s=ONSET_S, horizon_s=HORIZON_S)
    return fault, loss


def fig5(ctx: Context) -> None:
    ns = [int(v) for v in ctx.pick(range(2, 11))]
    if any(n < 2 for n in ns):
        raise ValueError("fig5 sweeps n >= 2 robots")
    fault, loss = _setting(ctx)
    th = _calibrate(ctx, ns, fault, loss)
    tasks = [DetectTask("fig5", ctx.seed + i, n, (1,), (n,), fault=fault, loss=loss,
                        thresholds=th[n], measure_cpu=True)
             for n in ns for i in range(ctx.runs)]
    res = ctx.map("fig5 runs", detection_task, tasks)
    rows = [r for part in res for r in part["rows"]]
    cpu = [c for part in res for c in part["cpu"]]
    ctx.write_rows(rows, EXTRA)
    _write_cpu(ctx, cpu)
    ctx.meta["headline"] = _headline(rows)
    ctx.meta["cpu_ms_per_robot_tick"] = {
        m: {str(n): float(np.mean([c[m] for c in cpu if c["n"] == n])) for n in ns}
        for m in METHODS}
    _plot_fig5(ctx, rows, cpu, fault, loss)


def fig6(ctx: Context) -> None:
    qs = [int(v) for v in ctx.pick((1, 2, 3))]
    if any(not 1 <= q <= 9 for q in qs):
        raise ValueError("fig6 sweeps q = 1..9 faulty robots among 10")
    fault, loss = _setting(ctx)
    th = _calibrate(ctx, [10], fault, loss)
    tasks = [DetectTask("fig6", ctx.seed + i, 10, tuple(qs), tuple(float(q) for q in qs),
                        fault=fault, loss=loss, thresholds=th[10], extra={"roc": True})
             for i in range(ctx.runs)]
    res = ctx.map("fig6 runs", detection_task, tasks)
    rows = [r for part in res for r in part["rows"]]
    ctx.write_rows(rows, EXTRA)
    ctx.meta["headline"] = _headline(rows)
    _plot_fig6(ctx, rows, fault, loss)
    if 1 in qs:
        cal = ctx.meta["calibration"]["per_n"]["10"]
        _roc(ctx, rows, {m: cal[m]["peaks"] for m in METHODS}, th[10])


def _headline(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in METHODS:
        for v in sorted({r["value"] for r in rows}):
            rs = [r for r in rows if r["method"] == m and r["value"] == v]
            times = [r["detection_time_s"] for r in rs if r["detection_time_s"] is not None]
            det = sum(r["detected"] for r in rs)
            faults = sum(r["q"] for r in rs)
            judged = sum(r["q"] + r["false_robots"] for r in rs)
            out.setdefault(m, {})[str(v)] = {
                "runs": len(rs), "detected": det, "faults": faults,
                "runs_with_false_alarm": sum(r["false_alarms"] > 0 for r in rs),
                "detection_time_mean_s": float(np.mean(times)) if times else None,
                "detection_time_sd_s": float(np.std(times, ddof=1)) if len(times) > 1
                else None,
                "correct_detection_rate_pooled": det / judged if judged else None,
            }
    return out


def _write_cpu(ctx: Context, cpu: list[dict[str, Any]]) -> None:
    path = ctx.out / "cpu.csv"
    cols = ["experiment", "seed", "n", "value", *METHODS]
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for c in sorted(cpu, key=lambda c: (c["value"], c["seed"])):
            w.writerow([c[k] for k in cols])
    ctx.files.append(path)


def _title(fault: str, loss: tuple[str, ...], alpha: float) -> str:
    return (f"fault {fault} at {ONSET_S:g} s, loss {','.join(loss) or 'none'}, thresholds "
            f"at a {alpha:.0%} false-alarm rate per {HORIZON_S:g}-s run")


def _plot_fig5(ctx: Context, rows: list[dict[str, Any]], cpu: list[dict[str, Any]],
               fault: str, loss: tuple[str, ...]) -> None:
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    off = method_offsets(METHODS, 0.12)
    for m in METHODS:
        x, mu, sd, _ = mean_sd_series(rows, m, lambda r: r["detection_time_s"])
        errorbars(ax, x, mu, mu - sd, mu + sd, m, off[m])
        x, p, lo, hi = rate_series(rows, m, lambda r: (r["detected"], r["q"]))
        errorbars(ax2, x, p, lo, hi, m, off[m])
    ax.set_xlabel("robots n")
    ax.set_ylabel("detection time (s), mean +- sd of detected runs")
    ax.set_title("Fig. 5: time to detect one faulty robot", fontsize=10)
    ax.legend(fontsize=8)
    ax2.set_xlabel("robots n")
    ax2.set_ylabel("detected within the horizon (Wilson 95 %)")
    ax2.set_ylim(-0.03, 1.03)
    ax2.set_title("share of runs in which it was detected", fontsize=10)
    note(ax, _title(fault, loss, ctx.alpha))
    ctx.figure(save(fig, ctx.out / "fig5.png"))
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for m in METHODS:
        cr = [{"method": m, "value": c["value"], "cpu": c[m]} for c in cpu]
        x, mu, sd, _ = mean_sd_series(cr, m, lambda r: r["cpu"])
        errorbars(ax, x, mu, mu - sd, mu + sd, m)
    ax.set_xlabel("robots n")
    ax.set_ylabel("detection CPU per robot per tick (ms)")
    ax.set_yscale("log")
    ax.set_title("Fig. 5b: what each method costs", fontsize=10)
    ax.legend(fontsize=8)
    note(ax, "proposed: FDI on minus FDI off; uio: the observer bank; hinf: the unit / n")
    ctx.figure(save(fig, ctx.out / "fig5_cpu.png"))


def _plot_fig6(ctx: Context, rows: list[dict[str, Any]], fault: str,
               loss: tuple[str, ...]) -> None:
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    off = method_offsets(METHODS, 0.08)
    for m in METHODS:
        x, p, lo, hi = rate_series(rows, m, lambda r: (r["detected"],
                                                       r["q"] + r["false_robots"]))
        errorbars(ax, x, p, lo, hi, m, off[m])
        x, mu, sd, _ = mean_sd_series(rows, m, lambda r: r["false_alarms"])
        errorbars(ax2, x, mu, mu - sd, mu + sd, m, off[m])
    ax.set_xlabel("faulty robots q (of 10)")
    ax.set_ylabel("r = f_s / f_t, pooled (Wilson 95 %)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xticks(sorted({float(r["value"]) for r in rows}))
    ax.set_title("Fig. 6: correct-detection rate", fontsize=10)
    ax.legend(fontsize=8)
    ax2.set_xlabel("faulty robots q (of 10)")
    ax2.set_ylabel("false alarms per run (mean +- sd)")
    ax2.set_xticks(ax.get_xticks())
    ax2.set_title("false (observer, healthy robot) alarms", fontsize=10)
    note(ax, _title(fault, loss, ctx.alpha))
    ctx.figure(save(fig, ctx.out / "fig6.png"))


def _roc(ctx: Context, rows: list[dict[str, Any]], healthy_peaks: dict[str, list[float]],
         thresholds: dict[str, float]) -> None:
    """Detection rate (q = 1 runs: the faulty robot's peak score above the threshold)
    against false-alarm rate (fault-free runs: the healthy peak above it)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    out_rows = []
    for m in METHODS:
        fp = np.sort(np.asarray(healthy_peaks[m], dtype=float))
        tp = np.array([r["peak_faulty"] or 0.0 for r in rows
                       if r["method"] == m and r["q"] == 1], dtype=float)
        cand = np.unique(np.concatenate([fp, tp, [0.0, np.inf]]))
        fa = np.array([(fp > c).mean() for c in cand])
        dr = np.array([(tp > c).mean() for c in cand])
        ax.step(fa, dr, where="post", color=f"C{METHODS.index(m)}", label=m)
        th = thresholds[m]
        ax.plot((fp > th).mean(), (tp > th).mean(), "o", color=f"C{METHODS.index(m)}")
        out_rows += [{"method": m, "threshold": c, "false_alarm_rate": a,
                      "detection_rate": d} for c, a, d in zip(cand, fa, dr, strict=True)]
    ax.plot([0, 1], [0, 1], color="0.8", lw=0.8, ls="--")
    ax.set_xlabel("false-alarm rate (fault-free runs)")
    ax.set_ylabel("detection rate (q = 1 runs)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("ROC, fig6 q = 1 (dots: the calibrated thresholds)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ctx.figure(save(fig, ctx.out / "fig6_roc.png"))
    path = ctx.out / "roc.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["method", "threshold", "false_alarm_rate", "detection_rate"])
        for r in out_rows:
            w.writerow([r["method"], repr(float(r["threshold"])), repr(float(
                r["false_alarm_rate"])), repr(float(r["detection_rate"]))])
    ctx.files.append(path)


EXPERIMENTS = [
    Experiment("fig5", "Fig. 5: detection time vs n = 2..10 robots (one faulty), the "
               "proposed scheme, uio and hinf at one false-alarm rate; CPU per robot per "
               "tick.", fig5, runs=20),
    Experiment("fig6", "Fig. 6: correct-detection rate vs q = 1..3 faulty robots of 10, "
               "three methods at one false-alarm rate; ROC curves for q = 1.", fig6,
               runs=50),
]
