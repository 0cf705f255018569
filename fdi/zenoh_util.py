"""Thin Zenoh helpers shared by every node: config, session, shutdown, tokens, router.

Verified against eclipse-zenoh 1.x (python):

- Config values are inserted as JSON5 text: ``cfg.insert_json5("mode", '"client"')``.
- A subscriber declared with a Python *callback* keeps running even when the Python object
  is dropped (it lives until ``undeclare()`` or ``session.close()``), and a process that
  exits with such a subscriber and an unclosed session HANGS at interpreter exit. Always
  close the session (``with open_session(...) as s:`` or ``try/finally s.close()``).
- A client whose router is unreachable fails in ``zenoh.open`` with ``zenoh.ZError``.
- A client whose router goes away loses every liveliness token at once, its own too
  (DELETE samples within a millisecond, in no fixed order); once a router listens on the
  endpoint again, the client reconnects by itself (every ``connect/retry`` period) and
  redeclares its subscribers, queryables and tokens: every token is PUT again. A put
  while no router is there returns at once and reaches nobody (docs/design.md §3.8).
- A plain Python callback is run *indirectly*, in a Python thread of its own per
  subscriber: two subscribers of one session then see their samples in no fixed order
  relative to each other (a relay could see an agent's ``tx(0)`` before the world's
  ``truth(0)``, a recorder a robot's token vanish before its last ``diag``). The nodes
  use :func:`in_order` callbacks, run on the session's network thread, so everything
  that arrives over one link is handled in arrival order (docs/design.md §3.4).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import FrameType
from typing import Any

import zenoh

MODES = ("peer", "client", "router")
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"
# How often a session retries a lost connect endpoint (ms): from 100 ms up to 500 ms
# (zenoh's default, 1 s up to 4 s, leaves a run paused up to 4 s after a router restart).
RECONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


@dataclass(frozen=True)
class ZenohOptions:
    """How a node joins the Zenoh network.

    ``mode`` None keeps the config file's mode (zenoh's default is peer). ``multicast``
    None means: multicast scouting off when ``connect`` endpoints are given (so nothing
    leaves the configured endpoints), otherwise left as configured.
    """

    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    mode: str | None = None
    config_file: str | None = None
    multicast: bool | None = None


# Config entries that name a file: a relative path in a config file is taken relative to
# that file's directory (so a secure directory works wherever it is mounted).
PATH_KEYS = ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/root_ca_certificate",
             "transport/link/tls/listen_private_key", "transport/link/tls/listen_certificate",
             "transport/link/tls/connect_private_key", "transport/link/tls/connect_certificate")


def config_get(cfg: zenoh.Config, key: str) -> Any:
    """A config entry as a Python value (None if unset)."""
    try:
        return json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def make_config(opts: ZenohOptions) -> zenoh.Config:
    """A zenoh.Config from the json5 file (if any) overridden by ``opts``."""
    cfg = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    if opts.config_file:
        base = os.path.dirname(os.path.abspath(opts.config_file))
        for key in PATH_KEYS:
            val = config_get(cfg, key)
            if isinstance(val, str) and val and not os.path.isabs(val):
                cfg.insert_json5(key, json.dumps(os.path.join(base, val)))
    if opts.mode is not None:
        if opts.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {opts.mode!r}")
        cfg.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    multicast = opts.multicast
    if multicast is None and opts.connect:
        multicast = False
    if multicast is not None:
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if config_get(cfg, "connect/retry") is None:
        cfg.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
    return cfg


LOG_ENV = "FDI_ZENOH_LOG"  # e.g. "warn": Zenoh's own log lines on stderr
_log_started = False


def init_zenoh_log() -> None:
    """Start Zenoh's logger once per process if ``$FDI_ZENOH_LOG`` names a level (it
    reports transports it closes, reconnections, ...); otherwise Zenoh stays silent."""
    global _log_started
    level = os.environ.get(LOG_ENV, "").strip()
    if level and not _log_started:
        _log_started = True
        zenoh.init_log_from_env_or(level)


RUNTIME_ENV = "ZENOH_RUNTIME"  # Zenoh's own: the worker threads of its tokio runtimes
RUNTIME_DEFAULT = "(rx: (worker_threads: 1))"


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session (a context manager: ``with open_session(o) as s:`` closes it).

    Unless ``$ZENOH_RUNTIME`` says otherwise, Zenoh's receive runtime gets one worker
    thread instead of two (docs/design.md §9.8); the setting reaches the processes this
    one starts."""
    init_zenoh_log()
    os.environ.setdefault(RUNTIME_ENV, RUNTIME_DEFAULT)
    return zenoh.open(make_config(opts))


