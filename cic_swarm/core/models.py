"""Evader models, the herd that composes them, and their analytic Jacobians (spec implicit-control.md §1–2).

Every evader model has the form "evader j reacts to the herders": through d_ij = x_j − u_i, r_ij = ‖d_ij‖, it
contributes the herder-interaction velocity g_j(x_j, u). The models are sibling implementations of one
interface, :class:`EvaderModel`, registered by their scenario name in :data:`EVADER_MODELS`:

- ``inverse``:      g_j = θ_j Σ_i d_ij / r_ij³
- ``exponential``:  g_j = θ_j κ_j Σ_i d_ij exp(−r_ij²/σ_j²),  κ_j = 1 if min_i r_ij < τ_j else β_j

A :class:`HerdModel` groups the evaders of a (possibly heterogeneous) herd by model and adds the herd-level
terms once, on top of g:

- cohesion:     g_j += c Σ_{k≠j} e_jk (c_r/ρ³ − c_a ρ²),  e_jk = x_j − x_k, ρ = ‖e_jk‖   (paper eq. 11)
- saturation:   f_j = a tanh(b g_j) per component, a = v_max/√2, b = 5

Public functions take positions as ``(M, 2)`` / ``(N, 2)`` arrays; Jacobians are returned in the stacked
layout ``x = [x1x, x1y, x2x, …]`` used by the control law, i.e. ``J_x`` is ``(2M, 2M)`` and ``J_u`` is
``(2M, 2N)``.

Adding a model: one subclass of :class:`EvaderModel` (or of :class:`RadialKernelModel`, which needs only the
kernel w(r²) and its slope) that declares its ``name`` and ``params``, decorated with :func:`register_model`;
a scenario then names it (``model = "<name>"``) and its parameters are the evader's keys.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cic_swarm.core.errors import ConfigError

Array = NDArray[np.float64]

SATURATION_GAIN = 5.0
"""b in f = a tanh(b g): the slope of the speed saturation (spec §1)."""

DOMAINS = ("positive", "nonneg", "real")
"""Allowed values of :attr:`Param.domain`: > 0, ≥ 0, any finite number."""

RESERVED_KEYS = frozenset({"model", "position", "target", "reference"})
"""Keys of a scenario's evader table that no model parameter may take."""

JacobianFn = Callable[[Array | None], tuple[Array, Array]]
"""The second half of :meth:`EvaderModel.linearise`: row scale s (m, 2) or None → (J_xx (2m, 2), J_u (2m, 2N))."""

Index = slice | NDArray[np.intp]
"""Evaders (or stacked rows) of a group: a slice where they are consecutive (cheaper), else an index array."""


@dataclass(frozen=True)
class Param:
    """One parameter of an evader model, as a scenario names it.

    Parameters
    ----------
    name : the evader key in a scenario file and the model's attribute (an (m,) array per group).
    default : value when the scenario omits the key.
    domain : ``"positive"`` (> 0), ``"nonneg"`` (≥ 0) or ``"real"`` (any finite number).
    doc : meaning and unit, for documentation and error messages.
    """

    name: str
    default: float
    domain: str = "positive"
    doc: str = ""

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ConfigError(f"Param {self.name!r}: domain must be one of {', '.join(DOMAINS)}")
        if not self.admits(self.default):
            raise ConfigError(f"Param {self.name!r}: default {self.default} is not {self.domain}")

    def admits(self, value: float) -> bool:
        """True when ``value`` is finite and within the domain."""
        if not math.isfinite(value):
            return False
        return value > 0 if self.domain == "positive" else value >= 0 if self.domain == "nonneg" else True


_Model = TypeVar("_Model", bound="EvaderModel")


