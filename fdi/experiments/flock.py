"""``fig3`` and ``fig4``: two robots stop in a formed flock, without and with FDI (§5.1).

Each run is the paper's setup (10 robots, leader on a line at 16 m/s, perfect
communication) for 30 s; at 12 s (a formed flock) the two robots nearest the flock's
centre stop. ``fig3`` runs without FDI, ``fig4`` with it, on the in-process simulator or,
with ``--backend emulator``, on the multi-process Zenoh emulator (``fdi.launcher``). Each
run is recorded under ``DIR/runs/``. Beside the velocities (the paper's figures, first
run), the safety figures the paper implies but does not plot, from
:func:`fdi.core.safety.safety_report`: the closest approach between healthy robots and of
a healthy robot to a faulty one (after its own alarm on it, with FDI; after the onset,
without), the time until the healthy velocity spread is back under 1 m/s, and the final
speeds.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.core.faults import parse_fault
from fdi.core.safety import closest_after, safety_report
from fdi.experiments import Context, Experiment
from fdi.experiments.plots import errorbars, note, pyplot, save
from fdi.record import load
from fdi.scenario import RunConfig
from fdi.sim import Simulator

ONSET_S = 12.0
DURATION_S = 30.0
DEFAULT_FAULT = "stop"
EXTRA = ("fault", "backend", "faulty", "min_healthy_distance_m", "min_faulty_distance_m",
         "min_faulty_distance_after_own_alarm_m", "spread_recovery_s", "final_speed_min_mps",
         "final_speed_max_mps", "final_speed_error")


@dataclass(frozen=True)
class FlockTask:
    experiment: str
    seed: int
    fdi: bool
    fault: str
    loss: tuple[str, ...]
    backend: str
    run_dir: str


def central_pair(seed: int, onset_s: float = ONSET_S) -> tuple[int, int]:
    """The two robots nearest the flock's centre at the onset (a fault-free run)."""
    cfg = RunConfig(seed=seed, duration=onset_s + 1.0)
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection,
                                                                 enabled=False))
    sim = Simulator(cfg)
    while sim.world.t < onset_s - 1e-9:
        sim.step()
    p = sim.world.p
    order = np.argsort(np.linalg.norm(p - p.mean(axis=0), axis=1))
    return int(order[0]), int(order[1])


def task_config(task: FlockTask) -> tuple[RunConfig, list[int]]:
    a, b = central_pair(task.seed)
    cfg = RunConfig(seed=task.seed, duration=DURATION_S, loss=task.loss,
                    faults=(parse_fault(f"{a}:{task.fault}@{ONSET_S:g}"),
                            parse_fault(f"{b}:{task.fault}@{ONSET_S:g}")))
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection,
                                                                 enabled=task.fdi))
    return cfg, [a, b]


