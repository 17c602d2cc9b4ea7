"""The Zenoh bus on real sessions — loopback only (127.0.0.1, free ports), multicast scouting off.

Every wait polls a condition against a deadline; no test sleeps a fixed time. The contract tests at the top
run against both buses: the in-memory bus must behave like the Zenoh one.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cic_swarm.core.kalman import InfoPair
from cic_swarm.errors import ConfigError
from cic_swarm.transport.bus import (
    Bus,
    BusClosedError,
    InMemoryNetwork,
    LivelinessEvent,
    Received,
    Subscription,
    TransportError,
    key_intersects,
)
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Info, Limits, decode
from cic_swarm.transport.zenoh_bus import (
    BusConfig,
    ZenohBus,
    free_port,
    loopback_endpoint,
    zenoh_key_intersects,
)

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy" / "zenoh"
K = Keys("itest")
LEASE_S = 1.0
DEADLINE_S = 10.0  # generous upper bound for anything that should take milliseconds on loopback
T = TypeVar("T")


def seed_config(port: int, **kw: Any) -> BusConfig:
    return BusConfig(listen=[loopback_endpoint(port)], lease_s=LEASE_S, **kw)


def joiner_config(port: int, **kw: Any) -> BusConfig:
    return BusConfig(connect=[loopback_endpoint(port)], lease_s=LEASE_S, **kw)


def wait_for(condition: Callable[[], bool], timeout_s: float = DEADLINE_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.002)
    return True


def recv_n(sub: Subscription[T], n: int, timeout_s: float = DEADLINE_S) -> list[T]:
    out: list[T] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        item = sub.recv(remaining)
        if item is not None:
            out.append(item)
    return out


def get_until(bus: Bus, key: str, timeout_s: float = DEADLINE_S) -> bytes | None:
    """Query until answered: a queryable's declaration needs a moment to reach a remote session."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        reply = bus.get(key, 0.5)
        if reply is not None:
            return reply
        time.sleep(0.01)
    return None


def _blocking_threads(before: set[threading.Thread]) -> list[threading.Thread]:
    # Non-daemon threads are the ones that keep an interpreter from exiting. (Logging from a Zenoh thread
    # registers a daemon "dummy" thread object; that is harmless.)
    return [t for t in threading.enumerate() if t not in before and t.is_alive() and not t.daemon]


@pytest.fixture(autouse=True)
def no_leftover_python_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    assert wait_for(lambda: not _blocking_threads(before), 5.0), f"threads left: {_blocking_threads(before)}"


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    port = free_port()
    with ZenohBus(seed_config(port)) as a, ZenohBus(joiner_config(port)) as b:
        assert b.wait_connected(1, DEADLINE_S), "peers did not connect"
        yield a, b
        assert a.callback_errors == 0 and b.callback_errors == 0


@pytest.fixture(params=["memory", "zenoh"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus]]:
    if request.param == "memory":
        net = InMemoryNetwork()
        with net.bus("a") as a, net.bus("b") as b:
            yield a, b
    else:
        yield request.getfixturevalue("zenoh_pair")