class EvaderModel(ABC):
    """One evader model for a group of m evaders (the interface every model implements).

    Evader j of the group reacts to all N herders with the unsaturated velocity g_j(x_j, u); cohesion and the
    speed saturation belong to the herd (:class:`HerdModel`) and are not part of a model.

    Subclasses set the class attributes ``name`` (the scenario's ``model = "<name>"``) and ``params`` (the
    parameters with defaults and domains), annotate each parameter as an ``Array`` attribute, and implement
    :meth:`velocity` and :meth:`linearise`. Construction validates and stores each parameter as a read-only
    (m,) float64 array, then calls :meth:`_prepare` for derived constants.

    Parameters
    ----------
    m : number of evaders of this model.
    **values : one scalar (broadcast) or (m,) array per declared parameter; omitted ones take the default.
    """

    name: ClassVar[str]
    params: ClassVar[tuple[Param, ...]]

    def __init__(self, m: int, **values: ArrayLike) -> None:
        unknown = sorted(set(values) - {p.name for p in self.params})
        if unknown:
            raise ConfigError(
                f"evader model {self.name!r}: unknown parameter {unknown[0]!r} (it takes {self.param_names()})"
            )
        self.m = int(m)
        for p in self.params:
            a = np.array(np.broadcast_to(np.asarray(values.get(p.name, p.default), np.float64), (self.m,)))
            bad = [float(v) for v in a if not p.admits(float(v))]
            if bad:
                raise ConfigError(
                    f"evader model {self.name!r}: {p.name} must be finite and {p.domain}, got {bad[0]}"
                )
            a.setflags(write=False)
            setattr(self, p.name, a)
        self._prepare()

    @classmethod
    def param_names(cls) -> str:
        """The declared parameter names, comma-separated (for messages)."""
        return ", ".join(p.name for p in cls.params) or "no parameters"

    def _prepare(self) -> None:  # noqa: B027  (an optional hook, not abstract)
        """Hook: derive per-group constants from the parameter arrays (called once by the constructor)."""

    def values(self) -> dict[str, Array]:
        """The parameter arrays by name, each (m,)."""
        return {p.name: getattr(self, p.name) for p in self.params}

    def take(self: _Model, index: NDArray[np.intp]) -> _Model:
        """The same model for the evaders ``index`` (k,) of this group (repeats allowed)."""
        return type(self)(len(index), **{k: v[index] for k, v in self.values().items()})

    def __repr__(self) -> str:
        vals = ", ".join(f"{k}={v.tolist()}" for k, v in self.values().items())
        return f"{type(self).__name__}(m={self.m}, {vals})"

    @abstractmethod
    def velocity(self, x: Array, u: Array) -> Array:
        """The herder-interaction velocity g of the group's evaders.

        Parameters
        ----------
        x : (m, 2) positions of this group's evaders [m].   u : (N, 2) herder positions [m].

        Returns
        -------
        g : (m, 2) [m/s], unsaturated, without cohesion (spec §1).
        """

    @abstractmethod
    def linearise(self, x: Array, u: Array) -> tuple[Array, JacobianFn]:
        """g and a function returning its Jacobians, row-scaled (spec §2).

        Parameters
        ----------
        x : (m, 2) positions of this group's evaders [m].   u : (N, 2) herder positions [m].

        Returns
        -------
        g : (m, 2) as :meth:`velocity` (bit-identical).
        jacobians : ``jacobians(s)`` with s (m, 2) a row scale (None = ones) returns
            ``J_xx`` (2m, 2): the diagonal blocks s_j ⊙ ∂g_j/∂x_j stacked vertically (block j = rows 2j, 2j+1),
            and ``J_u`` (2m, 2N): s_j ⊙ ∂g_j/∂u_i, rows (j, a), columns (i, b).
            (g_j does not depend on x_k, k ≠ j.) The herd passes s = D_j, the derivative of the saturation,
            so the chain rule ∂f_j = D_j ∂g_j costs no extra pass over J_u (a model with a row gain γ_j
            multiplies s ⊙ γ_j once, then the kernel by it).
        """


