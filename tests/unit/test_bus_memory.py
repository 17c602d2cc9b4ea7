"""The in-memory bus: key expressions, pull subscriptions, queryables, liveliness, bounded waits, threads."""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cic_swarm.errors import ConfigError, RunError
from cic_swarm.transport.bus import (
    Bus,
    BusClosedError,
    Inbox,
    InMemoryBus,
    InMemoryNetwork,
    LivelinessEvent,
    key_intersects,
    validate_key_expr,
)
from cic_swarm.transport.keys import Keys

K = Keys("mem")


@pytest.fixture
def net() -> InMemoryNetwork:
    return InMemoryNetwork()


@pytest.fixture
def a(net: InMemoryNetwork) -> Iterator[InMemoryBus]:
    with net.bus("a") as bus:
        yield bus


@pytest.fixture
def b(net: InMemoryNetwork) -> Iterator[InMemoryBus]:
    with net.bus("b") as bus:
        yield bus


def test_in_memory_bus_is_a_bus() -> None:
    bus: Bus = InMemoryBus()  # checked by mypy against the Protocol
    bus.close()


# -------------------------------------------------------------------------------------------------
# key expressions
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("expr", ["a", "a/b", "a/*", "a/**", "*/**", "cic/@v1/r/**", "@x", "a/*/c/**/d"])
def test_valid_key_exprs(expr: str) -> None:
    assert validate_key_expr(expr) == expr


