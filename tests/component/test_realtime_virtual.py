"""The realtime protocol on virtual time: the world and five agents on a virtual clock over an in-memory network
with a modelled latency — deterministic, whatever the machine's load.

What realtime promises (runtime/modes.py): the world steps every dt whatever has arrived; a herder's plan
reaches past the next round tick, so gossip never delays a command; a round is fused on its own prior with
the pairs in by its deadline, and a pair that comes later is left out of that round (and counted).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cic_swarm.runtime.modes import get_mode
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.sim import VirtualSwarm, build_swarm
from cic_swarm.transport.bus import LivelinessEvent
from cic_swarm.transport.messages import Command, Info
from tests.component.test_lockstep_memory import short

LATENCY_S = 0.002
LATE_ROUND = 7
LATE_HERDER = 2


def scenario() -> Scenario:
    return loads_scenario(short("paper-cic-5x5-inverse", 2.0), "paper-cic-5x5-inverse")


def latency(late: bool) -> Any:
    """2 ms for every sample; with ``late``, herder 2's pair of round 7 takes 150 ms (the realtime round
    waits 80 ms after the own pair) — to everybody but itself."""

    def delay(key: str, payload: object, sender: str, receiver: str, now: float) -> float | None:
        if (
            late
            and isinstance(payload, Info)
            and payload.herder == LATE_HERDER
            and payload.round == LATE_ROUND
        ):
            return 0.150
        return LATENCY_S

    return delay


class Watch:
    """What herder 0 fused in every round, and every command the world received from it."""

    def __init__(self, swarm: VirtualSwarm) -> None:
        self.fused: dict[int, list[int]] = {}
        self.commands: list[Command] = []
        core = swarm.agents[0].core
        agent = swarm.agents[0]
        fuse = core.fuse

        def watched_fuse(prior: Any, pairs: Any, positions: Any) -> Any:
            assert agent.pending is None  # finish_round took the round
            self.fused[len(self.fused)] = sorted(pairs)
            return fuse(prior, pairs, positions)

        core.fuse = watched_fuse  # type: ignore[method-assign]
        world = swarm.world
        on_command = world._reactions[Command]  # the world's reaction to a command

        def watched_command(c: Command) -> None:
            if c.herder == 0:
                self.commands.append(c)
            on_command(c)

        world._reactions[Command] = watched_command


def run(late: bool, objects: bool = True) -> tuple[dict[str, Any], Watch, VirtualSwarm]:
    swarm = build_swarm(scenario(), mode="realtime", delay=latency(late), objects=objects)
    watch = Watch(swarm)
    return swarm.run(), watch, swarm


def command_rows(commands: list[Command]) -> dict[int, np.ndarray]:
    """Step → the last command row the world received for it (later commands override earlier ones)."""
    rows: dict[int, np.ndarray] = {}
    for c in commands:
        rows[c.k] = np.asarray(c.udot)
        for j, row in enumerate(c.plan, start=c.k + 1):
            rows[j] = np.asarray(row)
    return rows


def test_realtime_on_virtual_time_is_deterministic_and_clean() -> None:
    a, _, swarm = run(late=False)
    b, _, _ = run(late=False)
    assert a["mode"] == "realtime"
    assert a["sim_time_s"] == pytest.approx(2.0)
    # a 2 ms network and no compute time: every command is in before its step, every round complete
    assert a["runtime"]["missed_commands"] == 0
    assert a["runtime"]["late_commands"] == 0
    assert a["runtime"]["missed_rounds"] == 0
    assert a["runtime"]["tick_lateness_ms_p99"] == pytest.approx(0.0, abs=1e-6)
    assert a["estimation"]["rounds_recorded_fraction"] == 1.0
    assert a["comm"]["rejected"] == 0
    # the commands of a round tick come from plans: the world publishes a tick only at round ticks
    assert a["comm"]["messages"] < 0.5 * 200 * (1 + 5)
    for key in ("final_error_m", "estimation", "fusion", "comm", "min_herder_evader_distance_m"):
        if key == "fusion":
            continue  # solve times are measured on the real clock
        assert a[key] == b[key], key
    assert swarm.clock.now() == pytest.approx(0.5 + 2.0 + 0.25, abs=0.02)  # lead + run + linger, virtual


def test_encoded_messages_give_the_same_realtime_run() -> None:
    a, _, _ = run(late=False, objects=True)
    b, _, _ = run(late=False, objects=False)  # every message encoded and decoded, as over Zenoh
    assert a["final_error_m"] == b["final_error_m"]
    assert a["estimation"] == b["estimation"]
    assert a["comm"]["messages"] == b["comm"]["messages"]


def test_a_pair_past_the_fusion_deadline_is_left_out_of_its_round_and_no_command_waits() -> None:
    _clean, w_clean, _ = run(late=False)
    late, w_late, swarm = run(late=True)
    # herder 0 fused round 7 without herder 2, every other round as in the clean run
    assert LATE_HERDER in w_clean.fused[LATE_ROUND]
    assert w_late.fused[LATE_ROUND] == [j for j in w_clean.fused[LATE_ROUND] if j != LATE_HERDER]
    assert {r: v for r, v in w_late.fused.items() if r != LATE_ROUND} == {
        r: v for r, v in w_clean.fused.items() if r != LATE_ROUND
    }
    # each of the four others missed one round (herder 2's own round was complete); nobody missed a command
    assert late["runtime"]["missed_rounds"] == 4
    assert swarm.agents[0].missed_rounds == 1 and swarm.agents[LATE_HERDER].missed_rounds == 0
    assert late["runtime"]["missed_commands"] == 0 and late["runtime"]["late_commands"] == 0
    # what herder 0 commanded: identical up to round 7's tick (its plans came from the same estimates), and
    # different after it (its posterior of round 7 lacks herder 2's prior)
    k_late = LATE_ROUND * 10
    rows_clean, rows_late = command_rows(w_clean.commands), command_rows(w_late.commands)
    for k in range(k_late + 1):
        np.testing.assert_array_equal(rows_late[k], rows_clean[k], err_msg=f"step {k}")
    assert any(not np.array_equal(rows_late[k], rows_clean[k]) for k in range(k_late + 1, k_late + 16))
    # the run still herds (one degraded round is not a failure) and the late pair was not used later
    assert late["estimation"]["rmse_evaders_m"] < 0.5


def test_the_world_publishes_the_truth_at_10_hz_for_monitors() -> None:
    from cic_swarm.transport.keys import Keys

    swarm = build_swarm(scenario(), mode="lockstep")
    monitor = swarm.network.bus("monitor").subscribe(Keys("sim").world_truth)
    swarm.run()
    got = [payload for _key, payload in monitor.drain()]
    assert [m.k for m in got] == list(range(0, 201, 10))  # every 0.1 s of the 2 s run, the last step included
    rec = swarm.world.rec
    for m in got:
        np.testing.assert_array_equal(m.x, rec.x[m.k])
        np.testing.assert_array_equal(m.u, rec.u[m.k])


def test_a_thawed_herder_whose_link_comes_back_late_keeps_waiting_for_it_and_rejoins() -> None:
    """SIGSTOP in ``up``: the router's lease on the frozen herder runs out, so the world drops it, and at the
    thaw the herder's own session finds itself closed (the world's token is gone to it) and needs a while to
    connect again. Here, on virtual time: frozen 2 → 10 s, cut off from everything 2 → 14 s (longer after the
    last tick than the herder's 10 s tick timeout, shorter after the thaw than its 5 s reconnect bound). The
    world's token going is news of the link: the herder waits from there, gets the ticks again and is taken
    back."""
    sc = loads_scenario(short("paper-cic-5x5-inverse", 20.0), "paper-cic-5x5-inverse")
    cut = (2.0, 14.0)

    def delay(key: str, payload: object, sender: str, receiver: str, now: float) -> float | None:
        return None if "herder-1" in (sender, receiver) and cut[0] <= now < cut[1] else LATENCY_S

    swarm = build_swarm(sc, mode="realtime", delay=delay)
    world, herder = swarm.world, swarm.agents[1]
    world_token, own_token = world.keys.alive_world, herder.keys.alive_herder(1)
    swarm.runner.run(until_s=cut[0])
    swarm.runner.freeze(herder)
    swarm.runner.run(until_s=4.5)
    world.handle(LivelinessEvent(own_token, alive=False))  # the router's lease on it ran out
    swarm.runner.run(until_s=10.0)
    swarm.runner.thaw(herder)
    herder.handle(LivelinessEvent(world_token, alive=False))  # its own session: closed
    swarm.runner.run(until_s=cut[1])
    herder.handle(LivelinessEvent(world_token, alive=True))  # connected again
    world.handle(LivelinessEvent(own_token, alive=True))
    summary = swarm.run()
    events = [(e["event"], e.get("herder")) for e in summary["events"] if e["event"] != "checkpoint"]
    assert events == [("herder_lost", 1), ("herder_rejoined", 1)], summary["events"]
    back = next(e["t"] for e in summary["events"] if e["event"] == "herder_rejoined")
    lead = get_mode("realtime").start_lead_s  # the run's t = 0 is this long after the virtual clock's 0
    assert cut[1] - lead <= back < cut[1] - lead + 0.5  # at its first command after the link's return
    assert herder.done


def test_a_herder_that_does_not_hear_the_world_again_asks_for_a_fresh_session() -> None:
    """The world's token gone for ``reconnect_after_s`` (5 s) while running: WorldUnreachable, on which the
    process entry (`cic-swarm agent`) opens a fresh session and joins again (a session Zenoh did not mend)."""
    from cic_swarm.agent.main import WorldUnreachable

    sc = loads_scenario(short("paper-cic-5x5-inverse", 20.0), "paper-cic-5x5-inverse")
    swarm = build_swarm(sc, mode="realtime", delay=lambda *_: LATENCY_S)
    herder = swarm.agents[1]
    swarm.runner.run(until_s=2.0)
    swarm.runner.freeze(herder)  # (it stops hearing anything; its deadlines stay ours to drive)
    herder.handle(LivelinessEvent(herder.keys.alive_world, alive=False))
    gone = swarm.clock.now()
    assert herder.deadline() is not None and herder.deadline() <= gone + 5.0  # type: ignore[operator]
    swarm.clock.advance_to(gone + 4.9)
    herder.on_time(swarm.clock.now())  # (its round's deadline, nothing else)
    swarm.clock.advance_to(gone + 5.0)
    with pytest.raises(WorldUnreachable, match="gone for 5 s"):
        herder.on_time(swarm.clock.now())


def test_a_realtime_herder_that_hears_no_tick_for_5_s_asks_for_a_fresh_session_lockstep_waits() -> None:
    """Realtime ticks come every dt: none for 5 s while the herder runs, with the world's token still there (a
    session that hears nothing any more, seen after a thaw), is WorldUnreachable too. A lockstep world may
    wait far longer for another herder (a restart: 30 s), so there only the token's going counts (and the
    10 s tick timeout). Here everything to herder 1 is lost from t = 1 s on."""
    from cic_swarm.agent.main import WorldUnreachable
    from cic_swarm.errors import RunError

    def deaf(key: str, payload: object, sender: str, receiver: str, now: float) -> float | None:
        return None if receiver == "herder-1" and now >= 1.0 else LATENCY_S

    for mode in ("realtime", "lockstep"):
        sc = loads_scenario(short("paper-cic-5x5-inverse", 20.0), "paper-cic-5x5-inverse")
        swarm = build_swarm(sc, mode=mode, delay=deaf)
        with pytest.raises(RunError) as got:
            swarm.runner.run(until_s=15.0)
        if mode == "realtime":
            assert isinstance(got.value, WorldUnreachable) and "ticks have stopped for 5 s" in str(got.value)
            assert 5.9 <= swarm.clock.now() <= 6.6  # its last tick just before 1 s, plus 5 s
        else:
            assert not isinstance(got.value, WorldUnreachable) and "no tick from the world for 10 s" in str(
                got.value
            )


def test_a_herder_that_did_not_run_counts_the_world_s_silence_from_when_it_runs_again() -> None:
    """Frozen (or starved) longer than PAUSE_S: its first event or deadline after it runs again restarts the
    count — the ticks it could not take say nothing of its session yet."""
    sc = loads_scenario(short("paper-cic-5x5-inverse", 20.0), "paper-cic-5x5-inverse")
    swarm = build_swarm(sc, mode="realtime", delay=lambda *_: LATENCY_S)
    herder = swarm.agents[1]
    swarm.runner.run(until_s=1.0)
    swarm.runner.freeze(herder)
    swarm.clock.advance_to(7.0)  # frozen 6 s: more than the 5 s reconnect bound since its last tick
    herder.on_time(swarm.clock.now())  # no WorldUnreachable: it just woke
    due = herder.deadline()
    assert due is not None and due > 7.0


def _deaf_3_to_1(first_drop: list[float]) -> Any:
    def deaf(key: str, payload: object, sender: str, receiver: str, now: float) -> float | None:
        cut = (
            isinstance(payload, Info) and sender == "herder-3" and receiver == "herder-1" and payload.k >= 100
        )
        if cut and not first_drop:
            first_drop.append(now)
        return None if cut else LATENCY_S

    return deaf


def test_a_lockstep_herder_deaf_to_a_live_neighbour_asks_for_a_fresh_session() -> None:
    """Seen after a link cut between two hosts: herder 1's session no longer got herder 3's pairs, while the
    world still got 3's commands (so it stays on the roster) — lockstep waited 2 s every round for it, for
    good. From step 100 (t = 1 s) every pair of herder 3 to herder 1 is lost here: after DEAF_ROUNDS rounds
    and the 5 s bound without any, PeersUnheard (on which `cic-swarm agent` opens a fresh session and joins
    again)."""
    from cic_swarm.agent.main import DEAF_ROUNDS, PeersUnheard

    first_drop: list[float] = []
    sc = loads_scenario(short("paper-cic-5x5-inverse", 30.0), "paper-cic-5x5-inverse")
    swarm = build_swarm(sc, mode="lockstep", delay=_deaf_3_to_1(first_drop))
    with pytest.raises(PeersUnheard, match=r"herders \[3\]") as got:
        swarm.runner.run(until_s=60.0)
    assert "though the world lists them live" in str(got.value)
    after = swarm.clock.now() - first_drop[0]  # each deaf round waits 2 s: the round count binds
    assert 5.0 <= after <= 2.0 * (DEAF_ROUNDS + 1), after
    assert all(a.processed > 0 for a in swarm.agents)


def test_a_realtime_herder_deaf_to_a_neighbour_fuses_without_it_and_carries_on() -> None:
    """The same deaf link in realtime costs only those pairs (rounds close at their deadline): no fresh
    session — a realtime world keeps a frozen herder on its roster for its token's lease, which a Zenoh
    configuration may make longer than the 5 s bound, and every other herder would reopen its session."""
    first_drop: list[float] = []
    sc = loads_scenario(short("paper-cic-5x5-inverse", 8.0), "paper-cic-5x5-inverse")
    swarm = build_swarm(sc, mode="realtime", delay=_deaf_3_to_1(first_drop))
    summary = swarm.run()
    assert summary["complete"] and first_drop
    assert swarm.agents[1].missed_rounds >= 65  # rounds 10 … 80 went without 3's pair
    assert max(a.missed_rounds for a in swarm.agents if a.i != 1) <= 2


def test_pairs_that_come_late_every_round_are_heard_no_fresh_session() -> None:
    """A slow link is not a deaf one: from step 50 on, herder 3's pairs reach herder 1 after its round is
    fused (2.5 s: longer than lockstep's 2 s wait) — they are heard, so the run goes on to its end."""
    scn = short("paper-cic-5x5-inverse", 1.5)

    def slow(key: str, payload: object, sender: str, receiver: str, now: float) -> float | None:
        late = (
            isinstance(payload, Info) and sender == "herder-3" and receiver == "herder-1" and payload.k >= 50
        )
        return 2.5 if late else LATENCY_S

    swarm = build_swarm(loads_scenario(scn, "paper-cic-5x5-inverse"), mode="lockstep", delay=slow)
    summary = swarm.run()
    assert summary["complete"]
    assert swarm.agents[1].missed_rounds == 11  # rounds 5 … 15 (the last at step 150): none with 3's pair