def flock_task(task: FlockTask) -> dict[str, Any]:
    """One recorded run and its row."""
    cfg, faulty = task_config(task)
    t0 = time.perf_counter()
    if task.backend == "emulator":
        from fdi import launcher
        from fdi.zenoh_util import free_tcp_endpoint

        opts = launcher.LaunchOptions(run_id=f"exp{task.seed}", listen=free_tcp_endpoint(),
                                      plots=False, progress=False)
        summary = launcher.main(cfg, task.run_dir, opts)
        if not summary.get("completed"):
            raise RuntimeError(f"emulator run {task.run_dir} did not complete: "
                               f"{summary.get('reason')}")
    else:
        Simulator(cfg).run(task.run_dir)
    wall = time.perf_counter() - t0
    rec = load(task.run_dir)
    healthy = np.ones(cfg.n, dtype=bool)
    healthy[faulty] = False
    alarms = [(e["t_s"], e["by"], e["on"]) for e in rec.events]
    rep = safety_report(rec.t, rec.p, rec.v, healthy, alarms, since_s=ONSET_S,
                        leader_speed=cfg.leader_speed)
    ids = np.arange(cfg.n)
    good = ids[healthy]
    a = np.repeat(good, len(faulty))
    b = np.tile(faulty, good.size)
    after_onset = closest_after(rec.t, rec.p, a, b, np.full(a.size, ONSET_S))
    summ = rec.summary or {}
    faults = summ.get("faults", [])
    times = [f["detection_time_s"] for f in faults if f.get("detected")]
    false_robots = {fa["robot"] for fa in summ.get("false_alarms", [])}
    judged = len(faulty) + len(false_robots)
    speeds = rep.final_speeds_mps
    row = {
        "experiment": task.experiment, "method": "proposed" if task.fdi else "no-fdi",
        "seed": task.seed, "n": cfg.n, "q": len(faulty),
        "loss": ",".join(task.loss) or "none", "value": len(faulty), "fault": task.fault,
        "backend": task.backend, "faulty": " ".join(str(f) for f in faulty),
        "detected": len(times), "detection_time_s": float(np.mean(times)) if times else None,
        "false_alarms": len({(fa["by"], fa["robot"]) for fa in summ.get("false_alarms", [])}),
        "correct_detection_rate": len(times) / judged if task.fdi else None,
        "wall_s": wall,
        "min_healthy_distance_m": rep.healthy.distance_m,
        "min_faulty_distance_m": after_onset.distance_m,
        "min_faulty_distance_after_own_alarm_m": rep.faulty_after_own_alarm.distance_m,
        "spread_recovery_s": rep.spread_recovery_s,
        "final_speed_min_mps": min(speeds) if speeds else None,
        "final_speed_max_mps": max(speeds) if speeds else None,
        "final_speed_error": rep.final_speed_error,
    }
    return {"row": row, "spread": _spread(rec, healthy)}


