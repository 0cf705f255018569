"""Side-by-side speed of ``fdi sim`` at two revisions: a git revision against the working
tree, measured in alternating processes in one run (the machine is shared and noisy, so
only ratios measured this way mean much).

Run from the repository root::

    python bench/ab_sim.py --rev b796522 [--sizes 1000,10000] [--rounds 4] [--seconds 3]
                           [--fdi] [--out bench/results/ab_sim.json]

For each n it extracts ``fdi/`` at ``--rev`` into a temporary directory (``git archive``),
then runs ``rounds`` times: one process on that copy, one on the working tree, each
stepping the simulator (start density, seed 0, FDI off unless ``--fdi``) for
``seconds`` after 5 warm-up steps. Prints and writes the per-round steps/s, the medians
and their ratio. Not a test: it exits 0 whatever the figures are.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

WORKER = r"""
import math, resource, sys, time
sys.path.insert(0, sys.argv[1])
import fdi
assert fdi.__file__.startswith(sys.argv[1]), fdi.__file__
from fdi.agent.params import FDIParams
from fdi.scenario import RunConfig
from fdi.sim import Simulator
try:  # as every fdi command does at start; revisions before fdi/runtime.py did not
    from fdi.runtime import tune_allocator
    tune_allocator()
except ImportError:
    pass
n, secs, fdi_on = int(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "1"
cfg = RunConfig(n=n, seed=0, duration=1e4, init_side=50.0 * math.sqrt(n / 10),
                detection=FDIParams(enabled=fdi_on))
sim = Simulator(cfg)
for _ in range(5):
    sim.step()
faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
k, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < secs:
    sim.step()
    k += 1
wall = time.perf_counter() - t0
print(k / wall, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / k)
"""


def extract(rev: str, into: Path) -> Path:
    """``fdi/`` at ``rev`` under ``into``; returns the directory to put on sys.path."""
    tar_path = into / "fdi.tar"
    with tar_path.open("wb") as f:
        subprocess.run(["git", "archive", rev, "fdi"], cwd=ROOT, stdout=f, check=True)
    with tarfile.open(tar_path) as tar:
        tar.extractall(into, filter="data")
    return into


def rate(path: Path, n: int, seconds: float, fdi_on: bool) -> tuple[float, float]:
    """(steps/s, minor page faults per step) of one worker process."""
    out = subprocess.run([sys.executable, "-c", WORKER, str(path), str(n), str(seconds),
                          "1" if fdi_on else "0"], cwd=tempfile.gettempdir(),
                         capture_output=True, text=True, check=True)
    steps_per_s, faults = out.stdout.strip().splitlines()[-1].split()
    return float(steps_per_s), float(faults)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", required=True, help="git revision to compare against")
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--fdi", action="store_true", help="detection on (default off)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "ab_sim.json"))
    args = ap.parse_args()
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        old = extract(args.rev, Path(tmp))
        for n in (int(x) for x in args.sizes.split(",")):
            a: list[float] = []
            b: list[float] = []
            fa: list[float] = []
            fb: list[float] = []
            for r in range(args.rounds):
                print(f"n={n}: round {r + 1}/{args.rounds}", file=sys.stderr, flush=True)
                for path, rates, faults in ((old, a, fa), (ROOT, b, fb)):
                    s, f = rate(path, n, args.seconds, args.fdi)
                    rates.append(s)
                    faults.append(f)
            case = {"n": n, "rev": args.rev, "rev_steps_per_s": a, "work_steps_per_s": b,
                    "rev_median": statistics.median(a), "work_median": statistics.median(b),
                    "ratio": statistics.median(b) / statistics.median(a),
                    "rev_minor_faults_per_step": statistics.median(fa),
                    "work_minor_faults_per_step": statistics.median(fb)}
            cases.append(case)
            print(f"n={n}: {args.rev} median {case['rev_median']:.1f} "
                  f"{[round(x) for x in a]} | working tree median {case['work_median']:.1f} "
                  f"{[round(x) for x in b]} | ratio {case['ratio']:.3f} | minor page faults "
                  f"per step {case['rev_minor_faults_per_step']:.1f} -> "
                  f"{case['work_minor_faults_per_step']:.1f}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "ab_sim", "fdi": args.fdi, "rounds": args.rounds,
                               "seconds": args.seconds, "cases": cases}, indent=2) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
