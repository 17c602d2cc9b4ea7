"""Prior fusion of the CO-DKF (spec co-dkf.md §3–§4): fast solver vs the CVXPY/Clarabel SDP, tie-breaks,
warm start, consistency under unknown correlations, every error path, and the benchmark harness."""

from __future__ import annotations

import io
import itertools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cvxpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from rich.console import Console

from cic_swarm.bench.fusion import (
    load_recorded_problems,
    random_fusion_problem,
    random_fusion_problems,
    render_fusion_table,
    run_fusion_bench,
)
from cic_swarm.core.fusion import (
    OBJECTIVES,
    SOLVERS,
    FusionResult,
    fuse,
    objective_value,
    optimality_gap,
    project_simplex,
    solve_cvxpy,
    solve_fast,
)
from cic_swarm.errors import FusionError

Array = NDArray[np.float64]

RECORDED = Path(__file__).resolve().parents[1] / "data" / "fusion_recorded.npz"
MIN_RECORDED = 50
AGREE_RTOL = 1e-6  # spec §4: f evaluated at both λ agree within 1e-6 relative
FAST_GAP_RTOL = 1e-8

SMOOTH = ("trace_cov", "logdet")


def _minimised(value: float, objective: str) -> float:
    return value if objective == "trace_cov" else -value


def _assert_fast_matches_cvxpy(S: Array, objective: str, context: str) -> None:
    """f(λ_fast) and f(λ_cvxpy), both evaluated exactly, agree; each gap certifies against the other."""
    fast = solve_fast(S, objective)
    ref = solve_cvxpy(S, objective)
    scale = max(1.0, abs(fast.objective))
    # the results' objectives are the exact evaluations at their λ (never the solver's report)
    assert fast.objective == pytest.approx(objective_value(S, fast.lam, objective), rel=1e-12, abs=1e-12)
    assert ref.objective == pytest.approx(objective_value(S, ref.lam, objective), rel=1e-12, abs=1e-12)
    diff = abs(fast.objective - ref.objective)
    assert diff <= AGREE_RTOL * scale, f"{context}: f_fast={fast.objective!r} f_cvxpy={ref.objective!r}"
    assert fast.gap <= FAST_GAP_RTOL * scale, f"{context}: fast gap {fast.gap:.3g}"
    f_fast, f_ref = _minimised(fast.objective, objective), _minimised(ref.objective, objective)
    # certificates: f(λ) − f* ≤ gap, and f* ≤ f at the other solver's λ
    slack = 1e-12 * scale
    assert f_fast - f_ref <= fast.gap + slack, f"{context}: fast gap does not certify"
    assert f_ref - f_fast <= ref.gap + slack, f"{context}: cvxpy gap does not certify"
    assert np.all(fast.lam >= 0.0) and float(np.sum(fast.lam)) == pytest.approx(1.0, abs=1e-12)
    assert np.all(ref.lam >= 0.0) and float(np.sum(ref.lam)) == pytest.approx(1.0, abs=1e-12)
    assert fast.support == int(np.count_nonzero(fast.lam > 1e-9))


# --------------------------------------------------------------------------------------------------------
# fast == CVXPY


@pytest.mark.parametrize("block", range(10))
@pytest.mark.parametrize("objective", SMOOTH)
def test_fast_matches_cvxpy_on_random_problems(objective: str, block: int) -> None:
    """10 blocks × 20 problems per objective: 200 random problems each, d in 4..12, k in 2..6."""
    rng = np.random.default_rng([2024, OBJECTIVES.index(objective), block])
    for n in range(20):
        d, k = int(rng.integers(4, 13)), int(rng.integers(2, 7))
        S = random_fusion_problem(rng, d, k)
        _assert_fast_matches_cvxpy(S, objective, f"{objective} block {block} problem {n} (d={d}, k={k})")


def test_fast_matches_cvxpy_trace_info() -> None:
    rng = np.random.default_rng(7)
    for n in range(20):
        d, k = int(rng.integers(3, 9)), int(rng.integers(2, 6))
        S = random_fusion_problem(rng, d, k)
        _assert_fast_matches_cvxpy(S, "trace_info", f"trace_info problem {n}")


