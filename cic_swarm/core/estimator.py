"""The herders' extended CO-DKF (spec co-dkf.md §1–3): prediction with the IC law, range-gated measurements,
information pairs and the round update. Pure numpy, no I/O.

The estimated state of every herder is ξ = [x_1 … x_M, u_1 … u_N] (d = 2M + 2N), stacked.

Prediction (paper eq. 7) every control step T, with the herders' motion entered as the IC law evaluated on the
estimate (the *known-input* linearisation, spec §1):

    ξ̄ = ξ̂ + T [f(x̂, û); u̇_IC(ξ̂)]
    Φ = I + T J_ξ,  J_ξ = [[∂f/∂x, ∂f/∂u], [0, 0]]      (known_input, default)
                    J_ξ = [[∂f/∂x, ∂f/∂u], [∂u̇/∂x, ∂u̇/∂u]]  (full_jacobian: the literal reading; diverges)
    P̄ = Φ P̂ Φᵀ + T Q I                                  (Q is a continuous-time intensity)

Measurement of herder i: the positions of every entity (evader or herder, itself included) within the
sensing radius d_m of its true position, each coordinate with noise R: z = H ξ + v, H selects those entities.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
from numpy.typing import NDArray

from cic_swarm.core.errors import EstimatorError
from cic_swarm.core.kalman import InfoPair, check_finite, prior_information
from cic_swarm.core.models import Array

IntArray = NDArray[np.int_]

_XY = np.arange(2)
_XY.setflags(write=False)
_potrf = scipy.linalg.lapack.dpotrf  # A = L Lᵀ
_trtrs = scipy.linalg.lapack.dtrtrs  # L x = b for a triangular L


@dataclass(frozen=True)
class MeasurementModel:
    """Range-gated position sensing: entities within ``sensing_radius_m``, noise variance ``R`` per coordinate."""

    M: int
    N: int
    sensing_radius_m: float
    R: float

    @property
    def d(self) -> int:
        return 2 * (self.M + self.N)

    def visible(self, i: int, x: Array, u: Array) -> IntArray:
        """Entity indices (0..M−1 evaders, M..M+N−1 herders) within range of herder i's true position u[i]."""
        return self._within_range(np.concatenate((x, u)), u[i])

    def _within_range(self, pos: Array, p: Array) -> IntArray:
        px, py = p.tolist()  # (a handful of entities: Python floats, the same IEEE arithmetic as the arrays')
        r2 = self.sensing_radius_m**2
        near = [e for e, (x, y) in enumerate(pos.tolist()) if (x - px) * (x - px) + (y - py) * (y - py) <= r2]
        return np.array(near, dtype=np.intp)

    def measure(self, i: int, x: Array, u: Array, rng: np.random.Generator) -> tuple[IntArray, Array]:
        """(indices (n,), z (n, 2)): noisy positions of the visible entities, z = p + N(0, R I₂)."""
        every = np.concatenate((x, u))
        idx = self._within_range(every, u[i])
        pos = every[idx]
        return idx, pos + rng.normal(0.0, math.sqrt(self.R), size=pos.shape)

    def information(self, indices: IntArray, z: Array) -> tuple[Array, Array]:
        """c = Hᵀ R⁻¹ z (d,), C = Hᵀ R⁻¹ H (d, d) for a selection H of the listed entities (diagonal R)."""
        d = self.d
        c = np.zeros(d)
        C = np.zeros((d, d))
        if indices.size:
            cols = (2 * np.asarray(indices)[:, None] + _XY).reshape(-1)  # coordinates 2e, 2e + 1 of entity e
            c[cols] = z.reshape(-1) / self.R
            C.flat[cols * (d + 1)] = 1.0 / self.R  # the diagonal entries (cols, cols)
        return c, C


def stack(x: Array, u: Array) -> Array:
    """The stacked state ξ = [x; u] (2M + 2N,) of evader (M, 2) and herder (N, 2) positions [m].

    The one place positions become a state vector; :meth:`EstimateState.split` is its inverse.
    """
    return np.concatenate([np.asarray(x).reshape(-1), np.asarray(u).reshape(-1)])


