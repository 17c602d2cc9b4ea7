"""Building blocks of the (E)KF and of the CO-DKF round — pure numpy, no I/O.

Symbols follow co-dkf.md and the CIC paper (section III-B): ``x`` state ``(d,)``, ``P`` covariance ``(d, d)``,
``z`` measurement ``(m,)``, ``H`` ``(m, d)``, ``R`` ``(m, m)``; information pairs ``(c, C)`` from measurements
and ``(s, S)`` from priors. Every function checks its inputs and fails loudly (:class:`EstimatorError`) on a
non-finite value or a lost positive definiteness — nothing is ever silently repaired.

Shape mismatches are programming errors and raise :class:`ValueError` naming the argument and its shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import scipy.linalg.lapack
from numpy.typing import NDArray

from cic_swarm.core.errors import EstimatorError
from cic_swarm.core.fusion import FusionResult, NewtonKernels, fuse

__all__ = [
    "FloatArray",
    "FusionObjective",
    "FusionSolver",
    "InfoPair",
    "centralized_update",
    "check_finite",
    "codkf_update",
    "ensure_spd",
    "local_information",
    "moments_from_information",
    "predict_linear",
    "prior_information",
    "symmetrize",
]

FloatArray = NDArray[np.float64]
FusionObjective = Literal["trace_info", "trace_cov", "logdet"]
FusionSolver = Literal["fast", "cvxpy"]

# LAPACK called directly on the trusted paths: at d = 20 numpy's and scipy's wrappers cost more than the work
_potrf = scipy.linalg.lapack.dpotrf  # A = L Lᵀ
_potrs = scipy.linalg.lapack.dpotrs  # A X = B from L
_trtri = scipy.linalg.lapack.dtrtri  # L⁻¹ of a triangular L


# ----------------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------------


def _as_vector(name: str, a: object, d: int | None = None) -> FloatArray:
    v = np.asarray(a, dtype=np.float64)
    if v.ndim != 1 or (d is not None and v.shape[0] != d):
        want = f"({d},)" if d is not None else "(d,)"
        raise ValueError(f"{name} must have shape {want}, got {v.shape}")
    return v


def _as_matrix(name: str, a: object, rows: int | None = None, cols: int | None = None) -> FloatArray:
    M = np.asarray(a, dtype=np.float64)
    if M.ndim != 2 or (rows is not None and M.shape[0] != rows) or (cols is not None and M.shape[1] != cols):
        want = f"({'m' if rows is None else rows}, {'d' if cols is None else cols})"
        raise ValueError(f"{name} must have shape {want}, got {M.shape}")
    return M


def _as_square(name: str, a: object, d: int | None = None) -> FloatArray:
    M = np.asarray(a, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or (d is not None and M.shape[0] != d):
        want = f"({d}, {d})" if d is not None else "square (d, d)"
        raise ValueError(f"{name} must have shape {want}, got {M.shape}")
    return M


def symmetrize(P: FloatArray) -> FloatArray:
    """Return the symmetric part of a square matrix.

    Parameters
    ----------
    P : ndarray, shape (d, d)

    Returns
    -------
    ndarray, shape (d, d)
        ``(P + Pᵀ) / 2``. Applied after every covariance step so that round-off cannot accumulate an
        antisymmetric part (co-dkf.md §1).
    """
    P = _as_square("P", P)
    return 0.5 * (P + P.T)


def check_finite(name: str, *arrays: object) -> None:
    """Raise :class:`EstimatorError` if any of ``arrays`` holds a NaN or an infinity.

    Parameters
    ----------
    name : str
        What the arrays are, used in the message (e.g. ``"x_bar"``). With several arrays, the message also
        gives the position of the offending one (``name[1]``).
    *arrays : array_like
        Any shapes.

    Raises
    ------
    EstimatorError
        Naming the array, its shape and how many entries are not finite.
    """
    for k, a in enumerate(arrays):
        v = np.asarray(a, dtype=np.float64)
        if not np.isfinite(v).all():
            label = name if len(arrays) == 1 else f"{name}[{k}]"
            bad = int(v.size - np.count_nonzero(np.isfinite(v)))
            raise EstimatorError(
                f"{label} has {bad} non-finite entr{'y' if bad == 1 else 'ies'} (shape {v.shape})"
            )


def _check_symmetric(M: FloatArray, name: str) -> None:
    scale = float(np.max(np.abs(M))) if M.size else 0.0
    asym = float(np.max(np.abs(M - M.T))) if M.size else 0.0
    if asym > 1e-9 * max(scale, 1e-300):
        raise EstimatorError(f"{name} is not symmetric (max |M - M^T| = {asym:.3e}, shape {M.shape})")


def ensure_spd(P: FloatArray, name: str) -> FloatArray:
    """Check that ``P`` is symmetric positive definite by a Cholesky factorisation; never fix it.

    Parameters
    ----------
    P : ndarray, shape (d, d)
        Must be finite and (numerically) symmetric, ``‖P − Pᵀ‖_max ≤ 1e-9 ‖P‖_max``: callers symmetrize
        first.
    name : str
        Used in the error message.

    Returns
    -------
    ndarray, shape (d, d)
        The lower Cholesky factor ``L`` with ``P = L Lᵀ`` (so that callers can reuse it).

    Raises
    ------
    EstimatorError
        If ``P`` is not finite, not symmetric or not positive definite.
    """
    P = _as_square(name, P)
    check_finite(name, P)
    _check_symmetric(P, name)
    try:
        L: FloatArray = np.asarray(np.linalg.cholesky(P), dtype=np.float64)
    except np.linalg.LinAlgError as exc:
        eig_min = float(np.min(np.linalg.eigvalsh(P))) if P.size else float("nan")
        raise EstimatorError(
            f"{name} is not positive definite (Cholesky failed; min eigenvalue {eig_min:.3e})"
        ) from exc
    return L


def _spd_inverse(P: FloatArray, name: str) -> FloatArray:
    """Inverse of an SPD matrix through its Cholesky factor, symmetrized."""
    Linv = np.linalg.inv(ensure_spd(P, name))  # L⁻¹ (lower triangular, d is small)
    return symmetrize(Linv.T @ Linv)


def _cholesky_lower(A: FloatArray, name: str) -> FloatArray:
    """Lower Cholesky factor L of a finite symmetric A (A = L Lᵀ, upper triangle zero) by LAPACK potrf.

    For the trusted paths: no shape or symmetry checks (potrf reads the lower triangle only), but a matrix
    that is not positive definite still raises :class:`EstimatorError`.
    """
    L, info = _potrf(A, lower=True, clean=True)
    if info != 0:
        raise EstimatorError(f"{name} is not positive definite (Cholesky failed, shape {A.shape})")
    out: FloatArray = L
    return out


def _lower_inverse(L: FloatArray) -> FloatArray:
    """L⁻¹ of a lower triangular L with a positive diagonal (LAPACK trtri; the upper triangle stays zero)."""
    Linv, _ = _trtri(L, lower=True)
    out: FloatArray = Linv
    return out


# ----------------------------------------------------------------------------------------------------
# prediction
# ----------------------------------------------------------------------------------------------------


def predict_linear(
    x: FloatArray, P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Discrete linear Kalman prediction (the linear case of paper eq. 7).

    ``x̄ = F x``
    ``P̄ = F P Fᵀ + Q``

    Parameters
    ----------
    x : ndarray, shape (d,)
        Posterior mean.
    P : ndarray, shape (d, d)
        Posterior covariance, SPD.
    F : ndarray, shape (d, d)
        State-transition matrix of one step.
    Q : ndarray, shape (d, d)
        Process-noise covariance **per step** (not an intensity), symmetric positive semidefinite.

    Returns
    -------
    x_bar : ndarray, shape (d,)
    P_bar : ndarray, shape (d, d)
        Symmetrized and checked SPD.

    Raises
    ------
    EstimatorError
        On a non-finite input or result, or a non-SPD ``P_bar``.
    """
    x = _as_vector("x", x)
    d = x.shape[0]
    P = _as_square("P", P, d)
    F = _as_square("F", F, d)
    Q = _as_square("Q", Q, d)
    check_finite("predict_linear input", x, P, F, Q)
    ensure_spd(P, "P")
    _check_symmetric(Q, "Q")
    x_bar = F @ x
    P_bar = symmetrize(F @ P @ F.T + Q)
    check_finite("x_bar", x_bar)
    ensure_spd(P_bar, "P_bar")
    return x_bar, P_bar


