"""Compiled kernels of the per-step core (numba, cached on disk): the fast path of :mod:`cic_swarm.core.backend`.

Each kernel computes what one reference function computes (named in its docstring), in one compiled call with
explicit loops instead of a chain of numpy calls on 10×10 arrays, whose cost is almost all per-call overhead.
The reference functions stay the oracle: tests compare every kernel to them (to 1e-12 relative) on random states.
The sums run in a different order than numpy's, so results agree to round-off, not bit for bit.

The herd is passed packed (see :class:`cic_swarm.core.backend.PackedHerd`): per evader a model code
(:data:`INVERSE`, :data:`EXPONENTIAL`) and its parameters θ, β, τ², σ² (unused ones ignored), the saturation
amplitude a (0 = no saturation) and the cohesion (c, c_r, c_a) with ``has_cohesion``.

Compilation: ``cache=True`` writes the machine code next to this file (``__pycache__``) or, where the package
directory is read-only, under ``NUMBA_CACHE_DIR`` or the user's cache directory (numba's rule); a process that
finds it loads it in milliseconds instead of compiling. The first process on a fresh install compiles.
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

# Explicit signatures: every kernel is compiled (or loaded from the cache) once, when this module is imported,
# never in the middle of a run. Inputs are read-only C-contiguous arrays (a writeable array converts to that
# type; a non-contiguous one does not, and the caller makes it contiguous); outputs are fresh arrays.
_R1 = nt.Array(nt.float64, 1, "C", readonly=True)
_R2 = nt.Array(nt.float64, 2, "C", readonly=True)
_I1 = nt.Array(nt.int64, 1, "C", readonly=True)
_W1 = nt.Array(nt.float64, 1, "C")
_W2 = nt.Array(nt.float64, 2, "C")
_HERD = (_R2, _R2, _I1, _R1, _R1, _R1, _R1, nt.float64, nt.boolean, nt.float64, nt.float64, nt.float64)


_Tuple: Any = nt.Tuple


def _kernel(signature: object) -> Callable[[Callable[..., Any]], Any]:
    """numba.njit with an explicit signature (compiled or loaded at import), cached on disk."""
    out: Callable[[Callable[..., Any]], Any] = numba.njit(
        signature, cache=True, nogil=True, error_model="numpy"
    )
    return out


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
    Jf = np.empty((m2, d))  # the evader rows of J_ξ
    Jf[:, :m2] = Jfx
    Jf[:, m2:] = Jfu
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
