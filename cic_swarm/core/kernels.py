"""Compiled kernels of the per-step core (numba, cached on disk): the fast path of :mod:`cic_swarm.core.backend`.

Each kernel computes what one reference function computes (named in its docstring), in one compiled call with
explicit loops instead of a chain of numpy calls on 10×10 arrays, whose cost is almost all per-call overhead.
The reference functions stay the oracle: tests compare every kernel to them (to 1e-12 relative) on random states.
The sums run in a different order than numpy's, so results agree to round-off, not bit for bit. One kernel is a
different method, not a transcription: :func:`fusion_quasi_newton` (the fusion by quasi-Newton from
:func:`fusion_start`'s surrogate optimum) is compared on what it returns — the optimum (f within 1e-9 of the
reference Newton solver's) and the exact Frank–Wolfe gap at its λ (tests/unit/test_fusion_quasi_newton.py).

The herd is passed packed (see :class:`cic_swarm.core.backend.PackedHerd`): per evader a model code
(:data:`INVERSE`, :data:`EXPONENTIAL`) and its parameters θ, β, τ², σ² (unused ones ignored), the saturation
amplitude a (0 = no saturation) and the cohesion (c, c_r, c_a) with ``has_cohesion``.

Compilation: each public kernel has an explicit signature (:data:`SIGNATURES`) and is compiled for it — or
loaded from numba's cache — by :func:`prepare`, not at import: a run prepares the kernels it uses before it starts
(:meth:`cic_swarm.core.backend.FastCore.prepare`), so a fresh install compiles only those (the default CIC run
needs 5 of the 19). ``cache=True`` writes the machine code next to this file (``__pycache__``) or, where the
package directory is read-only, under ``NUMBA_CACHE_DIR`` or the user's cache directory (numba's rule); a process
that finds it loads it in milliseconds instead of compiling.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba import types as nt

from cic_swarm.core.models import SATURATION_GAIN

INVERSE = 0
"""Model code of the inverse evader: w = r⁻³, α = 3 r⁻⁵, gain θ."""
EXPONENTIAL = 1
"""Model code of the exponential evader: w = e^{−r²/σ²}, α = 2w/σ², gain θκ (κ = 1 if min r < τ else β)."""

_B = SATURATION_GAIN

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

# Explicit signatures: a kernel is compiled (or loaded from the cache) once, for its signature, by prepare().
# Inputs are read-only C-contiguous arrays (a writeable array converts to that type; a non-contiguous one does
# not, and the caller makes it contiguous); outputs are fresh arrays.
_R1 = nt.Array(nt.float64, 1, "C", readonly=True)
_R2 = nt.Array(nt.float64, 2, "C", readonly=True)
_I1 = nt.Array(nt.int64, 1, "C", readonly=True)
_W1 = nt.Array(nt.float64, 1, "C")
_W2 = nt.Array(nt.float64, 2, "C")
_HERD = (_R2, _R2, _I1, _R1, _R1, _R1, _R1, nt.float64, nt.boolean, nt.float64, nt.float64, nt.float64)


_Tuple: Any = nt.Tuple


SIGNATURES: dict[str, Any] = {}
"""The public kernels by name, each with the one signature :func:`prepare` compiles it for."""
_PREPARED: set[str] = set()
CALLS: dict[str, tuple[str, ...]] = {
    "plant_step": ("herd_velocity",),
    "codkf_round": ("identical_groups", "fusion_newton"),
    "codkf_round_qn": ("identical_groups", "fusion_start", "fusion_quasi_newton"),
}
"""The public kernels each public kernel calls (directly or through a helper; a test reads the sources)."""


def _kernel(signature: object) -> Callable[[Callable[..., Any]], Any]:
    """numba.njit, cached on disk, registered in :data:`SIGNATURES` with its signature (compiled by
    :func:`prepare`)."""

    def register(fn: Callable[..., Any]) -> Any:
        SIGNATURES[fn.__name__] = signature
        return _jit(fn)

    return register


def prepared() -> frozenset[str]:
    """The kernels :func:`prepare` has readied in this process."""
    return frozenset(_PREPARED)


def prepare(name: str) -> Any:
    """The kernel ``name`` compiled for its signature (or loaded from the cache; once per process), with further
    compilation disabled: a call whose arrays do not convert to the signature raises ``TypeError`` (numba's
    "No matching definition"), which the backend answers by making them C-contiguous float64."""
    kernel = globals()[name]
    if name in _PREPARED:
        return kernel
    if name not in SIGNATURES:
        raise KeyError(f"{name!r} is not a kernel (one of {', '.join(sorted(SIGNATURES))})")
    for callee in CALLS.get(name, ()):  # compiled first: the caller then calls it for its signature
        prepare(callee)
    signature = SIGNATURES[name]
    try:  # (numba compiles under its own global lock; herders as threads of one process may race here)
        kernel.compile(signature)
    except RuntimeError:  # "compilation disabled": another thread compiled it and closed it in between
        if tuple(signature.args) not in kernel.overloads:
            raise
    kernel.disable_compile()
    _PREPARED.add(name)
    return kernel


@_jit
def _herder_terms(
    x: np.ndarray,
    u: np.ndarray,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    d: np.ndarray,
    w: np.ndarray,
    alpha: np.ndarray,
    gain: np.ndarray,
    g: np.ndarray,
) -> None:
    """d_ij = x_j − u_i (N, M, 2), w and α (N, M), the row gain γ (M,) and g_j = γ_j Σ_i w_ij d_ij (M, 2)."""
    N, M = u.shape[0], x.shape[0]
    for j in range(M):
        rmin = math.inf
        for i in range(N):
            d0 = x[j, 0] - u[i, 0]
            d1 = x[j, 1] - u[i, 1]
            d[i, j, 0] = d0
            d[i, j, 1] = d1
            r2 = d0 * d0 + d1 * d1
            rmin = min(rmin, r2)
            if kind[j] == INVERSE:
                wij = r2**-1.5
                w[i, j] = wij
                alpha[i, j] = 3.0 * wij / r2
            else:
                wij = math.exp(-r2 / sigma2[j])
                w[i, j] = wij
                alpha[i, j] = wij * (2.0 / sigma2[j])
        if kind[j] == INVERSE or rmin < tau2[j]:
            gain[j] = theta[j]
        else:
            gain[j] = theta[j] * beta[j]
        s0 = 0.0
        s1 = 0.0
        for i in range(N):
            s0 += w[i, j] * d[i, j, 0]
            s1 += w[i, j] * d[i, j, 1]
        g[j, 0] = gain[j] * s0
        g[j, 1] = gain[j] * s1


@_jit
def _cohesion_phi_psi(x: np.ndarray, c_r: float, c_a: float, phi: np.ndarray, psi: np.ndarray) -> None:
    """φ(ρ) = c_r/ρ³ − c_a ρ², ψ = 3 c_r/ρ⁵ + 2 c_a for every pair (M, M), zero on the diagonal."""
    M = x.shape[0]
    for j in range(M):
        for k in range(M):
            if k == j:
                phi[j, k] = 0.0
                psi[j, k] = 0.0
                continue
            e0 = x[j, 0] - x[k, 0]
            e1 = x[j, 1] - x[k, 1]
            rho2 = e0 * e0 + e1 * e1
            inv3 = rho2**-1.5
            phi[j, k] = c_r * inv3 - c_a * rho2
            psi[j, k] = 3.0 * c_r * inv3 / rho2 + 2.0 * c_a


@_kernel(_W2(*_HERD))
def herd_velocity(
    x: np.ndarray,
    u: np.ndarray,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    sat_a: float,
    has_cohesion: bool,
    c: float,
    c_r: float,
    c_a: float,
) -> np.ndarray:
    """f (M, 2) = a tanh(b g) (g without saturation): :func:`cic_swarm.core.models.evader_velocity`."""
    N, M = u.shape[0], x.shape[0]
    d = np.empty((N, M, 2))
    w = np.empty((N, M))
    alpha = np.empty((N, M))
    gain = np.empty(M)
    g = np.empty((M, 2))
    _herder_terms(x, u, kind, theta, beta, tau2, sigma2, d, w, alpha, gain, g)
    if has_cohesion:
        phi = np.empty((M, M))
        psi = np.empty((M, M))
        _cohesion_phi_psi(x, c_r, c_a, phi, psi)
        for j in range(M):
            s0 = 0.0
            s1 = 0.0
            for k in range(M):
                s0 += phi[j, k] * (x[j, 0] - x[k, 0])
                s1 += phi[j, k] * (x[j, 1] - x[k, 1])
            g[j, 0] += c * s0
            g[j, 1] += c * s1
    if sat_a > 0.0:
        for j in range(M):
            g[j, 0] = sat_a * math.tanh(_B * g[j, 0])
            g[j, 1] = sat_a * math.tanh(_B * g[j, 1])
    return g


@_jit
def _herd_linearise(
    x: np.ndarray,
    u: np.ndarray,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    sat_a: float,
    has_cohesion: bool,
    c: float,
    c_r: float,
    c_a: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f (2M,), J_x = ∂f/∂x (2M, 2M), J_u = ∂f/∂u (2M, 2N): :func:`cic_swarm.core.models.evader_jacobians`.

    ∂g_j/∂u_i = γ_j (α d dᵀ − w I),  ∂g_j/∂x_j = −Σ_i ∂g_j/∂u_i;  cohesion Q = φ I − ψ e eᵀ:
    ∂g_j/∂x_k = −c Q_jk, ∂g_j/∂x_j += c Σ_k Q_jk;  saturation: every row (j, a) times D_ja = a b (1 − tanh²).
    """
    N, M = u.shape[0], x.shape[0]
    d = np.empty((N, M, 2))
    w = np.empty((N, M))
    alpha = np.empty((N, M))
    gain = np.empty(M)
    g = np.empty((M, 2))
    _herder_terms(x, u, kind, theta, beta, tau2, sigma2, d, w, alpha, gain, g)
    Jx = np.zeros((2 * M, 2 * M))
    Ju = np.empty((2 * M, 2 * N))
    if has_cohesion:
        phi = np.empty((M, M))
        psi = np.empty((M, M))
        _cohesion_phi_psi(x, c_r, c_a, phi, psi)
        for j in range(M):
            s0 = 0.0
            s1 = 0.0
            q00 = 0.0
            q01 = 0.0
            q11 = 0.0
            for k in range(M):
                e0 = x[j, 0] - x[k, 0]
                e1 = x[j, 1] - x[k, 1]
                s0 += phi[j, k] * e0
                s1 += phi[j, k] * e1
                a00 = c * (phi[j, k] - psi[j, k] * e0 * e0)  # c Q_jk
                a01 = c * (-psi[j, k] * e0 * e1)
                a11 = c * (phi[j, k] - psi[j, k] * e1 * e1)
                Jx[2 * j, 2 * k] = -a00
                Jx[2 * j, 2 * k + 1] = -a01
                Jx[2 * j + 1, 2 * k] = -a01
                Jx[2 * j + 1, 2 * k + 1] = -a11
                q00 += a00
                q01 += a01
                q11 += a11
            g[j, 0] += c * s0
            g[j, 1] += c * s1
            Jx[2 * j, 2 * j] += q00
            Jx[2 * j, 2 * j + 1] += q01
            Jx[2 * j + 1, 2 * j] += q01
            Jx[2 * j + 1, 2 * j + 1] += q11
    f = np.empty(2 * M)
    for j in range(M):
        for a in range(2):
            if sat_a > 0.0:
                t = math.tanh(_B * g[j, a])
                f[2 * j + a] = sat_a * t
                D = sat_a * _B * (1.0 - t * t)
            else:
                f[2 * j + a] = g[j, a]
                D = 1.0
            K = D * gain[j]
            r = 2 * j + a
            if has_cohesion and D != 1.0:
                for col in range(2 * M):
                    Jx[r, col] *= D
            s0 = 0.0
            s1 = 0.0
            for i in range(N):
                da = d[i, j, a]
                v0 = alpha[i, j] * da * d[i, j, 0]
                v1 = alpha[i, j] * da * d[i, j, 1]
                if a == 0:
                    v0 -= w[i, j]
                else:
                    v1 -= w[i, j]
                Ju[r, 2 * i] = K * v0
                Ju[r, 2 * i + 1] = K * v1
                s0 += Ju[r, 2 * i]
                s1 += Ju[r, 2 * i + 1]
            Jx[r, 2 * j] -= s0
            Jx[r, 2 * j + 1] -= s1
    return f, Jx, Ju


