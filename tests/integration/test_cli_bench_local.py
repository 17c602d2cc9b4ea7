"""`cic-swarm bench local` through Typer's CliRunner: a short seeded run prints the table (and writes its
JSON); a malformed --rings is bad input (exit 2, one line naming the option)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from cic_swarm.cli import app

runner = CliRunner()


def test_bench_local_runs_both_scopes_and_writes_the_rows(tmp_path: Path) -> None:
    out = tmp_path / "local.json"
    args = ["bench", "local", "--rings", "4x3", "--duration", "0.3", "--seeds", "2", "--json", str(out)]
    r = runner.invoke(app, args, terminal_width=300)
    assert r.exit_code == 0, r.output
    assert "Full-state vs local" in r.output and "4×3" in r.output  # (the columns: tests/component)
    rows = json.loads(out.read_text())
    assert [(row["scope"], row["seed"], row["herders"], row["evaders"]) for row in rows] == [
        ("full", 2, 4, 3),
        ("local", 2, 4, 3),
    ]
    assert rows[0]["rounds"] == 3 and set(rows[0]["rmse_after_round"]) == {"1", "2"}


def test_bench_local_names_a_malformed_rings_option() -> None:
    r = runner.invoke(app, ["bench", "local", "--rings", "20by10"], terminal_width=300)
    assert r.exit_code == 2
    assert "--rings: expected comma-separated NxM (herders x evaders), got '20by10'" in r.output


def test_sim_refuses_the_local_scope_with_one_line_naming_bench_local(tmp_path: Path) -> None:
    args = [
        "sim",
        "paper-cic-5x5-inverse",
        "--set",
        'estimation.scope="local"',
        "--quiet",
        "--out",
        str(tmp_path),
    ]
    r = runner.invoke(app, args, terminal_width=300)
    assert r.exit_code == 2, r.output
    assert "estimation.scope = 'local' runs only in `cic-swarm bench local`" in r.output
