"""Two implementations of the per-step core, one interface: the numpy reference and the compiled fast path.

Every control step a herder evaluates the evader Jacobians, the IC law and the covariance prediction on
10×10–20×20 arrays; in numpy each of those is a chain of calls whose cost is almost all per-call overhead.
:class:`FastCore` runs each of them as one compiled kernel (:mod:`cic_swarm.core.kernels`, numba);
:class:`ReferenceCore` calls today's numpy functions, which stay the oracle the tests compare against (to
1e-12) and the baseline ``cic-swarm bench`` times in the same run.

The implementation is chosen by name (a scenario's ``[core] backend``, see :data:`BACKENDS`) and injected into
the controllers, the herder and the plant — never a global, so one process can run both side by side.

:class:`FastCore` compiles the herds it knows (every evader ``inverse`` or ``exponential``, with or without
cohesion and saturation); a herd with another registered model, or the ``full_jacobian`` linearisation, runs
on the reference functions (the same results by construction).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cic_swarm.core import control, estimator, fusion, kalman, models
from cic_swarm.core.errors import ConfigError
from cic_swarm.core.estimator import EstimateState
from cic_swarm.core.fusion import FusionResult
from cic_swarm.core.kalman import FloatArray, InfoPair
from cic_swarm.core.models import Array, ExponentialModel, HerdModel, InverseModel

__all__ = [
    "BACKENDS",
    "CoreBackend",
    "FastCore",
    "PackedHerd",
    "ReferenceCore",
    "StretchPlan",
    "StretchResult",
    "core_backend",
]


class CoreBackend(Protocol):
    """The per-step core a controller, a herder and the plant call (numpydoc of each: the reference function).

    Implementations must agree with :class:`ReferenceCore` to round-off (tests: 1e-12 relative).
    """

    @property
    def name(self) -> str:
        """``"fast"`` or ``"reference"`` (a scenario's ``[core] backend``)."""
        ...

    def evader_velocity(self, model: HerdModel, x: Array, u: Array) -> Array:
        """f (M, 2): :func:`cic_swarm.core.models.evader_velocity`."""
        ...

    def evader_jacobians(self, model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """f (2M,), ∂f/∂x (2M, 2M), ∂f/∂u (2M, 2N): :func:`cic_swarm.core.models.evader_jacobians`."""
        ...

    def clip_speeds(self, udot: Array, v_max: float) -> Array:
        """(N, 2) rows clipped to v_max: :func:`cic_swarm.core.control.clip_speeds`."""
        ...

    def plant_step(
        self, model: HerdModel, x: Array, u: Array, udot: Array, dt: float, v_max: float
    ) -> tuple[Array, Array]:
        """One forward-Euler step of the truth: (x + T f(x, u), u + T clip(u̇, v_max))."""
        ...

    def ic_law_from_jacobians(
        self,
        f: Array,
        J_fx: Array,
        J_u: Array,
        gains: control.ICGains,
        x: Array,
        x_ref: Array,
        xdot_ref: Array,
        xddot_ref: Array | None = None,
    ) -> Array:
        """u̇ (N, 2): :func:`cic_swarm.core.control.ic_law_from_jacobians`."""
        ...

    def predict(
        self,
        est: EstimateState,
        f: Array,
        J_fx: Array,
        J_fu: Array,
        udot: Array,
        dt: float,
        Q: float,
        J_u_rows: tuple[Array, Array] | None = None,
    ) -> EstimateState:
        """(ξ̄, P̄): :func:`cic_swarm.core.estimator.predict`."""
        ...

    def codkf_update(
        self,
        pairs: Sequence[InfoPair],
        objective: kalman.FusionObjective = "trace_cov",
        solver: kalman.FusionSolver = "fast",
        lam0: FloatArray | None = None,
        ids: Sequence[int] | None = None,
        *,
        validate: bool = True,
    ) -> tuple[FloatArray, FloatArray, FusionResult]:
        """(ξ̂, P̂, fusion): :func:`cic_swarm.core.kalman.codkf_update`."""
        ...

    def make_info_pair(
        self, est: EstimateState, meas_info: tuple[Array, Array], *, validate: bool = True
    ) -> InfoPair:
        """(c, C, s̄, S̄) of one herder for a round: :func:`cic_swarm.core.estimator.make_info_pair`."""
        ...

    def nees(self, est: EstimateState, x: Array, u: Array) -> float:
        """eᵀ P⁻¹ e of the estimate against the truth (x (M, 2), u (N, 2)): :func:`cic_swarm.core.estimator.nees`."""
        ...

    def ic_plan(self, model: HerdModel, gains: control.ICGains, plan: StretchPlan) -> StretchResult | None:
        """A herder's stretch of control steps in one call (IC on the estimate, then the known-input
        prediction, per step), or None: then the caller runs the steps one by one (the reference always)."""
        ...

    def prepare(self, kernels: Sequence[str]) -> None:
        """Ready what a run calls every step or round (:func:`run_kernels`) before it starts (the fast core:
        compiles or loads those kernels; the reference: nothing). What else a run may call (a fallback) is
        readied at its first use."""
        ...


@dataclass(frozen=True)
class StretchPlan:
    """The inputs of :meth:`CoreBackend.ic_plan`: the estimate at the first step, the references of every
    step ((steps, M, 2) each; feed-forward F1 ẋ* + ẍ* (steps, 2M) or None), the herder's id, T, Q, and the
    step (0 … steps) whose estimate to keep (−1: none)."""

    est: EstimateState
    x_ref: Array
    xd_ref: Array
    ff: Array | None
    own: int
    dt: float
    Q: float
    keep_at: int = -1


@dataclass(frozen=True)
class StretchResult:
    """The outputs of :meth:`CoreBackend.ic_plan`: the own commands (steps, 2), the estimate at the end of the
    stretch and the one kept (None if none was asked for)."""

    rows: Array
    est: EstimateState
    kept: EstimateState | None


@dataclass(frozen=True)
class ReferenceCore:
    """Today's numpy functions, unchanged: the oracle and the benchmarks' baseline."""

    name: str = "reference"

    def prepare(self, kernels: Sequence[str]) -> None:
        return None

    def evader_velocity(self, model: HerdModel, x: Array, u: Array) -> Array:
        return models.evader_velocity(model, x, u)

    def evader_jacobians(self, model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array]:
        return models.evader_jacobians(model, x, u)

    def clip_speeds(self, udot: Array, v_max: float) -> Array:
        return control.clip_speeds(udot, v_max)

    def plant_step(
        self, model: HerdModel, x: Array, u: Array, udot: Array, dt: float, v_max: float
    ) -> tuple[Array, Array]:
        f = models.evader_velocity(model, x, u)
        return x + dt * f, u + dt * control.clip_speeds(udot, v_max)

    def ic_law_from_jacobians(
        self,
        f: Array,
        J_fx: Array,
        J_u: Array,
        gains: control.ICGains,
        x: Array,
        x_ref: Array,
        xdot_ref: Array,
        xddot_ref: Array | None = None,
    ) -> Array:
        return control.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, xdot_ref, xddot_ref)

    def predict(
        self,
        est: EstimateState,
        f: Array,
        J_fx: Array,
        J_fu: Array,
        udot: Array,
        dt: float,
        Q: float,
        J_u_rows: tuple[Array, Array] | None = None,
    ) -> EstimateState:
        return estimator.predict(est, f, J_fx, J_fu, udot, dt, Q, J_u_rows)

    def codkf_update(
        self,
        pairs: Sequence[InfoPair],
        objective: kalman.FusionObjective = "trace_cov",
        solver: kalman.FusionSolver = "fast",
        lam0: FloatArray | None = None,
        ids: Sequence[int] | None = None,
        *,
        validate: bool = True,
    ) -> tuple[FloatArray, FloatArray, FusionResult]:
        return kalman.codkf_update(pairs, objective, solver, lam0, ids, validate=validate)

    def make_info_pair(
        self, est: EstimateState, meas_info: tuple[Array, Array], *, validate: bool = True
    ) -> InfoPair:
        return estimator.make_info_pair(est, meas_info, validate=validate)

    def nees(self, est: EstimateState, x: Array, u: Array) -> float:
        return estimator.nees(est, estimator.stack(x, u))

    def ic_plan(self, model: HerdModel, gains: control.ICGains, plan: StretchPlan) -> StretchResult | None:
        return None  # the steps one by one: the reference functions


@dataclass(frozen=True)
class PackedHerd:
    """A :class:`HerdModel` as the compiled kernels take it: per evader j a model code and its parameters.

    ``kind`` (M,) int64: :data:`~cic_swarm.core.kernels.INVERSE` or ``EXPONENTIAL``; ``theta``, ``beta``,
    ``tau2`` = τ², ``sigma2`` = σ² (M,) (unused ones 0); ``sat_a`` = v_max/√2 (0 without saturation); the
    cohesion as ``has_cohesion``, ``c``, ``c_r``, ``c_a``.
    """

    kind: np.ndarray
    theta: np.ndarray
    beta: np.ndarray
    tau2: np.ndarray
    sigma2: np.ndarray
    sat_a: float
    has_cohesion: bool
    c: float
    c_r: float
    c_a: float

    @classmethod
    def of(cls, model: HerdModel) -> PackedHerd | None:
        """The packed herd, or None if a group's model has no kernel (then the reference functions run)."""
        M = model.M
        kind = np.zeros(M, dtype=np.int64)
        theta, beta, tau2, sigma2 = (np.zeros(M) for _ in range(4))
        for m, idx in model.groups():
            if type(m) is InverseModel:
                kind[idx], theta[idx] = 0, m.theta
            elif type(m) is ExponentialModel:
                kind[idx], theta[idx], beta[idx] = 1, m.theta, m.beta
                tau2[idx], sigma2[idx] = m.tau**2, m.sigma**2
            else:
                return None
        coh = model.cohesion
        return cls(
            kind,
            theta,
            beta,
            tau2,
            sigma2,
            model.v_max / math.sqrt(2.0) if model.saturation else 0.0,
            coh is not None,
            0.0 if coh is None else coh.c,
            0.0 if coh is None else coh.c_r,
            0.0 if coh is None else coh.c_a,
        )

    def args(self) -> tuple[Any, ...]:
        """The kernels' herd arguments, in their order."""
        return (
            self.kind,
            self.theta,
            self.beta,
            self.tau2,
            self.sigma2,
            self.sat_a,
            self.has_cohesion,
            self.c,
            self.c_r,
            self.c_a,
        )


class FastCore:
    """The compiled per-step core (:mod:`cic_swarm.core.kernels`); the reference for what it cannot compile.

    Creating it imports numba; each kernel is loaded (or, on a fresh install, compiled) at its first use, or
    before the run by :meth:`prepare`.
    """

    name = "fast"

    def __init__(self) -> None:
        from cic_swarm.core import kernels  # lazy: the reference path never imports numba

        self._k: Any = _Prepared(kernels)
        self._ref = ReferenceCore()
        self.newton = fusion.NewtonKernels(
            self.simplex_qp,
            self.fusion_derivatives,
            self.fusion_value,
            self.identical_groups,
            self.fusion_derivatives,
            self.fusion_iteration,
            self.fusion_cold_start,
            check=self.prior_stack,
        )
        """The fusion's evaluations, compiled, as the runs use them: exact Newton from the uniform λ below
        :data:`cic_swarm.core.kernels.QUASI_NEWTON_MIN_DIM`, quasi-Newton from the diagonal surrogate's optimum
        from there on (``trace_info`` has a closed form and needs none)."""
        self.quasi_newton = fusion.NewtonKernels(
            self.simplex_qp,
            self.fusion_derivatives,
            self.fusion_value,
            self.identical_groups,
            self.fusion_derivatives,
            self.fusion_quasi_newton,
            self.fusion_start,
            check=self.prior_stack,
        )
        """The quasi-Newton iteration at every dimension (what :attr:`newton` uses from
        ``QUASI_NEWTON_MIN_DIM`` on)."""
        self.newton_previous = fusion.NewtonKernels(
            self.simplex_qp,
            self.fusion_derivatives,
            self.fusion_value,
            self.identical_groups,
            self.fusion_derivatives,
            self.fusion_newton,
            check=self.prior_stack,
        )
        """The previous compiled fusion: exact Newton from the uniform λ (:func:`cic_swarm.core.kernels.fusion_newton`),
        kept as the yardstick of ``cic-swarm bench fusion``."""
        self._packed: weakref.WeakKeyDictionary[HerdModel, tuple[tuple[Any, ...] | None]] = (
            weakref.WeakKeyDictionary()
        )
        self._last_herd: tuple[HerdModel, tuple[Any, ...] | None] | None = None  # (the last one asked for)

    def __repr__(self) -> str:
        return "FastCore()"

    def _herd(self, model: HerdModel) -> tuple[Any, ...] | None:
        last = self._last_herd
        if last is not None and last[0] is model:  # (the one herd of a run, asked for at every step)
            return last[1]
        entry = self._packed.get(model)
        if entry is None:
            packed = PackedHerd.of(model)
            entry = self._packed[model] = (None if packed is None else packed.args(),)
        self._last_herd = (model, entry[0])
        return entry[0]

    def evader_velocity(self, model: HerdModel, x: Array, u: Array) -> Array:
        herd = self._herd(model)
        if herd is None:
            return self._ref.evader_velocity(model, x, u)
        out: Array = _call(self._k.herd_velocity, x, u, *herd)
        return out

    def evader_jacobians(self, model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array]:
        herd = self._herd(model)
        if herd is None:
            return self._ref.evader_jacobians(model, x, u)
        out: tuple[Array, Array, Array] = _call(self._k.herd_linearise, x, u, *herd)
        return out

    def clip_speeds(self, udot: Array, v_max: float) -> Array:
        out: Array = _call(self._k.clip_speeds, udot, float(v_max))
        return out

    def plant_step(
        self, model: HerdModel, x: Array, u: Array, udot: Array, dt: float, v_max: float
    ) -> tuple[Array, Array]:
        herd = self._herd(model)
        if herd is None:
            return self._ref.plant_step(model, x, u, udot, dt, v_max)
        out: tuple[Array, Array] = _call(self._k.plant_step, x, u, udot, float(dt), float(v_max), *herd)
        return out

    def ic_law_from_jacobians(
        self,
        f: Array,
        J_fx: Array,
        J_u: Array,
        gains: control.ICGains,
        x: Array,
        x_ref: Array,
        xdot_ref: Array,
        xddot_ref: Array | None = None,
    ) -> Array:
        ydot = xdot_ref.reshape(-1)
        ff = f  # (unused without the feed-forward)
        if gains.feedforward:
            ff = gains.F1 * ydot + (xddot_ref.reshape(-1) if xddot_ref is not None else 0.0)
        udot, ok = _call(
            self._k.ic_law,
            f,
            J_fx,
            J_u,
            x,
            x_ref,
            ydot,
            ff,
            gains.feedforward,
            gains.F1,
            gains.F2,
            gains.damping,
            gains.v_max,
        )
        if not ok:  # J_u J_uᵀ + λ I not numerically PD: the reference, with its LU fallback
            return self._ref.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, xdot_ref, xddot_ref)
        out: Array = udot
        return out

    def predict(
        self,
        est: EstimateState,
        f: Array,
        J_fx: Array,
        J_fu: Array,
        udot: Array,
        dt: float,
        Q: float,
        J_u_rows: tuple[Array, Array] | None = None,
    ) -> EstimateState:
        if J_u_rows is not None:  # the full_jacobian variant (for study): the reference
            return self._ref.predict(est, f, J_fx, J_fu, udot, dt, Q, J_u_rows)
        xi, P, finite = _call(
            self._k.predict_known_input, est.xi, est.P, f, udot, J_fx, J_fu, float(dt), float(Q)
        )
        if not finite:  # the reference raises the error that names what is not finite
            return self._ref.predict(est, f, J_fx, J_fu, udot, dt, Q)
        return EstimateState(xi, P)

    def codkf_update(
        self,
        pairs: Sequence[InfoPair],
        objective: kalman.FusionObjective = "trace_cov",
        solver: kalman.FusionSolver = "fast",
        lam0: FloatArray | None = None,
        ids: Sequence[int] | None = None,
        *,
        validate: bool = True,
    ) -> tuple[FloatArray, FloatArray, FusionResult]:
        """The trusted round (``validate=False``, the fast solver, ``trace_cov`` or ``logdet``, k ≥ 2) in one
        compiled call (:func:`cic_swarm.core.kernels.codkf_round`, the same steps as the reference with the
        compiled fusion); anything else, and any round that kernel hands back, by
        :func:`cic_swarm.core.kalman.codkf_update` with the compiled fusion (its checks and errors)."""
        order = None if validate or solver != "fast" else _fusion_order(pairs, objective, ids)
        args = None if order is None else _round_args(pairs, objective, lam0, order)
        if order is not None and args is not None:
            k = self._k
            out = _call(
                k.codkf_round if args[0].shape[1] < k.QUASI_NEWTON_MIN_DIM else k.codkf_round_qn, *args
            )
            if out[-1] == 0:
                return _round_result(out, order)
        return kalman.codkf_update(
            pairs, objective, solver, lam0, ids, validate=validate, kernels=self.newton
        )

    def make_info_pair(
        self, est: EstimateState, meas_info: tuple[Array, Array], *, validate: bool = True
    ) -> InfoPair:
        """The own pair of a trusted estimate (``validate=False``) with S̄ and s̄ from one compiled call
        (:func:`cic_swarm.core.kernels.prior_information`); else, or when that finds a value not finite or P̄
        not PD, :func:`cic_swarm.core.estimator.make_info_pair` (its checks and errors)."""
        c, C = meas_info
        if not validate and c.shape == est.xi.shape and C.shape == est.P.shape:
            s, S, ok = _call(self._k.prior_information, est.xi, est.P, c)
            if ok:
                return InfoPair.trusted(c=c, C=C, s=s, S=S)
        return estimator.make_info_pair(est, meas_info, validate=validate)

    def nees(self, est: EstimateState, x: Array, u: Array) -> float:
        """One compiled call (:func:`cic_swarm.core.kernels.nees`); the reference's error when P is not PD."""
        xf = x.reshape(-1) if type(x) is np.ndarray else np.ravel(x)
        uf = u.reshape(-1) if type(u) is np.ndarray else np.ravel(u)
        if xf.shape[0] + uf.shape[0] == est.xi.shape[0]:
            value, ok = _call(self._k.nees, est.xi, est.P, xf, uf)
            if ok:
                return float(value)
        return estimator.nees(est, estimator.stack(x, u))

    def fusion_derivatives(
        self, S: Array, lam: Array, objective: str
    ) -> tuple[float, Array, Array, float] | None:
        """:func:`cic_swarm.core.fusion._derivatives` compiled (:func:`cic_swarm.core.kernels.fusion_derivatives`)."""
        value, g, H, gap, ok = _call(self._k.fusion_derivatives, S, lam, _OBJECTIVE_CODES[objective])
        return (value, g, H, gap) if ok else None

    def ic_plan(self, model: HerdModel, gains: control.ICGains, plan: StretchPlan) -> StretchResult | None:
        """:func:`cic_swarm.core.kernels.herder_plan`; None for a herd without kernel, or when a step needs
        the reference's fallback (J_u J_uᵀ + λI not PD) or error (a non-finite prediction)."""
        herd = self._herd(model)
        if herd is None:
            return None
        ff = plan.ff if plan.ff is not None else np.zeros((plan.x_ref.shape[0], 2 * model.M))
        rows, xi, P, kxi, kP, status = _call(
            self._k.herder_plan,
            plan.est.xi,
            plan.est.P,
            model.M,
            *herd,
            plan.x_ref,
            plan.xd_ref,
            ff,
            plan.ff is not None,
            gains.F1,
            gains.F2,
            gains.damping,
            gains.v_max,
            float(plan.dt),
            float(plan.Q),
            int(plan.own),
            int(plan.keep_at),
        )
        if status != 0:
            return None
        kept = None if plan.keep_at < 0 else EstimateState(kxi, kP)
        return StretchResult(rows, EstimateState(xi, P), kept)

    def prior_stack(self, S: Array) -> Array | None:
        """:func:`cic_swarm.core.fusion._as_stack`'s checks compiled (:func:`cic_swarm.core.kernels.prior_stack`):
        the symmetrised stack, or None where one fails (the reference's checks then name it)."""
        out, ok = _call(self._k.prior_stack, S, fusion.SYMMETRY_RTOL)
        return out if ok else None

    def identical_groups(self, S: Array) -> list[list[int]]:
        """:func:`cic_swarm.core.fusion._identical_groups` compiled (:func:`cic_swarm.core.kernels.identical_groups`)."""
        label = _call(self._k.identical_groups, S, fusion.TIE_RTOL).tolist()
        groups: list[list[int]] = [[] for _ in range(max(label) + 1)]
        for j, g in enumerate(label):
            groups[g].append(j)
        return groups

    def fusion_newton(
        self, S: Array, objective: str, lam0: Array, gap_tol: float, max_iter: int, warm: bool = False
    ) -> tuple[Array, int, float, float] | None:
        """:func:`cic_swarm.core.fusion._newton` from λ₀ compiled (:func:`cic_swarm.core.kernels.fusion_newton`);
        None (the reference then solves it) when λ₀ is off the PD cone or a KKT matrix is singular. ``warm``
        is ignored (the iteration is the same from any λ₀)."""
        lam, iterations, value, gap, status = _call(
            self._k.fusion_newton, S, _OBJECTIVE_CODES[objective], lam0, float(gap_tol), int(max_iter)
        )
        return None if status != 0 else (lam, int(iterations), float(value), float(gap))

    def fusion_quasi_newton(
        self, S: Array, objective: str, lam0: Array, gap_tol: float, max_iter: int, warm: bool = False
    ) -> tuple[Array, int, float, float] | None:
        """The fusion program from λ₀ by quasi-Newton (:func:`cic_swarm.core.kernels.fusion_quasi_newton`):
        the model starts from the exact Hessian at a warm start (``warm``), from the diagonal surrogate's
        otherwise. None (the reference then solves it) when λ₀ is off the PD cone or a KKT matrix is
        singular."""
        lam, iterations, value, gap, status = _call(
            self._k.fusion_quasi_newton,
            S,
            _OBJECTIVE_CODES[objective],
            lam0,
            float(gap_tol),
            int(max_iter),
            bool(warm),
        )
        return None if status != 0 else (lam, int(iterations), float(value), float(gap))

    def fusion_iteration(
        self, S: Array, objective: str, lam0: Array, gap_tol: float, max_iter: int, warm: bool = False
    ) -> tuple[Array, int, float, float] | None:
        """The runs' iteration: :meth:`fusion_newton` below ``QUASI_NEWTON_MIN_DIM``, else
        :meth:`fusion_quasi_newton`."""
        if S.shape[1] < self._k.QUASI_NEWTON_MIN_DIM:
            return self.fusion_newton(S, objective, lam0, gap_tol, max_iter, warm)
        return self.fusion_quasi_newton(S, objective, lam0, gap_tol, max_iter, warm)

    def fusion_cold_start(self, S: Array, objective: str) -> Array:
        """The runs' cold start: the uniform λ below ``QUASI_NEWTON_MIN_DIM`` (the reference's), else
        :meth:`fusion_start`."""
        if S.shape[1] < self._k.QUASI_NEWTON_MIN_DIM:
            return np.full(S.shape[0], 1.0 / S.shape[0])
        return self.fusion_start(S, objective)

    def fusion_start(self, S: Array, objective: str) -> Array:
        """The cold start λ₀: the diagonal surrogate's optimum (:func:`cic_swarm.core.kernels.fusion_start`)."""
        out: Array = _call(self._k.fusion_start, S, _OBJECTIVE_CODES[objective])
        return out

    def fusion_value(self, S: Array, lam: Array, objective: str) -> float:
        """The natural f at λ (:func:`cic_swarm.core.kernels.fusion_value`), ±inf off the PD cone."""
        value, ok = _call(self._k.fusion_value, S, lam, _OBJECTIVE_CODES[objective])
        if not ok:
            return float("inf") if objective == "trace_cov" else float("-inf")
        return float(value)

    def simplex_qp(self, H: Array, g: Array, lam: Array) -> Array:
        """The Newton step's QP compiled (:func:`cic_swarm.core.kernels.simplex_qp`); the reference
        (:func:`cic_swarm.core.fusion._simplex_qp`, with its least-squares fallback) on a singular KKT matrix."""
        delta, ok = _call(self._k.simplex_qp, H, g, lam)
        if not ok:
            return fusion._simplex_qp(H, g, lam)
        out: Array = delta
        return out

    def prepare(self, kernels: Sequence[str]) -> None:
        """Compile (or load) ``kernels`` (of :func:`run_kernels`) now, so that a run does not at its first steps."""
        for name in kernels:
            getattr(self._k, name)


