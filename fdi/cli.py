"""The ``fdi`` command line."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from fdi.core.faults import FaultSpecError, parse_fault
from fdi.core.sensing import NoiseParams
from fdi.runtime import tune_allocator
from fdi.scenario import RunConfig, ScenarioError, apply_overrides, load_scenario

app = typer.Typer(
    help=(
        "Distributed fault detection and isolation for flocking robots with imperfect "
        "communication (Olfati-Saber flocking; paper 2014). `fdi run` runs the "
        "multi-process Zenoh emulator (router, world, netem relay, one process per robot); "
        "`fdi sim` the same world, agents and radio in one process; `fdi plot` draws a "
        "run's figures; `fdi calibrate` derives detection thresholds. The processes can "
        "also be started by hand: `fdi router`, `fdi world`, `fdi netem`, `fdi agent`."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _process_setup() -> None:
    # Every command: keep numpy's per-tick temporaries off the page-fault path.
    tune_allocator()


VARIANT_NAMES = ("line", "line + bernoulli:0.5", "circle:100", "circle:100 + bernoulli:0.5")


def fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


BUILTIN_SCENARIOS = Path(__file__).parent / "data" / "scenarios"


def scenario_path(scenario: str) -> Path:
    """A built-in scenario's file (``paper``), or the path given."""
    builtin = BUILTIN_SCENARIOS / f"{scenario}.toml"
    if "/" not in scenario and not scenario.endswith(".toml") and builtin.exists():
        return builtin
    path = Path(scenario)
    if not path.is_file():
        names = sorted(p.stem for p in BUILTIN_SCENARIOS.glob("*.toml"))
        raise ScenarioError(f"--scenario {scenario!r} is neither a built-in scenario "
                            f"({', '.join(names)}) nor a file")
    return path


def build_config(
    scenario: str | Path | None, n: int | None, seed: int | None, duration: float | None,
    dt: float | None, leader: str | None, fault: list[str] | None, no_noise: bool,
    loss: list[str] | None = None, detect: str | None = None, no_fdi: bool = False,
    thresholds: Path | None = None, evaluation: str | None = None,
    late: float | None = None,
) -> RunConfig:
    """Scenario file (if any) under the command-line flags."""
    try:
        base = load_scenario(scenario_path(str(scenario))) if scenario else RunConfig()
        faults = None
        if fault:
            faults = [parse_fault(s) for s in fault]
        cfg = apply_overrides(base, n=n, seed=seed, duration=duration, dt=dt,
                              leader=leader, faults=faults,
                              loss=tuple(loss) if loss else None,
                              thresholds=str(thresholds) if thresholds else None,
                              late=late)
        if no_noise:
            cfg = apply_overrides(cfg, noise=NoiseParams.zero())
        det = cfg.detection
        det = dataclasses.replace(
            det, detect=detect or det.detect, evaluation=evaluation or det.evaluation,
            enabled=det.enabled and not no_fdi)
        cfg = apply_overrides(cfg, detection=det)
        cfg.agent_params()  # thresholds resolve now, so a bad file fails before the run
        return cfg
    except (ScenarioError, FaultSpecError, ValueError) as exc:
        fail(str(exc))
        raise  # unreachable: fail() exits


def print_summary(summary: dict, out: Path) -> None:
    def fmt(x: object, unit: str = "") -> str:
        return "n/a" if x is None else (f"{x:.3f}{unit}" if isinstance(x, float) else str(x))

    typer.echo(f"run written to {out}")
    typer.echo(f"  robots {summary['n']}, seed {summary['seed']}, {summary['duration_s']:g} s, "
               f"{fmt(summary.get('steps_per_s'))} steps/s")
    typer.echo(f"  flocked at            {fmt(summary.get('flocked_at_s'), ' s')}")
    typer.echo(f"  final velocity spread {fmt(summary['final_velocity_spread_mps'], ' m/s')}")
    typer.echo(f"  final mean speed      {fmt(summary['final_mean_speed_mps'], ' m/s')}")
    typer.echo(f"  mean n-n distance     {fmt(summary['final_mean_nn_distance_m'], ' m')}")
    typer.echo(f"  min distance (>5 s)   {fmt(summary['min_pair_distance_after_5s_m'], ' m')}")
    for f in summary.get("faults", []):
        det = (f"detected after {f['detection_time_s']:.2f} s by {f['detected_by']}"
               if f.get("detected") else "NOT detected")
        typer.echo(f"  fault {f['spec']:<18} {det}")
    fa = summary.get("false_alarms")
    if fa is not None:
        typer.echo(f"  false alarms          {len(fa)}")
    mf = summary.get("mode_fraction") or {}
    if mf.get("packet") is not None:
        typer.echo(f"  link-ticks by mode    packet {mf['packet']:.1%}, sensor {mf['sensor']:.1%}")


