"""The multi-process Zenoh emulator: lock-step equals fdi sim bit for bit
(docs/design.md §3.6), a crashed agent is detected, a relay outage switches links to
sensor mode and back, hostile input is counted and changes nothing, an outside client
decodes live traffic with zenoh + msgpack only (docs/wire.md), and Ctrl-C on `fdi run`
leaves no orphan.

Loopback only, free ports, multicast scouting off; every wait is bounded by an event or a
timeout, and every process started here is stopped and reaped in a finally block.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from fdi import launcher, recorder, wire
from fdi.core.faults import parse_fault
from fdi.record import LINK_COLUMNS, load
from fdi.scenario import RunConfig
from fdi.sim import Simulator
from fdi.zenoh_util import ZenohOptions, free_tcp_endpoint, open_session

pytestmark = pytest.mark.slow  # process trees of the real emulator

RUN_TIMEOUT = 120.0  # s, one emulator run at most (a hang fails the test, never blocks)

# Small, fast and eventful: 6 robots close together, 30 % Bernoulli loss, robot 1 stops at
# 0.8 s and is detected by three healthy neighbours (checked against fdi sim below).
EVENTFUL = RunConfig(n=6, seed=2, duration=2.5, init_side=25.0, loss=("bernoulli:0.3",),
                     faults=(parse_fault("1:stop@0.8"),))


def launch(cfg: RunConfig, out: Path, run_id: str, **kw: Any) -> dict[str, Any]:
    """``launcher.main`` in a thread, bounded by RUN_TIMEOUT (stopped on timeout)."""
    ep = kw.pop("listen", None) or free_tcp_endpoint()
    opts = launcher.LaunchOptions(run_id=run_id, listen=ep, plots=False, progress=False,
                                  start_method="forkserver", join_timeout=60.0, **kw)
    stop = threading.Event()
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["summary"] = launcher.main(cfg, out, opts, stop)
        except BaseException as exc:  # surfaced below
            box["error"] = exc

    th = threading.Thread(target=target, name=f"launch-{run_id}")
    th.start()
    th.join(RUN_TIMEOUT)
    if th.is_alive():
        stop.set()
        th.join(10.0)
        pytest.fail(f"emulator run {run_id} did not finish within {RUN_TIMEOUT} s")
    if "error" in box:
        raise box["error"]
    return box["summary"]


def assert_same_record(emu_dir: Path, sim_dir: Path) -> None:
    a, b = load(emu_dir), load(sim_dir)
    assert a.p.shape == b.p.shape
    for name in ("p", "v", "u", "u_cmd"):
        diff = np.abs(getattr(a, name) - getattr(b, name)).max()
        assert diff < 1e-9, f"{name} differs by {diff}"
    assert a.events == b.events
    assert a.links.shape == b.links.shape
    assert np.array_equal(a.links, b.links, equal_nan=True)


def link_modes(rec_dir: Path, t0: float, t1: float, dt: float) -> np.ndarray:
    links = load(rec_dir).links
    k = links[:, 0]
    return links[(k >= t0 / dt) & (k < t1 / dt), 3]


# ------------------------------------------------------------------ an outside client


class BackgroundClient:
    """A Zenoh client in a thread of its own: it connects (retrying until the launcher's
    router is up), runs ``_run(session)`` until ``close()``, and closes its session."""

    name = "client"

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.endpoint, self.run = endpoint, run_id
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._main, name=self.name)

    def _open(self) -> zenoh.Session:
        raise NotImplementedError

    def _run(self, session: zenoh.Session) -> None:
        raise NotImplementedError

    def _main(self) -> None:
        session = None
        while session is None and not self.stop.is_set():
            try:  # the launcher starts the router: wait for it
                session = self._open()
            except zenoh.ZError:
                self.stop.wait(0.2)
        if session is None:
            return
        try:
            self._run(session)
        finally:
            session.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10.0)
        assert not self.thread.is_alive()


class OutsideClient(BackgroundClient):
    """Knows only docs/wire.md: zenoh + msgpack, no fdi import in its decoding."""

    name = "outside-client"

    def __init__(self, endpoint: str, run_id: str) -> None:
        super().__init__(endpoint, run_id)
        self.seen: dict[str, int] = {}
        self.bad: list[str] = []
        self.first: dict[str, dict[str, Any]] = {}
        self.lock = threading.Lock()
        self.thread.start()

    def _on(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception as exc:
            with self.lock:
                self.bad.append(f"{sample.key_expr}: {exc}")
            return
        kind = parts[2] if parts[2] != "netem" else "netem_stats"
        with self.lock:
            if not (isinstance(m, dict) and m.get("v") == 1 and m.get("type") == kind):
                self.bad.append(f"{sample.key_expr}: {str(m)[:80]}")
                return
            self.seen[kind] = self.seen.get(kind, 0) + 1
            self.first.setdefault(kind, m)

    def _open(self) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{self.endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)

    def _run(self, session: zenoh.Session) -> None:
        subs = [session.declare_subscriber(f"fdi/{self.run}/{k}", self._on)
                for k in ("truth", "sense/*", "tx/*", "rx/*", "cmd/*", "diag/*",
                          "netem/stats")]
        self.stop.wait()
        for s in subs:
            s.undeclare()


# ------------------------------------------------------------------ the clean run


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("clean")
    ep = free_tcp_endpoint()
    client = OutsideClient(ep, "clean")
    try:
        summary = launch(EVENTFUL, tmp / "emu", "clean", listen=ep)
    finally:
        client.close()
    sim = Simulator(EVENTFUL).run(tmp / "sim")
    yield {"tmp": tmp, "summary": summary, "sim": sim, "client": client}


def test_lockstep_equals_sim_with_loss_and_fault(clean_run: dict[str, Any]) -> None:
    s, sim = clean_run["summary"], clean_run["sim"]
    assert s["completed"] and s["backend"] == "emulator" and s["clock"] == "lockstep"
    # A stall or a late message (counted by every node) would explain a difference below.
    assert not any(s["wire_rejected"].values()), s["wire_rejected"]
    assert_same_record(clean_run["tmp"] / "emu", clean_run["tmp"] / "sim")
    # the same alarms, hence the same detection outcome (robot 1 is caught)
    assert s["faults"] == sim["faults"] and s["faults"][0]["detected"]
    assert s["false_alarms"] == sim["false_alarms"]
    assert s["mode_fraction"] == sim["mode_fraction"]
    assert s["netem"]["dropped"] > 0 and s["netem"]["delivered"] > 0
    assert s["rejected_inputs"] == sim["rejected_inputs"]


def test_lockstep_equals_sim_with_late_commands(tmp_path: Path) -> None:
    """--late P: the emulator's world draws the very misses fdi sim draws and holds the
    same commands (docs/design.md §3.7), so the records are equal bit for bit."""
    cfg = dataclasses.replace(EVENTFUL, late=0.05, duration=1.5)
    s = launch(cfg, tmp_path / "emu", "late")
    sim = Simulator(cfg).run(tmp_path / "sim")
    assert s["completed"] and s["clock"] == "lockstep"
    assert not any(s["wire_rejected"].values()), s["wire_rejected"]
    a, b = load(tmp_path / "emu"), load(tmp_path / "sim")
    for name in ("p", "v", "u", "u_cmd"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.events == b.events
    assert np.array_equal(a.links, b.links, equal_nan=True)
    # held commands did happen: a healthy robot's applied input differs from its command
    healthy = np.arange(cfg.n) != 1
    held = (a.u[:, healthy] != a.u_cmd[:, healthy]).any(axis=2)
    assert held.mean() > 0.02, held.mean()
    assert s["faults"] == sim["faults"] and s["false_alarms"] == sim["false_alarms"]
    assert s["rejected_inputs"] == sim["rejected_inputs"]


def test_lockstep_equals_sim_with_robot_window_phases(tmp_path: Path) -> None:
    """``[plr] window_phase = "robot"``: each agent process closes its robot's PLR windows
    at its own ticks, as the simulator's one group does, so the records are equal."""
    det = EVENTFUL.detection
    plr = dataclasses.replace(det.plr, window_phase="robot", window_ticks=10, min_samples=4)
    cfg = dataclasses.replace(EVENTFUL, detection=dataclasses.replace(det, plr=plr))
    s = launch(cfg, tmp_path / "emu", "phase")
    sim = Simulator(cfg).run(tmp_path / "sim")
    assert s["completed"] and not any(s["wire_rejected"].values()), s["wire_rejected"]
    assert_same_record(tmp_path / "emu", tmp_path / "sim")
    plr = load(tmp_path / "emu").links[:, LINK_COLUMNS.index("plr")]
    assert (plr > 0).any()  # the windows closed and were estimated
    assert s["faults"] == sim["faults"] and s["false_alarms"] == sim["false_alarms"]


