"""``fdi router``: a Zenoh router started from Python, holding a liveliness token of its
run so the other processes (and the launcher) can see it is up."""

from __future__ import annotations

import dataclasses
import threading

from fdi import wire
from fdi.node_base import NodeOptions, pid_alive, run_node
from fdi.zenoh_util import DEFAULT_ROUTER_LISTEN, declare_token, open_session


def main(options: NodeOptions | None = None, stop_event: threading.Event | None = None,
         ready: threading.Event | None = None) -> None:
    """Route until stopped (SIGINT/SIGTERM or ``stop_event``). ``options.zenoh.listen``
    defaults to tcp/127.0.0.1:7447; ``ready`` is set once it listens."""
    opts = options or NodeOptions()
    z = opts.zenoh
    zopts = dataclasses.replace(z, mode="router", connect=list(z.connect),
                                listen=list(z.listen) or [DEFAULT_ROUTER_LISTEN],
                                multicast=False if z.multicast is None else z.multicast)

    def body(stop: threading.Event) -> None:
        session = open_session(zopts)
        try:
            token = declare_token(session, wire.key_alive(opts.run_id, "router"))
            if not opts.quiet:
                print(f"[router] listening on {', '.join(zopts.listen)}", flush=True)
            if ready is not None:
                ready.set()
            while not stop.wait(0.2):
                if opts.parent_pid is not None and not pid_alive(opts.parent_pid):
                    break  # started by a launcher that is gone: leave with it
            token.undeclare()
        finally:
            session.close()

    run_node(body, stop_event)
