"""Herders on two "hosts": network namespaces this test creates (a veth pair with its own addresses).

Router, world and herders 0–1 live in namespace A, herders 2–4 in namespace B; every agent is started with
``cic-swarm agent --connect`` to the router's address in A. The result must equal the single-host lockstep run
(which equals ``sim``). Traffic goes only between the two namespaces' own addresses. Skipped (with the
reason) where namespaces cannot be made.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.system.conftest import CLI, load_summary, wait_for, write_short

pytestmark = pytest.mark.system

ADDR_A, ADDR_B = "10.231.77.1", "10.231.77.2"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def namespaces() -> Iterator[tuple[str, str]]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 100000}"
    a, b = f"cicA{tag}", f"cicB{tag}"
    va, vb = f"cva{tag}", f"cvb{tag}"
    try:
        _ip("netns", "add", a)
        _ip("netns", "add", b)
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", a)
        _ip("link", "set", vb, "netns", b)
        for ns, dev, addr in ((a, va, ADDR_A), (b, vb, ADDR_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except (subprocess.CalledProcessError, OSError, subprocess.TimeoutExpired) as e:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        pytest.skip(f"cannot create network namespaces here: {e}")
    try:
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "mtls"])
def test_herders_split_over_two_hosts_match_single_host(
    tmp_path: Path, namespaces: tuple[str, str], tls: bool
) -> None:
    """Also with mutual TLS and access control (issue 10): certificates made by `cic-swarm certs`, every
    process on tls/ endpoints with --tls; the result is the same."""
    ns_a, ns_b = namespaces
    scenario = write_short(tmp_path, "paper-cic-5x5-inverse", 4.0)
    out = tmp_path / "multi"
    proto = "tls" if tls else "tcp"
    router = f"{proto}/{ADDR_A}:7447"
    secure: list[str] = []
    if tls:
        certs = tmp_path / "certs"
        subprocess.run([*CLI, "certs", str(certs), "--herders", "5", "--run", "mh"], check=True, timeout=60)
        secure = ["--tls", str(certs)]
    procs: list[subprocess.Popen[bytes]] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(ns: str, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        return _start(logs, procs, ns, name, args)

    try:
        start(ns_a, "router", ["router", "--listen", router, *secure])
        world = start(
            ns_a,
            "world",
            [
                "world",
                str(scenario),
                "--run",
                "mh",
                "--connect",
                router,
                "--listen",
                f"{proto}/{ADDR_A}:0",
                "--autostart",
                "--out",
                str(out),
                "--start-timeout",
                "60",
                *secure,
            ],
        )
        for i in range(5):
            ns, addr = (ns_a, ADDR_A) if i < 2 else (ns_b, ADDR_B)
            start(
                ns,
                f"herder-{i}",
                [
                    "agent",
                    "--run",
                    "mh",
                    "--id",
                    str(i),
                    "--connect",
                    router,
                    "--listen",
                    f"{proto}/{addr}:0",
                    "--join-timeout",
                    "60",
                    *secure,
                ],
            )
        code = world.wait(180)
        assert code in (0, 1), (logs / "world.log").read_text()  # 1: herding not done in 4 s (not an error)
    finally:
        _stop(procs)
    s = load_summary(out)
    assert s["mode"] == "lockstep" and s["comm"]["rejected"] == 0
    assert_same_numbers(run_sim(load_scenario(scenario)).summary, s)


def test_a_3_s_link_cut_between_the_hosts_heals_without_a_restart(
    tmp_path: Path, namespaces: tuple[str, str]
) -> None:
    """The veth link between the namespaces goes down for 3 s mid-run (herders 2–4 cut from the router, the
    world and herders 0–1), then up: the same processes carry on, every herder the world lost is taken back,
    and the run ends with a verdict."""
    ns_a, ns_b = namespaces
    scenario = write_short(tmp_path, "paper-cic-5x5-inverse", 60.0)
    out = tmp_path / "cut"
    router = f"tcp/{ADDR_A}:7448"
    procs: list[subprocess.Popen[bytes]] = []
    logs = tmp_path / "logs"
    logs.mkdir()
    dev_a = next(d for d in _links(ns_a) if d.startswith("cva"))

    def start(ns: str, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        return _start(logs, procs, ns, name, args)

    try:
        start(ns_a, "router", ["router", "--listen", router])
        world = start(
            ns_a,
            "world",
            [
                "-v",
                "world",
                str(scenario),
                "--run",
                "cut",
                "--connect",
                router,
                "--listen",
                f"tcp/{ADDR_A}:0",
                "--autostart",
                "--out",
                str(out),
                "--start-timeout",
                "60",
            ],
        )
        herders = []
        for i in range(5):
            ns, addr = (ns_a, ADDR_A) if i < 2 else (ns_b, ADDR_B)
            herders.append(
                start(
                    ns,
                    f"herder-{i}",
                    [
                        "agent",
                        "--run",
                        "cut",
                        "--id",
                        str(i),
                        "--connect",
                        router,
                        "--listen",
                        f"tcp/{addr}:0",
                        "--join-timeout",
                        "60",
                    ],
                )
            )
        wait_for(
            lambda: world.poll() is None and "starts" in (logs / "world.log").read_text(errors="replace"),
            90.0,
            "the world's start",
        )
        # The cut comes once the run is under way and lasts until the world has lost a far herder (about one
        # 2.5 s lease): the loss is what the heal is tested against, so it is waited for, not timed.
        _ip("-n", ns_a, "link", "set", dev_a, "down")
        far_lost = re.compile(r"herder [234] .*holding its body still")
        wait_for(
            lambda: far_lost.search((logs / "world.log").read_text(errors="replace")) is not None,
            60.0,
            "the world to lose a herder across the cut",
        )
        _ip("-n", ns_a, "link", "set", dev_a, "up")
        try:
            code = world.wait(240)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the run did not end within 240 s of the heal\n{_tails(logs)}")
        assert code in (0, 1), _tails(logs)
        assert all(h.poll() in (None, 0) for h in herders), ([h.poll() for h in herders], _tails(logs))
    finally:
        _stop(procs)
    s = load_summary(out)
    assert s["complete"] and "success" in s
    lost = [(e["herder"], e["t"]) for e in s["events"] if e["event"] == "herder_lost"]
    back = [(e["herder"], e["t"]) for e in s["events"] if e["event"] == "herder_rejoined"]
    assert {h for h, _ in lost} & {2, 3, 4}, "the cut should have cost the world a far herder"
    for h, t in lost:  # every herder lost is back later, by the same process (a near one may have had to
        # open a fresh session: its own, deaf to far herders after the heal — PeersUnheard)
        assert any(hb == h and tb >= t for hb, tb in back), (lost, back, _tails(logs))
        if h in (0, 1):
            assert "opening a fresh session" in (logs / f"herder-{h}.log").read_text(errors="replace")
    assert all(np.isfinite(v) for v in s["final_error_m"])


def _start(
    logs: Path, procs: list[subprocess.Popen[bytes]], ns: str, name: str, args: list[str]
) -> subprocess.Popen[bytes]:
    """``cic-swarm ARGS`` in namespace ``ns``, its output in LOGS/NAME.log; remembered in ``procs``."""
    fh = open(logs / f"{name}.log", "wb")
    p = subprocess.Popen(["ip", "netns", "exec", ns, *CLI, *args], stdout=fh, stderr=subprocess.STDOUT)
    fh.close()
    procs.append(p)
    return p


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    """End the processes this test started (by their handles), gracefully first."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _tails(logs: Path, lines: int = 12) -> str:
    """The last lines of every process's log, for a failure's message."""
    parts = []
    for f in sorted(logs.glob("*.log")):
        tail = f.read_text(errors="replace").splitlines()[-lines:]
        parts.append(f"--- {f.name}\n" + "\n".join(tail))
    return "\n".join(parts)


def _links(ns: str) -> list[str]:
    out = subprocess.run(["ip", "-n", ns, "-o", "link"], capture_output=True, text=True, timeout=10).stdout
    return [line.split(":")[1].strip().split("@")[0] for line in out.splitlines() if ":" in line]
