"""Nodes started by hand, and several hosts (docs/design.md §2.7).

- `fdi record` run by hand beside `fdi router`, `fdi world`, `fdi netem` and the agents
  writes the same run directory as `fdi run` (and as `fdi sim`), and the normal end of a
  run is not reported as agents leaving;
- two hosts: two network namespaces made here, joined by a veth pair with addresses the
  test gives them, one router in each, the routers connected to each other, the world,
  the relay, the recorder and half of the agents on host A, the other half on host B,
  every node a client of its own host's router: the record equals the one-router run's.

Every process is started with a bounded wait and stopped in a finally block; the
namespaces are deleted at the end.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_emulator import launch

from fdi import secure
from fdi.core.faults import parse_fault
from fdi.record import load
from fdi.scenario import RunConfig
from fdi.sim import Simulator
from fdi.zenoh_util import free_tcp_endpoint

pytestmark = pytest.mark.slow  # process trees started by hand

N = 6
WORLD = ["--n", str(N), "--duration", "2.5", "--seed", "2", "--loss", "bernoulli:0.3",
         "--fault", "1:stop@0.8"]
RUN_TIMEOUT = 180.0  # s for one run by hand


def _cfg() -> RunConfig:
    """WORLD's options as a RunConfig."""
    return RunConfig(n=N, seed=2, duration=2.5, loss=("bernoulli:0.3",),
                     faults=(parse_fault("1:stop@0.8"),))


class HandRun:
    """Processes of one run started by hand, each in a network namespace or not; logs
    go to files. ``wait_for`` waits (bounded) for one to exit; ``stop`` ends them all."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str, netns: str | None = None) -> None:
        cmd = [sys.executable, "-m", "fdi.cli", *args]
        if netns is not None:
            cmd = ["ip", "netns", "exec", netns, *cmd]
        with open(self.logs / f"{name}.log", "wb") as log:
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                start_new_session=True)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def wait_for(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            tails = {k: self.log(k)[-600:] for k in self.procs}
            pytest.fail(f"{name} did not end within {timeout:g} s; logs: {tails}")

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        end = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5.0)


def _same_run_dir(a_dir: Path, b_dir: Path) -> None:
    """Two run directories of the same run: the same params, frames, links and events
    byte for byte, the same summary but for the clocks and the backend's own entries."""
    for f in ("params.json", "frames.f64", "links.f64", "events.jsonl"):
        assert (a_dir / f).read_bytes() == (b_dir / f).read_bytes(), f
    sa, sb = load(a_dir).summary, load(b_dir).summary
    assert sa is not None and sb is not None
    common = set(sa) & set(sb)
    timing = {"wall_s", "steps_per_s", "backend", "startup_s", "rss_mb", "cpu_ms_per_tick",
              "children_exit", "wire_rejected", "netem"}
    differ = [k for k in common - timing if sa[k] != sb[k]]
    assert not differ, differ


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "sim"
    Simulator(_cfg()).run(out)
    return out


def _by_hand(tmp: Path, run_id: str, hosts: dict[str, str | None], connect: dict[str, str],
             listen: dict[str, str], joins: dict[str, str], agent_host: list[str],
             secure_dir: Path | None = None) -> HandRun:
    """Start routers (one per host: ``listen[host]``, joining ``joins[host]``), then the
    world, the relay, the recorder on host "a" and agent i on ``agent_host[i]``, each a
    client of ``connect[host]`` (with its own config of ``secure_dir`` if given).
    Returns once the recorder has exited."""
    run = HandRun(tmp / "logs")
    common = ["--run-id", run_id]

    def conf(node: str) -> list[str]:
        return [] if secure_dir is None else ["--zenoh-config", str(secure_dir /
                                                                    f"{node}.json5")]

    try:
        for h, ns in hosts.items():
            extra = ["--connect", joins[h]] if h in joins else []
            run.start(f"router-{h}", "router", *common, "--listen", listen[h], *extra,
                      *conf("router"), netns=ns)
        a = hosts["a"]
        run.start("world", "world", *WORLD, *common, "--connect", connect["a"],
                  *conf("world"), netns=a)
        run.start("netem", "netem", *common, "--connect", connect["a"], *conf("netem"),
                  netns=a)
        run.start("recorder", "record", "--out", str(tmp / "rec"), "--no-plots", *common,
                  "--connect", connect["a"], *conf("recorder"), netns=a)
        for i, h in enumerate(agent_host):
            run.start(f"agent-{i}", "agent", "--id", str(i), *common, "--connect",
                      connect[h], *conf(f"agent-{i}"), netns=hosts[h])
        code = run.wait_for("recorder", RUN_TIMEOUT)
        assert code == 0, run.log("recorder")[-2000:]
        for name in ["world", "netem", *(f"agent-{i}" for i in range(N))]:
            assert run.wait_for(name, 20.0) == 0, (name, run.log(name)[-1500:])
    finally:
        run.stop()
    return run


