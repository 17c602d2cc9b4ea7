"""Sweep parsing, scenario overrides by dotted path, and the Wilson interval."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from cic_swarm.errors import ConfigError
from cic_swarm.scenario import parse_scenario, scenario_text, set_values
from cic_swarm.sweep import build_scenario, combinations, parse_seeds, parse_set, summarize_sweep, wilson


def test_seeds() -> None:
    assert parse_seeds("0-3") == (0, 1, 2, 3)
    assert parse_seeds("5, 0-2,1") == (5, 0, 1, 2)
    for bad in ("3-1", "x", "-2", "1-"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)


def test_set_values_are_toml_and_one_type_per_column() -> None:
    grid = parse_set(
        ["estimation.R=0.03,0.07,0.12", "control.F2=40,50.5", 'estimation.fusion="logdet",trace_cov']
    )
    assert grid == {
        "estimation.R": [0.03, 0.07, 0.12],
        "control.F2": [40.0, 50.5],
        "estimation.fusion": ["logdet", "trace_cov"],
    }
    assert parse_set(["herders[0].position=[0, 1],[2, 3]"]) == {"herders[0].position": [[0, 1], [2, 3]]}
    assert combinations({"a": [1, 2], "b": ["x", "y"]}) == [
        {"a": 1, "b": "x"},
        {"a": 1, "b": "y"},
        {"a": 2, "b": "x"},
        {"a": 2, "b": "y"},
    ]
    assert combinations({}) == [{}]
    for bad, msg in (("R", "KEY=V1"), ("=1", "KEY=V1"), ("seed=1,2", "--seeds")):
        with pytest.raises(ConfigError, match=msg):
            parse_set([bad])
    with pytest.raises(ConfigError, match="given twice"):
        parse_set(["a=1", "a=2"])


def test_overrides_by_dotted_path_are_validated_like_the_file() -> None:
    raw = tomllib.loads(scenario_text("paper-cic-5x5-inverse"))
    out = set_values(raw, {"estimation.R": 0.12, "evaders[0].theta": 2.0, "herders[1].position": [0.0, 9.0]})
    sc = parse_scenario(out)
    assert sc.estimation is not None and sc.estimation.R == 0.12
    assert sc.evaders[0].param("theta") == 2.0 and sc.herders[1] == (0.0, 9.0)
    assert raw["estimation"]["R"] == 0.07  # the input is left alone
    with pytest.raises(ConfigError, match="estimation"):  # an unknown key, named as the file's would be
        parse_scenario(set_values(raw, {"estimation.Rr": 0.1}))
    with pytest.raises(ConfigError, match=r"evaders\[9\].*has 5 of them"):
        set_values(raw, {"evaders[9].theta": 1.0})
    with pytest.raises(ConfigError, match="not a table"):
        set_values(raw, {"seed.x": 1})
    with pytest.raises(ConfigError, match=r"with estimation\.R=-1"):
        build_scenario(scenario_text("paper-cic-5x5-inverse"), "x.toml", {"estimation.R": -1.0}, 0)


def test_wilson_interval() -> None:
    lo, hi = wilson(8, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.4902, 0.9433)  # the textbook 95 % example
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2
    a, b = wilson(3, 10)
    c, d = wilson(7, 10)
    assert math.isclose(a, 1 - d) and math.isclose(b, 1 - c)


def test_summary_per_combination() -> None:
    rows = [
        {
            "p": 1,
            "seed": s,
            "success": s < 3,
            "final_error_max_m": float(s),
            "rmse_evaders_m": 0.1,
            "anees": 20.0,
            "wall_time_s": 1.0,
            "error": None,
        }
        for s in range(4)
    ] + [
        {
            "p": 2,
            "seed": 0,
            "success": False,
            "final_error_max_m": None,
            "rmse_evaders_m": None,
            "anees": None,
            "wall_time_s": 0.5,
            "error": "RunError: x",
        }
    ]
    s1, s2 = summarize_sweep(rows, {"p": [1, 2]})
    assert (s1["runs"], s1["successes"], s1["success_rate"]) == (4, 3, 0.75)
    assert s1["final_error_max_m"] == {"q25": 0.75, "median": 1.5, "q75": 2.25}
    assert (s2["runs"], s2["errors"], s2["success_rate"]) == (1, 1, None)


def test_a_sweep_value_that_is_an_empty_list_is_written_and_read_back(tmp_path: Path) -> None:
    from cic_swarm.sweep import read_runs, write_runs

    rows = [{"checkpoints_s": [], "seed": s, "success": True} for s in (1, 0)]
    write_runs(tmp_path, rows, ["checkpoints_s"])
    back = read_runs(tmp_path)
    assert [(r["checkpoints_s"], r["seed"]) for r in back] == [([], 0), ([], 1)]