@pytest.mark.parametrize(
    ("expr", "wildcards", "match"),
    [
        ("", True, "empty chunk"),
        ("a//b", True, "empty chunk"),
        ("/a", True, "empty chunk"),
        ("a/", True, "empty chunk"),
        ("a#b", True, "forbidden"),
        ("a?b", True, "forbidden"),
        ("a/$*", True, "forbidden"),
        ("a*", True, "whole chunk"),
        ("a/b*c", True, "whole chunk"),
        ("**/**", True, "not canonical"),
        ("**/*", True, "not canonical"),
        ("a/*", False, "concrete key is required"),
        ("a/**", False, "concrete key is required"),
    ],
)
def test_invalid_key_exprs(expr: str, wildcards: bool, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        validate_key_expr(expr, wildcards=wildcards)


@pytest.mark.parametrize(
    ("x", "y", "expected"),
    [
        ("a/b", "a/b", True),
        ("a/b", "a/c", False),
        ("a/*", "a/b", True),
        ("a/*", "a/b/c", False),
        ("a/*", "a", False),
        ("a/**", "a", True),
        ("a/**", "a/b/c", True),
        ("**", "a/b", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True),
        ("a/**/c", "a/x/y/d", False),
        ("*/b", "**/b/c", False),
        ("a/**", "a/**/b", True),
        ("a/*/c", "a/**", True),
        # verbatim chunks (starting with @) are only matched by themselves
        ("cic/*/r", "cic/@v1/r", False),
        ("cic/**", "cic/@v1/r", False),
        ("**", "@v1", False),
        ("cic/@v1/**", "cic/@v1/r/x", True),
        ("cic/@v1/*/herder/*/info", K.herder_info(3), True),
        (K.herders("info"), K.herder_cmd(3), False),
        (K.alive_all, K.alive_herder(2), True),
        (K.alive_herders, K.alive_world, False),
    ],
)
def test_key_intersects_table(x: str, y: str, expected: bool) -> None:
    assert key_intersects(x, y) is expected
    assert key_intersects(y, x) is expected


chunk = st.sampled_from(["a", "b", "@v", "*", "**"])


@given(st.lists(chunk, min_size=1, max_size=5), st.lists(chunk, min_size=1, max_size=5))
def test_key_intersects_is_symmetric(x: list[str], y: list[str]) -> None:
    assert key_intersects("/".join(x), "/".join(y)) == key_intersects("/".join(y), "/".join(x))


# -------------------------------------------------------------------------------------------------
# pub / sub
# -------------------------------------------------------------------------------------------------
def test_delivery_across_handles_and_to_self(a: InMemoryBus, b: InMemoryBus) -> None:
    sub_b = b.subscribe(K.herders("info"))
    sub_a = a.subscribe(K.herder_info(1))
    a.publish(K.herder_info(1), b"one")
    a.publish(K.herder_cmd(1), b"not info")
    assert sub_b.try_recv() == (K.herder_info(1), b"one")
    assert sub_b.try_recv() is None
    assert sub_a.drain() == [(K.herder_info(1), b"one")]  # the publisher's own subscription too


def test_double_star_subscription(a: InMemoryBus, b: InMemoryBus) -> None:
    sub = b.subscribe(K.all)
    a.publish(K.world_tick, b"t")
    a.publish(K.herder_meas(0), b"m")
    a.publish(Keys("other").world_tick, b"x")  # another run
    assert [key for key, _ in sub.drain()] == [K.world_tick, K.herder_meas(0)]


def test_late_subscriber_gets_later_publications_only(a: InMemoryBus, b: InMemoryBus) -> None:
    a.publish(K.world_tick, b"early")  # nobody listens yet
    sub = b.subscribe(K.world_tick)
    a.publish(K.world_tick, b"late")
    assert sub.drain() == [(K.world_tick, b"late")]
    sub.close()
    a.publish(K.world_tick, b"after close")
    assert sub.drain() == []


def test_fifo_order_and_counts(a: InMemoryBus, b: InMemoryBus) -> None:
    sub = b.subscribe(K.world_tick)
    for i in range(100):
        a.publish(K.world_tick, bytes([i]))
    assert len(sub) == 100
    assert sub.drain(10) == [(K.world_tick, bytes([i])) for i in range(10)]
    assert [p[0] for _, p in sub.drain()] == list(range(10, 100))
    assert sub.received == 100 and sub.dropped == 0


def test_full_subscription_drops_oldest_and_counts(a: InMemoryBus, b: InMemoryBus) -> None:
    sub = b.subscribe(K.world_tick, capacity=3)
    for i in range(5):
        a.publish(K.world_tick, bytes([i]))
    assert sub.dropped == 2 and sub.received == 5
    assert [p for _, p in sub.drain()] == [b"\x02", b"\x03", b"\x04"]


def test_payload_is_copied(a: InMemoryBus) -> None:
    sub = a.subscribe(K.world_tick)
    buf = bytearray(b"abc")
    a.publish(K.world_tick, buf)  # type: ignore[arg-type]
    buf[0] = 0
    assert sub.try_recv() == (K.world_tick, b"abc")


def test_recv_times_out_within_bound(b: InMemoryBus) -> None:
    sub = b.subscribe(K.world_tick)
    start = time.monotonic()
    assert sub.recv(0.05) is None
    assert 0.04 <= time.monotonic() - start < 1.0


def test_recv_wakes_on_publication_from_another_thread(a: InMemoryBus, b: InMemoryBus) -> None:
    sub = b.subscribe(K.world_tick)
    timer = threading.Timer(0.02, a.publish, args=(K.world_tick, b"late"))
    timer.start()
    try:
        assert sub.recv(5.0) == (K.world_tick, b"late")
    finally:
        timer.cancel()


def test_closed_subscription_stops_and_recv_returns_at_once(a: InMemoryBus, b: InMemoryBus) -> None:
    sub = b.subscribe(K.world_tick)
    sub.close()
    sub.close()  # idempotent
    a.publish(K.world_tick, b"x")
    start = time.monotonic()
    assert sub.recv(5.0) is None
    assert time.monotonic() - start < 1.0
    with b.subscribe(K.world_tick) as sub2:
        a.publish(K.world_tick, b"y")
        assert sub2.try_recv() == (K.world_tick, b"y")
    a.publish(K.world_tick, b"z")
    assert sub2.try_recv() is None


def test_concurrent_publishers(net: InMemoryNetwork, b: InMemoryBus) -> None:
    sub = b.subscribe(K.herders("cmd"), capacity=100_000)
    buses = [net.bus(f"p{i}") for i in range(4)]

    def flood(i: int) -> None:
        for j in range(500):
            buses[i].publish(K.herder_cmd(i), j.to_bytes(2, "little"))

    threads = [threading.Thread(target=flood, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    got = sub.drain()
    assert len(got) == 2000 and sub.dropped == 0
    for i in range(4):  # per-publisher order is preserved
        seq = [int.from_bytes(p, "little") for key, p in got if key == K.herder_cmd(i)]
        assert seq == list(range(500))
    for bus in buses:
        bus.close()


def test_publish_validation(a: InMemoryBus) -> None:
    with pytest.raises(ConfigError, match="concrete key is required"):
        a.publish(K.herders("info"), b"x")
    with pytest.raises(TypeError, match="payload must be bytes"):
        a.publish(K.world_tick, "text")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="capacity"):
        a.subscribe(K.world_tick, capacity=0)


def test_an_object_network_posts_objects_and_a_virtual_run_reads_them_in_order(net: InMemoryNetwork) -> None:
    """``poster()`` publishes an object in one call (an in-process network only); with ``ready`` set (a
    virtual run), each publication is one entry — the sinks it reaches and the sample — in publication order."""
    with pytest.raises(TypeError, match="bytes only"):
        net.bus("p").poster()
    objects = InMemoryNetwork(objects=True)
    sender, one, two = objects.bus("s"), objects.bus("1"), objects.bus("2")
    s1, s2 = one.subscribe(K.world_tick), two.subscribe(K.herders("cmd"))
    post, msg = sender.poster(), object()
    post(K.world_tick, msg)
    assert s1.try_recv() == (K.world_tick, msg)
    with pytest.raises(ConfigError, match="concrete key is required"):
        post(K.herders("cmd"), msg)
    objects.ready = collections.deque()
    post(K.herder_cmd(1), msg)
    post(K.world_tick, "second")
    post(K.herder_cmd(9), msg)  # (nobody else hears it: one entry per publication that reaches a sink)
    sender.publish(K.world_status, b"")  # (no subscriber: nothing)
    assert len(s1) == len(s2) == 0
    first, second = objects.ready.popleft(), objects.ready.popleft()
    assert first[1] == (K.herder_cmd(1), msg) and len(first[0]) == 1
    assert second[1] == (K.world_tick, "second") and len(second[0]) == 1
    assert objects.ready.popleft()[1] == (K.herder_cmd(9), msg) and not objects.ready
    sender.close()
    with pytest.raises(BusClosedError, match="closed"):
        post(K.world_tick, msg)


# -------------------------------------------------------------------------------------------------
# queryable / get
# -------------------------------------------------------------------------------------------------
def test_queryable_get(a: InMemoryBus, b: InMemoryBus) -> None:
    assert b.get(K.world_scenario, 0.1) is None
    q = a.declare_queryable(K.world_scenario, lambda key: b"toml for " + key.encode())
    assert b.get(K.world_scenario, 0.1) == b"toml for " + K.world_scenario.encode()
    assert b.get(f"{K.root}/world/*", 0.1) is not None  # a wildcard query reaches it
    q.close()
    assert b.get(K.world_scenario, 0.1) is None


def test_failing_queryable_gives_none_and_logs(
    a: InMemoryBus, b: InMemoryBus, caplog: pytest.LogCaptureFixture
) -> None:
    def broken(key: str) -> bytes:
        raise RuntimeError("boom")

    a.declare_queryable(K.world_scenario, broken)
    with caplog.at_level(logging.ERROR):
        assert b.get(K.world_scenario, 0.1) is None
    assert "boom" in caplog.text


# -------------------------------------------------------------------------------------------------
# liveliness
# -------------------------------------------------------------------------------------------------
def test_tokens_and_roster(a: InMemoryBus, b: InMemoryBus) -> None:
    assert b.roster(K.alive_all) == set()
    t0 = a.declare_token(K.alive_herder(0))
    with a.declare_token(K.alive_world):
        assert b.roster(K.alive_all) == {K.alive_herder(0), K.alive_world}
        assert b.roster(K.alive_herders) == {K.alive_herder(0)}
    assert b.roster(K.alive_all) == {K.alive_herder(0)}
    t0.close()
    assert b.roster(K.alive_all) == set()


def test_liveliness_events_and_history(a: InMemoryBus, b: InMemoryBus) -> None:
    a.declare_token(K.alive_world)
    with_history = b.subscribe_liveliness(K.alive_all, history=True)
    without = b.subscribe_liveliness(K.alive_all, history=False)
    assert with_history.drain() == [LivelinessEvent(K.alive_world, True)]
    assert without.drain() == []
    tok = a.declare_token(K.alive_herder(1))
    tok.close()
    expected = [LivelinessEvent(K.alive_herder(1), True), LivelinessEvent(K.alive_herder(1), False)]
    assert with_history.drain() == expected
    assert without.drain() == expected


def test_duplicate_tokens_delete_only_when_last_goes(a: InMemoryBus, b: InMemoryBus) -> None:
    events = b.subscribe_liveliness(K.alive_world)
    t1 = a.declare_token(K.alive_world)
    t2 = b.declare_token(K.alive_world)
    t1.close()
    assert b.roster(K.alive_world) == {K.alive_world}
    t2.close()
    assert events.drain() == [LivelinessEvent(K.alive_world, True), LivelinessEvent(K.alive_world, False)]


def test_closing_a_bus_removes_its_tokens_and_declarations(net: InMemoryNetwork, b: InMemoryBus) -> None:
    events = b.subscribe_liveliness(K.alive_all)
    agent = net.bus("agent")
    agent.declare_token(K.alive_herder(3))
    sub = agent.subscribe(K.world_tick)
    agent.declare_queryable(K.world_scenario, lambda key: b"x")
    agent.close()
    agent.close()  # idempotent
    assert b.roster(K.alive_all) == set()
    assert events.drain()[-1] == LivelinessEvent(K.alive_herder(3), False)
    assert b.get(K.world_scenario, 0.1) is None
    b.publish(K.world_tick, b"t")
    assert sub.try_recv() is None
    assert not b.wait_matching(K.world_tick, 0.0)


def test_wait_roster_event_driven_and_bounded(net: InMemoryNetwork, b: InMemoryBus) -> None:
    expected = K.roster_keys(range(3))
    world = net.bus("world")
    world.declare_token(K.alive_world)
    start = time.monotonic()
    assert b.wait_roster(expected, 0.05) == {K.alive_herder(i) for i in range(3)}
    assert time.monotonic() - start < 1.0
    agents = [net.bus(f"agent{i}") for i in range(3)]
    timers = [
        threading.Timer(0.01 * (i + 1), agents[i].declare_token, args=(K.alive_herder(i),)) for i in range(3)
    ]
    for t in timers:
        t.start()
    try:
        assert b.wait_roster(expected, 5.0) == set()
    finally:
        for t in timers:
            t.cancel()
    assert b.wait_roster([], 0.0) == set()
    assert b.wait_roster({K.alive_world}, 0.0) == set()
    for bus in [world, *agents]:
        bus.close()


def test_wait_matching(net: InMemoryNetwork, a: InMemoryBus) -> None:
    assert not a.wait_matching(K.world_tick, 0.01)
    other = net.bus("late")
    timer = threading.Timer(0.02, other.subscribe, args=(K.all,))
    timer.start()
    try:
        assert a.wait_matching(K.world_tick, 5.0)
    finally:
        timer.cancel()
        other.close()


def test_closed_bus_refuses_everything(net: InMemoryNetwork) -> None:
    bus = net.bus("x")
    bus.close()
    assert bus.closed
    for call in (
        lambda: bus.publish(K.world_tick, b""),
        lambda: bus.subscribe(K.world_tick),
        lambda: bus.declare_token(K.alive_world),
        lambda: bus.get(K.world_scenario, 0.1),
        lambda: bus.roster(K.alive_all),
        lambda: bus.subscribe_liveliness(K.alive_all),
        lambda: bus.declare_queryable(K.world_scenario, lambda key: b""),
        lambda: bus.wait_matching(K.world_tick, 0.0),
        lambda: bus.wait_roster([K.alive_world], 0.0),
    ):
        with pytest.raises(BusClosedError, match="closed"):
            call()
    assert issubclass(BusClosedError, RunError)


def test_inbox_direct() -> None:
    box: Inbox[int] = Inbox(2)
    box.put(1)
    box.put(2)
    box.put(3)
    assert (box.capacity, box.dropped, box.received, len(box)) == (2, 1, 3, 2)
    assert box.drain() == [2, 3]
    box.close()
    box.put(4)  # ignored once closed, never raises
    assert box.try_recv() is None and box.closed


# -------------------------------------------------------------------------------------------------
# the event stream of a process (EventInbox)
# -------------------------------------------------------------------------------------------------
def test_event_inbox_wakes_its_waiting_reader_from_another_thread() -> None:
    from cic_swarm.transport.bus import EventInbox

    inbox = EventInbox()
    ch = inbox.channel("a")

    def feed() -> None:
        deadline = time.monotonic() + 10.0
        while not inbox._waiting and time.monotonic() < deadline:  # the reader is in its wait
            time.sleep(0.001)
        ch.put("x")

    t = threading.Thread(target=feed)
    t0 = time.monotonic()
    t.start()
    got = inbox.next(30.0)
    t.join(10.0)
    assert got == (ch, "x") and time.monotonic() - t0 < 15.0  # woken, not timed out (generous bound)
    assert ch.queued == 0 and ch.received == 1


def test_event_inbox_close_wakes_its_reader_and_a_timeout_is_on_the_clock() -> None:
    from cic_swarm.runtime.clock import VirtualClock
    from cic_swarm.transport.bus import EventInbox

    inbox = EventInbox()
    t = threading.Timer(0.05, inbox.close)
    t0 = time.monotonic()
    t.start()
    assert inbox.next(30.0) is None and time.monotonic() - t0 < 15.0
    t.join(10.0)
    clock = VirtualClock(5.0)
    virtual = EventInbox(clock)
    assert virtual.next(2.0) is None and clock.now() == 7.0  # nobody can ring: time jumps to the timeout


def test_a_channel_s_flood_drops_its_own_oldest_not_another_s_events() -> None:
    from cic_swarm.transport.bus import EventInbox

    inbox = EventInbox()
    a, b = inbox.channel("a", capacity=2), inbox.channel("b", capacity=2)
    b.put("b1")
    for x in ("a1", "a2", "a3"):
        a.put(x)
    assert [inbox.try_next() for _ in range(4)] == [(b, "b1"), (a, "a2"), (a, "a3"), None]
    assert (a.dropped, b.dropped, inbox.dropped) == (1, 0, 1)