def test_outside_client_decodes_live_messages(clean_run: dict[str, Any]) -> None:
    c: OutsideClient = clean_run["client"]
    assert not c.bad, c.bad[:5]
    for kind in ("truth", "sense", "tx", "rx", "cmd", "diag", "netem_stats"):
        assert c.seen.get(kind, 0) > 0, f"no {kind} message seen: {c.seen}"
    n = EVENTFUL.n
    tr = c.first["truth"]
    assert len(tr["p"]) == n and len(tr["vel"][0]) == 2 and isinstance(tr["t"], float)
    d = c.first["diag"]
    assert len(d["nbr"]) == len(d["mode"]) == len(d["plr"])
    rx = c.first["rx"]
    assert all(p["type"] == "tx" and p["src"] != rx["dst"] for p in rx["packets"])


# ------------------------------------------------------------------ faults of the emulator


def test_sigkilled_agent_is_detected_and_world_goes_on(tmp_path: Path) -> None:
    # A turning leader: a robot without commands drifts straight and is seen to deviate.
    # (Sensor-mode alarms arm after 10 s, the default: crash just after.)
    cfg = RunConfig(n=6, seed=0, duration=12.0, leader="circle:60")
    s = launch(cfg, tmp_path / "emu", "crash", crash=((2, 10.5),))
    assert s["completed"]
    rec = load(tmp_path / "emu")
    assert rec.p.shape[0] == cfg.ticks  # the world never stalled
    f = s["faults"][0]
    assert f["robot"] == 2 and f["kind"] == "crash" and f["detected"], s["faults"]
    assert f["detected_by"] and 2 not in f["detected_by"]
    # after the kill robot 2 gets zero commands: it coasts at constant velocity
    k = round(11.0 / cfg.dt)
    assert np.all(rec.u_cmd[k:, 2] == 0.0)
    assert np.allclose(rec.v[k:, 2], rec.v[k, 2])
    assert s["children_exit"]["agent-2"] == -signal.SIGKILL
    assert s["departures"] == 1  # the crash is reported as a departure; the end is not