def run_kernels(dim: int, *, estimates: bool, stretch: bool) -> tuple[str, ...]:
    """The kernels a run of state dimension ``dim`` calls every step or round (a test follows runs' calls):
    the plant's step; when the herders estimate, the own pair, the round (exact Newton or quasi-Newton by
    ``dim``) and the NEES, with each ``stretch`` in one call or the IC law, the Jacobians and the prediction
    step by step; with perfect information, the IC law on the truth."""
    from cic_swarm.core.kernels import QUASI_NEWTON_MIN_DIM

    ic = ("herd_linearise", "ic_law")
    if not estimates:
        return ("plant_step", *ic)
    steps = ("herder_plan",) if stretch else (*ic, "predict_known_input")
    round_kernel = "codkf_round" if dim < QUASI_NEWTON_MIN_DIM else "codkf_round_qn"
    return ("plant_step", *steps, "prior_information", round_kernel, "nees")


class _Prepared:
    """The kernels module, each kernel prepared (:func:`cic_swarm.core.kernels.prepare`) at its first access;
    after that an attribute like any other (no cost per call)."""

    def __init__(self, module: Any) -> None:
        self._module = module

    def __getattr__(self, name: str) -> Any:
        m = self._module
        value = m.prepare(name) if name in m.SIGNATURES else getattr(m, name)
        setattr(self, name, value)
        return value


