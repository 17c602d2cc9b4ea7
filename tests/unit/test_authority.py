"""Who may say what (runtime/authority.py): the key's authority, and what the world or a neighbour can have sent."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from cic_swarm.core.kalman import InfoPair
from cic_swarm.errors import DecodeError
from cic_swarm.runtime.authority import FAMILY_TYPES, AgentGuard, WorldGuard, check_key
from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.transport.bus import InMemoryNetwork, LivelinessEvent
from cic_swarm.transport.keys import FAMILIES, PUBLISHERS, Keys
from cic_swarm.transport.messages import (
    Command,
    HerderStatus,
    Info,
    Limits,
    Measurement,
    Message,
    Start,
    Stop,
    Tick,
)

K = Keys("r")
M, N, R = 2, 3, 10  # evaders, herders, steps a round


def tick(k: int, run: str = "r") -> Tick:
    z = np.zeros((M, 2))
    return Tick(run=run, k=k, t=k * 0.01, x=z, u=np.zeros((N, 2)), x_ref=z, xdot_ref=z)


def info(herder: int, rnd: int, k: int | None = None) -> Info:
    d = 2 * (M + N)
    pair = InfoPair(c=np.zeros(d), C=np.eye(d), s=np.zeros(d), S=np.eye(d))
    return Info(
        run="r", round=rnd, herder=herder, k=rnd * R if k is None else k, position=np.zeros(2), pair=pair
    )


def meas(k: int, herder: int = 0) -> Measurement:
    return Measurement(run="r", k=k, herder=herder, indices=np.array([0]), z=np.zeros((1, 2)), R=0.07)


def reason(error: DecodeError | None) -> str | None:
    return None if error is None else error.reason


# -- authority: the key says who sent it --------------------------------------------------------------------
def test_every_key_family_has_one_message_type_and_a_publisher() -> None:
    assert set(FAMILY_TYPES) == set(FAMILIES) == set(PUBLISHERS)


@pytest.mark.parametrize(
    ("key", "msg", "why"),
    [
        (K.herder_cmd(3), Command(run="r", k=0, herder=1, udot=np.zeros(2)), "identity"),
        (K.herder_info(3), info(1, 0), "identity"),
        (K.herder_meas(2), meas(0, herder=1), "identity"),
        (K.ctl_start, Stop(run="r", reason="x"), "type"),  # a stop on the start key
        (K.ctl_stop, Start(run="r", mode="lockstep", t0=0.0, herders=[0]), "type"),
        (K.herder_meas(1), Command(run="r", k=0, herder=1, udot=np.zeros(2)), "type"),  # the world's key
        (K.world_tick, Stop(run="r", reason="x"), "type"),
        (K.world_tick, tick(0, run="other"), "run"),  # another run's message on this run's key
    ],
)
def test_a_message_its_key_does_not_carry_is_rejected(key: str, msg: Message, why: str) -> None:
    assert reason(check_key(K.family(key), key, msg)) == why


def test_the_messages_of_their_own_keys_pass() -> None:
    for key, msg in [
        (K.herder_cmd(1), Command(run="r", k=0, herder=1, udot=np.zeros(2))),
        (K.herder_info(2), info(2, 0)),
        (K.world_tick, tick(5)),
        (K.world_truth, tick(5)),
        (K.ctl_stop, Stop(run="r", reason="done")),
    ]:
        assert check_key(K.family(key), key, msg) is None


def test_the_endpoint_applies_authority_to_objects_too() -> None:
    """An in-process run hands objects over undecoded: the key's authority still holds."""
    net = InMemoryNetwork(objects=True)
    ep = Endpoint(net.bus("world"), "r", VirtualClock(), limits=Limits(evaders=M, herders=N))
    ep.subscribe(K.herders("cmd"), Command)
    forger = net.bus("forger")
    forger.publish(K.herder_cmd(2), Command(run="r", k=0, herder=0, udot=np.zeros(2)))  # type: ignore[arg-type]
    forger.publish(K.herder_cmd(2), Command(run="r", k=0, herder=2, udot=np.zeros(2)))  # type: ignore[arg-type]
    got = ep.try_next()
    assert isinstance(got, tuple) and got[1].herder == 2 and ep.try_next() is None
    assert ep.rejected == {"identity": 1}


