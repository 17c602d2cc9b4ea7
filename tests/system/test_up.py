"""`cic-swarm up` in real processes over Zenoh on loopback: reproduces sim, survives a killed herder, SIGINT."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.system.conftest import CLI, children_of, load_summary, pid_alive, run_cli, wait_for, write_short

pytestmark = pytest.mark.system


def test_up_default_cic_5x5_reproduces_sim(tmp_path: Path) -> None:
    """The embedded default, whole (30 s): every summary number equals the in-process reference run."""
    out = tmp_path / "up"
    r = run_cli(["up", "--out", str(out), "--quiet"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS" in r.stdout
    s = load_summary(out)
    assert s["scenario"] == "paper-cic-5x5-inverse" and s["mode"] == "lockstep"
    assert s["comm"]["rejected"] == 0 and s["runtime"]["missed_commands"] == 0
    assert_same_numbers(run_sim(load_scenario("paper-cic-5x5-inverse")).summary, s)
    ts = np.load(out / "timeseries.npz")
    assert ts["est_rmse_evaders"].shape == (301,)  # one sample per round (10 Hz)


def test_up_ic_only_and_three_herders_reproduce_sim(tmp_path: Path) -> None:
    for name, duration in (("paper-5x5-inverse", 20.0), ("paper-3x3-heterogeneous", 8.0)):
        path = write_short(tmp_path, name, duration)
        out = tmp_path / name
        r = run_cli(["up", str(path), "--out", str(out), "--quiet"])
        assert r.returncode in (0, 1), r.stdout + r.stderr
        s = load_summary(out)
        assert s["herders"] == load_scenario(path).N
        assert_same_numbers(run_sim(load_scenario(path)).summary, s)


def test_killed_herder_leaves_and_the_run_completes(tmp_path: Path) -> None:
    from cic_swarm.supervisor import UpConfig, run_up
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

    path = write_short(tmp_path, "paper-cic-5x5-inverse", 8.0)
    sc = load_scenario(path)
    cfg = UpConfig(scenario_ref=str(path), scenario=sc, out_dir=tmp_path / "kill", kill_herder_at_s=(2, 2.0))
    summary = run_up(cfg, lambda c: ZenohBus(BusConfig(mode="client", connect=tuple(c))), loopback_endpoint())
    assert summary["sim_time_s"] == pytest.approx(8.0)
    assert "processes_cpu_s" not in summary["runtime"]  # a process ended between start and end: not measured
    lost = [e for e in summary["events"] if e["event"] == "herder_lost"]
    assert [e["herder"] for e in lost] == [2]
    t_lost = lost[0]["t"]
    assert 2.0 <= t_lost <= 2.0 + 4.0  # within about one lease (2.5 s) of the kill
    ts = np.load(tmp_path / "kill" / "timeseries.npz")
    k = round(t_lost / sc.dt_s)
    np.testing.assert_array_equal(
        ts["u"][k:, 2], np.repeat(ts["u"][k : k + 1, 2], ts["u"].shape[0] - k, axis=0)
    )
    # (a SIGKILLed process closes its sockets, so Zenoh usually notices at once, before any command is missed;
    # a frozen one is noticed after one lease — tests/integration/test_zenoh_bus.py measures that)
    # the survivors went on estimating: their RMSE stays finite and below the noise level
    assert np.isfinite(ts["est_rmse_evaders"][-1]) and ts["est_rmse_evaders"][-1] < 0.2646


def test_sigint_stops_every_child_within_3_s(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [*CLI, "up", "--out", str(tmp_path / "int"), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for(lambda: len(children_of(proc.pid)) >= 7, 60.0, "router, world and 5 agents")
        kids = children_of(proc.pid)
        wait_for(lambda: (tmp_path / "int" / "logs" / "world.log").exists(), 30.0, "the world's log")
        time.sleep(0.5)  # let the run get going (not a wait for a condition: the interrupt may come any time)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(10.0)
        elapsed = time.monotonic() - t0
        assert code == 130, proc.stderr.read().decode() if proc.stderr else ""
        assert elapsed < 5.0  # 2 s of grace, then SIGKILL: under 3 s idle (and loaded, load ≈ 4); a margin
        wait_for(lambda: not any(pid_alive(p) for p in kids), 1.0, "children to be gone")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_realtime_mode_runs_on_the_wall_clock(tmp_path: Path) -> None:
    """Realtime smoke test on the wall clock: the run completes, not faster than the clock, and reports its
    runtime figures. Generous bounds only — a loaded machine misses rounds and commands; the realtime
    protocol itself is tested on virtual time (tests/component/test_realtime_virtual.py) and its timing is
    the benchmark's (`cic-swarm bench runtime`)."""
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 5.0)
    out = tmp_path / "rt"
    r = run_cli(["up", str(path), "--mode", "realtime", "--out", str(out), "--quiet"])
    assert r.returncode in (0, 1), r.stdout + r.stderr
    s = load_summary(out)
    assert s["mode"] == "realtime"
    assert s["wall_time_s"] >= 0.9 * s["sim_time_s"]  # it did not run faster than the clock
    assert s["estimation"]["rounds_recorded_fraction"] > 0.5
    assert s["estimation"]["rmse_evaders_m"] < 1.0
    for key in ("command_latency_ms_p99", "tick_lateness_ms_p99", "missed_commands", "missed_rounds"):
        assert s["runtime"][key] is not None
    # structure, not timing: commands travel as plans (one per herder and round, plus round 0's sent ahead),
    # so the world publishes ticks at round ticks only — far fewer messages than a tick and N commands per step
    steps, n = round(s["sim_time_s"] / 0.01), s["herders"]
    assert s["comm"]["messages"] < 0.5 * (steps + 1) * (1 + n), s["comm"]