def print_story(out: Path) -> None:
    """The run's closing lines (``fdi.story``): what was detected, by whom, how fast,
    and when the links switched mode."""
    from fdi.story import closing_lines

    for line in closing_lines(out):
        typer.echo(f"  {line}")


ScenarioOpt = Annotated[str | None, typer.Option(
    "--scenario", help="A built-in scenario by name (paper: a formed flock, two faulty "
    "robots, then a loss step that moves links to sensor mode) or a TOML file with any "
    "of the run options; flags override it.")]
NOpt = Annotated[int | None, typer.Option("--n", min=1, help="Number of robots (default 10).")]
SeedOpt = Annotated[int | None, typer.Option(
    "--seed", help="Seed of every random draw (start, noise, faults) (default 0).")]
DurOpt = Annotated[float | None, typer.Option(
    "--duration", help="Simulated seconds (default 30).")]
DtOpt = Annotated[float | None, typer.Option("--dt", help="Sample time T in s (default 0.01).")]
LeaderOpt = Annotated[str | None, typer.Option(
    "--leader", help="Leader path: line, circle:RADIUS or zigzag:AMPLITUDE,PERIOD "
    "(default line).")]
FaultOpt = Annotated[list[str] | None, typer.Option(
    "--fault", help="Actuator fault ROBOT:KIND[=ARGS]@ONSET_S, repeatable; KIND is stop, "
    "stuck, bias=AX,AY, scale=K or random=SIGMA. E.g. 3:stop@0.75, 7:bias=3,0@2.")]
NoNoiseOpt = Annotated[bool, typer.Option(
    "--no-noise", help="Perfect sensors (the paper's noise-free setting).")]
LossOpt = Annotated[list[str] | None, typer.Option(
    "--loss", help="Packet loss MODEL[:ARGS][@START_S], repeatable; a later entry takes "
    "over at its start time. MODEL: none, bernoulli:P, ge:P_GB,P_BG[,LOSS_GOOD,LOSS_BAD] "
    "(Gilbert-Elliott), distance:P0,P1[,EXP[,R]]. E.g. --loss bernoulli:0.7@3.")]
DetectOpt = Annotated[str | None, typer.Option(
    "--detect", help="Detection mode per link: adaptive (by estimated PLR, default), or "
    "packet / sensor forced.")]
NoFdiOpt = Annotated[bool, typer.Option(
    "--no-fdi", help="Turn detection and isolation off (the paper's Fig. 3).")]
ThresholdsOpt = Annotated[Path | None, typer.Option(
    "--thresholds", help="Thresholds file from `fdi calibrate` (default: the calibrated "
    "file shipped with fdi).", exists=True, dir_okay=False)]
EvalOpt = Annotated[str | None, typer.Option(
    "--evaluation", help="Residual evaluation: combined (default: alarm when the windowed "
    "mean vector or the eq. 9 energy exceeds its threshold), mean, or "
    "energy (eq. 9 as printed).")]

LateOpt = Annotated[float | None, typer.Option(
    "--late", help="Probability P that a robot's command misses its tick (seeded per "
    "robot and tick); the actuator then holds its last command (default 0).")]


@app.command()
def sim(
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")] = Path("runs/sim"),
    scenario: ScenarioOpt = None,
    n: NOpt = None,
    seed: SeedOpt = None,
    duration: DurOpt = None,
    dt: DtOpt = None,
    leader: LeaderOpt = None,
    fault: FaultOpt = None,
    no_noise: NoNoiseOpt = False,
    loss: LossOpt = None,
    detect: DetectOpt = None,
    no_fdi: NoFdiOpt = False,
    thresholds: ThresholdsOpt = None,
    evaluation: EvalOpt = None,
    late: LateOpt = None,
    plots: Annotated[bool, typer.Option(help="Draw the figures into the run directory.")] = True,
) -> None:
    """Run the in-process simulator: a world, every robot's agent and the lossy radio in
    lock-step, with fault detection and isolation on every robot."""
    from fdi.sim import Simulator

    cfg = build_config(scenario, n, seed, duration, dt, leader, fault, no_noise, loss,
                       detect, no_fdi, thresholds, evaluation, late)
    try:
        simulator = Simulator(cfg)
    except (ValueError, FaultSpecError) as exc:
        fail(str(exc))
    show = sys.stderr.isatty() and cfg.ticks >= 500
    if show:
        with typer.progressbar(length=cfg.ticks, label="simulating", file=sys.stderr) as bar:
            last = [0]

            def progress(k: int, total: int) -> None:
                if k - last[0] >= 50 or k == total:
                    bar.update(k - last[0])
                    last[0] = k

            summary = simulator.run(out, progress=progress)
    else:
        summary = simulator.run(out)
    if plots:
        from fdi.plot import plot_run

        plot_run(out)
    print_summary(summary, out)
    print_story(out)