_OBJECTIVE_CODES = {"trace_cov": 0, "logdet": 1, "trace_info": -1}

_RoundArgs = tuple[Array, Array, Array, Array, int, Array, bool, float, int, float]


def _fusion_order(pairs: Sequence[InfoPair], objective: str, ids: Sequence[int] | None) -> list[int] | None:
    """The pairs' indices in ascending ``ids`` (the fusion's order), or None where the reference is to run
    (one pair, ``trace_info``, malformed ``ids`` or dims)."""
    k = len(pairs)
    if k < 2 or objective not in ("trace_cov", "logdet"):
        return None
    d = pairs[0].dim
    if any(p.dim != d for p in pairs):
        return None
    if ids is None:
        return list(range(k))
    if len(ids) != k or len(set(ids)) != k:
        return None
    return sorted(range(k), key=list(ids).__getitem__)


def _round_args(
    pairs: Sequence[InfoPair], objective: str, lam0: FloatArray | None, order: list[int]
) -> _RoundArgs | None:
    """The arguments of :func:`cic_swarm.core.kernels.codkf_round` (the priors in the fusion's ``order``), or
    None where the reference is to run (a malformed ``lam0``). (The k weights as Python floats: a handful of
    numbers, where numpy's per-call cost is the whole cost.)"""
    k = len(pairs)
    warm = lam0 is not None
    if lam0 is None:
        w = np.zeros(k)
    else:
        given = np.asarray(lam0, dtype=np.float64)
        if given.shape != (k,):
            return None
        values = given.tolist()
        if not all(math.isfinite(v) for v in values):
            return None
        w = np.array([values[j] for j in order])
    fused = [pairs[j] for j in order]
    return (
        np.array([p.S for p in fused]),
        np.array([p.s for p in fused]),
        np.array([p.C for p in pairs]),
        np.array([p.c for p in pairs]),
        _OBJECTIVE_CODES[objective],
        w,
        warm,
        1e-10,
        50,
        fusion.TIE_RTOL,
    )


