"""The sweeps the paper lacks: ``plr-sweep`` and ``noise-sweep``.

``plr-sweep``: the paper's central claim is that choosing packet or sensor detection by
the estimated PLR (§3.3) covers perfect and imperfect communication; it never shows it.
For each loss rate 0, 0.1, ..., 0.9 of a Bernoulli and of a Gilbert-Elliott channel
(bursts of mean length ``GE_BURST`` packets, no loss in the good state, all in the bad
one), a fault-free flock is warmed up to 12 s under that loss (the PLR estimators learn
it), snapshotted, and from the snapshot the robot nearest the centre gets the fault, once
per method: ``packet`` and ``sensor`` (every link in that mode) and ``adaptive`` (the
scheme), at the shipped thresholds. Measured per run: detected within 4 s, detection
time, false alarms (alarms by healthy robots on healthy robots). The report says, loss
rate by loss rate, whether adaptive detection is at least as good as the better fixed
mode.

``noise-sweep``: sensor mode's detection of a 3 m/s^2 bias (mean evaluation) and of a
random 5 m/s^2 fault (energy) against the range and bearing noise scaled by 1, 0.5,
0.2, 0.1 (``bench/sensor_floor.py``'s table as a figure): per scale the threshold
``fdi calibrate`` would set (1.25 x the sup of the healthy J_s on 8-s fault-free
continuations of the same seeds), and when the fault's J_s first exceeds it.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.campaign import faulty_robot, warm_start
from fdi.core.faults import parse_fault
from fdi.experiments import Context, Experiment
from fdi.experiments.detection import Board
from fdi.experiments.plots import (
    errorbars,
    mean_sd_series,
    method_offsets,
    note,
    pyplot,
    rate_series,
    save,
)
from fdi.experiments.results import wilson
from fdi.scenario import RunConfig
from fdi.sim import Simulator

PLR_METHODS = ("packet", "sensor", "adaptive")
PLR_VALUES = tuple(round(0.1 * i, 1) for i in range(10))
GE_BURST = 10.0  # mean bad-state burst, packets
ONSET_S = 12.0
HORIZON_S = 4.0


def loss_spec(model: str, rate: float) -> tuple[str, ...]:
    """The loss specs of a mean loss ``rate`` under ``model`` (bernoulli | ge)."""
    if rate <= 0:
        return ()
    if model == "bernoulli":
        return (f"bernoulli:{rate:g}",)
    if model == "ge":
        p_bg = 1.0 / GE_BURST
        p_gb = rate * p_bg / (1.0 - rate)
        if not 0 < p_gb <= 1:
            raise ValueError(f"no Gilbert-Elliott channel with mean loss {rate} and bursts "
                             f"of {GE_BURST:g}")
        return (f"ge:{p_gb:.6g},{p_bg:.6g},0,1",)
    raise ValueError(f"unknown loss model {model!r}")


@dataclass(frozen=True)
class PLRTask:
    seed: int
    model: str
    rate: float
    fault: str


def plr_task(task: PLRTask) -> list[dict[str, Any]]:
    loss = loss_spec(task.model, task.rate)
    snap, prefix = warm_start(task.seed, "line", loss=loss, onset_s=ONSET_S,
                              base=RunConfig(duration=ONSET_S + HORIZON_S + 1.0))
    robot = faulty_robot(snap)
    rows = []
    for method in PLR_METHODS:
        sim = copy.deepcopy(snap)
        prm = sim.agents.params
        sim.agents.params = dataclasses.replace(prm, fdi=dataclasses.replace(
            prm.fdi, detect=method))
        onset = sim.world.t
        sim.world.inject(parse_fault(f"{robot}:{task.fault}@{onset:.6f}"))
        board = Board(sim.config.n, [robot], None)
        sensor_ticks = link_ticks = 0
        t0 = time.perf_counter()
        while sim.world.t < onset + HORIZON_S - 1e-9:
            t = sim.world.t
            sim.step()
            out = sim.last
            assert out is not None
            if out.alarms.shape[0]:
                board.see(t, out.alarms[:, 0], out.alarms[:, 1], None,
                          np.ones(out.alarms.shape[0], dtype=bool))
            healthy = out.links.owner != robot
            sensor_ticks += int((out.links.mode[healthy] == 1).sum())
            link_ticks += int(healthy.sum())
        row = board.row(onset, 1)
        rows.append({
            "experiment": "plr-sweep", "method": method, "seed": task.seed, "n": sim.config.n,
            "q": 1, "loss": ",".join(loss) or "none", "value": task.rate,
            "model": task.model, "fault": task.fault, "wall_s": time.perf_counter() - t0,
            "sensor_share": sensor_ticks / link_ticks if link_ticks else None,
            "prefix_false_alarms": prefix,
            **{k: row[k] for k in ("detected", "detection_time_s", "false_alarms",
                                   "false_robots", "correct_detection_rate")}})
    return rows


def plr_sweep(ctx: Context) -> None:
    fault = ctx.fault or "stop"
    rates = [float(v) for v in ctx.pick(PLR_VALUES)]
    if any(not 0 <= r < 1 for r in rates):
        raise ValueError("plr-sweep loss rates must be in [0, 1)")
    tasks = [PLRTask(ctx.seed + i, model, r, fault)
             for model in ("bernoulli", "ge") for r in rates for i in range(ctx.runs)]
    rows = [r for part in ctx.map("runs", plr_task, tasks) for r in part]
    ctx.write_rows(rows, ("model", "fault", "false_robots", "sensor_share",
                          "prefix_false_alarms"))
    verdict = plr_verdict(rows)
    ctx.meta.update(fault=fault, onset_s=ONSET_S, horizon_s=HORIZON_S,
                    ge_burst_packets=GE_BURST, verdict=verdict)
    ctx.meta["report"] = verdict["lines"]
    _plot_plr(ctx, rows, fault)


def _stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
    det = sum(r["detected"] for r in rs)
    fa = sum(r["false_alarms"] > 0 for r in rs)
    times = [r["detection_time_s"] for r in rs if r["detection_time_s"] is not None]
    return {"runs": len(rs), "detected": det, "detection_rate": det / len(rs),
            "detection_ci": wilson(det, len(rs))[1:], "runs_with_false_alarm": fa,
            "false_alarm_rate": fa / len(rs),
            "mean_time_s": float(np.mean(times)) if times else None}


def plr_verdict(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per loss model and rate: is ``adaptive`` at least as good as the better of
    ``packet`` and ``sensor``? "Better" ranks by detection rate, then by fewer runs with a
    false alarm, then by the mean detection time; "at least as good" means a detection
    rate no lower, no more runs with a false alarm, and (with the same rate) a mean time
    within one window slide (10 ms) of it."""
    table: dict[str, Any] = {}
    lines = []
    every = True
    for model in ("bernoulli", "ge"):
        for rate in sorted({r["value"] for r in rows if r["model"] == model}):
            st = {m: _stats([r for r in rows if r["model"] == model and r["value"] == rate
                             and r["method"] == m]) for m in PLR_METHODS}

            def rank(m: str, st: dict[str, Any] = st) -> tuple[float, float, float]:
                s = st[m]
                return (-s["detection_rate"], s["false_alarm_rate"],
                        s["mean_time_s"] if s["mean_time_s"] is not None else 1e9)

            best = min(("packet", "sensor"), key=rank)
            a, b = st["adaptive"], st[best]
            ok = (a["detection_rate"] >= b["detection_rate"]
                  and a["false_alarm_rate"] <= b["false_alarm_rate"]
                  and (a["detection_rate"] > b["detection_rate"] or b["mean_time_s"] is None
                       or (a["mean_time_s"] is not None
                           and a["mean_time_s"] <= b["mean_time_s"] + 0.01)))
            every &= ok
            table.setdefault(model, {})[str(rate)] = {"better_fixed": best, "ok": ok, **st}

            def fmt(s: dict[str, Any]) -> str:
                t = "-" if s["mean_time_s"] is None else f"{s['mean_time_s']:.2f}s"
                return (f"{s['detected']}/{s['runs']} {t} FA {s['runs_with_false_alarm']}")

            lines.append(f"  {model:<9} loss {rate:.1f}: packet {fmt(st['packet']):<17} "
                         f"sensor {fmt(st['sensor']):<17} adaptive "
                         f"{fmt(st['adaptive']):<17} -> {'yes' if ok else 'NO'} "
                         f"(vs {best})")
    head = ("plr-sweep: adaptive detection is at least as good as the better fixed mode at "
            f"every loss rate: {'YES' if every else 'NO'} (detected/runs, mean time, runs "
            "with a false alarm)")
    return {"all": every, "table": table, "lines": [head, *lines]}


