"""The world process (``fdi world``): the pure ``World`` behind Zenoh.

It owns the run's configuration and serves it on ``fdi/<run>/ctl/config`` (a queryable),
waits until every robot's agent, the relay and the recorder have joined (liveliness),
then ticks:
``truth(k)`` (state of tick k with the inputs of step k-1 -> k), ``sense/<i>(k)``, wait for
``cmd/<i>(k)``, step. See ``fdi.node_base`` for the clock protocol.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from fdi import wire
from fdi.node_base import (
    CLOCKS,
    KEEP,
    KEEP_STEP,
    Node,
    NodeError,
    NodeOptions,
    ServedConfig,
    UnreachableError,
    run_node,
)
from fdi.scenario import RunConfig
from fdi.world.world import World

LINGER_S = 2.0  # s, the world's wait for the robots to leave after its stop
START_TICKS = 50  # ticks 0..START_TICKS-1 are the start, whose misses are counted apart
FIRST_MISSED = 40  # missed ticks the summary lists, with how many robots missed each


@dataclass(frozen=True)
class _Ticking:
    """What a tick's publishing needs: the truth and sense publishers, and how many
    truths are kept for a resync."""

    pub_truth: Any
    pub_sense: list[Any]
    truth_depth: int


class WorldNode(Node):
    """The world behind Zenoh. In lock-step the message that completes a tick (the last
    command, or a departure) steps it and publishes the next, on Zenoh's receive thread
    (docs/design.md §9.8), and the main thread supervises; in real time the main thread
    keeps the clock."""

    role = "world"

    def __init__(self, config: RunConfig, options: NodeOptions,
                 stop_event: threading.Event | None = None, *, clock: str = "lockstep",
                 wait_relay: bool = True, wait_recorder: bool = True) -> None:
        super().__init__(options, stop_event)
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.config = config
        self.clock = clock
        self.wait_relay = wait_relay
        self.wait_recorder = wait_recorder
        self.served = ServedConfig.of(config, clock)
        self._served_payload = self.served.encode()
        self.world = World(config.world_params())
        self._cmd_ids = {wire.key_cmd(self.run_id, i): i for i in range(config.n)}
        n = config.n
        self.n = n
        # State shared with the callbacks (under self.cond):
        self.k_wait = -1  # the tick whose commands are awaited
        self.closed = False  # True once tick k_wait's commands were taken (deadline passed)
        self.cmd = np.zeros((n, 2))
        self.got = np.zeros(n, dtype=bool)
        self.next_tick = 0  # the next tick to publish (relay serving bookkeeping)
        self.relay_from: int | None = None  # first tick the live relay is known to serve
        self.miss_per_tick = np.zeros(config.ticks, dtype=np.int64)  # real time
        self.miss_per_robot = np.zeros(config.n, dtype=np.int64)
        self.departures = 0  # agents that left mid-run (a crash, not the end)
        self.time_publish = 0.0  # s spent encoding and publishing truth and sense
        self.time_wait = 0.0  # s spent waiting for commands
        self.late_cmds = 0
        self.held_late = 0  # late commands held from the next step on (real time)
        self.ended = False  # the end-of-run stop is out: nodes leaving now is normal
        self.failed: str | None = None  # why the run was given up (router or agents gone)
        self.no_agents_since: float | None = None
        self.expected = np.zeros(n, dtype=bool)  # robots expected to answer tick k_wait
        self.finished = False  # the last tick is stepped
        self._ticking: _Ticking | None = None
        self.u_prev = np.zeros((n, 2))  # the inputs truth(k) reports (of step k-1 -> k)
        self.ucmd_prev = np.zeros((n, 2))
        self.t_start = self.last_progress = 0.0  # monotonic s: the clock's start, a log
        self.t_wait = 0.0  # perf_counter s: the current tick's readings went out

    # ------------------------------------------------------------------ callbacks
    def _on_cmd(self, key: str, payload: bytes) -> None:
        i = self._cmd_ids.get(key)
        msg = wire.fast_cmd(payload, i, self.n) if i is not None else None
        if msg is None:
            got = self.decode(key, payload, "cmd", self.n)
            if got is None:
                return
            i, msg = got
        assert i is not None
        if msg.tick != self.k_wait or self.closed:
            # Late (an answer after its tick was stepped) or a tick no agent could answer;
            # after an outage most likely a copy put again (counted `resent`, not late).
            late = 0 <= self.k_wait - msg.tick < 4 and not self.resending()
            self._count("late_cmd" if late else "wrong_tick")
            self.late_cmds += int(late)
            if late and self.clock == "realtime":
                # Real time: the actuator holds it from the next step (docs/design.md §3.7).
                self.held_late += int(self.world.hold_late(i, msg.tick, msg.u))
            return
        if self.got[i]:
            self._count("duplicate")
            return
        self.cmd[i] = msg.u
        self.got[i] = True
        self._step_ready()

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        if role == "netem":
            # The relay's token is declared after its subscriptions: every tick published
            # from now on reaches it, so it serves ticks >= next_tick.
            self.relay_from = self.next_tick if alive else None
            # Leaving after the last tick's delivery is the relay's normal end.
            if alive or not (self.ended or self.next_tick >= self.config.ticks):
                self.log(f"relay {'joined' if alive else 'left'} (tick {self.next_tick})")
        elif (role == "agent" and not alive and self.k_wait >= 0 and not self.ended
              and self.k_wait < self.config.ticks - 1):
            # Leaving in the last tick or after the stop is the normal end of a run.
            self.departures += 1
            self.log(f"agent {i} left at tick {self.k_wait}: its robot gets no commands")
        if role == "agent" and not alive:
            self._step_ready()  # the tick may wait for that agent only

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(wire.key_ctl(self.run_id, "config"), self._served_payload)
        except Exception as exc:  # a querier that went away must not kill the thread
            self._internal(exc)

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        s = self.open()
        try:
            run, n = self.run_id, self.n
            self.subscribe(wire.key_cmd_all(run), self._on_cmd)
            self._entities.append(s.declare_queryable(wire.key_ctl(run, "config"),
                                                      self._on_query))
            pub_truth = self.publisher(wire.key_truth(run))
            pub_sense = [self.publisher(wire.key_sense(run, i)) for i in range(n)]
            pub_start = self.publisher(wire.key_ctl(run, "start"))
            pub_stop = self.publisher(wire.key_ctl(run, "stop"))
            self.watch_alive(n)
            self.declare_alive()
            if not self._wait_join():
                return self._result(0, 0.0, interrupted=True)
            pub_start.put(wire.encode_ctl("start", 0, {"n": n, "ticks": self.config.ticks,
                                                       "clock": self.clock}))
            t0 = time.perf_counter()
            k, interrupted = self._loop_or_fail(pub_truth, pub_sense)
            wall = time.perf_counter() - t0
            res = self._result(k, wall, interrupted=interrupted)
            info = {key: val for key, val in res.items()
                    if isinstance(val, int | float | str | bool) and len(key) < 64}
            info.update({f"rej.{r}": c for r, c in self.rejects.as_dict().items()})
            with self.cond:
                self.ended = True
            self.kept.put(pub_stop, k, wire.encode_ctl("stop", k, dict(
                list(info.items())[:wire.MAX_INFO])))
            if not interrupted:
                # Linger (at most LINGER_S) until the robots have left on the stop: closing
                # the session at once can lose the last truth and the stop in a busy
                # router (docs/design.md §3.5).
                with self.cond:
                    self._linger()
            return res
        finally:
            self.close()

    @property
    def deadline_misses(self) -> int:
        """Robot-ticks whose command missed its real-time deadline."""
        return int(self.miss_per_tick.sum())

    def resync_tick(self) -> int:
        return max(0, self.k_wait)

    def _truth_depth(self) -> int:
        """Truths kept for a resync: in real time the world ticks on through an outage,
        and the recorder needs every truth of it (up to ``stall_timeout``)."""
        if self.clock != "realtime":
            return KEEP
        return KEEP + int(np.ceil(max(self.opts.stall_timeout, 0.0) / self.config.dt))

    def _loop_or_fail(self, pub_truth: zenoh.Publisher, pub_sense: list[zenoh.Publisher]
                      ) -> tuple[int, bool]:
        """``_loop``; given up (``failed`` set, interrupted) when the run is out of
        reach: the world never steps robots without commands and calls it a run."""
        try:
            return self._loop(pub_truth, pub_sense)
        except UnreachableError as exc:
            self.failed = str(exc)
            self.log(f"tick {self.k_wait}: {exc}: stopping the run (no robot steps "
                     "without commands)")
            return max(0, self.k_wait), True
        finally:
            with self.cond:
                self._ticking = None  # no callback steps a tick after the loop's end

    def _linger(self) -> None:
        """Wait (at most LINGER_S on the bus) for the robots to leave on the stop; cut
        off, the wait pauses until the router is back (the stop is put again then) or
        ``stall_timeout`` passed (under ``self.cond``)."""
        try:
            self.wait_until(lambda: self.alive.count("agent") == 0, LINGER_S)
        except UnreachableError as exc:
            self.log(f"after the last tick: {exc}: the end of the run reached nobody")

    def _check_agents(self) -> None:
        """Raise UnreachableError once no agent has been reachable for longer than
        ``stall_timeout`` (under ``self.cond``)."""
        if self.alive.ids["agent"]:
            self.no_agents_since = None
            return
        now = time.monotonic()
        if self.no_agents_since is None:
            self.no_agents_since = now
            self.log(f"tick {self.k_wait}: no agent reachable: waiting for one")
        limit = self.opts.stall_timeout
        if limit > 0 and now - self.no_agents_since > limit:
            raise UnreachableError(f"no agent reachable for {now - self.no_agents_since:.1f}"
                                   f" s (stall timeout {limit:g} s)")

    def _joined(self) -> bool:
        a = self.alive
        return (a.count("agent") >= self.n and (not self.wait_relay or a.has("netem"))
                and (not self.wait_recorder or a.has("recorder")))

    def _wait_join(self) -> bool:
        """Wait, printing who is missing, until every robot and the relay have joined."""
        t0 = time.monotonic()
        with self.cond:
            while not self._joined():
                if self.stopping():
                    return False
                waited = time.monotonic() - t0
                if self.opts.join_timeout > 0 and waited > self.opts.join_timeout:
                    raise NodeError(self._join_status() + f" after {waited:.0f} s: giving up")
                status = self._join_status()
                self.log(status, every=5.0, key="join:" + status)  # on change, or every 5 s
                self.cond.wait(0.1)
        self.log(self._join_status() + ": starting")
        return True

    def _join_status(self) -> str:
        a = self.alive
        parts = [f"{a.count('agent')}/{self.n} agents joined"]
        if self.wait_relay:
            parts.append("relay " + ("up" if a.has("netem") else "missing"))
        if self.wait_recorder:
            parts.append("recorder " + ("up" if a.has("recorder") else "missing"))
        return ", ".join(parts)

    def _loop(self, pub_truth: zenoh.Publisher, pub_sense: list[zenoh.Publisher]
              ) -> tuple[int, bool]:
        n = self.n
        self._ticking = _Ticking(pub_truth, pub_sense, self._truth_depth())
        self.u_prev = np.zeros((n, 2))
        self.ucmd_prev = np.zeros((n, 2))
        self.t_start = self.last_progress = time.monotonic()
        if self.clock == "realtime":
            return self._loop_realtime()
        return self._loop_lockstep()

    def _open_tick(self, k: int, realtime: bool) -> int | None:
        """Tick k's bookkeeping before its readings go out (under self.cond): the robots
        expected to answer it, and the rx tick its senses announce (None: none)."""
        self.k_wait = k
        self.closed = False
        self.got[:] = False
        self.expected[:] = False
        self.expected[list(self.alive.ids["agent"])] = True
        self.next_tick = k + 1
        rf = self.relay_from
        return k - 1 if (not realtime and k > 0 and rf is not None and rf <= k - 1) else None

    def _encoded(self, k: int, rx_tick: int | None) -> tuple[bytes, list[bytes]]:
        """Tick k's truth and every robot's sense payload."""
        w = self.world
        obs = w.observe()
        lp, lv = w.leader_state()
        truth = wire.encode_truth(k, w.t, w.p, w.v, self.u_prev, lp, lv, self.ucmd_prev,
                                  check=False)
        return truth, wire.observation_to_senses(obs, rx_tick)

    def _put_senses(self, k: int, senses: list[bytes]) -> None:
        t = self._ticking
        assert t is not None
        for i, payload in enumerate(senses):
            self.kept.put(t.pub_sense[i], k, payload, KEEP_STEP)

    def _close_tick(self, k: int, realtime: bool) -> None:
        """Tick k's commands taken and the robots stepped (under self.cond): a command
        that did not come is zero (its agent is gone) or, in real time, missed its
        deadline and is held (docs/design.md §3.7)."""
        w, n = self.world, self.n
        alive = np.zeros(n, dtype=bool)
        alive[list(self.alive.ids["agent"])] = True
        got = self.got.copy()
        u = np.where(got[:, None], self.cmd, 0.0)
        # The --late draws hold a received command; a robot whose agent is gone gets zero
        # and coasts.
        drawn = w.late_mask(k) & got
        miss = self.expected & alive & ~got if realtime else np.zeros(n, dtype=bool)
        late = drawn | miss
        self.miss_per_tick[k] = int(miss.sum())
        self.miss_per_robot += miss
        self.closed = True
        w.step(u, late, delayed=drawn)  # a real miss is held when it comes (_on_cmd)
        self.u_prev = w.u_applied.copy()
        self.ucmd_prev = np.where(miss[:, None], w.u_held, u)
        now = time.monotonic()
        if now - self.last_progress >= 2.0:
            self.last_progress = now
            rate = (k + 1) / (now - self.t_start)
            self.log(f"tick {k + 1}/{self.config.ticks}, {rate:.0f} ticks/s, "
                     f"{self.alive.count('agent')}/{n} agents, relay "
                     f"{'up' if self.alive.has('netem') else 'down'}"
                     + (f", {self.deadline_misses} deadline misses" if realtime else ""))

    def _put_last_truth(self) -> None:
        """The state after the last step (the recorder's last frame)."""
        t, w = self._ticking, self.world
        assert t is not None
        lp, lv = w.leader_state()
        self.kept.put(t.pub_truth, self.config.ticks, wire.encode_truth(
            self.config.ticks, w.t, w.p, w.v, self.u_prev, lp, lv, self.ucmd_prev))

    # ------------------------------------------------------------------ lock-step
    def _start_tick(self, k: int) -> None:
        """Lock-step: tick k's truth and senses out (under self.cond)."""
        t = self._ticking
        assert t is not None
        t_pub = time.perf_counter()
        truth, senses = self._encoded(k, self._open_tick(k, False))
        self.kept.put(t.pub_truth, k, truth, t.truth_depth)
        self._put_senses(k, senses)
        self.t_wait = time.perf_counter()
        self.time_publish += self.t_wait - t_pub

    def _answered(self) -> bool:
        """Lock-step: every robot expected at tick ``k_wait`` whose agent is still alive
        has sent its command, and some agent is (under self.cond)."""
        ids = self.alive.ids["agent"]
        return bool(ids) and all(self.got[i] or i not in ids
                                 for i in self.expected.nonzero()[0])

    def _step_ready(self, stalled: int | None = None) -> None:
        """Lock-step: step tick ``k_wait`` if it is answered, or if it is ``stalled``
        (the tick whose missing commands were given up), and start the next (under
        self.cond, on whichever thread completed it: the last command's callback, a
        departure's, or the main thread after a stall)."""
        def work() -> None:
            k = self.k_wait
            if self.closed or not (stalled == k or self._answered()):
                return
            self.time_wait += time.perf_counter() - self.t_wait
            self._close_tick(k, False)
            if k + 1 < self.config.ticks:
                self._start_tick(k + 1)
            else:
                self._put_last_truth()
                self.finished = True
                self.cond.notify_all()

        if self._ticking is not None and self.clock == "lockstep" and not self.finished:
            self.act_on_message(work)

    def _loop_lockstep(self) -> tuple[int, bool]:
        """Lock-step: tick 0 goes out from here; then the message that completes a tick
        steps it and starts the next (``_step_ready``), and this thread supervises: the
        end, a failure, a tick unanswered for ``stall_timeout`` (counted ``stall``; the
        robots step without the missing commands), no agent reachable for that long
        (``UnreachableError``)."""
        with self.cond:
            self._start_tick(0)
            self._step_ready()
            while self.wait_until(self._supervised, None):
                self.raise_failure()
                if self.finished:
                    return self.config.ticks, False
                k = self.k_wait
                self.forget_overdue()
                if not self._unanswered(k):
                    break
                self._step_ready(stalled=k)
            return self.k_wait, True

    def _supervised(self) -> bool:
        """Lock-step: whether the main thread has something to do (under self.cond): the
        end, a failure, a tick unanswered for ``stall_timeout``; raises when no agent has
        been reachable for that long."""
        self._check_agents()
        return (self.failure is not None or self.finished
                or self.tick_overdue(self.k_wait))

    def _unanswered(self, k: int) -> bool:
        """After ``stall_timeout`` without every command of tick k (under self.cond): if
        every agent is gone, wait out the rest of it (``_check_agents`` then raises)
        rather than step robots without commands; else count and log the stall. False:
        the node stops."""
        if self.stopping():
            return False
        if not self.alive.ids["agent"]:
            def agents_back() -> bool:
                self._check_agents()
                return bool(self.alive.ids["agent"])

            self.wait_until(agents_back, None)
            if self.stopping():
                return False
        if self._answered():
            return True
        missing = [int(i) for i in np.flatnonzero(self.expected & ~self.got)
                   if i in self.alive.ids["agent"]]
        self._count("stall")
        self.log(f"tick {k}: no command from agents {missing} within "
                 f"{self.opts.stall_timeout:g} s; stepping without them")
        return True

    # ------------------------------------------------------------------ real time
    def _loop_realtime(self) -> tuple[int, bool]:
        cfg = self.config
        t = self._ticking
        assert t is not None
        for k in range(cfg.ticks):
            with self.cond:
                self._open_tick(k, True)
            t_pub = time.perf_counter()
            truth, senses = self._encoded(k, None)
            if k > 0:
                # Stepped and encoded ahead when the commands came early: the readings
                # of tick k go out at its start, t_start + k T, before truth (the
                # recorder can wait, the agents' period has started).
                self._wait_for(self.t_start + k * cfg.dt)
                t_pub = time.perf_counter()
                self._put_senses(k, senses)
                self.kept.put(t.pub_truth, k, truth, t.truth_depth)
            else:
                self.kept.put(t.pub_truth, k, truth, t.truth_depth)
                self._put_senses(k, senses)
            deadline = self.t_start + (k + 1) * cfg.dt
            t_wait = time.perf_counter()
            self.time_publish += t_wait - t_pub
            with self.cond:
                if k > 0:
                    self._wait_realtime(deadline)
                else:  # tick 0: every node's first tick
                    self._wait_first()
                if self.stopping():
                    return k, True
                self.time_wait += time.perf_counter() - t_wait
                self._close_tick(k, True)
            if k == 0:
                # The clock starts now that every agent has done its first tick: tick 1's
                # deadline is one period from here (docs/design.md §3.3).
                self.t_start = time.monotonic() - cfg.dt
        self._put_last_truth()
        return cfg.ticks, False

    def _wait_first(self) -> None:
        """Real time, tick 0: wait, as lock-step does, for every agent's first command
        (under self.cond)."""
        def answered() -> bool:
            self._check_agents()
            return self._answered()

        if not self.wait_until(answered, self.stall_limit()):
            self._unanswered(0)

    def _wait_realtime(self, deadline: float) -> None:
        def done() -> bool:
            ids = self.alive.ids["agent"]
            return all(self.got[i] or i not in ids for i in self.expected.nonzero()[0])

        # Commands may arrive until the tick's deadline; then wait out the rest of the
        # period so the world ticks at wall-clock rate (cut off, on held commands).
        self._check_agents()
        self.wait_until(done, deadline - time.monotonic(), poll=0.02, outage_pauses=False)

    def _wait_for(self, when: float) -> None:
        """Sleep until monotonic time ``when`` (or a stop): the start of a real-time
        tick whose step was done ahead."""
        # No message ends this sleep: only the time or a stop does.
        with self.cond, self.waiting_for(self.stop_event.is_set):
            while not self.stopping():
                left = when - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(left)

    def _result(self, k: int, wall: float, *, interrupted: bool) -> dict[str, Any]:
        missed = np.flatnonzero(self.miss_per_tick)
        return {
            "role": "world", "clock": self.clock, "ticks": k, "wall_s": wall,
            "steps_per_s": k / wall if wall > 0 else 0.0,
            "deadline_misses": self.deadline_misses, "late_cmds": self.late_cmds,
            "held_late": self.held_late, "hold_expired": self.world.hold_expired,
            "deadline_miss_rate": (self.deadline_misses / max(1, k * self.n)),
            "start_misses": int(self.miss_per_tick[:START_TICKS].sum()),
            "first_miss_tick": int(missed[0]) if missed.size else -1,
            "start_miss_per_tick": self.miss_per_tick[:min(k, START_TICKS)].tolist(),
            # Whole ticks missed (the world or the host stalled) against one slow robot.
            "miss_ticks": int(np.count_nonzero(self.miss_per_tick)),
            "miss_ticks_all": int(np.count_nonzero(self.miss_per_tick == self.n)),
            "most_misses_one_robot": int(self.miss_per_robot.max(initial=0)),
            # "tick:robots" of the first missed ticks: where in the run the misses fall.
            "first_missed_ticks": ",".join(f"{t}:{self.miss_per_tick[t]}"
                                           for t in missed[:FIRST_MISSED]),
            "departures": self.departures,
            "interrupted": interrupted, "failed": self.failed,
            "outages": self.outages, "outage_s": round(self.cut_off_s(), 3),
            "publish_s": self.time_publish, "wait_s": self.time_wait,
            "rejected": self.rejects.as_dict(),
        }


def main(config: RunConfig, options: NodeOptions | None = None,
         stop_event: threading.Event | None = None, *, clock: str = "lockstep",
         wait_relay: bool = True, wait_recorder: bool = True) -> dict[str, Any]:
    """Run the world of ``config`` until its duration is done or it is stopped; returns
    its counters (ticks, wall time, deadline misses, rejects)."""
    opts = options or NodeOptions()

    def body(stop: threading.Event) -> dict[str, Any]:
        node = WorldNode(config, opts, stop, clock=clock, wait_relay=wait_relay,
                         wait_recorder=wait_recorder)
        return node.run()

    return run_node(body, stop_event)