def test_objects_after_a_genuine_one_on_the_same_key_are_checked_as_the_first() -> None:
    """The endpoint remembers what passed on a key (to decide the next object at once): a genuine command
    first does not let a forgery on the same key through — another herder, run or type is still rejected."""
    net = InMemoryNetwork(objects=True)
    ep = Endpoint(net.bus("world"), "r", VirtualClock(), limits=Limits(evaders=M, herders=N))
    ep.subscribe(K.herders("cmd"), Command, HerderStatus)
    forger = net.bus("forger")
    genuine = Command(run="r", k=0, herder=2, udot=np.zeros(2))
    status = HerderStatus(
        run="r", k=0, herder=2, x_hat=np.zeros((M, 2)), u_hat=np.zeros((N, 2)), trace_P=0.0,
        lam=np.zeros(0), neighbours=(), gap=0.0, solve_ms=0.0, rejected=0,
    )  # fmt: skip
    for msg in (
        genuine,
        Command(run="r", k=1, herder=0, udot=np.zeros(2)),  # herder 0 on herder 2's key
        Command(run="other", k=1, herder=2, udot=np.zeros(2)),  # another run
        status,  # a status on a command key (the subscription takes both types)
        genuine,
    ):
        forger.publish(K.herder_cmd(2), msg)  # type: ignore[arg-type]
    got = [ep.try_next() for _ in range(3)]
    assert [e[1] for e in got if isinstance(e, tuple)] == [genuine, genuine] and got[2] is None
    assert ep.rejected == {"identity": 1, "run": 1, "type": 1}


# -- plausibility: what the world can have sent ------------------------------------------------------------
@dataclass
class FakeAgent:
    K: int = 3000
    dt: float = 0.01
    round_every: int = R
    i: int = 0
    next_k: int = 0
    clock: VirtualClock = field(default_factory=VirtualClock)
    keys: Keys = field(default_factory=lambda: Keys("r"))


def guard(mode: str | None = "lockstep") -> tuple[AgentGuard, FakeAgent]:
    agent = FakeAgent()
    g = AgentGuard(agent)
    if mode is not None:
        start = Start(run="r", mode=mode, t0=agent.clock.wall(), herders=[0, 1, 2])
        assert g(K.ctl_start, start) is None
    return g, agent


def test_a_guard_finds_each_event_types_rule_once_and_a_subclass_follows_its_base() -> None:
    """The endpoint calls a guard's rule for an event's type directly (found once per type): the same verdict
    as calling the guard; a subclass of a message follows its base's rule; a type with no rule passes."""

    class LateTick(Tick):
        pass

    g, _a = guard("lockstep")
    far = tick(2990)
    late = LateTick(run="r", k=2990, t=29.9, x=far.x, u=far.u, x_ref=far.x_ref, xdot_ref=far.xdot_ref)
    rule = g.rule_for(LateTick)
    assert rule is not None and rule is g.rule_for(Tick)
    error = rule(K.world_tick, late)
    assert error is not None and error.reason == "implausible"
    command = Command(run="r", k=0, herder=1, udot=np.zeros(2))
    assert g.rule_for(Command) is None and g(K.herder_cmd(1), command) is None


def test_lockstep_a_tick_far_ahead_is_implausible_and_the_next_genuine_one_passes() -> None:
    g, a = guard("lockstep")
    for k in range(0, 500, R):  # the run goes on: each tick is the herder's next
        a.clock.advance(0.003)
        assert g(K.world_tick, tick(k)) is None
        a.next_k = k + R
    error = g(K.world_tick, tick(2990))
    assert reason(error) == "implausible" and "2990" in str(error)
    assert g(K.world_tick, tick(500)) is None  # the genuine tick after the forgery


