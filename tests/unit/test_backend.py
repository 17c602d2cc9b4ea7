"""The compiled core (FastCore) against the numpy reference (ReferenceCore), the oracle: 1e-12 relative."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cic_swarm.bench.fusion import random_fusion_problems
from cic_swarm.core import estimator, fusion, kalman, kernels
from cic_swarm.core.backend import BACKENDS, FastCore, PackedHerd, ReferenceCore, core_backend
from cic_swarm.core.control import ICGains
from cic_swarm.core.errors import ConfigError, EstimatorError, FusionError
from cic_swarm.core.estimator import EstimateState
from cic_swarm.core.kalman import InfoPair
from cic_swarm.core.models import (
    SATURATION_GAIN,
    Array,
    EvaderModel,
    HerdModel,
    InverseModel,
    Param,
    register_model,
    unregister_model,
)
from cic_swarm.scenario import load_scenario, loads_scenario, scenario_text
from tests.unit.test_models import herd

FAST = core_backend("fast")
REF = core_backend("reference")
RTOL = 1e-12


def close(a: Array, b: Array, rtol: float = RTOL, scale: float = 0.0) -> bool:
    """|a − b|_max ≤ rtol · max(|b|_max, scale) (relative to the reference's scale)."""
    scale = max(float(np.abs(b).max(initial=0.0)), scale, 1e-300)
    return float(np.abs(np.asarray(a) - b).max(initial=0.0)) <= rtol * scale


def jacobian_scale(model: HerdModel, x: Array, u: Array) -> float:
    """a·b·|∂g|_max: the scale of the saturated Jacobians' round-off. Deep in the saturation D = a b (1 − t²)
    cancels (t ≈ 1), so |∂f| can be ~1e-16 while one ulp of g moves it by ε a b |∂g|; relative to |∂f| alone
    no two summation orders agree there."""
    raw = dataclasses.replace(model, saturation=False)
    _, Jx, Ju = REF.evader_jacobians(raw, x, u)
    ab = model.v_max / np.sqrt(2.0) * SATURATION_GAIN if model.saturation else 1.0
    return float(ab * max(np.abs(Jx).max(), np.abs(Ju).max()))


def spd(rng: np.random.Generator, d: int) -> Array:
    A = rng.normal(size=(d, d))
    out: Array = A @ A.T / d + 0.1 * np.eye(d)
    return out


def test_backends_by_name() -> None:
    assert isinstance(core_backend("reference"), ReferenceCore)
    assert isinstance(core_backend("fast"), FastCore)
    assert core_backend("fast") is core_backend("fast")
    assert {core_backend(n).name for n in BACKENDS} == set(BACKENDS)
    with pytest.raises(ConfigError, match="unknown core backend 'numba'"):
        core_backend("numba")


@settings(max_examples=200, deadline=None)
@given(herd())
def test_velocity_and_jacobians_equal_the_reference(case: tuple[HerdModel, Array, Array]) -> None:
    model, x, u = case
    assert close(FAST.evader_velocity(model, x, u), REF.evader_velocity(model, x, u))
    (f, Jx, Ju), (f_r, Jx_r, Ju_r) = FAST.evader_jacobians(model, x, u), REF.evader_jacobians(model, x, u)
    assert f.shape == f_r.shape and Jx.shape == Jx_r.shape and Ju.shape == Ju_r.shape
    scale = jacobian_scale(model, x, u)
    assert close(f, f_r) and close(Jx, Jx_r, scale=scale) and close(Ju, Ju_r, scale=scale)


@settings(max_examples=200, deadline=None)
@given(herd(), st.integers(0, 2**32 - 1), st.booleans())
@example(
    (
        HerdModel(
            models=(InverseModel(m=2, theta=np.array([1.0, 1.0])),),
            members=(np.array([0, 1]),),
            saturation=False,
            v_max=0.4,
            cohesion=None,
        ),
        np.array([[0.0, -1.25], [0.0, -3.0]]),
        np.array([[0.0, -2.125]]),
    ),
    0,
    False,
)
def test_ic_law_equals_the_reference(case: tuple[HerdModel, Array, Array], seed: int, ff: bool) -> None:
    model, x, u = case
    rng = np.random.default_rng(seed)
    gains = ICGains(feedforward=ff)
    x_ref = x + rng.normal(0.0, 0.5, size=x.shape)
    xd, xdd = rng.normal(0.0, 0.05, size=x.shape), rng.normal(0.0, 0.01, size=x.shape)
    f, J_fx, J_u = REF.evader_jacobians(model, x, u)
    fast = FAST.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, xd, xdd)
    ref = REF.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, xd, xdd)
    assert fast.shape == ref.shape == u.shape
    # Both solve the damped system A w = rhs, A = J_u J_uᵀ + λ I (p = 2M rows), by Cholesky, and return
    # J_uᵀ w. A backward-stable solve returns the w of A + E with ‖E‖ ≲ ε ‖A‖, so each result is off by
    # ≲ ε ‖J_uᵀ A⁻¹‖ ‖A‖ ‖w‖ — and w is large where 2M > 2N (more evader coordinates than herder inputs: J_u J_uᵀ
    # is singular, only λ lifts it, and the right-hand side's part outside J_u's range grows by 1/λ in w before
    # J_uᵀ takes it away again). The case hypothesis found, kept above (a herder midway between two evaders:
    # κ(A) = 1.8e4, ‖w‖ = 9e4), differs by 9.6e-12 (2.5e-11 of the command) against 1.7e-10 from this bound.
    ydot_ref = xd.reshape(-1)
    h = f + gains.F1 * (x - x_ref).reshape(-1) - ydot_ref
    rhs = -gains.F2 * h - (J_fx @ f + gains.F1 * f)
    if ff:
        rhs = rhs + gains.F1 * ydot_ref + xdd.reshape(-1)
    Ju = J_u.reshape(J_u.shape[0], -1)
    A = Ju @ Ju.T + gains.damping * np.eye(Ju.shape[0])
    w = np.linalg.solve(A, rhs)
    gain = float(np.linalg.norm(np.linalg.solve(A, Ju), 2))  # ‖J_uᵀ A⁻¹‖ (A symmetric)
    bound = 8 * np.finfo(float).eps * gain * float(np.linalg.norm(A, 2)) * float(np.linalg.norm(w))
    assert float(np.abs(fast - ref).max()) <= bound + 1e-15, (np.abs(fast - ref).max(), bound)


