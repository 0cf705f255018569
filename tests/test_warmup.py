"""The agent's warm-up (``fdi.agent.warmup``) changes nothing of a real robot."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from fdi.agent.agent import AgentGroup
from fdi.agent.warmup import warm_up
from fdi.core.faults import parse_fault
from fdi.core.packets import Inbox
from fdi.netem.relay import Relay
from fdi.scenario import RunConfig
from fdi.world.world import World


def _robot_outputs(cfg: RunConfig, robot: int, warm_at: set[int]) -> list[np.ndarray]:
    """Robot ``robot``'s command, packet and alarms per tick, as an agent process of one
    computes them, with a warm-up run before the ticks in ``warm_at``."""
    w = World(cfg.world_params())
    flock = AgentGroup(np.arange(cfg.n), cfg.agent_params())
    me = AgentGroup([robot], cfg.agent_params())
    relay = Relay(cfg.loss_model(), cfg.flock.r)
    inbox = Inbox.empty()
    out = []
    for k in range(cfg.ticks):
        if k in warm_at:
            warm_up(cfg.agent_params())
        obs = w.observe()
        mine = inbox.packets.take(inbox.pkt[inbox.dst == robot])
        o = me.act(obs.for_robots([robot]), Inbox.for_one(robot, mine))
        everyone = flock.act(obs, inbox)
        out.append(np.concatenate([o.u.ravel(), o.packets.p.ravel(), o.packets.v.ravel(),
                                   o.alarms.ravel().astype(float), o.links.j_packet]))
        inbox = relay.deliver(everyone.packets, w.p, w.t).inbox
        w.step(everyone.u)
    return out


def test_warm_up_changes_no_state_of_the_real_robot() -> None:
    cfg = RunConfig(n=5, seed=4, duration=1.5, init_side=20.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("2:stop@0.5"),))
    plain = _robot_outputs(cfg, 1, set())
    warmed = _robot_outputs(cfg, 1, {0, 1, 60})
    assert len(plain) == cfg.ticks
    for k, (a, b) in enumerate(zip(plain, warmed, strict=True)):
        assert np.array_equal(a, b, equal_nan=True), f"tick {k} differs"


def test_warm_up_runs_the_packet_path() -> None:
    out, secs = warm_up(RunConfig().agent_params())
    assert secs > 0 and out.u.shape == (1, 2) and np.all(np.isfinite(out.u))
    assert out.links.nbr.size == 2  # both synthetic neighbours are in its table


def test_warm_up_loads_no_scipy_into_an_agent_process() -> None:
    # An agent never searches neighbours (docs/design.md §9.2): its rehearsal must not
    # import scipy either (0.47 s and its memory in every agent process).
    code = ("import sys; from fdi.scenario import RunConfig; from fdi.agent.node import "
            "AgentNode; AgentNode._warm_up(RunConfig().agent_params()); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout
