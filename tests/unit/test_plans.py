"""Command plans: how far a herder commands ahead, and how the world files and applies planned rows."""

from __future__ import annotations

import numpy as np

from cic_swarm.agent.main import _horizon, _reach
from cic_swarm.scenario import scenario_text
from cic_swarm.transport.bus import InMemoryBus
from cic_swarm.transport.messages import Command
from cic_swarm.world.main import World, WorldConfig


def test_horizon_reaches_the_next_round_tick_or_the_end() -> None:
    assert _horizon(0, 3000, 10) == 10
    assert _horizon(10, 3000, 10) == 10
    assert _horizon(13, 3000, 10) == 7  # a tick inside a stretch (after a missed command): to the next round
    assert _horizon(2995, 3000, 10) == 5
    assert _horizon(3000, 3000, 10) == 0  # no command at the last tick
    assert _horizon(7, 3000, 0) == 1  # without estimation: this step only
    assert _reach(10) == 15 and _reach(1) == 2


def _world() -> World:
    w = World(WorldConfig(run="r", scenario_toml=scenario_text("paper-cic-5x5-inverse")), InMemoryBus())
    w.live = {0, 1}
    return w


def test_world_files_a_plan_and_applies_it_step_by_step() -> None:
    w = _world()
    rows = np.arange(18.0).reshape(9, 2) / 100.0
    w._on_command(Command("r", k=0, herder=0, udot=np.array([0.3, 0.0]), plan=rows), 0, w.clock())
    assert all(w._covered(0, j) for j in range(10)) and not w._covered(0, 10)
    assert not w._covered(1, 0)
    assert w.count.messages == 1 and w.count.late_commands == 0 and len(w.count.lateness_ms) == 1
    u0 = w.plant.u.copy()
    w._step()  # step 0: herder 0 moves by dt * its row 0; herder 1 has never commanded and stands still
    assert np.allclose(w.plant.u[0], u0[0] + w.sc.dt_s * np.array([0.3, 0.0]))
    assert np.array_equal(w.plant.u[1], u0[1])
    assert not w._covered(0, 0) and w._covered(0, 1)


def test_a_later_command_overrides_and_a_late_one_keeps_only_its_future_rows() -> None:
    w = _world()
    w._on_command(Command("r", k=0, herder=0, udot=np.zeros(2), plan=np.zeros((9, 2))), 0, w.clock())
    w._on_command(Command("r", k=2, herder=0, udot=np.ones(2), plan=np.ones((3, 2))), 0, w.clock())
    assert np.array_equal(w.plans[0][2], np.ones(2)) and np.array_equal(w.plans[0][6], np.zeros(2))
    w._on_command(Command("r", k=3, herder=1, udot=np.ones(2), plan=np.ones((4, 2))), 5, w.clock())
    assert w.count.late_commands == 1
    assert sorted(w.plans[1]) == [5, 6, 7]  # steps 3 and 4 are past; 5-7 are still useful
    w.live = {0}
    w._on_command(Command("r", k=0, herder=1, udot=np.ones(2)), 0, w.clock())  # a lost herder: ignored
    assert sorted(w.plans[1]) == [5, 6, 7]
