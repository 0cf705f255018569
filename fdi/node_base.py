"""The node base class of the emulator's processes (world, agent, netem relay, recorder).

Each node is a thin adapter around a pure class. This module gives them the same frame:
a Zenoh session with hostile-input-safe callback subscribers (every payload through
``fdi.wire``; rejects counted, exceptions never escape a callback), publishers declared
once, a liveliness token, a view of who else is alive, a condition variable the callbacks
notify (the main loop waits on it, so a message wakes it at once) or under which the
message that completes a tick does its work (``act_on_message``), config fetching from
the world's ``ctl/config`` queryable, and a shutdown on SIGINT/SIGTERM, on ``stop_event``,
or when the parent (the launcher) is gone.

Clock protocol (lock-step, docs/design.md §3.2), tick k:

1. world publishes ``truth(k)`` then ``sense/<i>(k)`` for every robot; ``sense.rx_tick``
   is ``k-1`` when the relay is serving tick k-1 (it was alive before the world published
   tick k-1), else absent;
2. agent i acts once it has ``sense(k)`` and, if told so, ``rx/<i>(k-1)`` (it stops
   waiting if the relay leaves); publishes ``tx``, ``cmd``, ``diag``;
3. the relay delivers tick k when it has ``truth(k)`` and the ``tx(k)`` of every agent
   that was alive when ``truth(k)`` arrived and still is;
4. the world steps when every agent alive at the start of the tick (and still alive)
   has sent ``cmd(k)``; a dead agent's robot gets zero command.

Every wait is bounded by ``stall_timeout``: a stall is reported and given up, never a hang.

Router outages (docs/design.md §3.8): a client whose router goes loses every liveliness
token at once, its own included. A vanished token is a departure only if the node's own
token is still there ``DEPART_GRACE_S`` later; otherwise the node is *cut off*: nobody
departs, lock-step waits pause (their ``stall_timeout`` does not run) and, cut off for
longer than ``stall_timeout``, the node gives up (:class:`UnreachableError`). Back on the bus, a
node puts ``ctl/resync`` (the oldest tick it still needs); on a resync every node puts
again what it kept of its latest outputs (:class:`Kept`) from that tick on; receivers drop
the copies they already have (counted ``resent``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh

from fdi import wire
from fdi.agent.params import THRESHOLD_NAMES
from fdi.runtime import tune_allocator
from fdi.scenario import RunConfig, ScenarioError, config_from_dict
from fdi.zenoh_util import (
    DEFAULT_ROUTER_LISTEN,
    ShutdownFlag,
    ZenohOptions,
    declare_token,
    in_order,
    open_session,
    refusal,
)

CLOCKS = ("lockstep", "realtime")
TICK_WINDOW = 64  # messages further than this many ticks from "now" are wrong-tick rejects
REFUSED_S = 2.0  # s a router may refuse our session (while it starts up) before we give up
DEPART_GRACE_S = 0.1  # s a vanished token waits for our own token to vanish too (an outage)
RESYNC_S = 1.0  # s a wait goes without news, after an outage, before a node asks again
RESENT_WINDOW_S = 30.0  # s after an outage or a resync in which stale copies count `resent`
KEEP = 64  # messages kept per publisher for a resync (what the recorder reads: it may lag)
KEEP_STEP = 4  # ... for what only the next lock-step tick needs (sense, tx, cmd, rx)
PARENT_POLL_S = 0.25  # s between looks at whether the launcher that started us still exists
STALE_REASONS = ("stale_tick", "wrong_tick", "duplicate", "late_cmd")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (a dead launcher that its own
    parent has not reaped yet counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class NodeError(RuntimeError):
    """A node cannot go on (no world answered, the router is unreachable, ...)."""


class UnreachableError(NodeError):
    """The run is out of reach: cut off from the router, or (world) no agent left, for
    longer than ``stall_timeout``."""


@dataclass
class BusWait:
    """A wait for tick ``tick`` that began at ``since`` (monotonic s). ``waited``: the
    seconds of it spent on the bus up to ``last``; time cut off from the router does not
    count, as in :meth:`Node.wait_until`."""

    tick: int
    since: float
    last: float = -1.0
    waited: float = 0.0

    def __post_init__(self) -> None:
        if self.last < 0:
            self.last = self.since

    def overdue(self, cut_off: bool, limit: float) -> bool:
        """Whether the wait has gone on for more than ``limit`` s on the bus, counting
        up to now."""
        now = time.monotonic()
        if not cut_off:
            self.waited += now - self.last
        self.last = now
        return self.waited > limit


class Kept:
    """The latest ``depth`` payloads put on each publisher, with their ticks: what a node
    puts again on a resync. Thread-safe (the main thread puts, the keeper republishes)."""

    def __init__(self, depth: int = KEEP) -> None:
        self.depth = depth
        self._lock = threading.Lock()
        self._by_pub: dict[int, tuple[Any, deque[tuple[int, bytes]]]] = {}

    def put(self, pub: Any, tick: int, payload: bytes, depth: int | None = None) -> None:
        """``pub.put(payload)``, keeping ``(tick, payload)``; ``depth``: how many this
        publisher keeps (fixed by its first put; default ``self.depth``)."""
        pub.put(payload)
        with self._lock:
            entry = self._by_pub.get(id(pub))
            if entry is None:
                entry = self._by_pub[id(pub)] = (pub, deque(maxlen=depth or self.depth))
            entry[1].append((tick, payload))

    def since(self, tick: int) -> list[tuple[Any, bytes]]:
        """``(publisher, payload)`` of every kept message of tick >= ``tick``, oldest
        first per publisher."""
        with self._lock:
            return [(pub, payload) for pub, q in self._by_pub.values()
                    for t, payload in q if t >= tick]


@dataclass(frozen=True)
class NodeOptions:
    """How a node joins a run. ``zenoh`` defaults to a client of the local router.

    ``join_timeout``: seconds to wait for the world's config (agents, relay) or for every
    robot and the relay to join (world); 0 waits forever. ``stall_timeout``: longest
    lock-step wait for one message before it is reported and given up. ``parent_pid``:
    leave when this process is gone (the launcher's pid, so no child outlives it, also
    under the forkserver, whose server would otherwise keep orphans alive).
    """

    run_id: str = "default"
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(
        connect=[DEFAULT_ROUTER_LISTEN], mode="client"))
    join_timeout: float = 60.0
    stall_timeout: float = 10.0
    quiet: bool = False
    parent_pid: int | None = None


def zenoh_options(connect: list[str] | None, listen: list[str] | None, mode: str | None,
                  config_file: str | None, default_mode: str = "client") -> ZenohOptions:
    """CLI flags to ZenohOptions: without a config file, a client of the local router."""
    if config_file:
        return ZenohOptions(connect=list(connect or []), listen=list(listen or []),
                            mode=mode, config_file=config_file)
    return ZenohOptions(connect=list(connect or [DEFAULT_ROUTER_LISTEN]),
                        listen=list(listen or []), mode=mode or default_mode,
                        multicast=False)


@dataclass(frozen=True)
class ServedConfig:
    """What the world serves: the run's config with its thresholds resolved (so an agent
    on another host needs no thresholds file) and the clock."""

    config: RunConfig
    thresholds: dict[str, float] | None
    clock: str

    def agent_config(self) -> RunConfig:
        """The config with every threshold the world resolved written in explicitly."""
        if not self.thresholds or not self.config.detection.enabled:
            return self.config
        det = dataclasses.replace(self.config.detection, **{
            f"threshold_{name}": val for name, val in self.thresholds.items()})
        return dataclasses.replace(self.config, detection=det)

    def encode(self) -> bytes:
        return wire.encode_config(self.config.to_dict(), self.thresholds,
                                  {"clock": self.clock})

    @staticmethod
    def of(config: RunConfig, clock: str) -> ServedConfig:
        th = config.thresholds_used() if config.detection.enabled else None
        return ServedConfig(config, th, clock)

    @staticmethod
    def decode(msg: wire.CtlMsg) -> ServedConfig:
        data, th, extra = wire.decode_config(msg)
        try:
            cfg = config_from_dict(data, where="the world's config")
        except (ScenarioError, ValueError, TypeError, KeyError) as exc:
            raise wire.WireError("value", f"config: {exc}") from None
        clock = extra.get("clock", "lockstep")
        if clock not in CLOCKS:
            raise wire.WireError("value", f"config: unknown clock {clock!r}")
        if th is not None and not ({"packet", "sensor"} <= set(th) <= set(THRESHOLD_NAMES)):
            raise wire.WireError("value", "config: thresholds lack a mode or name an "
                                 "unknown one")
        return ServedConfig(cfg, th, clock)


class Alive:
    """Who holds a liveliness token of this run, by role; ``epoch[role]`` counts that
    role's departures (a waiter notes it and stops waiting when it changes)."""

    def __init__(self) -> None:
        self.ids: dict[str, set[int]] = {r: set() for r in wire.ROLES}
        self.epoch: dict[str, int] = dict.fromkeys(wire.ROLES, 0)
        self.joined_at: dict[str, int] = dict.fromkeys(wire.ROLES, 0)  # arrivals

    def update(self, role: str, i: int, alive: bool) -> bool:
        """Note an arrival or a departure; whether it changed anything."""
        s = self.ids[role]
        if alive and i not in s:
            s.add(i)
            self.joined_at[role] += 1
            return True
        if not alive and i in s:
            s.discard(i)
            self.epoch[role] += 1
            return True
        return False

    def count(self, role: str) -> int:
        return len(self.ids[role])

    def has(self, role: str, i: int = 0) -> bool:
        return i in self.ids[role]