# ----------------------------------------------------------------------------------------------------
# information pairs
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InfoPair:
    """What one node broadcasts in a CO-DKF round (co-dkf.md §3 step 1–2).

    Attributes
    ----------
    c : ndarray, shape (d,)
        Measurement information vector ``Hᵀ R⁻¹ z``.
    C : ndarray, shape (d, d)
        Measurement information matrix ``Hᵀ R⁻¹ H`` (symmetric PSD; zero when nothing was measured).
    s : ndarray, shape (d,)
        Prior information vector ``P̄⁻¹ x̄``.
    S : ndarray, shape (d, d)
        Prior information matrix ``P̄⁻¹`` (SPD).

    Raises
    ------
    ValueError
        If the shapes do not agree (the message names the field and its shape).
    EstimatorError
        If an entry is not finite.
    """

    c: FloatArray
    C: FloatArray
    s: FloatArray
    S: FloatArray

    def __post_init__(self) -> None:
        c = _as_vector("InfoPair.c", self.c)
        d = c.shape[0]
        if d == 0:
            raise ValueError("InfoPair.c must have shape (d,) with d >= 1, got (0,)")
        C = _as_square("InfoPair.C", self.C, d)
        s = _as_vector("InfoPair.s", self.s, d)
        S = _as_square("InfoPair.S", self.S, d)
        check_finite("InfoPair.c", c)
        check_finite("InfoPair.C", C)
        check_finite("InfoPair.s", s)
        check_finite("InfoPair.S", S)
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "S", S)

    @classmethod
    def trusted(cls, c: FloatArray, C: FloatArray, s: FloatArray, S: FloatArray) -> InfoPair:
        """An InfoPair of arrays already validated, built without any check or copy.

        For arrays already validated by the caller (the wire decoder checks shapes, finiteness, symmetry and
        definiteness before it calls this): float64, ``c``/``s`` of shape (d,), ``C``/``S`` of shape (d, d),
        finite. Anything else breaks the invariants :meth:`__post_init__` guarantees.
        """
        pair = object.__new__(cls)
        object.__setattr__(pair, "c", c)
        object.__setattr__(pair, "C", C)
        object.__setattr__(pair, "s", s)
        object.__setattr__(pair, "S", S)
        return pair

    @property
    def dim(self) -> int:
        """State dimension ``d``."""
        return int(self.c.shape[0])


