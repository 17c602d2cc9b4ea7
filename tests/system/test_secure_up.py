"""`up` with certificates, and a hostile process on loopback against a live run (issue 10), in real processes.

Without TLS every forgery reaches the processes and the code rejects and counts it; with mutual TLS and the
access control the router refuses what a herder-1 certificate may not publish — and what it may (its own
keys) but forged (a command for herder 3) the code still rejects.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.security.acl import zenoh_settings
from cic_swarm.security.certs import load_identity, make_run_certs
from cic_swarm.sim import run_sim
from cic_swarm.supervisor import UpConfig, run_up
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Command, Tick, decode
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, free_port
from tests.component.test_hostile_run import forgeries
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.system.conftest import load_summary, run_cli, write_short

pytestmark = pytest.mark.system


def test_up_tls_default_reproduces_the_plain_lockstep_run(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    assert run_cli(["certs", str(certs), "--herders", "5"]).returncode == 0
    out = tmp_path / "up"
    r = run_cli(["up", "--tls", str(certs), "--out", str(out), "--quiet"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert " router tls/127.0.0.1:" in r.stderr  # every link is TLS
    s = load_summary(out)
    assert s["comm"]["rejected"] == 0 and s["runtime"]["missed_commands"] == 0
    assert_same_numbers(run_sim(load_scenario("paper-cic-5x5-inverse")).summary, s)
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "WARNING" not in logs and "Traceback" not in logs and "ERROR" not in logs


def test_up_secure_makes_the_runs_certificates(tmp_path: Path) -> None:
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 2.0)
    out = tmp_path / "sec"
    r = run_cli(["up", str(path), "--secure", "--out", str(out), "--quiet"])
    assert r.returncode in (0, 1), r.stdout + r.stderr
    assert (out / "certs" / "herder-4.key").stat().st_mode & 0o077 == 0
    assert_same_numbers(run_sim(load_scenario(path)).summary, load_summary(out))


def hostile_up(tmp_path: Path, certs: Path | None) -> tuple[dict[str, Any], list[str], dict[str, Any]]:
    """A short lockstep `up` (in this process, its children real) and a hostile client on its router that
    sends the four forgeries of the issue at step 100 — with herder 1's certificate when ``certs``."""
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 3.0)
    sc = load_scenario(path)
    scheme = "tcp" if certs is None else "tls"
    router = f"{scheme}/127.0.0.1:{free_port()}"
    run = "hostile"
    keys = Keys(run)
    settings = () if certs is None else zenoh_settings(load_identity(certs, "herder-1"))
    operator = () if certs is None else zenoh_settings(load_identity(certs, "operator"))
    sent: list[str] = []
    stop = threading.Event()
    failures: list[BaseException] = []

    def hostile() -> None:
        try:
            conf = BusConfig(mode="client", connect=(router,), settings=settings)
            deadline = 60.0
            while not stop.is_set():  # the router comes up with the run
                try:
                    bus = ZenohBus(conf)
                    break
                except Exception:
                    stop.wait(0.2)
                    deadline -= 0.2
                    if deadline < 0:
                        raise
            with bus, bus.subscribe(keys.world_tick) as ticks:
                while not stop.is_set():
                    got = ticks.recv(0.1)
                    if got is None or (t := decode(got[1], run=run, expect=Tick)).k < 100:
                        continue
                    attack = forgeries(keys, t, sc.M, sc.N)
                    # and on its own key, which the access control lets through: a command for herder 3
                    cmd = Command(run=run, k=t.k, herder=3, udot=np.array([0.4, 0.0]))
                    attack.append((keys.herder_cmd(1), cmd.encode()))
                    for key, payload in attack:
                        bus.publish(key, payload, block=True)
                        sent.append(key)
                    return
        except BaseException as e:
            failures.append(e)

    cfg = UpConfig(scenario_ref=str(path), scenario=sc, out_dir=tmp_path / "run", run=run, tls_dir=certs)
    thread = threading.Thread(target=hostile, daemon=True)
    thread.start()
    try:
        summary = run_up(
            cfg, lambda c: ZenohBus(BusConfig(mode="client", connect=tuple(c), settings=operator)), router
        )
    finally:
        stop.set()
        thread.join(10.0)
    assert not failures, failures
    return summary, sent, run_sim(sc).summary


def test_hostile_process_without_tls_each_forgery_is_rejected_and_counted(tmp_path: Path) -> None:
    summary, sent, reference = hostile_up(tmp_path, None)
    assert len(sent) == 5
    comm = summary["comm"]
    # the world: the command on herder 3's key claiming herder 1, the one on herder 1's claiming 3, and a 'done'
    # it never sent (the forged pair it does not hear: it does not subscribe to the pairs)
    assert comm["rejected_reasons"] == {"identity": 2, "implausible": 1}
    # each herder: the tick 2990 and the early 'done' (and, but herder 3 on its own key, the pair claiming 1)
    assert {int(i): n for i, n in comm["rejected_by_herders"].items()} == {0: 3, 1: 3, 2: 3, 3: 2, 4: 3}
    assert_same_numbers(reference, summary, ignore=frozenset({"comm.rejected"}))


def test_hostile_process_with_mtls_and_acl_the_router_refuses_what_its_role_may_not_send(
    tmp_path: Path,
) -> None:
    certs = tmp_path / "certs"
    make_run_certs(certs, 5, run="hostile")
    summary, sent, reference = hostile_up(tmp_path, certs)
    assert len(sent) == 5
    comm = summary["comm"]
    # only the command on herder 1's own key got past the router — and the code rejected it as identity
    assert comm["rejected_reasons"] == {"identity": 1}
    assert comm["rejected_by_herders"] == {} or sum(comm["rejected_by_herders"].values()) == 0
    assert_same_numbers(reference, summary, ignore=frozenset({"comm.rejected"}))
