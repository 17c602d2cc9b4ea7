"""The recording file: MCAP written with zstd chunks, read back whole — and up to its last chunk after a crash."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cic_swarm.errors import ConfigError
from cic_swarm.record.derive import ellipse_axes
from cic_swarm.record.mcapio import RecordingWriter, read_recording, sim_time_s, wire_schema
from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.transport.messages import MESSAGE_TYPES, Stop, Tick


def _tick(k: int) -> Tick:
    z = np.zeros((2, 2))
    return Tick(run="r", k=k, t=k * 0.01, x=z + k, u=np.zeros((1, 2)), x_ref=z, xdot_ref=z)


def _write(path: Path, n: int, clock: VirtualClock, *, close: bool = True) -> RecordingWriter:
    w = RecordingWriter(
        path, clock.now, {"run": "r", "source": "test"}, flush_every_s=1.0, chunk_bytes=1 << 20
    )
    for k in range(n):
        clock.advance(0.125)  # a flush (a chunk written) after every 8th message
        w.write_wire("cic/@v1/r/world/tick", _tick(k).encode(), "tick", k * 1000, k * 10)
    if close:
        w.close()
    return w


def test_round_trip_with_the_mcap_reader(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, 25, VirtualClock())
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        msgs = list(reader.iter_messages())
    assert len(msgs) == 25
    schema, channel, m = msgs[3]
    assert channel.topic == "cic/@v1/r/world/tick" and channel.message_encoding == "msgpack"
    assert schema is not None and schema.name == "tick" and schema.encoding == "jsonschema"
    assert (m.log_time, m.publish_time, m.sequence) == (3000, 30, 3)
    rec = read_recording(path)
    assert not rec.truncated and rec.info["run"] == "r" and len(rec.wire) == 25
    assert rec.wire[7].payload == _tick(7).encode()


def test_a_killed_writer_leaves_every_flushed_chunk_readable(tmp_path: Path) -> None:
    path = tmp_path / "b.mcap"
    w = _write(path, 25, VirtualClock(), close=False)  # never finished: no summary, no footer
    w._file.flush()  # what the OS has when the process dies (the writer flushes after each chunk)
    data = path.read_bytes()
    # as it stands: 3 chunks of 8 flushed, the 25th message still in memory
    p = tmp_path / "cut.mcap"
    p.write_bytes(data)
    rec = read_recording(p)
    assert rec.truncated and rec.info["run"] == "r"
    assert [r.payload for r in rec.wire] == [_tick(k).encode() for k in range(24)]
    # cut anywhere (a kill in the middle of a write): every complete chunk before the cut, nothing else
    seen = set()
    for cut in range(len(data) - 1, len(data) // 3, -23):
        p.write_bytes(data[:cut])
        rec = read_recording(p)
        n = len(rec.wire)
        assert rec.truncated and n % 8 == 0, cut
        assert [r.payload for r in rec.wire] == [_tick(k).encode() for k in range(n)]
        seen.add(n)
    assert seen == {0, 8, 16, 24}


def test_not_a_recording_is_a_config_error(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    with pytest.raises(ConfigError, match="not an MCAP recording"):
        read_recording(p)
    with pytest.raises(ConfigError, match="no such recording"):
        read_recording(tmp_path / "missing.mcap")
    with pytest.raises(ConfigError, match="is a directory"):
        RecordingWriter(tmp_path, VirtualClock().now, {})


@pytest.mark.parametrize("type_name", sorted(MESSAGE_TYPES))
def test_every_wire_schema_is_a_json_schema_of_its_fields(type_name: str) -> None:
    doc = json.loads(wire_schema(type_name))
    cls = MESSAGE_TYPES[type_name]
    assert doc["title"] == type_name
    assert set(doc["required"]) == {"v", "type", "run"} | {leaf.key for leaf in cls.LEAVES}


def test_publish_time_is_the_message_own_simulated_time() -> None:
    assert sim_time_s(_tick(250), 0.01) == pytest.approx(2.5)
    assert sim_time_s(Stop(run="r", reason="x"), 0.01) is None


def test_ellipse_axes_are_the_eigen_decomposition() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 2, 2))
    C = A @ A.transpose(0, 2, 1)
    major, minor, angle = ellipse_axes(C)
    lam = np.linalg.eigvalsh(C)
    np.testing.assert_allclose(major, np.sqrt(lam[:, 1]), rtol=1e-12)
    np.testing.assert_allclose(minor, np.sqrt(lam[:, 0]), rtol=1e-9, atol=1e-12)
    v = np.stack([np.cos(angle), np.sin(angle)], axis=1)  # the major axis is an eigenvector of the largest
    np.testing.assert_allclose(np.einsum("ni,nij->nj", v, C), lam[:, 1:] * v, atol=1e-12)
