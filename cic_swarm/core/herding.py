"""What the herders steer: per-evader references, or herd centroids with a one-time split (spec §6).

A :class:`Goal` maps the evader positions to the controlled *outputs* y (M individual positions, one herd
centroid, or two sub-herd centroids after the split) and their references. The world keeps one on the true
state for the verdict; each controller keeps its own on what it believes, so both decide the split with the
same rule.

Controllers (all return ``(N, 2)`` herder velocities, clipped to v_max):

- :class:`IndividualIC` — IC on every evader (paper IV-A, IV-C).
- :class:`CentroidIC` — the paper's massive-herd controller: each (sub-)centroid is treated as one inverse evader.
- :class:`ExactCentroidIC` — beyond the paper: the true centroid velocity ċ = A f(x, u), Jacobians by the chain
  rule (removes the steady offset of the centroid model).

Each controller evaluates the model and the law through an injected :class:`~cic_swarm.core.backend.CoreBackend`
(``core``; the numpy reference unless given — a scenario injects its ``[core] backend``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from cic_swarm.core.backend import CoreBackend, ReferenceCore
from cic_swarm.core.control import ICGains, References, averaging_matrix, ic_output_law
from cic_swarm.core.models import Array, HerdModel


def split_groups(x: Array, subgoals: Array) -> NDArray[np.int_]:
    """The one-time split (spec §6): seeds s1, s2 = the evaders nearest to the two sub-goals (distinct),
    then every evader joins the seed it is nearer to. Returns groups (M,) in {0, 1}."""
    d1 = np.linalg.norm(x - subgoals[0], axis=1)
    d2 = np.linalg.norm(x - subgoals[1], axis=1)
    s1 = int(np.argmin(d1))
    d2_other = d2.copy()
    d2_other[s1] = np.inf
    s2 = int(np.argmin(d2_other))
    to1 = np.linalg.norm(x - x[s1], axis=1)
    to2 = np.linalg.norm(x - x[s2], axis=1)
    groups: NDArray[np.int_] = (to2 < to1).astype(np.int_)
    groups[s1], groups[s2] = 0, 1
    return groups


@dataclass
class Goal:
    """Outputs and references of a herding task.

    ``kind`` is ``"individual"`` (outputs = evader positions, references ``refs``) or ``"centroid"``
    (one centroid to ``goal`` until ``split_at_s``, then two sub-herd centroids to ``subgoals``).
    """

    kind: str
    refs: References | None = None
    goal: Array | None = None
    subgoals: Array | None = None
    split_at_s: float = np.inf
    groups: NDArray[np.int_] | None = field(default=None)

    def update(self, x: Array, t: float) -> bool:
        """Perform the split once when t reaches split_at_s. Returns True at the step it happens."""
        if self.kind == "centroid" and self.groups is None and self.subgoals is not None:
            if t >= self.split_at_s - 1e-9:
                self.groups = split_groups(x, self.subgoals)
                return True
        return False

    @property
    def n_outputs(self) -> int:
        if self.kind == "individual":
            assert self.refs is not None
            return int(self.refs.target.shape[0])
        return 1 if self.groups is None else 2

    def group_of(self, M: int) -> NDArray[np.int_]:
        """(M,) output index of each evader (centroid goals) — all zero before the split."""
        return np.zeros(M, dtype=np.int_) if self.groups is None else self.groups

    def outputs(self, x: Array, t: float) -> tuple[Array, Array, Array, Array]:
        """y, y*, ẏ*, ÿ*: four (G, 2) arrays."""
        if self.kind == "individual":
            assert self.refs is not None
            x_ref, xd, xdd = self.refs.at(t)
            return x, x_ref, xd, xdd
        assert self.goal is not None
        if self.groups is None:
            y = x.mean(axis=0, keepdims=True)
            ref = self.goal.reshape(1, 2)
        else:
            assert self.subgoals is not None
            y = np.stack([x[self.groups == g].mean(axis=0) for g in (0, 1)])
            ref = self.subgoals
        z = np.zeros_like(y)
        return y, ref, z, z

    def errors(self, x: Array, t: float) -> Array:
        """(G,) distances of the outputs to their references [m]."""
        y, ref, _, _ = self.outputs(x, t)
        return np.asarray(np.linalg.norm(y - ref, axis=1))

    def member_errors(self, x: Array, t: float) -> Array:
        """(M,) distance of each evader to its own target (individual) or to its (sub-)herd goal (centroid)."""
        if self.kind == "individual":
            return self.errors(x, t)
        _, ref, _, _ = self.outputs(x, t)
        return np.asarray(np.linalg.norm(x - ref[self.group_of(x.shape[0])], axis=1))


class Controller(Protocol):
    """One interface for every herd controller: herder velocities from a (believed) state."""

    goal: Goal

    def velocities(self, x: Array, u: Array, t: float) -> Array:
        """(N, 2) herder velocities for evader positions x (M, 2) and herder positions u (N, 2) at time t."""
        ...


@dataclass
class IndividualIC:
    """IC on every evader with its own model (paper IV-A/IV-C)."""

    model: HerdModel
    gains: ICGains
    goal: Goal
    core: CoreBackend = field(default_factory=ReferenceCore)

    def velocities(self, x: Array, u: Array, t: float) -> Array:
        return self.velocities_and_jacobians(x, u, t)[0]

    def velocities_and_jacobians(self, x: Array, u: Array, t: float) -> tuple[Array, Array, Array, Array]:
        """u̇ (N, 2) and the model's f (2M,), ∂f/∂x, ∂f/∂u at (x, u) — shared with the estimator's prediction."""
        _, x_ref, xd, xdd = self.goal.outputs(x, t)
        f, J_fx, J_u = self.core.evader_jacobians(self.model, x, u)
        udot = self.core.ic_law_from_jacobians(
            f, J_fx, J_u, self.gains, x, x_ref, xd, xdd if self.gains.feedforward else None
        )
        return udot, f, J_fx, J_u


@dataclass
class CentroidIC:
    """The paper's massive-herd controller: each (sub-)centroid is one inverse evader of gain θ_c."""

    centroid_model: HerdModel  # one inverse evader (θ_c, saturation as the plant)
    gains: ICGains
    goal: Goal
    core: CoreBackend = field(default_factory=ReferenceCore)
    # G centroids after the split: G copies of centroid_model, built once
    _repeated: dict[int, HerdModel] = field(default_factory=dict, init=False, repr=False, compare=False)

    def velocities(self, x: Array, u: Array, t: float) -> Array:
        self.goal.update(x, t)
        y, ref, yd, _ = self.goal.outputs(x, t)
        G = y.shape[0]
        model = self.centroid_model if G == 1 else self._repeated.get(G)
        if model is None:
            model = self._repeated[G] = _repeat(self.centroid_model, G)
        f, J_fx, J_u = self.core.evader_jacobians(model, y, u)  # (control.ic_law through the backend)
        return self.core.ic_law_from_jacobians(f, J_fx, J_u, self.gains, y, ref, yd)