@_jit
def _clip(udot: np.ndarray, v_max: float) -> np.ndarray:
    """Each row of udot (N, 2) rescaled to norm ≤ v_max: :func:`cic_swarm.core.control.clip_speeds`."""
    N = udot.shape[0]
    out = np.empty((N, 2))
    for i in range(N):
        n = math.hypot(udot[i, 0], udot[i, 1])
        s = v_max / max(n, v_max)
        out[i, 0] = udot[i, 0] * s
        out[i, 1] = udot[i, 1] * s
    return out


@_jit
def _cholesky_solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """A w = b for a symmetric positive definite A (p, p) by its Cholesky factor; (w, False) if A is not PD."""
    p = A.shape[0]
    L = np.zeros((p, p))
    for j in range(p):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return b.copy(), False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, p):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    y = np.empty(p)
    for i in range(p):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    for i in range(p - 1, -1, -1):
        t = y[i]
        for k in range(i + 1, p):
            t -= L[k, i] * y[k]
        y[i] = t / L[i, i]
    return y, True


@_kernel(_W2(_R2, nt.float64))
def clip_speeds(udot: np.ndarray, v_max: float) -> np.ndarray:
    """Each row of udot (N, 2) rescaled to norm ≤ v_max: :func:`cic_swarm.core.control.clip_speeds`."""
    return _clip(udot, v_max)


