"""The local-estimation experiment (``cic-swarm bench local``, docs/scaling.md §4): its ``full`` scope is the
in-process ``sim`` round for round; its ``local`` scope estimates smaller sub-states and sends fewer bytes on
a ring where not every herder is within reach; runs are repeatable; the table has its columns."""

from __future__ import annotations

import io

import numpy as np
import pytest
from rich.console import Console

from cic_swarm.bench.local import LOCAL_COLUMNS, LocalExperiment, ring_scenario, run_local_bench
from cic_swarm.bench.runtime import cic_ring_scenario
from cic_swarm.errors import ConfigError
from cic_swarm.scenario import loads_scenario
from cic_swarm.sim import run_sim


def _fake_cpu() -> float:
    """A CPU clock that never moves: the figures then depend on nothing but the seed."""
    return 0.0


def test_the_full_scope_is_the_sim_round_for_round() -> None:
    sc = ring_scenario(6, 4, 1.0, seed=3)
    sim = run_sim(ring_scenario(6, 4, 1.0, seed=3))
    exp = LocalExperiment(sc, "full", cpu=_fake_cpu)
    out = exp.run()
    series = sim.timeseries()
    rounds = out["rounds"]
    np.testing.assert_allclose(
        np.array(exp.tally.rmse), series["est_rmse_evaders_per_herder"][:rounds], atol=1e-12
    )
    np.testing.assert_allclose(np.array(exp.tally.nees), series["nees"][:rounds], rtol=1e-10)
    assert out["final_error_max_m"] == pytest.approx(sim.summary["final_error_max_m"], abs=1e-12)
    assert out["d_mean"] == out["d_full"] == 20
    assert out["model_error_mps"] == 0.0  # every herder is known: the evader model is the plant's


def test_local_scope_estimates_less_sends_less_and_repeats_itself() -> None:
    runs = [LocalExperiment(ring_scenario(8, 4, 1.0, seed=1), "local", cpu=_fake_cpu).run() for _ in range(2)]
    full = LocalExperiment(ring_scenario(8, 4, 1.0, seed=1), "full", cpu=_fake_cpu).run()
    assert runs[0] == runs[1]  # seeded: the same figures, to the last bit
    local = runs[0]
    assert local["d_mean"] < full["d_full"] == 24  # the far side of the ring is out of reach
    assert local["evaders_known_min"] == 4  # (every evader is within d_m of every herder on this ring)
    assert local["wire_kib_per_round"] < full["wire_kib_per_round"]
    assert local["model_error_mps"] > 0.0 == full["model_error_mps"]  # the absent herders' push is missing
    # the estimate is still useful: after four rounds below the measurement noise (√R ≈ 0.26 m)
    assert local["rmse_after_round"]["4"] < 0.26 and local["anees"] <= local["anees_upper_95"]


def test_bench_local_prints_the_table_with_its_columns() -> None:
    buf = io.StringIO()
    console = Console(file=buf, width=400, force_terminal=False)
    rows = run_local_bench(((6, 4),), 0.5, (0,), console)
    text = buf.getvalue()
    assert [r["scope"] for r in rows] == ["full", "local"]
    for col in LOCAL_COLUMNS:
        assert col in text, col
    assert "6×4" in text


def test_an_unknown_scope_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"scope must be one of \('full', 'local'\), got 'global'"):
        LocalExperiment(ring_scenario(2, 2, 0.5, seed=0), "global")


def test_a_herder_that_knows_no_evader_has_no_evader_error_and_stands_still() -> None:
    """Sensing radius 0.5 m on a ring of radius 4 m: nobody ever knows an evader — no RMSE (None, not 0),
    and IC on no evader commands nothing."""
    text = cic_ring_scenario(4, 0.5, 3).replace("[estimation]\n", "[estimation]\nsensing_radius_m = 0.5\n")
    sc = loads_scenario(text, "blind.toml")
    exp = LocalExperiment(sc, "local", cpu=_fake_cpu)
    out = exp.run()
    assert out["evaders_known_min"] == 0 and out["evader_coverage"] == 0.0
    assert out["rmse_steady_m"] is None and out["rmse_after_round"] == {"1": None, "2": None, "4": None}
    np.testing.assert_array_equal(exp.plant.u, sc.u0())  # u̇ = 0 throughout
