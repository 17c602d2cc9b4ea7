"""``sweep``: 4 seeds × 2 values on a local process pool and on a Dask LocalCluster give the same table; an
interrupted sweep resumes where it stopped; the CLI writes the table, the summary and the figure."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cic_swarm.cli import app
from cic_swarm.sweep import SweepConfig, read_runs, run_sweep
from tests.component.test_lockstep_memory import short

TIMING = ("wall_time_s",)


def _config(out: Path, **kw: Any) -> SweepConfig:
    return SweepConfig(
        "paper-cic-5x5-inverse",
        (0, 1, 2, 3),
        {"estimation.R": [0.03, 0.12]},
        out,
        scenario_toml=short("paper-cic-5x5-inverse", 1.0),
        **kw,
    )


def _table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return sorted(
        ({k: v for k, v in r.items() if k not in TIMING} for r in rows),
        key=lambda r: (r["estimation.R"], r["seed"]),
    )


def test_local_pool_and_dask_cluster_give_the_same_table(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    local = run_sweep(_config(tmp_path / "local", workers=2))
    assert local.ran == 8 and local.skipped == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        dask = run_sweep(_config(tmp_path / "dask", scheduler=cluster.scheduler_address))
    assert dask.ran == 8
    assert _table(read_runs(tmp_path / "local")) == _table(read_runs(tmp_path / "dask")) == _table(local.rows)
    rows = _table(local.rows)
    assert all(r["error"] is None for r in rows)
    # paired design: a seed's initial conditions are the same for both values; the noise level changes the RMSE
    by_seed = {s: [r for r in rows if r["seed"] == s] for s in range(4)}
    assert all(
        a["min_herder_evader_distance_m"] == b["min_herder_evader_distance_m"] for a, b in by_seed.values()
    )
    assert len({r["rmse_evaders_m"] for r in rows}) == 8


def test_an_interrupted_sweep_resumes(tmp_path: Path) -> None:
    seen: list[dict[str, Any]] = []

    def stop_after_three(row: dict[str, Any]) -> None:
        seen.append(row)
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_config(tmp_path / "s", workers=2), on_row=stop_after_three)
    kept = read_runs(tmp_path / "s")
    assert len(kept) == 3  # the finished runs are saved when interrupted
    again = run_sweep(_config(tmp_path / "s", workers=2))
    assert (again.skipped, again.ran) == (3, 5)
    full = run_sweep(_config(tmp_path / "fresh", workers=2))
    assert _table(again.rows) == _table(full.rows)


def test_sweep_cli_writes_table_summary_and_figure(tmp_path: Path) -> None:
    scen = tmp_path / "s.toml"
    scen.write_text(short("paper-cic-5x5-inverse", 1.0))
    out = tmp_path / "out"
    args = [
        "sweep",
        str(scen),
        "--seeds",
        "0-1",
        "--set",
        "estimation.R=0.03,0.12",
        "--workers",
        "2",
        "--out",
        str(out),
        "-q",
    ]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "estimation.R=0.03" in r.output and "(4 run, 0 kept)" in r.output
    doc = json.loads((out / "sweep.json").read_text())
    assert [c["params"] for c in doc["combinations"]] == [{"estimation.R": 0.03}, {"estimation.R": 0.12}]
    assert all(c["runs"] == 2 for c in doc["combinations"])
    assert {p.name for p in out.iterdir()} >= {"runs.parquet", "runs.csv", "sweep.json", "sweep.png"}
    r = CliRunner().invoke(app, args)
    assert "(0 run, 4 kept)" in r.output
    r = CliRunner().invoke(app, [*args[:5], "estimation.nope=1", *args[6:]])
    assert r.exit_code == 2 and "nope" in r.output