@_jit
def _ic_law(
    f: np.ndarray,
    Jfx: np.ndarray,
    Ju: np.ndarray,
    x: np.ndarray,
    x_ref: np.ndarray,
    xd_ref: np.ndarray,
    ff: np.ndarray,
    use_ff: bool,
    F1: float,
    F2: float,
    damping: float,
    v_max: float,
) -> tuple[np.ndarray, bool]:
    """(u̇ (N, 2), ok) of IC for y = x: :func:`cic_swarm.core.control.ic_law_from_jacobians` (eqs. 2–6).

    h = f + F1 (x − x*) − ẋ*,  rhs = −F2 h − (∂f/∂x f + F1 f) [+ ff],  u̇ = clip(J_uᵀ (J_u J_uᵀ + λ I)⁻¹ rhs);
    ``ff`` (2M,) is the feed-forward F1 ẋ* + ẍ*, added when ``use_ff``. ``ok`` is False when J_u J_uᵀ + λ I
    is not numerically positive definite: the caller then takes the reference's LU fallback.
    """
    p, q = Ju.shape
    rhs = np.empty(p)
    for r in range(p):
        s = 0.0
        for col in range(p):
            s += Jfx[r, col] * f[col]
        h = f[r] + F1 * (x.flat[r] - x_ref.flat[r]) - xd_ref.flat[r]
        rhs[r] = -F2 * h - (s + F1 * f[r])
        if use_ff:
            rhs[r] += ff[r]
    A = np.empty((p, p))
    for r in range(p):
        for col in range(r + 1):
            s = 0.0
            for k in range(q):
                s += Ju[r, k] * Ju[col, k]
            A[r, col] = s
            A[col, r] = s
        A[r, r] += damping
    wv, ok = _cholesky_solve(A, rhs)
    udot = np.empty((q // 2, 2))
    for k in range(q):
        s = 0.0
        for r in range(p):
            s += Ju[r, k] * wv[r]
        udot[k // 2, k % 2] = s
    return _clip(udot, v_max), ok


@_jit
def _predict_known_input(
    xi: np.ndarray,
    P: np.ndarray,
    f: np.ndarray,
    udot: np.ndarray,
    Jfx: np.ndarray,
    Jfu: np.ndarray,
    dt: float,
    Q: float,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """(ξ̄, P̄, finite): :func:`cic_swarm.core.estimator.predict` with the known-input linearisation.

    ξ̄ = ξ̂ + T [f; u̇];  with J_f = [∂f/∂x, ∂f/∂u] (the evader rows of J_ξ, the herder rows zero):
    P̄ = sym(P + T Q I + 2T J P (evader rows) + T² J P Jᵀ (evader block)) = Φ P Φᵀ + T Q I.
    """
    d = P.shape[0]
    m2 = f.shape[0]
    n2 = d - m2
    xi_bar = np.empty(d)
    for r in range(m2):
        xi_bar[r] = xi[r] + dt * f[r]
    for r in range(n2):
        xi_bar[m2 + r] = xi[m2 + r] + dt * udot.flat[r]
    Jf = np.empty((m2, d))  # the evader rows of J_ξ (element by element: an array assignment compiles numba's
    for r in range(m2):  # shape-mismatch message formatting, seconds of the first compile)
        for col in range(m2):
            Jf[r, col] = Jfx[r, col]
        for col in range(n2):
            Jf[r, m2 + col] = Jfu[r, col]
    JP = np.dot(Jf, P)  # the evader rows of J P (BLAS gemm)
    JPJ = np.dot(JP, Jf.T)  # J P Jᵀ, non-zero in the evader block only
    Pb = P.copy()
    dt2 = dt * dt
    for r in range(m2):
        for col in range(d):
            Pb[r, col] += 2.0 * dt * JP[r, col]
        for col in range(m2):
            Pb[r, col] += dt2 * JPJ[r, col]
    out = np.empty((d, d))
    total = 0.0
    for r in range(d):
        for col in range(r, d):
            v = 0.5 * (Pb[r, col] + Pb[col, r])
            if r == col:
                v += dt * Q
            out[r, col] = v
            out[col, r] = v
            total += v
    for r in range(d):
        total += xi_bar[r]
    return xi_bar, out, math.isfinite(total)


@_jit
def _lu_solve(K: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """K x = b by Gaussian elimination with partial pivoting (what LAPACK gesv computes); False if singular."""
    n = K.shape[0]
    A = K.copy()
    x = b.copy()
    for c in range(n):
        piv = c
        best = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > best:
                best = abs(A[r, c])
                piv = r
        if best == 0.0:
            return x, False
        if piv != c:
            for j in range(n):
                A[c, j], A[piv, j] = A[piv, j], A[c, j]
            x[c], x[piv] = x[piv], x[c]
        for r in range(c + 1, n):
            m = A[r, c] / A[c, c]
            if m != 0.0:
                for j in range(c + 1, n):
                    A[r, j] -= m * A[c, j]
                x[r] -= m * x[c]
    for r in range(n - 1, -1, -1):
        t = x[r]
        for j in range(r + 1, n):
            t -= A[r, j] * x[j]
        x[r] = t / A[r, r]
    return x, True


@_jit
def _simplex_qp(H: np.ndarray, g: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, bool]:
    """(δ, ok): :func:`cic_swarm.core.fusion._simplex_qp`, the primal active-set QP of the Newton step.

    argmin_δ gᵀδ + ½ δᵀHδ  s.t.  1ᵀδ = 0,  λ + δ ≥ 0; each working set solves [[H_FF, 1], [1ᵀ, 0]] [p; ν] =
    [−∇_F; 0]. ``ok`` is False when a KKT matrix is singular (the caller then runs the reference, whose
    least-squares fallback handles it).
    """
    k = g.shape[0]
    delta = np.zeros(k)
    free = lam > 0.0
    gmax = 1.0
    for i in range(k):
        gmax = max(gmax, abs(g[i]))
    tol = 4.0 * 2.220446049250313e-16 * gmax
    for _ in range(8 * k + 20):
        F = np.flatnonzero(free)
        n = F.shape[0]
        grad = g + np.dot(H, delta)
        K = np.ones((n + 1, n + 1))
        for a in range(n):
            for b in range(n):
                K[a, b] = H[F[a], F[b]]
        K[n, n] = 0.0
        rhs = np.zeros(n + 1)
        for a in range(n):
            rhs[a] = -grad[F[a]]
        sol, ok = _lu_solve(K, rhs)
        if not ok:
            return delta, False
        nu = sol[n]
        alpha = 1.0
        block = -1
        best = math.inf
        for a in range(n):
            p = sol[a]
            if p < 0.0:
                ratio = (lam[F[a]] + delta[F[a]]) / -p
                if ratio < best:
                    best = ratio
                    block = F[a]
        if best < 1.0:
            alpha = max(0.0, best)
        else:
            block = -1
        for a in range(n):
            delta[F[a]] += alpha * sol[a]
        if block >= 0:  # a weight hit zero: fix it and re-solve
            delta[block] = -lam[block]
            free[block] = False
            continue
        Hd = g + np.dot(H, delta)
        i_min = -1
        eta_min = math.inf
        for i in range(k):
            if not free[i]:
                eta = Hd[i] + nu
                if eta < eta_min:
                    eta_min = eta
                    i_min = i
        if i_min < 0 or eta_min >= -tol:
            break
        free[i_min] = True
    return delta, True


TRACE_COV = 0
"""Objective code of ``trace_cov`` (min Tr S(λ)⁻¹) for :func:`fusion_derivatives`."""
LOGDET = 1
"""Objective code of ``logdet`` (max log det S(λ))."""


@_jit
def _fused_cholesky(S: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """S(λ) = sym(Σ_j λ_j S_j) (d, d), its lower Cholesky factor L (LAPACK potrf) and whether it is PD."""
    k, d, _ = S.shape
    M = np.dot(lam, S.reshape(k, d * d)).reshape(d, d)  # Σ_j λ_j S_j (BLAS gemv)
    Sf = 0.5 * (M + M.T)
    try:
        L = np.linalg.cholesky(Sf)
    except Exception:  # not positive definite
        return Sf, Sf, False
    for a in range(d):
        if not (L[a, a] > 0.0 and math.isfinite(L[a, a])):
            return Sf, L, False
    return Sf, L, True


@_jit
def _lower_inverse(L: np.ndarray) -> np.ndarray:
    """L⁻¹ of a lower-triangular L (d, d) by forward substitution (what LAPACK trtri computes)."""
    d = L.shape[0]
    X = np.zeros((d, d))
    for c in range(d):
        X[c, c] = 1.0 / L[c, c]
        for r in range(c + 1, d):
            t = 0.0
            for m in range(c, r):
                t += L[r, m] * X[m, c]
            X[r, c] = -t / L[r, r]
    return X


_R3 = nt.Array(nt.float64, 3, "C", readonly=True)


@_jit
def _fusion_value(S: np.ndarray, lam: np.ndarray, objective: int) -> tuple[float, bool]:
    """(f, PD): :func:`cic_swarm.core.fusion._natural_value` of S(λ) — Tr S(λ)⁻¹ or log det S(λ)."""
    _, L, ok = _fused_cholesky(S, lam)
    if not ok:
        return 0.0, False
    d = L.shape[0]
    if objective == LOGDET:
        v = 0.0
        for a in range(d):
            v += math.log(L[a, a])
        return 2.0 * v, True
    X = _lower_inverse(L)  # Tr S⁻¹ = Tr(L⁻ᵀ L⁻¹) = ‖L⁻¹‖_F²
    v = 0.0
    for a in range(d):
        for b in range(a + 1):
            v += X[a, b] * X[a, b]
    return v, True


@_jit
def _transposes(G: np.ndarray) -> np.ndarray:
    """Each (d, d) slice of G (k, d, d) transposed, element by element (an array assignment would compile
    numba's shape-mismatch message formatting: seconds of the first compile)."""
    k, d, _ = G.shape
    Gt = np.empty((k, d, d))
    for m in range(k):
        for a in range(d):
            for b in range(d):
                Gt[m, a, b] = G[m, b, a]
    return Gt


@_jit
def _fusion_first(
    S: np.ndarray, lam: np.ndarray, objective: int
) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray, bool]:
    """(f, g, gap, P, W, PD): the first-order part of :func:`_fusion_derivatives` (its arithmetic), with
    P = S(λ)⁻¹ = L⁻ᵀ L⁻¹ and W (P² for ``trace_cov``, P for ``logdet``) kept for the Hessian
    (:func:`_hessian`), which a Newton iteration needs only where it takes a step."""
    k, d, _ = S.shape
    _, L, ok = _fused_cholesky(S, lam)
    if not ok:
        return 0.0, np.zeros(k), 0.0, L, L, False
    X = _lower_inverse(L)
    Pm = np.dot(X.T, X)
    P = 0.5 * (Pm + Pm.T)
    if objective == TRACE_COV:
        W = np.dot(P, P)
        value = 0.0
        for a in range(d):
            value += P[a, a]
    else:
        W = P
        value = 0.0
        for a in range(d):
            value += math.log(L[a, a])
        value *= 2.0
    Sflat = S.reshape(k, d * d)
    g = -np.dot(Sflat, W.reshape(d * d))  # −⟨S_j, W⟩ (P and S_j symmetric)
    gl = 0.0
    gmin = math.inf
    for j in range(k):
        gl += g[j] * lam[j]
        gmin = min(gmin, g[j])
    return value, g, max(0.0, gl - gmin), P, W, True


@_jit
def _fusion_derivatives(
    S: np.ndarray, lam: np.ndarray, objective: int
) -> tuple[float, np.ndarray, np.ndarray, float, bool]:
    """(f, g, H, gap, PD): :func:`cic_swarm.core.fusion._derivatives` — the natural f, gradient and Hessian of
    the minimised f and the Frank–Wolfe gap at λ, with P = S(λ)⁻¹ = L⁻ᵀ L⁻¹ (:func:`_fusion_first`, then
    :func:`_hessian`):

    trace_cov: g_j = −⟨S_j, P²⟩, H_jk = 2 Tr(P S_j P S_k P);  logdet: g_j = −⟨S_j, P⟩, H_jk = Tr(P S_j P S_k).
    """
    k = S.shape[0]
    value, g, gap, P, W, ok = _fusion_first(S, lam, objective)
    if not ok:
        return 0.0, g, np.zeros((k, k)), 0.0, False
    return value, g, _hessian(S, P, W, objective), gap, True


_ARMIJO = 1e-4
_GAP_HALVINGS = 30
_ROUNDOFF = 64.0 * 2.220446049250313e-16


@_jit
def _simplex_point(lam: np.ndarray, t: float, step: np.ndarray) -> np.ndarray:
    """clip(λ + t δ, 0) renormalised onto the simplex."""
    trial: np.ndarray = np.maximum(lam + t * step, 0.0)
    return trial / np.sum(trial)  # type: ignore[no-any-return]


@_kernel(_Tuple((_W1, nt.int64, nt.float64, nt.float64, nt.int64))(_R3, nt.int64, _R1, nt.float64, nt.int64))
def fusion_newton(
    S: np.ndarray, objective: int, lam0: np.ndarray, gap_tol: float, max_iter: int
) -> tuple[np.ndarray, int, float, float, int]:
    """(λ, iterations, f, gap, status): :func:`cic_swarm.core.fusion._newton` from λ₀ in one compiled call.

    Damped Newton on the simplex: each step the active-set QP of the quadratic model, Armijo backtracking in
    the PD cone, and when f is flat at round-off along the step, steps judged by the gap; stop on the gap.
    status 0: done; 1: S(λ₀) is not positive definite; 2: a KKT matrix was singular (the caller then runs the
    reference, whose least-squares fallback handles it).
    """
    k = S.shape[0]
    lam = lam0.copy()
    value, g, gap, P, W, ok = _fusion_first(S, lam, objective)
    if not ok:
        return lam, 0, 0.0, 0.0, 1
    iterations = 0
    while True:
        if gap <= gap_tol * max(1.0, abs(value)) or iterations >= max_iter:
            break
        f = value if objective == TRACE_COV else -value
        H = _hessian(S, P, W, objective)  # (where a step is taken: at the last point only the gap is read)
        trH = 0.0
        for j in range(k):
            trH += H[j, j]
        mu = 1e-12 * max(trH / k, 2.2250738585072014e-308)
        gl = 0.0
        for j in range(k):
            gl += g[j] * lam[j]
        g_c = g - gl
        Hmu = H.copy()
        for j in range(k):
            Hmu[j, j] += mu
        step, qp_ok = _simplex_qp(Hmu, g_c, lam)
        if not qp_ok:
            return lam, iterations, value, gap, 2
        slope = 0.0
        for j in range(k):
            slope += g_c[j] * step[j]
        if not slope < 0.0:
            break
        allowance = _ROUNDOFF * max(1.0, abs(f))
        accepted = False
        trial = lam
        t = 1.0
        while -t * slope > allowance:
            trial = _simplex_point(lam, t, step)
            v, pd = _fusion_value(S, trial, objective)
            f_trial = (v if objective == TRACE_COV else -v) if pd else math.inf
            if f_trial <= f + _ARMIJO * t * slope + allowance:
                accepted = True
                break
            t *= 0.5
        if accepted:
            value_n, g_n, gap_n, P_n, W_n, ok_n = _fusion_first(S, trial, objective)
        else:
            t = 1.0
            ok_n = False
            for _ in range(_GAP_HALVINGS):
                trial = _simplex_point(lam, t, step)
                value_n, g_n, gap_n, P_n, W_n, pd = _fusion_first(S, trial, objective)
                if pd and gap_n < gap:
                    accepted = True
                    ok_n = True
                    break
                t *= 0.5
            if not accepted:
                break
        if not ok_n:
            break
        lam, value, g, gap, P, W = trial, value_n, g_n, gap_n, P_n, W_n
        iterations += 1
    return lam, iterations, value, gap, 0


@_jit
def _lower_inverse_rows(L: np.ndarray) -> np.ndarray:
    """L⁻¹ of a lower-triangular L (d, d) by forward substitution, row by row (what LAPACK trtri computes).

    X[r, :r] = −(Σ_{m<r} L[r, m] X[m, :r]) / L[r, r]: the inner loop is an axpy along a row (contiguous,
    vectorised), ≈ 4× faster at d = 110 than :func:`_lower_inverse`'s column-wise dot products.
    """
    d = L.shape[0]
    X = np.zeros((d, d))
    for r in range(d):
        for m in range(r):
            a = L[r, m]
            if a != 0.0:
                for c in range(m + 1):
                    X[r, c] -= a * X[m, c]
        inv = 1.0 / L[r, r]
        for c in range(r):
            X[r, c] *= inv
        X[r, r] = inv
    return X


@_jit
def _gram_lower(X: np.ndarray) -> np.ndarray:
    """XᵀX (d, d) of a lower-triangular X, exactly symmetric: P[a, b] = Σ_{r ≥ a ≥ b} X[r, a] X[r, b] on the
    lower triangle (d³/6 multiply-adds, rows contiguous), mirrored — ≈ 25 % faster at d = 110 than a dense
    gemm followed by the symmetrisation."""
    d = X.shape[0]
    P = np.zeros((d, d))
    for r in range(d):
        for a in range(r + 1):
            xa = X[r, a]
            if xa != 0.0:
                for b in range(a + 1):
                    P[a, b] += xa * X[r, b]
    for a in range(d):
        for b in range(a):
            P[b, a] = P[a, b]
    return P


@_jit
def _hessian(S: np.ndarray, P: np.ndarray, W: np.ndarray, objective: int) -> np.ndarray:
    """The exact Hessian (k, k) of the minimised f at P = S(λ)⁻¹ (W = P² for ``trace_cov``, unused otherwise):
    trace_cov H_jm = 2 Tr(P S_j P S_m P), logdet H_jm = Tr(P S_j P S_m) — two (resp. one) stacked products
    (k d, d)·(d, d), the arithmetic of :func:`_fusion_derivatives`."""
    k, d, _ = S.shape
    G = np.dot(S.reshape(k * d, d), P).reshape(k, d, d)  # S_j P = (P S_j)ᵀ
    Gt = _transposes(G)
    if objective == TRACE_COV:
        C = np.dot(S.reshape(k * d, d), W).reshape(k, d * d)  # C_j = S_j P²
        Hm = 2.0 * np.dot(C, Gt.reshape(k, d * d).T)
    else:
        Hm = np.dot(Gt.reshape(k, d * d), G.reshape(k, d * d).T)
    H = np.empty((k, k))
    for j in range(k):
        for m in range(k):
            H[j, m] = 0.5 * (Hm[j, m] + Hm[m, j])
    return H


@_jit
def _exact_hessian(S: np.ndarray, P: np.ndarray, objective: int) -> np.ndarray:
    """:func:`_hessian` at P = S(λ)⁻¹ (forms P² for ``trace_cov``)."""
    if objective == TRACE_COV:
        return _hessian(S, P, np.dot(P, P), objective)
    return _hessian(S, P, P, objective)


@_jit
def _first_order(
    S: np.ndarray, lam: np.ndarray, objective: int
) -> tuple[float, np.ndarray, float, np.ndarray, bool]:
    """(f, g, gap, P, PD): :func:`cic_swarm.core.fusion._first_order` — the natural f, the gradient of the
    minimised f, the Frank–Wolfe gap and P = S(λ)⁻¹ = L⁻ᵀ L⁻¹:
    trace_cov g_j = −⟨S_j, P²⟩;  logdet g_j = −⟨S_j, P⟩;  gap = gᵀλ − min_j g_j."""
    k, d, _ = S.shape
    _, L, ok = _fused_cholesky(S, lam)
    if not ok:
        return 0.0, np.zeros(k), 0.0, L, False
    P = _gram_lower(_lower_inverse_rows(L))  # P = L⁻ᵀ L⁻¹
    value = 0.0
    if objective == TRACE_COV:
        W = np.dot(P, P)
        for a in range(d):
            value += P[a, a]
    else:
        W = P
        for a in range(d):
            value += math.log(L[a, a])
        value *= 2.0
    g = -np.dot(S.reshape(k, d * d), W.reshape(d * d))
    gl = 0.0
    gmin = math.inf
    for j in range(k):
        gl += g[j] * lam[j]
        gmin = min(gmin, g[j])
    return value, g, max(0.0, gl - gmin), P, True


@_jit
def _value_rows(S: np.ndarray, lam: np.ndarray, objective: int) -> tuple[float, bool]:
    """(f, PD): :func:`_fusion_value` with :func:`_lower_inverse_rows` (Tr S⁻¹ = ‖L⁻¹‖_F², log det S)."""
    _, L, ok = _fused_cholesky(S, lam)
    if not ok:
        return 0.0, False
    d = L.shape[0]
    v = 0.0
    if objective == LOGDET:
        for a in range(d):
            v += math.log(L[a, a])
        return 2.0 * v, True
    X = _lower_inverse_rows(L)
    for a in range(d):
        for b in range(a + 1):
            v += X[a, b] * X[a, b]
    return v, True


@_jit
def _surrogate(D: np.ndarray, lam: np.ndarray, objective: int) -> tuple[float, np.ndarray, np.ndarray]:
    """The diagonal surrogate of the minimised f (each S_j replaced by its diagonal D_j (k, d)) at λ:
    s = Σ_j λ_j D_j;  trace_cov f̃ = Σ_a 1/s_a, g̃_j = −Σ_a D_ja/s_a², H̃_jm = 2 Σ_a D_ja D_ma/s_a³;
    logdet f̃ = −Σ_a log s_a, g̃_j = −Σ_a D_ja/s_a, H̃_jm = Σ_a D_ja D_ma/s_a². Exact when every S_j is
    diagonal; O(k² d), no d×d product."""
    k, d = D.shape
    s = np.dot(lam, D)
    f = 0.0
    w1 = np.empty(d)
    w2 = np.empty(d)
    for a in range(d):
        if objective == TRACE_COV:
            f += 1.0 / s[a]
            w1[a] = 1.0 / (s[a] * s[a])
            w2[a] = 2.0 / (s[a] * s[a] * s[a])
        else:
            f -= math.log(s[a])
            w1[a] = 1.0 / s[a]
            w2[a] = 1.0 / (s[a] * s[a])
    g = np.empty(k)
    H = np.empty((k, k))
    for j in range(k):
        t = 0.0
        for a in range(d):
            t += D[j, a] * w1[a]
        g[j] = -t
        for m in range(j + 1):
            t = 0.0
            for a in range(d):
                t += D[j, a] * D[m, a] * w2[a]
            H[j, m] = t
            H[m, j] = t
    return f, g, H


_SURROGATE_ITER = 30


@_jit
def _diagonals(S: np.ndarray) -> np.ndarray:
    """D (k, d): the diagonal of every S_j."""
    k, d, _ = S.shape
    D = np.empty((k, d))
    for j in range(k):
        for a in range(d):
            D[j, a] = S[j, a, a]
    return D


@_kernel(_W1(_R3, nt.int64))
def fusion_start(S: np.ndarray, objective: int) -> np.ndarray:
    """A cold start λ₀ (k,) for :func:`fusion_quasi_newton`: the minimiser over the simplex of the diagonal
    surrogate (:func:`_surrogate`), by damped Newton with the active-set QP from the uniform λ (at most 30
    steps, O(k² d) each). Any λ on the simplex is a valid start; this one is typically 10–30× closer in f
    to the optimum than the uniform λ on CIC-like problems, which saves two to four quasi-Newton steps."""
    k = S.shape[0]
    D = _diagonals(S)
    lam = np.full(k, 1.0 / k)
    for _ in range(_SURROGATE_ITER):
        f, g, H = _surrogate(D, lam, objective)
        gl = 0.0
        gmin = math.inf
        trH = 0.0
        for j in range(k):
            gl += g[j] * lam[j]
            gmin = min(gmin, g[j])
            trH += H[j, j]
        if gl - gmin <= 1e-12 * max(1.0, abs(f)):
            break
        Hmu = H.copy()
        for j in range(k):
            Hmu[j, j] += 1e-12 * max(trH / k, 2.2250738585072014e-308)
        step, ok = _simplex_qp(Hmu, g - gl, lam)
        if not ok:
            break
        slope = 0.0
        for j in range(k):
            slope += (g[j] - gl) * step[j]
        if not slope < 0.0:
            break
        t = 1.0
        moved = False
        while -t * slope > _ROUNDOFF * max(1.0, abs(f)):
            trial = _simplex_point(lam, t, step)
            if _surrogate(D, trial, objective)[0] <= f + _ARMIJO * t * slope:
                lam = trial
                moved = True
                break
            t *= 0.5
        if not moved:  # the decrease is below f's resolution: take the full step if it lowers the gap
            trial = _simplex_point(lam, 1.0, step)
            g_t = _surrogate(D, trial, objective)[1]
            gl_t = 0.0
            gmin_t = math.inf
            for j in range(k):
                gl_t += g_t[j] * trial[j]
                gmin_t = min(gmin_t, g_t[j])
            if not gl_t - gmin_t < gl - gmin:
                break
            lam = trial
    return lam


_QN_MAX_STEPS = 20
"""Quasi-Newton steps after which the iteration goes on with exact Newton steps (a safety net: CIC-like
problems take 3–10; generic ill-conditioned ones can converge only linearly under BFGS)."""


@_kernel(
    _Tuple((_W1, nt.int64, nt.float64, nt.float64, nt.int64))(
        _R3, nt.int64, _R1, nt.float64, nt.int64, nt.boolean
    )
)
def fusion_quasi_newton(
    S: np.ndarray, objective: int, lam0: np.ndarray, gap_tol: float, max_iter: int, warm: bool
) -> tuple[np.ndarray, int, float, float, int]:
    """(λ, iterations, f, gap, status): the fusion program of :func:`cic_swarm.core.fusion._newton` solved by
    a quasi-Newton method on the simplex — the same QP step, Armijo search, round-off fallback and stop on the
    exact Frank–Wolfe gap, but the model Hessian B is not the exact one at every step.

    Cold start (``warm`` False): λ₀ is :func:`fusion_start`'s point, kept if f(λ₀) ≤ f(uniform) (else the
    uniform λ), and B₀ is the diagonal surrogate's Hessian there (:func:`_surrogate`: no d×d product). Warm
    start: λ₀ as given, B₀ the exact Hessian (2k d×d products; near the optimum this is Newton's first step).
    Then BFGS updates B ← B − B s sᵀ B / sᵀBs + y yᵀ / sᵀy (s = λ₊ − λ, y = g₊ − g; skipped when
    sᵀy ≤ 1e-12 sᵀBs). Each step costs one first-order evaluation (factor, L⁻¹, P, P², g ≈ 3 d×d products)
    instead of Newton's 2k + 3. After a backtracked step, a step that gives no descent or f no resolvable
    decrease, or 20 quasi-Newton steps, the iteration continues as exact Newton (:func:`fusion_newton`'s
    steps), so it is never less robust than that. status: as :func:`fusion_newton` (0 done, 1 S(λ₀) not PD,
    2 a singular KKT matrix).
    """
    k = S.shape[0]
    lam = lam0.copy()
    value, g, gap, P, ok = _first_order(S, lam, objective)
    if (
        not warm
    ):  # the surrogate's optimum only if it beats the uniform λ (it may sit on a near-singular face)
        uniform = np.full(k, 1.0 / k)
        v_u, pd_u = _value_rows(S, uniform, objective)
        if pd_u and (not ok or (v_u < value if objective == TRACE_COV else v_u > value)):
            lam = uniform
            value, g, gap, P, ok = _first_order(S, lam, objective)
    if not ok:
        return lam, 0, 0.0, 0.0, 1
    newton = False  # exact Newton steps from here on
    if warm and not gap <= gap_tol * max(1.0, abs(value)):
        B = _exact_hessian(S, P, objective)
    else:
        B = _surrogate(_diagonals(S), lam, objective)[2]
    iterations = 0
    while True:
        if gap <= gap_tol * max(1.0, abs(value)) or iterations >= max_iter:
            break
        if not newton and iterations >= _QN_MAX_STEPS:
            newton = True
            B = _exact_hessian(S, P, objective)
        f = value if objective == TRACE_COV else -value
        trB = 0.0
        gl = 0.0
        for j in range(k):
            trB += B[j, j]
            gl += g[j] * lam[j]
        Bmu = B.copy()
        for j in range(k):
            Bmu[j, j] += 1e-12 * max(trB / k, 2.2250738585072014e-308)
        g_c = g - gl
        step, qp_ok = _simplex_qp(Bmu, g_c, lam)
        if not qp_ok:
            return lam, iterations, value, gap, 2
        slope = 0.0
        for j in range(k):
            slope += g_c[j] * step[j]
        if not slope < 0.0:
            if newton:
                break
            newton = True  # a worn model: retry with the exact Hessian
            B = _exact_hessian(S, P, objective)
            continue
        allowance = _ROUNDOFF * max(1.0, abs(f))
        accepted = False
        have_first = False
        backtracked = False
        trial = lam
        value_n, g_n, gap_n, P_n = value, g, gap, P
        t = 1.0
        while -t * slope > allowance:  # Armijo backtracking; the full step gets its first order at once
            trial = _simplex_point(lam, t, step)
            if t == 1.0:
                value_n, g_n, gap_n, P_n, pd = _first_order(S, trial, objective)
                have_first = pd
                v = value_n
            else:
                v, pd = _value_rows(S, trial, objective)
            f_trial = (v if objective == TRACE_COV else -v) if pd else math.inf
            if f_trial <= f + _ARMIJO * t * slope + allowance:
                accepted = True
                backtracked = t < 1.0
                break
            t *= 0.5
        if accepted and not have_first:
            value_n, g_n, gap_n, P_n, pd = _first_order(S, trial, objective)
            if not pd:
                break
        if not accepted:  # f flat at round-off along the step: judge by the gap (full step, then halved)
            if not newton and -slope > allowance:  # not round-off: the model is poor; Newton from here
                newton = True
                B = _exact_hessian(S, P, objective)
                continue
            t = 1.0
            for _ in range(_GAP_HALVINGS):
                trial = _simplex_point(lam, t, step)
                value_n, g_n, gap_n, P_n, pd = _first_order(S, trial, objective)
                if pd and gap_n < gap:
                    accepted = True
                    break
                t *= 0.5
            if not accepted:
                if newton:
                    break
                newton = True
                B = _exact_hessian(S, P, objective)
                continue
        s = trial - lam
        y = g_n - g
        lam, value, g, gap, P = trial, value_n, g_n, gap_n, P_n
        iterations += 1
        newton = newton or backtracked
        if gap <= gap_tol * max(1.0, abs(value)):
            break
        if newton:  # the exact Hessian at the new point
            B = _exact_hessian(S, P, objective)
            continue
        Bs = np.dot(B, s)
        sBs = 0.0
        sy = 0.0
        for j in range(k):
            sBs += s[j] * Bs[j]
            sy += s[j] * y[j]
        if sBs > 0.0 and sy > 1e-12 * sBs:
            for j in range(k):
                for m in range(k):
                    B[j, m] += y[j] * y[m] / sy - Bs[j] * Bs[m] / sBs
    return lam, iterations, value, gap, 0


@_kernel(_Tuple((_W1, nt.boolean))(_R2, _R1, _R1))
def simplex_qp(H: np.ndarray, g: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, bool]:
    """(δ, ok): :func:`cic_swarm.core.fusion._simplex_qp` (see :func:`_simplex_qp`)."""
    return _simplex_qp(H, g, lam)


@_kernel(_Tuple((nt.float64, nt.boolean))(_R3, _R1, nt.int64))
def fusion_value(S: np.ndarray, lam: np.ndarray, objective: int) -> tuple[float, bool]:
    """(f, PD): :func:`cic_swarm.core.fusion._natural_value` of S(λ) (see :func:`_fusion_value`)."""
    return _fusion_value(S, lam, objective)


@_kernel(_Tuple((nt.float64, _W1, _W2, nt.float64, nt.boolean))(_R3, _R1, nt.int64))
def fusion_derivatives(
    S: np.ndarray, lam: np.ndarray, objective: int
) -> tuple[float, np.ndarray, np.ndarray, float, bool]:
    """(f, g, H, gap, PD): :func:`cic_swarm.core.fusion._derivatives` (see :func:`_fusion_derivatives`)."""
    return _fusion_derivatives(S, lam, objective)


@_kernel(_Tuple((_W1, _W2, _W2))(*_HERD))
def herd_linearise(
    x: np.ndarray,
    u: np.ndarray,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    sat_a: float,
    has_cohesion: bool,
    c: float,
    c_r: float,
    c_a: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f, ∂f/∂x, ∂f/∂u: :func:`cic_swarm.core.models.evader_jacobians` (see :func:`_herd_linearise`)."""
    return _herd_linearise(x, u, kind, theta, beta, tau2, sigma2, sat_a, has_cohesion, c, c_r, c_a)


@_kernel(
    _Tuple((_W2, nt.boolean))(
        _R1, _R2, _R2, _R2, _R2, _R1, _R1, nt.boolean, nt.float64, nt.float64, nt.float64, nt.float64
    )
)
def ic_law(
    f: np.ndarray,
    Jfx: np.ndarray,
    Ju: np.ndarray,
    x: np.ndarray,
    x_ref: np.ndarray,
    xd_ref: np.ndarray,
    ff: np.ndarray,
    use_ff: bool,
    F1: float,
    F2: float,
    damping: float,
    v_max: float,
) -> tuple[np.ndarray, bool]:
    """(u̇, ok): :func:`cic_swarm.core.control.ic_law_from_jacobians` (see :func:`_ic_law`)."""
    return _ic_law(f, Jfx, Ju, x, x_ref, xd_ref, ff, use_ff, F1, F2, damping, v_max)


@_kernel(_Tuple((_W1, _W2, nt.boolean))(_R1, _R2, _R1, _R2, _R2, _R2, nt.float64, nt.float64))
def predict_known_input(
    xi: np.ndarray,
    P: np.ndarray,
    f: np.ndarray,
    udot: np.ndarray,
    Jfx: np.ndarray,
    Jfu: np.ndarray,
    dt: float,
    Q: float,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """(ξ̄, P̄, finite): :func:`cic_swarm.core.estimator.predict` (see :func:`_predict_known_input`)."""
    return _predict_known_input(xi, P, f, udot, Jfx, Jfu, dt, Q)


_R3H = nt.Array(nt.float64, 3, "C", readonly=True)


@_kernel(
    _Tuple((_W2, _W1, _W2, _W1, _W2, nt.int64))(
        _R1,
        _R2,
        nt.int64,
        _I1,
        _R1,
        _R1,
        _R1,
        _R1,
        nt.float64,
        nt.boolean,
        nt.float64,
        nt.float64,
        nt.float64,
        _R3H,
        _R3H,
        _R2,
        nt.boolean,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.int64,
        nt.int64,
    )
)
def herder_plan(
    xi: np.ndarray,
    P: np.ndarray,
    M: int,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    sat_a: float,
    has_cohesion: bool,
    c: float,
    c_r: float,
    c_a: float,
    x_ref: np.ndarray,
    xd_ref: np.ndarray,
    ff: np.ndarray,
    use_ff: bool,
    F1: float,
    F2: float,
    damping: float,
    v_max: float,
    dt: float,
    Q: float,
    own: int,
    keep_at: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """A herder's control steps of one stretch in one call: per step IC on the estimate, then the prediction
    with that u̇ as a known input — what ``HerderCore.plan`` does step by step (:func:`_herd_linearise`,
    :func:`_ic_law`, :func:`_predict_known_input` in turn, the same arithmetic).

    x_ref, xd_ref (steps, M, 2) and ff (steps, 2M) are the references (and feed-forward) of each step.
    Returns (own rows (steps, 2), ξ, P at the end, ξ, P at step ``keep_at`` (0 ≤ keep_at ≤ steps; −1: none),
    status): status 0 ok, 1 a step's J_u J_uᵀ + λI is not PD, 2 a prediction is not finite — then nothing
    is to be used and the caller runs the steps one by one (the reference's fallbacks and errors).
    """
    steps = x_ref.shape[0]
    rows = np.empty((steps, 2))
    cur_xi = xi.copy()
    cur_P = P.copy()
    kept_xi = cur_xi
    kept_P = cur_P
    for j in range(steps):
        if j == keep_at:
            kept_xi, kept_P = cur_xi, cur_P
        x = cur_xi[: 2 * M].reshape(M, 2)
        u = cur_xi[2 * M :].reshape(-1, 2)
        f, Jfx, Ju = _herd_linearise(x, u, kind, theta, beta, tau2, sigma2, sat_a, has_cohesion, c, c_r, c_a)
        udot, ok = _ic_law(
            f, Jfx, Ju, x, x_ref[j], xd_ref[j].reshape(-1), ff[j], use_ff, F1, F2, damping, v_max
        )
        if not ok:
            return rows, cur_xi, cur_P, kept_xi, kept_P, 1
        rows[j, 0] = udot[own, 0]
        rows[j, 1] = udot[own, 1]
        cur_xi, cur_P, finite = _predict_known_input(cur_xi, cur_P, f, udot, Jfx, Ju, dt, Q)
        if not finite:
            return rows, cur_xi, cur_P, kept_xi, kept_P, 2
    if keep_at == steps:
        kept_xi, kept_P = cur_xi, cur_P
    return rows, cur_xi, cur_P, kept_xi, kept_P, 0


@_kernel(_Tuple((_R3.copy(readonly=False), nt.boolean))(_R3, nt.float64))
def prior_stack(S: np.ndarray, sym_rtol: float) -> tuple[np.ndarray, bool]:
    """(0.5 (S_j + S_jᵀ) for each j, ok): :func:`cic_swarm.core.fusion._as_stack`'s checks in one pass —
    every entry finite, max |S_j − S_jᵀ| ≤ sym_rtol · max |S_j|, each symmetrised S_j positive definite
    (Cholesky). Not ok: the caller's checks name the failure."""
    k, d, _ = S.shape
    out = np.empty((k, d, d))
    for j in range(k):
        scale = 0.0
        asym = 0.0
        for a in range(d):
            for b in range(d):
                v = S[j, a, b]
                if not math.isfinite(v):
                    return out, False
                scale = max(scale, abs(v))
                asym = max(asym, abs(v - S[j, b, a]))
                out[j, a, b] = 0.5 * (v + S[j, b, a])
        if asym > sym_rtol * scale:
            return out, False
        _, pd = _cholesky(out[j])
        if not pd:
            return out, False
    return out, True


@_kernel(_I1.copy(readonly=False)(_R3, nt.float64))
def identical_groups(S: np.ndarray, rtol: float) -> np.ndarray:
    """The group of each prior (k,), groups numbered in order of first appearance:
    :func:`cic_swarm.core.fusion._identical_groups` — S_j joins the first group whose first member S_r has
    ‖S_j − S_r‖_F ≤ rtol · max(‖S_j‖_F, ‖S_r‖_F)."""
    k, d, _ = S.shape
    norms = np.empty(k)
    for j in range(k):
        t = 0.0
        for a in range(d):
            for b in range(d):
                t += S[j, a, b] * S[j, a, b]
        norms[j] = math.sqrt(t)
    label = np.full(k, -1, dtype=np.int64)
    reps = np.empty(k, dtype=np.int64)
    n = 0
    for j in range(k):
        for g in range(n):
            r = reps[g]
            tol = rtol * max(norms[j], norms[r])
            if abs(norms[j] - norms[r]) <= 2.0 * tol:
                t = 0.0
                for a in range(d):
                    for b in range(d):
                        e = S[j, a, b] - S[r, a, b]
                        t += e * e
                if math.sqrt(t) <= tol:
                    label[j] = g
                    break
        if label[j] < 0:
            reps[n] = j
            label[j] = n
            n += 1
    return label


@_jit
def _cholesky(A: np.ndarray) -> tuple[np.ndarray, bool]:
    """(L, PD): the lower Cholesky factor of a symmetric A (LAPACK potrf) and whether A is positive definite
    (a factor with a non-positive or non-finite diagonal counts as not)."""
    try:
        L = np.linalg.cholesky(A)
    except Exception:  # not positive definite
        return A, False
    for a in range(A.shape[0]):
        if not (L[a, a] > 0.0 and math.isfinite(L[a, a])):
            return L, False
    return L, True


@_jit
def _lower_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L⁻¹ b for a lower-triangular L (forward substitution)."""
    d = L.shape[0]
    y = np.empty(d)
    for i in range(d):
        t = b[i]
        for m in range(i):
            t -= L[i, m] * y[m]
        y[i] = t / L[i, i]
    return y


@_jit
def _lower_solve_t(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L⁻ᵀ b for a lower-triangular L (back substitution with Lᵀ)."""
    d = L.shape[0]
    x = np.empty(d)
    for i in range(d - 1, -1, -1):
        t = b[i]
        for m in range(i + 1, d):
            t -= L[m, i] * x[m]
        x[i] = t / L[i, i]
    return x


QUASI_NEWTON_MIN_DIM = 48
"""The state dimension from which the compiled fusion iterates by quasi-Newton (:func:`fusion_quasi_newton`).
Below it, exact Newton (:func:`fusion_newton`, the numpy reference's method): there a Hessian is cheap (d = 20:
quasi-Newton was only 1.0–1.2× faster) and Newton's quadratic convergence ends where the reference's does,
so the compiled runs stay within round-off of the reference's (a whole CIC 5×5 ``sim``: 9e-13 with Newton,
1e-8 with quasi-Newton, which stops elsewhere within the same 1e-10 gap and the herd amplifies it)."""


@_jit
def _simplex_projection(x: np.ndarray) -> np.ndarray:
    """:func:`cic_swarm.core.fusion._project_simplex` (sort-based Euclidean projection onto the simplex)."""
    k = x.shape[0]
    u = x.copy()  # sorted descending by insertion (k is the number of neighbours; no sort routine to compile)
    for j in range(1, k):
        v = u[j]
        i = j - 1
        while i >= 0 and u[i] < v:
            u[i + 1] = u[i]
            i -= 1
        u[i + 1] = v
    css = 0.0
    theta = 0.0
    for j in range(k):
        css += u[j]
        if u[j] - (css - 1.0) / (j + 1) > 0.0:
            theta = (css - 1.0) / (j + 1)
    out = np.maximum(x - theta, 0.0)
    return out / np.sum(out)  # type: ignore[no-any-return]


@_jit
def _groups(
    S: np.ndarray, w_start: np.ndarray, rtol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(label, reps, count, w0) of the identical priors: each prior's group (:func:`identical_groups`), each
    group's representative (its first member), size and summed warm-start weight."""
    k = S.shape[0]
    label = identical_groups(S, rtol)
    m = 0
    for j in range(k):
        m = max(m, label[j] + 1)
    reps = np.empty(m, dtype=np.int64)
    count = np.zeros(m)
    w0 = np.zeros(m)
    for j in range(k - 1, -1, -1):  # the first member of each group is its representative
        reps[label[j]] = j
    for j in range(k):
        count[label[j]] += 1.0
        w0[label[j]] += w_start[j]
    return label, reps, count, w0


@_jit
def _spread(
    S: np.ndarray, w: np.ndarray, label: np.ndarray, count: np.ndarray, objective: int, iterations: int
) -> tuple[np.ndarray, float, float, int, int]:
    """(λ, f, gap, iterations, status) from the groups' weights w: each member gets its group's share, and
    f and the gap are evaluated at that λ (status 3: S(λ) not PD)."""
    k = S.shape[0]
    lam = np.empty(k)
    for j in range(k):
        lam[j] = w[label[j]] / count[label[j]]
    lam = np.maximum(lam, 0.0)
    lam = lam / np.sum(lam)
    value, _g, gap, _P, _W, ok = _fusion_first(S, lam, objective)
    return lam, value, gap, iterations, 0 if ok else 3


@_jit
def _round_update(
    S: np.ndarray,
    s: np.ndarray,
    C: np.ndarray,
    c: np.ndarray,
    weights: tuple[np.ndarray, float, float, int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, int, int]:
    """The rest of :func:`codkf_round` from the weights' (λ, f, gap, iterations, status): status 0 ok, else
    nothing is to be used (1: S(λ₀) not positive definite, 2: a singular KKT matrix, 3: S(λ) at the returned λ
    not PD, 4: S* or S* + Y not PD, 5: x̂ not finite)."""
    k, d, _ = S.shape
    lam, value, gap, iterations, status = weights
    empty = np.zeros((0, 0))
    if status != 0:
        return lam, empty, lam, empty, lam, value, gap, iterations, status
    M = np.dot(lam, S.reshape(k, d * d)).reshape(d, d)
    S_star = 0.5 * (M + M.T)
    s_star = np.dot(lam, s)
    y = np.zeros(d)
    Ysum = np.zeros((d, d))
    for j in range(C.shape[0]):
        y += c[j]
        Ysum += C[j]
    Y = 0.5 * (Ysum + Ysum.T)
    L_star, ok_star = _cholesky(S_star)
    L, ok = _cholesky(S_star + Y)
    if not (ok_star and ok):
        return lam, empty, lam, empty, lam, value, gap, iterations, 4
    x_star = _lower_solve_t(L_star, _lower_solve(L_star, s_star))  # x* = S*⁻¹ s* = L*⁻ᵀ L*⁻¹ s*
    X = _lower_inverse(L)
    Pm = np.dot(X.T, X)
    P_hat = 0.5 * (Pm + Pm.T)
    x_hat = x_star + np.dot(P_hat, y - np.dot(Y, x_star))
    for a in range(d):
        if not math.isfinite(x_hat[a]):
            return lam, empty, lam, empty, lam, value, gap, iterations, 5
    return x_hat, P_hat, lam, S_star, s_star, value, gap, iterations, 0


_ROUND = _Tuple((_W1, _W2, _W1, _W2, _W1, nt.float64, nt.float64, nt.int64, nt.int64))(
    _R3, _R2, _R3, _R2, nt.int64, _R1, nt.boolean, nt.float64, nt.int64, nt.float64
)


@_kernel(_ROUND)
def codkf_round(
    S: np.ndarray,
    s: np.ndarray,
    C: np.ndarray,
    c: np.ndarray,
    objective: int,
    w_start: np.ndarray,
    warm: bool,
    gap_tol: float,
    max_iter: int,
    rtol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, int, int]:
    """One CO-DKF update (co-dkf.md §3 steps 3–5) in one call: what
    :func:`cic_swarm.core.kalman.codkf_update` computes with ``validate=False`` and the compiled fusion.

    S, s (k, d, d), (k, d): the priors' information in the fusion's order (ascending herder id); C, c: the
    measurements' information (any order); w_start (k,): the warm start in the fusion's order (if ``warm``).

    ``λ`` as :func:`cic_swarm.core.fusion._solve_fast` with the iteration ``FastCore.newton`` runs below
    :data:`QUASI_NEWTON_MIN_DIM` (:func:`fusion_newton` from the warm start or the uniform λ; identical priors
    share their group's weight; :func:`codkf_round_qn` is the same round with quasi-Newton, from there on); ``S* = sym(Σ λ_j S_j)``, ``s* = Σ λ_j s_j``, ``y = Σ c_j``,
    ``Y = sym(Σ C_j)``; ``x* = S*⁻¹ s*``, ``P̂ = (S* + Y)⁻¹ = L⁻ᵀ L⁻¹``, ``x̂ = x* + P̂ (y − Y x*)``.

    Returns (x̂, P̂, λ, S*, s*, f, gap, iterations, status); status 0 ok, else nothing is to be used and the
    caller runs the reference (1–3 from the weights, 4: S* or S* + Y not positive definite, 5: x̂ not finite).
    """
    label, reps, count, w0 = _groups(S, w_start, rtol)
    m = reps.shape[0]
    w, iterations, value, gap, status = np.ones(1), 0, 0.0, 0.0, 0  # one group: λ uniform
    if m > 1:
        R = np.ascontiguousarray(S[reps])
        w0 = _simplex_projection(w0) if warm else np.full(m, 1.0 / m)
        w, iterations, value, gap, status = fusion_newton(R, objective, w0, gap_tol, max_iter)
    if status == 0 and m < S.shape[0]:  # (each helper called from one place: one specialisation to compile)
        weights = _spread(S, w, label, count, objective, iterations)
    else:
        weights = (w, value, gap, iterations, status)
    return _round_update(S, s, C, c, weights)


@_kernel(_ROUND)
def codkf_round_qn(
    S: np.ndarray,
    s: np.ndarray,
    C: np.ndarray,
    c: np.ndarray,
    objective: int,
    w_start: np.ndarray,
    warm: bool,
    gap_tol: float,
    max_iter: int,
    rtol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, int, int]:
    """:func:`codkf_round` with the fusion by quasi-Newton (:func:`fusion_quasi_newton` from the warm start or
    from :func:`fusion_start`'s cold start): the runs' round from :data:`QUASI_NEWTON_MIN_DIM` on. Its lines
    repeat :func:`codkf_round`'s with the other solver on purpose: one kernel per solver, so that a run compiles
    only the one it uses (one kernel with both would compile both)."""
    label, reps, count, w0 = _groups(S, w_start, rtol)
    m = reps.shape[0]
    w, iterations, value, gap, status = np.ones(1), 0, 0.0, 0.0, 0  # one group: λ uniform
    if m > 1:
        R = np.ascontiguousarray(S[reps])
        w0 = _simplex_projection(w0) if warm else fusion_start(R, objective)
        w, iterations, value, gap, status = fusion_quasi_newton(R, objective, w0, gap_tol, max_iter, warm)
    if status == 0 and m < S.shape[0]:  # (each helper called from one place: one specialisation to compile)
        weights = _spread(S, w, label, count, objective, iterations)
    else:
        weights = (w, value, gap, iterations, status)
    return _round_update(S, s, C, c, weights)


@_kernel(_Tuple((_W1, _W2, nt.boolean))(_R1, _R2, _R1))
def prior_information(xi: np.ndarray, P: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """(s̄, S̄, ok): :func:`cic_swarm.core.kalman.prior_information` with ``validate=False`` — S̄ = P̄⁻¹ =
    sym(L⁻ᵀ L⁻¹) with P̄ = L Lᵀ, s̄ = L⁻ᵀ (L⁻¹ ξ̄); ok False (nothing to use: the caller runs the reference,
    which raises the error that names it) when ξ̄, P̄ or the measurement's c is not finite or P̄ not PD."""
    d = xi.shape[0]
    S = np.zeros((d, d))
    s = np.zeros(d)
    for a in range(d):
        if not (math.isfinite(xi[a]) and math.isfinite(c[a])):
            return s, S, False
        for b in range(d):
            if not math.isfinite(P[a, b]):
                return s, S, False
    L, ok = _cholesky(P)
    if not ok:
        return s, S, False
    X = _lower_inverse(L)
    Sm = np.dot(X.T, X)
    S = 0.5 * (Sm + Sm.T)
    s = np.dot(X.T, np.dot(X, xi))
    return s, S, True


@_kernel(_Tuple((_W2, _W2))(_R2, _R2, _R2, nt.float64, nt.float64, *_HERD[2:]))
def plant_step(
    x: np.ndarray,
    u: np.ndarray,
    udot: np.ndarray,
    dt: float,
    v_max: float,
    kind: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    tau2: np.ndarray,
    sigma2: np.ndarray,
    sat_a: float,
    has_cohesion: bool,
    c: float,
    c_r: float,
    c_a: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One forward-Euler step of the truth: (x + T f(x, u), u + T clip(u̇)) — :meth:`cic_swarm.world.plant.Plant.step`
    (:func:`herd_velocity`, :func:`_clip`) in one call."""
    f = herd_velocity(x, u, kind, theta, beta, tau2, sigma2, sat_a, has_cohesion, c, c_r, c_a)
    return x + dt * f, u + dt * _clip(udot, v_max)


@_kernel(_Tuple((nt.float64, nt.boolean))(_R1, _R2, _R1, _R1))
def nees(xi: np.ndarray, P: np.ndarray, x_true: np.ndarray, u_true: np.ndarray) -> tuple[float, bool]:
    """(eᵀ P⁻¹ e, PD) with e = ξ − [x; u] (the truth's positions flattened): :func:`cic_swarm.core.estimator.nees`
    of the stacked truth, by P = L Lᵀ and w = L⁻¹ e (‖w‖²); PD False when P is not positive definite."""
    m = x_true.shape[0]
    e = np.empty(xi.shape[0])
    for a in range(xi.shape[0]):
        e[a] = xi[a] - (x_true[a] if a < m else u_true[a - m])
    L, ok = _cholesky(P)
    if not ok:
        return 0.0, False
    w = _lower_solve(L, e)
    return float(np.dot(w, w)), True