class Node:
    """A Zenoh session plus the shared machinery; subclasses implement ``run``."""

    role = "node"

    def __init__(self, options: NodeOptions, stop_event: threading.Event | None = None,
                 ident: int = 0) -> None:
        self.opts = options
        self.run_id = wire.check_run_id(options.run_id)
        self.ident = ident
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.cond = threading.Condition()
        # What the main thread waits for in ``wait_until`` (None: anything): a message
        # wakes it only once that holds, so a tick's messages wake it once, not each.
        self._waiting_for: Callable[[], bool] | None = None
        self.rejects = wire.RejectCounter()
        self.alive = Alive()
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._last_log: dict[str, float] = {}
        self._parent_checked = -1e9  # monotonic time of the last look at the launcher
        self.name = self.role if self.role != "agent" else f"agent {ident}"
        # Router outages (under self.cond): see the module docstring.
        self.kept = Kept()
        self.cut_off = False
        self.cut_since: float | None = None
        self.outages = 0  # how many times we were cut off
        self.outage_s = 0.0  # s cut off in all
        self.resyncs_asked = 0  # resyncs asked for after a wait without news
        self.resync_seen: float | None = None  # monotonic time of our last outage or resync
        self._own_declared = False
        self._own_seen = False
        self._gone: dict[tuple[str, int], float] = {}  # vanished tokens not yet departures
        self._unconfirmed: dict[tuple[str, int], float] = {}  # not back after an outage
        self._back_since_cut: set[tuple[str, int]] = set()
        self._send_resync = False
        self._last_resync = -1e9
        self._resend_from: int | None = None
        self._tick_at_cut = 0
        self._pub_resync: zenoh.Publisher | None = None
        self._keeper: threading.Thread | None = None
        self._keeper_wake = threading.Event()
        self._keeper_stop = threading.Event()
        # Work a message made ready runs on that message's thread (``act_on_message``);
        # an exception there is kept for the main thread, and no work runs after it.
        self.failure: BaseException | None = None
        self._tick_wait: BusWait | None = None  # see tick_overdue

    # ------------------------------------------------------------------ work in callbacks
    def act_on_message(self, work: Callable[[], None]) -> None:
        """Run ``work``, what a message has made ready, on the thread that delivered it
        (under ``self.cond``) rather than waking the main thread for it (docs/design.md
        §9.8). An exception in it stops all such work and goes to the main thread,
        which raises it from :meth:`raise_failure`."""
        if self.failure is not None:
            return
        try:
            work()
        except Exception as exc:
            self.failure = exc
            self.cond.notify_all()

    def tick_overdue(self, tick: int | None) -> bool:
        """Whether ``tick`` has been awaited for ``stall_timeout`` on the bus, counting
        from the first question about it (under ``self.cond``; None: no tick awaited).
        ``forget_overdue`` starts a new wait of the same tick."""
        limit = self.opts.stall_timeout
        if tick is None or limit <= 0:
            return False
        w = self._tick_wait
        if w is None or w.tick != tick:
            w = self._tick_wait = BusWait(tick, time.monotonic())
        return w.overdue(self.cut_off, limit)

    def forget_overdue(self) -> None:
        self._tick_wait = None

    def raise_failure(self) -> None:
        """Raise the exception of work done in a callback, if there was one."""
        if self.failure is not None:
            raise self.failure

    # ------------------------------------------------------------------ logging
    def log(self, msg: str, *, every: float = 0.0, key: str = "") -> None:
        """A line on stderr, at most once per ``every`` seconds for a given ``key``."""
        if self.opts.quiet:
            return
        if every > 0:
            now = time.monotonic()
            k = key or msg
            if now - self._last_log.get(k, -1e9) < every:
                return
            self._last_log[k] = now
        print(f"[{self.name}] {msg}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ session
    def open(self) -> zenoh.Session:
        """Open the session, retrying while the router is not up yet (pieces of a run may
        be started in any order), for at most ``join_timeout``."""
        t0 = time.monotonic()
        refused_since: float | None = None
        while True:
            try:
                self.session = open_session(self.opts.zenoh)
                return self.session
            except zenoh.ZError as exc:
                waited = time.monotonic() - t0
                why = refusal(self.opts.zenoh)
                if why is None:
                    refused_since = None
                elif refused_since is None:
                    refused_since = time.monotonic()
                elif time.monotonic() - refused_since > REFUSED_S:
                    # A router that answers but refuses the session, again and again.
                    raise NodeError(why) from None
                if self.stopping() or (self.opts.join_timeout > 0
                                       and waited > self.opts.join_timeout):
                    raise NodeError(why or f"cannot join the Zenoh network ({exc}); is "
                                    f"`fdi router` running at {self.opts.zenoh.connect}?"
                                    ) from None
                self.log(f"waiting for the router at {self.opts.zenoh.connect} ... "
                         f"{waited:.0f} s", every=2.0, key="waitrouter")
                self.stop_event.wait(0.5)

    def close(self) -> None:
        """Undeclare everything and close the session (an unclosed session with callback
        subscribers hangs the interpreter at exit)."""
        # Each step may fail if the session is already gone; that is harmless here.
        self._keeper_stop.set()
        self._keeper_wake.set()
        if self._keeper is not None and self._keeper is not threading.current_thread():
            self._keeper.join(2.0)
        self._keeper = None
        for ent in reversed(self._entities):
            with contextlib.suppress(Exception):
                ent.undeclare()
        self._entities.clear()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
            self._token = None
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> None:
        """A callback subscriber: ``handler(key, payload_bytes)`` under ``self.cond``;
        any exception it raises is counted (``internal``) and logged, never propagated
        into Zenoh's thread."""
        assert self.session is not None

        def cb(sample: zenoh.Sample) -> None:
            try:
                key_s = str(sample.key_expr)
                payload = sample.payload.to_bytes()
                with self.cond:
                    handler(key_s, payload)
                    self._wake()
            except wire.WireError as exc:
                self.rejects.add(exc)
            except Exception as exc:  # a bug must not kill the callback thread
                self._internal(exc)

        self._entities.append(self.session.declare_subscriber(key, in_order(cb)))

    @contextlib.contextmanager
    def waiting_for(self, pred: Callable[[], bool]) -> Iterator[None]:
        """While the block runs (``self.cond`` held, waits on it inside), a message wakes
        the main thread only once ``pred()`` holds (``_wake``)."""
        outer, self._waiting_for = self._waiting_for, pred
        try:
            yield
        finally:
            self._waiting_for = outer

    def _wake(self) -> None:
        """After a message (called under self.cond): wake the main thread if what it
        waits for now holds, or if it waits for anything."""
        waiting_for = self._waiting_for
        try:
            ready = waiting_for is None or waiting_for()
        except Exception:  # the waiter evaluates it again and sees the error itself
            ready = True
        if ready:
            self.cond.notify_all()

    def _internal(self, exc: BaseException) -> None:
        self._count("internal")
        self.log(f"internal error in a callback: {type(exc).__name__}: {exc}", every=5.0,
                 key="internal")

    def _count(self, reason: str) -> None:
        """A non-wire rejection (stale, wrong tick, duplicate, internal, ...): the same
        counter, with a reason outside wire.REASONS. Shortly after an outage or a resync
        a stale copy is counted ``resent``: it is most likely a copy put again."""
        if reason in STALE_REASONS and self.resending():
            reason = "resent"
        self.rejects.add(reason)

    def resending(self) -> bool:
        """Whether an outage or a resync happened in the last ``RESENT_WINDOW_S``."""
        return (self.resync_seen is not None
                and time.monotonic() - self.resync_seen < RESENT_WINDOW_S)

    def decode(self, key: str, payload: bytes, want: str, n: int | None
               ) -> tuple[int | None, Any] | None:
        """``decode_sample`` of one payload, expecting kind ``want``; None (counted) if
        rejected."""
        try:
            kind, i, msg = wire.decode_sample(self.run_id, key, payload, n_robots=n)
        except wire.WireError as exc:
            self.rejects.add(exc)
            return None
        if kind != want:
            self.rejects.add("kind")
            return None
        return i, msg

    def decode_ctl(self, key: str, payload: bytes, n: int | None
                   ) -> tuple[str, wire.CtlMsg] | None:
        """A ``ctl/<name>`` sample: ``(name, message)``, or None (counted) if the key or
        the payload is rejected."""
        try:
            name = wire.parse_ctl_key(self.run_id, key)
        except wire.WireError as exc:
            self.rejects.add(exc)
            return None
        got = self.decode(key, payload, "ctl", n)
        return None if got is None else (name, got[1])

    def publisher(self, key: str, *, block: bool = True) -> zenoh.Publisher:
        """Declared once. Lock-step traffic blocks on congestion rather than dropping (a
        dropped cmd would stall the tick); real-time traffic may drop. Not ``express``:
        a node's puts of one tick share a batch, written as soon as the session's
        transmit task runs (docs/design.md §9.8)."""
        assert self.session is not None
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=cc, express=False)
        self._entities.append(pub)
        return pub

    def watch_alive(self, n_robots: int | None = None, sync: bool = False) -> None:
        """Track every liveliness token of the run. ``sync``: also query the tokens
        present now and return only once they are known (the relay needs the full set of
        agents before it can tell that a tick is complete)."""
        assert self.session is not None

        def cb(sample: zenoh.Sample) -> None:
            try:
                role, i = wire.parse_alive_key(self.run_id, sample.key_expr, n_robots=n_robots)
                with self.cond:
                    self._on_token(role, i, sample.kind == zenoh.SampleKind.PUT)
                    self._wake()
            except wire.WireError as exc:
                self.rejects.add(exc)
            except Exception as exc:  # a bug must not kill the network thread
                self._internal(exc)

        self._entities.append(self.session.liveliness().declare_subscriber(
            wire.key_alive_all(self.run_id), in_order(cb), history=True))
        if self._keeper is None:
            self._keeper = threading.Thread(target=self._keeper_main, daemon=True,
                                            name=f"{self.name}-keeper")
            self._keeper.start()
        if sync:
            replies = self.session.liveliness().get(wire.key_alive_all(self.run_id),
                                                    timeout=5.0)
            for r in replies:
                if r.ok is None:
                    continue
                try:
                    role, i = wire.parse_alive_key(self.run_id, r.ok.key_expr,
                                                   n_robots=n_robots)
                except wire.WireError:
                    continue
                with self.cond:
                    self._apply(role, i, True)

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        """Called under ``self.cond`` when a node arrives or departs (an outage is
        neither)."""

    def _apply(self, role: str, i: int, alive: bool) -> None:
        if self.alive.update(role, i, alive):
            self.on_alive(role, i, alive)

    def _is_me(self, role: str, i: int) -> bool:
        return self._own_declared and role == self.role and i == self.ident

    def _on_token(self, role: str, i: int, put: bool) -> None:
        """A token appeared or vanished (under ``self.cond``, on the network thread)."""
        now = time.monotonic()
        if self._is_me(role, i):
            if put:
                if self.cut_off:
                    self._reconnected(now)
                self._own_seen = True
                self._apply(role, i, True)
            elif self._own_seen and not self.cut_off:
                self._cut(now)
            return
        key = (role, i)
        if put:
            self._gone.pop(key, None)
            self._unconfirmed.pop(key, None)
            if self.cut_off:
                self._back_since_cut.add(key)
            self._apply(role, i, True)
        elif not self.cut_off:
            # A departure, unless our own token follows it within DEPART_GRACE_S.
            self._gone[key] = now
            self._keeper_wake.set()

    def _cut(self, now: float) -> None:
        self.cut_off = True
        self.cut_since = now
        self.resync_seen = now  # copies may come before we see our own token back
        self.outages += 1
        self._tick_at_cut = self.resync_tick()
        self._gone.clear()
        self._back_since_cut.clear()
        self.log("cut off from the router: pausing until it is back")

    def _reconnected(self, now: float) -> None:
        assert self.cut_since is not None
        took = now - self.cut_since
        self.cut_off = False
        self.outage_s += took
        self.resync_seen = now
        # Whoever does not come back within stall_timeout has left during the outage.
        if self.opts.stall_timeout > 0:
            for role, ids in self.alive.ids.items():
                for j in ids:
                    key = (role, j)
                    if key not in self._back_since_cut and not self._is_me(role, j):
                        self._unconfirmed[key] = now + self.opts.stall_timeout
        # What we put into the outage reaches nobody: put it again (what others need
        # from further back, they ask for in their resync).
        self._send_resync = True
        since = max(0, self._tick_at_cut - 2)
        self._resend_from = since if self._resend_from is None else min(self._resend_from,
                                                                          since)
        self._keeper_wake.set()
        self.log(f"back on the bus after {took:.2f} s cut off: resyncing")

    def cut_off_s(self) -> float:
        """Seconds cut off from the router in all, the current outage included."""
        now = time.monotonic()
        return self.outage_s + (now - self.cut_since if self.cut_off and self.cut_since
                                is not None else 0.0)

    def resync_tick(self) -> int:
        """The oldest tick whose messages this node still needs (under ``self.cond``);
        subclasses override it."""
        return 0

    def _on_resync(self, key: str, payload: bytes) -> None:
        got = self.decode_ctl(key, payload, None)
        if got is None or got[0] != "resync":
            return
        msg = got[1]
        if wire.resync_sender(msg) == (self.role, self.ident):
            return  # our own
        self.resync_seen = time.monotonic()
        self._resend_from = (msg.tick if self._resend_from is None
                             else min(self._resend_from, msg.tick))
        self._keeper_wake.set()

    def request_resync(self, waited: float) -> None:
        """Ask for a resync (under ``self.cond``) when a wait has gone ``waited`` s
        without news, shortly after an outage or a resync, at most every ``RESYNC_S``."""
        now = time.monotonic()
        if (waited >= RESYNC_S and not self.cut_off and self.resending()
                and now - self._last_resync >= RESYNC_S):
            self._last_resync = now
            self._send_resync = True
            self.resyncs_asked += 1
            self._keeper_wake.set()
            self.log(f"no news for {waited:.1f} s since an outage: asking for a resync",
                     every=5.0, key="askresync")

    def _keeper_main(self) -> None:
        """Departures after their grace, returns awaited after an outage, resyncs sent
        and answered: a thread of its own, so the network thread never puts and the main
        thread need not be waiting."""
        while not self._keeper_stop.is_set():
            self._keeper_wake.wait(DEPART_GRACE_S / 2)
            self._keeper_wake.clear()
            try:
                self._keeper_step()
            except Exception as exc:  # a closed session at exit, a bug: never fatal
                if not self._keeper_stop.is_set():
                    self._internal(exc)

    def _keeper_step(self) -> None:
        with self.cond:
            now = time.monotonic()
            changed = False
            if not self.cut_off:
                for key, t in list(self._gone.items()):
                    if now - t >= DEPART_GRACE_S:
                        del self._gone[key]
                        self._apply(*key, False)
                        changed = True
                for key, t in list(self._unconfirmed.items()):
                    if now >= t:
                        del self._unconfirmed[key]
                        self.log(f"{key[0]} {key[1]} did not come back after the outage")
                        self._apply(*key, False)
                        changed = True
            send = self._send_resync and self._pub_resync is not None and not self.cut_off
            if send:
                self._send_resync = False
                need = self.resync_tick()
            since = None if self.cut_off else self._resend_from
            if since is not None:
                self._resend_from = None
            if changed:
                self.cond.notify_all()
        if send and self._pub_resync is not None:
            self._pub_resync.put(wire.encode_resync(max(0, need), self.role, self.ident))
        if since is not None:
            for pub, payload in self.kept.since(since):
                pub.put(payload)

    def check_reachable(self) -> None:
        """Raise :class:`UnreachableError` once cut off for longer than ``stall_timeout``
        (under ``self.cond``)."""
        if (self.cut_off and self.cut_since is not None and self.opts.stall_timeout > 0
                and time.monotonic() - self.cut_since > self.opts.stall_timeout):
            raise UnreachableError(f"router unreachable for "
                                   f"{time.monotonic() - self.cut_since:.1f} s (stall "
                                   f"timeout {self.opts.stall_timeout:g} s)")

    def declare_alive(self) -> None:
        """Our own token: declared last, once every subscription is in place, so whoever
        sees it can rely on our subscriptions (Zenoh keeps a session's order). The
        ``ctl/resync`` subscriber and publisher come just before it."""
        assert self.session is not None
        self.subscribe(wire.key_ctl(self.run_id, "resync"), self._on_resync)
        self._pub_resync = self.publisher(wire.key_ctl(self.run_id, "resync"))
        with self.cond:
            self._own_declared = True
        self._token = declare_token(self.session, wire.key_alive(self.run_id, self.role,
                                                                 self.ident))

    # ------------------------------------------------------------------ waiting
    def stall_limit(self) -> float | None:
        """``stall_timeout`` for :meth:`wait_until` (0 = no limit)."""
        return self.opts.stall_timeout if self.opts.stall_timeout > 0 else None

    def stopping(self) -> bool:
        if self.stop_event.is_set():
            return True
        if self.opts.parent_pid is None:
            return False
        now = time.monotonic()
        if now - self._parent_checked < PARENT_POLL_S:
            return False
        self._parent_checked = now
        if not pid_alive(self.opts.parent_pid):
            self.log("launcher is gone: leaving")
            self.stop_event.set()
            return True
        return False

    def wait_until(self, pred: Callable[[], bool], timeout: float | None,
                   poll: float = 0.1, *, outage_pauses: bool = True) -> bool:
        """Wait (holding ``self.cond`` on return) until ``pred()``; False on timeout or
        stop. ``timeout`` None waits for ever, <= 0 only checks. Must be called with
        ``self.cond`` held. ``outage_pauses``: time cut off from the router does not
        count towards ``timeout``. Raises :class:`UnreachableError` when cut off for longer
        than ``stall_timeout``. While it waits, a message wakes it only once ``pred()``
        holds (:meth:`waiting_for`)."""
        waited = 0.0  # s waited while on the bus (or in all, without outage_pauses)
        last = time.monotonic()
        with self.waiting_for(pred):
            while not pred():
                if self.stopping():
                    return False
                self.check_reachable()
                now = time.monotonic()
                if not (outage_pauses and self.cut_off):
                    waited += now - last
                last = now
                left = poll if timeout is None else min(poll, timeout - waited)
                if left <= 0:
                    return False
                self.request_resync(waited)
                self.cond.wait(left)
            return True

    # ------------------------------------------------------------------ config
    def fetch_config(self) -> ServedConfig:
        """Ask the world for the run's config, retrying (with a visible message) until it
        answers or ``join_timeout`` passes."""
        assert self.session is not None
        key = wire.key_ctl(self.run_id, "config")
        t0 = time.monotonic()
        while not self.stopping():
            try:
                replies = list(self.session.get(key, timeout=1.0))
            except zenoh.ZError:
                replies = []
            for r in replies:
                if r.ok is None:
                    continue
                got = self.decode(str(r.ok.key_expr), r.ok.payload.to_bytes(), "ctl", None)
                if got is None:
                    continue
                try:
                    return ServedConfig.decode(got[1])
                except wire.WireError as exc:
                    self.rejects.add(exc)
                    self.log(f"bad config from the world: {exc}", every=5.0, key="badcfg")
            waited = time.monotonic() - t0
            if self.opts.join_timeout > 0 and waited > self.opts.join_timeout:
                raise NodeError(f"no world answered on {key} within "
                                f"{self.opts.join_timeout:g} s")
            self.log(f"waiting for world (run {self.run_id!r}) ... {waited:.0f} s",
                     every=2.0, key="waitworld")
            self.stop_event.wait(0.2)
        raise NodeError("stopped before the world answered")

    def reject_summary(self) -> dict[str, int]:
        return self.rejects.as_dict()


def run_node(node_main: Callable[[threading.Event], Any],
             stop_event: threading.Event | None) -> Any:
    """Run ``node_main(stop)`` with SIGINT/SIGTERM setting ``stop`` (when called from the
    main thread without a caller-provided event)."""
    tune_allocator()
    if stop_event is not None:
        return node_main(stop_event)
    with ShutdownFlag() as flag:
        return node_main(flag.event)


class WorldFollower(Node):
    """A node that lives as long as the run: the agents and the relay. It ends when the
    world's end-of-run ``ctl/stop`` arrives or the world's token goes."""

    world_seen = False
    run_over = False
    ticks: int | None = None

    def _on_ctl(self, key: str, payload: bytes) -> None:
        got = self.decode_ctl(key, payload, self.n)
        # Only the world's end-of-run stop (at the last tick) counts: a stray stop from
        # anyone else must not take a robot down.
        if (got is not None and got[0] == "stop" and self.ticks is not None
                and got[1].tick >= self.ticks):
            self.run_over = True

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        if role == "world":
            if alive:
                self.world_seen = True
            elif self.world_seen:
                self.run_over = True
                self.log("the world left: leaving")