def local_information(z: FloatArray, H: FloatArray, R: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Measurement information of one node (co-dkf.md §3 step 1; Olfati-Saber's ``u_i, U_i``).

    ``c = Hᵀ R⁻¹ z``
    ``C = Hᵀ R⁻¹ H``

    Computed with the Cholesky factor ``R = L Lᵀ``: ``W = L⁻¹ H``, ``C = Wᵀ W``, ``c = Wᵀ L⁻¹ z`` (exactly
    symmetric, no explicit inverse).

    Parameters
    ----------
    z : ndarray, shape (m,)
        Measurement; ``m = 0`` (nothing measured) is allowed.
    H : ndarray, shape (m, d)
        Measurement matrix. With ``m = 0`` it must still have shape ``(0, d)`` so that ``d`` is known.
    R : ndarray, shape (m, m)
        Measurement-noise covariance, SPD.

    Returns
    -------
    c : ndarray, shape (d,)
    C : ndarray, shape (d, d)
        Zeros when ``m = 0``.

    Raises
    ------
    ValueError
        On inconsistent shapes.
    EstimatorError
        On a non-finite input or a non-SPD ``R``.
    """
    H = _as_matrix("H", H)
    m, d = H.shape
    z = _as_vector("z", z, m)
    R = _as_square("R", R, m)
    if m == 0:
        return np.zeros(d), np.zeros((d, d))
    check_finite("z", z)
    check_finite("H", H)
    L = ensure_spd(R, "R")
    Linv = np.linalg.inv(L)
    W = Linv @ H  # W = L⁻¹ H
    w = Linv @ z  # w = L⁻¹ z
    c: FloatArray = W.T @ w  # c = Hᵀ R⁻¹ z
    C: FloatArray = W.T @ W  # C = Hᵀ R⁻¹ H
    return c, C


def prior_information(
    x_bar: FloatArray, P_bar: FloatArray, *, validate: bool = True
) -> tuple[FloatArray, FloatArray]:
    """Prior information of one node (co-dkf.md §3 step 1).

    ``S = P̄⁻¹``
    ``s = P̄⁻¹ x̄``

    Parameters
    ----------
    x_bar : ndarray, shape (d,)
        Prior (predicted) mean.
    P_bar : ndarray, shape (d, d)
        Prior covariance, SPD.
    validate : bool
        Check shapes, finiteness and symmetry of the inputs (the default). ``False`` is for callers inside
        the package that hold a finite mean and an exactly symmetric covariance (the herder's own estimate,
        symmetrized by every step that makes it): only the positive definiteness (the Cholesky factor this
        needs anyway) and the finiteness of ``P_bar`` are checked, and L⁻¹ comes from LAPACK ``trtri``
        instead of a general inverse (equal up to round-off).

    Returns
    -------
    s : ndarray, shape (d,)
    S : ndarray, shape (d, d)
        Symmetric; computed from the Cholesky factor of ``P_bar``.

    Raises
    ------
    EstimatorError
        On a non-finite input or a non-SPD ``P_bar``.
    """
    if validate:
        x_bar = _as_vector("x_bar", x_bar)
        d = x_bar.shape[0]
        P_bar = _as_square("P_bar", P_bar, d)
        check_finite("x_bar", x_bar)
        Linv = np.linalg.inv(ensure_spd(P_bar, "P_bar"))
    else:
        check_finite("P_bar", P_bar)
        Linv = _lower_inverse(_cholesky_lower(P_bar, "P_bar"))  # L⁻¹,  P̄ = L Lᵀ
    S = symmetrize(Linv.T @ Linv)  # S = P̄⁻¹ = L⁻ᵀ L⁻¹
    s: FloatArray = Linv.T @ (Linv @ x_bar)  # s = P̄⁻¹ x̄
    return s, S


def moments_from_information(s: FloatArray, S: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Mean and covariance from an information pair (the inverse of :func:`prior_information`).

    ``P = S⁻¹``
    ``x = S⁻¹ s``

    Parameters
    ----------
    s : ndarray, shape (d,)
    S : ndarray, shape (d, d)
        SPD.

    Returns
    -------
    x : ndarray, shape (d,)
    P : ndarray, shape (d, d)

    Raises
    ------
    EstimatorError
        On a non-finite input or a non-SPD ``S``.
    """
    s = _as_vector("s", s)
    S = _as_square("S", S, s.shape[0])
    check_finite("s", s)
    P = _spd_inverse(S, "S")
    x: FloatArray = P @ s
    return x, P


# ----------------------------------------------------------------------------------------------------
# updates
# ----------------------------------------------------------------------------------------------------


def codkf_update(
    pairs: Sequence[InfoPair],
    objective: FusionObjective = "trace_cov",
    solver: FusionSolver = "fast",
    lam0: FloatArray | None = None,
    ids: Sequence[int] | None = None,
    *,
    validate: bool = True,
    kernels: NewtonKernels | None = None,
) -> tuple[FloatArray, FloatArray, FusionResult]:
    """One CO-DKF update of node i from the pairs of its closed neighbourhood (co-dkf.md §3 steps 3–5).

    ``y = Σ_j c_j``,  ``Y = Σ_j C_j``                       (step 3: independent noises, plain sums)
    ``λ = argopt over the simplex of f(Σ_j λ_j S_j)``      (step 4, paper eq. 9 / L-CSS 2023 Table I)
    ``S* = Σ_j λ_j S_j``,  ``x* = S*⁻¹ Σ_j λ_j s_j``        (covariance intersection of the priors)
    ``P̂ = (S* + Y)⁻¹``,  ``x̂ = x* + P̂ (y − Y x*)``         (step 5, paper eq. 10)

    Parameters
    ----------
    pairs : sequence of InfoPair, length k ≥ 1
        ``pairs[0]`` is the node's own pair, then its neighbours'. Without ``ids`` the fusion sees them in
        this order, so the ``trace_info`` tie-break (lowest stack index) favours the node's own prior.
    objective : {"trace_cov", "logdet", "trace_info"}
        Size measure of the fused prior (co-dkf.md §4); ``trace_info`` is eq. 9 as printed.
    solver : {"fast", "cvxpy"}
        Passed to :func:`cic_swarm.core.fusion.fuse`.
    lam0 : ndarray, shape (k,), optional
        Warm start for the weights (e.g. last round's ``λ``), in the order of ``pairs``.
    ids : sequence of int, length k, optional
        Node (herder) indices of the pairs. When given, the fusion sees the pairs in ascending index, so
        that the ``trace_info`` tie-break is "lowest herder index wins" (co-dkf.md §3); ``λ`` is still
        returned in the order of ``pairs``. Apart from ties the estimate does not depend on the order.
    validate : bool
        Validate the priors inside the fusion (a Cholesky of every S̄_j) and the posterior (the default).
        ``False`` is for callers inside the package whose pairs were checked where they were made
        (:class:`InfoPair` checks shapes and finiteness; S̄ from :func:`prior_information` or from a decoded
        message is exactly symmetric and positive definite): the fusion then skips its input checks
        (:func:`~cic_swarm.core.fusion.fuse` with ``validate=False``, the same λ bit for bit), and step 5 is
        computed from Cholesky factors, x* = S*⁻¹ s* by a solve and P̂ = L⁻ᵀ L⁻¹ with S* + Y = L Lᵀ, equal
        to the default up to round-off. A fused or posterior information that is not positive definite
        still raises.
    kernels : the fast solver's evaluations, passed to :func:`~cic_swarm.core.fusion.fuse` (None: the
        reference functions).

    Returns
    -------
    x_hat : ndarray, shape (d,)
        Posterior mean.
    P_hat : ndarray, shape (d, d)
        Posterior covariance, symmetrized and checked SPD.
    fusion : FusionResult
        The weights ``λ``, the optimality gap (the local certificate) and the support size.

    Raises
    ------
    ValueError
        If ``pairs`` is empty, the pairs do not share one dimension, or ``lam0`` / ``ids`` have the wrong
        length (or ``ids`` repeats an index).
    EstimatorError
        On a non-finite value or a non-SPD posterior.
    cic_swarm.errors.FusionError
        From :func:`~cic_swarm.core.fusion.fuse`, if a prior information ``S`` is not SPD.
    """
    if len(pairs) == 0:
        raise ValueError("pairs must hold at least the node's own InfoPair, got 0 pairs")
    d = pairs[0].dim
    for j, p in enumerate(pairs):
        if p.dim != d:
            raise ValueError(f"pairs[{j}] has dimension {p.dim}, pairs[0] has {d}")
    k = len(pairs)
    if lam0 is not None:
        lam0 = _as_vector("lam0", lam0, k)
    order = np.arange(k)
    if ids is not None:
        if len(ids) != k or len(set(ids)) != k:
            raise ValueError(f"ids must hold {k} distinct node indices (one per pair), got {list(ids)}")
        order = np.argsort(np.asarray(ids), kind="stable")
    # (np.array of a list of same-shape arrays is np.stack, at a third of its overhead)
    y = np.array([p.c for p in pairs]).sum(axis=0)  # y_i = Σ_{j∈J_i} c_j
    Y = symmetrize(np.array([p.C for p in pairs]).sum(axis=0))  # Y_i = Σ_{j∈J_i} C_j
    fused_order = [pairs[j] for j in order.tolist()]
    fusion = fuse(
        np.array([p.S for p in fused_order]),
        np.array([p.s for p in fused_order]),
        objective=objective,
        solver=solver,
        lam0=None if lam0 is None else lam0[order],
        validate=validate,
        kernels=kernels,
    )
    if ids is not None:  # λ back in the order of pairs
        lam = np.empty(k)
        lam[order] = np.asarray(fusion.lam, dtype=np.float64)
        fusion = replace(fusion, lam=lam)
    if fusion.s is None:  # pragma: no cover - fuse always returns s when s_stack is given
        raise EstimatorError("fuse returned no fused information vector although s_stack was given")
    if not validate:
        return (*_information_update(fusion.S, fusion.s, y, Y), fusion)
    S_star = symmetrize(np.asarray(fusion.S, dtype=np.float64))  # S* = Σ λ_j S̄_j
    s_star = np.asarray(fusion.s, dtype=np.float64)  # s* = Σ λ_j s̄_j
    check_finite("fused prior (S*, s*)", S_star, s_star)
    P_star = _spd_inverse(S_star, "fused prior information S*")  # P* = S*⁻¹
    x_star: FloatArray = P_star @ s_star  # x* = P* s*
    P_hat = _spd_inverse(symmetrize(S_star + Y), "posterior information S* + Y")  # P̂ = (S* + Y)⁻¹
    x_hat: FloatArray = x_star + P_hat @ (y - Y @ x_star)  # x̂ = x* + P̂ (y − Y x*)   (eq. 10)
    check_finite("x_hat", x_hat)
    ensure_spd(P_hat, "P_hat")
    return x_hat, P_hat, fusion


def _information_update(
    S_star: FloatArray, s_star: FloatArray, y: FloatArray, Y: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Step 5 (eq. 10) from Cholesky factors, for :func:`codkf_update` with ``validate=False``.

    ``x* = S*⁻¹ s*``  (a solve with S* = L* L*ᵀ; P* itself is never needed)
    ``P̂ = (S* + Y)⁻¹ = L⁻ᵀ L⁻¹``,  ``S* + Y = L Lᵀ``
    ``x̂ = x* + P̂ (y − Y x*)``
    """
    L_star = _cholesky_lower(S_star, "fused prior information S*")
    x_star, _ = _potrs(L_star, s_star, lower=True)  # x* = S*⁻¹ s*
    Linv = _lower_inverse(_cholesky_lower(S_star + Y, "posterior information S* + Y"))
    P_hat = symmetrize(Linv.T @ Linv)  # P̂ = (S* + Y)⁻¹
    x_hat: FloatArray = x_star + P_hat @ (y - Y @ x_star)  # x̂ = x* + P̂ (y − Y x*)   (eq. 10)
    check_finite("x_hat", x_hat)
    return x_hat, P_hat


def centralized_update(
    x_bar: FloatArray, P_bar: FloatArray, z: FloatArray, H: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Kalman measurement update in information form (the centralized KF, and the oracle of the tests).

    ``P = (P̄⁻¹ + Hᵀ R⁻¹ H)⁻¹``
    ``x = P (P̄⁻¹ x̄ + Hᵀ R⁻¹ z)``

    Parameters
    ----------
    x_bar : ndarray, shape (d,)
        Prior mean.
    P_bar : ndarray, shape (d, d)
        Prior covariance, SPD.
    z : ndarray, shape (m,)
        All measurements stacked (``m = 0`` returns the prior).
    H : ndarray, shape (m, d)
    R : ndarray, shape (m, m)
        SPD (block diagonal when the sensors are independent).

    Returns
    -------
    x : ndarray, shape (d,)
    P : ndarray, shape (d, d)
        Symmetrized and checked SPD.

    Raises
    ------
    ValueError
        On inconsistent shapes.
    EstimatorError
        On a non-finite value or a non-SPD matrix.
    """
    x_bar = _as_vector("x_bar", x_bar)
    d = x_bar.shape[0]
    P_bar = _as_square("P_bar", P_bar, d)
    H = _as_matrix("H", H, cols=d)
    s, S = prior_information(x_bar, P_bar)  # s = P̄⁻¹ x̄, S = P̄⁻¹
    c, C = local_information(z, H, R)  # c = Hᵀ R⁻¹ z, C = Hᵀ R⁻¹ H
    P = _spd_inverse(symmetrize(S + C), "posterior information P_bar^-1 + H^T R^-1 H")
    x: FloatArray = P @ (s + c)
    check_finite("x", x)
    return x, P