class RadialKernelModel(EvaderModel):
    """Models of the form g_j = γ_j Σ_i w(r_ij²) d_ij with a row gain γ_j (m, 2).

    Then ∂(w d)/∂d = P(d) = w I − α d dᵀ with α = −2 dw/d(r²), ∂g_j/∂u_i = −γ_j P(d_ij) and
    ∂g_j/∂x_j = γ_j Σ_i P(d_ij). A subclass implements :meth:`kernel` (w and γ) and :meth:`slope` (α).
    """

    def kernel_and_slope(self, r2: Array) -> tuple[Array, Array, Array]:
        """w (N, m), γ (m, 2) and α (N, m) in one call (what :meth:`linearise` needs; override to share work)."""
        w, gain = self.kernel(r2)
        return w, gain, self.slope(r2, w)

    @abstractmethod
    def kernel(self, r2: Array) -> tuple[Array, Array]:
        """w (N, m) from the squared distances r2 (N, m) [m²], and the row gain γ (m, 2) (e.g. θ_j κ_j)."""

    @abstractmethod
    def slope(self, r2: Array, w: Array) -> Array:
        """α (N, m) = −2 dw/d(r²) at r2 (N, m), given w (N, m) from :meth:`kernel`."""

    def velocity(self, x: Array, u: Array) -> Array:
        d = x - u[:, None]  # d_ij = x_j − u_i   (N, m, 2)
        dd = d * d
        w, gain = self.kernel(dd[..., 0] + dd[..., 1])
        out: Array = gain * _herder_sum(w, d)  # g_j = γ_j Σ_i w_ij d_ij
        return out

    def linearise(self, x: Array, u: Array) -> tuple[Array, JacobianFn]:
        d = x - u[:, None]
        dd = d * d
        w, gain, alpha = self.kernel_and_slope(dd[..., 0] + dd[..., 1])
        g: Array = gain * _herder_sum(w, d)

        def jacobians(scale: Array | None) -> tuple[Array, Array]:
            # rows scaled by K = s ⊙ γ (m, 2);  −P_ij = α_ij d_ij d_ijᵀ − w_ij I   (N, m, 2, 2)
            K = gain if scale is None else gain * scale
            N, m = w.shape
            negP = np.multiply(
                (alpha[..., None] * d)[..., :, None], d[..., None, :], out=np.empty((N, m, 2, 2))
            )
            negP.reshape(N, m, 4)[..., ::3] -= w[..., None]  # the diagonal entries [0, 0], [1, 1] (a view)
            # ∂g_j/∂u_i = −γ_j P(d_ij): rows (j, a), columns (i, b)
            J_u = (negP.transpose(1, 2, 0, 3) * K[:, :, None, None]).reshape(2 * m, 2 * N)
            J_xx: Array = J_u @ _minus_stacked_identities(N)  # −Σ_i ∂g_j/∂u_i = γ_j Σ_i P(d_ij)   (2m, 2)
            return J_xx, J_u

        return g, jacobians


# ----------------------------------------------------------------------------------------------------------
# The registry


EVADER_MODELS: dict[str, type[EvaderModel]] = {}
"""Every evader model by its scenario name (``model = "<name>"``), in registration order."""


def register_model(cls: type[_Model]) -> type[_Model]:
    """Register an :class:`EvaderModel` subclass under ``cls.name`` (usable as a class decorator).

    Raises
    ------
    ConfigError
        If the name is taken by another class, or a parameter is declared twice, is not an identifier, takes a
        reserved key (``model``, ``position``, ``target``, ``reference``) or an attribute of the class.
    """
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{cls.__name__}: an evader model needs a non-empty class attribute 'name'")
    names = [p.name for p in cls.params]
    bad = [n for n in names if names.count(n) > 1 or n in RESERVED_KEYS or n == "m" or hasattr(cls, n)]
    bad += [n for n in names if not n.isidentifier()]
    if bad:
        raise ConfigError(
            f"evader model {name!r}: parameter {bad[0]!r} is not allowed"
            " (a reserved key or an attribute of the class, declared twice, or not an identifier)"
        )
    old = EVADER_MODELS.get(name)
    if old is not None and old is not cls:
        raise ConfigError(
            f"evader model {name!r} is already registered ({old.__module__}.{old.__qualname__})"
        )
    EVADER_MODELS[name] = cls
    return cls


