"""Implicit Control of the herders (paper eqs. 2–6; spec implicit-control.md §3–4, §6).

Per control step, from the state or its estimate:

    h   = f + F1 (x − x*) − ẋ*                      (2)  error w.r.t. the desired dynamics f* = −F1(x−x*) + ẋ*
    h*  = −F2 h                                       (3)
    J_x = ∂f/∂x + F1,  J_u = ∂f/∂u                    (4)
    u̇   = J_uᵀ (J_u J_uᵀ + λ I)⁻¹ (h* − J_x f [+ F1 ẋ* + ẍ*])   (5)  damped right pseudo-inverse
    ‖u̇_i‖ ≤ v_max                                     (6)  per-herder clip, direction kept

The same law steers *outputs* y = A x of the herd (centroids): ``ic_output_law`` with an averaging matrix A,
which is how the exact-centroid controller (beyond the paper) is built by the chain rule.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg.blas
import scipy.linalg.lapack
from numpy.typing import NDArray

from cic_swarm.core.models import Array, HerdModel, evader_jacobians

__all__ = [
    "ICGains",
    "References",
    "clip_speeds",
    "ic_law",
    "ic_law_from_jacobians",
    "ic_output_law",
]

_posv = scipy.linalg.lapack.dposv
"""LAPACK dposv: solves A X = B for a symmetric positive definite A through its Cholesky factor."""
_syrk = scipy.linalg.blas.dsyrk
"""BLAS dsyrk: C = α A Aᵀ + β C (the upper triangle)."""


@dataclass(frozen=True)
class ICGains:
    """Gains of the IC law: F1, F2 scalars times identity, damping λ, speed limit, feed-forward switch."""

    F1: float = 0.25
    F2: float = 50.0
    damping: float = 1e-3
    v_max: float = 0.4
    feedforward: bool = False


@dataclass(frozen=True)
class References:
    """Per-evader references: static targets, optionally switching to a sinusoid (paper IV-A).

    From ``start_s[j]`` on (``inf`` = static for ever) the reference of evader j moves as
    ẋ* = v_j, ẏ* = A_j w_j cos(w_j t + φ_j) — the phase in absolute time (see :meth:`at`) — without a jump.

    Parameters
    ----------
    target : (M, 2) static targets x*_j [m].
    start_s, v, amplitude, w, phase : (M,) sinusoid parameters [s, m/s, m, rad/s, rad].
    """

    target: Array
    start_s: Array
    v: Array
    amplitude: Array
    w: Array
    phase: Array

    @classmethod
    def static(cls, target: Array) -> References:
        M = target.shape[0]
        z = np.zeros(M)
        return cls(np.asarray(target, float), np.full(M, np.inf), z, z, z, z)

    def __post_init__(self) -> None:
        z = np.zeros_like(self.target)
        z.flags.writeable = False
        object.__setattr__(self, "_zero", z)
        object.__setattr__(self, "_first_move", float(np.min(self.start_s)) if self.start_s.size else np.inf)
        object.__setattr__(self, "_still", {})  # stretch length → (x*, zeros), read-only (see stretch)

    def at(self, t: float) -> tuple[Array, Array, Array]:
        """Reference position, velocity and acceleration at time t: three (M, 2) arrays (do not modify).

        Moving from ``start_s[j]`` on: ẋ* = v_j, ẏ* = A_j w_j cos(w_j t + φ_j) with the phase in absolute
        time t, as the authors' code has it (implicit-control.md §4, corrected); the position is integrated
        from the static target at the switch, x* = x*₀ + v_j (t − s_j), y* = y*₀ + A_j (sin(w_j t + φ_j) −
        sin(w_j s_j + φ_j)), so it does not jump (only the velocity starts mid-period).
        """
        if t < self._first_move:  # type: ignore[attr-defined]
            return self.target, self._zero, self._zero  # type: ignore[attr-defined]
        moving = t >= self.start_s
        tp = np.where(moving, t - self.start_s, 0.0)  # (an infinite start never moves)
        arg = self.w * np.where(moving, t, 0.0) + self.phase
        arg0 = self.w * np.where(moving, self.start_s, 0.0) + self.phase
        x_ref = self.target.copy()
        x_ref[:, 0] += self.v * tp
        x_ref[:, 1] += np.where(moving, self.amplitude * (np.sin(arg) - np.sin(arg0)), 0.0)
        xd = np.zeros_like(x_ref)
        xdd = np.zeros_like(x_ref)
        xd[:, 0] = np.where(moving, self.v, 0.0)
        xd[:, 1] = np.where(moving, self.amplitude * self.w * np.cos(arg), 0.0)
        xdd[:, 1] = np.where(moving, -self.amplitude * self.w**2 * np.sin(arg), 0.0)
        return x_ref, xd, xdd

    def stretch(self, times: Sequence[float]) -> tuple[Array, Array, Array]:
        """:meth:`at` at each of ``times``: x*, ẋ*, ẍ* as three (len(times), M, 2) arrays (do not modify) —
        for references that stand still throughout (every time before the first switch), the static targets
        and zeros, made once per stretch length, instead of a call per time."""
        if max(times) < self._first_move:  # type: ignore[attr-defined]
            still = self._still.get(len(times))  # type: ignore[attr-defined]
            if still is None:  # (the targets of a frozen dataclass never change: made once per length)
                x_ref = np.repeat(self.target[np.newaxis], len(times), axis=0)
                zero = np.zeros_like(x_ref)
                for arr in (x_ref, zero):
                    arr.flags.writeable = False
                still = self._still[len(times)] = (x_ref, zero)  # type: ignore[attr-defined]
            return still[0], still[1], still[1]
        at = [self.at(t) for t in times]
        x_ref, xd, xdd = (np.array([a[i] for a in at]) for i in range(3))
        return x_ref, xd, xdd


def clip_speeds(udot: Array, v_max: float) -> Array:
    """Rescale each row of udot (N, 2) to norm ≤ v_max, keeping its direction (paper eq. 6)."""
    n = np.hypot(udot[:, 0], udot[:, 1])
    if max(n.tolist()) <= v_max:  # (a Python max: cheaper than ndarray.max on N ≈ 5 numbers)
        return udot
    scale = v_max / np.maximum(n, v_max)  # min(1, v_max/‖u̇_i‖), exactly 1 for rows already within the limit
    out: Array = udot * scale[:, None]
    return out


def _damped_pinv_apply(J_u: Array, rhs: Array, damping: float) -> Array:
    """J_uᵀ (J_u J_uᵀ + λ I)⁻¹ rhs (damped right pseudo-inverse, identity sized by the rows of J_u).

    A = J_u J_uᵀ + λ I is symmetric positive definite for λ > 0 (or J_u of full row rank): it is formed by
    BLAS ``syrk`` (upper triangle) and A w = rhs solved through its Cholesky factor by LAPACK ``posv`` — two
    calls without numpy's wrapper overhead on these ~10×10 systems. An A that is not numerically positive
    definite falls back to the LU solve.
    """
    p = J_u.shape[0]
    A = _syrk(1.0, J_u, beta=1.0, c=_damping_matrix(p, damping))  # A = J_u J_uᵀ + λ I (upper triangle)
    _, w, info = _posv(A, rhs, overwrite_a=True)  # A w = rhs,  A = Uᵀ U
    if info != 0:
        w = np.linalg.solve(J_u @ J_u.T + _damping_matrix(p, damping), rhs)
    out: Array = np.dot(w, J_u)  # J_uᵀ w
    return out


@functools.lru_cache(maxsize=8)
def _damping_matrix(p: int, damping: float) -> Array:
    """λ I_p (read-only, shared)."""
    out: Array = damping * np.eye(p)
    out.setflags(write=False)
    return out


def _ic_step(
    h: Array, Jx_f: Array, J_u: Array, gains: ICGains, ydot_ref: Array, yddot_ref: Array | None
) -> Array:
    """Eqs. 3, 5, 6 from h (p,) and J_x f (p,): u̇ = clip(J_uᵀ (J_u J_uᵀ + λ I)⁻¹ (−F2 h − J_x f [+ ff]))."""
    rhs = -gains.F2 * h - Jx_f  # h* − J_x f,  h* = −F2 h
    if gains.feedforward:
        rhs = rhs + gains.F1 * ydot_ref + (yddot_ref if yddot_ref is not None else 0.0)
    udot = _damped_pinv_apply(J_u, rhs, gains.damping).reshape(-1, 2)
    return clip_speeds(udot, gains.v_max)


def ic_output_law(
    f_y: Array,
    Jx_y: Array,
    J_u: Array,
    f_x: Array,
    y: Array,
    y_ref: Array,
    ydot_ref: Array,
    gains: ICGains,
    yddot_ref: Array | None = None,
) -> Array:
    """The IC law for outputs y of the herd (eqs. 2–6 with the chain rule).

    Parameters
    ----------
    f_y : (p,) ẏ predicted by the model.
    Jx_y : (p, 2M) ∂ẏ/∂x.
    J_u : (p, 2N) ∂ẏ/∂u.
    f_x : (2M,) ẋ of the state whose Jacobian Jx_y is (for y = x, f_y = f_x).
    y, y_ref, ydot_ref : (p,) output, its reference and reference velocity.
    gains : F1, F2, λ, v_max.
    yddot_ref : (p,) reference acceleration, used when ``gains.feedforward``.

    Returns
    -------
    udot : (N, 2) clipped herder velocities [m/s].

    Notes
    -----
    With h = f_y + F1 (y − y*) − ẏ*, ∂h/∂x = Jx_y + F1 ∂y/∂x; callers pass ``Jx_y`` *including* the F1 term.
    """
    h = f_y + gains.F1 * (y - y_ref) - ydot_ref
    return _ic_step(h, Jx_y @ f_x, J_u, gains, ydot_ref, yddot_ref)


def ic_law(
    model: HerdModel,
    gains: ICGains,
    x: Array,
    u: Array,
    x_ref: Array,
    xdot_ref: Array,
    xddot_ref: Array | None = None,
) -> Array:
    """Herder velocities of Implicit Control for individually controlled evaders (eqs. 2–6).

    Parameters
    ----------
    model : the evader model the controller assumes.
    gains : F1, F2, λ, v_max, feed-forward.
    x : (M, 2) evader positions (true or estimated) [m].   u : (N, 2) herder positions [m].
    x_ref, xdot_ref : (M, 2) reference positions and velocities.   xddot_ref : (M, 2) or None.

    Returns
    -------
    udot : (N, 2) herder velocities, each clipped to v_max [m/s].
    """
    f, J_fx, J_u = evader_jacobians(model, x, u)
    return ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, xdot_ref, xddot_ref)


def ic_law_from_jacobians(
    f: Array,
    J_fx: Array,
    J_u: Array,
    gains: ICGains,
    x: Array,
    x_ref: Array,
    xdot_ref: Array,
    xddot_ref: Array | None = None,
) -> Array:
    """:func:`ic_law` from a precomputed f (2M,), ∂f/∂x (2M, 2M), ∂f/∂u (2M, 2N) (not modified).

    With y = x the output law simplifies: J_x f = (∂f/∂x + F1 I) f = (∂f/∂x) f + F1 f (eq. 4), so J_x is
    never formed.
    """
    ydot_ref = xdot_ref.reshape(-1)
    h = f + gains.F1 * (x - x_ref).reshape(-1) - ydot_ref  # h = f + F1 (x − x*) − ẋ*   (eq. 2)
    Jx_f = J_fx @ f + gains.F1 * f  # J_x f = (∂f/∂x + F1) f
    return _ic_step(h, Jx_f, J_u, gains, ydot_ref, None if xddot_ref is None else xddot_ref.reshape(-1))


def averaging_matrix(groups: NDArray[np.int_], G: int) -> Array:
    """A (2G, 2M) with y = A x the centroids of the groups; groups[j] ∈ [0, G) is evader j's group."""
    M = groups.shape[0]
    A = np.zeros((G, M))
    A[groups, np.arange(M)] = 1.0
    A /= A.sum(axis=1, keepdims=True)
    out: Array = np.kron(A, np.eye(2)).astype(np.float64)
    return out
