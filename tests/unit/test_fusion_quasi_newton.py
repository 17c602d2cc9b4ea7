"""The compiled fusion's quasi-Newton path (kernels.fusion_quasi_newton from kernels.fusion_start: FastCore.quasi_newton,
and FastCore.newton from kernels.QUASI_NEWTON_MIN_DIM on) against the numpy reference Newton solver (fusion.solve_fast, the oracle) and the previous
compiled Newton kernel: the same optimum (f within 1e-9 relative), the gap certified exactly at the returned λ,
the same public behaviour (warm start, identical priors, k = 1, the stopping rule), and its building blocks
against their numpy definitions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from cic_swarm.bench.fusion import random_fusion_problem, random_fusion_problems
from cic_swarm.core import fusion, kernels
from cic_swarm.core.backend import FastCore, core_backend
from cic_swarm.core.fusion import optimality_gap, solve_fast

Array = NDArray[np.float64]

FAST = core_backend("fast")
assert isinstance(FAST, FastCore)
NEW = FAST.quasi_newton
PREVIOUS = FAST.newton_previous
F_RTOL = 1e-9  # issue 13: the new path's objective within 1e-9 of the reference's
GAP_TOL = 1e-10  # the solvers' default relative gap tolerance
SMOOTH = ("trace_cov", "logdet")
CODE = {"trace_cov": kernels.TRACE_COV, "logdet": kernels.LOGDET}


def wishart_stack(rng: np.random.Generator, d: int, k: int, decades: float) -> Array:
    """k generic SPD matrices (not CIC-like): random orientation each, spectrum over ``decades`` decades."""
    out = np.empty((k, d, d))
    for j in range(k):
        U = np.linalg.qr(rng.standard_normal((d, d)))[0]
        S = (U * 10.0 ** rng.uniform(-decades, 0.0, d)) @ U.T
        out[j] = 0.5 * (S + S.T)
    return out


def assert_same_optimum(S: Array, objective: str, lam0: Array | None = None) -> tuple[int, int]:
    """The new path, the reference and the previous compiled kernel reach the same f; the new gap is the
    exact certificate at its λ and meets the tolerance. Returns (new steps, reference iterations)."""
    new = solve_fast(S, objective, lam0=lam0, kernels=NEW)
    ref = solve_fast(S, objective, lam0=lam0)
    old = solve_fast(S, objective, lam0=lam0, kernels=PREVIOUS)
    scale = abs(ref.objective)
    assert abs(new.objective - ref.objective) <= F_RTOL * scale, (new.objective, ref.objective)
    assert abs(new.objective - old.objective) <= F_RTOL * scale, (new.objective, old.objective)
    # f evaluated exactly at the returned λ (by the kernel: the same value up to the summation order)
    assert new.objective == pytest.approx(fusion.objective_value(S, new.lam, objective), rel=1e-10)
    # the certificate: the reference's own gap at the returned λ (same value to round-off), within tolerance
    exact_gap = optimality_gap(S, new.lam, objective)
    assert abs(new.gap - exact_gap) <= 1e-12 * max(1.0, scale) + 1e-6 * exact_gap
    assert new.gap <= GAP_TOL * max(1.0, abs(new.objective))
    # convexity: f(λ_new) − f* ≤ gap, so f(λ_new) ≤ f(λ_ref) + gap_new and vice versa
    sign = 1.0 if objective == "trace_cov" else -1.0
    assert sign * (new.objective - ref.objective) <= new.gap + 1e-10 * scale
    assert sign * (ref.objective - new.objective) <= ref.gap + 1e-10 * scale
    assert new.lam.min() >= 0.0 and abs(new.lam.sum() - 1.0) <= 1e-12
    return new.iterations, ref.iterations


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**16),
    st.sampled_from([4, 12, 20, 40]),
    st.integers(2, 6),
    st.sampled_from(SMOOTH),
    st.booleans(),
)
def test_quasi_newton_reaches_the_reference_optimum(
    seed: int, d: int, k: int, objective: str, cic: bool
) -> None:
    rng = np.random.default_rng(seed)
    S = random_fusion_problem(rng, d, k) if cic else wishart_stack(rng, d, k, rng.uniform(0.5, 4.0))
    assert_same_optimum(S, objective)


@pytest.mark.parametrize("objective", SMOOTH)
@pytest.mark.parametrize("k", [2, 3, 5, 6])
def test_quasi_newton_at_the_bench_size(objective: str, k: int) -> None:
    """d = 110 (the 50×5 CIC state), the bench's own problems: same optimum, fewer products than Newton."""
    for S in random_fusion_problems(0, 110, k, 2):
        steps, newton = assert_same_optimum(S, objective)
        assert steps <= 16
        # a Newton step costs 2k + 3 d×d products, a quasi-Newton step ≈ 3: the new path must need fewer
        assert 3 * (steps + 1) < (2 * k + 3) * (newton + 1)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([6, 20, 40]), st.integers(2, 6), st.sampled_from(SMOOTH))