def unregister_model(name: str) -> None:
    """Remove the model registered under ``name`` (e.g. a test's own model, in its teardown)."""
    if name not in EVADER_MODELS:
        raise ConfigError(f"evader model {name!r} is not registered")
    del EVADER_MODELS[name]


def model_class(name: str) -> type[EvaderModel]:
    """The model class registered under ``name``; ConfigError listing the known names otherwise."""
    cls = EVADER_MODELS.get(name)
    if cls is None:
        raise ConfigError(f"unknown evader model {name!r}; registered: {', '.join(EVADER_MODELS)}")
    return cls


# ----------------------------------------------------------------------------------------------------------
# The two models of the paper


@register_model
class InverseModel(RadialKernelModel):
    """Inverse evader: g_j = θ_j Σ_i d_ij / r_ij³, P_inv(d) = (I − 3 d dᵀ/r²)/r³ (spec §1–2)."""

    name = "inverse"
    params = (Param("theta", 1.0, doc="gain θ [m³/s] (massive herd: 1.2)"),)
    theta: Array

    def _prepare(self) -> None:
        theta2 = np.repeat(self.theta[:, None], 2, axis=1)  # θ_j per coordinate (m, 2), read-only
        theta2.setflags(write=False)
        self._theta2 = theta2

    def kernel(self, r2: Array) -> tuple[Array, Array]:
        w: Array = r2**-1.5  # w = 1/r³
        return w, self._theta2

    def slope(self, r2: Array, w: Array) -> Array:
        alpha: Array = 3.0 * w / r2  # α = 3/r⁵
        return alpha

    def kernel_and_slope(self, r2: Array) -> tuple[Array, Array, Array]:
        w: Array = r2**-1.5  # (the two methods above in one call: this runs every control step)
        return w, self._theta2, 3.0 * w / r2


@register_model
class ExponentialModel(RadialKernelModel):
    """Exponential evader: g_j = θ_j κ_j Σ_i d_ij e^{−r_ij²/σ_j²}, κ_j = 1 if min_i r_ij < τ_j else β_j.

    P_exp(d) = e^{−r²/σ²}(I − 2 d dᵀ/σ²); the jump of κ is ignored by the Jacobians (as in the paper).
    """

    name = "exponential"
    params = (
        Param("theta", 0.5, doc="gain θ [1/s]"),
        Param("beta", 0.5, doc="gain factor κ = β while every herder is farther than τ [-]"),
        Param("tau", 1.0, doc="distance τ below which κ = 1 [m]"),
        Param("sigma", 2.0, doc="kernel width σ [m]"),
    )
    theta: Array
    beta: Array
    tau: Array
    sigma: Array

    def _prepare(self) -> None:
        self._theta2 = np.repeat(self.theta[:, None], 2, axis=1)  # θ_j per coordinate (m, 2)
        self._theta2_beta = self._theta2 * self.beta[:, None]  # θ_j β_j per coordinate
        self._sigma2 = self.sigma**2
        self._tau2 = self.tau**2
        self._two_over_sigma2 = 2.0 / self._sigma2

    def kernel(self, r2: Array) -> tuple[Array, Array]:
        w: Array = np.exp(-r2 / self._sigma2)  # w = e^{−r²/σ²}
        near = r2.min(axis=0) < self._tau2  # min_i r_ij < τ_j
        gain: Array = np.where(near[:, None], self._theta2, self._theta2_beta)  # θ_j κ_j per coordinate
        return w, gain

    def slope(self, r2: Array, w: Array) -> Array:
        alpha: Array = w * self._two_over_sigma2  # α = 2 e^{−r²/σ²}/σ²
        return alpha

    def kernel_and_slope(self, r2: Array) -> tuple[Array, Array, Array]:
        w, gain = self.kernel(r2)
        return w, gain, w * self._two_over_sigma2


