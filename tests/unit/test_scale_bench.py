"""``cic-swarm bench scale``: the growth fit, one tiny grid in sim, its table and figure."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest
from rich.console import Console

from cic_swarm.bench.runtime import cic_ring_scenario
from cic_swarm.bench.scale import growth_exponent, info_bytes, run_scale_bench
from cic_swarm.scenario import loads_scenario


def test_growth_exponent_recovers_a_power_law() -> None:
    x = [10.0, 20.0, 40.0, 80.0]
    assert growth_exponent(x, [3.0 * v**2.5 for v in x]) == pytest.approx(2.5)
    assert math.isnan(growth_exponent([5.0, 5.0], [1.0, 2.0]))


def test_info_bytes_grow_as_the_upper_triangles() -> None:
    small = info_bytes(loads_scenario(cic_ring_scenario(3, 1.0, 2), "a"))  # d = 10
    large = info_bytes(loads_scenario(cic_ring_scenario(3, 1.0, 7), "b"))  # d = 20
    # two upper triangles and two vectors of float64: d(d+1) + 2d numbers, plus a fixed envelope
    assert large - small == 8 * ((20 * 21 + 40) - (10 * 11 + 20))


def test_a_tiny_grid_runs_and_draws(tmp_path: Path) -> None:
    out = run_scale_bench(
        (2, 3),
        (1, 2),
        0.3,
        console=Console(file=io.StringIO()),
        figure=tmp_path / "s.png",
        json_path=tmp_path / "s.json",
    )
    rows = out["rows"]
    assert [(r["herders"], r["evaders"], r["d"]) for r in rows] == [
        (2, 1, 6),
        (2, 2, 8),
        (3, 1, 8),
        (3, 2, 10),
    ]
    for r in rows:
        assert r["predict_ms"] > 0 and r["ic_ms"] > 0 and r["steps_ms"] > 0 and r["fuse_ms"] > 0
        assert r["messages_per_sim_s"] > 0
        assert r["lockstep_rtf"] is None
    assert set(out["fits"]) == {"predict_vs_d", "ic_vs_d", "steps_vs_d", "fuse_vs_d", "team_cpu_vs_N"}
    assert (tmp_path / "s.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "s.json").read_text())["rows"][0]["d"] == 6
