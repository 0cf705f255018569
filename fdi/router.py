"""``fdi router``: a Zenoh router started from Python, holding a liveliness token of its
run so the other processes (and the launcher) can see it is up.

Routers of several hosts join into one bus when one is given the others' endpoints
(``--connect tcp/HOST:7447``); each host's nodes connect to their own router. With
``until_done`` the router leaves once its run is over (the world came and went, and so did
the recorder), so that a compose project ends by itself.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import zenoh

from fdi import wire
from fdi.node_base import NodeOptions, pid_alive, run_node
from fdi.zenoh_util import DEFAULT_ROUTER_LISTEN, declare_token, in_order, open_session

LEAVE_GRACE_S = 3.0  # s the router waits, once the run is over, for the last nodes to go


class RunWatch:
    """Which nodes of a run hold a token, from the router's own liveliness subscriber:
    the run is over once the world has been seen and has left, and no recorder is left."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.present: set[tuple[str, int]] = set()
        self.world_seen = False
        self.cond = threading.Condition()

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            role, i = wire.parse_alive_key(self.run_id, sample.key_expr)
        except wire.WireError:
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.present.add((role, i))
                self.world_seen |= role == "world"
            else:
                self.present.discard((role, i))
            self.cond.notify_all()

    def over(self) -> bool:
        roles = {r for r, _ in self.present}
        return self.world_seen and not roles & {"world", "recorder"}

    def empty(self) -> bool:
        return not {r for r, _ in self.present} - {"router"}


def main(options: NodeOptions | None = None, stop_event: threading.Event | None = None,
         ready: threading.Event | None = None, *, until_done: bool = False) -> None:
    """Route until stopped (SIGINT/SIGTERM or ``stop_event``), or with ``until_done``
    until the run is over. ``options.zenoh.listen`` defaults to tcp/127.0.0.1:7447;
    ``ready`` is set once it listens."""
    opts = options or NodeOptions()
    z = opts.zenoh
    zopts = dataclasses.replace(z, mode="router", connect=list(z.connect),
                                listen=list(z.listen) or [DEFAULT_ROUTER_LISTEN],
                                multicast=False if z.multicast is None else z.multicast)

    def say(msg: str) -> None:
        if not opts.quiet:
            print(f"[router] {msg}", flush=True)

    def body(stop: threading.Event) -> None:
        session = open_session(zopts)
        watch = RunWatch(opts.run_id)
        sub = None
        try:
            token = declare_token(session, wire.key_alive(opts.run_id, "router"))
            if until_done:
                sub = session.liveliness().declare_subscriber(
                    wire.key_alive_all(opts.run_id), in_order(watch.on_sample), history=True)
            say(f"listening on {', '.join(zopts.listen)}"
                + (f", connected to {', '.join(zopts.connect)}" if zopts.connect else ""))
            if ready is not None:
                ready.set()
            while not stop.wait(0.2):
                if opts.parent_pid is not None and not pid_alive(opts.parent_pid):
                    break  # started by a launcher that is gone: leave with it
                with watch.cond:
                    if until_done and watch.over():
                        end = time.monotonic() + LEAVE_GRACE_S
                        while not watch.empty() and time.monotonic() < end:
                            watch.cond.wait(0.1)
                        say(f"run {opts.run_id!r} is over: leaving")
                        break
            if sub is not None:
                sub.undeclare()
            token.undeclare()
        finally:
            session.close()

    run_node(body, stop_event)
