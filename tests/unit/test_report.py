"""The verdict table a newcomer reads: bracketed text survives, figures keep their decimals."""

from __future__ import annotations

import re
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


def test_the_verdict_reads_every_bar_of_the_scenario() -> None:
    from cic_swarm.report import exit_code

    met = {"bar": "tracking_rms_m", "limit": 0.03, "value": 0.014, "met": True}
    missed = {"bar": "max_error_at_60s_m", "limit": 0.05, "value": 0.08, "met": False}
    ok = summary(bars=[met], bars_met=True)
    assert "SUCCESS" in render(ok) and "every bar of the scenario met" in render(ok) and exit_code(ok) == 0
    assert re.search(r"bar: moving-reference tracking RMS < 0\.03 m +│ 0\.0140 m — met", render(ok))
    bad = summary(bars=[met, missed], bars_met=False)
    text = render(bad)
    assert "SUCCESS" not in text and "FAILED a bar of the scenario (max error at 60 s)" in text
    assert "bar: max error at 60 s < 0.05 m" in text and "0.0800 m — missed" in text
    assert exit_code(bad) == 1
    assert exit_code(summary(success=False)) == 1 and "FAILED" in render(summary(success=False))
    assert exit_code(summary()) == 0  # a summary without bars (older runs): the tolerance decides
    partial = summary(complete=False, bars=[dict(met, value=None, met=False)], bars_met=False)
    assert "INTERRUPTED at t = 10 s" in render(partial) and "not reached" in render(partial)
    assert exit_code(partial) == 1
