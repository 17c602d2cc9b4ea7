"""Faults on the virtual clock (``sim``) and over the in-memory bus in threads (the lockstep protocol of
``up``, encoded): lossy gossip and partitions give the same run both ways; kills, restarts and freezes are
taken back; nothing produces a non-finite estimate."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cic_swarm.scenario import loads_scenario
from cic_swarm.sim import build_swarm, run_sim
from tests.component.test_lockstep_memory import assert_same_numbers, run_distributed, short

LOSSY = (
    "[network]\ndrop = 0.2\nlatency_ms = 20.0\njitter_ms = 5.0\nduplicate = 0.05\napply_to = ['info', 'cmd', 'meas']\n"
    '[[faults]]\nkind = "partition"\nat_s = 2.0\nduration_s = 1.0\ngroups = [[0, 1], [2, 3, 4]]\n'
)


def finite(summary: dict[str, Any]) -> bool:
    def walk(v: Any) -> bool:
        if isinstance(v, dict):
            return all(walk(x) for x in v.values())
        if isinstance(v, list):
            return all(walk(x) for x in v)
        return not (isinstance(v, float) and not math.isfinite(v))

    return walk({k: v for k, v in summary.items() if k != "real_time_factor"})


def test_lossy_gossip_and_a_partition_give_the_same_run_over_the_bus_as_in_sim() -> None:
    toml = short("paper-cic-5x5-inverse", 4.0) + LOSSY
    sc = loads_scenario(toml, "lossy")
    reference = run_sim(sc).summary
    f = reference["faults"]
    assert f["dropped"]["info"] > 0 and f["dropped"]["cmd"] > 0 and f["dropped"]["meas"] > 0
    assert f["partitioned"]["info"] == 10 * 2 * 2 * 3  # 10 rounds, both ways across {0,1} | {2,3,4}
    assert f["delayed"]["info"] > 0 and f["duplicated"]["cmd"] > 0
    assert f["rounds_without_every_neighbour"] > 0
    assert [e["event"] for e in reference["events"] if "partition" in e["event"]] == [
        "partition_start",
        "partition_end",
    ]
    distributed = run_distributed(toml, sc.N)  # encoded, real threads on the wall clock: 20 ms are real
    assert_same_numbers(reference, distributed)
    assert finite(reference) and reference["estimation"]["rmse_evaders_m"] < 0.3


def test_the_world_counts_what_every_receiver_s_fault_layer_did() -> None:
    sc = loads_scenario(short("paper-cic-5x5-inverse", 3.0) + LOSSY, "lossy")
    swarm = build_swarm(sc)
    summary = swarm.run()
    agents: dict[str, int] = {}
    for a in swarm.agents:
        for key, n in a.ep.fault_counts.items():
            agents[key] = agents.get(key, 0) + n
    for what, key in (("dropped", "drop"), ("partitioned", "partition"), ("delayed", "delayed")):
        for fam in ("info", "meas"):
            assert summary["faults"][what][fam] == agents.get(f"{fam}.{key}", 0), (what, fam)
    assert summary["faults"]["dropped"]["cmd"] == swarm.world.ep.fault_counts["cmd.drop"]


def test_drop_keeps_the_pace_the_lost_messages_are_not_waited_for() -> None:
    sc = loads_scenario(short("paper-cic-5x5-inverse", 5.0) + "[network]\ndrop = 0.4\n", "drop")
    swarm = build_swarm(sc)
    summary = swarm.run()
    # on the virtual clock, every bounded wait that ran out would show as virtual time: none did
    assert swarm.clock.now() < 0.5, swarm.clock.now()
    assert summary["faults"]["dropped"]["info"] > 0 and summary["runtime"]["missed_commands"] == 0


def test_a_killed_and_restarted_herder_rejoins_and_reconverges() -> None:
    faults = (
        '[[faults]]\nkind = "kill"\nherder = 2\nat_s = 3.0\n'
        '[[faults]]\nkind = "restart"\nherder = 2\nat_s = 5.0\n'
    )
    sc = loads_scenario(short("paper-cic-5x5-inverse", 10.0) + faults, "restart")
    summary = run_sim(sc).summary
    events = [(e["event"], e.get("herder"), e["t"]) for e in summary["events"] if e["event"] != "checkpoint"]
    assert ("herder_lost", 2, 3.0) in events and ("herder_rejoined", 2, 5.0) in events
    assert summary["faults"]["herders_lost"] == 1 and summary["faults"]["herders_rejoined"] == 1
    (back,) = summary["estimation"]["reconverge_rounds"]
    assert back["herder"] == 2 and back["rounds"] is not None and back["rounds"] <= 5
    ts = run_sim(sc).series
    r = round(5.0 / 0.1)
    assert np.isfinite(ts["est_rmse_evaders_per_herder"][r:, 2]).all()
    assert finite(summary)


def test_a_frozen_herder_is_dropped_after_one_wait_and_taken_back_at_its_thaw() -> None:
    faults = '[[faults]]\nkind = "freeze"\nherder = 3\nat_s = 3.0\nduration_s = 2.0\n'
    sc = loads_scenario(short("paper-cic-5x5-inverse", 10.0) + faults, "freeze")
    swarm = build_swarm(sc)
    summary = swarm.run()
    events = [(e["event"], e.get("herder"), e["t"]) for e in summary["events"] if e["event"] != "checkpoint"]
    assert ("herder_lost", 3, 3.0) in events and ("herder_rejoined", 3, 5.0) in events
    assert [e for e in events if e[0] == "herder_lost"] == [("herder_lost", 3, 3.0)]  # nobody else
    # one bounded wait (the world's 3 s for the frozen herder), then the run goes on at its pace
    assert 2.9 < swarm.clock.now() < 3.5 + 2 * 0.1, swarm.clock.now()
    (back,) = summary["estimation"]["reconverge_rounds"]
    assert back["rounds"] == 1
    frozen = swarm.agents[3]
    assert frozen.state == "done" and summary["runtime"]["missed_commands"] <= 1
    assert finite(summary)