@settings(max_examples=100, deadline=None)
@given(herd(), st.integers(0, 2**32 - 1))
def test_prediction_equals_the_reference(case: tuple[HerdModel, Array, Array], seed: int) -> None:
    model, x, u = case
    rng = np.random.default_rng(seed)
    d = 2 * (model.M + u.shape[0])
    est = EstimateState(rng.normal(size=d), spd(rng, d))
    f, J_fx, J_u = REF.evader_jacobians(model, x, u)
    udot = rng.normal(0.0, 0.3, size=u.shape)
    fast = FAST.predict(est, f, J_fx, J_u, udot, 0.01, 0.02)
    ref = REF.predict(est, f, J_fx, J_u, udot, 0.01, 0.02)
    assert close(fast.xi, ref.xi) and close(fast.P, ref.P)
    assert np.array_equal(fast.P, fast.P.T)


@pytest.mark.parametrize("v_max", [0.4, 1.0])
def test_clip_speeds_equals_the_reference(v_max: float) -> None:
    rng = np.random.default_rng(3)
    for scale in (0.01, 0.3, 100.0):
        udot = rng.normal(0.0, scale, size=(7, 2))
        assert np.array_equal(FAST.clip_speeds(udot, v_max), REF.clip_speeds(udot, v_max))


@pytest.mark.parametrize("name", ["paper-massive-50x5", "paper-3x3-heterogeneous", "paper-5x5-exponential"])
def test_scenario_herds_equal_the_reference(name: str) -> None:
    """The embedded heterogeneous herd and the 50-evader herd with cohesion, at their starts."""
    sc = load_scenario(name)
    model, x, u = sc.herd_model(), sc.x0(), sc.u0()
    assert PackedHerd.of(model) is not None
    for fast, ref in zip(FAST.evader_jacobians(model, x, u), REF.evader_jacobians(model, x, u), strict=True):
        assert close(fast, ref)


def test_non_finite_prediction_raises_the_reference_error() -> None:
    rng = np.random.default_rng(0)
    model = HerdModel.uniform(2, "inverse")
    x, u = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[3.0, 0.0]])
    f, J_fx, J_u = REF.evader_jacobians(model, x, u)
    P = spd(rng, 6)
    P[0, 0] = np.nan
    with pytest.raises(EstimatorError, match="prediction input"):
        FAST.predict(EstimateState(np.zeros(6), P), f, J_fx, J_u, np.zeros((1, 2)), 0.01, 0.02)