@dataclass
class EstimateState:
    """One herder's estimate: mean ξ (d,) and covariance P (d, d)."""

    xi: Array
    P: Array

    def split(self, M: int) -> tuple[Array, Array]:
        """(x̂ (M, 2), û (N, 2)) views of the mean."""
        return self.xi[: 2 * M].reshape(-1, 2), self.xi[2 * M :].reshape(-1, 2)


def initial_estimate(x0: Array, u0: Array, init_std_m: float, rng: np.random.Generator) -> EstimateState:
    """ξ̂₀ = ξ_true(0) + N(0, σ₀² I), P₀ = σ₀² I (σ₀ = init_std_m; a tiny floor keeps P₀ invertible)."""
    xi_true = stack(x0, u0)
    var = max(init_std_m, 1e-3) ** 2
    return EstimateState(
        xi_true + rng.normal(0.0, init_std_m, size=xi_true.shape), var * np.eye(xi_true.size)
    )


def predict(
    est: EstimateState,
    f: Array,
    J_fx: Array,
    J_fu: Array,
    udot: Array,
    dt: float,
    Q: float,
    J_u_rows: tuple[Array, Array] | None = None,
) -> EstimateState:
    """One extended prediction step (paper eq. 7) with the IC law as a known input (spec §1).

    Parameters
    ----------
    est : ξ̂ (d,), P̂ (d, d).
    f : (2M,) evader velocity f(x̂, û).   J_fx : (2M, 2M), J_fu : (2M, 2N) its Jacobians.
    udot : (N, 2) the IC law evaluated on ξ̂ (every herder's command as this herder predicts it).
    dt : control period T [s].   Q : continuous-time process-noise intensity [m²/s] (times I_d).
    J_u_rows : (∂u̇/∂x (2N, 2M), ∂u̇/∂u (2N, 2N)) for the ``full_jacobian`` variant, or None (known input).

    Returns
    -------
    The predicted estimate (ξ̄, P̄), P̄ symmetrized.
    """
    m2 = f.shape[0]
    P = est.P
    # Finiteness is checked once, after the arithmetic: a non-finite input always reaches ξ̄ or P̄ (P̂ is
    # copied into P̄, and every column of J_ξ meets the non-zero diagonal of P̂), and errstate keeps it from
    # raising floating-point warnings on the way. Only a failed check looks at the inputs, to say which.
    with np.errstate(all="ignore"):
        xi = est.xi + dt * np.concatenate([f, udot.reshape(-1)])
        # Φ P Φᵀ = P + T (J P + P Jᵀ) + T² J P Jᵀ, using the block structure of J_ξ
        if J_u_rows is None:  # J_ξ = [[J_fx, J_fu], [0, 0]]: only the evader rows of J P are non-zero
            J_f = np.concatenate((J_fx, J_fu), axis=1)  # (2M, d): the evader rows of J_ξ
            JP_top = J_f @ P  # (2M, d): the evader rows of J P
            # P + T (J P + P Jᵀ) + T² J P Jᵀ + T Q I is the symmetric part (taken below) of
            # P + T Q I + 2T J P + T² J P Jᵀ, which needs no transposed update
            P_bar = P + _scaled_identity(P.shape[0], dt * Q)
            P_bar[:m2] += (2.0 * dt) * JP_top  # 2T J P (evader rows)
            P_bar[:m2, :m2] += (dt * dt) * (JP_top @ J_f.T)  # T² J P Jᵀ (non-zero in the evader block only)
        else:
            J = np.zeros_like(P)
            J[:m2, :m2] = J_fx
            J[:m2, m2:] = J_fu
            J[m2:, :m2], J[m2:, m2:] = J_u_rows
            JP = J @ P
            P_bar = P + dt * (JP + JP.T) + (dt * dt) * (JP @ J.T)
            P_bar.flat[:: P.shape[0] + 1] += dt * Q
        P_bar = 0.5 * (P_bar + P_bar.T)
        # a finite sum of all entries ⇒ every entry is finite (a NaN or ±inf makes the sum non-finite)
        finite = math.isfinite(float(np.add.reduce(xi)) + float(np.add.reduce(P_bar, axis=None)))
    if not finite and not np.isfinite(np.concatenate((xi, P_bar.reshape(-1)))).all():  # (or an overflow)
        inputs = (est.xi, est.P.reshape(-1), f, J_fx.reshape(-1), J_fu.reshape(-1), udot.reshape(-1))
        if not np.isfinite(np.concatenate(inputs)).all():
            raise EstimatorError("prediction input (ξ̂, P̂, f, ∂f, u̇) is not finite; refusing to continue")
        raise EstimatorError("prediction produced a non-finite estimate (ξ̄ or P̄); refusing to continue")
    return EstimateState(xi, P_bar)