class _RadialGroups(RadialKernelModel):
    """Several radial-kernel groups evaluated as one model of the whole herd (never registered).

    d, r², the herder sum and the Jacobian assembly run once for all M evaders; only each group's kernel and
    slope run on its own columns — so a heterogeneous herd of radial models costs about what a homogeneous
    one does, instead of one full evaluation per group.
    """

    name = "radial-groups"
    params = ()

    def __init__(self, parts: Sequence[tuple[RadialKernelModel, Index]], M: int) -> None:
        self.m = M
        self.parts = tuple(parts)

    def take(self, index: NDArray[np.intp]) -> _RadialGroups:
        raise NotImplementedError("take the HerdModel, not its fused radial groups")

    def kernel(self, r2: Array) -> tuple[Array, Array]:
        w = np.empty_like(r2)
        gain = np.empty((self.m, 2))
        for model, j in self.parts:
            w[:, j], gain[j] = model.kernel(r2[:, j])
        return w, gain

    def slope(self, r2: Array, w: Array) -> Array:
        alpha = np.empty_like(r2)
        for model, j in self.parts:
            alpha[:, j] = model.slope(r2[:, j], w[:, j])
        return alpha

    def kernel_and_slope(self, r2: Array) -> tuple[Array, Array, Array]:
        w, alpha = np.empty_like(r2), np.empty_like(r2)
        gain = np.empty((self.m, 2))
        for model, j in self.parts:
            w[:, j], gain[j], alpha[:, j] = model.kernel_and_slope(r2[:, j])
        return w, gain, alpha


def _compact(index: NDArray[np.intp]) -> Index:
    """``index`` as a slice when it is a run of consecutive integers, else unchanged."""
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


# ----------------------------------------------------------------------------------------------------------
# The herd


@dataclass(frozen=True)
class Cohesion:
    """Evader–evader interaction c Σ e (c_r/ρ³ − c_a ρ²) (paper eq. 11). Paper: c=2e-4, c_r=c_a=1."""

    c: float
    c_r: float
    c_a: float