def test_a_model_without_kernel_runs_the_reference() -> None:
    @register_model
    class Linear(EvaderModel):
        name = "test-linear-backend"
        params = (Param("k", 0.5),)
        k: Array

        def velocity(self, x: Array, u: Array) -> Array:
            out: Array = self.k[:, None] * (x - u.mean(axis=0))
            return out

        def linearise(self, x: Array, u: Array):  # type: ignore[no-untyped-def]
            m, N = x.shape[0], u.shape[0]

            def jac(scale: Array | None) -> tuple[Array, Array]:
                s = np.ones((m, 2)) if scale is None else scale
                J_xx = np.zeros((2 * m, 2))
                J_u = np.zeros((2 * m, 2 * N))
                for j in range(m):
                    for a in range(2):
                        J_xx[2 * j + a, a] = s[j, a] * self.k[j]
                        J_u[2 * j + a, a::2] = -s[j, a] * self.k[j] / N
                return J_xx, J_u

            return self.velocity(x, u), jac

    try:
        model = HerdModel.from_evaders([("test-linear-backend", {}), ("inverse", {})])
        assert PackedHerd.of(model) is None
        x, u = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[3.0, 0.0], [0.0, 3.0]])
        for fast, ref in zip(
            FAST.evader_jacobians(model, x, u), REF.evader_jacobians(model, x, u), strict=True
        ):
            assert np.array_equal(fast, ref)
    finally:
        unregister_model("test-linear-backend")


def test_kernel_model_codes() -> None:
    sc = load_scenario("paper-3x3-heterogeneous")
    packed = PackedHerd.of(sc.herd_model())
    assert packed is not None
    assert packed.kind.tolist() == [kernels.INVERSE, kernels.INVERSE, kernels.EXPONENTIAL]


def test_scenario_core_backend_is_parsed_and_injected() -> None:
    base = scenario_text("paper-cic-5x5-inverse")
    assert load_scenario("paper-cic-5x5-inverse").core == "fast"
    sc = loads_scenario(base + '\n[core]\nbackend = "reference"\n')
    assert sc.core == "reference" and sc.core_backend() is REF
    assert sc.make_controller().core is REF  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match=r"core\.backend"):
        loads_scenario(base + '\n[core]\nbackend = "numba"\n')
    with pytest.raises(ConfigError, match=r"core\.threads"):
        loads_scenario(base + "\n[core]\nthreads = 2\n")


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**16),
    st.sampled_from([4, 12, 20]),
    st.integers(2, 6),
    st.sampled_from(["trace_cov", "logdet"]),
)
def test_fusion_kernels_equal_the_reference(seed: int, d: int, k: int, objective: str) -> None:
    """The compiled derivative, value and QP evaluations, and the whole Newton solve, against fusion.py's."""
    S = random_fusion_problems(seed, d, k, 1)[0]
    lam = np.random.default_rng(seed).dirichlet(np.ones(k))
    fast, ref = FAST.fusion_derivatives(S, lam, objective), fusion._derivatives(S, lam, objective)  # type: ignore[attr-defined]
    assert fast is not None and ref is not None
    assert abs(fast[0] - ref[0]) <= RTOL * abs(ref[0])
    assert close(fast[1], ref[1]) and close(fast[2], ref[2])
    assert abs(fast[3] - ref[3]) <= RTOL * float(np.abs(ref[1]).max())
    assert FAST.fusion_value(S, lam, objective) == pytest.approx(fusion._value(S, lam, objective), rel=RTOL)  # type: ignore[attr-defined]
    H, g = ref[2] + 1e-12 * np.eye(k), ref[1] - float(ref[1] @ lam)
    assert close(FAST.simplex_qp(H, g, lam), fusion._simplex_qp(H, g, lam), rtol=1e-9)  # type: ignore[attr-defined]
    a = fusion.solve_fast(S, objective, kernels=FAST.newton)  # type: ignore[attr-defined]
    b = fusion.solve_fast(S, objective)
    assert a.objective == pytest.approx(b.objective, rel=RTOL)
    assert np.abs(a.lam - b.lam).max() <= 1e-9
    assert a.gap <= 1e-10 * max(1.0, abs(a.objective)) or a.gap <= 2 * b.gap