def test_relay_outage_sensor_mode_then_packet_mode(tmp_path: Path) -> None:
    # Relay down 3-6 s (links fail, robots switch to sensor mode, flock holds), back up
    # 6-9.5 s (packet mode returns), down again from 9.5 s; robot 4 stops at 10.5 s and
    # is detected with no radio at all.
    cfg = RunConfig(n=6, seed=1, duration=12.5, init_side=25.0,
                    faults=(parse_fault("4:stop@10.5"),))
    s = launch(cfg, tmp_path / "emu", "outage", relay_down=((3.0, 6.0), (9.5, math.inf)))
    assert s["completed"]
    dt = cfg.dt
    before = link_modes(tmp_path / "emu", 2.0, 3.0, dt)
    during = link_modes(tmp_path / "emu", 4.5, 6.0, dt)
    after = link_modes(tmp_path / "emu", 8.0, 9.5, dt)
    print(f"sensor-mode share before {before.mean():.2f}, during outage {during.mean():.2f}, "
          f"after restart {after.mean():.2f}")
    assert during.size and during.mean() > 0.95  # every link in sensor mode
    assert after.size and after.mean() < during.mean() - 0.5  # packet mode is back
    rec = load(tmp_path / "emu")
    healthy = [i for i in range(cfg.n) if i != 4]
    v = rec.v[round(9.4 / dt), healthy]
    assert np.abs(v - v.mean(axis=0)).max() < 2.0, "the flock fell apart during the outage"
    f = s["faults"][0]
    assert f["detected"] and f["first_alarm_s"] > 10.5, (f, s["false_alarms"])


# ------------------------------------------------------------------ real time: start, end


