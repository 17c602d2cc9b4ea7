"""Stepping modes are a registry of policy pairs: a new mode is one ``Mode`` (and its test), nothing else.

Shown with a mode defined only here — ``paced``: the realtime world (it steps on the clock whatever has
arrived) with lockstep herders (they fuse a round before commanding). On virtual time with an instant
network and no compute time every command is in before its step, so ``paced`` must give lockstep's numbers.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from cic_swarm.errors import ConfigError
from cic_swarm.runtime.modes import MODES, LockstepAgent, Mode, RealtimeWorld, get_mode
from cic_swarm.scenario import loads_scenario
from cic_swarm.sim import build_swarm
from tests.component.test_lockstep_memory import assert_same_numbers, short


@pytest.fixture
def paced() -> Iterator[Mode]:
    mode = Mode("paced", 0.5, RealtimeWorld, LockstepAgent, "realtime world, lockstep herders (test only)")
    MODES[mode.name] = mode
    try:
        yield mode
    finally:
        del MODES[mode.name]


def test_a_mode_defined_in_a_test_runs_and_matches_lockstep_on_virtual_time(paced: Mode) -> None:
    sc = loads_scenario(short("paper-cic-5x5-inverse", 2.0), "paper-cic-5x5-inverse")
    lockstep = build_swarm(sc, mode="lockstep").run()
    swarm = build_swarm(sc, mode="paced")
    s = swarm.run()
    assert s["mode"] == "paced"
    assert s["runtime"]["missed_commands"] == 0 and s["runtime"]["missed_rounds"] == 0
    assert swarm.clock.now() >= 0.5 + 2.0  # it stepped on the (virtual) clock, from the start's lead
    # the world's messages differ (realtime ticks every round tick and the last; lockstep the same here),
    # everything the herding and the estimation produced is the same
    assert_same_numbers(lockstep, s, ignore=frozenset({"comm.messages"}))


def test_an_unknown_mode_is_a_config_error_naming_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown mode 'warp'; known: lockstep, realtime"):
        get_mode("warp")
    with pytest.raises(ConfigError, match="unknown mode"):
        build_swarm(loads_scenario(short("paper-5x5-inverse", 0.5), "x"), mode="warp").run()
