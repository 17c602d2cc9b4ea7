"""Prior fusion of the CO-DKF under unknown correlations (spec co-dkf.md §3 step 4 and §4).

Herder i holds the prior informations ``S_j = P̄_j⁻¹`` of its neighbours j ∈ J_i (itself included) and
chooses weights λ on the simplex Δ = {λ ≥ 0, Σ λ_j = 1}:

    S(λ) = Σ_j λ_j S_j,   P(λ) = S(λ)⁻¹,   s(λ) = Σ_j λ_j s_j                    (covariance intersection)

For ANY λ ∈ Δ, P(λ) bounds the true error covariance whatever the cross-correlations, so the objective only
decides how tight the bound is (spec §4, L-CSS 2023 Table I):

=============  ==================================  ==============================================
objective      program over Δ                      Frank–Wolfe gap (≥ f(λ) − f*)
=============  ==================================  ==============================================
``trace_info`` max Tr S(λ)          (paper eq. 9)  max_j Tr S_j − Σ_j λ_j Tr S_j
``trace_cov``  min Tr S(λ)⁻¹        (trace CI)     max_j Tr(P S_j P) − Tr P
``logdet``     max log det S(λ)     (det. CI)      max_j Tr(P S_j) − d
=============  ==================================  ==============================================

Two solvers: :func:`solve_fast` (closed form for ``trace_info``; Newton with an exact active-set QP step on Δ
for the others, warm-started, stopped on the gap) and :func:`solve_cvxpy` (the LMI programs through CVXPY and
Clarabel, the reference cross-check). :func:`fuse` validates, dispatches, and adds the information vector.

Tie-breaks (spec §3, round 0): ``trace_info`` picks the lowest stack index among the priors of largest trace
(within a relative tolerance, so identical priors tie exactly); ``trace_cov`` and ``logdet`` give identical
priors equal shares of their weight, so identical priors everywhere give the uniform λ. Stack the neighbours
in ascending herder index so that "lowest stack index" means "lowest herder index".

This module is pure numpy/scipy (CVXPY is imported lazily by :func:`solve_cvxpy` only); it does no I/O.
"""

from __future__ import annotations

import importlib
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg.lapack
from numpy.typing import ArrayLike, NDArray

from cic_swarm.core.errors import FusionError

Array = NDArray[np.float64]

Objective = Literal["trace_info", "trace_cov", "logdet"]
SolverName = Literal["fast", "cvxpy"]

OBJECTIVES: tuple[str, ...] = ("trace_info", "trace_cov", "logdet")
"""Accepted objective names; ``trace_cov`` is the default (the MSE reading of the paper, spec §4)."""

SOLVERS: tuple[str, ...] = ("fast", "cvxpy")
"""Accepted solver names; ``fast`` is the default, ``cvxpy`` the SDP reference."""

SUPPORT_TOL = 1e-9
"""A weight λ_j counts in the support when λ_j > SUPPORT_TOL (:func:`support`)."""


def support(lam: ArrayLike) -> int:
    """The number of weights in the support: λ_j > :data:`SUPPORT_TOL` (a handful of them: Python floats)."""
    values = lam.tolist() if isinstance(lam, np.ndarray) else np.asarray(lam, dtype=float).tolist()
    return sum(1 for v in values if v > SUPPORT_TOL)


TIE_RTOL = 1e-12
"""Relative tolerance under which two traces tie (``trace_info``) or two priors are identical."""

SYMMETRY_RTOL = 1e-8
"""max |S − Sᵀ| ≤ SYMMETRY_RTOL · max |S| is accepted as symmetric (and S is then symmetrised)."""

_SIMPLEX_ATOL = 1e-8
_ARMIJO = 1e-4
_GAP_HALVINGS = 30
_ROUNDOFF = 64.0 * float(np.finfo(np.float64).eps)

QPSolver = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]
"""The Newton step's QP on the simplex, (H, g, λ) → δ (:func:`_simplex_qp`)."""
Derivatives = Callable[
    [NDArray[np.float64], NDArray[np.float64], str], "tuple[float, Any, Any, float] | None"
]
"""(S, λ, objective) → (f, g, H, gap) at λ, or None off the PD cone (:func:`_derivatives`)."""
Value = Callable[[NDArray[np.float64], NDArray[np.float64], str], float]
"""(S, λ, objective) → the natural f at λ, ±inf off the PD cone (:func:`_natural_value` of :func:`_fused`)."""
Newton = Callable[
    [NDArray[np.float64], str, NDArray[np.float64], float, int, bool], "tuple[Any, int, float, float] | None"
]
"""(S, objective, λ₀, gap_tol, max_iter, warm) → (λ, iterations, f, gap) or None (:attr:`NewtonKernels.newton`)."""
Start = Callable[[NDArray[np.float64], str], NDArray[np.float64]]
"""(S, objective) → a cold start λ₀ (k,) on the simplex (:attr:`NewtonKernels.start`)."""
StackCheck = Callable[[NDArray[np.float64]], "NDArray[np.float64] | None"]
"""(k, d, d) float64 S → symmetrised S, or None where a check fails (:attr:`NewtonKernels.check`)."""