def test_fusion_value_off_the_cone_and_singular_fallbacks() -> None:
    S = np.stack([np.diag([1.0, 1.0]), np.diag([1.0, 1.0])])
    assert FAST.fusion_value(S, np.array([0.0, 0.0]), "trace_cov") == np.inf  # type: ignore[attr-defined]
    assert FAST.fusion_value(S, np.array([0.0, 0.0]), "logdet") == -np.inf  # type: ignore[attr-defined]
    assert FAST.fusion_derivatives(S, np.array([0.0, 0.0]), "trace_cov") is None  # type: ignore[attr-defined]
    H = np.zeros((2, 2))  # a singular KKT matrix: the reference's least-squares fallback
    g, lam = np.array([1.0, -1.0]), np.array([0.5, 0.5])
    assert np.array_equal(FAST.simplex_qp(H, g, lam), fusion._simplex_qp(H, g, lam))  # type: ignore[attr-defined]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([2, 12, 20]), st.integers(1, 6), st.floats(0.0, 1e-9))
def test_the_compiled_stack_check_equals_the_reference(seed: int, d: int, k: int, skew: float) -> None:
    """The priors' checks in one kernel: the same symmetrised stack, bit for bit, as fusion._as_stack."""
    S = random_fusion_problems(seed, d, k, 1)[0] if k > 1 else random_fusion_problems(seed, d, 2, 1)[0][:1]
    # within the symmetry tolerance (relative to each prior's scale: a small prior's absolute skew of 1e-9
    # can exceed it, which both reject), so accepted and symmetrised
    S = S + skew * np.abs(S).max(axis=(1, 2))[:, None, None] * np.triu(np.ones((d, d)))
    got = FAST.prior_stack(S)  # type: ignore[attr-defined]
    assert got is not None and np.array_equal(got, fusion._as_stack(S))  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda S: S.__setitem__((1, 0, 0), np.nan), r"S_stack\[1\] has a non-finite entry"),
        (lambda S: S.__setitem__((2, 0, 1), S[2, 0, 1] + 1.0), r"S_stack\[2\] is not symmetric"),
        (lambda S: S.__setitem__(1, -S[1]), r"S_stack\[1\] is not positive definite"),
    ],
)
def test_a_bad_stack_raises_the_reference_error_through_the_compiled_check(edit: Any, message: str) -> None:
    S = random_fusion_problems(3, 6, 3, 1)[0].copy()
    edit(S)
    assert FAST.prior_stack(S) is None  # type: ignore[attr-defined]
    for kern in (FAST.newton, FAST.quasi_newton, None):  # type: ignore[attr-defined]
        with pytest.raises(FusionError, match=message):
            fusion.solve_fast(S, "trace_cov", kernels=kern)
    with pytest.raises(FusionError, match=message):
        fusion.fuse(S, None, "trace_cov", "fast", kernels=FAST.newton)  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["paper-cic-5x5-inverse", "paper-cic-5x5-exponential"])
@pytest.mark.parametrize("feedforward", [False, True])
def test_fused_plan_equals_the_steps_one_by_one(name: str, feedforward: bool) -> None:
    """HerderCore.plan through FastCore.ic_plan (one compiled call per stretch) against the same steps run
    one by one on the reference core: the own commands, the estimate at the end and the kept one."""
    from cic_swarm.agent.herder import HerderCore

    base = load_scenario(name)
    control = dataclasses.replace(base.control, feedforward=feedforward)
    fast_core = HerderCore(dataclasses.replace(base, control=control, core="fast"), 2)
    ref_core = HerderCore(dataclasses.replace(base, control=control, core="reference"), 2)
    for k in (0, 10, 20):
        rows_f, kept_f = fast_core.plan(k, 10, k * base.dt_s, keep_at=k + 10)
        rows_r, kept_r = ref_core.plan(k, 10, k * base.dt_s, keep_at=k + 10)
        assert close(np.array(rows_f), np.array(rows_r))
        assert kept_f is not None and kept_r is not None
        assert close(kept_f.xi, kept_r.xi) and close(kept_f.P, kept_r.P)
        assert fast_core.est is not None and ref_core.est is not None
        assert close(fast_core.est.xi, ref_core.est.xi) and close(fast_core.est.P, ref_core.est.P)
    rows_f, kept_f = fast_core.plan(30, 4, 0.3, keep_at=31)
    rows_r, kept_r = ref_core.plan(30, 4, 0.3, keep_at=31)
    assert len(rows_f) == 4 and kept_f is not None and kept_r is not None and close(kept_f.P, kept_r.P)
    assert fast_core.plan(34, 2, 0.34)[1] is None
    assert fast_core._fused_plan(36, 3, 0.36, None) is not None  # the compiled stretch did run
    assert ref_core._fused_plan(36, 3, 0.36, None) is None


