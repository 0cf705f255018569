"""The ``fdi`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from fdi.core.faults import FaultSpecError, parse_fault
from fdi.core.sensing import NoiseParams
from fdi.scenario import RunConfig, ScenarioError, apply_overrides, load_scenario

app = typer.Typer(
    help=(
        "Distributed fault detection and isolation for flocking robots with imperfect "
        "communication (Olfati-Saber flocking; paper 2014). `fdi sim` runs the fast "
        "in-process simulator; `fdi plot` draws a run's figures."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def build_config(
    scenario: Path | None, n: int | None, seed: int | None, duration: float | None,
    dt: float | None, leader: str | None, fault: list[str] | None, no_noise: bool,
) -> RunConfig:
    """Scenario file (if any) under the command-line flags."""
    try:
        base = load_scenario(scenario) if scenario else RunConfig()
        faults = None
        if fault:
            faults = [parse_fault(s) for s in fault]
        cfg = apply_overrides(base, n=n, seed=seed, duration=duration, dt=dt,
                              leader=leader, faults=faults)
        if no_noise:
            cfg = apply_overrides(cfg, noise=NoiseParams.zero())
        return cfg
    except (ScenarioError, FaultSpecError) as exc:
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
        typer.echo(f"  fault {f['spec']}")


ScenarioOpt = Annotated[Path | None, typer.Option(
    "--scenario", help="TOML file with any of the run options; flags override it.",
    exists=True, dir_okay=False)]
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
    plots: Annotated[bool, typer.Option(help="Draw the figures into the run directory.")] = True,
) -> None:
    """Run the in-process simulator: a world and every robot's agent in lock-step."""
    from fdi.sim import Simulator

    cfg = build_config(scenario, n, seed, duration, dt, leader, fault, no_noise)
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


@app.command()
def plot(run_dir: Annotated[Path, typer.Argument(help="A run directory.", exists=True,
                                                 file_okay=False)]) -> None:
    """Draw a run's figures (velocities as in the paper's Figs. 3-4, trajectories)."""
    from fdi.plot import plot_run

    try:
        paths = plot_run(run_dir)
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


if __name__ == "__main__":
    app()