def test_realtime_tick_zero_is_never_missed(tmp_path: Path) -> None:
    # A 2 ms period, shorter than a tick takes here: without the lock-step tick 0 the
    # first deadline (2 ms after the join) is missed by every robot.
    cfg = RunConfig(n=3, seed=0, duration=0.3, dt=0.002, init_side=15.0)
    s = launch(cfg, tmp_path / "emu", "rt0", clock="realtime")
    print(f"2 ms period: {s['deadline_misses']} misses, first at tick {s['first_miss_tick']}")
    assert s["completed"] and s["clock"] == "realtime"
    assert s["first_miss_tick"] != 0
    # The split of the misses: by ticks, whole ticks and the worst robot.
    m, ticks = s["deadline_misses"], s["miss_ticks"]
    assert (m == 0) == (ticks == 0) and ticks <= m <= cfg.n * ticks <= cfg.n * cfg.ticks
    assert s["miss_ticks_all"] <= ticks and ticks <= s["most_misses_one_robot"] * cfg.n
    assert m <= s["most_misses_one_robot"] * cfg.n
    listed = [tuple(map(int, e.split(":"))) for e in s["first_missed_ticks"].split(",") if e]
    assert len(listed) == min(ticks, 40) and all(0 < c <= cfg.n for _, c in listed)
    assert [t for t, _ in listed] == sorted({t for t, _ in listed})
    listed_misses = sum(c for _, c in listed)
    assert listed_misses <= m
    if len(listed) < 40:  # every missed tick is listed
        assert listed_misses == m