def tcp_accepts(endpoint: str, timeout: float = 1.0) -> bool:
    """Whether ``proto/host:port`` (tcp, tls) accepts a TCP connection: something listens
    there."""
    try:
        host, port = endpoint.split("/", 1)[1].split("#", 1)[0].rsplit(":", 1)
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except (OSError, ValueError, IndexError):
        return False


def refusal(opts: ZenohOptions) -> str | None:
    """Why ``zenoh.open`` failed, when the router is there: every connect endpoint that
    accepts TCP refused the Zenoh session, which with authentication on means the
    credentials (Zenoh itself only says "Unable to connect"). None if no endpoint
    answers (the router is not up yet)."""
    up = [e for e in opts.connect if tcp_accepts(e)]
    if not up:
        return None
    user = None
    if opts.config_file:
        try:
            user = config_get(zenoh.Config.from_file(opts.config_file),
                              "transport/auth/usrpwd/user")
        except zenoh.ZError:
            user = None
    who = (f"the credentials of user {user!r} (from {opts.config_file})" if user else
           "this node, which has no credentials (give it its config of an `fdi secure "
           "init` directory with --zenoh-config)")
    return (f"the router at {', '.join(up)} refused {who}: wrong or missing "
            "username/password or certificate, or a tcp/tls mismatch")


def in_order(callback: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """``callback`` run directly on the session's network thread (``indirect=False``),
    in the order samples arrive, across all the session's subscribers. It must be short
    and must not wait on anything the network thread serves (no Zenoh call inside)."""
    return zenoh.handlers.Callback(callback, indirect=False)


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (from :func:`fdi.wire.key_alive`); it disappears for
    everyone when it is undeclared, the session closes or the process dies."""
    return session.liveliness().declare_token(key)


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (tests, launcher)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


class ShutdownFlag:
    """A threading.Event set by SIGINT/SIGTERM, for node loops::

        flag = ShutdownFlag()
        while not flag.wait(0.1): ...

    Handlers can only be installed from the main thread; elsewhere (or with
    ``install=False``) it is a plain event. A second signal restores the previous handlers
    and raises KeyboardInterrupt, so a stuck node can still be interrupted.
    ``restore()`` (or leaving the ``with`` block) puts the previous handlers back.
    """

    def __init__(self, install: bool = True,
                 signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        if install and threading.current_thread() is threading.main_thread():
            for s in signals:
                self._previous[s] = signal.signal(s, self._handler)

    @property
    def installed(self) -> bool:
        return bool(self._previous)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.event.is_set():
            self.restore()
            raise KeyboardInterrupt
        self.signum = signum
        self.event.set()

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.event.wait(timeout)

    def restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def __enter__(self) -> ShutdownFlag:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.restore()


def run_router(opts: ZenohOptions, stop_event: threading.Event, *,
               ready: threading.Event | None = None, poll_s: float = 0.2) -> None:
    """Run a Zenoh router (listening on ``opts.listen``, default tcp/127.0.0.1:7447) until
    ``stop_event`` is set; ``ready`` is set once it listens. Blocks; run it in a thread or
    as the main loop of ``fdi router``."""
    ropts = replace(opts, mode="router", listen=list(opts.listen) or [DEFAULT_ROUTER_LISTEN])
    session = open_session(ropts)
    try:
        if ready is not None:
            ready.set()
        while not stop_event.wait(poll_s):
            pass
    finally:
        session.close()