def test_reference_core_has_no_fused_plan() -> None:
    sc = load_scenario("paper-cic-5x5-inverse")
    assert REF.ic_plan(sc.herd_model(), sc.gains(), None) is None  # type: ignore[arg-type]


def test_a_ctrl_c_inside_a_kernel_is_the_interrupt_not_an_internal_error() -> None:
    """numba turns a KeyboardInterrupt raised while a kernel calls back into Python into ``SystemError: …
    returned a result with an exception set`` (seen: Ctrl-C of `sim` ended as exit 3, "a bug in cic-swarm")."""
    from cic_swarm.core.backend import _call

    def interrupted(*_args: object) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise SystemError("CPUDispatcher(<function k>) returned a result with an exception set") from e

    def broken(*_args: object) -> None:
        raise SystemError("a real one")

    with pytest.raises(KeyboardInterrupt):
        _call(interrupted, np.zeros(2))
    with pytest.raises(SystemError, match="a real one"):
        _call(broken, np.zeros(2))


def _round_pairs(seed: int, d: int, k: int, identical: int) -> list[InfoPair]:
    """k trusted pairs: priors of a random fusion problem (the first ``identical`` + 1 equal), measurements
    of a few coordinates each."""
    rng = np.random.default_rng([seed, d, k, identical])
    S = random_fusion_problems(seed, d, k, 1)[0]
    for j in range(1, identical + 1):
        S[j] = S[0]
    pairs = []
    for j in range(k):
        H = np.eye(d)[rng.choice(d, size=min(4, d), replace=False)]
        C = H.T @ H / 0.05
        pairs.append(
            InfoPair(c=H.T @ rng.normal(size=H.shape[0]) / 0.05, C=C, s=S[j] @ rng.normal(size=d), S=S[j])
        )
    return pairs


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**16),
    st.sampled_from([4, 12, 20]),
    st.integers(2, 6),
    st.integers(0, 5),
    st.sampled_from(["trace_cov", "logdet"]),
    st.booleans(),
    st.booleans(),
)
@example(1, 20, 5, 4, "trace_cov", False, True)  # every prior identical: the uniform λ
@example(2, 20, 5, 2, "trace_cov", True, True)  # groups of identical priors, a warm start, ids unsorted
def test_the_fused_round_equals_the_reference_round(
    seed: int, d: int, k: int, identical: int, objective: str, warm: bool, shuffled: bool
) -> None:
    """FastCore.codkf_update's one compiled call (codkf_round) against kalman.codkf_update — with the compiled
    fusion (the path it replaces) and with the numpy reference — on the same trusted pairs."""
    pairs = _round_pairs(seed, d, k, min(identical, k - 1))
    ids = list(range(k))
    if shuffled:
        ids = [int(v) for v in np.random.default_rng(seed).permutation(k) + 3]
    lam0 = np.random.default_rng(seed + 1).dirichlet(np.ones(k)) if warm else None
    got = FAST.codkf_update(pairs, objective, "fast", lam0, ids, validate=False)
    # the same iteration as the compiled fusion (to round-off), and the numpy reference's Newton (another
    # method stopping on the same 1e-10 gap: λ, and what follows from it, agree to ≈ 1e-10)
    for kern, rtol in ((FAST.newton, RTOL), (None, 1e-9)):  # type: ignore[attr-defined]
        want = kalman.codkf_update(pairs, objective, "fast", lam0, ids, validate=False, kernels=kern)
        assert close(got[0], want[0], rtol=1e-9) and close(got[1], want[1], rtol=1e-9)
        assert np.abs(got[2].lam - want[2].lam).max() <= 1e-9
        assert close(got[2].S, want[2].S, rtol) and close(got[2].s, want[2].s, rtol)
        assert got[2].objective == pytest.approx(want[2].objective, rel=1e-9)
        assert got[2].support == want[2].support and got[2].solver == "fast"
        assert got[2].gap <= 1e-10 * max(1.0, abs(got[2].objective)) or got[2].gap <= 2 * want[2].gap + 1e-15


