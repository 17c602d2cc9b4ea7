"""Acceptance of the extended CO-DKF (issue "Extended CO-DKF", spec co-dkf.md §1, §3, §6): the 5×5 CIC runs,
where every herder runs CO-DKF and IC on its own estimate, estimate well, stay consistent, certify their
fusion, herd, are reproducible — and the default known-input linearisation beats the full Jacobian.

Each CIC scenario is run once per module (seed 0) by a fixture; the over-seeds check runs 7 more seeds in a
spawn pool of two workers.
"""

from __future__ import annotations

import math
import multiprocessing
import statistics
import tomllib
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pytest

from cic_swarm.errors import EstimatorError
from cic_swarm.scenario import Scenario, load_scenario, parse_scenario, scenario_text
from cic_swarm.sim import RunResult, run_sim

CIC = ("paper-cic-5x5-inverse", "paper-cic-5x5-exponential")
NOISE_STD_M = math.sqrt(0.07)  # the measurement noise std: the bar the estimates must get (and stay) below
CONVERGED_BY_S = 0.4  # 4 rounds (round r at (r − 1)·0.1 s, so round 4 at 0.3 s and round 5 at 0.4 s)
GAP_MAX = 1e-8
HERD_TOL_M = 0.15
TIMING_KEYS = {"wall_time_s", "real_time_factor", "solve_ms_median", "solve_ms_p99"}


@pytest.fixture(scope="module")
def seed0_runs() -> dict[str, RunResult]:
    """Seed-0 runs of the module, each computed once on first use."""
    return {}


def _seed0(cache: dict[str, RunResult], name: str) -> RunResult:
    if name not in cache:
        cache[name] = run_sim(load_scenario(name, seed=0))
    return cache[name]


@pytest.fixture(scope="module", params=CIC)
def cic_run(request: pytest.FixtureRequest, seed0_runs: dict[str, RunResult]) -> tuple[str, RunResult]:
    name: str = request.param
    return name, _seed0(seed0_runs, name)


@pytest.fixture(scope="module")
def inverse_run(seed0_runs: dict[str, RunResult]) -> RunResult:
    return _seed0(seed0_runs, CIC[0])


def _variant(name: str, seed: int, duration_s: float, **estimation: str) -> Scenario:
    """The embedded scenario with a shorter horizon and ``[estimation]`` overrides, parsed like a file."""
    data = tomllib.loads(scenario_text(name))
    data["seed"] = seed
    data["duration_s"] = duration_s
    data["checkpoints_s"] = [duration_s]
    data["estimation"].update(estimation)
    return parse_scenario(data, f"{name}[{duration_s} s, {estimation}]")


def _settled_at(t: np.ndarray, err: np.ndarray, bar: float) -> float:
    """First time from which ``err`` stays below ``bar`` until the end (inf if it is not below at the end)."""
    above = np.flatnonzero(~(err < bar))
    if above.size == 0:
        return float(t[0])
    return math.inf if above[-1] == err.size - 1 else float(t[above[-1] + 1])


