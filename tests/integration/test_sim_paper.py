"""The paper's perfect-information experiments (IV-A) as acceptance tests of ``run_sim`` (spec §7)."""

from __future__ import annotations

import dataclasses

import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim


def _numbers(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("wall_time_s", "real_time_factor")}


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    names = [
        "paper-5x5-inverse",
        "paper-5x5-exponential",
        "paper-3x3-heterogeneous",
        "paper-massive-50x5",
        "massive-50x5-exact-centroid",
    ]
    return {n: run_sim(load_scenario(n)).summary for n in names}


def test_5x5_inverse_matches_reference_curve(runs: dict[str, dict]) -> None:
    s = runs["paper-5x5-inverse"]
    assert s["success"] and s["final_error_max_m"] < 0.05
    cp = s["checkpoints"]
    # spec §7: 0.90 (1 s), 0.29 (10 s), 0.084 (15 s), 0.024 m (20 s); < 5 cm from ≈ 17 s; min distance ≈ 1.15 m
    assert cp["1"] == pytest.approx(0.90, abs=0.02)
    assert cp["10"] == pytest.approx(0.29, abs=0.01)
    assert cp["15"] == pytest.approx(0.084, abs=0.003)
    assert cp["20"] == pytest.approx(0.024, abs=0.002)
    assert 16.5 < s["settling_time_s"] < 17.5
    assert s["min_herder_evader_distance_m"] == pytest.approx(1.15, abs=0.03)


def test_5x5_exponential_matches_reference_curve(runs: dict[str, dict]) -> None:
    s = runs["paper-5x5-exponential"]
    assert s["success"] and s["final_error_max_m"] < 0.05
    cp = s["checkpoints"]
    assert cp["1"] == pytest.approx(0.87, abs=0.02)
    assert cp["10"] == pytest.approx(0.15, abs=0.01)
    assert cp["15"] == pytest.approx(0.042, abs=0.002)
    assert cp["20"] == pytest.approx(0.012, abs=0.002)
    assert 13.5 < s["settling_time_s"] < 14.5


def test_3x3_heterogeneous_static_phase(runs: dict[str, dict]) -> None:
    s = runs["paper-3x3-heterogeneous"]
    assert s["checkpoints"]["60"] < 0.05  # < 5 cm by 60 s (spec: at ≈ 53 s)
    assert s["checkpoints"]["53"] == pytest.approx(0.05, abs=0.01)
    assert s["success"]


def test_3x3_heterogeneous_moving_reference_rms(runs: dict[str, dict]) -> None:
    """Spec §7 (corrected): the phase of the reference velocity in absolute time, travel along +x, the tracking
    RMS from 20 s after the switch (80–180 s): bar < 3 cm; the spec's value ≈ 1.6 cm, measured 1.41 cm."""
    s = runs["paper-3x3-heterogeneous"]
    assert s["tracking_from_s"] == 80.0
    assert s["tracking_rms_m"] < 0.03
    assert s["tracking_rms_m"] == pytest.approx(0.0141, abs=0.001)
    assert s["success"] and s["final_error_max_m"] < 0.005
    # the spec's bars are the scenario's own ([bars]), part of the verdict
    assert [(b["bar"], b["limit"], b["met"]) for b in s["bars"]] == [
        ("tracking_rms_m", 0.03, True),
        ("max_error_at_60s_m", 0.05, True),
    ]
    assert s["bars"][0]["value"] == s["tracking_rms_m"] and s["bars_met"] is True


def test_massive_centroid_then_split(runs: dict[str, dict]) -> None:
    s = runs["paper-massive-50x5"]
    assert s["checkpoints"]["60"] < 0.5  # centroid before the split
    assert s["bars"] == [
        {"bar": "max_error_at_60s_m", "limit": 0.5, "value": s["checkpoints"]["60"], "met": True}
    ]
    assert s["events"] and s["events"][0]["event"] == "split" and s["events"][0]["t"] == 60.0
    assert len(s["final_error_m"]) == 2 and max(s["final_error_m"]) < 1.0
    assert 0.4 < min(s["final_error_m"])  # the centroid model's steady offset (spec: ≈ 0.6 m)
    assert len(s["member_final_error_m"]) == 50


def test_exact_centroid_option_is_reported(runs: dict[str, dict]) -> None:
    s = runs["massive-50x5-exact-centroid"]
    assert s["checkpoints"]["60"] < 0.5
    assert len(s["final_error_m"]) == 2  # its result (better or worse) is reported side by side in the README


def test_same_seed_same_numbers() -> None:
    def short(seed: int) -> dict:
        sc = dataclasses.replace(
            load_scenario("paper-massive-50x5", seed=seed), duration_s=3.0, checkpoints_s=()
        )
        return _numbers(run_sim(sc).summary)

    a, b, c = short(3), short(3), short(4)
    assert a == b
    assert a != c  # the seed draws the herd: a different seed is a different run