def test_quasi_newton_from_a_warm_start(seed: int, d: int, k: int, objective: str) -> None:
    """Any λ₀ (the simplex's interior, a vertex, a face) converges to the same optimum."""
    rng = np.random.default_rng(seed)
    S = random_fusion_problem(rng, d, k)
    lam0 = rng.dirichlet(np.ones(k))
    assert_same_optimum(S, objective, lam0=lam0)
    vertex = np.zeros(k)
    vertex[int(rng.integers(k))] = 1.0
    assert_same_optimum(S, objective, lam0=vertex)


@pytest.mark.parametrize("objective", SMOOTH)
def test_warm_started_quasi_newton_needs_few_steps(objective: str) -> None:
    """The run's case: last round's λ on slightly moved priors; spec §6: ≤ 3 iterations per warm start."""
    rng = np.random.default_rng(21)
    for d in (20, 110):
        total = 0
        for _ in range(5):
            S = random_fusion_problem(rng, d, 5)
            previous = solve_fast(S, objective, kernels=NEW)
            S_next = S * (1.0 + 1e-3 * rng.standard_normal((5, 1, 1)))
            warm = solve_fast(S_next, objective, lam0=previous.lam, kernels=NEW)
            ref = solve_fast(S_next, objective)
            assert abs(warm.objective - ref.objective) <= F_RTOL * abs(ref.objective)
            assert warm.gap <= GAP_TOL * max(1.0, abs(warm.objective))
            total += warm.iterations
        assert total <= 3 * 5


@pytest.mark.parametrize("objective", SMOOTH)
def test_ill_conditioned_priors(objective: str) -> None:
    """Condition numbers up to 1e10 (spectra over 10 decades), and priors that nearly coincide."""
    rng = np.random.default_rng(7)
    for d, k in ((8, 3), (20, 5), (40, 4)):
        assert_same_optimum(wishart_stack(rng, d, k, 10.0), objective)
        base = wishart_stack(rng, d, 1, 6.0)[0]
        near = np.stack([base * (1.0 + 1e-7 * j) for j in range(k)])  # distinct, almost identical
        assert_same_optimum(near, objective)


def test_a_start_worse_than_uniform_is_not_taken() -> None:
    """Generic priors whose diagonals say little: the surrogate's optimum sits on a near-singular face
    (f ≈ 3× that of the uniform λ here); the solver starts from the uniform λ instead and still converges."""
    S = wishart_stack(np.random.default_rng(7), 40, 4, 10.0)
    start = FAST.fusion_start(S, "trace_cov")
    f_uniform = fusion.objective_value(S, np.full(4, 0.25), "trace_cov")
    assert fusion.objective_value(S, start, "trace_cov") > 2 * f_uniform
    capped = solve_fast(S, "trace_cov", max_iter=0, kernels=NEW)
    np.testing.assert_array_equal(capped.lam, np.full(4, 0.25))
    assert_same_optimum(S, "trace_cov")