def _spread(rec: Any, healthy: np.ndarray) -> tuple[list[float], list[float]]:
    vh = rec.v[:, healthy]
    s = np.linalg.norm(vh - vh.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    step = max(1, s.size // 600)
    return rec.t[::step].tolist(), s[::step].tolist()


def _run(ctx: Context, fdi: bool) -> None:
    fault = ctx.fault or DEFAULT_FAULT
    loss = ctx.loss if ctx.loss is not None else ()
    if ctx.values is not None:
        raise ValueError(f"{ctx.name} sweeps nothing: --values does not apply")
    runs_dir = ctx.out / "runs"
    tasks = [FlockTask(ctx.name, ctx.seed + i, fdi, fault, tuple(loss), ctx.backend,
                       str(runs_dir / f"seed{ctx.seed + i}")) for i in range(ctx.runs)]
    res = ctx.map("runs", flock_task, tasks)
    rows = [r["row"] for r in res]
    ctx.write_rows(rows, EXTRA)
    ctx.meta.update(fault=fault, loss=list(loss), onset_s=ONSET_S, duration_s=DURATION_S,
                    summary=_summary(rows))
    _plot(ctx, rows, res, fdi, fault)
    ctx.meta["report"] = _report(ctx.name, rows)


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for key in EXTRA[3:]:
        vals = [r[key] for r in rows if r[key] is not None and np.isfinite(r[key])]
        out[key] = {"mean": float(np.mean(vals)) if vals else None,
                    "min": float(np.min(vals)) if vals else None,
                    "max": float(np.max(vals)) if vals else None,
                    "runs": len(vals), "of": len(rows)}
    return out


def _report(name: str, rows: list[dict[str, Any]]) -> list[str]:
    rec = [r["spread_recovery_s"] for r in rows]
    back = [x for x in rec if x is not None]
    lines = [f"{name}: {len(rows)} runs; healthy velocity spread back under 1 m/s for good "
             f"in {len(back)}/{len(rows)} runs"
             + (f" ({min(back):.1f}-{max(back):.1f} s after the onset)" if back else "")]
    lines.append("  closest healthy-healthy approach (m): " + ", ".join(
        f"{r['min_healthy_distance_m']:.2f}" for r in rows))
    lines.append("  closest healthy-faulty approach after the onset (m): " + ", ".join(
        f"{r['min_faulty_distance_m']:.2f}" for r in rows))
    if any(r["method"] == "proposed" for r in rows):
        lines.append("  faulty robots detected: " + ", ".join(
            f"{r['detected']}/{r['q']}" for r in rows))
    return lines


def _plot(ctx: Context, rows: list[dict[str, Any]], res: list[dict[str, Any]], fdi: bool,
          fault: str) -> None:
    plt = pyplot()
    first = rows[0]
    rec = load(ctx.out / "runs" / f"seed{first['seed']}")
    faulty = [int(x) for x in first["faulty"].split()]
    speed = np.linalg.norm(rec.v, axis=2)
    step = max(1, rec.t.size // 1500)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1.3]})
    for i in range(rec.n):
        style = {"ls": "--", "lw": 1.6} if i in faulty else {"ls": "-", "lw": 0.9}
        ax.plot(rec.t[::step], speed[::step, i], label=f"robot {i} ({fault})"
                if i in faulty else None, **style)
    for a in (ax, ax2):
        a.axvline(ONSET_S, color="k", lw=0.7, ls=":")
    ax.set_ylabel("speed |v_i| (m/s)")
    which = "with" if fdi else "without"
    ax.set_title(f"{'Fig. 4' if fdi else 'Fig. 3'}: velocities {which} FDI (seed "
                 f"{first['seed']}, {first['backend']}); two robots {fault} at "
                 f"{ONSET_S:g} s", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    for r in res:
        t, s = r["spread"]
        ax2.plot(t, s, lw=0.8, alpha=0.7)
    ax2.axhline(1.0, color="k", lw=0.7, ls="--")
    ax2.set_yscale("symlog", linthresh=0.1)
    ax2.set_ylabel("healthy spread (m/s)")
    ax2.set_xlabel("time (s)")
    note(ax2, f"all {len(res)} runs; dashed: 1 m/s")
    ctx.figure(save(fig, ctx.out / f"{ctx.name}.png"))

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    keys = [("min_healthy_distance_m", "healthy-healthy"),
            ("min_faulty_distance_m", "healthy-faulty, after onset")]
    if fdi:
        keys.append(("min_faulty_distance_after_own_alarm_m", "healthy-faulty, after own alarm"))
    for i, (key, label) in enumerate(keys):
        vals = np.array([r[key] for r in rows], dtype=float)
        x = np.full(vals.size, float(i))
        ax.plot(x + np.linspace(-0.15, 0.15, vals.size), vals, "o", ms=4, alpha=0.6,
                color=f"C{i}")
        ok = vals[np.isfinite(vals)]
        if ok.size:
            m, sd = float(ok.mean()), float(ok.std(ddof=1)) if ok.size > 1 else 0.0
            errorbars(ax, np.array([float(i)]), np.array([m]), np.array([m - sd]),
                      np.array([m + sd]), "proposed", 0.3, label=label)
    ax.axhline(6.0, color="C3", lw=0.8, ls="--")
    ax.set_xticks(range(len(keys)))
    ax.set_xticklabels([k[1] for k in keys], fontsize=8)
    ax.set_ylabel("closest approach (m); dashed: r_d = 6 m")
    ax.set_title("closest approaches (runs; mean +- sd)", fontsize=10)
    rec_s = np.array([np.nan if r["spread_recovery_s"] is None else r["spread_recovery_s"]
                      for r in rows])
    seeds = [r["seed"] for r in rows]
    ax2.bar(range(len(rows)), np.nan_to_num(rec_s, nan=DURATION_S - ONSET_S),
            color=["C0" if np.isfinite(x) else "0.7" for x in rec_s])
    ax2.set_xticks(range(len(rows)))
    ax2.set_xticklabels([str(s) for s in seeds], fontsize=8)
    ax2.set_xlabel("seed (grey: still above 1 m/s at the end)")
    ax2.set_ylabel("s after onset until spread < 1 m/s for good")
    ax2.set_title("spread recovery", fontsize=10)
    ctx.figure(save(fig, ctx.out / f"{ctx.name}_safety.png"))


def fig3(ctx: Context) -> None:
    _run(ctx, fdi=False)


def fig4(ctx: Context) -> None:
    _run(ctx, fdi=True)


EXPERIMENTS = [
    Experiment("fig3", "Fig. 3: two robots stop in a formed flock, no FDI: velocities, "
               "closest approaches, spread recovery.", fig3, runs=10,
               backends=("sim", "emulator")),
    Experiment("fig4", "Fig. 4: the same with FDI (detection and isolation).", fig4,
               runs=10, backends=("sim", "emulator")),
]