@app.command()
def plot(
    run_dir: Annotated[Path, typer.Argument(help="A run directory.", exists=True,
                                            file_okay=False)],
    compare: Annotated[Path | None, typer.Option(
        "--compare", help="A run of the same scenario without FDI (--no-fdi): also draw "
        "compare.png, both runs' velocities side by side (the paper's Figs. 3-4).",
        exists=True, file_okay=False)] = None,
) -> None:
    """Draw a run's figures: velocities (Figs. 3-4), trajectories, the detection
    timeline, links by mode, PLR estimate vs true loss, and the residuals."""
    from fdi.plot import plot_compare, plot_run

    try:
        paths = plot_run(run_dir)
        if compare is not None:
            paths.append(plot_compare(run_dir, compare, run_dir / "compare.png"))
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    for p in paths:
        typer.echo(str(p))


@app.command()
def show(run_dir: Annotated[Path, typer.Argument(help="A run directory.", exists=True,
                                                 file_okay=False)]) -> None:
    """Print a run's summary.json."""
    path = run_dir / "summary.json"
    if not path.exists():
        fail(f"{run_dir} has no summary.json (the run did not finish)")
    typer.echo(json.dumps(json.loads(path.read_text()), indent=2))


@app.command()
def calibrate(
    out: Annotated[Path, typer.Option("--out", help="Thresholds file to write (JSON).")] = Path(
        "thresholds.json"),
    runs: Annotated[int, typer.Option("--runs", min=1, help=(
        "Fault-free calibration seeds per condition (conditions: leader line / circle:100, "
        "no loss / 50 % Bernoulli)."))] = 10,
    held_out: Annotated[int, typer.Option("--held-out", min=0, help=(
        "Further fault-free seeds per condition on which the new thresholds are "
        "checked: the runs in which a window of either bank exceeds them, on any link "
        "in any mode and without the sensor-mode stand-down (an upper bound on the runs "
        "with a false alarm)."))] = 10,
    duration: DurOpt = None,
    margin: Annotated[float, typer.Option("--margin", min=1.0, help=(
        "J_th = margin x sup of the fault-free evaluations (eq. 10)."))] = 1.25,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Parallel runs.")] = 2,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help=(
        "tcp://HOST:PORT of a Dask distributed scheduler to run on instead of --jobs "
        "local processes (pip install 'fdi\\[dask]')."))] = None,
    scenario: ScenarioOpt = None,
    n: NOpt = None,
    no_noise: NoNoiseOpt = False,
) -> None:
    """Derive detection thresholds from fault-free runs under the configured noise, and
    count the held-out runs that exceed them (an upper bound on the runs with a false
    alarm, see --held-out)."""
    from fdi.calibrate import calibrate as run_calibration
    from fdi.record import write_json

    cfg = build_config(scenario, n, None, duration, None, None, None, no_noise)
    total = len(VARIANT_NAMES) * (runs + held_out)
    with typer.progressbar(length=total, label="calibrating", file=sys.stderr) as bar:
        last = [0]

        def progress(i: int, n_total: int) -> None:
            bar.update(i - last[0])
            last[0] = i

        from fdi.executor import make_executor

        try:
            executor = make_executor(jobs, scheduler)
        except RuntimeError as exc:
            fail(str(exc))
        try:
            result = run_calibration(cfg, runs=runs, held_out=held_out, margin=margin,
                                     progress=progress, executor=executor)
        finally:
            executor.close()
    write_json(out, result)
    typer.echo(f"thresholds written to {out} (margin {margin:g})")
    for ev, modes in result["thresholds"].items():
        fa = result["held_out"]["false_alarms"][ev]
        cells = ", ".join(
            f"{m} J_th {modes[m]:.3f} (held-out runs exceeding it: "
            f"{fa[m]['runs_with_false_alarm']}/{fa[m]['runs']})" for m in modes)
        typer.echo(f"  {ev:<7} {cells}")



