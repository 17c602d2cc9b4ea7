"""The secure profile on real Zenoh sessions on loopback: mutual TLS with a run's certificates, and the access
control generated from the roles — refused by the router (an attacker in client mode reaches only it) and by
every process itself (an attacker peer links to the others directly)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cic_swarm.errors import ConfigError
from cic_swarm.security.acl import zenoh_settings
from cic_swarm.security.certs import Identity, load_identity, make_run_certs
from cic_swarm.transport.bus import Subscription, TransportError
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, free_port

RUN = "sec"
K = Keys(RUN)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    make_run_certs(d, 5, run=RUN)
    return d


def session(certs: Path, role: str, endpoint: str, mode: str = "peer") -> ZenohBus:
    listen = (endpoint,) if mode == "router" else (("tls/127.0.0.1:0",) if mode == "peer" else ())
    connect = () if mode == "router" else (endpoint,)
    identity = load_identity(certs, role)
    return ZenohBus(BusConfig(mode=mode, listen=listen, connect=connect, settings=zenoh_settings(identity)))  # type: ignore[arg-type]


@pytest.fixture
def net(certs: Path) -> Iterator[tuple[str, ZenohBus, ZenohBus]]:
    """A router, the world and herder 0, all with their own certificates."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with session(certs, "router", endpoint, "router"), session(certs, "world", endpoint) as world:
        with session(certs, "herder-0", endpoint) as herder:
            yield endpoint, world, herder


