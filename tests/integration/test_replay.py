"""``replay`` into a fresh router on loopback, seen by ``record``: the same messages as the recording played."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cic_swarm.errors import ConfigError
from cic_swarm.record.mcapio import NS, read_recording, wire_streams
from cic_swarm.record.replay import ReplayConfig, replay, rerun
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import decode
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint
from tests.integration.test_record_sim import sim_record


def test_replay_under_a_new_run_is_recorded_as_the_original(tmp_path: Path) -> None:
    original = sim_record(tmp_path, "paper-cic-5x5-inverse", 3.0)
    endpoint = loopback_endpoint()
    seen = tmp_path / "seen.mcap"
    with ZenohBus(BusConfig(mode="router", listen=(endpoint,))) as router:
        rec = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cic_swarm.cli",
                "record",
                "--connect",
                endpoint,
                "--run",
                "again",
                "-o",
                str(seen),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            missing = router.wait_roster({Keys("again").monitor_token("record")}, 60.0)
            assert not missing, "the recorder did not come up"
            with ZenohBus(BusConfig(mode="client", connect=(endpoint,))) as bus:
                stats = replay(bus, ReplayConfig(original, speed=4.0, run="again"))
            out, _ = rec.communicate(timeout=30)  # it stops by itself after the replayed ctl/stop
            assert rec.returncode == 0, out
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(5)
    a, b = read_recording(original), read_recording(seen)
    assert stats.published == len(a.wire) - 1 and stats.skipped == 0  # all but the scenario (a query's reply)
    assert b.run == "again" and all(w.key.startswith("cic/@v1/again/") for w in b.wire)
    assert wire_streams(b) == wire_streams(a)  # every message, in order per channel, at its simulated time
    span_a = (a.wire[-1].log_ns - a.wire[0].log_ns) / NS
    span_b = (max(w.log_ns for w in b.wire) - min(w.log_ns for w in b.wire)) / NS
    assert span_a == pytest.approx(3.0)
    assert 0.6 < span_b < 3.0  # played on the recorded clock at 4× (3 s of simulated time, ~0.75 s)
    assert 0.7 < stats.duration_s < 2.0


def test_rerun_changes_the_run_id_and_nothing_else(tmp_path: Path) -> None:
    rec = read_recording(sim_record(tmp_path, "paper-cic-5x5-inverse", 0.5))
    for w in rec.wire:
        again = rerun(w.payload, "other")
        assert decode(again, run="other") == decode(w.payload, run="sim").__class__.trusted(
            **{**decode(w.payload, run="sim").__dict__, "run": "other"}
        )
        assert rerun(again, "sim") == w.payload  # byte for byte
    with pytest.raises(ConfigError, match="speed"):
        ReplayConfig(tmp_path, speed=0.0)