def _plot_plr(ctx: Context, rows: list[dict[str, Any]], fault: str) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    off = method_offsets(PLR_METHODS, 0.012)
    for i, model in enumerate(("bernoulli", "ge")):
        rs = [r for r in rows if r["model"] == model]
        for m in PLR_METHODS:
            x, p, lo, hi = rate_series(rs, m, lambda r: (r["detected"], 1))
            errorbars(axes[i, 0], x, p, lo, hi, m, off[m])
            x, p, lo, hi = rate_series(rs, m, lambda r: (int(r["false_alarms"] > 0), 1))
            errorbars(axes[i, 1], x, p, lo, hi, m, off[m])
            x, mu, sd, _ = mean_sd_series(rs, m, lambda r: r["detection_time_s"])
            errorbars(axes[i, 2], x, mu, mu - sd, mu + sd, m, off[m])
        name = "Bernoulli" if model == "bernoulli" else f"Gilbert-Elliott (bursts {GE_BURST:g})"
        axes[i, 0].set_ylabel(f"{name}\ndetected within {HORIZON_S:g} s")
        axes[i, 1].set_ylabel("runs with a false alarm")
        axes[i, 2].set_ylabel("detection time (s)")
        for a in axes[i, :2]:
            a.set_ylim(-0.03, 1.03)
        axes[i, 2].set_yscale("log")
    for a in axes[1]:
        a.set_xlabel("mean packet-loss rate")
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("detection rate (Wilson 95 %)", fontsize=10)
    axes[0, 1].set_title("false-alarm rate (Wilson 95 %)", fontsize=10)
    axes[0, 2].set_title("detection time (mean +- sd)", fontsize=10)
    note(axes[1, 0], f"fault {fault} at {ONSET_S:g} s on the central robot; shipped "
                     "thresholds; PLR threshold m = 0.3")
    ctx.figure(save(fig, ctx.out / "plr_sweep.png"))