def until(sub: Subscription[tuple[str, bytes]], key: str, timeout_s: float = 10.0) -> list[tuple[str, bytes]]:
    """Everything ``sub`` got until a sample on ``key`` (the sender's last message: all before it came)."""
    got: list[tuple[str, bytes]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        item = sub.recv(0.1)
        if item is not None:
            got.append(item)
            if item[0] == key:
                return got
    pytest.fail(f"nothing on {key} within {timeout_s} s; got {got}")


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_a_herder_certificate_publishes_only_its_own_keys(
    certs: Path, net: tuple[str, ZenohBus, ZenohBus], mode: str
) -> None:
    endpoint, world, herder0 = net
    to_world = [world.subscribe(K.herders(kind)) for kind in ("info", "cmd", "status")]
    to_world.append(world.subscribe(K.ctl_all))
    to_herder = [herder0.subscribe(K.world_tick), herder0.subscribe(K.herder_meas(0))]
    to_herder += [herder0.subscribe(K.herders("info")), herder0.subscribe(K.ctl_all)]
    with session(certs, "herder-1", endpoint, mode) as h1:
        # first, until both have heard herder 1 on its own key: every route is in place
        world_info, herder_info = to_world[0], to_herder[2]
        deadline = time.monotonic() + 10.0
        heard = {"world": False, "herder": False}
        while not all(heard.values()) and time.monotonic() < deadline:
            h1.publish(K.herder_info(1), b"probe", block=True)
            time.sleep(0.05)
            heard["world"] |= bool(world_info.drain())
            heard["herder"] |= bool(herder_info.drain())
        assert all(heard.values()), heard
        time.sleep(0.2)
        for sub in to_world + to_herder:
            sub.drain()
        forged = [K.herder_info(3), K.herder_cmd(3), K.ctl_stop, K.ctl_start, K.world_tick, K.herder_meas(0)]
        for key in forged:
            h1.publish(key, b"forged", block=True)
        h1.publish(K.herder_info(1), b"own", block=True)  # after the forgeries, on the same links
        got = until(world_info, K.herder_info(1)) + until(herder_info, K.herder_info(1))
        assert [p for _, p in got] == [b"own", b"own"], got
        delivered = [item for sub in to_world + to_herder for item in sub.drain()]
        assert delivered == [], delivered
        assert h1.routers() or h1.peers()  # it was connected all along: refused message by message


def test_only_the_world_answers_the_scenario_query(certs: Path, net: tuple[str, ZenohBus, ZenohBus]) -> None:
    endpoint, world, herder0 = net
    with session(certs, "herder-1", endpoint) as h1:
        with h1.declare_queryable(K.world_scenario, lambda _q: b"forged"):
            time.sleep(0.3)  # the forger's queryable first, if anything let it through
            with world.declare_queryable(K.world_scenario, lambda _q: b"genuine"):
                answers = set()
                deadline = time.monotonic() + 10.0
                while "genuine" not in answers and time.monotonic() < deadline:
                    reply = herder0.get(K.world_scenario, timeout_s=1.0)
                    if reply is not None:
                        answers.add(reply.decode())
                for _ in range(5):
                    reply = herder0.get(K.world_scenario, timeout_s=1.0)
                    answers.add(reply.decode() if reply is not None else "none")
    assert answers == {"genuine"}


def test_a_monitor_certificate_can_watch_but_not_publish(
    certs: Path, net: tuple[str, ZenohBus, ZenohBus]
) -> None:
    endpoint, world, herder0 = net
    stops = herder0.subscribe(K.ctl_all)
    with session(certs, "monitor", endpoint, "client") as monitor, monitor.subscribe(K.all) as everything:
        assert world.wait_matching(K.world_status, 10.0)
        monitor.publish(K.ctl_stop, b"forged", block=True)
        world.publish(K.ctl_stop, b"done", block=True)  # the world may
        world.publish(K.world_status, b"status", block=True)
        got = until(everything, K.world_status)
        assert (K.ctl_stop, b"done") in got
    assert [p for _, p in until(stops, K.ctl_stop)] == [b"done"] and stops.drain() == []


def test_a_certificate_of_another_authority_or_none_cannot_connect(
    certs: Path, net: tuple[str, ZenohBus, ZenohBus], tmp_path: Path
) -> None:
    endpoint = net[0]
    make_run_certs(tmp_path / "other", 5, run=RUN)
    with pytest.raises(TransportError, match="cannot open a zenoh client session"):
        session(tmp_path / "other", "operator", endpoint, "client")
    with pytest.raises(TransportError, match="cannot open"):  # plain TCP to a TLS-only router
        ZenohBus(BusConfig(mode="client", connect=("tcp/" + endpoint.split("/", 1)[1],)))


def test_an_expired_certificate_is_refused_by_the_process_and_by_the_router(
    certs: Path, net: tuple[str, ZenohBus, ZenohBus], tmp_path: Path
) -> None:
    endpoint = net[0]
    expired = tmp_path / "expired"
    make_run_certs(expired, 5, run=RUN, days=-1)
    with pytest.raises(ConfigError, match=r"operator.crt expired on .* UTC"):
        load_identity(expired, "operator")
    # past our own check, with the run's authority but an expired certificate: the router refuses the link
    for name in ("operator.crt", "operator.key"):
        (tmp_path / name).write_bytes((expired / name).read_bytes())
    (tmp_path / "operator.key").chmod(0o600)
    stale = Identity(
        "operator",
        str(certs / "ca.crt"),
        str(expired / "operator.crt"),
        str(expired / "operator.key"),
        RUN,
        5,
    )
    conf = BusConfig(mode="client", connect=(endpoint,), settings=zenoh_settings(stale))
    with pytest.raises(TransportError, match="cannot open"):
        ZenohBus(conf)


RECEIVER = textwrap.dedent(
    """
    import resource, sys
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus
    with ZenohBus(BusConfig(listen=(sys.argv[1],))) as bus, bus.subscribe("big/x") as sub:
        print("ready", flush=True)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        sizes = []
        while not sizes or sizes[-1] != 1:
            item = sub.recv(30.0)
            if item is None:
                break
            sizes.append(len(item[1]))
        grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        print(sizes, round(grown), flush=True)
    """
)


def test_a_50_mb_payload_is_refused_by_the_transport() -> None:
    """Zenoh's default (1 GiB) took it whole into the receiver (+50–140 MB), for the decoder to reject."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    receiver = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, endpoint],
        stdout=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    try:
        assert receiver.stdout is not None and receiver.stdout.readline().strip() == "ready"
        with ZenohBus(BusConfig(connect=(endpoint,))) as bus:
            assert bus.wait_matching("big/x", 10.0)
            bus.publish("big/x", b"a" * 3_000_000, block=True)  # under the limit: delivered
            bus.publish("big/x", b"b" * 50_000_000, block=True)
            bus.publish("big/x", b"c", block=True)
        out, _ = receiver.communicate(timeout=60)
    finally:
        if receiver.poll() is None:
            receiver.kill()
            receiver.wait(5)
    sizes, grown = out.strip().rsplit(" ", 1)
    assert sizes == "[3000000, 1]", out
    assert int(grown) < 40, out  # never reassembled: what grew is the 3 MB message and Zenoh's buffers
