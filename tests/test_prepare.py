"""A tick's packet side done ahead (``AgentGroup.prepare``) changes nothing of a robot."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.agent.agent import HOLD_DEPTH, AgentGroup, AgentOutput
from fdi.core.faults import parse_fault
from fdi.core.packets import Inbox
from fdi.netem.relay import Relay
from fdi.scenario import RunConfig
from fdi.world.world import World


def _fields(o: AgentOutput) -> list[np.ndarray]:
    lk = o.links
    return [o.u, o.packets.p, o.packets.v, o.packets.table.p, o.packets.table.flagged,
            o.alarms, lk.nbr, lk.mode, lk.plr, lk.j_packet, lk.j_sensor, lk.flagged]


def _stop_run(late: float = 0.0) -> tuple[RunConfig, World, AgentGroup, Relay]:
    """Six robots with loss and a stop at 0.8 s: long enough for the PLR windows' first
    EM fits (tick 200) and for the stop's detection, so that links are counted, judged in
    both modes and flagged; ``late``, the probability that a command misses its tick.
    The world, the flock's group and the relay."""
    cfg = RunConfig(n=6, seed=2, duration=2.5, init_side=25.0, loss=("bernoulli:0.3",),
                    faults=(parse_fault("1:stop@0.8"),), late=late)
    return (cfg, World(cfg.world_params()), AgentGroup(np.arange(cfg.n), cfg.agent_params()),
            Relay(cfg.loss_model(), cfg.flock.r))


def test_prepare_then_act_equals_act_bit_for_bit() -> None:
    cfg, w, flock, relay = _stop_run()
    plain = [AgentGroup([i], cfg.agent_params()) for i in range(cfg.n)]
    ahead = [AgentGroup([i], cfg.agent_params()) for i in range(cfg.n)]
    inbox = Inbox.empty()
    alarms = 0
    for k in range(cfg.ticks):
        obs = w.observe()
        for i in range(cfg.n):
            mine = Inbox.for_one(i, inbox.packets.take(inbox.pkt[inbox.dst == i]))
            a = plain[i].act(obs.for_robots([i]), mine)
            ahead[i].prepare(k, mine)
            b = ahead[i].act(obs.for_robots([i]))
            for x, y in zip(_fields(a), _fields(b), strict=True):
                assert np.array_equal(x, y, equal_nan=True), f"robot {i}, tick {k}"
            assert a.rejected == b.rejected
            alarms += a.alarms.shape[0]
        everyone = flock.act(obs, inbox)
        inbox = relay.deliver(everyone.packets, w.p, w.t).inbox
        w.step(everyone.u)
    assert alarms > 0  # the stop was flagged: the judged path ran
    fitted = [est for g in ahead for est in g.plr.estimators if est._fitted.any()]
    assert fitted  # and EM refits ran inside prepare


@pytest.mark.parametrize("late", [0.0, 0.2])
def test_single_robot_groups_equal_the_flock_s_group_bit_for_bit(late: float) -> None:
    # An agent process runs a group of one; fdi sim runs one group of all. With a stop
    # flagged, the robots around it steer (robot_command's isolation path, with the
    # scalar law for the unflagged pairs) and the two must still agree to the bit; with
    # late commands, actuators hold (the applied command found, kept or unknown).
    cfg, w, flock, relay = _stop_run(late)
    singles = [AgentGroup([i], cfg.agent_params()) for i in range(cfg.n)]
    inbox = Inbox.empty()
    steering = held = 0
    for k in range(cfg.ticks):
        obs = w.observe()
        everyone = flock.act(obs, inbox)
        for i in range(cfg.n):
            mine = Inbox.for_one(i, inbox.packets.take(inbox.pkt[inbox.dst == i]))
            one = singles[i].act(obs.for_robots([i]), mine)
            assert np.array_equal(one.u[0].view(np.int64), everyone.u[i].view(np.int64)), \
                f"robot {i}, tick {k}"
            assert one.packets.applied.tolist() == everyone.packets.applied[i:i + 1].tolist()
            steering += int(one.packets.table.flagged.any())
            held += int(obs.applied_ticks()[i] < k - 1)
        inbox = relay.deliver(everyone.packets, w.p, w.t).inbox
        w.step(everyone.u)
    assert steering > 0  # robots had a flagged robot in their table: isolation ran
    assert (held > 0) == (late > 0)  # late: actuators held older commands


