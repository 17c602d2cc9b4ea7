"""The verdict table a newcomer reads: bracketed text survives, figures keep their decimals."""

from __future__ import annotations

from typing import Any

from rich.console import Console

from cic_swarm.report import verdict_table


def summary(**over: Any) -> dict[str, Any]:
    s: dict[str, Any] = {
        "scenario": "x",
        "mode": "sim",
        "seed": 0,
        "herders": 2,
        "evaders": 2,
        "success": True,
        "tolerance_m": 0.05,
        "sim_time_s": 10.0,
        "final_error_m": [0.01, 0.02],
        "final_error_max_m": 0.02,
        "settling_time_s": 4.0,
        "min_herder_evader_distance_m": 1.0,
        "wall_time_s": 16.0,
        "real_time_factor": 0.625,
        "estimation": {
            "rmse_evaders_m": 0.05,
            "rmse_herders_m": 0.06,
            "convergence_time_s": 0.0,
            "noise_std_m": 0.2646,
            "nees_mean": 10.0,
            "nees_upper_95": 25.9,
        },
    }
    s.update(over)
    return s


def render(s: dict[str, Any]) -> str:
    console = Console(record=True, width=200)
    console.print(verdict_table(s))
    return console.export_text()


def test_bracketed_units_are_not_swallowed_and_the_real_time_factor_keeps_a_decimal() -> None:
    text = render(summary())
    assert "final evader errors [m]" in text
    assert "0.6×" in text  # not "1×"


def test_convergence_says_what_it_measures() -> None:
    text = render(summary())
    assert "estimate within sensor noise (RMSE < √R = 0.26 m)" in text
    assert "from t = 0.00 s on, after each round's fusion (from the first round)" in text
    est = dict(summary()["estimation"], convergence_time_s=None)
    assert "never" in render(summary(estimation=est))