# -------------------------------------------------------------------------------------------------
# contract: both buses
# -------------------------------------------------------------------------------------------------
def test_contract_pubsub_wildcard_fifo(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    sub = b.subscribe(K.herders("info"))
    assert a.wait_matching(K.herder_info(2), DEADLINE_S)
    for i in range(200):
        a.publish(K.herder_info(2), i.to_bytes(2, "little"))
    a.publish(K.herder_cmd(2), b"not an info")
    got = recv_n(sub, 200)
    assert [int.from_bytes(p, "little") for _, p in got] == list(range(200))
    assert {key for key, _ in got} == {K.herder_info(2)}
    assert sub.dropped == 0
    assert sub.recv(0.05) is None  # the cmd did not match


def test_contract_block_publication(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    sub = b.subscribe(K.ctl_all)
    assert a.wait_matching(K.ctl_start, DEADLINE_S)
    a.publish(K.ctl_start, b"go", block=True)
    a.publish(K.ctl_stop, b"halt", block=True)
    assert recv_n(sub, 2) == [(K.ctl_start, b"go"), (K.ctl_stop, b"halt")]


def test_contract_full_subscription_drops_oldest(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    sub = b.subscribe(K.world_tick, capacity=5)
    assert a.wait_matching(K.world_tick, DEADLINE_S)
    for i in range(20):
        a.publish(K.world_tick, bytes([i]))
    assert wait_for(lambda: sub.received == 20)
    assert sub.dropped == 15
    assert [p for _, p in sub.drain()] == [bytes([i]) for i in range(15, 20)]


def test_contract_batch_subscription_takes_everything_queued_and_drops_the_oldest(
    pair: tuple[Bus, Bus],
) -> None:
    a, b = pair
    batches = b.subscribe_batches(K.herders("info"), capacity=8)
    witness = b.subscribe(K.herders("info"))  # the same samples, on the same session
    assert a.wait_matching(K.herder_info(1), DEADLINE_S)
    a.publish(K.herder_info(1), b"first")
    got: list[Any] = []
    assert wait_for(lambda: bool(got.extend(batches.take()) or got))
    assert [(k, p) for k, p, _ in got] == [(K.herder_info(1), b"first")]
    for i in range(20):
        a.publish(K.herder_info(1), bytes([i]))
    a.publish(K.herder_cmd(1), b"not an info")
    assert len(recv_n(witness, 21)) == 21  # "first" and the 20: all delivered to this session by now
    later: list[Any] = []
    assert wait_for(lambda: bool(later.extend(batches.take()) or (later and later[-1][1] == bytes([19]))))
    values = [p[0] for _, p, _ in later]
    assert values == sorted(values) and values[0] >= 11 and len(values) <= 9  # the newest 8 (and a straggler)
    assert batches.take() == []
    batches.close()
    assert batches.take() == []


def test_batches_carry_the_router_s_time_stamp() -> None:
    port = free_port()
    with (
        ZenohBus(BusConfig(mode="router", listen=[loopback_endpoint(port)], lease_s=LEASE_S)),
        ZenohBus(joiner_config(port)) as world,
        ZenohBus(BusConfig(mode="client", connect=[loopback_endpoint(port)])) as recorder,
    ):
        batches = recorder.subscribe_batches(K.all)
        assert world.wait_matching(K.world_status, DEADLINE_S)
        before = time.time_ns()
        world.publish(K.world_status, b"s")
        got: list[Any] = []
        assert wait_for(lambda: bool(got.extend(batches.take()) or got))
        after = time.time_ns()
        ((key, payload, stamp),) = got
        assert (key, payload) == (K.world_status, b"s")
        assert stamp is not None and before - 5_000_000 <= stamp <= after + 5_000_000  # ns since the epoch


def test_contract_queryable_get(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    start = time.monotonic()
    assert b.get(K.world_scenario, 0.3) is None  # nobody answers: bounded
    assert time.monotonic() - start < 3.0
    queryable = a.declare_queryable(K.world_scenario, lambda key: b"scenario of " + key.encode())
    assert get_until(b, K.world_scenario) == b"scenario of " + K.world_scenario.encode()
    queryable.close()
    assert wait_for(lambda: b.get(K.world_scenario, 0.3) is None)


def test_contract_failing_queryable(pair: tuple[Bus, Bus]) -> None:
    a, b = pair

    def broken(key: str) -> bytes:
        raise RuntimeError("scenario unavailable")

    a.declare_queryable(K.world_scenario, broken)
    assert b.get(K.world_scenario, 0.5) is None


def test_contract_liveliness(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    events = b.subscribe_liveliness(K.alive_all, history=True)
    token = a.declare_token(K.alive_herder(4))
    assert b.wait_roster({K.alive_herder(4)}, DEADLINE_S) == set()
    assert b.roster(K.alive_all) == {K.alive_herder(4)}
    assert recv_n(events, 1) == [LivelinessEvent(K.alive_herder(4), True)]
    token.close()
    assert recv_n(events, 1) == [LivelinessEvent(K.alive_herder(4), False)]
    assert wait_for(lambda: b.roster(K.alive_all) == set())
    missing = b.wait_roster(K.roster_keys(range(1)), 0.2)
    assert missing == {K.alive_world, K.alive_herder(0)}


def test_contract_wait_matching_times_out(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    start = time.monotonic()
    assert not a.wait_matching(K.herder_meas(9), 0.1)
    assert time.monotonic() - start < 2.0


# -------------------------------------------------------------------------------------------------
# Zenoh only
# -------------------------------------------------------------------------------------------------
def test_large_message_round_trip(zenoh_pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = zenoh_pair
    rng = np.random.default_rng(0)
    m, n = 50, 5
    d = 2 * (m + n)
    h = rng.normal(size=(3, d))
    g = rng.normal(size=(d, d))
    pair = InfoPair(rng.normal(size=d), h.T @ h, rng.normal(size=d), g @ g.T)
    info = Info(K.run, 1, 4, 10, rng.normal(size=2), pair)
    sub = b.subscribe(K.herders("info"))
    assert a.wait_matching(K.herder_info(4), DEADLINE_S)
    # the size is under test, not the congestion policy: with DROP (the default) a loaded machine's Zenoh may
    # drop the fragments of one ~100 kB message whose queue stays full past its wait (seen once, with two
    # busy processes beside the suite) — a run fuses without that pair; here the message must get through
    a.publish(K.herder_info(4), info.encode(), block=True)
    (key, payload) = recv_n(sub, 1)[0]
    assert key == K.herder_info(4)
    assert decode(payload, run=K.run, expect=Info, limits=Limits(m, n)) == info


class _ThreadStateProbe:
    """A sink that notes, for each sample, the thread it arrived on and whether a thread-local mark set by
    an earlier sample on that thread is still there (it is only if the thread kept its Python state)."""

    def __init__(self) -> None:
        self.local = threading.local()
        self.seen: list[tuple[int, bool]] = []
        self.closed = False

    def put(self, item: Received) -> None:
        self.seen.append((threading.get_ident(), getattr(self.local, "mark", False)))
        self.local.mark = True

    def close(self) -> None:
        self.closed = True


def test_zenoh_threads_keep_their_python_thread_state(zenoh_pair: tuple[ZenohBus, ZenohBus]) -> None:
    # Without the adoption (zenoh_bus._adopt_thread) pyo3 gives every callback a new thread state, and the
    # mark is gone at the next sample: every entry is (ident, False).
    a, b = zenoh_pair
    probe = _ThreadStateProbe()
    b.subscribe(K.herders("cmd"), sink=probe)  # type: ignore[arg-type]  # (a Sink, not a Channel)
    assert a.wait_matching(K.herder_cmd(1), DEADLINE_S)
    for _ in range(40):
        a.publish(K.herder_cmd(1), b"x", block=True)
    assert wait_for(lambda: len(probe.seen) == 40)
    main = threading.get_ident()
    assert all(ident != main for ident, _ in probe.seen)  # (delivered on Zenoh's threads)
    first = {ident: next(i for i, (t, _) in enumerate(probe.seen) if t == ident) for ident, _ in probe.seen}
    later = [mark for i, (ident, mark) in enumerate(probe.seen) if i != first[ident]]
    assert later and all(later)


def test_roster_drops_closed_session_within_a_lease() -> None:
    port = free_port()
    with ZenohBus(seed_config(port)) as seed:
        events = seed.subscribe_liveliness(K.alive_all)
        agent = ZenohBus(joiner_config(port))
        try:
            agent.declare_token(K.alive_herder(0))
            assert seed.wait_roster({K.alive_herder(0)}, DEADLINE_S) == set()
            assert recv_n(events, 1) == [LivelinessEvent(K.alive_herder(0), True)]
        finally:
            agent.close()
        start = time.monotonic()
        assert recv_n(events, 1, timeout_s=3 * LEASE_S) == [LivelinessEvent(K.alive_herder(0), False)]
        assert time.monotonic() - start < LEASE_S
        assert seed.roster(K.alive_all) == set()
    with pytest.raises(BusClosedError):
        agent.publish(K.world_tick, b"")


CHILD = textwrap.dedent(
    """
    import sys
    from cic_swarm.transport.keys import Keys
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus

    with ZenohBus(BusConfig(connect=[sys.argv[1]], lease_s=float(sys.argv[2]))) as bus:
        bus.declare_token(Keys("itest").alive_herder(7))
        sys.stdin.read()  # until the parent closes stdin (or freezes / kills us)
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP")
def test_frozen_process_leaves_roster_within_about_one_lease(tmp_path: Path) -> None:
    port = free_port()
    with ZenohBus(seed_config(port)) as seed:
        events = seed.subscribe_liveliness(K.alive_herder(7))
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, loopback_endpoint(port), str(LEASE_S)],
            stdin=subprocess.PIPE,
            cwd=tmp_path,
        )
        try:
            assert seed.wait_roster({K.alive_herder(7)}, 30.0) == set(), "child never joined"
            assert recv_n(events, 1) == [LivelinessEvent(K.alive_herder(7), True)]
            os.kill(child.pid, signal.SIGSTOP)  # a frozen robot: socket open, no keep-alives
            start = time.monotonic()
            assert recv_n(events, 1, timeout_s=5 * LEASE_S) == [LivelinessEvent(K.alive_herder(7), False)]
            elapsed = time.monotonic() - start
            assert elapsed < 2 * LEASE_S, f"frozen process detected after {elapsed:.2f} s (lease {LEASE_S} s)"
            assert seed.roster(K.alive_all) == set()
        finally:
            child.kill()
            child.wait(timeout=10)
            if child.stdin is not None:
                child.stdin.close()


def test_router_and_two_peers() -> None:
    port = free_port()
    router = ZenohBus(BusConfig(mode="router", listen=[loopback_endpoint(port)], lease_s=LEASE_S))
    try:
        with ZenohBus(joiner_config(port)) as p1, ZenohBus(joiner_config(port)) as p2:
            assert p1.wait_connected(1, DEADLINE_S) and p2.wait_connected(1, DEADLINE_S)
            assert router.zid in p1.routers() and router.zid in p2.routers()
            sub = p2.subscribe(K.herders("cmd"))
            assert p1.wait_matching(K.herder_cmd(0), DEADLINE_S)
            p1.publish(K.herder_cmd(0), b"u0")
            assert recv_n(sub, 1) == [(K.herder_cmd(0), b"u0")]
            # liveliness crosses the router
            p1.declare_token(K.alive_herder(0))
            assert p2.wait_roster({K.alive_herder(0)}, DEADLINE_S) == set()
            # gossip: the router introduced the peers, which then connect directly ...
            assert wait_for(lambda: p2.zid in p1.peers()), "gossip did not connect the peers"
            # ... so they keep talking after the router is gone
            router.close()
            p1.publish(K.herder_cmd(0), b"u1")
            assert recv_n(sub, 1) == [(K.herder_cmd(0), b"u1")]
            # a monitor in client mode cannot reach peers without the router: it needs one
    finally:
        router.close()


def test_client_monitor_through_router() -> None:
    port = free_port()
    with (
        ZenohBus(BusConfig(mode="router", listen=[loopback_endpoint(port)], lease_s=LEASE_S)),
        ZenohBus(joiner_config(port)) as world,
        ZenohBus(BusConfig(mode="client", connect=[loopback_endpoint(port)])) as monitor,
    ):
        sub: Subscription[Received] = monitor.subscribe(K.all)
        world.declare_token(K.alive_world)
        assert monitor.wait_roster({K.alive_world}, DEADLINE_S) == set()
        assert world.wait_matching(K.world_status, DEADLINE_S)
        world.publish(K.world_status, b"s")
        assert recv_n(sub, 1) == [(K.world_status, b"s")]


def test_listen_port_in_use_is_a_transport_error() -> None:
    port = free_port()
    with ZenohBus(seed_config(port)):
        with pytest.raises(TransportError, match="cannot open a zenoh peer session"):
            ZenohBus(seed_config(port))


def test_closed_zenoh_bus_refuses_and_close_is_idempotent() -> None:
    bus = ZenohBus(BusConfig(lease_s=LEASE_S))
    sub = bus.subscribe(K.world_tick)
    bus.close()
    bus.close()
    assert bus.closed and sub.closed
    assert sub.recv(0.01) is None
    with pytest.raises(BusClosedError, match="closed"):
        bus.subscribe(K.world_tick)
    with pytest.raises(BusClosedError, match="closed"):
        bus.declare_token(K.alive_world)
    with pytest.raises(BusClosedError, match="closed"):
        bus.publish(K.world_tick, b"")


def test_key_validation_matches_in_memory() -> None:
    with ZenohBus(BusConfig(lease_s=LEASE_S)) as bus:
        with pytest.raises(ConfigError, match="concrete key is required"):
            bus.publish(K.herders("info"), b"")
        with pytest.raises(ConfigError, match="empty chunk"):
            bus.subscribe("a//b")
        with pytest.raises(TypeError, match="payload must be bytes"):
            bus.publish(K.world_tick, "text")  # type: ignore[arg-type]


_chunk = st.sampled_from(["a", "b", "@v", "*", "**"])


def _canonical(chunks: list[str]) -> str:
    out: list[str] = []
    for c in chunks:  # Zenoh's canon form: no **/** and no **/* (write */**)
        if c == "**" and out and out[-1] == "**":
            continue
        if c == "*" and out and out[-1] == "**":
            out[-1] = "*"
            c = "**"
        out.append(c)
    return "/".join(out)


@settings(max_examples=400, deadline=None)
@given(st.lists(_chunk, min_size=1, max_size=5), st.lists(_chunk, min_size=1, max_size=5))
def test_key_intersection_agrees_with_zenoh(x: list[str], y: list[str]) -> None:
    a, b = _canonical(x), _canonical(y)
    assert key_intersects(a, b) == zenoh_key_intersects(a, b), (a, b)


# -------------------------------------------------------------------------------------------------
# BusConfig and the deploy files
# -------------------------------------------------------------------------------------------------
def test_bus_config_defaults_are_safe() -> None:
    cfg = BusConfig()
    assert cfg.mode == "peer" and cfg.multicast is False and cfg.gossip is True
    assert tuple(cfg.listen) == ("tcp/127.0.0.1:0",) and tuple(cfg.connect) == ()
    conf = cfg.to_zenoh()
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "2500"
    # room for a round's burst of d = 110 pairs (Zenoh's default of 2 batches dropped them: lockstep ≠ sim)
    assert conf.get_json("transport/link/tx/queue/size/data") == "16"


def test_client_config_does_not_listen_by_default() -> None:
    assert tuple(BusConfig(mode="client", connect=["tcp/127.0.0.1:7447"]).listen) == ()
    explicit = BusConfig(mode="client", connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:7448"])
    assert tuple(explicit.listen) == ("tcp/127.0.0.1:7448",)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "broker"}, "mode must be one of"),
        ({"listen": ["127.0.0.1:7447"]}, "not of the form <protocol>/<address>"),
        ({"connect": "tcp/127.0.0.1:7447"}, "must be a list of endpoints"),
        ({"connect": ["carrier-pigeon/1"]}, "not of the form"),
        ({"lease_s": 0.0}, "lease_s must be in"),
        ({"lease_s": 1e6}, "lease_s must be in"),
        ({"multicast": "yes"}, "multicast must be a bool"),
        ({"mode": "client"}, "client mode needs at least one connect endpoint"),
        ({"config_file": "/nonexistent.json5"}, "does not exist"),
    ],
)
def test_bus_config_validation(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        BusConfig(**kwargs)


def test_bus_config_from_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", bogus: 1 }')
    with pytest.raises(ConfigError, match=r"bad\.json5.*invalid.*bogus"):
        BusConfig.from_file(bad)


def test_bus_config_is_picklable() -> None:
    import pickle

    cfg = BusConfig(connect=["tcp/127.0.0.1:7447"], lease_s=3.0)
    assert pickle.loads(pickle.dumps(cfg)) == cfg


@pytest.mark.parametrize(
    ("name", "mode"), [("single-host", "peer"), ("lan-router", "peer"), ("router-per-site", "router")]
)
def test_deploy_config_loads(name: str, mode: str) -> None:
    path = DEPLOY / f"{name}.json5"
    cfg = BusConfig.from_file(path)  # zenoh.Config.from_file underneath: Zenoh itself validates the file
    assert cfg.mode == mode
    assert cfg.multicast is False, "multicast scouting is opt-in"
    assert cfg.gossip is True
    assert cfg.lease_s == 2.5
    assert cfg.connect, "every deploy file names a seed"
    cfg.to_zenoh()
    assert (
        BusConfig.from_file(path, multicast=True).to_zenoh().get_json("scouting/multicast/enabled") == "true"
    )


def test_single_host_config_runs_a_real_session() -> None:
    # the file as shipped, with its seed endpoint pointed at a free loopback port
    port = free_port()
    path = DEPLOY / "single-host.json5"
    with (
        ZenohBus(BusConfig.from_file(path, listen=[loopback_endpoint(port)], connect=[])) as seed,
        ZenohBus(BusConfig.from_file(path, connect=[loopback_endpoint(port)])) as agent,
    ):
        assert set(agent.config.listen) == {"tcp/127.0.0.1:0"}
        sub = seed.subscribe(K.herders("cmd"))
        assert agent.wait_matching(K.herder_cmd(1), DEADLINE_S)
        agent.publish(K.herder_cmd(1), b"u")
        assert recv_n(sub, 1) == [(K.herder_cmd(1), b"u")]