_potrf = scipy.linalg.lapack.dpotrf
"""LAPACK dpotrf: the Cholesky factor of a symmetric positive definite matrix."""
_trtri = scipy.linalg.lapack.dtrtri
"""LAPACK dtrtri: the inverse of a triangular matrix."""
_gesv = scipy.linalg.lapack.dgesv
"""LAPACK dgesv: solves A X = B by LU with partial pivoting."""


@dataclass(frozen=True)
class FusionResult:
    """Outcome of one prior fusion (spec §3 step 4).

    Attributes
    ----------
    lam : (k,) weights on the simplex, in the order of the stack.
    S : (d, d) fused information Σ_j λ_j S_j (symmetric positive definite).
    s : (d,) fused information vector Σ_j λ_j s_j, or None when no vectors were given.
    objective : f(λ) in its natural sense: ``trace_info`` → Tr S, ``trace_cov`` → Tr S⁻¹,
        ``logdet`` → log det S. Always evaluated exactly at ``lam``, never a solver's report.
    gap : Frank–Wolfe certificate, ≥ 0 and ≥ |f(λ) − f*| (table of spec §4).
    support : number of weights λ_j > 1e-9.
    iterations : Newton iterations (``fast`` on the reference evaluations), quasi-Newton steps (``fast`` on
        the compiled core's, :func:`cic_swarm.core.kernels.fusion_quasi_newton`) or interior-point iterations
        (``cvxpy``); 0 for closed forms.
    solver : ``"fast"`` or ``"cvxpy"``.
    """

    lam: np.ndarray
    S: np.ndarray
    s: np.ndarray | None
    objective: float
    gap: float
    support: int
    iterations: int
    solver: str


# --------------------------------------------------------------------------------------------------------
# validation


def _as_stack(S_stack: ArrayLike, check: StackCheck | None = None) -> Array:
    """Validate a (k, d, d) stack of symmetric positive definite matrices; return it symmetrised (a copy).
    ``check``: the same checks compiled (:attr:`NewtonKernels.check`); where it fails, the checks below run
    and name the failure."""
    try:
        S = np.array(S_stack, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FusionError(f"S_stack must be a numeric (k, d, d) array: {exc}") from exc
    if S.ndim != 3 or S.shape[1] != S.shape[2]:
        raise FusionError(f"S_stack must have shape (k, d, d), got shape {S.shape}")
    k, d, _ = S.shape
    if k < 1 or d < 1:
        raise FusionError(f"S_stack needs k >= 1 priors of dimension d >= 1, got shape {S.shape}")
    if check is not None and (checked := check(S)) is not None:
        return checked
    if not np.all(np.isfinite(S)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(S.reshape(k, -1)), axis=1))[0])
        raise FusionError(f"S_stack[{bad}] has a non-finite entry (S_stack shape {S.shape})")
    # per prior, max |S_j| and max |S_j − S_jᵀ| (one pass over the stack each, not 4k numpy calls)
    scales = np.abs(S).max(axis=(1, 2))
    asyms = np.abs(S - S.transpose(0, 2, 1)).max(axis=(1, 2))
    for j in np.flatnonzero(asyms > SYMMETRY_RTOL * scales)[:1].tolist():
        scale, asym = float(scales[j]), float(asyms[j])
        raise FusionError(
            f"S_stack[{j}] is not symmetric: max |S - S^T| = {asym:.3g} > {SYMMETRY_RTOL:g} * max |S| "
            f"= {SYMMETRY_RTOL * scale:.3g} (S_stack shape {S.shape})"
        )
    S = 0.5 * (S + S.transpose(0, 2, 1))
    try:  # every prior factorised in one call (LAPACK potrf per matrix, as _cholesky; k calls cost more)
        np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        for j in range(k):  # which one: the first that _cholesky rejects
            if _cholesky(S[j]) is None:
                raise FusionError(
                    f"S_stack[{j}] is not positive definite (S_stack shape {S.shape})"
                ) from None
        raise FusionError(f"S_stack is not positive definite (S_stack shape {S.shape})") from None
    return S