# ------------------------------------------------------------------------- noise-sweep

NOISE_SCALES = (1.0, 0.5, 0.2, 0.1)
FLOOR_FAULTS = (("bias=3,0", "mean"), ("random=5", "energy"))
FAULT_FREE_S = 8.0
FLOOR_HORIZON_S = 3.5
FLOOR_LIMIT_S = 3.0
FLOOR_MARGIN = 1.25


def _sensor_j(sim: Simulator, seconds: float, faulty: int | None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Step ``seconds``; (t, J_s) of the links a healthy robot watches on the faulty robot
    (``faulty`` given) or of every link between healthy robots (None)."""
    ts, js = [], []
    end = sim.world.t + seconds
    while sim.world.t < end - 1e-9:
        t = sim.world.t
        sim.step()
        out = sim.last
        assert out is not None
        if out.alarms.shape[0]:
            raise RuntimeError("an alarm with the threshold off: misconfigured")
        lk = out.links
        if faulty is None:
            sel = lk.j_sensor >= 0
        else:
            sel = (lk.j_sensor >= 0) & (lk.nbr == faulty) & (lk.owner != faulty)
        ts.append(np.full(int(sel.sum()), t))
        js.append(lk.j_sensor[sel])
    return np.concatenate(ts), np.concatenate(js)


def sensor_floor_job(args: tuple[float, int]) -> dict[str, Any]:
    """One (noise scale, seed): fault-free J_s of every healthy link for 8 s, and the
    faulty robot's J_s for 3.5 s after each fault of ``FLOOR_FAULTS``, all in sensor mode
    with the thresholds off."""
    scale, seed = args
    base = RunConfig()
    noise = dataclasses.replace(base.noise, range_sigma=base.noise.range_sigma * scale,
                                bearing_sigma_deg=base.noise.bearing_sigma_deg * scale)
    out: dict[str, Any] = {"scale": scale, "seed": seed}
    for fault, evaluation in FLOOR_FAULTS:
        det = dataclasses.replace(base.detection, detect="sensor", evaluation=evaluation,
                                  threshold_packet=1e9, threshold_sensor=1e9)
        cfg = dataclasses.replace(base, noise=noise, detection=det)
        snap, _ = warm_start(seed, "line", base=cfg)
        robot = faulty_robot(snap)
        sim = copy.deepcopy(snap)
        _, j_free = _sensor_j(sim, FAULT_FREE_S, None)
        sim = copy.deepcopy(snap)
        onset = sim.world.t
        sim.world.inject(parse_fault(f"{robot}:{fault}@{onset:.6f}"))
        t_f, j_f = _sensor_j(sim, FLOOR_HORIZON_S, robot)
        out[fault] = {"evaluation": evaluation, "robot": robot, "healthy_j": j_free,
                      "fault_t": t_f - onset, "fault_j": j_f}
    return out


def summarise_floor(jobs: list[dict[str, Any]], scales: list[float]) -> list[dict[str, Any]]:
    """Per scale and fault: healthy J_s percentiles, the threshold (1.25 x sup), the
    fault's J_s, and each seed's first time above the threshold."""
    rows = []
    for scale in scales:
        mine = [j for j in jobs if j["scale"] == scale]
        for fault, evaluation in FLOOR_FAULTS:
            healthy = np.concatenate([np.asarray(j[fault]["healthy_j"]) for j in mine])
            th = FLOOR_MARGIN * float(healthy.max())
            times, medians = [], []
            for j in mine:
                t = np.asarray(j[fault]["fault_t"])
                v = np.asarray(j[fault]["fault_j"])
                over = t[v > th]
                times.append(float(over.min()) if over.size else None)
                late = v[t >= 2.0]
                medians.append(float(np.median(late)) if late.size else float("nan"))
            rows.append({
                "scale": scale, "fault": fault, "evaluation": evaluation,
                "healthy_p50": float(np.percentile(healthy, 50)),
                "healthy_p99": float(np.percentile(healthy, 99)),
                "healthy_p999": float(np.percentile(healthy, 99.9)),
                "healthy_max": float(healthy.max()), "threshold": th,
                "fault_median_after_2s": float(np.nanmedian(medians)),
                "detection_times_s": times, "seeds": [j["seed"] for j in mine],
                "detected_within_limit": sum(1 for x in times
                                             if x is not None and x < FLOOR_LIMIT_S),
            })
    return rows


def noise_sweep(ctx: Context) -> None:
    scales = [float(v) for v in ctx.pick(NOISE_SCALES)]
    if any(s <= 0 for s in scales):
        raise ValueError("noise-sweep scales must be > 0")
    work = [(s, ctx.seed + i) for s in scales for i in range(ctx.runs)]
    jobs = ctx.map("runs", sensor_floor_job, work)
    table = summarise_floor(jobs, scales)
    base = RunConfig().noise
    rows = []
    for t in table:
        for seed, x in zip(t["seeds"], t["detection_times_s"], strict=True):
            ok = x is not None and x < FLOOR_LIMIT_S
            rows.append({
                "experiment": "noise-sweep", "method": f"sensor-{t['evaluation']}",
                "seed": seed, "n": 10, "q": 1, "loss": "none", "value": t["scale"],
                "detected": int(ok), "detection_time_s": x if ok else None,
                "false_alarms": 0, "correct_detection_rate": float(ok), "wall_s": None,
                "fault": t["fault"], "bearing_sigma_deg": base.bearing_sigma_deg * t["scale"],
                "range_sigma_m": base.range_sigma * t["scale"], "threshold": t["threshold"],
                "healthy_p50": t["healthy_p50"], "healthy_max": t["healthy_max"],
                "fault_median_after_2s": t["fault_median_after_2s"]})
    ctx.write_rows(rows, ("fault", "bearing_sigma_deg", "range_sigma_m", "threshold",
                          "healthy_p50", "healthy_max", "fault_median_after_2s"))
    ctx.meta["table"] = table
    ctx.meta["report"] = [
        f"noise-sweep: {t['fault']:<9} ({t['evaluation']}) at "
        f"{base.bearing_sigma_deg * t['scale']:.3g} deg: healthy J_s p50 "
        f"{t['healthy_p50']:.2f} max {t['healthy_max']:.2f}, J_th "
        f"{t['threshold']:.2f}, fault J_s {t['fault_median_after_2s']:.2f}; detected < "
        f"{FLOOR_LIMIT_S:g} s in {t['detected_within_limit']}/{len(t['seeds'])}"
        for t in table]
    _plot_noise(ctx, table, base.bearing_sigma_deg)


def _plot_noise(ctx: Context, table: list[dict[str, Any]], bearing0: float) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for i, (fault, evaluation) in enumerate(FLOOR_FAULTS):
        ts = [t for t in table if t["fault"] == fault]
        x = np.array([bearing0 * t["scale"] for t in ts])
        ax = axes[i]
        ax.plot(x, [t["healthy_p50"] for t in ts], "o-", color="C0", label="healthy J_s p50")
        ax.plot(x, [t["healthy_max"] for t in ts], "s--", color="C0", label="healthy J_s max")
        ax.plot(x, [t["threshold"] for t in ts], "k:", label="J_th (1.25 x sup)")
        ax.plot(x, [t["fault_median_after_2s"] for t in ts], "^-", color="C3",
                label=f"{fault} J_s (median, 2-3.5 s)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("bearing noise sigma (deg); range sigma scaled alike")
        ax.set_ylabel(f"sensor-mode J ({evaluation}, m/s^2)")
        ax.set_title(f"{fault}: floor against fault", fontsize=10)
        ax.legend(fontsize=7)
        p, lo, hi = zip(*[wilson(t["detected_within_limit"], len(t["seeds"])) for t in ts],
                        strict=True)
        errorbars(axes[2], x * (1.04 if i else 0.96), np.array(p), np.array(lo),
                  np.array(hi), "sensor" if i else "packet", label=f"{fault} ({evaluation})")
    axes[2].set_xscale("log")
    axes[2].set_ylim(-0.03, 1.03)
    axes[2].set_xlabel("bearing noise sigma (deg)")
    axes[2].set_ylabel(f"detected within {FLOOR_LIMIT_S:g} s (Wilson 95 %)")
    axes[2].set_title("sensor-mode detection", fontsize=10)
    axes[2].legend(fontsize=8)
    ctx.figure(save(fig, ctx.out / "noise_sweep.png"))


EXPERIMENTS = [
    Experiment("plr-sweep", "Packet-only, sensor-only and adaptive detection against "
               "Bernoulli and Gilbert-Elliott loss 0..0.9: detection rate, false alarms, "
               "detection time; says whether adaptive is at least as good as the better "
               "fixed mode.", plr_sweep, runs=10),
    Experiment("noise-sweep", "Sensor mode's detection of a 3 m/s^2 bias and a random "
               "5 m/s^2 fault against range and bearing noise (scales 1, 0.5, 0.2, 0.1).",
               noise_sweep, runs=3),
]
