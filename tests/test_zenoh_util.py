"""fdi.zenoh_util over a real router on loopback: pub/sub of a wire message, liveliness."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from fdi import wire
from fdi.zenoh_util import (
    ShutdownFlag,
    ZenohOptions,
    declare_token,
    free_tcp_endpoint,
    make_config,
    open_session,
    run_router,
)

RUN = "zt"
TIMEOUT = 10.0


@pytest.fixture
def router() -> Iterator[str]:
    ep = free_tcp_endpoint()
    stop, ready = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            run_router(ZenohOptions(listen=[ep], multicast=False), stop, ready=ready)
        except BaseException as e:  # surfaced below
            errors.append(e)
            ready.set()

    th = threading.Thread(target=target, name="router", daemon=True)
    th.start()
    assert ready.wait(TIMEOUT), "router did not start"
    assert not errors, errors
    yield ep
    stop.set()
    th.join(TIMEOUT)
    assert not th.is_alive(), "router did not stop"


def client(ep: str) -> zenoh.Session:
    return open_session(ZenohOptions(connect=[ep], mode="client"))


def test_make_config() -> None:
    cfg = make_config(ZenohOptions(connect=["tcp/127.0.0.1:1"], mode="client"))
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tcp/127.0.0.1:1"]'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    # without connect endpoints multicast is left alone unless asked
    cfg = make_config(ZenohOptions(listen=["tcp/127.0.0.1:2"]))
    assert cfg.get_json("listen/endpoints") == '["tcp/127.0.0.1:2"]'
    assert cfg.get_json("mode") == "null"
    assert make_config(ZenohOptions(multicast=True)).get_json(
        "scouting/multicast/enabled") == "true"
    with pytest.raises(ValueError):
        make_config(ZenohOptions(mode="bogus"))


def test_make_config_from_file(tmp_path: object) -> None:
    path = os.path.join(str(tmp_path), "z.json5")
    with open(path, "w") as f:
        f.write('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:3"] } }\n')
    cfg = make_config(ZenohOptions(config_file=path))
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tcp/127.0.0.1:3"]'
    cfg = make_config(ZenohOptions(config_file=path, mode="peer"))
    assert cfg.get_json("mode") == '"peer"'


def test_pubsub_and_liveliness_through_router(router: str) -> None:
    a, b = client(router), client(router)
    try:
        got: list[tuple[str, int | None, wire.Message]] = []
        received = threading.Event()
        rejects = wire.RejectCounter()

        def on_cmd(sample: zenoh.Sample) -> None:
            try:
                got.append(wire.decode_sample(RUN, sample.key_expr, sample.payload.to_bytes(),
                                              n_robots=4))
                received.set()
            except wire.WireError as e:
                rejects.add(e)

        sub = b.declare_subscriber(wire.key_cmd_all(RUN), on_cmd)

        alive: dict[str, zenoh.SampleKind] = {}
        changed = threading.Event()

        def on_alive(sample: zenoh.Sample) -> None:
            alive[str(sample.key_expr)] = sample.kind
            changed.set()

        lsub = b.liveliness().declare_subscriber(wire.key_alive_all(RUN), on_alive,
                                                 history=True)

        u = np.array([0.1, -2.5e-7])
        payload = wire.encode_cmd(3, 12, u)
        pub = a.declare_publisher(wire.key_cmd(RUN, 3))
        # Subscriptions propagate through the router asynchronously: re-publish (and put
        # junk that must be counted) until the first sample arrives, bounded.
        deadline = threading.Event()
        timer = threading.Timer(TIMEOUT, deadline.set)
        timer.start()
        try:
            while not received.is_set() and not deadline.is_set():
                a.put(wire.key_cmd(RUN, 2), b"\xc1junk")
                pub.put(payload)
                received.wait(0.05)
        finally:
            timer.cancel()
        assert received.is_set(), "cmd not received within the timeout"
        kind, i, msg = got[0]
        assert (kind, i) == ("cmd", 3)
        assert isinstance(msg, wire.CmdMsg) and msg.tick == 12
        assert msg.u.tobytes() == u.tobytes()  # bit-exact
        assert set(rejects.as_dict()) <= {"msgpack"}

        key = wire.key_alive(RUN, "agent", 3)
        token = declare_token(a, key)
        assert changed.wait(TIMEOUT)
        while alive.get(key) != zenoh.SampleKind.PUT:
            changed.clear()
            assert changed.wait(TIMEOUT), "token never appeared"
        # A liveliness query can reach the router before the token's declaration has
        # propagated to it: ask again, bounded by TIMEOUT.
        deadline = time.monotonic() + TIMEOUT
        keys: list[str] = []
        while not keys and time.monotonic() < deadline:
            replies = list(b.liveliness().get(wire.key_alive_all(RUN, "agent"), timeout=1.0))
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        assert keys == [key]
        assert wire.parse_alive_key(RUN, keys[0]) == ("agent", 3)

        changed.clear()
        token.undeclare()
        while alive.get(key) != zenoh.SampleKind.DELETE:
            assert changed.wait(TIMEOUT), "token never disappeared"
            changed.clear()
        pub.undeclare()
        sub.undeclare()
        lsub.undeclare()
    finally:
        a.close()
        b.close()
    assert a.is_closed() and b.is_closed()


def test_client_without_router_fails_fast() -> None:
    with pytest.raises(zenoh.ZError):
        open_session(ZenohOptions(connect=[free_tcp_endpoint()], mode="client"))


def test_shutdown_flag_on_signal() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with ShutdownFlag() as flag:
        assert flag.installed and not flag.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag.wait(TIMEOUT)
        assert flag.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before


def test_shutdown_flag_off_main_thread() -> None:
    out: list[ShutdownFlag] = []
    th = threading.Thread(target=lambda: out.append(ShutdownFlag()))
    th.start()
    th.join(TIMEOUT)
    assert not out[0].installed
    out[0].set()
    assert out[0].wait(0)


def test_in_order_callbacks_keep_arrival_order_across_subscribers(router: str) -> None:
    # Two subscribers of one session, messages published alternately on their two keys by
    # another session: in_order callbacks must run in publication order. Plain Python
    # callbacks run in one thread per subscriber and interleave (docs/design.md §3.4).
    from fdi.zenoh_util import in_order

    total = 400
    seen: list[int] = []
    done = threading.Event()
    lock = threading.Lock()

    routed = {k: threading.Event() for k in "ab"}

    def on(sample: zenoh.Sample) -> None:
        if sample.payload.to_bytes() == b"probe":
            routed[str(sample.key_expr)[-1]].set()
            return
        if sample.key_expr == "zt/order/a":
            time.sleep(0.0005)  # a slower handler on one key must not let the other pass
        with lock:
            seen.append(int(sample.payload.to_bytes()))
            if len(seen) == total:
                done.set()

    with client(router) as sub_s, client(router) as pub_s:
        subs = [sub_s.declare_subscriber(f"zt/order/{k}", in_order(on)) for k in "ab"]
        pubs = {k: pub_s.declare_publisher(f"zt/order/{k}",
                                           congestion_control=zenoh.CongestionControl.BLOCK)
                for k in "ab"}
        # wait until both subscriptions are routed: a probe on each key gets through
        deadline = time.monotonic() + TIMEOUT
        for k in "ab":
            while not routed[k].is_set() and time.monotonic() < deadline:
                pubs[k].put(b"probe")
                routed[k].wait(0.05)
            assert routed[k].is_set(), f"subscription {k} never routed"
        for i in range(total):
            pubs["ab"[i % 2]].put(str(i).encode())
        assert done.wait(TIMEOUT), f"only {len(seen)} of {total} samples arrived"
        for s in subs:
            s.undeclare()
    assert seen == list(range(total))


_RX_THREADS = r"""
import os, threading
from fdi.zenoh_util import ZenohOptions, free_tcp_endpoint, open_session
ep = free_tcp_endpoint()
got = threading.Event()
with open_session(ZenohOptions(mode="peer", listen=[ep], multicast=False)) as a, \
        open_session(ZenohOptions(mode="client", connect=[ep])) as b:
    sub = a.declare_subscriber("zt/rx", lambda s: got.set())
    pub = b.declare_publisher("zt/rx")
    for _ in range(100):  # bounded: until one message has crossed the link
        pub.put(b"x")
        if got.wait(0.1):
            break
    comm = [open(f"/proc/self/task/{t}/comm").read() for t in os.listdir("/proc/self/task")]
    print(got.is_set(), sum(c.startswith("rx-") for c in comm))
    sub.undeclare()
    pub.undeclare()
"""


@pytest.mark.parametrize("runtime,expected", [(None, 1), ("(rx: (worker_threads: 3))", 3)])
def test_receive_runtime_has_one_worker_unless_set(runtime: str | None, expected: int) -> None:
    # A fresh interpreter: Zenoh reads $ZENOH_RUNTIME once, when its runtimes start.
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    out = subprocess.run([sys.executable, "-c", _RX_THREADS], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    crossed, rx = out.stdout.split()
    assert crossed == "True" and int(rx) == expected, out.stdout