def _as_vectors(s_stack: ArrayLike, k: int, d: int) -> Array:
    try:
        s = np.array(s_stack, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FusionError(f"s_stack must be a numeric (k, d) = ({k}, {d}) array: {exc}") from exc
    if s.shape != (k, d):
        raise FusionError(
            f"s_stack must have shape (k, d) = ({k}, {d}) to match S_stack, got shape {s.shape}"
        )
    if not np.all(np.isfinite(s)):
        raise FusionError(f"s_stack has a non-finite entry (shape {s.shape})")
    return s


def _check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise FusionError(f"objective must be one of {OBJECTIVES}, got {objective!r}")


def _check_solver(solver: str) -> None:
    if solver not in SOLVERS:
        raise FusionError(f"solver must be one of {SOLVERS}, got {solver!r}")


def _as_weights(lam: ArrayLike, k: int, name: str) -> Array:
    try:
        w = np.array(lam, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FusionError(f"{name} must be a numeric (k,) = ({k},) array: {exc}") from exc
    if w.shape != (k,):
        raise FusionError(f"{name} must have shape (k,) = ({k},) to match S_stack, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise FusionError(f"{name} has a non-finite entry (shape {w.shape})")
    return w


def _as_simplex_point(lam: ArrayLike, k: int) -> Array:
    w = _as_weights(lam, k, "lam")
    if float(np.min(w)) < -_SIMPLEX_ATOL or abs(float(np.sum(w)) - 1.0) > _SIMPLEX_ATOL:
        raise FusionError(
            f"lam must lie on the simplex (lam >= 0, sum = 1 within {_SIMPLEX_ATOL:g}), "
            f"got min {np.min(w):.3g} and sum {np.sum(w):.12g} (shape {w.shape})"
        )
    w = np.clip(w, 0.0, None)
    return w / float(np.sum(w))


def project_simplex(v: ArrayLike) -> Array:
    """Euclidean projection onto the simplex {λ ≥ 0, Σ λ = 1} (sort-based, O(k log k)).

    Parameters
    ----------
    v : (k,) finite vector.

    Returns
    -------
    (k,) the closest point of the simplex to ``v``.
    """
    x = np.asarray(v, dtype=np.float64)
    if x.ndim != 1 or x.size < 1 or not np.all(np.isfinite(x)):
        raise FusionError(f"project_simplex needs a finite non-empty (k,) vector, got shape {x.shape}")
    return _project_simplex(x)


def _project_simplex(x: Array) -> Array:
    """:func:`project_simplex` of a finite non-empty (k,) float64 vector (no checks).

    The sort and the running sums are done on Python floats (k is the number of neighbours: a handful);
    cumulative sums and elementwise steps round exactly as numpy's, and the final sum is numpy's.
    """
    u = sorted(x.tolist(), reverse=True)
    css = [c - 1.0 for c in itertools.accumulate(u)]
    rho = max(j for j in range(len(u)) if u[j] - css[j] / (j + 1) > 0)
    theta = css[rho] / (rho + 1)
    out: Array = np.array([max(v - theta, 0.0) for v in x.tolist()])
    out /= float(np.sum(out))
    return out


# --------------------------------------------------------------------------------------------------------
# exact evaluation


def _cholesky(S: Array) -> tuple[Array, bool] | None:
    """Lower Cholesky factor of S as ``(L, lower)`` (LAPACK potrf called directly: scipy's cho_factor
    wrapper costs more than the factorisation at d = 20; the upper triangle is zeroed), or None when S is
    not (numerically) positive definite."""
    c, info = _potrf(S, lower=True, clean=True)
    if info != 0 or not (np.isfinite(c).all() and c.diagonal().min() > 0.0):
        return None
    return c, True


def _inverse(cf: tuple[Array, bool]) -> Array:
    """S⁻¹ = L⁻ᵀ L⁻¹ from the Cholesky factor S = L Lᵀ (L⁻¹ by LAPACK trtri: cheaper than two triangular
    solves against the identity), symmetric up to round-off."""
    Linv, _ = _trtri(cf[0], lower=True)
    out: Array = Linv.T @ Linv
    return out


def _fused(S: Array, lam: Array) -> Array:
    """S(λ) = Σ_j λ_j S_j, symmetric. S: (k, d, d), lam: (k,) → (d, d)."""
    k, d, _ = S.shape
    M = np.dot(lam.reshape(1, k), S.reshape(k, d * d)).reshape(d, d)  # (as tensordot(lam, S, 1) computes it)
    out: Array = 0.5 * (M + M.T)
    return out


def _natural_value(S_fused: Array, objective: str) -> float:
    """f in its natural sense at a fused S; +inf (trace_cov) / −inf (logdet) when S is not PD."""
    if objective == "trace_info":
        return float(np.trace(S_fused))
    cf = _cholesky(S_fused)
    if cf is None:
        return float("inf") if objective == "trace_cov" else float("-inf")
    L = cf[0]
    if objective == "logdet":
        return float(2.0 * np.sum(np.log(np.diag(L))))
    # Tr S⁻¹ from the Cholesky factor. (Not ‖L⁻¹‖_F² by solve_triangular: OpenBLAS threads its trsm even
    # for tiny matrices, which costs milliseconds per call when the other core is busy.)
    return float(np.trace(_inverse(cf)))


def _to_min(value: float, objective: str) -> float:
    """Natural value → the minimised form (trace_cov as is, the maximised ones negated)."""
    return value if objective == "trace_cov" else -value


def _first_order(S: Array, lam: Array, objective: str) -> tuple[float, Array, float, Array] | None:
    """Natural f, gradient g of the minimised f and the Frank–Wolfe gap at λ (spec §4), and P = S(λ)⁻¹.
    None when S(λ) is not positive definite.

    trace_cov:  ∂_j = −Tr(P S_j P) = −⟨S_j, P²⟩_F;   logdet:  ∂_j = −Tr(P S_j) = −⟨S_j, P⟩_F   (of −log det S)
    (P and S_j symmetric: one d×d product and one (k, d²) matrix-vector product, not k triple products.)
    gap = gᵀλ − min_j g_j, which equals the table's formula because Σ_j λ_j S_j = S(λ).
    """
    cf = _cholesky(_fused(S, lam))
    if cf is None:
        return None
    k, d, _ = S.shape
    P = _inverse(cf)  # P = S(λ)⁻¹ from the Cholesky factor (potrs)
    P = 0.5 * (P + P.T)
    if objective == "trace_cov":
        g = -(S.reshape(k, d * d) @ (P @ P).reshape(d * d))
        value = float(P.trace())
    else:
        g = -(S.reshape(k, d * d) @ P.reshape(d * d))
        value = float(2.0 * np.log(cf[0].diagonal()).sum())
    gap = max(0.0, float(g @ lam - g.min()))
    return value, g, gap, P


def _derivatives(S: Array, lam: Array, objective: str) -> tuple[float, Array, Array, float] | None:
    """Natural f, gradient g and Hessian H of the minimised f, and the Frank–Wolfe gap at λ (spec §4).

    trace_cov:  ∂²_jk = 2 Tr(P S_j P S_k P);   logdet:  ∂²_jk = Tr(P S_j P S_k)   (g, gap: :func:`_first_order`)
    Returns None when S(λ) is not positive definite.
    """
    first = _first_order(S, lam, objective)
    if first is None:
        return None
    value, g, gap, P = first
    G = P @ S  # (k, d, d): G_j = P S_j, by batched GEMM
    if objective == "trace_cov":
        C = G @ P  # C_j = P S_j P
        H = 2.0 * np.einsum("jab,kab->jk", C, G)  # Tr(C_j (P S_k)ᵀ) = Tr(P S_j P S_k P)
    else:
        H = np.einsum("jab,kba->jk", G, G)  # Tr(P S_j P S_k)
    H = 0.5 * (H + H.T)
    return value, g, H, gap


def objective_value(S_stack: ArrayLike, lam: ArrayLike, objective: str) -> float:
    """The fusion objective evaluated exactly at λ, in its natural sense (spec §4).

    Parameters
    ----------
    S_stack : (k, d, d) prior informations S_j = P̄_j⁻¹ (symmetric positive definite).
    lam : (k,) weights on the simplex (clipped at 0 and renormalised within 1e-8).
    objective : ``"trace_info"`` → Tr S(λ) (paper eq. 9), ``"trace_cov"`` → Tr S(λ)⁻¹,
        ``"logdet"`` → log det S(λ); S(λ) = Σ_j λ_j S_j.

    Returns
    -------
    float
        The value (Cholesky-based; no explicit inverse).

    Raises
    ------
    FusionError
        On a malformed stack, weights off the simplex, or an unknown objective.
    """
    _check_objective(objective)
    S = _as_stack(S_stack)
    w = _as_simplex_point(lam, S.shape[0])
    return _natural_value(_fused(S, w), objective)


def optimality_gap(S_stack: ArrayLike, lam: ArrayLike, objective: str) -> float:
    """Frank–Wolfe optimality certificate at λ: gap ≥ |f(λ) − f*| ≥ 0 (spec §4 table).

    Parameters
    ----------
    S_stack : (k, d, d) prior informations.
    lam : (k,) weights on the simplex.
    objective : ``"trace_info"``: max_j Tr S_j − Σ λ_j Tr S_j;  ``"trace_cov"``: max_j Tr(P S_j P) − Tr P;
        ``"logdet"``: max_j Tr(P S_j) − d;  with P = S(λ)⁻¹.

    Returns
    -------
    float
        The gap, ≥ 0. By convexity f(λ) − f* ≤ gap, so it certifies the optimality of λ locally.
    """
    _check_objective(objective)
    S = _as_stack(S_stack)
    w = _as_simplex_point(lam, S.shape[0])
    return _gap(S, w, objective)


def _gap(S: Array, lam: Array, objective: str) -> float:
    if objective == "trace_info":
        tr = np.trace(S, axis1=1, axis2=2)
        return max(0.0, float(np.max(tr) - tr @ lam))
    first = _first_order(S, lam, objective)
    if first is None:
        raise FusionError(f"S(lam) is not positive definite (S_stack shape {S.shape})")
    return first[2]


# --------------------------------------------------------------------------------------------------------
# helpers shared by the solvers


def _identical_groups(S: Array) -> list[list[int]]:
    """Partition the stack indices into groups of identical priors (relative tolerance TIE_RTOL)."""
    k = S.shape[0]
    norms = np.sqrt(np.einsum("jab,jab->j", S, S)).tolist()
    groups: list[list[int]] = []
    for j in range(k):
        for grp in groups:
            r = grp[0]
            tol = TIE_RTOL * max(norms[j], norms[r])
            # ‖S_j − S_r‖ ≥ |‖S_j‖ − ‖S_r‖|: priors whose norms differ by more than twice the tolerance cannot
            # be identical, so only near-equal norms pay for the norm of the difference
            if abs(norms[j] - norms[r]) <= 2.0 * tol and float(np.linalg.norm(S[j] - S[r])) <= tol:
                grp.append(j)
                break
        else:
            groups.append([j])
    return groups


def _result(
    S: Array,
    lam: Array,
    objective: str,
    iterations: int,
    solver: str,
    known: tuple[float, float] | None = None,
    first_order: Derivatives | None = None,
) -> FusionResult:
    """Assemble a FusionResult at λ; ``known`` = (f, gap) already evaluated exactly at this very λ;
    ``first_order`` evaluates (f, ·, ·, gap) at λ otherwise (None: :func:`_first_order`)."""
    if known is None:
        lam = np.clip(lam, 0.0, None)
        lam = lam / float(np.sum(lam))
    S_fused = _fused(S, lam)
    if known is not None:
        value, gap = known
    elif objective == "trace_info":
        if _cholesky(S_fused) is None:
            raise FusionError(f"the fused information is not positive definite (S_stack shape {S.shape})")
        value, gap = _natural_value(S_fused, objective), _gap(S, lam, objective)
    elif first_order is not None:  # an injected evaluation of the same f and gap
        der = first_order(S, lam, objective)
        if der is None:
            raise FusionError(f"the fused information is not positive definite (S_stack shape {S.shape})")
        value, gap = der[0], der[3]
    else:  # f and the gap from one factorisation of S(λ) (the very values _natural_value and _gap give)
        first = _first_order(S, lam, objective)
        if first is None:
            raise FusionError(f"the fused information is not positive definite (S_stack shape {S.shape})")
        value, gap = first[0], first[2]
    lam = lam.copy()
    for arr in (lam, S_fused):
        arr.setflags(write=False)
    return FusionResult(
        lam=lam,
        S=S_fused,
        s=None,
        objective=value,
        gap=gap,
        support=support(lam),
        iterations=int(iterations),
        solver=solver,
    )


def _select_trace_info(S: Array) -> Array:
    """argmax_j Tr S_j, lowest index among ties (relative TIE_RTOL): the LP optimum of eq. 9 (spec §3)."""
    tr = np.trace(S, axis1=1, axis2=2)
    tmax = float(np.max(tr))
    ties = np.flatnonzero(tr >= tmax - TIE_RTOL * abs(tmax))
    lam = np.zeros(S.shape[0])
    lam[int(ties[0])] = 1.0
    return lam


# --------------------------------------------------------------------------------------------------------
# fast solver


def _simplex_qp(H: Array, g: Array, lam: Array) -> Array:
    """The Newton step: argmin_δ gᵀδ + ½ δᵀHδ  s.t.  1ᵀδ = 0,  λ + δ ≥ 0  (primal active set).

    H : (k, k) symmetric positive definite (regularised by the caller), g : (k,) gradient, lam : (k,) on the
    simplex. Works on δ itself (model gradient g + Hδ, no cancellation against Hλ), so steps far below
    round-off of λ stay accurate near the optimum. The working set holds the coordinates with λ_i + δ_i = 0;
    each step solves the equality-constrained QP on the free ones, [[H_FF, 1], [1ᵀ, 0]] [p; ν] = [−∇_F; 0].
    Returns δ (k,).
    """
    k = g.size
    delta = np.zeros(k)
    free = lam > 0.0
    tol = 4.0 * float(np.finfo(np.float64).eps) * max(1.0, float(np.max(np.abs(g))))
    for _ in range(8 * k + 20):
        F = np.flatnonzero(free)
        n = F.size
        grad = g + H @ delta
        K = np.ones((n + 1, n + 1))  # [[H_FF, 1], [1ᵀ, 0]]
        K[:n, :n] = H[F[:, None], F]
        K[n, n] = 0.0
        rhs = np.zeros(n + 1)  # [−∇_F; 0]
        rhs[:n] = -grad[F]
        _, _, sol, info = _gesv(K, rhs)  # LU with partial pivoting (what np.linalg.solve calls)
        if info != 0:  # singular KKT matrix
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        p, nu = sol[:n], float(sol[n])
        # ratio test: the largest α ≤ 1 keeping λ + δ + α p ≥ 0
        x_F = lam[F] + delta[F]
        neg = p < 0.0
        alpha, block = 1.0, -1
        if np.any(neg):
            ratios = x_F[neg] / -p[neg]
            r = int(np.argmin(ratios))
            if ratios[r] < 1.0:
                alpha, block = max(0.0, float(ratios[r])), int(F[neg][r])
        delta[F] += alpha * p
        if block >= 0:  # a weight hit zero: fix it and re-solve
            delta[block] = -lam[block]
            free[block] = False
            continue
        # at the minimiser of this working set: release the most negative multiplier, if any
        fixed = np.flatnonzero(~free)
        if fixed.size == 0:
            break
        eta = (g + H @ delta)[fixed] + nu  # multipliers of λ_i + δ_i ≥ 0
        i = int(np.argmin(eta))
        if eta[i] >= -tol:
            break
        free[fixed[i]] = True
    return delta


def _value(S: Array, lam: Array, objective: str) -> float:
    return _natural_value(_fused(S, lam), objective)


@dataclass(frozen=True)
class NewtonKernels:
    """The evaluations of the fast solver's Newton iteration: the reference functions of this module, or
    compiled ones with the same contracts (:class:`cic_swarm.core.backend.FastCore` injects those)."""

    qp: QPSolver = _simplex_qp
    derivatives: Derivatives = _derivatives
    value: Value = _value
    groups: Callable[[Array], list[list[int]]] | None = None
    """The identical priors' groups (:func:`_identical_groups`; None: that one)."""
    first_order: Derivatives | None = None
    """(S, λ, objective) → (f, ·, ·, gap) at a returned λ that the iteration did not end on (identical priors
    shared out); None: :func:`_first_order` (the reference's own evaluation)."""
    newton: Newton | None = None
    """The whole iteration, (S, objective, λ₀, gap_tol, max_iter, warm) → (λ, iterations, f, gap) as
    :func:`_newton` returns them (``warm``: λ₀ is the caller's warm start, not the cold start), or None to
    hand the problem to :func:`_newton` with the evaluations above (a λ₀ off the PD cone, a singular KKT
    matrix); None here: :func:`_newton` always. The iteration may be another method than Newton's (the
    compiled core's is quasi-Newton) if it stops on the same exact gap."""
    start: Start | None = None
    """The cold start of :attr:`newton` over the distinct priors, (S, objective) → λ₀; None: the uniform λ
    (the reference's, and :func:`_newton`'s always)."""
    check: StackCheck | None = None
    """:func:`_as_stack`'s checks of a (k, d, d) float64 stack in one call, S → the symmetrised copy, or None
    where one fails (:func:`_as_stack` then names it); None here: :func:`_as_stack`'s numpy checks."""


REFERENCE_KERNELS = NewtonKernels()
"""The numpy reference evaluations (the oracle)."""


def _newton(
    S: Array,
    objective: str,
    lam: Array,
    gap_tol: float,
    max_iter: int,
    der: tuple[float, Array, Array, float] | None,
    kernels: NewtonKernels | None = None,
) -> tuple[Array, int, float, float]:
    """Damped Newton on the simplex (exact QP step, Armijo backtracking in the PD cone), stop on the gap.

    ``der`` is :func:`_derivatives` at the start ``lam`` (None if S(lam) is not positive definite);
    ``kernels`` the evaluations to use (None: the reference functions of this module).
    """
    kern = kernels or REFERENCE_KERNELS
    k = S.shape[0]
    iterations = 0
    if der is None:  # the caller guarantees a PD start
        raise FusionError(f"S(lam0) is not positive definite (S_stack shape {S.shape})")
    while True:
        value, g, H, gap = der
        if gap <= gap_tol * max(1.0, abs(value)) or iterations >= max_iter:
            break
        f = _to_min(value, objective)
        mu = 1e-12 * max(float(np.trace(H)) / k, np.finfo(np.float64).tiny)
        # shift g by a constant (the same QP on 1ᵀδ = 0): the KKT multiplier is then O(gap), not O(|g|),
        # so its round-off does not leak into 1ᵀδ and the slope
        g_c = g - float(g @ lam)
        step = kern.qp(H + mu * np.eye(k), g_c, lam)
        slope = float(g_c @ step)
        if not slope < 0.0:  # H + μI is PD, so this only happens at round-off: nothing left to gain
            break
        allowance = _ROUNDOFF * max(1.0, abs(f))  # the resolution of f itself
        accepted: Array | None = None
        t = 1.0
        while -t * slope > allowance:  # Armijo backtracking while the decrease is resolvable
            trial = np.clip(lam + t * step, 0.0, None)
            trial /= float(np.sum(trial))
            f_trial = _to_min(kern.value(S, trial, objective), objective)  # inf off the PD cone
            if f_trial <= f + _ARMIJO * t * slope + allowance:
                accepted = trial
                break
            t *= 0.5
        if accepted is None:
            # f is flat at round-off along the step: judge the step by the gap, which comes from the accurate
            # gradient (full step first, then halved); if none improves it, λ is as good as this arithmetic
            # can certify
            t, new = 1.0, None
            for _ in range(_GAP_HALVINGS):
                trial = np.clip(lam + t * step, 0.0, None)
                trial /= float(np.sum(trial))
                cand = kern.derivatives(S, trial, objective)
                if cand is not None and cand[3] < gap:
                    accepted, new = trial, cand
                    break
                t *= 0.5
            if accepted is None:
                break
        else:
            new = kern.derivatives(S, accepted, objective)
        if new is None:
            break
        lam, der = accepted, new
        iterations += 1
    return lam, iterations, der[0], der[3]


def solve_fast(
    S_stack: ArrayLike,
    objective: str,
    lam0: ArrayLike | None = None,
    gap_tol: float = 1e-10,
    max_iter: int = 50,
    *,
    kernels: NewtonKernels | None = None,
) -> FusionResult:
    """Solve the fusion program of spec §4 without an SDP solver.

    ``trace_info`` (paper eq. 9 as printed) collapses to the LP max_λ Σ λ_j Tr S_j: the neighbour of largest
    information trace, lowest index among ties. ``trace_cov`` (min Tr S(λ)⁻¹) and ``logdet``
    (max log det S(λ)) are smooth and convex on the simplex; they are solved by damped Newton, each step the
    exact minimiser of the quadratic model over the simplex (active-set QP), with Armijo backtracking that
    keeps S(λ) positive definite, until the Frank–Wolfe gap ≤ gap_tol · max(1, |f|). Identical priors share
    their weight equally (the problem is solved over the distinct priors), so identical priors everywhere
    return the uniform λ (the round-0 tie-break of spec §3).

    Parameters
    ----------
    S_stack : (k, d, d) prior informations S_j = P̄_j⁻¹, symmetric positive definite, neighbours in
        ascending herder index.
    objective : ``"trace_info"``, ``"trace_cov"`` or ``"logdet"``.
    lam0 : (k,) warm start (e.g. last round's λ), projected onto the simplex; when None, the uniform λ (or
        ``kernels.start``'s cold start: the compiled core's is the diagonal surrogate's optimum when it beats
        the uniform λ); uniform when its fused information is not positive definite. Ignored by
        ``trace_info``.
    gap_tol : relative stopping tolerance on the Frank–Wolfe gap.
    max_iter : safety net on the number of Newton iterations (the stop is the gap).
    kernels : the Newton iteration's evaluations (:class:`NewtonKernels`); None = this module's (reference).

    Returns
    -------
    FusionResult
        With ``s = None``; ``gap`` is the certificate at the returned λ (it exceeds the tolerance only when
        the safety net or round-off stopped the iteration).

    Raises
    ------
    FusionError
        On a malformed stack (shape, non-finite, asymmetric, not positive definite), an unknown objective,
        a malformed ``lam0`` (shape, non-finite) or a negative tolerance / iteration limit.
    """
    _check_objective(objective)
    return _solve_fast(
        _as_stack(S_stack, None if kernels is None else kernels.check),
        objective,
        lam0,
        gap_tol,
        max_iter,
        kernels,
    )


def _solve_fast(
    S: Array,
    objective: str,
    lam0: ArrayLike | None,
    gap_tol: float,
    max_iter: int,
    kernels: NewtonKernels | None = None,
) -> FusionResult:
    k = S.shape[0]
    if not (np.isfinite(gap_tol) and gap_tol >= 0.0):
        raise FusionError(f"gap_tol must be finite and >= 0, got {gap_tol!r}")
    if max_iter < 0:
        raise FusionError(f"max_iter must be >= 0, got {max_iter!r}")
    start = None if lam0 is None else _as_weights(lam0, k, "lam0")
    if k == 1:
        return _result(S, np.ones(1), objective, 0, "fast")
    if objective == "trace_info":
        return _result(S, _select_trace_info(S), objective, 0, "fast")
    kern = kernels or REFERENCE_KERNELS
    groups = (kern.groups or _identical_groups)(S)
    if len(groups) == 1:
        return _result(S, np.full(k, 1.0 / k), objective, 0, "fast", first_order=kern.first_order)
    reps = S[[grp[0] for grp in groups]]
    m = len(groups)
    out = None
    if kern.newton is not None:  # the whole iteration in one call (None: it hands back to the reference)
        if start is not None:
            w0 = _project_simplex(np.array([start[grp].sum() for grp in groups]))
        elif kern.start is not None:
            w0 = kern.start(reps, objective)
        else:
            w0 = np.full(m, 1.0 / m)
        out = kern.newton(reps, objective, w0, gap_tol, max_iter, start is not None)
    if out is None:
        der = None
        if start is not None:  # the warm start, if its fused information is positive definite
            w0 = _project_simplex(np.array([start[grp].sum() for grp in groups]))
            der = kern.derivatives(reps, w0, objective)
        if der is None:
            w0 = np.full(m, 1.0 / m)
            der = kern.derivatives(reps, w0, objective)
        out = _newton(reps, objective, w0, gap_tol, max_iter, der, kernels)
    w, iterations, value, gap = out
    if m == k:  # no identical priors: the last Newton evaluation is exactly at the returned λ
        return _result(S, w, objective, iterations, "fast", known=(value, gap))
    lam = np.zeros(k)
    for wi, grp in zip(w, groups, strict=True):
        lam[grp] = wi / len(grp)
    return _result(S, lam, objective, iterations, "fast", first_order=kern.first_order)


# --------------------------------------------------------------------------------------------------------
# CVXPY reference


def solve_cvxpy(S_stack: ArrayLike, objective: str) -> FusionResult:
    """Solve the fusion program as the LMI/conic programs of spec §4 with CVXPY and Clarabel (reference).

    - ``trace_info`` (paper eq. 9 as printed): max Tr S  s.t.  0 ⪯ S ⪯ Σ λ_j S_j,  Σ λ_j ≤ 1,  λ ≥ 0.
    - ``trace_cov``: min Tr P  s.t.  [[P, I], [I, Σ λ_j S_j]] ⪰ 0,  λ ∈ simplex.
    - ``logdet``: max log det Σ λ_j S_j  s.t.  λ ∈ simplex.

    The returned λ is the solver's, clipped at 0 and renormalised onto the simplex; then identical priors
    share their weight equally under ``trace_cov``/``logdet`` and give it to the lowest index under
    ``trace_info`` (f-preserving tie-breaks that match :func:`solve_fast` at round 0). Ties between
    *different* priors of equal trace may stay split under ``trace_info`` (same objective value).
    ``objective`` and ``gap`` are evaluated exactly at that λ, never taken from the solver's report. Slow
    (≈ seconds at d = 20, minutes at d = 40, memory-bound beyond): a cross-check, not for the 10 Hz loop.

    Parameters
    ----------
    S_stack : (k, d, d) prior informations, symmetric positive definite.
    objective : ``"trace_info"``, ``"trace_cov"`` or ``"logdet"``.

    Returns
    -------
    FusionResult
        With ``s = None``, ``solver = "cvxpy"`` and the interior-point iteration count.

    Raises
    ------
    FusionError
        On a malformed stack or objective, or when the solver fails or reports a status other than optimal.
    """
    _check_objective(objective)
    return _solve_cvxpy(_as_stack(S_stack), objective)


def _solve_cvxpy(S: Array, objective: str) -> FusionResult:
    k, d, _ = S.shape
    if k == 1:
        return _result(S, np.ones(1), objective, 0, "cvxpy")
    cp: Any = importlib.import_module("cvxpy")  # lazy: heavy, and only the reference path needs it

    lam = cp.Variable(k, nonneg=True)
    # Σ_j λ_j S_j as one affine map: (d², k) @ λ, reshaped column-major
    S_cols = S.transpose(2, 1, 0).reshape(d * d, k)
    M = cp.reshape(S_cols @ lam, (d, d), order="F")
    constraints: list[Any]
    if objective == "trace_cov":
        P = cp.Variable((d, d), symmetric=True)
        eye = np.eye(d)
        constraints = [cp.bmat([[P, eye], [eye, M]]) >> 0, cp.sum(lam) == 1]
        problem = cp.Problem(cp.Minimize(cp.trace(P)), constraints)
    elif objective == "logdet":
        constraints = [cp.sum(lam) == 1]
        problem = cp.Problem(cp.Maximize(cp.log_det(M)), constraints)
    else:
        S_var = cp.Variable((d, d), symmetric=True)
        constraints = [S_var >> 0, M - S_var >> 0, cp.sum(lam) <= 1]
        problem = cp.Problem(cp.Maximize(cp.trace(S_var)), constraints)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise FusionError(f"CVXPY/Clarabel failed on S_stack of shape {S.shape}: {exc}") from exc
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or lam.value is None:
        raise FusionError(f"CVXPY/Clarabel returned status {problem.status!r} on S_stack of shape {S.shape}")
    w = np.clip(np.asarray(lam.value, dtype=np.float64).reshape(k), 0.0, None)
    if not float(np.sum(w)) > 0.0:
        raise FusionError(f"CVXPY/Clarabel returned lam = 0 on S_stack of shape {S.shape}")
    w = w / float(np.sum(w))
    for grp in _identical_groups(S):  # f-preserving tie-break among identical priors (spec §3)
        if objective == "trace_info":  # lowest index takes the group's weight
            w[grp[0]], w[grp[1:]] = w[grp].sum(), 0.0
        else:  # equal shares
            w[grp] = w[grp].mean()
    stats = problem.solver_stats
    iterations = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
    return _result(S, w, objective, iterations, "cvxpy")


# --------------------------------------------------------------------------------------------------------
# entry point


def fuse(
    S_stack: ArrayLike,
    s_stack: ArrayLike | None = None,
    objective: str = "trace_cov",
    solver: str = "fast",
    lam0: ArrayLike | None = None,
    gap_tol: float = 1e-10,
    *,
    validate: bool = True,
    kernels: NewtonKernels | None = None,
) -> FusionResult:
    """Prior fusion of one communication round (spec §3 step 4): λ, S* = Σ λ_j S_j and s* = Σ λ_j s_j.

    The fused mean is ξ* = P* s* with P* = S*⁻¹ (left to the caller, who needs the Cholesky of S* anyway).

    Parameters
    ----------
    S_stack : (k, d, d) prior informations S̄_j = P̄_j⁻¹ of the neighbours J_i (self included), ascending
        herder index.
    s_stack : (k, d) prior information vectors s̄_j = P̄_j⁻¹ ξ̄_j, or None.
    objective : ``"trace_cov"`` (default, min Tr P*), ``"logdet"`` (max log det S*) or ``"trace_info"``
        (paper eq. 9 as printed: max Tr S*, the neighbour of largest information trace).
    solver : ``"fast"`` (default, :func:`solve_fast`) or ``"cvxpy"`` (:func:`solve_cvxpy`).
    lam0 : (k,) warm start for the fast solver (ignored by ``cvxpy``).
    gap_tol : relative gap tolerance of the fast solver (ignored by ``cvxpy``).
    validate : check the stacks (shapes, finite, S_j symmetric and positive definite by a Cholesky of each)
        and symmetrise S_j, as by default. ``False`` is for callers inside the package whose priors were
        checked where they were made: float64 ``(k, d, d)`` / ``(k, d)`` arrays, finite, every S_j exactly
        symmetric and positive definite (:func:`~cic_swarm.core.kalman.prior_information` builds them so;
        an agent decodes gossiped pairs through ``transport.messages``, which checks exactly this). The
        result is then the same bit for bit, without the k + 1 extra factorisations.
    kernels : the fast solver's evaluations (:class:`NewtonKernels`); None = this module's (the reference).

    Returns
    -------
    FusionResult

    Raises
    ------
    FusionError
        On malformed inputs (naming the argument and its shape), unknown names, or a solver failure.
    """
    _check_objective(objective)
    _check_solver(solver)
    if validate:
        S = _as_stack(S_stack, None if kernels is None else kernels.check)
        k, d, _ = S.shape
        s = None if s_stack is None else _as_vectors(s_stack, k, d)
    else:  # trusted: already validated (see above); symmetrising an exactly symmetric S changes nothing
        S = np.asarray(S_stack, dtype=np.float64)
        s = None if s_stack is None else np.asarray(s_stack, dtype=np.float64)
    if solver == "fast":
        res = _solve_fast(S, objective, lam0, gap_tol, 50, kernels)
    else:
        res = _solve_cvxpy(S, objective)
    if s is None:
        return res
    s_fused = np.asarray(res.lam @ s, dtype=np.float64)
    s_fused.setflags(write=False)
    return FusionResult(
        lam=res.lam,
        S=res.S,
        s=s_fused,
        objective=res.objective,
        gap=res.gap,
        support=res.support,
        iterations=res.iterations,
        solver=res.solver,
    )