def _without_timing(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_timing(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


# ----------------------------------------------------------------------------------------------------------
# seed 0 of both scenarios


def test_rmse_below_the_noise_within_four_rounds_and_stays(cic_run: tuple[str, RunResult]) -> None:
    """Evader and herder RMSE (2-D, averaged over herders) below √R = 0.265 m by 0.4 s and until 30 s."""
    name, res = cic_run
    t = res.series["est_t"]
    assert t[-1] == pytest.approx(30.0)
    for what in ("est_rmse_evaders", "est_rmse_herders"):  # 2-D RMSE, averaged over the herders, every tick
        err = res.series[what]
        assert err.shape == t.shape and np.all(np.isfinite(err)), f"{name}: {what}"
        settled = _settled_at(t, err, NOISE_STD_M)
        assert settled <= CONVERGED_BY_S, (
            f"{name}: {what} stays below √0.07 = {NOISE_STD_M:.3f} m only from t = {settled} s "
            f"(max after {CONVERGED_BY_S} s: {err[t >= CONVERGED_BY_S].max():.3f} m)"
        )
    est = res.summary["estimation"]
    assert est["convergence_time_s"] is not None and est["convergence_time_s"] <= CONVERGED_BY_S
    assert est["rmse_evaders_after_round"]["4"] < NOISE_STD_M


def test_anees_is_within_the_upper_95_chi2_bound(cic_run: tuple[str, RunResult]) -> None:
    """One-sided (spec §6): covariance intersection and Q > 0 in a noise-free world make the filter
    conservative (ANEES ≈ 11 for d = 20); only over-confidence (ANEES above the bound) is a failure."""
    name, res = cic_run
    est = res.summary["estimation"]
    assert est["nees_dof"] == 20
    assert 0 < est["nees_mean"] <= est["nees_upper_95"], f"{name}: ANEES {est['nees_mean']:.2f}"
    assert res.series["nees"].shape == (301, 5)  # every herder at every round (k = 0, 10, …, 3000)


def test_fusion_certificate_gap_is_tiny(cic_run: tuple[str, RunResult]) -> None:
    name, res = cic_run
    fus = res.summary["fusion"]
    assert fus["objective"] == "trace_cov" and fus["solver"] == "fast"
    assert fus["solves"] == 301 * 5
    assert fus["gap_max"] is not None and 0 <= fus["gap_max"] <= GAP_MAX, f"{name}: gap {fus['gap_max']}"


def test_herding_succeeds_on_seed_0(cic_run: tuple[str, RunResult]) -> None:
    """Both seed-0 runs end with every evader within 0.15 m of its target (measured: inverse 0.082 m,
    exponential 0.087 m). Spec §6 expects the exponential herd to be the fragile one over seeds (2 of 8 lose
    the formation in the reference prototype); here seed 0 holds it, and over seeds 0–7 (benchmarks/
    cic_seeds.py) exponential succeeds 8/8 (worst 0.139 m, seed 6) while inverse fails on seed 2 (0.163 m)."""
    name, res = cic_run
    s = res.summary
    assert s["final_error_max_m"] <= HERD_TOL_M, f"{name}: final max evader error {s['final_error_max_m']} m"
    assert s["success"] is True
    assert s["linearisation"] == "known_input"


def test_same_seed_gives_identical_numbers(inverse_run: RunResult) -> None:
    name, res = CIC[0], inverse_run
    again = run_sim(load_scenario(name, seed=0))
    assert _without_timing(again.summary) == _without_timing(res.summary)
    for key in ("est_rmse_evaders_per_herder", "est_rmse_herders_per_herder", "nees"):
        np.testing.assert_array_equal(again.series[key], res.series[key], err_msg=key)
    np.testing.assert_array_equal(again.recorder.x, res.recorder.x)
    np.testing.assert_array_equal(again.recorder.u, res.recorder.u)
    other = run_sim(_variant(name, 1, 1.0))  # and the seed matters (noise and initial estimate)
    assert (
        other.summary["estimation"]["rmse_evaders_after_round"]
        != res.summary["estimation"]["rmse_evaders_after_round"]
    )


# ----------------------------------------------------------------------------------------------------------
# the linearisation choice (spec §1)


FULL_JACOBIAN_HORIZON_S = 12.0
LATE_WINDOW_S = 1.0


def _late_anees(res: RunResult, window_s: float) -> float:
    """Mean NEES over every herder and the rounds of the last ``window_s`` seconds."""
    t = res.series["nees_k"] * 0.01
    nees = res.series["nees"]
    return float(nees[t > t[-1] - window_s].mean())


def test_full_jacobian_linearisation_is_measurably_worse() -> None:
    """Differentiating the IC law tells the filter that herder errors contract at ≈ F2 = 50 s⁻¹: P collapses
    and the filter becomes over-confident (spec §1). It runs ~15× slower (finite-difference IC Jacobian), so
    the check is on a 12 s horizon of inverse seed 0. Measured (herders report their own measured position):
    the full-Jacobian NEES, averaged over herders, grows from ≈ 13–20 in the first seconds to ≈ 120 at 11 s and
    ≈ 960 at 15 s, against ≈ 11 throughout for the default (over 30 s it loses the herd, see
    benchmarks/cic_seeds.py). An EstimatorError is the other admissible way for the variant to fail."""
    name = CIC[0]
    known = run_sim(_variant(name, 0, FULL_JACOBIAN_HORIZON_S))
    k_est = known.summary["estimation"]
    assert k_est["nees_mean"] <= k_est["nees_upper_95"]
    assert _late_anees(known, LATE_WINDOW_S) <= k_est["nees_upper_95"]
    try:
        full = run_sim(_variant(name, 0, FULL_JACOBIAN_HORIZON_S, linearisation="full_jacobian"))
    except EstimatorError:
        return
    assert full.summary["linearisation"] == "full_jacobian"
    f_est = full.summary["estimation"]
    bound = f_est["nees_upper_95"]
    assert f_est["nees_mean"] > bound, f"full_jacobian ANEES {f_est['nees_mean']} is within the bound {bound}"
    late = _late_anees(full, LATE_WINDOW_S)
    assert late > 2.0 * bound, f"full_jacobian ANEES over the last {LATE_WINDOW_S} s: {late:.1f}"
    assert late > 4.0 * _late_anees(known, LATE_WINDOW_S)


# ----------------------------------------------------------------------------------------------------------
# over seeds


def _final_error(seed: int) -> float:
    summary = run_sim(load_scenario(CIC[0], seed=seed)).summary
    value: float = summary["final_error_max_m"]
    return value


def test_median_final_error_over_seeds_0_to_7_inverse(inverse_run: RunResult) -> None:
    """Spec §6: median max evader error at 30 s ≤ 0.15 m over seeds 0–7 (reference 0.062 m, 7/8 seeds)."""
    res = inverse_run
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        errors = [res.summary["final_error_max_m"], *pool.map(_final_error, range(1, 8))]
    assert len(errors) == 8
    assert statistics.median(errors) <= HERD_TOL_M, [round(e, 3) for e in errors]


@pytest.mark.parametrize("seed", [0, 1])
def test_the_massive_cic_herd_is_estimated_below_the_noise_from_round_4(seed: int) -> None:
    """cic-massive-50x5 (d = 110), its first 2 s: every herder's evader estimate below √R after round 4, and
    consistent (ANEES under its 95 % bound). The whole 200 s run and its herding bars: README (one command)."""
    data = tomllib.loads(scenario_text("cic-massive-50x5"))
    data.update(seed=seed, duration_s=2.0, checkpoints_s=[2.0])
    data["herd"]["split_at_s"] = 1.0  # (before the end of the shortened run, as the schema requires)
    est = run_sim(parse_scenario(data, "cic-massive-50x5[2 s]")).summary["estimation"]
    assert est["rmse_evaders_after_round"]["4"] < NOISE_STD_M
    assert est["rmse_evaders_m"] < NOISE_STD_M
    assert est["nees_mean"] < est["nees_upper_95"]
