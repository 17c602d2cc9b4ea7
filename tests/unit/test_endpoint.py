"""A process's event stream (runtime/endpoint.py): one inbox, decoded and checked events, rejections by reason."""

from __future__ import annotations

import numpy as np
import pytest

from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.transport.bus import InMemoryNetwork, LivelinessEvent
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Command, HerderStatus, Limits, Stop

K = Keys("r")


def endpoint() -> tuple[Endpoint, InMemoryNetwork]:
    net = InMemoryNetwork()
    ep = Endpoint(net.bus("world"), "r", VirtualClock(), limits=Limits(evaders=5, herders=5))
    ep.subscribe(K.herders("cmd"), Command, tag="cmd")
    ep.subscribe_liveliness(K.alive_herders)
    return ep, net


def cmd(herder: int) -> bytes:
    return Command(run="r", k=0, herder=herder, udot=np.zeros(2)).encode()


def test_events_of_every_subscription_come_through_one_stream_in_order() -> None:
    ep, net = endpoint()
    other = net.bus("herder")
    other.publish(K.herder_cmd(1), cmd(1))
    token = other.declare_token(K.alive_herder(1))
    other.publish(K.herder_cmd(2), cmd(2))
    events = [ep.try_next() for _ in range(3)]
    assert [type(e[1]).__name__ if isinstance(e, tuple) else "alive" for e in events] == [
        "Command",
        "alive",
        "Command",
    ]
    assert isinstance(events[1], LivelinessEvent) and events[1].alive
    assert ep.try_next() is None
    assert ep.next(0.5) is None and ep.clock.now() == pytest.approx(0.5)  # a virtual wait: time jumps
    token.close()


def test_a_herder_speaking_on_another_herders_key_is_rejected_as_identity() -> None:
    ep, net = endpoint()
    forger = net.bus("forger")
    forger.publish(K.herder_cmd(3), cmd(1))  # herder 1's command on herder 3's key
    forger.publish(K.herder_cmd(3), cmd(3))
    got = ep.try_next()
    assert isinstance(got, tuple) and got[0] == K.herder_cmd(3) and got[1].herder == 3
    assert ep.try_next() is None
    assert ep.rejected == {"identity": 1}


def test_bad_and_unexpected_messages_are_counted_by_reason_and_never_delivered() -> None:
    ep, net = endpoint()
    bus = net.bus("x")
    bus.publish(K.herder_cmd(0), b"\x00garbage")
    bus.publish(K.herder_cmd(0), Command(run="other", k=0, herder=0, udot=np.zeros(2)).encode())
    bus.publish(K.herder_cmd(0), Stop(run="r", reason="no").encode())  # a stop on a command key
    bus.publish(K.herder_cmd(9), cmd(9))  # herder 9 of a 5-herder scenario
    status = HerderStatus(
        run="r",
        k=0,
        herder=0,
        x_hat=np.zeros((5, 2)),
        u_hat=np.zeros((5, 2)),
        trace_P=0.0,
        lam=np.zeros(0),
        neighbours=[],
        gap=0.0,
        solve_ms=0.0,
        rejected=0,
    )
    bus.publish(K.herder_cmd(0), status.encode())
    assert ep.next(1.0) is None
    assert ep.rejected == {"payload": 1, "run": 1, "type": 2, "limits": 1}
    assert ep.rejected_total == 5


def test_an_ignored_key_is_dropped_undecoded() -> None:
    ep, net = endpoint()
    ep.ignore(K.herder_cmd(0))
    net.bus("x").publish(K.herder_cmd(0), b"not even msgpack")
    assert ep.try_next() is None and ep.rejected_total == 0


def test_the_tap_sees_every_sample_sent_and_received_once_valid_or_not() -> None:
    ep, net = endpoint()
    ep.subscribe(K.ctl_all, Stop, tag="ctl")
    seen: list[tuple[str, bytes, str | None]] = []
    ep.tap = lambda key, data, msg: seen.append((key, data, None if msg is None else msg.TYPE))
    herder = net.bus("herder")
    herder.publish(K.herder_cmd(1), cmd(1))
    herder.publish(K.herder_cmd(3), cmd(1))  # rejected (identity): decoded, recorded all the same
    herder.publish(K.herder_cmd(2), b"\x81\xa1v\x02")  # does not decode: recorded as sent
    stop = Stop(run="r", reason="done")
    ep.publish(K.ctl_stop, stop)  # heard back on ctl/**: tapped once, when sent
    ep.publish(K.world_status, Stop(run="r", reason="x"))  # not heard back: tapped when sent
    while ep.try_next() is not None:
        pass
    assert seen == [  # sent: at once; received: as handled
        (K.ctl_stop, stop.encode(), "stop"),
        (K.world_status, Stop(run="r", reason="x").encode(), "stop"),
        (K.herder_cmd(1), cmd(1), "cmd"),
        (K.herder_cmd(3), cmd(1), "cmd"),
        (K.herder_cmd(2), b"\x81\xa1v\x02", None),
    ]
    herder.publish(K.ctl_stop, stop.encode())  # the same bytes from someone else, later: recorded
    while ep.try_next() is not None:
        pass
    assert seen[-1] == (K.ctl_stop, stop.encode(), "stop") and len(seen) == 6
