"""Deadline misses and the zero-order hold (docs/design.md §3.7): the world's actuators
hold their last command, the applied tick travels in ``sense`` and in every packet, and a
receiver judges a held step against the command that was applied."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgpack
import numpy as np
import pytest

from fdi import wire
from fdi.core.faults import parse_fault
from fdi.core.residuals import ConsecutiveResidual
from fdi.core.sensing import NoiseParams
from fdi.scenario import RunConfig, ScenarioError, config_from_dict
from fdi.sim import Simulator
from fdi.world.world import World, WorldParams


def quiet_world(n: int = 3, **kw: object) -> World:
    return World(WorldParams(n=n, noise=NoiseParams.zero(), **kw))  # type: ignore[arg-type]


# ------------------------------------------------------------------ the world's hold


def test_hold_applies_the_previous_command_and_reports_its_tick() -> None:
    w = quiet_world()
    assert w.observe().applied.tolist() == [-1, -1, -1]
    u0 = np.array([[1.0, 0.0], [2.0, 0.5], [0.0, -1.0]])
    u1 = np.array([[-1.0, 3.0], [4.0, 4.0], [0.5, 0.5]])
    u2 = np.array([[7.0, 7.0], [8.0, 8.0], [9.0, 9.0]])
    late0 = np.array([False, False, True])  # robot 2's first command is late: zeros
    w.step(u0, late0)
    assert w.applied_tick.tolist() == [0, 0, -1]
    np.testing.assert_array_equal(w.u_applied, [u0[0], u0[1], [0.0, 0.0]])
    w.step(u1, np.array([False, True, False]))
    assert w.applied_tick.tolist() == [1, 0, 1]
    np.testing.assert_array_equal(w.u_applied, [u1[0], u0[1], u1[2]])
    assert w.observe().applied.tolist() == [1, 0, 1]  # the sense of tick 2 carries them
    # Robot 1's late command of tick 1 came during tick 2: it holds that one now.
    w.step(u2, np.array([False, True, False]))
    assert w.applied_tick.tolist() == [2, 1, 2]
    np.testing.assert_array_equal(w.u_applied[1], u1[1])
    # A command that never comes (real time, ``delayed`` off): the hold goes on.
    w.step(u2, np.array([False, True, False]), np.zeros(3, dtype=bool))
    assert w.applied_tick.tolist() == [3, 2, 3]
    w.step(u1, np.array([False, True, False]))
    assert w.applied_tick.tolist() == [4, 2, 4]
    np.testing.assert_array_equal(w.u_applied[1], u2[1])
    w.step(u2, np.zeros(3, dtype=bool))
    assert w.applied_tick.tolist() == [5, 5, 5]
    np.testing.assert_array_equal(w.u_applied, u2)


def test_a_fault_acts_on_the_held_command() -> None:
    w = quiet_world(faults=(parse_fault("1:bias=3,0@0"), parse_fault("2:scale=0.5@0")))
    u0 = np.array([[1.0, 0.0], [2.0, 0.5], [4.0, -2.0]])
    u1 = np.array([[-1.0, 3.0], [5.0, 5.0], [6.0, 6.0]])
    w.step(u0, np.zeros(3, dtype=bool))
    w.step(u1, np.array([False, True, True]))
    np.testing.assert_array_equal(w.u_applied, [u1[0], u0[1] + [3.0, 0.0], 0.5 * u0[2]])
    assert w.applied_tick.tolist() == [1, 0, 0]


def test_a_command_that_comes_after_its_step_is_held_from_the_next_one() -> None:
    """Real time: a late command replaces an older held one from the next step on, and
    the applied tick says so; an older or a future one is not taken."""
    w = quiet_world()
    u0 = np.array([[1.0, 0.0], [2.0, 0.5], [0.0, -1.0]])
    w.step(u0, np.zeros(3, dtype=bool))
    none = np.zeros(3, dtype=bool)
    w.step(np.zeros((3, 2)), np.array([False, True, False]), none)  # robot 1 misses tick 1
    late1 = np.array([5.0, 6.0])
    assert w.hold_late(1, 1, late1)  # it arrives during tick 2
    assert not w.hold_late(1, 0, [9.0, 9.0])  # older than the one held now
    assert not w.hold_late(1, 2, [9.0, 9.0])  # tick 2 is not stepped yet: not late
    assert w.observe().applied.tolist() == [1, 0, 1]  # the step 1 -> 2 held tick 0's
    w.step(np.ones((3, 2)), np.array([False, True, False]), none)  # and tick 2
    assert w.applied_tick.tolist() == [2, 1, 2]
    np.testing.assert_array_equal(w.u_applied[1], late1)
    with pytest.raises(ValueError, match="finite"):
        w.hold_late(1, 2, [np.nan, 0.0])


def test_a_command_held_past_the_watchdog_expires_to_zero() -> None:
    """A command held longer than ``hold_limit_s`` expires: the robot applies zero and
    reports applied tick -1 until a new command arrives; the others are untouched, and
    with no limit the hold lasts."""
    dt, limit = 0.01, 0.05  # five ticks
    w = quiet_world(dt=dt, hold_limit_s=limit)
    endless = quiet_world(dt=dt, hold_limit_s=float("inf"))
    u0 = np.array([[1.0, 0.0], [2.0, 0.5], [0.0, -1.0]])
    for world in (w, endless):
        world.step(u0, np.zeros(3, dtype=bool))
    miss = np.array([False, True, False])
    for k in range(1, 9):  # robot 1 misses ticks 1..8: it holds tick 0's command
        for world in (w, endless):
            world.step(np.full((3, 2), float(k)), miss, np.zeros(3, dtype=bool))
        held_for = k  # ticks since tick 0, the command it holds
        if held_for <= 5:
            assert w.applied_tick[1] == 0 and np.array_equal(w.u_applied[1], u0[1]), k
        else:
            assert w.applied_tick[1] == -1 and np.array_equal(w.u_applied[1], [0.0, 0.0]), k
        assert endless.applied_tick[1] == 0 and np.array_equal(endless.u_applied[1], u0[1])
        assert w.applied_tick[[0, 2]].tolist() == [k, k]
    assert w.hold_expired == 1 and endless.hold_expired == 0  # one hold expired
    assert w.observe().applied.tolist() == [8, -1, 8]
    w.step(np.full((3, 2), 9.0), np.zeros(3, dtype=bool))  # a new command: held again
    assert w.applied_tick.tolist() == [9, 9, 9] and np.array_equal(w.u_applied[1], [9.0, 9.0])
    with pytest.raises(ValueError, match="hold_limit_s"):
        WorldParams(hold_limit_s=0.0)
    with pytest.raises(ScenarioError, match="hold_limit_s"):
        RunConfig(hold_limit_s=float("nan"))
    assert config_from_dict({"hold_limit_s": 0.2}).world_params().hold_limit_s == 0.2


def test_step_checks_the_late_mask() -> None:
    w = quiet_world()
    with pytest.raises(ValueError, match="late"):
        w.step(np.zeros((3, 2)), np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match="late"):
        WorldParams(late=1.0)
    with pytest.raises(ScenarioError, match="late"):
        RunConfig(late=-0.1)
    assert config_from_dict({"late": 0.05}).world_params().late == 0.05


def test_late_draws_are_deterministic_and_have_the_rate() -> None:
    n, ticks = 50, 2000
    masks = {}
    for seed, p in [(3, 0.05), (3, 0.01), (4, 0.05)]:
        w = quiet_world(n=n, seed=seed, late=p)
        masks[seed, p] = np.stack([w.late_mask(k) for k in range(ticks)])
    again = quiet_world(n=n, seed=3, late=0.05)
    assert np.array_equal(np.stack([again.late_mask(k) for k in range(ticks)]),
                          masks[3, 0.05])
    for (_, p), m in masks.items():  # n * ticks = 1e5 draws: 4.5 sigma < 0.1 p
        assert abs(m.mean() - p) < 4.5 * np.sqrt(p * (1 - p) / m.size), (p, m.mean())
    # one uniform per (seed, robot, tick): raising P only adds misses; seeds differ
    assert not (masks[3, 0.01] & ~masks[3, 0.05]).any()
    assert (masks[3, 0.05] != masks[4, 0.05]).mean() > 0.05
    assert not quiet_world(n=n).late_mask(7).any()
    # stepping without a mask applies the draws
    w = quiet_world(n=n, seed=3, late=0.05)
    for k in range(20):
        w.step(np.ones((n, 2)) * k)
        assert np.array_equal(w.applied_tick < k, masks[3, 0.05][k] & (w.applied_tick < k))
        assert np.array_equal(w.applied_tick == k, ~masks[3, 0.05][k])


# ------------------------------------------------------------------ the wire


def test_the_wire_carries_the_applied_tick_and_rejects_bad_ones() -> None:
    sense = wire.decode_sense(wire.encode_sense(
        2, 10, 0.1, [0.0, 0.0], [1.0, 0.0], [], [], [], [0.0, 0.0], [0.0, 0.0], 9, 7))
    assert sense.applied == 7
    assert wire.sense_to_observation(sense).applied_ticks().tolist() == [7]
    tx = wire.decode_tx(wire.encode_tx(3, 5, 10, [0.0, 0.0], [1.0, 0.0], [], [], [], [], -1))
    assert tx.applied == -1
    assert wire.tx_to_packets(wire.TxBatch.of([tx])).applied.tolist() == [-1]
    # absent (an outside client that does not know the field): on time
    m = msgpack.unpackb(wire.encode_tx(3, 5, 10, [0.0, 0.0], [1.0, 0.0], [], [], [], [], 9))
    del m["applied"]
    tx = wire.decode_tx(msgpack.packb(m))
    assert tx.applied is None and wire.tx_to_packets(wire.TxBatch.of([tx])).applied.tolist() == [9]
    for bad in (10, 11, -2):  # not before the tick, or below -1
        m["applied"] = bad
        with pytest.raises(wire.WireError) as e:
            wire.decode_tx(msgpack.packb(m))
        assert e.value.reason == "value"
    m["applied"] = 3.0
    with pytest.raises(wire.WireError):
        wire.decode_tx(msgpack.packb(m))


# ------------------------------------------------------------------ residuals of a held step


def test_consecutive_residual_uses_the_applied_ticks_model_input() -> None:
    gen = ConsecutiveResidual(dt=0.1, depth=4)
    key = np.array([5], dtype=np.int64)
    u = {10: [1.0, 0.0], 11: [2.0, 0.0], 12: [3.0, 0.0], 13: [4.0, 0.0], 14: [5.0, 0.0]}
    v = np.zeros((1, 2))
    gen.update(key, 10, v, np.array([u[10]]))
    v = v + 0.1 * np.array([u[10]])  # step 10 -> 11 on time
    present, r = gen.update(key, 11, v, np.array([u[11]]), np.array([10]))
    assert present.tolist() == [True] and np.abs(r).max() < 1e-12
    v = v + 0.1 * np.array([u[10]])  # step 11 -> 12 holds tick 10's command
    present, r = gen.update(key, 12, v, np.array([u[12]]), np.array([10]))
    assert present.tolist() == [True] and np.abs(r).max() < 1e-12
    present, r = gen.update(key, 13, v + 0.1 * np.array([u[10]]), np.array([u[13]]),
                            np.array([12]))  # said tick 12 was applied: residual 2 m/s^2
    assert present.tolist() == [True]
    np.testing.assert_allclose(r[0], [2.0, 0.0], atol=1e-9)
    # older than the depth, never received, or in the future: a hole
    for applied in (8, -1, 14):
        g = ConsecutiveResidual(dt=0.1, depth=4)
        for k in range(8, 14):
            g.update(key, k, np.zeros((1, 2)), np.array([u.get(k, [0.0, 0.0])]))
        present, _ = g.update(key, 14, np.zeros((1, 2)), np.array([u[14]]),
                              np.array([applied]))
        assert present.tolist() == [False], applied


def run_held(cfg: RunConfig, ignore_applied: bool = False) -> tuple[float, int, int]:
    """Worst packet residual energy over the run, residual samples, held steps."""
    sim = Simulator(cfg)
    if ignore_applied:
        gen = sim.agents.packet_gen
        update = gen.update
        gen.update = lambda keys, tick, v, u, applied=None: update(keys, tick, v, u)
    worst, samples, held = 0.0, 0, 0
    for _ in range(cfg.ticks):
        sim.step()
        held += int((sim.world.applied_tick < sim.world.k - 1).sum())
        j, valid = sim.agents.packet_bank.evaluate("energy")
        if valid.any():
            worst = max(worst, float(j[valid].max()))
            samples += int(sim.agents.packet_bank.count.sum())
    return worst, samples, held


def test_packet_residual_of_held_steps_is_zero_without_noise_and_loss() -> None:
    """tests/test_fdi.py::test_packet_residual_is_zero_without_noise_and_loss with a
    fifth of the commands late: still zero to 1e-9, and not so if the receiver ignored
    the applied tick."""
    cfg = RunConfig(duration=6.0, noise=NoiseParams.zero(), late=0.2)
    worst, samples, held = run_held(cfg)
    assert held > 0.15 * cfg.n * cfg.ticks
    assert samples > 10_000
    assert worst < 1e-9, worst
    worst_ignoring, _, _ = run_held(dataclasses.replace(cfg, duration=3.0),
                                    ignore_applied=True)
    assert worst_ignoring > 1e-2, worst_ignoring


def test_a_robot_knows_which_of_its_commands_was_applied() -> None:
    """What robot i takes as its own applied command (its tracker predicts with it) is
    what its actuator applied, and its packet says which tick that was."""
    cfg = RunConfig(n=4, duration=1.0, noise=NoiseParams.zero(), late=0.3, init_side=10.0)
    sim = Simulator(cfg)
    held_before = None
    holds = 0
    for _ in range(cfg.ticks):
        obs = sim.world.observe()
        sim.step()
        group, out = sim.agents, sim.last
        assert out is not None
        assert out.packets.applied.tolist() == obs.applied.tolist()
        assert group.applied_tick.tolist() == obs.applied.tolist()
        if held_before is not None:
            np.testing.assert_array_equal(group.u_applied, held_before)
        held_before = sim.world.u_applied.copy()  # what the actuators applied (no fault)
        holds += int((obs.applied < obs.tick - 1).sum())
    assert holds > 0.2 * cfg.n * cfg.ticks
    assert not group.rejected


# ------------------------------------------------------------------ the command line


def test_fdi_sim_late_option_and_scenario_key(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fdi.cli import app
    from fdi.record import load

    runner = CliRunner()
    out = tmp_path / "run"
    res = runner.invoke(app, ["sim", "--late", "0.2", "--duration", "0.5", "--no-plots",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    rec = load(out)
    assert rec.config["late"] == 0.2
    held = (rec.u != rec.u_cmd).any(axis=2)  # applied input != command: a held step
    assert 0.1 < held.mean() < 0.3, held.mean()
    scen = tmp_path / "s.toml"
    scen.write_text("n = 4\nduration = 0.3\nlate = 0.5\n")
    res = runner.invoke(app, ["sim", "--scenario", str(scen), "--late", "0", "--no-plots",
                              "--out", str(tmp_path / "run2")])
    assert res.exit_code == 0, res.output
    rec = load(tmp_path / "run2")
    assert rec.config["late"] == 0.0 and np.array_equal(rec.u, rec.u_cmd)
    res = runner.invoke(app, ["sim", "--late", "1.5", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "late must be in [0, 1)" in res.output