@pytest.mark.parametrize("objective", SMOOTH)
def test_recorded_problems_fast_matches_cvxpy(objective: str) -> None:
    """Problems recorded from real CIC runs (``tests/data/fusion_recorded.npz``, arrays ``S_<n>``).

    Missing file: a skip, or a failure when CIC_REQUIRE_RECORDED=1."""
    if not RECORDED.exists():
        if os.environ.get("CIC_REQUIRE_RECORDED") == "1":
            pytest.fail(f"{RECORDED} is missing and CIC_REQUIRE_RECORDED=1 requires it")
        pytest.skip(
            f"{RECORDED} has not been recorded yet; set CIC_REQUIRE_RECORDED=1 to make its absence a failure"
        )
    problems = load_recorded_problems(RECORDED)
    assert len(problems) >= MIN_RECORDED, (
        f"{RECORDED} holds {len(problems)} problems, expected >= {MIN_RECORDED}"
    )
    for n, S in enumerate(problems):
        _assert_fast_matches_cvxpy(S, objective, f"recorded problem {n} {objective} shape {S.shape}")


# --------------------------------------------------------------------------------------------------------
# tie-breaks and closed forms


def test_trace_info_selects_the_largest_trace() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        S = random_fusion_problem(rng, 6, 5)
        expected = int(np.argmax(np.trace(S, axis1=1, axis2=2)))
        for solve in (solve_fast, solve_cvxpy):
            res = solve(S, "trace_info")
            assert int(np.argmax(res.lam)) == expected
            assert res.lam[expected] == pytest.approx(1.0, abs=1e-6)
        res = solve_fast(S, "trace_info")
        assert res.support == 1 and res.gap == 0.0 and res.iterations == 0
        assert res.objective == pytest.approx(float(np.trace(S[expected])), rel=1e-15)


