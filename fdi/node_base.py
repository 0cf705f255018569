"""The node base class of the emulator's processes (world, agent, netem relay, recorder).

Each node is a thin adapter around a pure class. This module gives them the same frame:
a Zenoh session with hostile-input-safe callback subscribers (every payload through
``fdi.wire``; rejects counted, exceptions never escape a callback), publishers declared
once, a liveliness token, a view of who else is alive, a condition variable the callbacks
notify (the main loop waits on it, so a message wakes it at once), config fetching from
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
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time
from collections.abc import Callable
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

    def update(self, role: str, i: int, alive: bool) -> None:
        s = self.ids[role]
        if alive and i not in s:
            s.add(i)
            self.joined_at[role] += 1
        elif not alive and i in s:
            s.discard(i)
            self.epoch[role] += 1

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
        self.rejects = wire.RejectCounter()
        self.alive = Alive()
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._last_log: dict[str, float] = {}
        self.name = self.role if self.role != "agent" else f"agent {ident}"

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
                    self.cond.notify_all()
            except wire.WireError as exc:
                self.rejects.add(exc)
            except Exception as exc:  # a bug must not kill the callback thread
                self._internal(exc)

        self._entities.append(self.session.declare_subscriber(key, in_order(cb)))

    def _internal(self, exc: BaseException) -> None:
        self._count("internal")
        self.log(f"internal error in a callback: {type(exc).__name__}: {exc}", every=5.0,
                 key="internal")

    def _count(self, reason: str) -> None:
        """A non-wire rejection (stale, wrong tick, duplicate, internal, ...): the same
        counter, with a reason outside wire.REASONS."""
        self.rejects.add(reason)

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
        dropped cmd would stall the tick); real-time traffic may drop. ``express``: sent
        at once rather than batched (every message of a tick is on its critical path)."""
        assert self.session is not None
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=cc, express=True)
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
                    self.alive.update(role, i, sample.kind == zenoh.SampleKind.PUT)
                    self.on_alive(role, i, sample.kind == zenoh.SampleKind.PUT)
                    self.cond.notify_all()
            except wire.WireError as exc:
                self.rejects.add(exc)
            except Exception as exc:  # a bug must not kill the network thread
                self._internal(exc)

        self._entities.append(self.session.liveliness().declare_subscriber(
            wire.key_alive_all(self.run_id), in_order(cb), history=True))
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
                    if i not in self.alive.ids[role]:
                        self.alive.update(role, i, True)
                        self.on_alive(role, i, True)

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        """Called under ``self.cond`` when a token appears or disappears."""

    def declare_alive(self) -> None:
        """Our own token: declared last, once every subscription is in place, so whoever
        sees it can rely on our subscriptions (Zenoh keeps a session's order)."""
        assert self.session is not None
        self._token = declare_token(self.session, wire.key_alive(self.run_id, self.role,
                                                                 self.ident))

    # ------------------------------------------------------------------ waiting
    def stall_limit(self) -> float | None:
        """``stall_timeout`` for :meth:`wait_until` (0 = no limit)."""
        return self.opts.stall_timeout if self.opts.stall_timeout > 0 else None

    def stopping(self) -> bool:
        if self.stop_event.is_set():
            return True
        if self.opts.parent_pid is not None and not pid_alive(self.opts.parent_pid):
            self.log("launcher is gone: leaving")
            self.stop_event.set()
            return True
        return False

    def wait_until(self, pred: Callable[[], bool], timeout: float | None,
                   poll: float = 0.1) -> bool:
        """Wait (holding ``self.cond`` on return) until ``pred()``; False on timeout or
        stop. ``timeout`` None waits for ever, <= 0 only checks. Must be called with
        ``self.cond`` held."""
        end = None if timeout is None else time.monotonic() + timeout
        while not pred():
            if self.stopping():
                return False
            left = poll if end is None else min(poll, end - time.monotonic())
            if left <= 0:
                return False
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