@pytest.mark.parametrize("objective", SMOOTH)
def test_single_and_identical_priors(objective: str) -> None:
    rng = np.random.default_rng(3)
    one = solve_fast(wishart_stack(rng, 10, 1, 2.0), objective, kernels=NEW)
    assert one.lam.tolist() == [1.0] and one.iterations == 0
    same = np.repeat(wishart_stack(rng, 10, 1, 2.0), 4, axis=0)
    res = solve_fast(same, objective, kernels=NEW)
    np.testing.assert_array_equal(res.lam, np.full(4, 0.25))
    # a duplicated prior shares its weight equally, as in the reference
    S = random_fusion_problem(rng, 12, 3)
    dup = np.concatenate([S, S[1:2]])
    new, ref = solve_fast(dup, objective, kernels=NEW), solve_fast(dup, objective)
    assert new.lam[1] == new.lam[3]
    assert abs(new.objective - ref.objective) <= F_RTOL * abs(ref.objective)
    np.testing.assert_allclose(new.lam, ref.lam, atol=1e-6)


def test_diagonal_priors_are_solved_by_the_start() -> None:
    """On diagonal priors the surrogate is the objective itself: its optimum needs no quasi-Newton step."""
    rng = np.random.default_rng(11)
    for objective in SMOOTH:
        S = np.stack([np.diag(10.0 ** rng.uniform(-2.0, 2.0, 30)) for _ in range(5)])
        lam0 = FAST.fusion_start(S, objective)
        assert lam0.min() >= 0.0 and abs(lam0.sum() - 1.0) <= 1e-12
        res = solve_fast(S, objective, kernels=NEW)
        assert res.iterations == 0
        ref = solve_fast(S, objective)
        assert abs(res.objective - ref.objective) <= F_RTOL * abs(ref.objective) and ref.iterations > 0


def test_stopping_rule_and_safety_net() -> None:
    S = random_fusion_problem(np.random.default_rng(8), 40, 5)
    loose = solve_fast(S, "trace_cov", gap_tol=1e-2, kernels=NEW)
    tight = solve_fast(S, "trace_cov", gap_tol=1e-13, kernels=NEW)
    assert loose.gap <= 1e-2 * max(1.0, abs(loose.objective))
    assert tight.gap <= 1e-13 * max(1.0, abs(tight.objective))
    assert loose.iterations < tight.iterations
    capped = solve_fast(S, "trace_cov", max_iter=0, kernels=NEW)  # no step: the start, its honest gap
    assert capped.iterations == 0
    start, uniform = FAST.fusion_start(S, "trace_cov"), np.full(5, 0.2)
    f_start, f_uniform = (fusion.objective_value(S, w, "trace_cov") for w in (start, uniform))
    assert f_start < f_uniform  # CIC-like: the surrogate's optimum is the better start, and is kept
    np.testing.assert_array_equal(capped.lam, start)
    assert capped.gap == pytest.approx(optimality_gap(S, capped.lam, "trace_cov"), rel=1e-9)


def test_start_off_the_cone_hands_back_to_the_reference() -> None:
    S = random_fusion_problem(np.random.default_rng(1), 6, 3)
    # a warm start off the PD cone (S(0) = 0): None, and fusion.solve_fast then runs the reference
    assert FAST.fusion_quasi_newton(S, "trace_cov", np.zeros(3), GAP_TOL, 50, warm=True) is None
    # a cold start off the cone is replaced by the uniform λ
    cold = FAST.fusion_quasi_newton(S, "trace_cov", np.zeros(3), GAP_TOL, 50, warm=False)
    assert cold is not None
    assert cold[2] == pytest.approx(solve_fast(S, "trace_cov").objective, rel=F_RTOL)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([3, 20, 110]), st.integers(1, 6), st.sampled_from(SMOOTH))
