"""A node's main thread is woken by a message only once what it waits for holds."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from fdi.node_base import Node, NodeOptions


def test_messages_wake_the_waiter_once_its_wait_is_over(
        count_notifies: Callable[[Any], list[int]]) -> None:
    node = Node(NodeOptions(run_id="wake"))
    calls = count_notifies(node)
    got = [0]
    waiting = threading.Event()

    def pred() -> bool:
        waiting.set()
        return got[0] >= 5

    def messages() -> None:
        assert waiting.wait(10.0)
        for _ in range(5):  # what a callback subscriber does with each message
            with node.cond:
                got[0] += 1
                node._wake()

    feeder = threading.Thread(target=messages)
    feeder.start()
    with node.cond:
        assert node.wait_until(pred, 10.0)
    feeder.join(10.0)
    assert got[0] == 5
    assert calls[0] == 1  # the fifth message only
    assert node._waiting_for is None  # the wait is over: every message wakes again
    with node.cond:
        node._wake()
    assert calls[0] == 2


def test_a_waiter_whose_test_raises_is_woken(
        count_notifies: Callable[[Any], list[int]]) -> None:
    node = Node(NodeOptions(run_id="wake"))
    calls = count_notifies(node)

    def broken() -> bool:
        raise RuntimeError("a bug in a wait's test")

    node._waiting_for = broken
    with node.cond:
        node._wake()
    assert calls[0] == 1