def test_lockstep_the_world_is_not_past_this_herders_commands_while_it_waits_for_them() -> None:
    g, a = guard("lockstep")
    assert g(K.world_tick, tick(0)) is None
    a.next_k = R
    slack = 2 * R + 2
    assert g(K.world_tick, tick(R + 1 + slack)) is None  # the margin
    a.next_k = R + 1 + slack + R
    a.clock.advance(0.4)
    assert reason(g(K.world_tick, tick(a.next_k + 1 + slack + 5))) == "implausible"
    a.clock.advance(
        0.2
    )  # silent for longer than a command timeout: the world may have dropped it, and gone on
    assert g(K.world_tick, tick(2500)) is None


def test_realtime_the_world_steps_with_the_clock() -> None:
    g, a = guard("realtime")
    a.clock.advance(1.0)  # 100 steps since the start, plus 2 s of latency margin
    assert g(K.world_tick, tick(300)) is None
    assert reason(g(K.world_tick, tick(2990))) == "implausible"
    a.clock.advance(25.0)
    assert g(K.world_tick, tick(2990)) is None


def test_ticks_that_stay_ahead_are_taken_after_a_while_a_single_forgery_never() -> None:
    """Realtime, a herder whose ticks come later than the latency margin resynchronises; one forgery is only
    rejected."""
    g, a = guard("realtime")
    assert g(K.world_tick, tick(0)) is None
    assert reason(g(K.world_tick, tick(2990))) == "implausible"
    assert g(K.world_tick, tick(1)) is None  # the next genuine tick: the streak is over
    k = 2000
    for _ in range(20):  # 1.9 s of ticks all far ahead
        assert reason(g(K.world_tick, tick(k))) == "implausible"
        a.clock.advance(0.1)
        k += 10
    a.clock.advance(0.1)
    assert g(K.world_tick, tick(k)) is None  # taken: the world is there


def test_after_the_world_left_the_next_tick_is_taken_wherever_it_is() -> None:
    g, _ = guard("lockstep")
    assert g(K.world_tick, tick(0)) is None
    assert reason(g(K.world_tick, tick(2000))) == "implausible"
    assert g(K.alive_world, LivelinessEvent(K.alive_world, alive=False)) is None
    assert g(K.world_tick, tick(2000)) is None


@pytest.mark.parametrize("mode", ["lockstep", "realtime", None])
def test_a_done_stop_before_the_world_can_be_at_its_end_is_implausible(mode: str | None) -> None:
    g, a = guard(mode)
    assert g(K.world_tick, tick(0)) is None
    assert reason(g(K.ctl_stop, Stop(run="r", reason="done"))) == "implausible"
    assert g(K.ctl_stop, Stop(run="r", reason="operator: Ctrl-C")) is None  # an operator's stop: its right
    a.clock.advance(40.0)
    a.next_k = a.K + 1  # the last tick handled
    assert g(K.world_tick, tick(a.K)) is None
    assert g(K.ctl_stop, Stop(run="r", reason="done")) is None


def test_a_second_pair_or_measurement_for_one_round_is_implausible() -> None:
    g, _ = guard("lockstep")
    assert g(K.world_tick, tick(0)) is None
    assert g(K.herder_info(1), info(1, 0)) is None
    assert g(K.herder_info(2), info(2, 0)) is None
    assert reason(g(K.herder_info(1), info(1, 0))) == "implausible"
    assert g(K.herder_meas(0), meas(0)) is None
    assert reason(g(K.herder_meas(0), meas(0))) == "implausible"
    assert g(K.herder_info(1), info(1, 1)) is None  # the next round's