def test_building_blocks_equal_their_definitions(seed: int, d: int, k: int, objective: str) -> None:
    """First order, value, exact Hessian, L⁻¹, LᵀL and the surrogate against numpy (1e-12 relative)."""
    rng = np.random.default_rng(seed)
    S = random_fusion_problem(rng, d, k)
    lam = rng.dirichlet(np.ones(k))
    code = CODE[objective]
    value, g, gap, P, ok = kernels._first_order(S, lam, code)
    ref = fusion._first_order(S, lam, objective)
    assert ok and ref is not None
    assert value == pytest.approx(ref[0], rel=1e-12)
    np.testing.assert_allclose(g, ref[1], rtol=1e-11, atol=1e-12 * np.abs(ref[1]).max())
    assert abs(gap - ref[2]) <= 1e-11 * np.abs(ref[1]).max()
    np.testing.assert_allclose(P, ref[3], rtol=0, atol=1e-11 * np.abs(ref[3]).max())
    assert np.array_equal(P, P.T)
    v, pd = kernels._value_rows(S, lam, code)
    assert pd and v == pytest.approx(fusion._value(S, lam, objective), rel=1e-12)
    der = fusion._derivatives(S, lam, objective)
    assert der is not None
    H = kernels._exact_hessian(S, P, code)
    np.testing.assert_allclose(H, der[2], rtol=0, atol=1e-11 * np.abs(der[2]).max())
    L = np.linalg.cholesky(fusion._fused(S, lam))
    X = kernels._lower_inverse_rows(L)
    np.testing.assert_allclose(X @ L, np.eye(d), rtol=0, atol=1e-9)
    np.testing.assert_allclose(kernels._gram_lower(X), X.T @ X, rtol=0, atol=1e-12 * np.abs(X.T @ X).max())
    # the surrogate: f, g, H of Σ_a 1/s_a (trace_cov) or −Σ_a log s_a (logdet), s = Σ_j λ_j diag(S_j)
    D = np.einsum("jaa->ja", S)
    fs, gs, Hs = kernels._surrogate(np.ascontiguousarray(D), lam, code)
    s = lam @ D
    if objective == "trace_cov":
        want = (np.sum(1 / s), -(D / s**2).sum(1), 2 * (D / s**3) @ D.T)
    else:
        want = (-np.sum(np.log(s)), -(D / s).sum(1), (D / s**2) @ D.T)
    assert fs == pytest.approx(want[0], rel=1e-12)
    np.testing.assert_allclose(gs, want[1], rtol=1e-12)
    np.testing.assert_allclose(Hs, want[2], rtol=1e-12)


def test_off_the_cone_first_order_and_value() -> None:
    S = np.stack([np.eye(2), np.eye(2)])
    assert not kernels._first_order(S, np.zeros(2), kernels.TRACE_COV)[4]
    assert not kernels._value_rows(S, np.zeros(2), kernels.LOGDET)[1]


def test_the_runs_fusion_is_newton_below_the_quasi_newton_dimension_and_quasi_newton_from_it() -> None:
    """FastCore.newton (what the runs use) is the previous exact Newton at d = 20 and the quasi-Newton
    iteration at d = 110 — the same λ bit for bit as each, cold and warm."""
    for d, same in ((20, PREVIOUS), (110, NEW)):
        assert (d >= kernels.QUASI_NEWTON_MIN_DIM) == (same is NEW)
        S = random_fusion_problems(5, d, 4, 1)[0]
        for lam0 in (None, np.array([0.1, 0.2, 0.3, 0.4])):
            got = fusion.solve_fast(S, "trace_cov", lam0=lam0, kernels=FAST.newton)
            want = fusion.solve_fast(S, "trace_cov", lam0=lam0, kernels=same)
            assert np.array_equal(got.lam, want.lam) and got.iterations == want.iterations