def test_realtime_run_starts_and_ends_clean(tmp_path: Path) -> None:
    """A verbose real-time ``fdi run``: its first ticks are not missed, and the normal
    end of the run (robots leaving on the world's stop) is not reported as departures."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fdi.cli", "run", "--n", "3", "--dt", "0.1", "--duration",
           "3", "--realtime", "--verbose", "--no-plots", "--start-method", "forkserver",
           "--listen", free_tcp_endpoint(), "--run-id", "rtend", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    s = json.loads((out / "summary.json").read_text())
    print(f"T = 0.1 s: {s['deadline_misses']} misses, first at tick {s['first_miss_tick']}")
    assert s["completed"] and s["departures"] == 0
    assert s["first_miss_tick"] == -1 or s["first_miss_tick"] >= 5  # ticks 0..4 in time
    said = [ln for ln in err.splitlines()
            if " left" in ln or "gets no commands" in ln or "died" in ln]
    assert not said, said
    # With a 0.1-s period a tick's packets come before its readings (28-29 ticks of 30 on
    # an idle host; fewer on a loaded one), and the agent does the packet side of the tick
    # then (AgentGroup.prepare), off the deadline's path.
    prepared = [int(x) for x in re.findall(
        r"\[agent \d+\] (\d+) of \d+ ticks had their packets before their readings", err)]
    print(f"ticks prepared ahead per agent: {prepared}")
    assert prepared and min(prepared) >= 1, prepared


# ------------------------------------------------------------------ hostile input


class Hostile(BackgroundClient):
    """Publishes garbage on every key of a run until stopped."""

    name = "hostile"

    def __init__(self, endpoint: str, run_id: str, n: int) -> None:
        super().__init__(endpoint, run_id)
        self.n = n
        self.sent = 0
        self.thread.start()

    def payloads(self, rng: random.Random) -> list[bytes]:
        good_tx = wire.encode_tx(1, 5, 10**9, [1.0, 2.0], [0.0, 0.0], [0], [[1.0, 1.0]],
                                 [[0.0, 0.0]], [False])
        return [
            rng.randbytes(rng.randint(0, 64)),
            msgpack.packb({"v": 1, "type": "cmd", "robot": 1, "tick": 3})[:-2],  # truncated
            msgpack.packb({"v": 1, "type": "cmd", "robot": "1", "tick": 3, "u": [0, 0]}),
            msgpack.packb({"v": 1, "type": "cmd", "robot": 1, "tick": 3,
                           "u": [float("nan"), 0.0]}),
            msgpack.packb({"v": 1, "type": "truth", "tick": 0, "t": 0.0, "p": [[1e308]]}),
            b"\x91" * 5000,  # deeply nested arrays
            b"\x00" * (wire.MAX_PAYLOAD + 10),  # huge
            msgpack.packb({"v": 1, "type": "sense", "robot": 999, "tick": 1}),  # unknown id
            good_tx,  # a well-formed packet at a tick far from now
            wire.encode_cmd(1, 10**9, [5.0, 5.0]),
            wire.encode_ctl("stop", 7),
            msgpack.packb({"v": 2, "type": "diag"}),
            msgpack.packb([1, 2, 3]),
        ]

    def keys(self) -> list[str]:
        r = self.run
        ks = [wire.key_truth(r), wire.key_netem_stats(r), *(wire.key_ctl(r, c)
                                                            for c in wire.CTL_NAMES)]
        for i in (*range(self.n), 99, 12345):
            ks += [wire.key_sense(r, i), wire.key_tx(r, i), wire.key_rx(r, i),
                   wire.key_cmd(r, i), wire.key_diag(r, i)]
        ks += [f"fdi/{r}/sense/-1", f"fdi/{r}/cmd/01", f"fdi/{r}/bogus", f"fdi/{r}/tx/x"]
        return ks

    def _open(self) -> zenoh.Session:
        return open_session(ZenohOptions(connect=[self.endpoint], mode="client"))

    def _run(self, session: zenoh.Session) -> None:
        rng = random.Random(7)
        keys, pays = self.keys(), self.payloads(rng)
        while not self.stop.is_set():
            for key in keys:
                session.put(key, rng.choice(pays))
                self.sent += 1
            self.stop.wait(0.005)


def test_hostile_client_changes_nothing(tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    bad = Hostile(ep, "hostile", EVENTFUL.n)
    try:
        s = launch(EVENTFUL, tmp_path / "emu", "hostile", listen=ep)
    finally:
        bad.close()
    assert s["completed"] and bad.sent > 1000
    Simulator(EVENTFUL).run(tmp_path / "sim")
    rej = s["wire_rejected"]
    print("rejected:", rej)
    # No node gave up waiting (a stall) and none failed inside: hostile traffic is
    # rejected message by message, it never derails the clock.
    gave_up = {f"{who}.{r}": c for who, v in rej.items() for r, c in v.items()
               if r in ("stall", "missing_diag", "internal")}
    assert not gave_up, rej
    assert_same_record(tmp_path / "emu", tmp_path / "sim")
    for who in ("world", "agents", "recorder"):
        assert sum(rej[who].values()) > 0, who
    reasons = set().union(*(set(v) for v in rej.values()))
    assert {"msgpack", "too_large", "type", "nonfinite", "id_range"} <= reasons, reasons
    assert "wrong_tick" in reasons


# ------------------------------------------------------------------ Ctrl-C on fdi run


def _children(pid: int) -> set[int]:
    """Every descendant of pid (from /proc), so a grandchild counts too."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for k in map(int, kids):
            if k not in out:
                out.add(k)
                todo.append(k)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigint_stops_every_child_fast(tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fdi.cli", "run", "--n", "3", "--duration", "60",
           "--listen", ep, "--run-id", "sigint", "--out", str(out), "--no-plots"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    kids: set[int] = set()
    try:
        # Bounded wait for the run to be recording (the spawn start takes a while).
        end = time.monotonic() + 90.0
        while time.monotonic() < end and proc.poll() is None:
            if (out / "frames.f64").exists() and (out / "frames.f64").stat().st_size > 0:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        assert (out / "frames.f64").stat().st_size > 0, "the run never started"
        kids = _children(proc.pid)
        assert len(kids) >= 6  # router, world, relay, 3 agents
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        proc.wait(5.0)
        took = time.monotonic() - t0
        end = time.monotonic() + 2.0
        while any(_alive(k) for k in kids) and time.monotonic() < end:
            time.sleep(0.02)
        orphans = [k for k in kids if _alive(k)]
        print(f"launcher exited {took:.2f} s after SIGINT, code {proc.returncode}")
        assert took < 2.0
        assert not orphans
        assert proc.returncode == 130
        rec = load(out)
        assert rec.p.shape[0] > 0 and not rec.complete
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5.0)
        for k in kids:
            if _alive(k):
                os.kill(k, signal.SIGKILL)
        proc.communicate()


def test_recorder_gives_up_on_a_world_that_left_without_its_end_of_run() -> None:
    """The recorder's wait for the world's final truth and stop message is bounded once
    the world has left (a SIGTERMed world ends with an early stop the recorder ignores;
    a lost message must not hang ``fdi run`` or ``fdi record`` for ever)."""
    gone, give_up = recorder.world_went_silent(True, None, 100.0)
    assert (gone, give_up) == (None, False)
    gone, give_up = recorder.world_went_silent(False, None, 100.0)
    assert (gone, give_up) == (100.0, False)
    gone, give_up = recorder.world_went_silent(False, gone, 100.0 + recorder.WORLD_SILENT_S)
    assert not give_up
    gone, give_up = recorder.world_went_silent(False, gone, 100.1 + recorder.WORLD_SILENT_S)
    assert give_up and gone == 100.0
