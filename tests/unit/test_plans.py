"""Command plans: how far a herder commands ahead, and how the world files and applies planned rows."""

from __future__ import annotations

import numpy as np

from cic_swarm.agent.main import horizon
from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.runtime.modes import plan_end, reach
from cic_swarm.scenario import load_scenario
from cic_swarm.transport.bus import InMemoryBus
from cic_swarm.transport.messages import Command
from cic_swarm.world.main import World, WorldConfig


def test_horizon_reaches_the_next_round_tick_or_the_end() -> None:
    assert horizon(0, 3000, 10) == 10
    assert horizon(10, 3000, 10) == 10
    assert horizon(13, 3000, 10) == 7  # a tick inside a stretch (after a missed command): to the next round
    assert horizon(2995, 3000, 10) == 5
    assert horizon(3000, 3000, 10) == 0  # no command at the last tick
    assert horizon(7, 3000, 0) == 1  # without estimation: this step only
    # realtime: through the next round tick and past its fusion deadline (8 steps of 10 ms) + 2
    assert reach(10, 8) == 20 and reach(1, 0) == 3
    assert plan_end(0, 3000, 10, 8) == 20 and plan_end(2990, 3000, 10, 8) == 2999


def _world() -> World:
    ep = Endpoint(InMemoryBus(), "r", VirtualClock())
    w = World(WorldConfig(run="r", scenario_toml=""), load_scenario("paper-cic-5x5-inverse"), ep)
    w.live = {0, 1}
    return w


def test_world_files_a_plan_and_applies_it_step_by_step() -> None:
    w = _world()
    rows = np.arange(18.0).reshape(9, 2) / 100.0
    w._on_command(Command("r", k=0, herder=0, udot=np.array([0.3, 0.0]), plan=rows))
    assert all(j in w.plans[0] for j in range(10)) and 10 not in w.plans[0]
    assert not w.covered(1) and w.waiting_for(1) == {1}  # (step 0 is a round tick: statuses due too)
    assert w.count.messages == 1 and w.count.late_commands == 0 and len(w.count.lateness_ms) == 1
    u0 = w.plant.u.copy()
    w.integrate()  # step 0: herder 0 moves by dt * its row 0; herder 1 has never commanded and stands still
    assert np.allclose(w.plant.u[0], u0[0] + w.sc.dt_s * np.array([0.3, 0.0]))
    assert np.array_equal(w.plant.u[1], u0[1])
    assert 0 not in w.plans[0] and 1 in w.plans[0]


def test_a_later_command_overrides_and_a_late_one_keeps_only_its_future_rows() -> None:
    w = _world()
    w._on_command(Command("r", k=0, herder=0, udot=np.zeros(2), plan=np.zeros((9, 2))))
    w._on_command(Command("r", k=2, herder=0, udot=np.ones(2), plan=np.ones((3, 2))))
    assert np.array_equal(w.plans[0][2], np.ones(2)) and np.array_equal(w.plans[0][6], np.zeros(2))
    w.plant.k = 5  # the world is at step 5: a command for steps 3 … 7 comes late
    w._on_command(Command("r", k=3, herder=1, udot=np.ones(2), plan=np.ones((4, 2))))
    assert w.count.late_commands == 1
    assert sorted(w.plans[1]) == [5, 6, 7]  # steps 3 and 4 are past; 5-7 are still useful
    w.live = {0}
    w._on_command(Command("r", k=0, herder=1, udot=np.ones(2)))  # a lost herder: ignored
    assert sorted(w.plans[1]) == [5, 6, 7]
