"""The recorder node (``fdi record --out DIR``): a run's record from the bus.

It joins a run like any node: fetches the run's configuration from the world, subscribes
to ``truth``, ``diag/*``, ``netem/stats`` and ``ctl/*``, then declares its liveliness token
(the world waits for it as it waits for the relay, so no tick is missed). Tick k is
recorded once ``truth(k)``, ``truth(k+1)`` (the inputs of step k) and the ``diag(k)`` of
every live agent are in, through the :class:`~fdi.monitor.RunObserver` that ``fdi sim``
feeds: the same run directory (params, frames, links, events, summary.json, figures), and
with the same seed a lock-step run's record equals the simulator's. It ends when the
world's final truth and end-of-run ``stop`` are in, or gives up (partial record) when the
world left without them. ``fdi run`` runs this very node inside its launcher.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from fdi import wire
from fdi.monitor import RunObserver
from fdi.node_base import CLOCKS, Node, NodeError, NodeOptions, ServedConfig, run_node

REALTIME_LAG = 25  # ticks the recorder waits for a late diag before going on without it
TICK_LIMIT = 4 * REALTIME_LAG  # a message this far ahead of the newest truth is bogus
# How long the recorder waits, once the world has left, for the world's last truth and
# its stop message before it gives up on them (a lost message must not hang the recorder
# for ever; the record keeps what did arrive).
WORLD_SILENT_S = 5.0


def world_went_silent(world_alive: bool, gone_since: float | None, now: float,
                      grace: float = WORLD_SILENT_S) -> tuple[float | None, bool]:
    """``(gone_since, give_up)``: when the world was first seen gone, and whether that
    is more than ``grace`` seconds ago (the caller checks for a finished run first)."""
    if world_alive:
        return None, False
    since = now if gone_since is None else gone_since
    return since, now - since > grace


class AlarmLog:
    """The alarms each robot has raised so far: a diag message carries a robot's whole
    set of flagged neighbours, the record wants each alarm once, at its first tick."""

    def __init__(self, n: int) -> None:
        self.flagged = [set[int]() for _ in range(n)]

    def new_alarms(self, msgs: dict[int, wire.DiagMsg]) -> np.ndarray:
        """The ``(by, on)`` pairs (k, 2) flagged for the first time in ``msgs``, by robot
        then neighbour."""
        out = []
        for i in sorted(msgs):
            now = {int(x) for x in msgs[i].alarms}
            out.extend((i, j) for j in sorted(now - self.flagged[i]))
            self.flagged[i] |= now
        return np.array(out, dtype=np.int64).reshape(-1, 2)


class RecorderNode(Node):
    """Records a run from ``truth``, ``diag/*``, ``netem/stats`` and ``ctl/*``.

    ``config``/``clock``: known in advance (the launcher), else fetched from the world.
    ``crashes``: (robot, time s) of the crash faults the launcher injects, counted as
    faulty robots. Use :meth:`join` then :meth:`record` (or :meth:`run` for both plus the
    summary and figures).
    """

    role = "recorder"

    def __init__(self, out_dir: str | Path, options: NodeOptions,
                 stop_event: threading.Event | None = None, *,
                 crashes: tuple[tuple[int, float], ...] = (), plots: bool = True) -> None:
        super().__init__(options, stop_event)
        self.out_dir = Path(out_dir)
        self.crashes = crashes
        self.plots = plots
        self.served: ServedConfig | None = None
        self.observer: RunObserver | None = None
        self.n: int | None = None
        self.ticks = 0
        self.clock = "lockstep"
        # Shared with the callbacks (under self.cond):
        self.truth: dict[int, wire.TruthMsg] = {}
        self.diag: dict[int, dict[int, wire.DiagMsg]] = {}
        self._diag_ids: dict[str, int] = {}  # diag key -> robot, once the config is known
        self.core_rejected: dict[int, dict[str, Any]] = {}
        self.dead: set[int] = set()
        self.next_k = 0
        self.newest = -1
        self.stop_info: dict[str, Any] | None = None
        self.start_seen = False
        self.stats: wire.NetemStatsMsg | None = None
        self.blocked_since: float | None = None
        self.final: wire.TruthMsg | None = None
        self.world_gone: float | None = None
        self.gave_up: str | None = None
        self.alarms: AlarmLog | None = None
        self.progress_at = time.monotonic()  # when a tick was last recorded
        self.recording = False  # the callbacks record: from join() to close_record()

    # ------------------------------------------------------------------ callbacks
    def _on_truth(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "truth", self.n)
        if got is None:
            return
        msg = got[1]
        if not self.next_k <= msg.tick <= self.ticks or msg.tick > self.newest + TICK_LIMIT:
            self._wrong_tick("truth", msg.tick)
            return
        self.truth[msg.tick] = msg
        self.newest = max(self.newest, msg.tick)
        self._record_ready()

    def _on_diag(self, key: str, payload: bytes) -> None:
        i = self._diag_ids.get(key)
        msg = wire.fast_diag(payload, i, self.n) if i is not None else None
        if msg is None:
            got = self.decode(key, payload, "diag", self.n)
            if got is None:
                return
            i, msg = got
        if (self.clock == "realtime" and 0 <= msg.tick < self.next_k
                and self.next_k - msg.tick <= TICK_LIMIT):
            self._count("late_diag")  # its tick went on without it (real time): no news
            return
        if not self.next_k <= msg.tick < self.ticks or msg.tick > self.newest + TICK_LIMIT:
            self._wrong_tick(f"diag/{i}", msg.tick)
            return
        self.diag.setdefault(msg.tick, {})[i] = msg
        self._record_ready()

    def _wrong_tick(self, what: str, tick: int) -> None:
        self._count("wrong_tick")
        self.log(f"{what} for tick {tick} rejected: recording tick {self.next_k}, newest "
                 f"truth {self.newest}", every=5.0, key="wrongtick")

    def _on_stats(self, key: str, payload: bytes) -> None:
        got = self.decode(key, payload, "netem_stats", self.n)
        if got is not None and (self.stats is None or got[1].tick >= self.stats.tick):
            self.stats = got[1]

    def _on_ctl(self, key: str, payload: bytes) -> None:
        got = self.decode_ctl(key, payload, self.n)
        if got is None:
            return
        name, msg = got
        if name == "start":
            self.start_seen = True
        elif name == "stop" and msg.tick == self.ticks:
            self.stop_info = dict(msg.info)  # the world's end of run (others ignored)

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        if role == "agent":
            (self.dead.discard if alive else self.dead.add)(i)
            if self.start_seen and self.newest + 1 < self.ticks and self.stop_info is None:
                self.log(f"agent {i} {'joined' if alive else 'left'} (newest truth "
                         f"{self.newest})")

    # ------------------------------------------------------------------ joining
    def join(self) -> ServedConfig:
        """Open the session, fetch the run's configuration from the world, set up the
        record and subscribe; the token goes last (the world then starts)."""
        self.open()
        self.watch_alive()
        served = self.fetch_config()
        if served.clock not in CLOCKS:  # pragma: no cover - ServedConfig.decode checks
            raise NodeError(f"unknown clock {served.clock!r}")
        cfg = served.config
        self.served = served
        self.n, self.ticks, self.clock = cfg.n, cfg.ticks, served.clock
        self.alarms = AlarmLog(cfg.n)
        try:
            self.observer = RunObserver(cfg, self.out_dir, thresholds=served.thresholds)
        except OSError as exc:
            raise NodeError(f"cannot write the record to {self.out_dir}: {exc} (uid "
                            f"{os.getuid()} must be able to write there)") from None
        self.observer.add_crashes(self.crashes)
        with self.cond:
            self.recording = True
        run = self.run_id
        self.subscribe(wire.key_truth(run), self._on_truth)
        self._diag_ids = {wire.key_diag(run, i): i for i in range(cfg.n)}
        self.subscribe(wire.key_diag_all(run), self._on_diag)
        self.subscribe(wire.key_netem_stats(run), self._on_stats)
        self.subscribe(wire.key_ctl_all(run), self._on_ctl)
        self.declare_alive()
        self.log(f"recording run {run!r} ({cfg.n} robots, {cfg.ticks} ticks, "
                 f"{served.clock}) to {self.out_dir}")
        return served

    # ------------------------------------------------------------------ recording
    @property
    def finished(self) -> bool:
        """The world's final truth and end-of-run stop are in and every tick recorded."""
        return self.final is not None and self.stop_info is not None

    def _complete(self, k: int) -> bool:
        """Whether tick k's messages are in (called under ``self.cond``; no side effects):
        its truth, the next one and every live agent's diag; in real time a diag that
        is ``REALTIME_LAG`` ticks late is not waited for (the agent skipped the tick)."""
        if k not in self.truth or k + 1 not in self.truth or self.n is None:
            return False
        have = self.diag.get(k, {})
        if all(i in have or i in self.dead for i in range(self.n)):
            return True
        return self.clock == "realtime" and (self.newest >= k + REALTIME_LAG
                                             or self.stop_info is not None)

    def _ready(self, k: int) -> bool:
        if self._complete(k):
            return True
        if k not in self.truth or k + 1 not in self.truth:
            return False
        have = self.diag.get(k, {})
        assert self.n is not None
        missing = [i for i in range(self.n) if i not in have and i not in self.dead]
        now = time.monotonic()
        if self.blocked_since is None or self.cut_off:
            self.blocked_since = now  # cut off from the router: the wait pauses
        if now - self.blocked_since > self.opts.stall_timeout:
            self._count("missing_diag")
            self.log(f"tick {k}: no diag from agents {missing} within "
                     f"{self.opts.stall_timeout:g} s; recording without them", every=5.0,
                     key="missdiag")
            return True
        return False

    def _news(self) -> bool:
        """Whether the next tick can be recorded, or the run's end is in (no side
        effects). A tick that waits for a late diag is recorded on the step's timeout."""
        k = self.next_k
        if self.finished or (k >= self.ticks and self.ticks in self.truth):
            return True
        return k < self.ticks and self._complete(k)

    def _record_ready(self) -> None:
        """Record the ticks a message has completed, in its callback (under
        ``self.cond``; docs/design.md §3.4): the main thread's :meth:`step` is woken only
        by the run's end, and does the rest (a diag overdue, an outage, a silent world)
        on its timeout."""
        if self.recording and self._news():
            self.act_on_message(self._advance_now)

    def _advance_now(self) -> None:
        if self.advance():
            self.progress_at = time.monotonic()

    def advance(self) -> int:
        """Record every tick that is complete (called under ``self.cond``); returns how
        many."""
        done = 0
        while self.next_k < self.ticks and self._ready(self.next_k):
            self._record(self.next_k)
            self.blocked_since = None
            done += 1
        if self.next_k >= self.ticks and self.ticks in self.truth:
            self.final = self.truth[self.ticks]
        return done

    def _record(self, k: int) -> None:
        assert self.observer is not None and self.alarms is not None and self.n is not None
        T, T1 = self.truth.pop(k), self.truth[k + 1]
        diags = self.diag.pop(k, {})
        for i, d in diags.items():
            if d.rejected is not None:
                self.core_rejected[i] = d.rejected
        links = wire.diags_to_links(diags)
        u_cmd = T1.u_cmd if T1.u_cmd is not None else np.zeros((self.n, 2))
        self.observer.tick(k, T.t, T.p, T.v, T1.u, u_cmd, self.alarms.new_alarms(diags),
                           links)
        self.next_k = k + 1

    def resync_tick(self) -> int:
        return self.next_k

    def _check_world(self) -> None:
        """Give up (``gave_up`` set) when the world left without its end of run and
        ``WORLD_SILENT_S`` passed (called under ``self.cond``)."""
        gone_since, give_up = world_went_silent(self.alive.has("world") or not self.start_seen,
                                                self.world_gone, time.monotonic())
        self.world_gone = gone_since
        if give_up:
            have_truth = self.final is not None or self.ticks in self.truth
            self.gave_up = (
                f"the world left, but its end of run never reached the recorder within "
                f"{WORLD_SILENT_S:g} s (final truth {'in' if have_truth else 'missing'}, "
                f"stop {'in' if self.stop_info is not None else 'missing'}; recorder "
                f"rejections {self.rejects.as_dict() or 'none'})")

    def step(self, timeout: float = 0.05) -> bool:
        """Wait up to ``timeout`` s for news and record what is complete; False once the
        run is over (finished, given up or stopped)."""
        with self.cond:
            if not self._news():
                with self.waiting_for(self._news):
                    self.cond.wait(timeout)
            self.raise_failure()
            self.check_reachable()
            now = time.monotonic()
            if self.advance() or self.cut_off:
                self.progress_at = now
            if self.finished:
                return False
            # No tick recorded for a while after an outage: a copy may have been lost.
            self.request_resync(now - self.progress_at)
            self._check_world()
            return self.gave_up is None and not self.stopping()

    def record(self) -> bool:
        """Record until the run is over; True if it finished (every tick recorded and
        the world's end of run in)."""
        while self.step():
            pass
        return self.finished

    # ------------------------------------------------------------------ the end
    def summary(self, **extra: Any) -> dict[str, Any]:
        """The run's summary (call once :meth:`record` returned True)."""
        assert self.observer is not None and self.final is not None
        with self.cond:
            info = self.stop_info or {}
            core: dict[str, int] = {}
            agents_wire: dict[str, int] = {}
            for rej in self.core_rejected.values():
                for r, c in rej.items():
                    if not isinstance(c, int):
                        continue
                    if r.startswith("wire."):
                        agents_wire[r[5:]] = agents_wire.get(r[5:], 0) + c
                    else:
                        core[r] = core.get(r, 0) + c
            st = self.stats
            return self.observer.summary(
                self.final.p, self.final.v, backend="emulator", wall_s=info.get("wall_s"),
                steps_per_s=info.get("steps_per_s"), rejected_inputs=dict(sorted(core.items())),
                clock=self.clock,
                deadline_misses=info.get("deadline_misses"),
                deadline_miss_rate=info.get("deadline_miss_rate"),
                late_cmds=info.get("late_cmds"), held_late=info.get("held_late"),
                hold_expired=info.get("hold_expired"),
                start_misses=info.get("start_misses"),
                first_miss_tick=info.get("first_miss_tick"),
                miss_ticks=info.get("miss_ticks"), miss_ticks_all=info.get("miss_ticks_all"),
                most_misses_one_robot=info.get("most_misses_one_robot"),
                first_missed_ticks=info.get("first_missed_ticks"),
                departures=info.get("departures"),
                wire_rejected={
                    "world": {k[4:]: v for k, v in info.items() if k.startswith("rej.")},
                    "netem": dict(st.rejected or {}) if st is not None else {},
                    "agents": dict(sorted(agents_wire.items())),
                    "recorder": self.rejects.as_dict(),
                },
                netem=None if st is None else {
                    "delivered": int(st.delivered.sum()), "dropped": int(st.dropped.sum()),
                    "links": int(st.src.size), "tick": st.tick},
                **extra,
            )

    def finish(self, summary: dict[str, Any]) -> None:
        """Write ``summary.json`` and close the record; draw the figures if asked."""
        assert self.observer is not None
        self.observer.write_summary(summary)
        self.observer.close()
        if self.plots:
            from fdi.plot import plot_run

            plot_run(self.out_dir)

    def close_record(self) -> None:
        """Close the record (a partial one keeps its prefix); no callback records after."""
        with self.cond:
            self.recording = False
        if self.observer is not None:
            self.observer.close()

    def run(self) -> dict[str, Any]:
        """Join, record the whole run, write the summary and figures; returns the
        summary (``completed`` False, and the reason, for a partial record)."""
        try:
            self.join()
            done = self.record()
            if done:
                summary = self.summary(completed=True)
                self.close()  # the run is over: leave the bus before drawing figures
                self.finish(summary)
                return summary
            why = "interrupted" if self.stop_event.is_set() else (self.gave_up or "stopped")
            self.log(f"run not completed ({why}) at tick {self.next_k}/{self.ticks}; "
                     f"record {self.out_dir} holds the prefix")
            return {"completed": False, "reason": why, "ticks_recorded": self.next_k}
        finally:
            self.close_record()
            self.close()


def main(out_dir: str | Path, options: NodeOptions | None = None,
         stop_event: threading.Event | None = None, *, plots: bool = True) -> dict[str, Any]:
    """Record a run into ``out_dir`` until it ends or is stopped; returns the summary."""
    opts = options or NodeOptions()

    def body(stop: threading.Event) -> dict[str, Any]:
        return RecorderNode(out_dir, opts, stop, plots=plots).run()

    return run_node(body, stop_event)
