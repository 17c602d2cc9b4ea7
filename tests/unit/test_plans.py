"""Command plans: how far a herder commands ahead, and how the world files and applies planned rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cic_swarm.agent.main import horizon
from cic_swarm.errors import RunError
from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.runtime.modes import plan_end, reach
from cic_swarm.scenario import load_scenario
from cic_swarm.transport.bus import InMemoryBus, LivelinessEvent
from cic_swarm.transport.messages import Command, Start
from cic_swarm.world.main import START_ROSTER_GRACE_S, World, WorldConfig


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


def _start(w: World) -> Start:
    return Start(run="r", mode="lockstep", t0=0.0, herders=list(range(w.sc.N)))


def test_a_start_that_overtakes_a_herders_token_waits_for_it() -> None:
    """The supervisor saw the whole roster; this world's session may hear of the last token a moment later."""
    w = _world()
    w.live = set()
    for i in range(w.sc.N - 1):
        w.handle(LivelinessEvent(w.keys.alive_herder(i), True))
    w.handle((w.keys.ctl_start, _start(w)))
    assert w.policy is None  # not started: herder 4 is not alive yet for this world
    w.handle(LivelinessEvent(w.keys.alive_herder(w.sc.N - 1), True))
    assert w.policy is not None and w.live == set(range(w.sc.N))


def test_a_herder_missing_after_the_start_grace_is_named() -> None:
    w = _world()
    w.live = set()
    for i in range(w.sc.N - 1):
        w.handle(LivelinessEvent(w.keys.alive_herder(i), True))
    w.handle((w.keys.ctl_start, _start(w)))
    w.on_time(w.clock.now() + 0.5 * START_ROSTER_GRACE_S)  # within the grace: a waiting status, no error
    assert w.policy is None
    with pytest.raises(RunError, match=r"herders \[4\] are not alive at the start"):
        w.on_time(w.clock.now() + START_ROSTER_GRACE_S)


def test_up_hands_its_zenoh_config_to_every_child(tmp_path: Path) -> None:
    from cic_swarm.supervisor import Supervisor, UpConfig

    conf = tmp_path / "z.json5"
    conf.write_text("{}")
    sc = load_scenario("paper-3x3-heterogeneous")
    sup = Supervisor(
        UpConfig(scenario_ref="paper-3x3-heterogeneous", scenario=sc, out_dir=tmp_path, zenoh_config=conf),
        lambda connect: InMemoryBus(),
        "tcp/127.0.0.1:7447",
    )
    spawned: list[list[str]] = []
    sup._spawn = lambda role, args: spawned.append(args)  # type: ignore[assignment, method-assign, return-value]
    sup.start_router()
    sup.start_children()
    assert len(spawned) == 1 + 1 + sc.N
    for args in spawned:
        assert args[args.index("--zenoh-config") + 1] == str(conf.resolve())
