"""``sim --record``: the in-process run written to MCAP — every wire message as a Zenoh run sends it, and the
derived Foxglove channels."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader
from typer.testing import CliRunner

from cic_swarm.cli import app
from cic_swarm.record.mcapio import read_recording, wire_streams
from cic_swarm.transport.messages import decode
from tests.component.test_lockstep_memory import short

runner = CliRunner()

FAMILIES = {
    "world/tick": "tick",
    "world/truth": "tick",
    "world/status": "world_status",
    "world/roster": "roster",
    "world/scenario": "scenario",
    "ctl/start": "start",
    "ctl/stop": "stop",
    "herder/*/meas": "meas",
    "herder/*/info": "info",
    "herder/*/cmd": "cmd",
    "herder/*/status": "herder_status",
}


def family(key: str) -> str:
    parts = key.split("/")[3:]
    if parts[0] == "herder":
        parts[1] = "*"
    return "/".join(parts)


def sim_record(tmp_path: Path, name: str, duration: float, tag: str = "a") -> Path:
    scen = tmp_path / f"{name}.toml"
    scen.write_text(short(name, duration))
    path = tmp_path / f"{tag}.mcap"
    r = runner.invoke(app, ["sim", str(scen), "--out", str(tmp_path / tag), "--quiet", "--record", str(path)])
    assert r.exit_code in (0, 1), r.output
    assert f"recorded {path}" in r.output.replace("\n", "")
    return path


def test_sim_record_has_a_channel_per_key_and_every_message_decodes(tmp_path: Path) -> None:
    path = sim_record(tmp_path, "paper-cic-5x5-inverse", 2.0)
    wire: dict[str, str] = {}
    derived: dict[str, tuple[str, str]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None
            if channel.message_encoding == "msgpack":
                wire[channel.topic] = schema.name
                assert decode(message.data, run="sim").TYPE == schema.name  # every message decodes
                assert channel.topic.startswith("cic/@v1/sim/")
            else:
                derived[channel.topic] = (schema.name, channel.message_encoding)
                if channel.message_encoding == "json":
                    doc = json.loads(message.data)
                    assert 0.0 <= doc["t"] <= 2.0
    assert {family(k): v for k, v in wire.items()} == FAMILIES
    assert len([k for k in wire if k.endswith("/info")]) == 5
    assert derived == {
        "/scene": ("foxglove.SceneUpdate", "protobuf"),
        "/scene/estimates": ("foxglove.SceneUpdate", "protobuf"),
        "/metrics/error": ("cic_swarm.EvaderError", "json"),
        "/metrics/estimation": ("cic_swarm.EstimationRMSE", "json"),
        "/metrics/nees": ("cic_swarm.NEES", "json"),
    }


def test_sim_records_are_reproducible_and_logged_on_simulated_time(tmp_path: Path) -> None:
    a = read_recording(sim_record(tmp_path, "paper-5x5-inverse", 1.0, "a"))
    b = read_recording(sim_record(tmp_path, "paper-5x5-inverse", 1.0, "b"))
    assert wire_streams(a) == wire_streams(b)
    ticks = [w for w in a.wire if w.key.endswith("world/tick")]
    assert len(ticks) == 101  # perfect information: a tick every step
    assert [w.log_ns for w in ticks] == [w.publish_ns for w in ticks] == [round(k * 1e7) for k in range(101)]
    logs = [w.log_ns for w in a.wire]
    assert logs == sorted(logs)


def test_report_of_a_sim_recording_equals_the_sim_run(tmp_path: Path) -> None:
    """Every number of summary.json and timeseries.npz, from the recording alone (the wall time aside)."""
    import numpy as np

    from tests.component.test_lockstep_memory import assert_same_numbers

    path = sim_record(tmp_path, "paper-cic-5x5-inverse", 3.0)
    r = runner.invoke(app, ["report", str(path), "--out", str(tmp_path / "rep")])
    assert r.exit_code in (0, 1), r.output
    live = json.loads((tmp_path / "a" / "summary.json").read_text())
    rep = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert rep["recording"]["truth_checked"] == 31 and not rep["recording"]["truncated"]
    assert rep["mode"] == "sim" and rep["wall_time_s"] == live["wall_time_s"]
    assert_same_numbers(live, rep, ignore=frozenset({"recording"}))
    assert rep["comm"] == live["comm"] and rep["estimation"] == live["estimation"]
    a, b = np.load(tmp_path / "a" / "timeseries.npz"), np.load(tmp_path / "rep" / "timeseries.npz")
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert {p.name for p in (tmp_path / "rep").glob("*.png")} == {
        "trajectories.png",
        "errors.png",
        "estimation.png",
    }


def test_report_refuses_what_it_cannot_reproduce(tmp_path: Path) -> None:
    from cic_swarm.record.mcapio import RecordingWriter
    from cic_swarm.runtime.clock import VirtualClock

    empty = tmp_path / "empty.mcap"
    RecordingWriter(empty, VirtualClock().now, {"run": "x"}).close()
    r = runner.invoke(app, ["report", str(empty), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 2 and "no scenario in the recording" in r.output
    path = sim_record(tmp_path, "paper-5x5-inverse", 3.0)  # a chunk per simulated second
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    r = runner.invoke(app, ["report", str(cut), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 2 and "ends before the run does" in r.output.replace("\n", " ")


def test_the_live_recorder_writes_at_once_and_derives_after_the_run_the_same_file(tmp_path: Path) -> None:
    """``cic-swarm record`` beside a live run writes each sample as sent and decodes and derives only at the
    end: the same wire and derived messages as decoding each sample as it comes, and what does not decode
    is still recorded (on its key's channel) and counted."""
    import time

    from cic_swarm.record.mcapio import RecordingWriter
    from cic_swarm.record.recorder import Tap

    rec = read_recording(sim_record(tmp_path, "paper-cic-5x5-inverse", 3.0), derived=True)
    forged = rec.wire[40]
    files = []
    for how in ("at once", "later"):
        path = tmp_path / f"{how}.mcap"
        writer = RecordingWriter(path, time.monotonic, {"run": rec.run})
        tap = Tap(writer, rec.run)
        for i, w in enumerate(rec.wire):
            if how == "at once":
                tap.sample(w.key, w.payload, w.log_ns)
            else:
                tap.sample_later(w.key, w.payload, w.log_ns)
                if w.type == "scenario":
                    assert tap.scenario is not None  # known at once: the publish times need its dt
                elif i < 100:  # written at once, not decoded yet
                    assert tap.undecodable == 0 and writer.messages == i + 1 + (i > 40)
            if i == 40:  # a v2 map on a v1 key
                (tap.sample if how == "at once" else tap.sample_later)(forged.key, b"\x81\xa1v\x02", w.log_ns)
        tap.finish()
        writer.close()
        files.append(read_recording(path, derived=True))
        assert tap.undecodable == 1
    now, later = files
    assert [(w.key, w.payload, w.publish_ns) for w in later.wire] == [
        (w.key, w.payload, w.publish_ns) for w in now.wire
    ]
    assert [w.type for w in later.wire if w.payload == b"\x81\xa1v\x02"] == [forged.type]  # its key's
    assert len(now.derived) > 100
    assert [(d.topic, d.data, d.log_ns) for d in later.derived] == [
        (d.topic, d.data, d.log_ns) for d in now.derived
    ]