@pytest.mark.parametrize(
    ("msg", "what"),
    [
        (info(1, 0, k=5), "not a round tick"),
        (info(1, 1, k=20), "round 1 at step 20"),
        (info(1, 290), "beyond"),  # a pair of a round the world cannot have opened
        (meas(7), "not a round tick"),
    ],
)
def test_round_messages_out_of_step_are_implausible(msg: Message, what: str) -> None:
    g, _ = guard("lockstep")
    key = K.herder_info(1) if isinstance(msg, Info) else K.herder_meas(0)
    error = g(key, msg)
    assert reason(error) == "implausible" and what in str(error)


@dataclass
class FakeWorld:
    K: int = 3000
    k: int = 100
    done: bool = False


def test_the_world_takes_no_done_stop_and_no_command_beyond_a_plans_reach() -> None:
    w = FakeWorld()
    g = WorldGuard(w, reach_steps=30)
    assert reason(g(K.ctl_stop, Stop(run="r", reason="done"))) == "implausible"
    assert g(K.ctl_stop, Stop(run="r", reason="operator")) is None
    assert g(K.herder_cmd(1), Command(run="r", k=130, herder=1, udot=np.zeros(2))) is None
    assert reason(g(K.herder_cmd(1), Command(run="r", k=131, herder=1, udot=np.zeros(2)))) == "implausible"


def test_endpoint_counts_a_plausibility_rejection_by_reason() -> None:
    net = InMemoryNetwork()
    ep = Endpoint(net.bus("herder"), "r", VirtualClock(), limits=Limits(evaders=M, herders=N))
    ep.subscribe(K.world_tick, Tick)
    agent = FakeAgent(clock=ep.clock)  # type: ignore[arg-type]
    ep.add_check(AgentGuard(agent))
    world = net.bus("world")
    world.publish(K.world_tick, tick(0).encode())
    world.publish(K.world_tick, tick(2990).encode())
    got = ep.try_next()
    assert isinstance(got, tuple) and got[1].k == 0
    assert ep.try_next() is None and ep.rejected == {"implausible": 1}


def test_a_world_roster_without_this_herder_lifts_the_lockstep_bound_until_one_names_it() -> None:
    """The world steps without a lost (or restarted) herder: its next tick is taken wherever the run is."""
    from cic_swarm.transport.messages import Roster

    g, a = guard("lockstep")
    assert g(K.world_tick, tick(0)) is None
    assert reason(g(K.world_roster, Roster(run="r", k=2000, live=[0, 1, 2]))) == "implausible"  # beyond reach
    assert g(K.world_roster, Roster(run="r", k=2000, live=[1, 2])) is None  # a run that went on without us
    assert g(K.world_tick, tick(2000)) is None
    a.next_k = 10  # (it has not caught up yet)
    assert g(K.world_roster, Roster(run="r", k=2500, live=[0, 1, 2])) is None  # taken back at step 2500
    assert g(K.world_tick, tick(2500)) is None  # ... though this herder's own frontier is far behind
    assert reason(g(K.world_tick, tick(2900))) == "implausible"


def test_realtime_a_herder_started_late_reads_step_zero_off_the_starts_t0() -> None:
    agent = FakeAgent()
    agent.clock.advance(50.0)
    g = AgentGuard(agent)
    start = Start(run="r", mode="realtime", t0=agent.clock.wall() - 25.0, herders=[0, 1, 2])
    assert g(K.ctl_start, start) is None
    assert g(K.world_tick, tick(2500)) is None  # 25 s into the run
    assert reason(g(K.world_tick, tick(2990))) == "implausible"
    forged = AgentGuard(FakeAgent())  # a start from the epoch: no further back than the run lasts (30 s)
    assert forged(K.ctl_start, Start(run="r", mode="realtime", t0=0.0, herders=[0])) is None
    assert forged(K.world_tick, tick(3000)) is None and forged.bound(0.0) < 3000 + 2 * 2 * R + 300
