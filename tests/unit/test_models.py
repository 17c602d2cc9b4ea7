"""Evader models: every registered model's analytic Jacobians against central differences (spec §2), the herd
that composes them (groups, cohesion, saturation), and the registry."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cic_swarm.core.errors import ConfigError
from cic_swarm.core.models import (
    EVADER_MODELS,
    Cohesion,
    EvaderModel,
    ExponentialModel,
    HerdModel,
    InverseModel,
    JacobianFn,
    Param,
    RadialKernelModel,
    evader_jacobians,
    evader_velocity,
    model_class,
    raw_velocity,
    register_model,
    unregister_model,
)

Array = np.ndarray
BUILTIN = list(EVADER_MODELS)  # the models registered when the suite is collected (inverse, exponential)


def jacobian_fd(fn: Callable[[Array], Array], v0: Array, eps: float = 1e-6) -> Array:
    """Central differences of fn: (p,) → (q,) at v0: (q, p)."""
    cols = []
    for k in range(v0.size):
        e = np.zeros_like(v0)
        e[k] = eps
        cols.append((fn(v0 + e) - fn(v0 - e)) / (2 * eps))
    return np.stack(cols, axis=1)


def central_diff(model: HerdModel, x: Array, u: Array, eps: float = 1e-6) -> tuple[Array, Array]:
    """∂f/∂x (2M, 2M) and ∂f/∂u (2M, 2N) of the herd by central differences."""
    Jx = jacobian_fd(lambda v: evader_velocity(model, v.reshape(-1, 2), u).reshape(-1), x.reshape(-1), eps)
    Ju = jacobian_fd(lambda v: evader_velocity(model, x, v.reshape(-1, 2)).reshape(-1), u.reshape(-1), eps)
    return Jx, Ju


def rel_err(a: Array, b: Array) -> float:
    """Relative error with a floor: central differences cannot resolve entries below ~1e-10
    (round-off ≈ 1e-16·|f|/eps), which matters where tanh is saturated and the Jacobian is ~1e-6."""
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-3))


def random_params(cls: type[EvaderModel], m: int, rng: np.random.Generator) -> dict[str, Array]:
    """Each declared parameter: its default times U(0.6, 1.4) per evader (stays in its domain)."""
    return {p.name: p.default * rng.uniform(0.6, 1.4, m) for p in cls.params}


def spread_states(m: int, N: int, rng: np.random.Generator, min_dist: float = 0.6) -> tuple[Array, Array]:
    """Evaders (m, 2) near the origin and herders (N, 2) around them, no pair closer than min_dist."""
    while True:
        x = rng.normal(0.0, 1.0, size=(m, 2))
        u = rng.normal(0.0, 2.5, size=(N, 2))
        d = np.linalg.norm(x[None] - u[:, None], axis=2)
        e = np.linalg.norm(x[None] - x[:, None], axis=2) + 10 * np.eye(m)
        if d.min() > min_dist and e.min() > 0.3:
            return x, u


def check_evader_model(model: EvaderModel, x: Array, u: Array, tol: float = 1e-6) -> None:
    """The contract of :class:`EvaderModel` on one state: shapes, g of ``linearise`` = ``velocity`` exactly,
    analytic J_xx and J_u against central differences of ``velocity``, and the row scale."""
    m, N = x.shape[0], u.shape[0]
    g = model.velocity(x, u)
    g2, jacobians = model.linearise(x, u)
    assert g.shape == (m, 2)
    np.testing.assert_array_equal(g, g2)
    J_xx, J_u = jacobians(None)
    assert J_xx.shape == (2 * m, 2) and J_u.shape == (2 * m, 2 * N)
    Jx_fd = jacobian_fd(lambda v: model.velocity(v.reshape(-1, 2), u).reshape(-1), x.reshape(-1))
    Ju_fd = jacobian_fd(lambda v: model.velocity(x, v.reshape(-1, 2)).reshape(-1), u.reshape(-1))
    blocks = Jx_fd.reshape(m, 2, m, 2)
    fd_diag = np.stack([blocks[j, :, j, :] for j in range(m)]).reshape(2 * m, 2)
    off = blocks.copy()
    for j in range(m):
        off[j, :, j, :] = 0.0
    assert np.abs(off).max() < 1e-8  # g_j depends on x_j only
    assert rel_err(J_xx, fd_diag) < tol
    assert rel_err(J_u, Ju_fd) < tol
    s = np.random.default_rng(7).uniform(0.1, 2.0, size=(m, 2))
    S_xx, S_u = jacobians(s)
    np.testing.assert_allclose(S_xx, s.reshape(-1, 1) * J_xx, rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(S_u, s.reshape(-1, 1) * J_u, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("name", BUILTIN)
def test_every_model_jacobians_match_central_differences(name: str, seed: int) -> None:
    cls = model_class(name)
    rng = np.random.default_rng(seed)
    m, N = int(rng.integers(1, 6)), int(rng.integers(1, 6))
    x, u = spread_states(m, N, rng)
    check_evader_model(cls(m, **random_params(cls, m, rng)), x, u)


@pytest.mark.parametrize("name", BUILTIN)
def test_every_model_declares_valid_parameters(name: str) -> None:
    cls = model_class(name)
    assert cls.name == name and cls.params
    model = cls(3)
    for p in cls.params:
        assert p.admits(p.default)
        np.testing.assert_array_equal(model.values()[p.name], np.full(3, p.default))
        with pytest.raises(ValueError, match="read-only"):
            model.values()[p.name][0] = 1.0
    idx = np.array([2, 0, 0])
    x, u = spread_states(3, 2, np.random.default_rng(0))
    taken = cls(3, **random_params(cls, 3, np.random.default_rng(1)))
    np.testing.assert_array_equal(taken.take(idx).velocity(x[idx], u), taken.velocity(x, u)[idx])


@pytest.mark.parametrize("cohesion", [None, Cohesion(2e-4, 1.0, 1.0), Cohesion(0.05, 1.0, 0.5)])
@pytest.mark.parametrize("saturation", [False, True])
@pytest.mark.parametrize("name", [*BUILTIN, "mixed"])
def test_herd_cohesion_and_saturation_jacobians(
    name: str, saturation: bool, cohesion: Cohesion | None
) -> None:
    """The herd terms on top of every model (and of all of them at once, interleaved)."""
    rng = np.random.default_rng(11)
    M, N = 5, 4
    x, u = spread_states(M, N, rng)
    if name == "mixed":
        names = [BUILTIN[j % len(BUILTIN)] for j in range(M)]
        evaders = [
            (n, {p.name: p.default * rng.uniform(0.6, 1.4) for p in model_class(n).params}) for n in names
        ]
        model = HerdModel.from_evaders(evaders, saturation=saturation, cohesion=cohesion)
        assert len(model.models) == len(BUILTIN)
    else:
        model = HerdModel.uniform(M, name, saturation=saturation, cohesion=cohesion)
    f, Jx, Ju = evader_jacobians(model, x, u)
    np.testing.assert_array_equal(f, evader_velocity(model, x, u).reshape(-1))
    Jx_fd, Ju_fd = central_diff(model, x, u)
    assert rel_err(Jx, Jx_fd) < 1e-6
    assert rel_err(Ju, Ju_fd) < 1e-6


coords = st.floats(-4.0, 4.0, allow_nan=False, allow_infinity=False)


@st.composite
def herd(draw: st.DrawFn) -> tuple[HerdModel, Array, Array]:
    M = draw(st.integers(1, 6))
    N = draw(st.integers(1, 5))
    x = draw(arrays(np.float64, (M, 2), elements=coords))
    u = draw(arrays(np.float64, (N, 2), elements=coords))
    names = draw(st.lists(st.sampled_from(["inverse", "exponential"]), min_size=M, max_size=M))
    theta = draw(st.lists(st.floats(0.2, 2.0), min_size=M, max_size=M))
    sat = draw(st.booleans())
    coh = draw(
        st.sampled_from(
            [None, Cohesion(2e-4, 1.0, 1.0), Cohesion(1.2e-4, 2.0, 1.0), Cohesion(0.05, 1.0, 0.5)]
        )
    )
    model = HerdModel.from_evaders(
        [(n, {"theta": t}) for n, t in zip(names, theta, strict=True)],
        saturation=sat,
        v_max=0.4,
        cohesion=coh,
    )
    d = np.linalg.norm(x[None] - u[:, None], axis=2)
    assume(d.min() > 0.5)  # the inverse kernel is singular at r = 0
    assume(np.all(np.abs(d.min(axis=0) - 1.0) > 1e-3))  # not on the κ switch of the exponential model (τ = 1)
    if M > 1 and coh is not None:
        e = np.linalg.norm(x[None] - x[:, None], axis=2) + np.eye(M) * 10
        assume(e.min() > 0.3)
    return model, x, u


@settings(max_examples=200, deadline=None)
@given(herd())
def test_analytic_jacobians_match_central_differences(case: tuple[HerdModel, Array, Array]) -> None:
    model, x, u = case
    f, Jx, Ju = evader_jacobians(model, x, u)
    Jx_fd, Ju_fd = central_diff(model, x, u)
    np.testing.assert_allclose(f, evader_velocity(model, x, u).reshape(-1), rtol=1e-12, atol=1e-15)
    assert rel_err(Jx, Jx_fd) < 1e-6
    assert rel_err(Ju, Ju_fd) < 1e-6


@pytest.mark.parametrize("model_name", BUILTIN)
def test_jacobian_shapes_and_layout(model_name: str) -> None:
    model = HerdModel.uniform(3, model_name)
    x = np.array([[0.0, 0.0], [1.0, 0.5], [-1.0, 2.0]])
    u = np.array([[3.0, 0.0], [0.0, -3.0]])
    f, Jx, Ju = evader_jacobians(model, x, u)
    assert f.shape == (6,) and Jx.shape == (6, 6) and Ju.shape == (6, 4)
    # without cohesion, evader j's velocity does not depend on evader k ≠ j
    off = Jx.reshape(3, 2, 3, 2).copy()
    for j in range(3):
        off[j, :, j, :] = 0
    assert np.abs(off).max() == 0.0


class _Unfused(EvaderModel):
    """The inverse model behind the bare interface (not a :class:`RadialKernelModel`), so that a herd of it
    takes the group-by-group scatter path instead of the fused radial kernels."""

    name = "inverse-unfused-test"
    params = InverseModel.params
    theta: Array

    def _prepare(self) -> None:
        self._inner = InverseModel(self.m, theta=self.theta)

    def velocity(self, x: Array, u: Array) -> Array:
        return self._inner.velocity(x, u)

    def linearise(self, x: Array, u: Array) -> tuple[Array, JacobianFn]:
        return self._inner.linearise(x, u)


@pytest.mark.parametrize("saturation", [False, True])
def test_the_three_evaluation_paths_agree(saturation: bool) -> None:
    """One group in order (no scatter), interleaved radial groups (fused kernels), other groups (scattered)."""
    rng = np.random.default_rng(5)
    x, u = spread_states(5, 3, rng)
    theta = rng.uniform(0.5, 1.5, 5)
    a, b = np.array([3, 0, 4]), np.array([1, 2])

    def herd_of(*models: EvaderModel) -> HerdModel:
        members = None if len(models) == 1 else (a, b)
        return HerdModel(models, members, saturation=saturation, cohesion=Cohesion(2e-4, 1.0, 1.0))

    one = herd_of(InverseModel(5, theta=theta))
    fused = herd_of(InverseModel(3, theta=theta[a]), InverseModel(2, theta=theta[b]))
    scattered = herd_of(_Unfused(3, theta=theta[a]), _Unfused(2, theta=theta[b]))
    assert one.M == fused.M == scattered.M == 5
    for herd_ in (fused, scattered):
        for r1, r2 in zip(evader_jacobians(one, x, u), evader_jacobians(herd_, x, u), strict=True):
            np.testing.assert_allclose(r2, r1, rtol=1e-14, atol=1e-18)
        np.testing.assert_allclose(evader_velocity(herd_, x, u), evader_velocity(one, x, u), rtol=1e-14)
    exp = ExponentialModel(2, theta=theta[b])
    mixed_fused = herd_of(InverseModel(3, theta=theta[a]), exp)
    mixed_scattered = herd_of(_Unfused(3, theta=theta[a]), exp)
    for r1, r2 in zip(
        evader_jacobians(mixed_fused, x, u), evader_jacobians(mixed_scattered, x, u), strict=True
    ):
        np.testing.assert_allclose(r2, r1, rtol=1e-14, atol=1e-18)
    _, Jx, Ju = evader_jacobians(mixed_scattered, x, u)
    Jx_fd, Ju_fd = central_diff(mixed_scattered, x, u)
    assert rel_err(Jx, Jx_fd) < 1e-6 and rel_err(Ju, Ju_fd) < 1e-6


def test_one_group_in_another_order() -> None:
    """A single group whose members are permuted: evader j of the herd is evader members⁻¹(j) of the model."""
    theta = np.array([1.0, 2.0, 3.0])
    order = np.array([2, 0, 1])
    x, u = spread_states(3, 2, np.random.default_rng(4))
    for cls in (InverseModel, _Unfused):
        permuted = HerdModel((cls(3, theta=theta),), (order,), saturation=False)
        plain = HerdModel((InverseModel(3, theta=theta[np.argsort(order)]),), saturation=False)
        for r1, r2 in zip(evader_jacobians(permuted, x, u), evader_jacobians(plain, x, u), strict=True):
            np.testing.assert_allclose(r1, r2, rtol=1e-15, atol=1e-300)
    assert order.flags.writeable  # the caller's array is not frozen


def test_take_repeats_evaders_in_order() -> None:
    herd_ = HerdModel.from_evaders(
        [
            ("inverse", {"theta": 1.0}),
            ("exponential", {"theta": 0.7, "sigma": 1.5}),
            ("inverse", {"theta": 2.0}),
        ],
        cohesion=Cohesion(2e-4, 1.0, 1.0),
    )
    x, u = spread_states(3, 2, np.random.default_rng(2))
    idx = np.array([2, 2, 1, 0])
    taken = herd_.take(idx)
    assert taken.M == 4 and taken.cohesion == herd_.cohesion
    no_coh = HerdModel(herd_.models, herd_.members, cohesion=None)
    np.testing.assert_allclose(
        raw_velocity(HerdModel(taken.models, taken.members, cohesion=None), x[idx], u),
        raw_velocity(no_coh, x, u)[idx],
        rtol=1e-15,
    )


def test_inverse_model_closed_form() -> None:
    # one herder at the origin, one evader at (2, 0): g = θ d / r³ = (0.25, 0) for θ = 1
    m = HerdModel.uniform(1, "inverse", theta=1.0, saturation=False)
    g = raw_velocity(m, np.array([[2.0, 0.0]]), np.array([[0.0, 0.0]]))
    np.testing.assert_allclose(g, [[0.25, 0.0]])


def test_exponential_kappa_switch() -> None:
    m = HerdModel.uniform(1, "exponential", theta=0.5, beta=0.5, tau=1.0, sigma=2.0, saturation=False)
    u = np.array([[0.0, 0.0]])
    near = raw_velocity(m, np.array([[0.9, 0.0]]), u)[0, 0]
    far = raw_velocity(m, np.array([[1.1, 0.0]]), u)[0, 0]
    assert near == pytest.approx(0.5 * 0.9 * np.exp(-0.81 / 4))
    assert far == pytest.approx(0.5 * 0.5 * 1.1 * np.exp(-1.21 / 4))


def test_model_defaults_are_the_spec_table() -> None:
    """Spec §1: inverse θ = 1; exponential θ = 0.5, β = 0.5, τ = 1 m, σ = 2 m."""
    assert {p.name: p.default for p in InverseModel.params} == {"theta": 1.0}
    assert {p.name: p.default for p in ExponentialModel.params} == {
        "theta": 0.5,
        "beta": 0.5,
        "tau": 1.0,
        "sigma": 2.0,
    }
    assert EVADER_MODELS["inverse"] is InverseModel and EVADER_MODELS["exponential"] is ExponentialModel


def test_saturation_bounds_speed() -> None:
    m = HerdModel.uniform(2, "inverse", theta=50.0)
    f = evader_velocity(m, np.array([[0.1, 0.0], [0.0, 0.2]]), np.array([[0.0, 0.0]]))
    assert np.abs(f).max() <= 0.4 / np.sqrt(2) + 1e-15


def test_cohesion_is_antisymmetric_between_two_evaders() -> None:
    m = HerdModel.uniform(2, "inverse", theta=1.0, saturation=False, cohesion=Cohesion(2e-4, 1.0, 1.0))
    far_herder = np.array([[1e6, 1e6]])
    g = raw_velocity(m, np.array([[0.0, 0.0], [0.5, 0.0]]), far_herder)
    np.testing.assert_allclose(g[0], -g[1], atol=1e-12)
    assert g[0, 0] < 0  # repulsion dominates at 0.5 m: evader 0 is pushed away from evader 1


# ----------------------------------------------------------------------------------------------------------
# Parameters, herd construction and the registry: every error path


def test_model_parameters_are_validated() -> None:
    with pytest.raises(ConfigError, match=r"'inverse': unknown parameter 'beta' \(it takes theta\)"):
        InverseModel(2, beta=0.5)
    with pytest.raises(ConfigError, match=r"'exponential': sigma must be finite and positive, got -1.0"):
        ExponentialModel(2, sigma=[2.0, -1.0])
    with pytest.raises(ConfigError, match=r"theta must be finite"):
        InverseModel(1, theta=float("nan"))
    with pytest.raises(ValueError, match="broadcast"):
        InverseModel(2, theta=[1.0, 2.0, 3.0])
    with pytest.raises(ConfigError, match="domain must be one of"):
        Param("k", 1.0, domain="odd")
    with pytest.raises(ConfigError, match=r"default -1\.0 is not nonneg"):
        Param("k", -1.0, domain="nonneg")
    assert Param("k", -1.0, domain="real").admits(-3.0)


def test_herd_construction_errors() -> None:
    with pytest.raises(ConfigError, match="at least one evader model"):
        HerdModel(())
    with pytest.raises(ConfigError, match="must partition"):
        HerdModel((InverseModel(2), InverseModel(1)), (np.array([0, 1]), np.array([1])))
    with pytest.raises(ConfigError, match="members has sizes"):
        HerdModel((InverseModel(2),), (np.array([0]),))
    with pytest.raises(ConfigError, match="unknown evader model 'linear'; registered: inverse, exponential"):
        HerdModel.uniform(2, "linear")
    with pytest.raises(ConfigError, match="'inverse': unknown parameter 'sigma'"):
        HerdModel.from_evaders([("exponential", {"sigma": 1.0}), ("inverse", {"sigma": 1.0})])


class _Null(RadialKernelModel):
    """g = 0: a model with no parameters, for the registry tests."""

    name = "null-test"
    params = ()

    def kernel(self, r2: Array) -> tuple[Array, Array]:
        return np.zeros_like(r2), np.zeros((r2.shape[1], 2))

    def slope(self, r2: Array, w: Array) -> Array:
        return np.zeros_like(r2)


def test_register_use_and_unregister_a_model() -> None:
    register_model(_Null)
    try:
        assert register_model(_Null) is _Null  # registering the same class again is harmless
        assert model_class("null-test") is _Null and _Null.param_names() == "no parameters"
        herd_ = HerdModel.from_evaders([("null-test", {}), ("inverse", {})])
        x, u = spread_states(2, 2, np.random.default_rng(0))
        assert np.all(raw_velocity(herd_, x, u)[0] == 0.0) and np.all(raw_velocity(herd_, x, u)[1] != 0.0)
        with pytest.raises(ConfigError, match="'null-test' is already registered"):
            register_model(type("Other", (_Null,), {}))
    finally:
        unregister_model("null-test")
    assert "null-test" not in EVADER_MODELS
    with pytest.raises(ConfigError, match="'null-test' is not registered"):
        unregister_model("null-test")


def test_register_rejects_bad_declarations() -> None:
    with pytest.raises(ConfigError, match="non-empty class attribute 'name'"):
        register_model(type("Nameless", (_Null,), {"name": ""}))
    with pytest.raises(ConfigError, match="parameter 'position' is not allowed"):
        register_model(type("Pos", (_Null,), {"name": "pos-test", "params": (Param("position", 1.0),)}))
    with pytest.raises(ConfigError, match="parameter 'k' is not allowed"):
        register_model(type("Twice", (_Null,), {"name": "twice-test", "params": (Param("k", 1.0),) * 2}))
    with pytest.raises(ConfigError, match="parameter 'velocity' is not allowed"):
        register_model(type("Meth", (_Null,), {"name": "meth-test", "params": (Param("velocity", 1.0),)}))
    with pytest.raises(ConfigError, match="parameter 'a-b' is not allowed"):
        register_model(type("Dash", (_Null,), {"name": "dash-test", "params": (Param("a-b", 1.0),)}))
    assert not {"pos-test", "twice-test", "meth-test", "dash-test", ""} & set(EVADER_MODELS)