def test_record_by_hand_equals_fdi_run(tmp_path: Path, sim_dir: Path) -> None:
    ep = free_tcp_endpoint()
    run = _by_hand(tmp_path, "byhand", {"a": None}, {"a": ep}, {"a": ep}, {}, ["a"] * N)
    _same_run_dir(tmp_path / "rec", sim_dir)
    launch(_cfg(), tmp_path / "fdirun", "byhand_run")
    _same_run_dir(tmp_path / "rec", tmp_path / "fdirun")
    summary = load(tmp_path / "rec").summary
    assert summary is not None and summary["completed"] and summary["faults"][0]["detected"]
    # the normal end is quiet: nobody "left", nobody is said to go without commands
    world = run.log("world")
    assert "left" not in world and "no commands" not in world, world[-1500:]
    assert "run written to" in run.log("recorder")


# ------------------------------------------------------------------ two hosts


@pytest.fixture()
def two_hosts() -> Iterator[dict[str, str]]:
    """Namespaces fdi-a-<pid>, fdi-b-<pid> joined by a veth pair, 10.231.0.1/24 (A) and
    10.231.0.2/24 (B), loopback up in each; deleted afterwards."""
    if shutil.which("ip") is None:
        pytest.fail("the ip command (iproute2) is needed: apt-get install iproute2")
    tag = str(os.getpid())
    a, b = f"fdi-a-{tag}", f"fdi-b-{tag}"
    cmds = [
        ["ip", "netns", "add", a], ["ip", "netns", "add", b],
        ["ip", "link", "add", f"fva{tag}", "type", "veth", "peer", "name", f"fvb{tag}"],
        ["ip", "link", "set", f"fva{tag}", "netns", a],
        ["ip", "link", "set", f"fvb{tag}", "netns", b],
        ["ip", "-n", a, "addr", "add", "10.231.0.1/24", "dev", f"fva{tag}"],
        ["ip", "-n", b, "addr", "add", "10.231.0.2/24", "dev", f"fvb{tag}"],
        ["ip", "-n", a, "link", "set", f"fva{tag}", "up"],
        ["ip", "-n", b, "link", "set", f"fvb{tag}", "up"],
        ["ip", "-n", a, "link", "set", "lo", "up"], ["ip", "-n", b, "link", "set", "lo", "up"],
    ]
    try:
        for c in cmds:
            subprocess.run(c, check=True, capture_output=True, timeout=30)
        yield {"a": a, "b": b, "addr_a": "10.231.0.1", "addr_b": "10.231.0.2"}
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def test_two_routers_in_two_namespaces(tmp_path: Path, sim_dir: Path,
                                       two_hosts: dict[str, str]) -> None:
    h = two_hosts
    port = 7447  # each namespace has its own ports: nothing else listens there
    listen = {"a": f"tcp/0.0.0.0:{port}", "b": f"tcp/0.0.0.0:{port}"}
    local = {"a": f"tcp/127.0.0.1:{port}", "b": f"tcp/127.0.0.1:{port}"}
    joins = {"b": f"tcp/{h['addr_a']}:{port}"}
    agent_host = ["a" if i < N // 2 else "b" for i in range(N)]
    run = _by_hand(tmp_path, "twohosts", {"a": h["a"], "b": h["b"]}, local, listen, joins,
                   agent_host)
    # host B's agents really are on the other side: their router joined A's router
    assert f"connected to tcp/{h['addr_a']}:{port}" in run.log("router-b")
    _same_run_dir(tmp_path / "rec", sim_dir)


def test_two_secured_routers(tmp_path: Path, sim_dir: Path) -> None:
    """Two routers on a bus secured with mutual TLS (the routers know each other by
    certificate): robots on either router, the same record."""
    sdir = tmp_path / "secure"
    secure.init(sdir, N, tls=True)
    ep_a, ep_b = (f"tls/{e.split('/', 1)[1]}" for e in (free_tcp_endpoint(),
                                                          free_tcp_endpoint()))
    run = _by_hand(tmp_path, "twosecure", {"a": None, "b": None}, {"a": ep_a, "b": ep_b},
                   {"a": ep_a, "b": ep_b}, {"b": ep_a},
                   ["a" if i % 2 else "b" for i in range(N)], secure_dir=sdir)
    assert f"connected to {ep_a}" in run.log("router-b")
    _same_run_dir(tmp_path / "rec", sim_dir)
