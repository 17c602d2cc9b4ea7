"""A third evader model, defined only here: registered by name, its Jacobians checked, and herded from a
scenario file by ``run_sim`` — what adding a model to cic_swarm takes (one class plus its Jacobian test)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from cic_swarm.core.errors import ConfigError
from cic_swarm.core.models import (
    EvaderModel,
    HerdModel,
    JacobianFn,
    Param,
    evader_jacobians,
    evader_velocity,
    register_model,
    unregister_model,
)
from cic_swarm.scenario import loads_scenario
from cic_swarm.sim import run_sim
from tests.unit.test_models import central_diff, check_evader_model, rel_err, spread_states

Array = np.ndarray


class SoftRepulsionModel(EvaderModel):
    """Softened 1/r repulsion: g_j = θ_j Σ_i d_ij / (r_ij² + ε_j²).

    Evader j flees herder i at the speed θ r/(r² + ε²): finite at contact, largest at r = ε, decaying as 1/r
    (longer-ranged than the inverse model's 1/r², and without its singularity). With w = 1/(r² + ε²),
    ∂(w d)/∂d = w I − 2 w² d dᵀ. Written against the bare :class:`EvaderModel` interface, not the
    radial-kernel helper.
    """

    name = "soft-repulsion-test"
    params = (
        Param("theta", 0.8, doc="gain θ [m²/s]"),
        Param("eps_m", 0.5, doc="softening length ε [m]"),
    )
    theta: Array
    eps_m: Array

    def _terms(self, x: Array, u: Array) -> tuple[Array, Array]:
        d = x[None, :, :] - u[:, None, :]  # d_ij   (N, m, 2)
        w = 1.0 / (d[..., 0] ** 2 + d[..., 1] ** 2 + self.eps_m**2)  # (N, m)
        return d, w

    def velocity(self, x: Array, u: Array) -> Array:
        d, w = self._terms(x, u)
        out: Array = self.theta[:, None] * np.einsum("im,imc->mc", w, d)
        return out

    def linearise(self, x: Array, u: Array) -> tuple[Array, JacobianFn]:
        d, w = self._terms(x, u)
        g: Array = self.theta[:, None] * np.einsum("im,imc->mc", w, d)
        m, N = x.shape[0], u.shape[0]

        def jacobians(scale: Array | None) -> tuple[Array, Array]:
            P = (-2.0 * w * w)[..., None, None] * d[..., :, None] * d[..., None, :]  # (N, m, 2, 2)
            P[..., 0, 0] += w
            P[..., 1, 1] += w
            row = self.theta[:, None] * (1.0 if scale is None else scale)  # (m, 2)
            J_u4 = -P.transpose(1, 2, 0, 3) * row[:, :, None, None]  # ∂g_j/∂u_i = −θ_j P_ij: (m, 2, N, 2)
            J_xx = -J_u4.sum(axis=2).reshape(2 * m, 2)  # ∂g_j/∂x_j = θ_j Σ_i P_ij
            return J_xx, J_u4.reshape(2 * m, 2 * N)

        return g, jacobians


@pytest.fixture
def soft() -> Iterator[type[SoftRepulsionModel]]:
    register_model(SoftRepulsionModel)
    try:
        yield SoftRepulsionModel
    finally:
        unregister_model(SoftRepulsionModel.name)


SCENARIO = """
name = "custom-3x4"
seed = 0
duration_s = 30.0
dt_s = 0.01
v_max = 0.4
tolerance_m = 0.05

[[evaders]]
model = "soft-repulsion-test"
theta = 1.0
eps_m = 0.3
position = [2.1, 0.7]
target = [1.5, 0.6]

[[evaders]]
model = "inverse"
theta = 1.0
position = [-0.8, -1.4]
target = [-1.3, -1.0]

[[evaders]]
model = "soft-repulsion-test"
position = [-1.3, 1.8]
target = [-1.0, 1.3]

[herder_ring]
radius_m = 4.0
angles_deg = [45.0, 135.0, 225.0, 315.0]
"""


@pytest.mark.parametrize("seed", range(4))
def test_custom_model_jacobians_match_central_differences(soft: type[SoftRepulsionModel], seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, N = int(rng.integers(1, 5)), int(rng.integers(1, 5))
    x, u = spread_states(m, N, rng)
    theta, eps = rng.uniform(0.3, 1.5, m), rng.uniform(0.1, 1.0, m)
    check_evader_model(soft(m, theta=theta, eps_m=eps), x, u)


def test_custom_model_in_a_mixed_herd_with_saturation(soft: type[SoftRepulsionModel]) -> None:
    """Mixed with a built-in model: the herd evaluates group by group and scatters (no fused kernel)."""
    herd = loads_scenario(SCENARIO, "custom-3x4.toml").herd_model()
    assert [m.name for m in herd.models] == ["soft-repulsion-test", "inverse"]
    x, u = spread_states(3, 3, np.random.default_rng(9))
    f, Jx, Ju = evader_jacobians(herd, x, u)
    np.testing.assert_array_equal(f, evader_velocity(herd, x, u).reshape(-1))
    Jx_fd, Ju_fd = central_diff(herd, x, u)
    assert rel_err(Jx, Jx_fd) < 1e-6 and rel_err(Ju, Ju_fd) < 1e-6
    unsaturated = HerdModel(herd.models, herd.members, saturation=False)
    assert np.abs(evader_jacobians(unsaturated, x, u)[2] - Ju).max() > 0  # the row scale D reaches J_u


def test_herders_bring_every_custom_evader_to_its_target(soft: type[SoftRepulsionModel]) -> None:
    scenario = loads_scenario(SCENARIO, "custom-3x4.toml")
    assert [e.model for e in scenario.evaders] == ["soft-repulsion-test", "inverse", "soft-repulsion-test"]
    assert scenario.evaders[2].params == (("theta", 0.8), ("eps_m", 0.5))  # the declared defaults
    summary = run_sim(scenario).summary
    assert summary["success"], summary["final_error_m"]
    assert max(summary["final_error_m"]) < scenario.tolerance_m


def test_custom_keys_are_checked_and_the_name_goes_with_the_registration(
    soft: type[SoftRepulsionModel],
) -> None:
    with pytest.raises(ConfigError, match=r"custom\.toml: evaders\[0\]\.sigma: unknown key; model "):
        loads_scenario(SCENARIO.replace("eps_m = 0.3", "sigma = 5.0"), "custom.toml")
    with pytest.raises(ConfigError, match=r"custom\.toml: evaders\[0\]\.eps_m: must be > 0"):
        loads_scenario(SCENARIO.replace("eps_m = 0.3", "eps_m = -5.0"), "custom.toml")
    unregister_model(soft.name)
    try:
        with pytest.raises(ConfigError, match=r"evaders\[0\]\.model: must be one of inverse, exponential"):
            loads_scenario(SCENARIO, "custom.toml")
    finally:
        register_model(soft)