@app.command()
def experiment(
    name: Annotated[str, typer.Argument(help=(
        "fig3, fig4 (two faulty robots in a formed flock, without / with FDI), fig5 "
        "(detection time vs n, three methods), fig6 (correct-detection rate vs q), "
        "plr-sweep (packet / sensor / adaptive detection vs Bernoulli and Gilbert-Elliott "
        "loss), noise-sweep (sensor mode vs bearing and range noise)."))],
    out: Annotated[Path, typer.Option("--out", help="Directory for results.csv, the "
                                      "figures and experiment.json.")],
    runs: Annotated[int | None, typer.Option("--runs", min=1, help=(
        "Runs per swept value (default: the paper's count, e.g. fig5 20, fig6 50)."))] = None,
    seed: Annotated[int, typer.Option("--seed", help="Base seed: run i uses seed + i; "
                                      "the same seeds give the same CSV.")] = 0,
    values: Annotated[str | None, typer.Option("--values", help=(
        "Comma-separated values of the swept variable to run (n for fig5, q for fig6, "
        "the loss rate for plr-sweep, the noise scale for noise-sweep)."))] = None,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Local worker processes.")] = 1,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help=(
        "tcp://HOST:PORT of a Dask distributed scheduler to run the tasks on instead "
        "(pip install 'fdi\\[dask]')."))] = None,
    backend: Annotated[str, typer.Option("--backend", help=(
        "sim (in-process, default) or emulator (the multi-process Zenoh emulator, one "
        "run at a time; fig3 and fig4 only)."))] = "sim",
    fault: Annotated[str | None, typer.Option("--fault", help=(
        "Fault KIND[=ARGS] injected on the faulty robots (fig5, fig6: bias=3,0; fig3, "
        "fig4, plr-sweep: stop)."))] = None,
    loss: LossOpt = None,
    false_alarm_rate: Annotated[float, typer.Option("--false-alarm-rate", help=(
        "fig5, fig6: every method's threshold is set on the same fault-free runs so that "
        "at most this share of them raise an alarm."))] = 0.05,
) -> None:
    """Run one of the paper's experiments (or a sweep it lacks) and write its table and
    figures. Each run is seeded and recorded; the CSV does not depend on --jobs or
    --scheduler."""
    from fdi.executor import make_executor
    from fdi.experiments import ExperimentError, run_experiment

    if scheduler and jobs > 1:
        fail("give --jobs or --scheduler, not both")
    if backend not in ("sim", "emulator"):
        fail("--backend must be sim or emulator")
    if backend == "emulator" and (scheduler or jobs > 1):
        fail("--backend emulator runs one multi-process run at a time, in this process: "
             "drop --jobs / --scheduler")
    vals = None
    if values:
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            fail(f"--values must be comma-separated numbers, got {values!r}")
    try:
        executor = make_executor(jobs, scheduler)
    except RuntimeError as exc:
        fail(str(exc))

    def bar(label: str, total: int):  # type: ignore[no-untyped-def]
        state = {"bar": None, "done": 0}

        def update(done: int, n_total: int) -> None:
            if state["bar"] is None:
                state["bar"] = typer.progressbar(length=n_total, label=f"{name}: {label}",
                                                 file=sys.stderr, show_pos=True)
                state["bar"].__enter__()
            state["bar"].update(done - state["done"])
            state["done"] = done
            if done >= n_total:
                state["bar"].__exit__(None, None, None)

        return update

    try:
        ctx = run_experiment(name, out, executor, runs=runs, seed=seed, values=vals,
                             backend=backend, fault=fault,
                             loss=tuple(loss) if loss else None, alpha=false_alarm_rate,
                             progress=bar, command=" ".join(["fdi", *sys.argv[1:]]))
    except (ExperimentError, ScenarioError, FaultSpecError, ValueError) as exc:
        fail(str(exc))
    finally:
        executor.close()
    for path in ctx.files:
        typer.echo(str(path))
    for line in ctx.meta.get("report", []):
        typer.echo(line)

# ------------------------------------------------------------------ the Zenoh emulator

RunIdOpt = Annotated[str, typer.Option(
    "--run-id", help="Run id: every key lives under fdi/<run-id>/ (several runs can share "
    "a network).")]
ConnectOpt = Annotated[list[str] | None, typer.Option(
    "--connect", help="Zenoh endpoint to connect to, repeatable (default the local router "
    "tcp/127.0.0.1:7447).")]
ListenOpt = Annotated[list[str] | None, typer.Option(
    "--listen", help="Zenoh endpoint to listen on, repeatable.")]
ModeOpt = Annotated[str | None, typer.Option(
    "--mode", help="Zenoh mode: client (default for nodes), peer or router.")]