def _round_result(out: tuple[Any, ...], order: list[int]) -> tuple[Array, Array, FusionResult]:
    """(x̂, P̂, fusion) from :func:`cic_swarm.core.kernels.codkf_round`'s output, λ back in the pairs' order."""
    x_hat, P_hat, lam_f, S_star, s_star, value, gap, iterations, _ = out
    fused = lam_f.tolist()
    back = [0.0] * len(order)
    for j, v in zip(order, fused, strict=True):
        back[j] = v
    lam = np.array(back)
    for arr in (lam, S_star, s_star):
        arr.setflags(write=False)
    res = FusionResult(
        lam=lam,
        S=S_star,
        s=s_star,
        objective=float(value),
        gap=float(gap),
        support=fusion.support(lam),
        iterations=int(iterations),
        solver="fast",
    )
    return x_hat, P_hat, res


def _call(kernel: Any, *args: Any) -> Any:
    """``kernel(*args)``; arrays that its signature does not take as they are (a non-contiguous view, another
    dtype) are made C-contiguous float64 first — a copy only on that slow path. A Ctrl-C that lands while a
    kernel calls back into Python (numba unpickles its constants there) reaches numba as an exception set
    under a result — a ``SystemError`` caused by the ``KeyboardInterrupt``: it is raised as the interrupt it is."""
    try:
        try:
            return kernel(*args)
        except TypeError:  # numba: "No matching definition for argument type(s) ..."
            fixed = [
                np.ascontiguousarray(a, dtype=np.int64 if a.dtype.kind in "iu" else np.float64)
                if isinstance(a, np.ndarray)
                else a
                for a in args
            ]
            return kernel(*fixed)
    except SystemError as exc:
        cause = exc.__cause__ or exc.__context__
        if isinstance(cause, KeyboardInterrupt):
            raise cause from None
        raise


BACKENDS: tuple[str, ...] = ("fast", "reference")
"""Names accepted by :func:`core_backend` (and a scenario's ``[core] backend``); ``fast`` is the default."""

_REFERENCE = ReferenceCore()
_FAST: list[FastCore] = []


def core_backend(name: str) -> CoreBackend:
    """The backend called ``name`` (one shared, stateless-per-call instance per process)."""
    if name == "reference":
        return _REFERENCE
    if name == "fast":
        if not _FAST:
            _FAST.append(FastCore())
        return _FAST[0]
    raise ConfigError(f"unknown core backend {name!r}; one of {', '.join(BACKENDS)}")