def test_a_stale_preparation_is_heard_and_the_new_inbox_taken() -> None:
    cfg = RunConfig(n=3, seed=1, duration=0.5, init_side=10.0)
    w = World(cfg.world_params())
    flock = AgentGroup(np.arange(cfg.n), cfg.agent_params())
    me = AgentGroup([0], cfg.agent_params())
    relay = Relay(cfg.loss_model(), cfg.flock.r)
    inbox = Inbox.empty()
    for k in range(4):
        obs = w.observe()
        mine = Inbox.for_one(0, inbox.packets.take(inbox.pkt[inbox.dst == 0]))
        if k == 2:
            me.prepare(k, mine)
            with pytest.raises(ValueError, match="prepared"):
                me.prepare(k, mine)  # twice without an act
        elif k == 3:
            # Tick 2 was prepared but its readings never acted on (a skipped real-time
            # tick): tick 3 acts on its own packets.
            out = me.act(obs.for_robots([0]), mine)
            assert out.tick == 3 and me._prepared is None
            assert set(out.links.nbr.tolist()) == {1, 2}
        else:
            me.act(obs.for_robots([0]), mine)
        everyone = flock.act(obs, inbox)
        inbox = relay.deliver(everyone.packets, w.p, w.t).inbox
        w.step(everyone.u)
    obs = w.observe()
    mine = Inbox.for_one(0, inbox.packets.take(inbox.pkt[inbox.dst == 0]))
    me.prepare(int(obs.tick) + 1, mine)
    with pytest.raises(ValueError, match="prepared, not tick"):
        me.act(obs.for_robots([0]))  # an older tick than the prepared one
    me2 = AgentGroup([0], cfg.agent_params())
    me2.prepare(0, Inbox.empty())
    with pytest.raises(ValueError, match="no other inbox"):
        me2.act(World(cfg.world_params()).observe().for_robots([0]), mine)


@pytest.mark.parametrize(("applied", "prev"), [(9, 9), (8, 9), (12, 9), (4, 9), (4, 4),
                                                (-1, 9), (-1, -1), (7, -1)])
def test_one_robot_s_applied_command_is_the_group_s(applied: int, prev: int) -> None:
    """A group of one finds the command its actuator applied (found in its last
    HOLD_DEPTH commands, in the future, held from before, unknown, none) as a group of
    two robots in the same state does, with the same rejections."""
    params = RunConfig(n=2).agent_params()
    one, two = AgentGroup([0], params), AgentGroup([0, 1], params)
    rng = np.random.default_rng(100 + applied + 20 * prev)
    hist, before = rng.normal(size=(HOLD_DEPTH, 2, 2)), rng.normal(size=(2, 2))
    ticks = np.arange(10 - HOLD_DEPTH, 10)
    for g, q in ((one, 1), (two, 2)):
        g.u_hist = hist[:, :q].copy()
        g.u_hist_tick[ticks % HOLD_DEPTH] = ticks
        g.u_applied, g.applied_tick = before[:q].copy(), np.full(q, prev, dtype=np.int64)
    a1 = one._own_applied(10, np.array([applied]))
    a2 = two._own_applied(10, np.array([applied, applied]))
    assert a1.dtype == a2.dtype == np.int64 and a1.tolist() == a2[:1].tolist()
    assert one.u_applied.shape == (1, 2)
    assert one.u_applied.view(np.int64).tolist() == two.u_applied[:1].view(np.int64).tolist()
    assert {r: 2 * c for r, c in one.rejected.items()} == two.rejected
