"""The CLI through Typer's CliRunner: sim, scenarios, plot, exit codes and summary.json keys."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from cic_swarm.cli import app

runner = CliRunner()

SUMMARY_KEYS = {
    "scenario",
    "mode",
    "seed",
    "herders",
    "evaders",
    "sim_time_s",
    "wall_time_s",
    "success",
    "final_error_m",
    "final_error_max_m",
    "settling_time_s",
    "min_herder_evader_distance_m",
}

SHORT_FAIL = """
name = "too-short"
duration_s = 0.5
tolerance_m = 0.05
[[evaders]]
position = [2.1, 0.7]
target = [1.3, 0.5]
[[herders]]
position = [-3.0, 0.0]
"""


def test_sim_writes_summary_and_timeseries(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = runner.invoke(app, ["sim", "paper-5x5-inverse", "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "SUCCESS" in r.output
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["mode"] == "sim" and summary["success"] is True
    assert len(summary["final_error_m"]) == 5
    import numpy as np

    ts = np.load(out / "timeseries.npz")
    assert {"t", "x", "u", "x_ref"} <= set(ts.files)
    assert ts["x"].shape == (2001, 5, 2)
    r = runner.invoke(app, ["plot", str(out)])
    assert r.exit_code == 0, r.output
    for png in ("trajectories.png", "errors.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_sim_exit_1_when_herding_fails(tmp_path: Path) -> None:
    f = tmp_path / "too-short.toml"
    f.write_text(SHORT_FAIL)
    r = runner.invoke(app, ["sim", str(f), "--out", str(tmp_path / "o"), "--quiet"])
    assert r.exit_code == 1, r.output
    assert "FAILED" in r.output
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["success"] is False


def test_bad_input_exit_2_one_line_no_traceback(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(SHORT_FAIL.replace("duration_s = 0.5", "duration_s = -1.0"))
    r = runner.invoke(app, ["sim", str(f), "--quiet"])
    assert r.exit_code == 2
    assert "bad.toml: duration_s: must be > 0" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["sim", "no-such-scenario"])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 2 and "not a run directory" in r.output


def test_scenarios_lists_embedded() -> None:
    r = runner.invoke(app, ["scenarios"])
    assert r.exit_code == 0
    for n in ("paper-5x5-inverse", "paper-massive-50x5", "paper-3x3-heterogeneous"):
        assert n in r.output


def test_help_explains_commands() -> None:
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for cmd in ("sim", "scenarios", "plot", "bench"):
        assert cmd in r.output


def test_version() -> None:
    from importlib.metadata import version

    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.stdout.strip() == f"cic-swarm {version('cic-swarm')}"


def test_up_names_bad_run_ids_and_endpoints_by_option_before_starting_anything(tmp_path: Path) -> None:
    r = runner.invoke(app, ["up", "--run", "a/b", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--run: run id 'a/b' is invalid" in r.output
    r = runner.invoke(app, ["up", "--router-listen", "7447", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "--router-listen:" in r.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()  # no child was started


def test_an_unusable_out_is_exit_2_before_the_run(tmp_path: Path) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for cmd in (["sim", "paper-5x5-inverse"], ["up", "paper-5x5-inverse"]):
        r = runner.invoke(app, [*cmd, "--out", str(a_file)])
        assert r.exit_code == 2 and f"--out: {a_file} exists and is not a directory" in r.output, r.output
    # a directory that cannot be made (under a file: fails for root too, unlike a permission bit)
    r = runner.invoke(app, ["sim", "paper-5x5-inverse", "--out", str(a_file / "run")])
    assert r.exit_code == 2 and f"--out: cannot write to {a_file / 'run'}" in r.output, r.output


def test_a_negative_seed_is_blamed_on_the_option_not_the_scenario() -> None:
    r = runner.invoke(app, ["sim", "--seed", "-1"])
    assert r.exit_code == 2 and "--seed" in r.output and ".toml" not in r.output


def test_a_monitor_with_no_router_fails_fast_in_one_line() -> None:
    import time

    from cic_swarm.transport.zenoh_bus import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    t0 = time.monotonic()
    r = runner.invoke(app, ["list", "--connect", endpoint])
    assert time.monotonic() - t0 < 10.0  # (≈ 0.5 s; generous for a loaded machine)
    assert r.exit_code == 2
    assert endpoint in r.output and "listening there?" in r.output and ".rs:" not in r.output
