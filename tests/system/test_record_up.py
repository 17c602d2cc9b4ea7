"""Recording real runs: ``up --record`` equals ``sim --record``; a recorder killed mid-run leaves a readable file."""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from cic_swarm.record.mcapio import read_recording, wire_streams
from cic_swarm.transport.messages import decode
from cic_swarm.transport.zenoh_bus import free_port
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.integration.test_record_sim import FAMILIES, family
from tests.system.conftest import CLI, load_summary, run_cli, wait_for, write_short

pytestmark = pytest.mark.system


def test_up_record_equals_sim_record_and_every_message_decodes(tmp_path: Path) -> None:
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 4.0)
    up_file, sim_file = tmp_path / "up.mcap", tmp_path / "sim.mcap"
    r = run_cli(
        [
            "up",
            str(path),
            "--run",
            "rec-up",
            "--out",
            str(tmp_path / "up"),
            "--quiet",
            "--record",
            str(up_file),
        ]
    )
    assert r.returncode in (0, 1), r.stdout + r.stderr  # 4 s: the herding is not over
    r = run_cli(["sim", str(path), "--out", str(tmp_path / "sim"), "--quiet", "--record", str(sim_file)])
    assert r.returncode in (0, 1), r.stdout + r.stderr  # 4 s: the herding is not over
    topics: dict[str, str] = {}
    with open(up_file, "rb") as f:  # read back with the mcap library's own reader
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "msgpack":
                assert schema is not None and decode(message.data, run="rec-up").TYPE == schema.name
                topics[channel.topic] = schema.name
    assert {family(k): v for k, v in topics.items()} == FAMILIES
    up, sim = read_recording(up_file), read_recording(sim_file)
    assert not up.truncated and up.info["source"] == "world" and up.run == "rec-up"  # the world records it
    a, b = wire_streams(up), wire_streams(sim)
    assert sorted(a) == sorted(b)
    for key in sorted(a):  # the same messages, in the same order per channel, at the same simulated times
        assert a[key] == b[key], key
    # the report of the recording alone equals the live run's summary on every number but the timings
    r = run_cli(["report", str(up_file), "--out", str(tmp_path / "rep")])
    assert r.returncode in (0, 1), r.stdout + r.stderr
    live, rep = load_summary(tmp_path / "up"), load_summary(tmp_path / "rep")
    assert rep["mode"] == "lockstep" and rep["recording"]["truth_checked"] == 41
    assert_same_numbers(live, rep, ignore=frozenset({"recording"}))
    assert rep["comm"] == live["comm"]
    assert 0.5 * live["wall_time_s"] < rep["wall_time_s"] < live["wall_time_s"] + 5.0  # the recording's span


def test_a_recorder_killed_mid_run_leaves_a_readable_file(tmp_path: Path) -> None:
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 12.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        [
            *CLI,
            "up",
            str(path),
            "--mode",
            "realtime",
            "--run",
            "kill-rec",
            "--router-listen",
            endpoint,
            "--out",
            str(tmp_path / "up"),
            "--quiet",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out = tmp_path / "killed.mcap"
    rec = None
    try:
        router_log = tmp_path / "up" / "logs" / "router.log"
        wait_for(lambda: router_log.exists() and "listening" in router_log.read_text(), 60.0, "the router")
        rec = subprocess.Popen(
            [*CLI, "record", "--connect", endpoint, "--run", "kill-rec", "-o", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        # chunks are flushed every second: wait until a few have reached the file, then kill -9
        wait_for(lambda: out.exists() and out.stat().st_size > 60_000, 90.0, "recorded chunks", step=0.1)
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        got = read_recording(out)
        assert got.truncated and got.run == "kill-rec"
        assert len(got.wire) > 100
        types = {w.type for w in got.wire}
        assert {"tick", "info", "cmd", "herder_status"} <= types
        for w in got.wire:
            decode(w.payload, run="kill-rec")  # every message up to the last chunk is whole
        r = run_cli(["report", str(out), "--out", str(tmp_path / "rep")])
        # refused, whichever it heard first: a realtime start, or (joining late) no start or no scenario
        assert r.returncode == 2, r.stderr
        assert any(why in r.stderr for why in ("a realtime run steps", "no start", "no scenario")), r.stderr
    finally:
        for p in (rec, up):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