def test_trace_info_ties_go_to_the_lowest_index() -> None:
    a = np.diag([1.0, 3.0, 2.0])
    b = np.diag([3.0, 1.0, 2.0])  # a different prior of the same trace
    c = np.diag([1.0, 1.0, 1.0])
    res = solve_fast(np.stack([c, b, a]), "trace_info")
    np.testing.assert_array_equal(res.lam, [0.0, 1.0, 0.0])
    # a relative difference at round-off level still ties ...
    res = solve_fast(np.stack([c, a * (1.0 + 1e-15), b]), "trace_info")
    np.testing.assert_array_equal(res.lam, [0.0, 1.0, 0.0])
    # ... a real difference does not
    res = solve_fast(np.stack([c, a, b * (1.0 + 1e-9)]), "trace_info")
    np.testing.assert_array_equal(res.lam, [0.0, 0.0, 1.0])
    # identical priors: index 0 with both solvers (round 0, spec §3)
    same = np.stack([a, a, a])
    for solve in (solve_fast, solve_cvxpy):
        np.testing.assert_allclose(solve(same, "trace_info").lam, [1.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("objective", SMOOTH)
def test_identical_priors_give_the_uniform_lambda(objective: str, solver: str) -> None:
    rng = np.random.default_rng(11)
    S = np.repeat(random_fusion_problem(rng, 8, 1), 4, axis=0)
    res = fuse(S, objective=objective, solver=solver, lam0=[0.7, 0.1, 0.2, 0.0])
    np.testing.assert_allclose(res.lam, np.full(4, 0.25), rtol=0, atol=1e-12)
    assert res.gap <= 1e-12 * max(1.0, abs(res.objective))
    np.testing.assert_allclose(res.S, S[0], rtol=1e-14)


@pytest.mark.parametrize("objective", SMOOTH)
def test_duplicated_priors_share_their_weight(objective: str) -> None:
    rng = np.random.default_rng(5)
    base = random_fusion_problem(rng, 8, 3)
    S = np.concatenate([base, base[:1], base[1:2]])  # 3 == 0 and 4 == 1
    fast, ref = solve_fast(S, objective), solve_cvxpy(S, objective)
    for res in (fast, ref):
        assert res.lam[0] == res.lam[3] and res.lam[1] == res.lam[4]
    fused_base = solve_fast(base, objective)
    assert fast.objective == pytest.approx(fused_base.objective, rel=1e-12)
    np.testing.assert_allclose(fast.lam[[0, 1, 2]] + np.r_[fast.lam[[3, 4]], 0.0], fused_base.lam, atol=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_single_prior_returns_lambda_one(objective: str, solver: str) -> None:
    S = np.diag([2.0, 3.0, 5.0])[None]
    res = fuse(S, np.array([[1.0, 2.0, 3.0]]), objective=objective, solver=solver)
    np.testing.assert_array_equal(res.lam, [1.0])
    assert res.iterations == 0 and res.support == 1 and res.solver == solver
    np.testing.assert_array_equal(res.S, S[0])
    assert res.s is not None
    np.testing.assert_array_equal(res.s, [1.0, 2.0, 3.0])
    assert res.gap == 0.0


# --------------------------------------------------------------------------------------------------------
# the fast solver itself


@pytest.mark.parametrize("objective", SMOOTH)
def test_warm_start_converges_in_fewer_iterations(objective: str) -> None:
    rng = np.random.default_rng(21)
    cold_total = warm_total = 0
    for _ in range(10):
        S = random_fusion_problem(rng, 20, 5)
        previous = solve_fast(S, objective)
        # next round: the priors moved a little
        S_next = S * (1.0 + 1e-3 * rng.standard_normal((5, 1, 1)))
        cold = solve_fast(S_next, objective)
        warm = solve_fast(S_next, objective, lam0=previous.lam)
        assert warm.objective == pytest.approx(cold.objective, rel=1e-9)
        assert warm.iterations <= cold.iterations
        cold_total += cold.iterations
        warm_total += warm.iterations
    assert warm_total < cold_total
    assert warm_total <= 3 * 10  # spec §6: warm-started Newton reaches the gap in <= 3 iterations


def test_warm_start_at_the_optimum_needs_no_iteration() -> None:
    S = random_fusion_problem(np.random.default_rng(2), 10, 4)
    first = solve_fast(S, "trace_cov")
    again = solve_fast(S, "trace_cov", lam0=first.lam)
    assert again.iterations == 0
    np.testing.assert_allclose(again.lam, first.lam, rtol=0, atol=1e-15)  # up to the projection's round-off


def test_lam0_is_projected_onto_the_simplex() -> None:
    S = random_fusion_problem(np.random.default_rng(4), 6, 3)
    ref = solve_fast(S, "logdet")
    res = solve_fast(S, "logdet", lam0=[5.0, -1.0, 0.0])
    assert res.objective == pytest.approx(ref.objective, rel=1e-10)
    np.testing.assert_allclose(project_simplex([5.0, -1.0, 0.0]), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(project_simplex([0.2, 0.2, 0.2]), [1 / 3, 1 / 3, 1 / 3])


def test_gap_tolerance_is_the_stopping_rule() -> None:
    S = random_fusion_problem(np.random.default_rng(8), 12, 5)
    loose = solve_fast(S, "trace_cov", gap_tol=1e-2)
    tight = solve_fast(S, "trace_cov", gap_tol=1e-12)
    assert loose.gap <= 1e-2 * max(1.0, abs(loose.objective))
    assert loose.iterations < tight.iterations
    capped = solve_fast(S, "trace_cov", max_iter=0)  # the safety net: no iteration, honest gap
    assert capped.iterations == 0
    np.testing.assert_allclose(capped.lam, np.full(5, 0.2))
    assert capped.gap == pytest.approx(optimality_gap(S, capped.lam, "trace_cov"), rel=1e-12)
    assert capped.gap > tight.gap


def test_fast_solver_cost_at_cic_sizes() -> None:
    """Wall time at d = 20 (no BLAS threading at that size), Newton iterations at d = 110.

    Wall time at d = 110 is not asserted: with OpenBLAS threads on this 2-vCPU machine every threaded BLAS
    call can cost ~24 ms of wake-up latency (run with OPENBLAS_NUM_THREADS=1; the bench reports the figures).
    """
    S = random_fusion_problem(np.random.default_rng(20), 20, 6)
    solve_fast(S, "trace_cov")
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        solve_fast(S, "trace_cov")
        times.append(time.perf_counter() - t0)
    assert 1e3 * min(times) < 25.0
    for objective in SMOOTH:
        res = solve_fast(random_fusion_problem(np.random.default_rng(110), 110, 6), objective)
        assert res.iterations <= 8
        assert res.gap <= 1e-10 * max(1.0, abs(res.objective))


def test_results_are_read_only_and_s_is_fused() -> None:
    rng = np.random.default_rng(9)
    S = random_fusion_problem(rng, 5, 3)
    s = rng.standard_normal((3, 5))
    res = fuse(S, s)
    assert isinstance(res, FusionResult) and res.solver == "fast"
    assert res.s is not None
    np.testing.assert_allclose(res.s, res.lam @ s, rtol=1e-14)
    np.testing.assert_allclose(res.S, np.tensordot(res.lam, S, axes=1), rtol=1e-14)
    np.testing.assert_array_equal(res.S, res.S.T)
    with pytest.raises(ValueError, match="read-only"):
        res.lam[0] = 0.0
    assert fuse(S).s is None


# --------------------------------------------------------------------------------------------------------
# properties


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    d=st.integers(1, 9),
    k=st.integers(2, 6),
    objective=st.sampled_from(SMOOTH),
    weights=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
)
def test_gap_certifies_optimality(seed: int, d: int, k: int, objective: str, weights: list[float]) -> None:
    """At any λ': gap(λ') ≥ f(λ') − f(λ_fast) ≥ −gap(λ_fast), the Frank–Wolfe bound of the table."""
    S = random_fusion_problem(np.random.default_rng(seed), d, k)
    res = solve_fast(S, objective)
    w = np.asarray(weights[:k]) + 1e-3
    lam = w / w.sum()
    f_other = _minimised(objective_value(S, lam, objective), objective)
    f_best = _minimised(res.objective, objective)
    scale = max(1.0, abs(f_best))
    assert f_other >= f_best - res.gap - 1e-12 * scale
    assert optimality_gap(S, lam, objective) >= f_other - f_best - 1e-10 * scale
    assert optimality_gap(S, lam, objective) >= 0.0


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.integers(2, 8), k=st.integers(2, 6))
def test_logdet_is_unit_invariant_and_order_free(seed: int, d: int, k: int) -> None:
    """Congruence S_j → T S_j Tᵀ (a change of units/coordinates) leaves the logdet λ unchanged; a permutation
    of the neighbours permutes it."""
    rng = np.random.default_rng(seed)
    S = random_fusion_problem(rng, d, k)
    T = np.diag(10.0 ** rng.uniform(-2, 2, d)) @ np.linalg.qr(rng.standard_normal((d, d)))[0]
    base = solve_fast(S, "logdet")
    scaled = solve_fast(T @ S @ T.T, "logdet")
    assert scaled.gap <= FAST_GAP_RTOL * max(1.0, abs(scaled.objective))
    # the optimum is unique when the priors are in general position; compare the objectives exactly
    assert objective_value(S, scaled.lam, "logdet") == pytest.approx(base.objective, abs=1e-8)
    perm = rng.permutation(k)
    for objective in SMOOTH:
        a, b = solve_fast(S, objective), solve_fast(S[perm], objective)
        assert b.objective == pytest.approx(a.objective, rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------------------------------------------
# consistency: P* bounds the error covariance whatever the (unknown) correlations


def _correlated_estimates(
    rng: np.random.Generator, d: int, k: int, shared: float, n: int
) -> tuple[Array, Array, Array]:
    """k estimates of x = 0 with errors e_j = A_j z + B_j w_j (z shared, w_j independent).

    Returns the priors' informations S_j = P_j⁻¹ (k, d, d), the joint error covariance (k d, k d) and n
    samples of the stacked errors (n, k, d)."""
    A = [shared * (np.eye(d) + 0.3 * rng.standard_normal((d, d))) for _ in range(k)]
    B = [np.diag(rng.uniform(0.2, 1.0, d)) @ rng.standard_normal((d, d)) / np.sqrt(d) for _ in range(k)]
    joint = np.zeros((k * d, k * d))
    for i, j in itertools.product(range(k), repeat=2):
        block = A[i] @ A[j].T + (B[i] @ B[i].T if i == j else 0.0)
        joint[i * d : (i + 1) * d, j * d : (j + 1) * d] = block
    S = np.stack([np.linalg.inv(joint[j * d : (j + 1) * d, j * d : (j + 1) * d]) for j in range(k)])
    S = 0.5 * (S + S.transpose(0, 2, 1))
    z = rng.standard_normal((n, d))
    errors = np.stack([z @ A[j].T + rng.standard_normal((n, d)) @ B[j].T for j in range(k)], axis=1)
    return S, joint, errors


def _whitened_max_eig(P: Array, cov: Array) -> float:
    L = np.linalg.cholesky(P)
    W = np.linalg.solve(L, np.linalg.solve(L, cov).T)
    return float(np.max(np.linalg.eigvalsh(0.5 * (W + W.T))))


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize(("k", "shared"), [(2, 1.0), (3, 0.7), (4, 1.5)])
def test_fused_covariance_bounds_the_error_covariance(objective: str, k: int, shared: float) -> None:
    d, n = 3, 40_000
    rng = np.random.default_rng([k, int(10 * shared)])
    S, joint, errors = _correlated_estimates(rng, d, k, shared, n)
    res = fuse(S, objective=objective)
    P = np.linalg.inv(res.S)
    # the fused error e* = P Σ_j λ_j S_j e_j, i.e. the estimate ξ* = P Σ_j λ_j s_j with s_j = S_j (x + e_j)
    Mx = np.concatenate([res.lam[j] * S[j] for j in range(k)], axis=1)  # (d, k d)
    e_fused = (errors.reshape(n, k * d) @ Mx.T) @ P.T
    sample = errors[0]
    one = fuse(S, np.einsum("jab,jb->ja", S, sample), objective=objective)
    assert one.s is not None
    np.testing.assert_allclose(P @ one.s, e_fused[0], rtol=1e-9, atol=1e-12)
    cov_true = P @ Mx @ joint @ Mx.T @ P.T
    cov_emp = e_fused.T @ e_fused / n
    # exact: P* − Cov* ⪰ 0; Monte Carlo: within sampling tolerance (whitened eigenvalue 1 + O(sqrt(d/n)))
    assert _whitened_max_eig(P, cov_true) <= 1.0 + 1e-9
    assert _whitened_max_eig(P, cov_emp) <= 1.05
    # the test has power: the naive fusion that assumes independence is overconfident on the same data
    P_naive = np.linalg.inv(S.sum(axis=0))
    e_naive = (errors.reshape(n, k * d) @ np.concatenate(list(S), axis=1).T) @ P_naive.T
    assert _whitened_max_eig(P_naive, e_naive.T @ e_naive / n) > 1.2


def test_fully_correlated_identical_estimates_are_tight() -> None:
    """Identical priors with identical errors: CI returns P itself, exactly the error covariance (the bound is
    tight, so the Monte Carlo tolerance is really exercised)."""
    rng = np.random.default_rng(17)
    d, n = 3, 40_000
    C = np.diag([1.0, 0.5, 2.0])
    S = np.stack([np.linalg.inv(C)] * 3)
    e = rng.standard_normal((n, d)) @ np.linalg.cholesky(C).T
    for objective in OBJECTIVES:
        res = fuse(S, objective=objective)
        P = np.linalg.inv(res.S)
        np.testing.assert_allclose(P, C, rtol=1e-12)
        ratio = _whitened_max_eig(P, e.T @ e / n)
        assert 0.95 <= ratio <= 1.05


# --------------------------------------------------------------------------------------------------------
# error paths


GOOD = np.stack([np.eye(3), 2.0 * np.eye(3)])


@pytest.mark.parametrize(
    ("S_stack", "match"),
    [
        (np.eye(3), r"S_stack must have shape \(k, d, d\), got shape \(3, 3\)"),
        (np.ones((2, 3, 4)), r"S_stack must have shape \(k, d, d\), got shape \(2, 3, 4\)"),
        (np.ones((0, 3, 3)), r"k >= 1 priors .* got shape \(0, 3, 3\)"),
        ([[["a"]]], r"S_stack must be a numeric \(k, d, d\) array"),
        (
            np.stack([np.eye(3), np.diag([1.0, np.nan, 1.0])]),
            r"S_stack\[1\] has a non-finite entry .*\(2, 3, 3\)",
        ),
        (np.stack([np.eye(3) + np.triu(np.ones((3, 3)), 1)]), r"S_stack\[0\] is not symmetric.*\(1, 3, 3\)"),
        (
            np.stack([np.eye(3), np.diag([1.0, -1.0, 1.0])]),
            r"S_stack\[1\] is not positive definite.*\(2, 3, 3\)",
        ),
        (np.stack([np.eye(3), np.zeros((3, 3))]), r"S_stack\[1\] is not positive definite"),
    ],
)
def test_malformed_stacks_are_rejected(S_stack: object, match: str) -> None:
    for call in (
        lambda: fuse(S_stack),  # type: ignore[arg-type]
        lambda: solve_fast(S_stack, "trace_cov"),  # type: ignore[arg-type]
        lambda: solve_cvxpy(S_stack, "logdet"),  # type: ignore[arg-type]
        lambda: objective_value(S_stack, [1.0], "trace_info"),  # type: ignore[arg-type]
        lambda: optimality_gap(S_stack, [1.0], "trace_cov"),  # type: ignore[arg-type]
    ):
        with pytest.raises(FusionError, match=match):
            call()


def test_round_off_asymmetry_is_accepted_and_symmetrised() -> None:
    A = np.array([[2.0, 0.5], [0.5 + 1e-13, 1.0]])
    res = fuse(np.stack([A, np.eye(2)]))
    np.testing.assert_array_equal(res.S, res.S.T)


def test_fusion_error_is_an_arithmetic_error() -> None:
    with pytest.raises(ArithmeticError):
        fuse(np.eye(2))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"objective": "trace"},
            r"objective must be one of \('trace_info', 'trace_cov', 'logdet'\), got 'trace'",
        ),
        ({"solver": "scs"}, r"solver must be one of \('fast', 'cvxpy'\), got 'scs'"),
        ({"s_stack": np.zeros((2, 4))}, r"s_stack must have shape \(k, d\) = \(2, 3\) .* got shape \(2, 4\)"),
        ({"s_stack": np.zeros(3)}, r"s_stack must have shape \(k, d\) = \(2, 3\) .* got shape \(3,\)"),
        (
            {"s_stack": np.array([[0.0, np.inf, 0.0], [0, 0, 0]])},
            r"s_stack has a non-finite entry \(shape \(2, 3\)\)",
        ),
        ({"s_stack": [["x", "y", "z"], [0, 0, 0]]}, r"s_stack must be a numeric \(k, d\) = \(2, 3\) array"),
        ({"lam0": [1.0, 0.0, 0.0]}, r"lam0 must have shape \(k,\) = \(2,\) .* got shape \(3,\)"),
        ({"lam0": [np.nan, 1.0]}, r"lam0 has a non-finite entry \(shape \(2,\)\)"),
        ({"gap_tol": -1.0}, r"gap_tol must be finite and >= 0, got -1.0"),
        ({"gap_tol": float("nan")}, r"gap_tol must be finite and >= 0, got nan"),
    ],
)
def test_malformed_arguments_are_rejected(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(FusionError, match=match):
        fuse(GOOD, **kwargs)  # type: ignore[arg-type]


def test_solver_entry_points_reject_bad_names_and_limits() -> None:
    with pytest.raises(FusionError, match=r"objective must be one of"):
        solve_fast(GOOD, "volume")
    with pytest.raises(FusionError, match=r"objective must be one of"):
        solve_cvxpy(GOOD, "volume")
    with pytest.raises(FusionError, match=r"objective must be one of"):
        objective_value(GOOD, [0.5, 0.5], "volume")
    with pytest.raises(FusionError, match=r"max_iter must be >= 0, got -1"):
        solve_fast(GOOD, "trace_cov", max_iter=-1)


@pytest.mark.parametrize(
    ("lam", "match"),
    [
        ([0.5, 0.4], r"lam must lie on the simplex .* sum 0\.9 \(shape \(2,\)\)"),
        ([1.5, -0.5], r"lam must lie on the simplex .* min -0\.5"),
        ([1.0], r"lam must have shape \(k,\) = \(2,\) to match S_stack, got shape \(1,\)"),
        ([[0.5, 0.5]], r"lam must have shape \(k,\) = \(2,\) .* got shape \(1, 2\)"),
        ([np.inf, 0.0], r"lam has a non-finite entry"),
        (["a", "b"], r"lam must be a numeric \(k,\) = \(2,\) array"),
    ],
)
def test_weights_off_the_simplex_are_rejected(lam: object, match: str) -> None:
    for call in (objective_value, optimality_gap):
        with pytest.raises(FusionError, match=match):
            call(GOOD, lam, "trace_cov")  # type: ignore[arg-type]


def test_project_simplex_rejects_bad_vectors() -> None:
    for v in ([], [np.nan, 1.0], [[1.0, 0.0]]):
        with pytest.raises(FusionError, match=r"project_simplex needs a finite non-empty \(k,\) vector"):
            project_simplex(v)


def test_cvxpy_failures_become_fusion_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    def raise_solver_error(self: cvxpy.Problem, *args: object, **kwargs: object) -> None:
        raise cvxpy.error.SolverError("boom")

    monkeypatch.setattr(cvxpy.Problem, "solve", raise_solver_error)
    with pytest.raises(FusionError, match=r"CVXPY/Clarabel failed on S_stack of shape \(2, 3, 3\): boom"):
        solve_cvxpy(GOOD, "trace_cov")

    def infeasible(self: cvxpy.Problem, *args: object, **kwargs: object) -> None:
        self._status = cvxpy.INFEASIBLE

    monkeypatch.setattr(cvxpy.Problem, "solve", infeasible)
    with pytest.raises(FusionError, match=r"returned status 'infeasible' on S_stack of shape \(2, 3, 3\)"):
        solve_cvxpy(GOOD, "logdet")


# --------------------------------------------------------------------------------------------------------
# the benchmark harness and the recorded-problem loader


def _fake_clock(step: float = 1e-3) -> Callable[[], float]:
    ticks = itertools.count()
    return lambda: step * next(ticks)


def test_bench_runs_and_compares(tmp_path: Path) -> None:
    out = io.StringIO()
    console = Console(file=out, width=140)
    rows = run_fusion_bench(
        dims=(4,),
        neighbours=(3, 2),
        problems=2,
        repeats=2,
        console=console,
        clock=_fake_clock(),
    )
    assert [(r["d"], r["k"]) for r in rows] == [(4, 2), (4, 3)]
    for r in rows:
        assert r["cvxpy_status"] == "ok" and r["cvxpy_solved"] == 2
        assert r["fast_median_ms"] == pytest.approx(1.0)  # the injected clock ticks 1 ms per call
        assert r["compiled_median_ms"] == pytest.approx(1.0) and r["compiled_ratio"] is not None
        assert r["previous_median_ms"] == pytest.approx(1.0) and r["previous_speedup"] == pytest.approx(1.0)
        assert 0 <= r["compiled_max_iterations"] <= 50 and 0 <= r["fast_max_iterations"] <= 50
        assert r["compiled_rel_diff_max"] <= 1e-12
        assert r["rel_diff_max"] is not None and r["rel_diff_max"] <= AGREE_RTOL
        assert r["cvxpy_median_ms"] is not None and r["ratio"] is not None
        assert r["fast_max_gap"] <= 1e-8
    table_out = io.StringIO()
    render_fusion_table(rows, Console(file=table_out, width=240))
    assert "fast median" in table_out.getvalue() and "trace_cov" in table_out.getvalue()
    assert "previous / compiled" in table_out.getvalue()


def test_bench_readies_the_compiled_kernels_before_it_times_them(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first compiled call of a process loads (or compiles) its kernels: never inside a timed call."""
    import cic_swarm.bench.fusion as bench

    clock_calls = itertools.count()
    events: list[tuple[str, int]] = []
    real = bench.solve_fast

    def solve(S: Any, objective: str, **kw: Any) -> Any:
        events.append(("compiled" if kw.get("kernels") is not None else "reference", next(clock_calls)))
        return real(S, objective, **kw)

    def clock() -> float:
        events.append(("clock", next(clock_calls)))
        return 0.0

    monkeypatch.setattr(bench, "solve_fast", solve)
    run_fusion_bench(
        dims=(4,),
        neighbours=(2,),
        problems=1,
        repeats=1,
        console=Console(file=io.StringIO()),
        clock=clock,
        cvxpy_time_budget_s=0.01,
    )
    first_clock = next(i for i, (what, _) in enumerate(events) if what == "clock")
    assert [what for what, _ in events[:first_clock]] == ["compiled", "compiled"]


def test_bench_reports_timeouts_and_skips_larger_cells() -> None:
    t0 = time.monotonic()
    rows = run_fusion_bench(
        dims=(4, 8),
        neighbours=(2, 3),
        problems=1,
        repeats=1,
        cvxpy_time_budget_s=0.01,
        console=Console(file=io.StringIO()),
    )
    assert time.monotonic() - t0 < 30.0
    status = {(r["d"], r["k"]): r["cvxpy_status"] for r in rows}
    assert status == {(4, 2): "timeout", (4, 3): "skipped", (8, 2): "skipped", (8, 3): "skipped"}
    assert all(r["cvxpy_median_ms"] is None and r["cvxpy_solved"] == 0 for r in rows)
    out = io.StringIO()
    render_fusion_table(rows, Console(file=out, width=240))
    assert "exceeded (timeout)" in out.getvalue() and "exceeded (skipped)" in out.getvalue()


def test_bench_reports_memory_exhaustion() -> None:
    rows = run_fusion_bench(
        dims=(6,),
        neighbours=(2,),
        problems=1,
        repeats=1,
        cvxpy_memory_budget_mb=64,  # below what the child already maps: the first allocation fails
        cvxpy_time_budget_s=30.0,
        console=Console(file=io.StringIO()),
    )
    assert rows[0]["cvxpy_status"] == "memory"
    assert "RLIMIT_AS = 64 MiB" in rows[0]["cvxpy_detail"]
    assert rows[0]["cvxpy_median_ms"] is None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"objective": "x"}, r"objective must be one of"),
        ({"problems": 0}, r"problems and repeats must be >= 1"),
        ({"cvxpy_time_budget_s": 0.0}, r"cvxpy budgets must be > 0"),
        ({"dims": ()}, r"dims and neighbours must be non-empty"),
    ],
)
def test_bench_rejects_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(FusionError, match=match):
        run_fusion_bench(console=Console(file=io.StringIO()), **kwargs)  # type: ignore[arg-type]


def test_random_problems_are_seeded_and_valid() -> None:
    a, b = random_fusion_problems(3, 10, 4, 2), random_fusion_problems(3, 10, 4, 2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
        assert x.shape == (4, 10, 10)
        np.testing.assert_array_equal(x, x.transpose(0, 2, 1))
        assert np.all(np.linalg.eigvalsh(x) > 0)
    with pytest.raises(FusionError, match=r"needs d, k, block >= 1, got d=0"):
        random_fusion_problem(np.random.default_rng(0), 0, 2)


def test_load_recorded_problems(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    p1, p2 = random_fusion_problem(rng, 4, 2), random_fusion_problem(rng, 6, 3)
    path = tmp_path / "rec.npz"
    np.savez(path, S_10=p2, S_2=p1, meta=np.zeros(1))
    loaded = load_recorded_problems(path)
    assert len(loaded) == 2  # numeric order of n, other arrays ignored
    np.testing.assert_array_equal(loaded[0], p1)
    np.testing.assert_array_equal(loaded[1], p2)
    np.savez(path, S_0=np.zeros((3, 3)))
    with pytest.raises(FusionError, match=r"S_0 must have shape \(k, d, d\), got shape \(3, 3\)"):
        load_recorded_problems(path)
    np.savez(path, P_0=p1)
    with pytest.raises(FusionError, match=r"no arrays named S_<n>"):
        load_recorded_problems(path)
    with pytest.raises(FileNotFoundError):
        load_recorded_problems(tmp_path / "missing.npz")


def test_the_support_counts_the_weights_above_its_tolerance() -> None:
    """fusion.support: the one definition the solvers, the compiled round and the world's records use."""
    from cic_swarm.core.fusion import SUPPORT_TOL, support

    assert support([0.5, SUPPORT_TOL, 0.5]) == 2  # (at the tolerance: out)
    assert support(np.array([0.7, 0.3, 0.0])) == 2
    assert support(np.array([1.0])) == 1
