"""Fingerprints of reference runs: SHA-256 of every number they produce.

A refactor that must keep the numbers is checked by running this before and after and
comparing the digests (docs/design.md §10.5)::

    python bench/fingerprint.py --out /tmp/before.json
    ... change the code ...
    python bench/fingerprint.py --check /tmp/before.json

The runs:

- ``noFDI-n1000``: ``fdi sim`` without FDI, n = 1,000 at the start density, 150 ticks:
  positions, velocities, commands and the tracker's state and covariance after the run;
- ``FDI-n12-loss80``: n = 12, FDI on, 80 % Bernoulli loss, a stop and a scale fault,
  circle leader, 15 s: commands and alarms of every tick;
- ``FDI-n300-ge``: n = 300, FDI on, Gilbert-Elliott loss (0.1, 0.3), stop, bias and
  stuck faults, 4 s: commands, alarms, PLR, modes and both evaluations of every tick;
- ``FDI-n10-faultfree``: n = 10, FDI on, 50 % loss, no fault, circle leader, 20 s:
  everything of every tick (isolation never acts, so changes to it leave this alone);
- ``FDI-n10-twostops``: the paper's two-stops scenario (``examples/two-stops.toml``),
  seed 3, 30 s: commands and alarms of every tick;
- ``emulator-n6`` (unless ``--no-emulator``): a lock-step ``fdi run`` of 6 robots with
  30 % loss and a stop, and ``fdi sim`` of the same config: the digests of both records'
  frames, links and events, which must be equal.

It prints one line per run and writes ``{run: digest}`` as JSON; ``--check FILE`` exits 1
if a digest differs from the file's.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fdi.core.faults import parse_fault
from fdi.runtime import tune_allocator
from fdi.scenario import RunConfig, load_scenario
from fdi.sim import Simulator

ROOT = Path(__file__).resolve().parent.parent


class Digest:
    """SHA-256 over arrays fed in order (shape, dtype and bytes)."""

    def __init__(self) -> None:
        self.h = hashlib.sha256()

    def add(self, *arrays: object) -> None:
        for a in arrays:
            arr = np.ascontiguousarray(np.asarray(a))
            self.h.update(str((arr.shape, arr.dtype.str)).encode())
            self.h.update(arr.tobytes())

    def hexdigest(self) -> str:
        return self.h.hexdigest()[:16]


def _run(cfg: RunConfig, ticks: int, per_tick: Callable[[Simulator, Digest], None],
         at_end: Callable[[Simulator, Digest], None] | None = None) -> str:
    sim = Simulator(cfg)
    d = Digest()
    for _ in range(ticks):
        sim.step()
        per_tick(sim, d)
    if at_end is not None:
        at_end(sim, d)
    return d.hexdigest()


def _commands_alarms(sim: Simulator, d: Digest) -> None:
    out = sim.last
    assert out is not None
    d.add(out.u, out.alarms)


def _everything(sim: Simulator, d: Digest) -> None:
    out = sim.last
    assert out is not None
    ln = out.links
    d.add(out.u, out.alarms, ln.owner, ln.nbr, ln.mode, ln.plr, ln.j_packet, ln.j_sensor,
          ln.flagged)


def no_fdi_n1000() -> str:
    cfg = RunConfig(n=1000, seed=0, init_side=50 * np.sqrt(100.0), duration=10.0)
    cfg = load_scenario_free(cfg, enabled=False)

    def end(sim: Simulator, d: Digest) -> None:
        tr = sim.agents.tracker
        d.add(sim.world.p, sim.world.v, sim.last.u if sim.last else 0, tr.observer,
              tr.target, tr.X, tr.P, tr.age)

    return _run(cfg, 150, lambda s, d: None, end)


def load_scenario_free(cfg: RunConfig, *, enabled: bool) -> RunConfig:
    """``cfg`` with FDI switched on or off (as ``--no-fdi`` does)."""
    from fdi.scenario import apply_overrides, config_from_dict

    return apply_overrides(config_from_dict({"detection": {"enabled": enabled}}, base=cfg))


def fdi_n12() -> str:
    cfg = RunConfig(n=12, seed=5, duration=15.0, leader="circle:80",
                    loss=("bernoulli:0.8",),
                    faults=(parse_fault("3:stop@11"), parse_fault("7:scale=0.3@12")))
    return _run(cfg, cfg.ticks, _commands_alarms)


def fdi_n300() -> str:
    cfg = RunConfig(n=300, seed=1, duration=4.0, init_side=50 * np.sqrt(30.0),
                    loss=("ge:0.1,0.3",),
                    faults=(parse_fault("10:stop@1"), parse_fault("20:bias=3,0@1.5"),
                            parse_fault("30:stuck@2")))
    return _run(cfg, cfg.ticks, _everything)


def fault_free() -> str:
    cfg = RunConfig(n=10, seed=4, duration=20.0, leader="circle:80", loss=("bernoulli:0.5",))
    return _run(cfg, cfg.ticks, _everything)


def two_stops() -> str:
    cfg = dataclasses.replace(load_scenario(ROOT / "examples" / "two-stops.toml"), seed=3)
    return _run(cfg, cfg.ticks, _commands_alarms)


def _record_digest(run_dir: Path) -> str:
    h = hashlib.sha256()
    for name in ("frames.f64", "links.f64", "events.jsonl"):
        h.update((run_dir / name).read_bytes())
    return h.hexdigest()[:16]


def emulator_n6() -> str:
    import threading

    from fdi import launcher
    from fdi.zenoh_util import free_tcp_endpoint

    cfg = RunConfig(n=6, seed=2, duration=2.5, init_side=25.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("1:stop@0.8"),))
    with tempfile.TemporaryDirectory() as tmp:
        Simulator(cfg).run(Path(tmp) / "sim")
        opts = launcher.LaunchOptions(run_id="fingerprint", listen=free_tcp_endpoint(),
                                      plots=False, progress=False,
                                      start_method="forkserver")
        launcher.main(cfg, Path(tmp) / "emu", opts, threading.Event())
        a, b = _record_digest(Path(tmp) / "sim"), _record_digest(Path(tmp) / "emu")
    return a if a == b else f"MISMATCH sim {a} emulator {b}"


RUNS: dict[str, Callable[[], str]] = {
    "noFDI-n1000": no_fdi_n1000,
    "FDI-n12-loss80": fdi_n12,
    "FDI-n300-ge": fdi_n300,
    "FDI-n10-faultfree": fault_free,
    "FDI-n10-twostops": two_stops,
    "emulator-n6": emulator_n6,
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the digests here (JSON)")
    ap.add_argument("--check", type=Path, help="compare with the digests in this file")
    ap.add_argument("--no-emulator", action="store_true", help="skip the emulator run")
    ap.add_argument("--only", help="comma-separated run names")
    args = ap.parse_args()
    tune_allocator()
    names = list(RUNS) if not args.only else args.only.split(",")
    if args.no_emulator:
        names = [n for n in names if not n.startswith("emulator")]
    want = json.loads(args.check.read_text()) if args.check else {}
    got: dict[str, str] = {}
    bad = 0
    for name in names:
        t0 = time.perf_counter()
        got[name] = RUNS[name]()
        verdict = ""
        if name in want:
            same = want[name] == got[name]
            bad += not same
            verdict = "  same" if same else f"  DIFFERS (was {want[name]})"
        print(f"{name:20s} {got[name]}  {time.perf_counter() - t0:6.1f} s{verdict}",
              flush=True)
    if args.out:
        args.out.write_text(json.dumps(got, indent=1) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