def test_missing_herder_is_named_after_the_roster_deadline(tmp_path: Path) -> None:
    from cic_swarm.errors import RunError
    from cic_swarm.supervisor import UpConfig, run_up
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

    path = write_short(tmp_path, "paper-cic-5x5-inverse", 2.0)
    cfg = UpConfig(
        scenario_ref=str(path),
        scenario=load_scenario(path),
        out_dir=tmp_path / "missing",
        roster_timeout_s=15.0,  # long enough for five processes to start on a loaded machine
        skip_herders=(3,),
    )
    t0 = time.monotonic()
    with pytest.raises(RunError, match=r"missing from the roster after 15 s: herder/3 \("):
        run_up(cfg, lambda c: ZenohBus(BusConfig(mode="client", connect=tuple(c))), loopback_endpoint())
    assert time.monotonic() - t0 < 60.0


def test_monitoring_commands_on_a_live_run(tmp_path: Path) -> None:
    """`cic-swarm list`, `echo` and `hz` against a live run, as a researcher would watch it."""
    import json
    import re

    out = tmp_path / "mon"
    proc = subprocess.Popen(
        [*CLI, "up", "paper-3x3-heterogeneous", "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        router_log = out / "logs" / "router.log"
        wait_for(lambda: router_log.exists() and "tcp/127.0.0.1:" in router_log.read_text(), 60.0, "router")
        endpoint = re.search(r"tcp/127\.0\.0\.1:\d+", router_log.read_text()).group(0)  # type: ignore[union-attr]
        listing: dict[str, str] = {}

        def listed() -> bool:  # the roster shows every herder reporting (the run is going)
            r = run_cli(["list", "--connect", endpoint, "--for", "1.0"], timeout=60)
            listing["out"] = r.stdout
            return r.returncode == 0 and r.stdout.count("k=") >= 3 and "running" in r.stdout

        wait_for(listed, 60.0, "a roster with 3 reporting herders and a running world", step=0.2)
        assert "world" in listing["out"]
        run_id = re.search(r"run-[0-9a-f]{8}", listing["out"]).group(0)  # type: ignore[union-attr]
        r = run_cli(["list", "--connect", endpoint, "--for", "1.0", "--json"], timeout=60)
        rows = [row for row in json.loads(r.stdout) if row["run"] == run_id]
        assert r.returncode == 0 and [(row["role"], row["id"]) for row in rows] == [
            ("world", None),
            ("herder", 0),
            ("herder", 1),
            ("herder", 2),
        ]
        r = run_cli(
            [
                "echo",
                f"cic/@v1/{run_id}/herder/0/cmd",
                "--connect",
                endpoint,
                "--count",
                "3",
                "--timeout",
                "20",
            ],
            timeout=60,
        )
        lines = [json.loads(line) for line in r.stdout.splitlines() if line.strip()]
        assert len(lines) == 3 and all(m["type"] == "cmd" and len(m["udot"]) == 2 for m in lines)
        r = run_cli(
            ["hz", f"cic/@v1/{run_id}/world/tick", "--connect", endpoint, "--duration", "2.5"], timeout=60
        )
        rates = [float(m.group(1)) for m in re.finditer(r"([\d.]+) msg/s", r.stdout)]
        assert rates and max(rates) > 5.0  # lockstep ticks at hundreds per second on an idle machine
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_up_with_a_chosen_run_id_and_router_endpoint_says_both_on_one_line(tmp_path: Path) -> None:
    """So the README's monitoring commands (`list/echo/hz --connect ENDPOINT`, keys of run RUN) work on `up`."""
    from cic_swarm.transport.zenoh_bus import free_port

    path = write_short(tmp_path, "paper-3x3-heterogeneous", 2.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "named"
    r = run_cli(
        ["up", str(path), "--run", "demo-sys", "--router-listen", endpoint, "--out", str(out), "--quiet"]
    )
    assert r.returncode in (0, 1), r.stdout + r.stderr
    assert f"run demo-sys router {endpoint}\n" in r.stderr
    assert endpoint in (out / "logs" / "router.log").read_text()
    assert load_summary(out)["sim_time_s"] == pytest.approx(2.0)