def test_the_fused_round_hands_back_what_it_does_not_compute() -> None:
    """One pair, trace_info, the validating path and malformed ids or lam0 take kalman.codkf_update's way
    (its results and its errors)."""
    pairs = _round_pairs(0, 12, 3, 0)
    one = FAST.codkf_update(pairs[:1], validate=False)
    assert np.array_equal(one[0], kalman.codkf_update(pairs[:1], validate=False)[0])
    info = FAST.codkf_update(pairs, "trace_info", validate=False)
    assert np.array_equal(info[2].lam, kalman.codkf_update(pairs, "trace_info", validate=False)[2].lam)
    with pytest.raises(ValueError, match="distinct"):
        FAST.codkf_update(pairs, ids=[0, 0, 1], validate=False)
    with pytest.raises(FusionError, match="non-finite"):
        FAST.codkf_update(pairs, lam0=np.array([np.nan, 0.5, 0.5]), validate=False)
    bad = [pairs[0], InfoPair(c=pairs[1].c, C=pairs[1].C, s=pairs[1].s, S=-np.eye(12))]
    with pytest.raises(FusionError):
        FAST.codkf_update(bad, validate=False)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([2, 12, 20, 110]))
def test_the_own_pair_equals_the_reference(seed: int, d: int) -> None:
    """FastCore.make_info_pair (S̄, s̄ from one compiled call) against estimator.make_info_pair."""
    rng = np.random.default_rng(seed)
    est = EstimateState(rng.normal(size=d), spd(rng, d))
    c = rng.normal(size=d)
    C = np.diag(rng.uniform(0.0, 2.0, size=d))
    got = FAST.make_info_pair(est, (c, C), validate=False)
    want = estimator.make_info_pair(est, (c, C), validate=False)
    assert got.c is c and got.C is C
    assert close(got.S, want.S, rtol=1e-9) and np.array_equal(got.S, got.S.T)
    assert close(got.s, want.s, rtol=1e-9, scale=float(np.abs(want.S).max() * np.abs(est.xi).max()))


def test_an_own_pair_it_cannot_make_raises_the_reference_error() -> None:
    est = EstimateState(np.zeros(4), -np.eye(4))
    c, C = np.zeros(4), np.zeros((4, 4))
    with pytest.raises(EstimatorError, match="P_bar"):
        FAST.make_info_pair(est, (c, C), validate=False)
    with pytest.raises(EstimatorError, match="prior mean"):
        FAST.make_info_pair(EstimateState(np.full(4, np.nan), np.eye(4)), (c, C), validate=False)


@pytest.mark.parametrize(
    "name", ["paper-5x5-inverse", "paper-5x5-exponential", "paper-3x3-heterogeneous", "paper-massive-50x5"]
)
def test_the_plant_step_equals_the_reference(name: str) -> None:
    """FastCore.plant_step (one compiled call) against the numpy step, on each scenario's herd, with speeds
    beyond v_max among the commands (the clip)."""
    sc = load_scenario(name)
    model, rng = sc.herd_model(), np.random.default_rng(7)
    x, u = sc.x0(), sc.u0()
    udot = rng.normal(scale=2.0 * sc.v_max, size=u.shape)
    got = FAST.plant_step(model, x, u, udot, sc.dt_s, sc.v_max)
    want = REF.plant_step(model, x, u, udot, sc.dt_s, sc.v_max)
    assert close(got[0], want[0]) and close(got[1], want[1])
    assert np.all(np.hypot(*(got[1] - u).T) <= sc.dt_s * sc.v_max * (1 + 1e-12))


def test_nees_equals_the_reference() -> None:
    rng = np.random.default_rng(3)
    est = EstimateState(rng.normal(size=20), spd(rng, 20))
    x, u = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    assert FAST.nees(est, x, u) == pytest.approx(REF.nees(est, x, u), rel=1e-10)
    with pytest.raises(EstimatorError, match="positive definite"):
        FAST.nees(EstimateState(est.xi, -np.eye(20)), x, u)