@dataclass
class ExactCentroidIC:
    """Beyond the paper: y = A x (centroids), ẏ = A f(x, u), ∂ẏ/∂x = A ∂f/∂x, ∂ẏ/∂u = A ∂f/∂u."""

    model: HerdModel  # the full evader model (as the plant, or the controller's belief of it)
    gains: ICGains
    goal: Goal
    core: CoreBackend = field(default_factory=ReferenceCore)

    def velocities(self, x: Array, u: Array, t: float) -> Array:
        self.goal.update(x, t)
        y, ref, yd, _ = self.goal.outputs(x, t)
        G = y.shape[0]
        A = averaging_matrix(self.goal.group_of(x.shape[0]), G)
        f, J_fx, J_u = self.core.evader_jacobians(self.model, x, u)
        Jx_y = A @ J_fx + self.gains.F1 * A
        return ic_output_law(
            A @ f, Jx_y, A @ J_u, f, y.reshape(-1), ref.reshape(-1), yd.reshape(-1), self.gains
        )


def _repeat(m: HerdModel, G: int) -> HerdModel:
    """Every evader of m repeated G times in a row (np.repeat order), without cohesion: G copies of a centroid."""
    return dataclasses.replace(m.take(np.repeat(np.arange(m.M), G)), cohesion=None)