@functools.lru_cache(maxsize=8)
def _scaled_identity(d: int, scale: float) -> Array:
    """scale · I_d (read-only, shared)."""
    out: Array = scale * np.eye(d)
    out.setflags(write=False)
    return out


def make_info_pair(est: EstimateState, meas_info: tuple[Array, Array], *, validate: bool = True) -> InfoPair:
    """(c, C, s̄, S̄) of one herder for a round (spec §3 step 1) from its prior and its measurement information.

    ``validate=False`` (for a herder's own estimate, symmetric by construction) is passed to
    :func:`~cic_swarm.core.kalman.prior_information`.
    """
    check_finite("prior mean", est.xi)
    s, S = prior_information(est.xi, est.P, validate=validate)
    c, C = meas_info
    return InfoPair(c=c, C=C, s=s, S=S)


def neighbours(i: int, positions: dict[int, Array], comm_radius_m: float) -> list[int]:
    """J_i: herders whose reported position is within d_c of herder i's own (i included), ascending."""
    own = positions[i]
    xi, yi = own.tolist() if type(own) is np.ndarray else (float(v) for v in own)
    near = []
    for j, p in positions.items():  # (a handful of reporters: Python floats beat the arrays' overhead)
        pj = p.tolist() if type(p) is np.ndarray else [float(v) for v in p]
        if j == i or math.hypot(pj[0] - xi, pj[1] - yi) <= comm_radius_m:
            near.append(j)
    return sorted(near)


def nees(est: EstimateState, xi_true: Array) -> float:
    """Normalized estimation error squared eᵀ P⁻¹ e of the whole state ξ (d dof)."""
    e = est.xi - xi_true
    # P = L Lᵀ (LAPACK potrf), w = L⁻¹ e by forward substitution (trtrs): eᵀ P⁻¹ e = ‖w‖²
    L, info = _potrf(est.P, lower=True, clean=False)
    if info != 0:
        raise EstimatorError("P is not positive definite")
    w, _ = _trtrs(L, e, lower=True)
    return float(w @ w)


def ic_jacobian_fd(
    velocities: Callable[[Array, Array], Array], x: Array, u: Array, eps: float = 1e-6
) -> tuple[Array, Array]:
    """∂u̇/∂x (2N, 2M) and ∂u̇/∂u (2N, 2N) of the IC law by central differences (full_jacobian variant only)."""
    xs, us = x.reshape(-1), u.reshape(-1)
    N2 = us.size

    def col(dx: Array, du: Array) -> Array:
        plus = velocities((xs + dx).reshape(-1, 2), (us + du).reshape(-1, 2)).reshape(-1)
        minus = velocities((xs - dx).reshape(-1, 2), (us - du).reshape(-1, 2)).reshape(-1)
        return (plus - minus) / (2 * eps)

    Jx = np.empty((N2, xs.size))
    Ju = np.empty((N2, N2))
    for k in range(xs.size):
        e = np.zeros(xs.size)
        e[k] = eps
        Jx[:, k] = col(e, np.zeros(N2))
    for k in range(N2):
        e = np.zeros(N2)
        e[k] = eps
        Ju[:, k] = col(np.zeros(xs.size), e)
    return Jx, Ju
