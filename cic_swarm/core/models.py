"""Evader models and their analytic Jacobians (spec implicit-control.md §1–2).

Evader j reacts to every herder i through d_ij = x_j − u_i, r_ij = ‖d_ij‖:

- inverse:      g_j = θ_j Σ_i d_ij / r_ij³
- exponential:  g_j = θ_j κ_j Σ_i d_ij exp(−r_ij²/σ_j²),  κ_j = 1 if min_i r_ij < τ_j else β_j
- cohesion:     g_j += c Σ_{k≠j} e_jk (c_r/ρ³ − c_a ρ²),  e_jk = x_j − x_k, ρ = ‖e_jk‖   (paper eq. 11)
- saturation:   f_j = a tanh(b g_j) per component, a = v_max/√2, b = 5

Public functions take positions as ``(M, 2)`` / ``(N, 2)`` arrays; Jacobians are returned in the stacked
layout ``x = [x1x, x1y, x2x, …]`` used by the control law, i.e. ``J_x`` is ``(2M, 2M)`` and ``J_u`` is
``(2M, 2N)``. Every herd may be heterogeneous: each evader has its own model and parameters.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cic_swarm.core.errors import ConfigError

Array = NDArray[np.float64]

SATURATION_GAIN = 5.0
"""b in f = a tanh(b g): the slope of the speed saturation (spec §1)."""


@dataclass(frozen=True)
class Cohesion:
    """Evader–evader interaction c Σ e (c_r/ρ³ − c_a ρ²) (paper eq. 11). Paper: c=2e-4, c_r=c_a=1."""

    c: float
    c_r: float
    c_a: float


@dataclass(frozen=True)
class HerdModel:
    """Per-evader model parameters of a (possibly heterogeneous) herd of M evaders.

    Parameters
    ----------
    theta : (M,) gain θ_j of each evader.
    exponential : (M,) bool, True where evader j follows the exponential model (else inverse).
    beta, tau, sigma : (M,) parameters of the exponential model (ignored for inverse evaders).
    saturation : apply the tanh speed saturation f = a tanh(b g).
    v_max : saturation speed [m/s]; a = v_max/√2.
    cohesion : evader–evader interaction, or None.
    """

    theta: Array
    exponential: NDArray[np.bool_]
    beta: Array
    tau: Array
    sigma: Array
    saturation: bool = True
    v_max: float = 0.4
    cohesion: Cohesion | None = None
    _any_exp: bool = field(init=False, repr=False, compare=False)
    _theta2: Array = field(init=False, repr=False, compare=False)  # θ_j per coordinate (M, 2), read-only

    def __post_init__(self) -> None:
        m = self.theta.shape
        for name in ("exponential", "beta", "tau", "sigma"):
            if getattr(self, name).shape != m:
                raise ConfigError(f"HerdModel.{name} has shape {getattr(self, name).shape}, expected {m}")
        object.__setattr__(self, "_any_exp", bool(np.any(self.exponential)))
        theta2 = np.repeat(np.asarray(self.theta, dtype=np.float64)[:, None], 2, axis=1)
        theta2.setflags(write=False)
        object.__setattr__(self, "_theta2", theta2)

    @property
    def M(self) -> int:
        return int(self.theta.shape[0])

    @classmethod
    def uniform(
        cls,
        M: int,
        model: str = "inverse",
        theta: float = 1.0,
        beta: float = 0.5,
        tau: float = 1.0,
        sigma: float = 2.0,
        saturation: bool = True,
        v_max: float = 0.4,
        cohesion: Cohesion | None = None,
    ) -> HerdModel:
        """A homogeneous herd of M evaders of one model."""
        if model not in ("inverse", "exponential"):
            raise ConfigError(f"model must be 'inverse' or 'exponential', got {model!r}")
        full = np.full
        return cls(
            theta=full(M, float(theta)),
            exponential=full(M, model == "exponential"),
            beta=full(M, float(beta)),
            tau=full(M, float(tau)),
            sigma=full(M, float(sigma)),
            saturation=saturation,
            v_max=v_max,
            cohesion=cohesion,
        )


def _weights(model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array, Array]:
    """d_ij = x_j − u_i (N, M, 2), r²_ij (N, M), kernel weight w_ij (N, M) and gain θκ_j per coordinate (M, 2).

    g_j = θκ_j Σ_i w_ij d_ij with w = 1/r³ (inverse) or e^{−r²/σ²} (exponential).
    """
    d = x - u[:, None]
    dd = d * d
    r2 = dd[..., 0] + dd[..., 1]
    inv_r3 = r2**-1.5
    if not model._any_exp:
        return d, r2, inv_r3, model._theta2
    exp_mask = model.exponential
    w = np.where(exp_mask, np.exp(-r2 / model.sigma**2), inv_r3)
    near = r2.min(axis=0) < model.tau**2
    kappa = np.where(exp_mask & ~near, model.beta, 1.0)
    return d, r2, w, model._theta2 * kappa[:, None]


def _slopes(model: HerdModel, r2: Array, w: Array) -> Array:
    """α (N, M) of the kernel P = w I − α d dᵀ: α = 3/r⁵ = 3 w/r² (inverse), 2 e^{−r²/σ²}/σ² = 2 w/σ² (exp.)."""
    if not model._any_exp:
        alpha: Array = 3.0 * w / r2
        return alpha
    out: Array = w * np.where(model.exponential, 2.0 / model.sigma**2, 3.0 / r2)
    return out


def _cohesion_terms(coh: Cohesion, x: Array) -> tuple[Array, Array, Array, Array]:
    """e (M,M,2), ρ² (M,M) with the diagonal set to 1, φ (M,M), ψ (M,M); diagonal terms zeroed."""
    e = x[:, None, :] - x[None, :, :]
    rho2 = e[..., 0] ** 2 + e[..., 1] ** 2
    np.fill_diagonal(rho2, 1.0)
    inv_rho3 = rho2**-1.5
    phi = coh.c_r * inv_rho3 - coh.c_a * rho2
    psi = 3.0 * coh.c_r * inv_rho3 / rho2 + 2.0 * coh.c_a
    np.fill_diagonal(phi, 0.0)
    np.fill_diagonal(psi, 0.0)
    return e, rho2, phi, psi


def raw_velocity(model: HerdModel, x: Array, u: Array) -> Array:
    """The unsaturated evader velocity g(x, u).

    Parameters
    ----------
    x : (M, 2) evader positions [m].   u : (N, 2) herder positions [m].

    Returns
    -------
    g : (M, 2) [m/s], spec §1 (inverse / exponential, plus cohesion, paper eq. 11).
    """
    d, _, w, gain = _weights(model, x, u)
    g = gain * _herder_sum(w, d)  # g_j = θκ_j Σ_i w_ij d_ij
    if model.cohesion is not None:
        e, _, phi, _ = _cohesion_terms(model.cohesion, x)
        g = g + model.cohesion.c * np.einsum("jk,jkc->jc", phi, e)
    out: Array = g
    return out


def evader_velocity(model: HerdModel, x: Array, u: Array) -> Array:
    """Evader velocity f(x, u) = a tanh(b g) (or g without saturation).

    Parameters
    ----------
    x : (M, 2) evader positions [m].   u : (N, 2) herder positions [m].

    Returns
    -------
    f : (M, 2) evader velocities [m/s].
    """
    g = raw_velocity(model, x, u)
    if model.saturation:
        a = model.v_max / np.sqrt(2.0)
        f: Array = a * np.tanh(SATURATION_GAIN * g)
        return f
    return g


def evader_jacobians(model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array]:
    """Velocity and analytic Jacobians of the evader dynamics (spec §2).

    Kernels: P_inv(d) = (I − 3 d dᵀ/r²)/r³, P_exp(d) = e^{−r²/σ²}(I − 2 d dᵀ/σ²),
    Q(e) = φ(ρ) I − (3 c_r/ρ⁵ + 2 c_a) e eᵀ; ∂g_j/∂x_j = θκ Σ_i P(d_ij) + c Σ_k Q(e_jk),
    ∂g_j/∂x_k = −c Q(e_jk), ∂g_j/∂u_i = −θκ P(d_ij); with saturation ∂f_j = D_j ∂g_j,
    D_j = diag(a b (1 − tanh²(b g_j))). The jump of κ is ignored (as in the paper).

    Parameters
    ----------
    x : (M, 2) evader positions [m].   u : (N, 2) herder positions [m].

    Returns
    -------
    f : (2M,) stacked evader velocity.
    J_x : (2M, 2M) ∂f/∂x.
    J_u : (2M, 2N) ∂f/∂u.
    """
    M, N = x.shape[0], u.shape[0]
    d, r2, w, gain = _weights(model, x, u)
    g = gain * _herder_sum(w, d)  # g_j = θκ_j Σ_i w_ij d_ij (herder terms)
    coh = model.cohesion
    if coh is not None:
        e, _, phi, psi = _cohesion_terms(coh, x)
        g = g + coh.c * np.einsum("jk,jkc->jc", phi, e)  # + c Σ_k φ(ρ_jk) e_jk
    # row scale of every Jacobian row (j, a): K_ja = D_ja θκ_j, D = a b (1 − tanh²(b g)) (or 1)
    if model.saturation:
        a = model.v_max / np.sqrt(2.0)
        t = np.tanh(SATURATION_GAIN * g)
        f = a * t  # f = a tanh(b g)
        D = a * SATURATION_GAIN * (1.0 - t * t)  # (M, 2)
        K = gain * D
    else:
        f, D = g, None
        K = gain
    # −P_ij = α_ij d_ij d_ijᵀ − w_ij I   (N, M, 2, 2)
    alpha = _slopes(model, r2, w)
    negP = np.multiply((alpha[..., None] * d)[..., :, None], d[..., None, :], out=np.empty((N, M, 2, 2)))
    negP.reshape(N, M, 4)[..., ::3] -= w[..., None]  # the diagonal entries [0, 0], [1, 1] (C order: a view)
    # ∂f_j/∂u_i = −D_j θκ_j P(d_ij): rows (j, a), columns (i, b)   (M, 2, N, 2)
    J_u = (negP.transpose(1, 2, 0, 3) * K[:, :, None, None]).reshape(2 * M, 2 * N)
    # herder part of ∂f_j/∂x_j = D_j θκ_j Σ_i P(d_ij) = −Σ_i ∂f_j/∂u_i: J_u times −[I₂; …; I₂]   (2M, 2)
    diag_blocks = J_u @ _minus_stacked_identities(N)
    if coh is None:
        Jx = np.zeros((2 * M, 2 * M))
        Jx.reshape(-1)[_block_diagonal_index(M)] = diag_blocks.reshape(-1)
    else:
        # Q(e_jk) = φ I − ψ e eᵀ; ∂g_j/∂x_k = −c Q(e_jk) (k ≠ j), ∂g_j/∂x_j += c Σ_k Q(e_jk)
        Qm = -psi[..., None, None] * (e[..., :, None] * e[..., None, :])  # (M, M, 2, 2)
        Qm[..., 0, 0] += phi
        Qm[..., 1, 1] += phi
        Jx4 = -coh.c * Qm.transpose(0, 2, 1, 3)  # (M, 2, M, 2)
        idx = np.arange(M)
        Jx4[idx, :, idx, :] += coh.c * Qm.sum(axis=1)
        if D is not None:
            Jx4 *= D[:, :, None, None]
        Jx4[idx, :, idx, :] += diag_blocks.reshape(M, 2, 2)
        Jx = Jx4.reshape(2 * M, 2 * M)
    return f.reshape(2 * M), Jx, J_u


def _herder_sum(w: Array, d: Array) -> Array:
    """Σ_i w_ij d_ij over the herders: w (N, M), d (N, M, 2) → (M, 2), as M products (1, N) @ (N, 2)."""
    out: Array = np.matmul(w.T[:, None, :], d.transpose(1, 0, 2)).reshape(-1, 2)
    return out


@functools.lru_cache(maxsize=16)
def _minus_stacked_identities(N: int) -> Array:
    """−[I₂; I₂; …; I₂] (2N, 2): right-multiplying a (p, 2N) matrix sums its N column blocks, negated."""
    out: Array = -np.tile(np.eye(2), (N, 1))
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _block_diagonal_index(M: int) -> NDArray[np.intp]:
    """Flat indices of the M diagonal 2×2 blocks of a (2M, 2M) matrix, block by block, row-major (4M,)."""
    j = np.arange(M)[:, None, None]
    a = np.arange(2)[None, :, None]
    b = np.arange(2)[None, None, :]
    idx: NDArray[np.intp] = ((2 * j + a) * (2 * M) + 2 * j + b).reshape(-1)
    idx.setflags(write=False)
    return idx


def flatten(p: Array) -> Array:
    """(n, 2) positions → stacked (2n,) vector (the core's internal layout)."""
    return p.reshape(-1)


def unflatten(v: Array) -> Array:
    """Stacked (2n,) vector → (n, 2) positions."""
    return v.reshape(-1, 2)
