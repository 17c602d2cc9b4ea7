"""Faults in `cic-swarm up` (real processes over Zenoh on loopback): a lossy, partitioned lockstep run equals
``sim``; a frozen herder (SIGSTOP 5 s, SIGCONT) is taken back, lockstep and realtime, and the run keeps its
pace and herds; a killed herder's restarted process rejoins."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from cic_swarm.scenario import load_scenario, scenario_text
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import assert_same_numbers, short
from tests.system.conftest import load_summary, run_cli

pytestmark = pytest.mark.system

FREEZE = '[[faults]]\nkind = "freeze"\nherder = 1\nat_s = 5.0\nduration_s = 5.0\n'
# In up a freeze lands a step or more after its time (the supervisor acts on the world's status), and where
# the herd is after 5 s with one herder stuck decides whether IC brings it back in time: freezing herder 1 at
# 4.8 … 5.3 s ends within 0.03 … 0.17 m in sim, herder 3 within 0.04 … 3.4 m (README, Faults). The lockstep
# bar is the realtime default's, 0.3 m; realtime has its own (below).


def scenario(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def events(s: dict[str, object]) -> list[tuple[str, int | None]]:
    return [(e["event"], e.get("herder")) for e in s["events"] if e["event"] != "checkpoint"]  # type: ignore[attr-defined,index]


def test_lockstep_up_with_lossy_gossip_and_a_partition_equals_sim(tmp_path: Path) -> None:
    text = short("paper-cic-5x5-inverse", 6.0) + (
        "[network]\ndrop = 0.2\n"
        '[[faults]]\nkind = "partition"\nat_s = 2.0\nduration_s = 2.0\ngroups = [[0, 1], [2, 3, 4]]\n'
    )
    path = scenario(tmp_path, "lossy", text)
    out = tmp_path / "up"
    r = run_cli(["up", str(path), "--out", str(out), "--quiet"])
    assert r.returncode in (0, 1), r.stdout + r.stderr
    s = load_summary(out)
    reference = run_sim(load_scenario(path)).summary
    assert s["faults"]["dropped"]["info"] > 0 and s["faults"]["partitioned"]["info"] == 20 * 12
    assert_same_numbers(reference, s)


def _run(tmp_path: Path, name: str, text: str, *extra: str) -> tuple[dict[str, object], float]:
    path = scenario(tmp_path, name, text)
    out = tmp_path / name
    t0 = time.monotonic()
    r = run_cli(["up", str(path), "--out", str(out), "--quiet", *extra])
    wall = time.monotonic() - t0
    assert r.returncode in (0, 1), r.stdout + r.stderr
    return load_summary(out), wall


def test_a_frozen_herder_is_taken_back_in_lockstep_and_the_run_keeps_its_pace(tmp_path: Path) -> None:
    base = scenario_text("paper-cic-5x5-inverse")
    clean, clean_wall = _run(tmp_path, "clean", base)
    s, wall = _run(tmp_path, "freeze", base + FREEZE)
    assert ("herder_lost", 1) in events(s) and ("herder_rejoined", 1) in events(s)
    back = [e for e in s["events"] if e["event"] == "herder_rejoined"]  # type: ignore[attr-defined]
    assert [e["t"] for e in back] == [10.0]  # lockstep: taken back at its thaw, as in sim
    assert [e for e in events(s) if e[0] == "herder_lost"] == [("herder_lost", 1)]
    assert s["final_error_max_m"] <= 0.3
    # one bounded wait (3 s) for the frozen herder, not one per step; generous for a loaded machine
    assert wall < 2.0 * clean_wall + 6.0, (wall, clean_wall)
    assert clean["success"]


def test_a_frozen_herder_is_taken_back_in_realtime(tmp_path: Path) -> None:
    s, _ = _run(tmp_path, "freeze-rt", scenario_text("paper-cic-5x5-inverse") + FREEZE, "--mode", "realtime")
    log = (tmp_path / "freeze-rt" / "logs" / "herder-1.log").read_text(encoding="utf-8")
    assert ("herder_rejoined", 1) in events(s), (s["events"], log[-3000:])
    (back,) = [e for e in s["events"] if e["event"] == "herder_rejoined"]  # type: ignore[attr-defined]
    # at its first command after the thaw — or, when Zenoh does not mend its session (1 run in 6–12 here),
    # after its 5 s reconnect bound, a fresh session and a join like a restart's (generous for a loaded machine)
    assert 10.0 <= back["t"] < 22.0, back
    (rounds,) = s["estimation"]["reconverge_rounds"]  # type: ignore[index]
    assert rounds["rounds"] is not None and rounds["rounds"] <= 5, rounds
    # It herds on — how well is CIC's own business, and timing decides it in realtime: 20 runs of this on
    # one machine ended within 0.03 … 0.32 m, two above 0.3 m, where the herders drifted out of each other's
    # 6.5 m communication range after the thaw and each group's estimate of the others ran on prediction
    # alone (the same split sim shows for a freeze of herder 3, README Faults). The bar: closer than at 1 s.
    assert s["final_error_max_m"] < s["checkpoints"]["1"], s["checkpoints"]  # type: ignore[index]


def test_a_killed_herder_restarted_by_the_scenario_rejoins(tmp_path: Path) -> None:
    faults = (
        '[[faults]]\nkind = "kill"\nherder = 2\nat_s = 5.0\n'
        '[[faults]]\nkind = "restart"\nherder = 2\nat_s = 8.0\n'
    )
    s, _ = _run(tmp_path, "restart", scenario_text("paper-cic-5x5-inverse") + faults)
    ev = events(s)
    assert ("kill", 2) in ev and ("herder_lost", 2) in ev and ("restart", 2) in ev
    back = [e for e in s["events"] if e["event"] == "herder_rejoined"]  # type: ignore[attr-defined]
    assert [(e["herder"], e["t"]) for e in back] == [(2, 8.0)]  # lockstep waits for it, as sim does
    (rounds,) = s["estimation"]["reconverge_rounds"]  # type: ignore[index]
    assert rounds["rounds"] is not None and rounds["rounds"] <= 5
    assert s["success"], s["final_error_max_m"]
    assert (tmp_path / "restart" / "logs" / "herder-2-restart0.log").is_file()