@dataclass(frozen=True, eq=False)
class HerdModel:
    """The model of a herd of M evaders: evader groups, one :class:`EvaderModel` each, plus the herd terms.

    Parameters
    ----------
    models : one model per group; group k has ``models[k].m`` evaders.
    members : (m_k,) evader indices of each group (together a permutation of 0…M−1); None = consecutive,
        in the order of ``models``.
    saturation : apply the tanh speed saturation f = a tanh(b g).
    v_max : saturation speed [m/s]; a = v_max/√2.
    cohesion : evader–evader interaction (paper eq. 11), or None.

    A herd of one group in evader order (every homogeneous herd) is evaluated without any scatter; a herd of
    several radial-kernel groups (:class:`RadialKernelModel`, e.g. inverse and exponential) is fused into one
    evaluation; other mixes are evaluated group by group and scattered.
    """

    models: tuple[EvaderModel, ...]
    members: tuple[NDArray[np.intp], ...] | None = None
    saturation: bool = True
    v_max: float = 0.4
    cohesion: Cohesion | None = None
    _M: int = field(init=False, repr=False)
    _members: tuple[NDArray[np.intp], ...] = field(init=False, repr=False)
    _where: tuple[Index, ...] = field(init=False, repr=False)  # the members of each group, compact
    _rows: tuple[Index, ...] = field(init=False, repr=False)  # stacked rows (2j, 2j+1) of each group, compact
    _single: EvaderModel | None = field(init=False, repr=False)  # one model of all evaders in order, if any

    def __post_init__(self) -> None:
        sizes = [m.m for m in self.models]
        if not sizes:
            raise ConfigError("HerdModel: at least one evader model (group) is required")
        if self.members is None:
            bounds = np.cumsum([0, *sizes]).tolist()
            members = tuple(np.arange(a, b) for a, b in itertools.pairwise(bounds))
        else:
            members = tuple(np.array(i, dtype=np.intp).reshape(-1) for i in self.members)  # own copies
            if [len(i) for i in members] != sizes:
                raise ConfigError(
                    f"HerdModel.members has sizes {[len(i) for i in members]}, expected {sizes}"
                )
        M = sum(sizes)
        if sorted(np.concatenate(members).tolist()) != list(range(M)):
            raise ConfigError(f"HerdModel.members must partition the evaders 0…{M - 1}")
        for i in members:
            i.setflags(write=False)
        where = tuple(_compact(i) for i in members)
        rows = tuple(_compact((2 * i[:, None] + np.arange(2)).reshape(-1)) for i in members)
        radial = [m for m in self.models if isinstance(m, RadialKernelModel)]
        single: EvaderModel | None = None
        if len(members) == 1 and isinstance(where[0], slice):  # one group, in evader order
            single = self.models[0]
        elif len(radial) == len(self.models):
            single = _RadialGroups(list(zip(radial, where, strict=True)), M)
        for k, v in (
            ("_M", M),
            ("_members", members),
            ("_where", where),
            ("_rows", rows),
            ("_single", single),
        ):
            object.__setattr__(self, k, v)

    @property
    def M(self) -> int:
        """Number of evaders."""
        return self._M

    def groups(self) -> Iterator[tuple[EvaderModel, NDArray[np.intp]]]:
        """(model, members (m,)) of every group."""
        return zip(self.models, self._members, strict=True)

    def take(self, index: ArrayLike) -> HerdModel:
        """The herd of the evaders ``index`` (k,) in that order (repeats allowed), same herd terms."""
        index = np.asarray(index, dtype=np.intp).reshape(-1)
        group_of = np.empty(self.M, dtype=np.intp)
        local_of = np.empty(self.M, dtype=np.intp)
        for k, idx in enumerate(self._members):
            group_of[idx] = k
            local_of[idx] = np.arange(len(idx))
        models, members = [], []
        for k, model in enumerate(self.models):
            pos = np.flatnonzero(group_of[index] == k)
            if pos.size:
                models.append(model.take(local_of[index[pos]]))
                members.append(pos)
        return dataclasses.replace(self, models=tuple(models), members=tuple(members))

    @classmethod
    def uniform(
        cls,
        M: int,
        model: str = "inverse",
        *,
        saturation: bool = True,
        v_max: float = 0.4,
        cohesion: Cohesion | None = None,
        **params: float,
    ) -> HerdModel:
        """A homogeneous herd of M evaders of the registered model ``model``; ``params`` override its defaults."""
        return cls((model_class(model)(M, **params),), saturation=saturation, v_max=v_max, cohesion=cohesion)

    @classmethod
    def from_evaders(
        cls,
        evaders: Sequence[tuple[str, Mapping[str, float]]],
        *,
        saturation: bool = True,
        v_max: float = 0.4,
        cohesion: Cohesion | None = None,
    ) -> HerdModel:
        """The herd of evaders given as (model name, parameters) each; grouped by model, in first-seen order."""
        by_name: dict[str, list[int]] = {}
        for j, (name, _) in enumerate(evaders):
            by_name.setdefault(name, []).append(j)
        models: list[EvaderModel] = []
        for name, idx in by_name.items():
            cls_ = model_class(name)
            unknown = sorted({k for j in idx for k in evaders[j][1]} - {p.name for p in cls_.params})
            if unknown:
                raise ConfigError(
                    f"evader model {name!r}: unknown parameter {unknown[0]!r} (it takes {cls_.param_names()})"
                )
            values = {p.name: [evaders[j][1].get(p.name, p.default) for j in idx] for p in cls_.params}
            models.append(cls_(len(idx), **values))
        members = tuple(np.array(i, dtype=np.intp) for i in by_name.values())
        return cls(tuple(models), members, saturation=saturation, v_max=v_max, cohesion=cohesion)


# ----------------------------------------------------------------------------------------------------------
# Herd velocity and Jacobians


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


