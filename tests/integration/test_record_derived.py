"""The derived channels of a recording: Foxglove's SceneUpdate (decoded with protobuf from the schema the file
carries, as Foxglove does) and the JSON plot channels, checked against the run's own numbers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from cic_swarm.record.derive import SCENE_SCHEMA
from cic_swarm.record.mcapio import read_recording
from tests.integration.test_record_sim import sim_record


def scene_class() -> Any:
    fds = descriptor_pb2.FileDescriptorSet.FromString(SCENE_SCHEMA.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    tmp = tmp_path_factory.mktemp("derived")
    path = sim_record(tmp, "paper-cic-5x5-inverse", 3.0)
    return read_recording(path, derived=True), tmp / "a"


def test_scene_updates_decode_and_show_the_truth(recorded: tuple[Any, Path]) -> None:
    rec, run_dir = recorded
    Scene = scene_class()
    scenes = [Scene.FromString(d.data) for d in rec.derived if d.topic == "/scene"]
    assert len(scenes) == 1 + 31  # the reference paths once, then 10 Hz of simulated time
    last = {e.id: e for e in scenes[-1].entities}
    assert set(last) == {"evaders", "herders", "targets", "trails"}
    ts = np.load(run_dir / "timeseries.npz")
    got = np.array([[s.pose.position.x, s.pose.position.y] for s in last["evaders"].spheres])
    np.testing.assert_array_equal(got, ts["x"][-1])
    got = np.array([[s.pose.position.x, s.pose.position.y] for s in last["herders"].spheres])
    np.testing.assert_array_equal(got, ts["u"][-1])
    assert last["evaders"].frame_id == "world" and last["evaders"].timestamp.seconds == 3
    assert len(last["trails"].lines) == 10  # one per evader and herder


def test_estimate_ellipses_per_herder_and_round(recorded: tuple[Any, Path]) -> None:
    rec, _ = recorded
    Scene = scene_class()
    ests = [Scene.FromString(d.data) for d in rec.derived if d.topic == "/scene/estimates"]
    assert len(ests) == 5 * 31  # every herder's pair of every round
    ids = {e.id for s in ests for e in s.entities}
    assert ids == {f"estimate/herder-{i}" for i in range(5)}
    e = ests[-1].entities[0]
    ellipses, dots = e.spheres[:10], e.spheres[10:]
    assert len(dots) == 10 and all(s.size.x >= s.size.y > 0 and s.color.a < 1 for s in ellipses)
    # by the end every herder has fused measurements: its 2-σ ellipses are centimetres, not the 3 m prior
    assert max(s.size.x for s in ellipses) < 1.0


def test_plot_channels_equal_the_run_numbers(recorded: tuple[Any, Path]) -> None:
    rec, run_dir = recorded
    ts = np.load(run_dir / "timeseries.npz")
    summary = json.loads((run_dir / "summary.json").read_text())

    def docs(topic: str) -> list[dict[str, Any]]:
        return [json.loads(d.data) for d in rec.derived if d.topic == topic]

    est = docs("/metrics/estimation")
    assert [d["t"] for d in est] == pytest.approx(ts["est_t"].tolist())
    np.testing.assert_allclose([d["rmse_evaders_mean"] for d in est], ts["est_rmse_evaders"], rtol=1e-12)
    np.testing.assert_allclose(
        [d["rmse_herders"] for d in est], ts["est_rmse_herders_per_herder"], rtol=1e-12
    )
    nees = docs("/metrics/nees")
    np.testing.assert_allclose([d["nees"] for d in nees[1:]], ts["nees"][1:], rtol=1e-12)
    assert nees[-1]["lower_95"] < 20 < nees[-1]["upper_95"] and nees[-1]["dof"] == 20
    err = docs("/metrics/error")
    assert err[-1]["t"] == 3.0 and err[-1]["max"] == pytest.approx(summary["final_error_max_m"], rel=1e-12)
