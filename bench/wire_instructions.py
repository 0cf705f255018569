"""An agent node's tick split into its parts, in instructions (docs/design.md §9.8).

bench/agent_instructions.py counts a whole agent process against ``fdi sim``'s robot;
this bench says where a node's tick goes beside its robot's ``act``. It records the
payloads robot ``--robot`` receives in bench/emulator.py's configuration (n robots, 10 %
Bernoulli loss): each tick's ``sense`` as the world encodes it and its ``rx`` batch as
the relay forwards it. Child processes under callgrind then replay ticks of that robot
doing one part each, as ``fdi agent`` does it:

- ``act``: the robot's ``AgentGroup.act`` on inputs decoded beforehand;
- ``sense``, ``rx``: reading the payloads into the core's Observation and Packets (the
  node's fast read, with ``decode_sample`` where it declines);
- ``out``: encoding the tick's cmd, tx and diag;
- ``node``: all of it, as the node's main thread and callbacks do it;

and, per payload, the world's read of a cmd and the relay's of a tx (``cmd``, ``tx``).
Each part runs for two tick counts and the difference of the counts is its cost: the
imports, the recording and the setup cancel. Zenoh, the threads and the waits are not
here (bench/agent_instructions.py has them). Not a test: exits 0, or 2 where valgrind is
missing.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from agent_replay import write_result
from emulator import config
from sim_scaling import git_commit

from fdi import wire
from fdi.agent.agent import AgentGroup, AgentOutput
from fdi.core.packets import Inbox
from fdi.sim import Simulator

RUN = "bench"
PARTS = ("act", "sense", "rx", "out", "node")
PAYLOAD_PARTS = ("cmd", "tx")
COLLECTED = re.compile(r"Collected\s*:\s*(\d+)")


def record(n: int, robot: int, ticks: int) -> dict[str, Any]:
    """The run's config and robot ``robot``'s ``(sense, rx or None)`` payloads of
    ``ticks`` ticks, and one cmd and tx payload per tick of the whole flock."""
    cfg = config(n, (ticks + 2) * 0.01)
    sim = Simulator(cfg)
    pays, cmds, txs = [], [], []
    for k in range(ticks):
        obs = sim.world.observe()
        sense = wire.observation_to_sense(obs, robot, rx_tick=k - 1 if k else None)
        ib = sim.inbox
        sel = ib.pkt[ib.dst == robot]
        rx = (wire.encode_rx_raw(robot, k - 1, [wire.packets_to_tx(ib.packets, int(j))
                                                for j in sel]) if k else None)
        pays.append((sense, rx))
        sim.step()
        out = sim.last
        assert out is not None
        j = k % n
        cmds.append((j, wire.encode_cmd(j, k, out.u[j], check=False)))
        txs.append((j, wire.packets_to_tx(out.packets, j)))
    return {"config": cfg, "robot": robot, "payloads": pays, "cmds": cmds, "txs": txs}


def _read_sense(payload: bytes, robot: int, n: int) -> Any:
    got = wire.fast_sense_observation(payload, robot, n)
    if got is None:
        msg = wire.decode_sample(RUN, wire.key_sense(RUN, robot), payload, n_robots=n)[2]
        got = wire.sense_to_observation(msg), msg.rx_tick  # type: ignore[arg-type]
    return got


def _read_rx(payload: bytes | None, robot: int, n: int) -> Inbox:
    if payload is None:
        return Inbox.empty()
    got = wire.fast_rx_packets(payload, robot, n)
    if got is None:
        msg = wire.decode_sample(RUN, wire.key_rx(RUN, robot), payload, n_robots=n)[2]
        got = msg.tick, wire.tx_to_packets(msg.packets)  # type: ignore[attr-defined]
    return Inbox.for_one(robot, got[1])


def _encode(robot: int, out: AgentOutput, flagged: set[int]) -> None:
    flagged.update(int(x) for x in out.alarms[:, 1])
    k, lk = out.tick, out.links
    wire.encode_cmd(robot, k, out.u[0], check=False)
    wire.packets_to_tx(out.packets, 0)
    rej = dict(out.rejected)
    wire.encode_diag(robot, k, sorted(flagged), lk.nbr, lk.mode, lk.plr, lk.j_packet,
                     lk.j_sensor, dict(list(rej.items())[:wire.MAX_INFO]), check=False)


def child(path: str, part: str, ticks: int) -> None:
    """Replay ``part`` on the first ``ticks`` ticks of the recording at ``path``."""
    with open(path, "rb") as f:
        rec = pickle.load(f)
    cfg, robot, pays = rec["config"], rec["robot"], rec["payloads"]
    n = cfg.n
    group = AgentGroup([robot], cfg.agent_params())
    if part in ("act", "out"):
        # Inputs (and for ``out`` the outputs) of every recorded tick are made first,
        # whatever ``ticks`` is, so that the difference of two counts is the part alone.
        inputs = [(_read_sense(s, robot, n)[0], _read_rx(r, robot, n)) for s, r in pays]
        if part == "act":
            for obs, inbox in inputs[:ticks]:
                group.act(obs, inbox)
            return
        outs = [group.act(obs, inbox) for obs, inbox in inputs]
        flagged: set[int] = set()
        for out in outs[:ticks]:
            _encode(robot, out, flagged)
    elif part in ("sense", "rx"):
        for s, r in pays[:ticks]:
            if part == "sense":
                _read_sense(s, robot, n)
            else:
                _read_rx(r, robot, n)
    elif part == "node":
        flagged = set()
        for s, r in pays[:ticks]:
            obs = _read_sense(s, robot, n)[0]
            _encode(robot, group.act(obs, _read_rx(r, robot, n)), flagged)
    elif part == "cmd":
        for j, c in rec["cmds"][:ticks]:
            if wire.fast_cmd(c, j, n) is None:
                wire.decode_sample(RUN, wire.key_cmd(RUN, j), c, n_robots=n)
    elif part == "tx":
        for j, t in rec["txs"][:ticks]:
            if wire.fast_tx_seq(t, j, n) is None:
                wire.decode_sample(RUN, wire.key_tx(RUN, j), t, n_robots=n)
    else:
        raise SystemExit(f"unknown part {part!r}")


def counted(path: str, part: str, ticks: int, workdir: str) -> int:
    """Instructions of a child replaying ``part`` for ``ticks`` ticks, under callgrind."""
    out = f"{workdir}/callgrind.{part}.{ticks}.out"
    res = subprocess.run(
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
         __file__, "--child", path, part, str(ticks)],
        env=dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1"),
        capture_output=True, text=True, check=False)
    m = COLLECTED.search(res.stderr)
    if res.returncode != 0 or m is None:
        raise SystemExit(f"callgrind of {part} x {ticks} failed ({res.returncode}):\n"
                         f"{res.stderr[-2000:]}")
    return int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10, help="robots (default 10)")
    ap.add_argument("--robot", type=int, default=5, help="the robot replayed (default 5)")
    ap.add_argument("--ticks", default="200,600",
                    help="the two tick counts whose difference is measured (default 200,600)")
    ap.add_argument("--jobs", type=int, default=2, help="callgrind runs at once (default 2)")
    ap.add_argument("--out", default="bench/results/wire_instructions.json")
    ap.add_argument("--child", nargs=3, metavar=("RECORDING", "PART", "TICKS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]))
        return
    if shutil.which("valgrind") is None:
        print("wire_instructions: valgrind is not installed (apt-get install valgrind)",
              file=sys.stderr)
        sys.exit(2)
    lo, hi = (int(x) for x in args.ticks.split(","))
    if not 0 < lo < hi:
        raise SystemExit("--ticks: need two counts 0 < a < b")
    t0 = time.perf_counter()
    commit = git_commit()
    with tempfile.TemporaryDirectory() as workdir:
        print(f"recording robot {args.robot}'s payloads, n={args.n}, {hi} ticks ...",
              file=sys.stderr, flush=True)
        path = f"{workdir}/recording.pkl"
        rec = record(args.n, args.robot, hi)
        Path(path).write_bytes(pickle.dumps(rec))
        sizes = [len(s) + len(r or b"") for s, r in rec["payloads"]]
        jobs = [(part, t) for part in (*PARTS, *PAYLOAD_PARTS) for t in (lo, hi)]
        print(f"{len(jobs)} callgrind runs ...", file=sys.stderr, flush=True)
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            counts = dict(zip(jobs, pool.map(lambda j: counted(path, j[0], j[1], workdir),
                                             jobs), strict=True))
    per = {part: (counts[(part, hi)] - counts[(part, lo)]) / (hi - lo)
           for part in (*PARTS, *PAYLOAD_PARTS)}
    print(f"robot {args.robot} of {args.n}, ticks {lo}..{hi} (instructions a tick; cmd and tx "
          "a payload):")
    for part in (*PARTS, *PAYLOAD_PARTS):
        print(f"  {part:6s} {per[part] / 1e3:8.0f} k")
    wire_part = per["sense"] + per["rx"] + per["out"]
    print(f"  wire (sense + rx + out) {wire_part / 1e3:.0f} k, "
          f"{100 * wire_part / per['node']:.0f} % of the node's tick")
    write_result(args.out, {
        "benchmark": "wire_instructions", "git_commit": commit, "n": args.n,
        "robot": args.robot, "ticks": [lo, hi],
        "payload_bytes_a_tick_mean": float(np.mean(sizes)),
        "instructions_per_tick": per, "wire_share_of_node": wire_part / per["node"],
        "note": "cmd and tx: instructions a payload",
        "msgpack": ".".join(map(str, msgpack.version)),
    }, t0)


if __name__ == "__main__":
    main()