ZenohConfigOpt = Annotated[Path | None, typer.Option(
    "--zenoh-config", help="Zenoh json5 config file; --connect/--listen/--mode override it.",
    exists=True, dir_okay=False)]
JoinTimeoutOpt = Annotated[float, typer.Option(
    "--join-timeout", help="Seconds to wait for the world (agents, relay) or for every "
    "robot and the relay to join (world); 0 waits forever.")]
StallTimeoutOpt = Annotated[float, typer.Option(
    "--stall-timeout", help="Longest lock-step wait for one message before it is reported "
    "and given up.")]
RealtimeOpt = Annotated[bool, typer.Option(
    "--realtime", help="Tick at wall-clock rate (a late command is a counted deadline miss "
    "and the last one is held) instead of lock-step.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="No progress lines.")]


def _node_options(run_id: str, connect: list[str] | None, listen: list[str] | None,
                  mode: str | None, zenoh_config: Path | None, join_timeout: float,
                  stall_timeout: float, quiet: bool) -> object:
    from fdi.node_base import NodeOptions, zenoh_options
    from fdi.wire import WireError, check_run_id

    try:
        check_run_id(run_id)
    except WireError:
        fail(f"bad --run-id {run_id!r}: 1-64 characters of A-Z a-z 0-9 _ -")
    try:
        zo = zenoh_options(connect, listen, mode, str(zenoh_config) if zenoh_config else None)
    except ValueError as exc:
        fail(str(exc))
    return NodeOptions(run_id=run_id, zenoh=zo, join_timeout=join_timeout,
                       stall_timeout=stall_timeout, quiet=quiet)


def _run_node(fn: object, *args: object, quiet: bool = False,
              summary_out: Path | None = None, **kwargs: object) -> None:
    """Run a node's main, print its counters (or, for a recorder, the run's summary),
    and leave at once: the session is closed by then, and a full interpreter teardown
    after a Zenoh session has run can take over a second (a node must be gone within a
    second of SIGINT/SIGTERM). A recorder whose run did not complete exits 1, and so does
    a world that gave its run up (``failed``: the router or every agent out of reach)."""
    import os

    from fdi.node_base import NodeError

    try:
        res = fn(*args, **kwargs)  # type: ignore[operator]
    except NodeError as exc:
        fail(str(exc))
        return
    code = 0
    if summary_out is not None and isinstance(res, dict):
        if res.get("completed"):
            print_summary(res, summary_out)
        else:
            typer.secho(f"run not completed ({res.get('reason')}); partial record in "
                        f"{summary_out}", fg=typer.colors.YELLOW, err=True)
            code = 130 if res.get("reason") == "interrupted" else 1
    elif isinstance(res, dict) and not quiet:
        typer.echo(json.dumps({k: v for k, v in res.items() if k != "role"}, default=str))
    if isinstance(res, dict) and res.get("failed"):
        typer.secho(f"run given up: {res['failed']}", fg=typer.colors.RED, err=True)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@app.command()
def router(
    run_id: RunIdOpt = "default",
    listen: ListenOpt = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help="Another router to join, repeatable (several hosts: one router "
        "each, connected to each other; e.g. tcp/hostA:7447).")] = None,
    zenoh_config: ZenohConfigOpt = None,
    until_done: Annotated[bool, typer.Option(
        "--until-done", help="Leave once the run is over (the world came and went, and "
        "so did the recorder): a compose project then ends by itself.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """A Zenoh router (listening on tcp/127.0.0.1:7447 unless --listen), for runs whose
    processes are Zenoh clients (the default) or cannot find each other by multicast."""
    from fdi import router as router_mod
    from fdi.node_base import NodeOptions
    from fdi.zenoh_util import ZenohOptions

    zo = ZenohOptions(connect=list(connect or []), listen=list(listen or []),
                      config_file=str(zenoh_config) if zenoh_config else None,
                      multicast=None if zenoh_config else False)
    _run_node(router_mod.main, NodeOptions(run_id=run_id, zenoh=zo, quiet=quiet), quiet=True,
              until_done=until_done)


@app.command()
def world(
    scenario: ScenarioOpt = None,
    n: NOpt = None,
    seed: SeedOpt = None,
    duration: DurOpt = None,
    dt: DtOpt = None,
    leader: LeaderOpt = None,
    fault: FaultOpt = None,
    no_noise: NoNoiseOpt = False,
    loss: LossOpt = None,
    detect: DetectOpt = None,
    no_fdi: NoFdiOpt = False,
    thresholds: ThresholdsOpt = None,
    evaluation: EvalOpt = None,
    late: LateOpt = None,
    realtime: RealtimeOpt = False,
    no_relay: Annotated[bool, typer.Option(
        "--no-relay", help="Start without waiting for the netem relay.")] = False,
    no_recorder: Annotated[bool, typer.Option(
        "--no-recorder", help="Start without waiting for a recorder (`fdi record`): "
        "nobody records the run.")] = False,
    run_id: RunIdOpt = "default",
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    join_timeout: JoinTimeoutOpt = 0.0,
    stall_timeout: StallTimeoutOpt = 10.0,
    quiet: QuietOpt = False,
) -> None:
    """The world process: ground truth, physics, actuator faults and sensors. It owns the
    run's configuration (these are fdi sim's run options), serves it to the agents, the
    relay and the recorder, waits until all have joined, then runs."""
    from fdi.world import node as world_node

    cfg = build_config(scenario, n, seed, duration, dt, leader, fault, no_noise, loss,
                       detect, no_fdi, thresholds, evaluation, late)
    opts = _node_options(run_id, connect, listen, mode, zenoh_config, join_timeout,
                         stall_timeout, quiet)
    _run_node(world_node.main, cfg, opts, quiet=quiet,
              clock="realtime" if realtime else "lockstep", wait_relay=not no_relay,
              wait_recorder=not no_recorder)


@app.command()
def netem(
    run_id: RunIdOpt = "default",
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    join_timeout: JoinTimeoutOpt = 0.0,
    stall_timeout: StallTimeoutOpt = 10.0,
    quiet: QuietOpt = False,
) -> None:
    """The network-emulator relay: range gate, loss models (the world's --loss), one rx
    batch per robot per tick, per-link delivered/dropped counts on netem/stats."""
    from fdi.netem import node as netem_node

    opts = _node_options(run_id, connect, listen, mode, zenoh_config, join_timeout,
                         stall_timeout, quiet)
    _run_node(netem_node.main, opts, quiet=quiet)


@app.command()
def agent(
    robot: Annotated[int, typer.Option("--id", min=0, help="The robot this process is.")],
    run_id: RunIdOpt = "default",
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    join_timeout: JoinTimeoutOpt = 0.0,
    stall_timeout: StallTimeoutOpt = 10.0,
    quiet: QuietOpt = False,
) -> None:
    """One robot's software: reads only its own sensing and the packets that reach it,
    flocks, detects and isolates faulty neighbours, commands its actuators."""
    from fdi.agent import node as agent_node

    opts = _node_options(run_id, connect, listen, mode, zenoh_config, join_timeout,
                         stall_timeout, quiet)
    _run_node(agent_node.main, robot, opts, quiet=quiet)


@app.command()
def record(
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")] = Path(
        "runs/run"),
    run_id: RunIdOpt = "default",
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    join_timeout: JoinTimeoutOpt = 0.0,
    stall_timeout: StallTimeoutOpt = 10.0,
    plots: Annotated[bool, typer.Option(help="Draw the figures into the run directory.")] = True,
    quiet: QuietOpt = False,
) -> None:
    """The recorder: joins a run like any node (the world waits for it), writes the run
    directory `fdi run --out` writes (params, frames, links, events, summary.json,
    figures) and exits when the run ends (1 if it ended without its end of run)."""
    from fdi import recorder

    opts = _node_options(run_id, connect, listen, mode, zenoh_config, join_timeout,
                         stall_timeout, quiet)
    _run_node(recorder.main, out, opts, quiet=True, plots=plots, summary_out=out)


@app.command()
def run(
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")] = Path("runs/run"),
    scenario: ScenarioOpt = None,
    n: NOpt = None,
    seed: SeedOpt = None,
    duration: DurOpt = None,
    dt: DtOpt = None,
    leader: LeaderOpt = None,
    fault: FaultOpt = None,
    no_noise: NoNoiseOpt = False,
    loss: LossOpt = None,
    detect: DetectOpt = None,
    no_fdi: NoFdiOpt = False,
    thresholds: ThresholdsOpt = None,
    evaluation: EvalOpt = None,
    late: LateOpt = None,
    realtime: RealtimeOpt = False,
    crash: Annotated[list[str] | None, typer.Option(
        "--crash", help="ROBOT@T_S: SIGKILL that robot's agent process when the world "
        "reaches T_S (a crash fault), repeatable.")] = None,
    run_id: RunIdOpt = "default",
    listen: Annotated[str, typer.Option(
        "--listen", help="The router's endpoint.")] = "tcp/127.0.0.1:7447",
    zenoh_config: ZenohConfigOpt = None,
    join_timeout: JoinTimeoutOpt = 120.0,
    stall_timeout: StallTimeoutOpt = 10.0,
    start_method: Annotated[str, typer.Option(
        "--start-method", help="spawn (default: every child a fresh interpreter) or "
        "forkserver (children forked from a clean server process that never holds a "
        "Zenoh session: starts many robots much faster).")] = "spawn",
    secure: Annotated[bool, typer.Option(
        "--secure", help="A bus that admits only who belongs: fresh credentials for every "
        "node (fdi secure init, in a temporary directory), user/password and access "
        "control on the router.")] = False,
    tls: Annotated[bool, typer.Option(
        "--tls", help="With --secure: mutual TLS too (plain TCP off).")] = False,
    secure_dir: Annotated[Path | None, typer.Option(
        "--secure-dir", help="Use this `fdi secure init` directory instead of fresh "
        "credentials (implies --secure).", exists=True, file_okay=False)] = None,
    verbose: Annotated[bool, typer.Option("--verbose", help="Show every child's log.")] = False,
    plots: Annotated[bool, typer.Option(help="Draw the figures into the run directory.")] = True,
) -> None:
    """The multi-process emulator: a Zenoh router, the world, the netem relay and one
    process per robot, recorded like fdi sim (same record, summary and figures)."""
    import tempfile

    from fdi import launcher
    from fdi.secure import SecureDir, SecureError, init

    cfg = build_config(scenario, n, seed, duration, dt, leader, fault, no_noise, loss,
                       detect, no_fdi, thresholds, evaluation, late)
    crashes = []
    for spec in crash or []:
        try:
            r, t = spec.split("@")
            crashes.append((int(r), float(t)))
        except ValueError:
            fail(f"bad --crash {spec!r}: expected ROBOT@T_S, e.g. 3@5")
        if not 0 <= crashes[-1][0] < cfg.n:
            fail(f"--crash {spec!r}: no robot {crashes[-1][0]} in a run of {cfg.n}")
    if start_method not in launcher.START_METHODS:
        fail(f"--start-method must be one of {launcher.START_METHODS}")
    if tls and not secure:
        fail("--tls goes with --secure")
    with tempfile.TemporaryDirectory(prefix="fdi-secure-") as tmp:
        sdir: str | None = None
        try:
            if secure_dir is not None:
                SecureDir(secure_dir).check_robots(cfg.n, run_id)
                sdir = str(secure_dir)
            elif secure:
                init(tmp, cfg.n, tls=tls, run_id=run_id)
                sdir = tmp
        except SecureError as exc:
            fail(str(exc))
        opts = launcher.LaunchOptions(
            run_id=run_id, listen=listen,
            zenoh_config=str(zenoh_config) if zenoh_config else None,
            clock="realtime" if realtime else "lockstep", crash=tuple(crashes),
            join_timeout=join_timeout, stall_timeout=stall_timeout, plots=plots,
            verbose=verbose, start_method=start_method, secure=sdir)
        try:
            summary = launcher.main(cfg, out, opts)
        except launcher.NodeError as exc:
            fail(str(exc))
    if not summary.get("completed"):
        typer.secho(f"run not completed ({summary.get('reason')}); partial record in {out}",
                    fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130 if summary.get("reason") == "interrupted" else 1)
    print_summary(summary, out)
    print_story(out)
    if summary.get("clock") == "realtime":
        misses = summary.get("deadline_misses") or 0
        line = (f"  deadline misses       {misses} "
                f"({100 * (summary.get('deadline_miss_rate') or 0):.3f} %)")
        if misses and summary.get("miss_ticks") is not None:
            line += (f" in {summary['miss_ticks']} ticks, {summary.get('miss_ticks_all')} "
                     f"missed by every robot; at most {summary.get('most_misses_one_robot')}"
                     f" by one robot; first at tick {summary.get('first_miss_tick')}")
        typer.echo(line)
    rej = {k: v for k, v in (summary.get("wire_rejected") or {}).items() if v}
    if rej:
        typer.echo(f"  rejected messages     {rej}")


# ------------------------------------------------------------------ deployment

deploy_app = typer.Typer(help="Deployment files: a Docker compose file for a run.",
                         no_args_is_help=True)
app.add_typer(deploy_app, name="deploy")


@deploy_app.command("compose")
def deploy_compose(
    world_args: Annotated[list[str] | None, typer.Argument(
        help="After --: options of `fdi world` (the run's options: --duration, --seed, "
        "--fault, --loss, --scenario, --realtime, ...).", show_default=False)] = None,
    n: Annotated[int, typer.Option("--n", min=1, help="Number of robots.")] = 10,
    run_id: RunIdOpt = "default",
    runs_dir: Annotated[Path | None, typer.Option(
        "--runs-dir", help="Host directory the recorder writes <run-id>/ into (a bind "
        "mount; default ./runs beside the compose file).")] = None,
    secure: Annotated[Path | None, typer.Option(
        "--secure", help="An `fdi secure init` directory: every service joins with its own "
        "credentials (each mounts only its own config).", file_okay=False)] = None,
    host_port: Annotated[int, typer.Option(
        "--host-port", help="Host port the router is published on (0: not published).")
        ] = 7447,
    image: Annotated[str, typer.Option("--image", help="Image of every service.")] = "fdi:latest",
    out: Annotated[Path, typer.Option(
        "--out", help="File to write; - for stdout.")] = Path("deploy/docker-compose.yml"),
) -> None:
    """Write a compose file: a router, the world, the relay, a recorder writing to
    RUNS_DIR/<run-id>/ and N agents. The project ends by itself once the world and the
    recorder are done: `docker compose -f FILE up`, then `docker compose -f FILE down`."""
    from fdi import deploy

    base = Path.cwd() if str(out) == "-" else out.parent
    tls = False
    if secure is not None:
        from fdi.secure import SecureDir, SecureError

        try:
            sd = SecureDir(secure)
            sd.check_robots(n)
        except SecureError as exc:
            fail(str(exc))
        tls = sd.tls
    spec = deploy.ComposeSpec(
        n=n, run_id=run_id, world_args=tuple(world_args or ()),
        runs_dir=deploy.relative_to(runs_dir, base) if runs_dir else "./runs",
        secure=deploy.relative_to(secure, base) if secure else None, secure_tls=tls,
        host_port=host_port, image=image)
    try:
        text = deploy.render(spec)
    except deploy.DeployError as exc:
        fail(str(exc))
    if str(out) == "-":
        sys.stdout.write(text)
        return
    if not out.parent.is_dir():
        fail(f"no directory {out.parent} to write {out.name} into")
    out.write_text(text)
    # Made now, by this user: docker would make a missing bind source as root, and the
    # recorder (FDI_UID, not root) could not write there.
    runs = Path(spec.runs_dir) if Path(spec.runs_dir).is_absolute() else base / spec.runs_dir
    runs.mkdir(parents=True, exist_ok=True)
    typer.echo(f"wrote {out} ({n} robots, run id {run_id!r}, records in "
               f"{runs}/{run_id}/" + (f", secured by {secure}" if secure else "") + ")",
               err=True)


secure_app = typer.Typer(help="Credentials and access control for a run's Zenoh bus.",
                         no_args_is_help=True)
app.add_typer(secure_app, name="secure")


@secure_app.command("init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="Directory to write (created).",
                                              file_okay=False)],
    n: Annotated[int, typer.Option("--n", min=1, help="Number of robots.")] = 10,
    tls: Annotated[bool, typer.Option(
        "--tls", help="Mutual TLS too: a generated CA and one certificate per node, the "
        "access rules matched by certificate common name, plain TCP off.")] = False,
    run_id: Annotated[str | None, typer.Option(
        "--run-id", help="Only this run's keys (default: any run id).")] = None,
    host: Annotated[list[str] | None, typer.Option(
        "--host", help="With --tls: a name or address clients reach the router by, "
        "repeatable (localhost, 127.0.0.1 and router are always in its certificate).")
        ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing set.")] = False,
) -> None:
    """Write a router config with username/password authentication and an access-control
    policy (each robot puts only its own outputs, reads only its own inputs; only the
    world puts truth and sense; only the relay puts rx; the recorder only reads), the
    users file and one client config per node (usable as --zenoh-config)."""
    from fdi.secure import SecureError, init

    try:
        made = init(directory, n, tls=tls, run_id=run_id, hosts=tuple(host or ()),
                    force=force)
    except SecureError as exc:
        fail(str(exc))
    typer.echo(f"wrote {len(made)} files to {directory} ({n} robots, "
               f"{'mutual TLS + ' if tls else ''}user/password, access control)")
    typer.echo(f"  router: fdi router --zenoh-config {directory}/router.json5 --listen "
               f"{'tls' if tls else 'tcp'}/0.0.0.0:7447")
    typer.echo(f"  a node: fdi agent --id 0 --zenoh-config {directory}/agent-0.json5 "
               f"--connect {'tls' if tls else 'tcp'}/HOST:7447")


if __name__ == "__main__":
    app()