def _scattered_velocity(model: HerdModel, x: Array, u: Array) -> Array:
    """g (M, 2): every group's :meth:`EvaderModel.velocity`, scattered into evader order."""
    g = np.empty_like(x)
    for m, j in zip(model.models, model._where, strict=True):
        g[j] = m.velocity(x[j], u)
    return g


def raw_velocity(model: HerdModel, x: Array, u: Array) -> Array:
    """The unsaturated evader velocity g(x, u).

    Parameters
    ----------
    x : (M, 2) evader positions [m].   u : (N, 2) herder positions [m].

    Returns
    -------
    g : (M, 2) [m/s], spec §1 (each evader's model, plus cohesion, paper eq. 11).
    """
    single = model._single
    g = single.velocity(x, u) if single is not None else _scattered_velocity(model, x, u)
    if model.cohesion is not None:
        e, _, phi, _ = _cohesion_terms(model.cohesion, x)
        g = g + model.cohesion.c * np.einsum("jk,jkc->jc", phi, e)
    return g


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


def _scattered_linearisation(model: HerdModel, x: Array, u: Array) -> tuple[Array, JacobianFn]:
    """:meth:`EvaderModel.linearise` of the whole herd from its groups': g (M, 2) and the Jacobian function
    returning the diagonal blocks (2M, 2) and J_u (2M, 2N) in evader order."""
    g = np.empty_like(x)
    jacs = []
    for m, j in zip(model.models, model._where, strict=True):
        g[j], jac = m.linearise(x[j], u)
        jacs.append(jac)

    def jacobians(scale: Array | None) -> tuple[Array, Array]:
        diag_blocks, J_u = np.empty((2 * model.M, 2)), np.empty((2 * model.M, 2 * u.shape[0]))
        for jac, j, rows in zip(jacs, model._where, model._rows, strict=True):
            diag_blocks[rows], J_u[rows] = jac(None if scale is None else scale[j])
        return diag_blocks, J_u

    return g, jacobians


def evader_jacobians(model: HerdModel, x: Array, u: Array) -> tuple[Array, Array, Array]:
    """Velocity and analytic Jacobians of the evader dynamics (spec §2).

    Per evader model, ∂g_j/∂x_j and ∂g_j/∂u_i (:meth:`EvaderModel.linearise`; e.g. θκ Σ_i P(d_ij) and
    −θκ P(d_ij)); cohesion Q(e) = φ(ρ) I − (3 c_r/ρ⁵ + 2 c_a) e eᵀ adds ∂g_j/∂x_j += c Σ_k Q(e_jk),
    ∂g_j/∂x_k = −c Q(e_jk); with saturation ∂f_j = D_j ∂g_j, D_j = diag(a b (1 − tanh²(b g_j))).

    Parameters
    ----------
    x : (M, 2) evader positions [m].   u : (N, 2) herder positions [m].

    Returns
    -------
    f : (2M,) stacked evader velocity.
    J_x : (2M, 2M) ∂f/∂x.
    J_u : (2M, 2N) ∂f/∂u.
    """
    M = x.shape[0]
    single = model._single  # g_j = herder terms of evader j's model
    g, jacobians = single.linearise(x, u) if single is not None else _scattered_linearisation(model, x, u)
    coh = model.cohesion
    if coh is not None:
        e, _, phi, psi = _cohesion_terms(coh, x)
        g = g + coh.c * np.einsum("jk,jkc->jc", phi, e)  # + c Σ_k φ(ρ_jk) e_jk
    if model.saturation:
        a = model.v_max / np.sqrt(2.0)
        t = np.tanh(SATURATION_GAIN * g)
        f = a * t  # f = a tanh(b g)
        D: Array | None = a * SATURATION_GAIN * (1.0 - t * t)  # (M, 2)
    else:
        f, D = g, None
    diag_blocks, J_u = jacobians(D)  # D_j ∂g_j/∂x_j stacked (2M, 2), D ∂g/∂u (2M, 2N)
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
