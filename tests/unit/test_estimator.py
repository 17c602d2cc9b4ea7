"""Unit tests of cic_swarm.core.estimator (spec co-dkf.md §1–3): range-gated measurements and their
information, the extended prediction (known-input vs full-Jacobian linearisation), NEES, the initial estimate,
the neighbourhood, every error path — and the one-herder oracle: a herder that sees everything and has no
neighbour, run through :meth:`HerderCore.round_update`, is exactly the centralized EKF update."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray

from cic_swarm.agent.herder import HerderCore
from cic_swarm.core.estimator import (
    EstimateState,
    MeasurementModel,
    ic_jacobian_fd,
    initial_estimate,
    make_info_pair,
    nees,
    neighbours,
    predict,
)
from cic_swarm.core.herding import IndividualIC
from cic_swarm.errors import EstimatorError
from cic_swarm.scenario import Scenario, load_scenario

Array = NDArray[np.float64]

M, N = 5, 5
D = 2 * (M + N)
R = 0.07


def _spd(rng: np.random.Generator, d: int, scale: float = 1.0) -> Array:
    A = rng.standard_normal((d, d))
    return scale * (A @ A.T / d + 0.5 * np.eye(d))


def _selection(indices: NDArray[np.int_], d: int) -> Array:
    """Dense H (2n, d) selecting the listed entities' (x, y), in the order listed — built independently."""
    H = np.zeros((2 * indices.size, d))
    for r, e in enumerate(indices):
        H[2 * r, 2 * e] = 1.0
        H[2 * r + 1, 2 * e + 1] = 1.0
    return H


@pytest.fixture(scope="module")
def cic() -> Scenario:
    return load_scenario("paper-cic-5x5-inverse", seed=0)


# ---------------------------------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------------------------------


def test_visible_gates_on_the_sensing_radius_of_the_true_position() -> None:
    mm = MeasurementModel(M=3, N=2, sensing_radius_m=2.0, R=R)
    x = np.array([[1.0, 0.0], [2.0, 0.0], [2.0 + 1e-9, 0.0]])  # inside, on the circle, just outside
    u = np.array([[0.0, 0.0], [0.0, -2.5]])
    # entity indices: evaders 0..2, herders 3..4; the herder itself (distance 0) is always visible
    np.testing.assert_array_equal(mm.visible(0, x, u), [0, 1, 3])
    # herder 1 at (0, −2.5): evader 0 at √(1 + 6.25) > 2, herder 0 at 2.5 > 2 → only itself
    np.testing.assert_array_equal(mm.visible(1, x, u), [4])
    wide = replace(mm, sensing_radius_m=10.0)
    np.testing.assert_array_equal(wide.visible(1, x, u), np.arange(5))
    assert mm.d == 10


def test_measure_returns_the_visible_positions_plus_seeded_noise() -> None:
    mm = MeasurementModel(M=2, N=2, sensing_radius_m=3.0, R=R)
    x = np.array([[1.0, 1.0], [10.0, 0.0]])
    u = np.array([[0.0, 0.0], [-1.0, 2.0]])
    idx, z = mm.measure(0, x, u, np.random.default_rng(7))
    np.testing.assert_array_equal(idx, [0, 2, 3])
    assert z.shape == (3, 2)
    truth = np.vstack([x, u])[idx]
    np.testing.assert_array_equal(z, truth + np.random.default_rng(7).normal(0.0, np.sqrt(R), size=(3, 2)))
    idx2, z2 = mm.measure(0, x, u, np.random.default_rng(7))
    np.testing.assert_array_equal(idx2, idx)
    np.testing.assert_array_equal(z2, z)
    # the noise has variance R per coordinate
    rng = np.random.default_rng(8)
    errs = np.concatenate([mm.measure(0, x, u, rng)[1] - truth for _ in range(4000)])
    assert abs(errs.mean()) < 4 * np.sqrt(R / errs.size)
    np.testing.assert_allclose(errs.var(axis=0), R, rtol=0.05)


def test_information_equals_the_dense_selection_formulas() -> None:
    mm = MeasurementModel(M=M, N=N, sensing_radius_m=6.5, R=R)
    rng = np.random.default_rng(3)
    idx = np.array([0, 3, 5, 9])
    z = rng.standard_normal((4, 2))
    c, C = mm.information(idx, z)
    H = _selection(idx, D)
    np.testing.assert_allclose(c, H.T @ z.reshape(-1) / R, rtol=0, atol=1e-12)  # c = Hᵀ R⁻¹ z
    np.testing.assert_allclose(C, H.T @ H / R, rtol=0, atol=1e-12)  # C = Hᵀ R⁻¹ H
    cols = np.concatenate([[2 * e, 2 * e + 1] for e in idx])
    assert np.count_nonzero(C) == cols.size
    np.testing.assert_array_equal(np.diag(C)[cols], np.full(cols.size, 1.0 / R))
    others = np.setdiff1d(np.arange(D), cols)
    np.testing.assert_array_equal(c[others], 0.0)
    c0, C0 = mm.information(np.array([], dtype=np.int_), np.zeros((0, 2)))
    np.testing.assert_array_equal(c0, np.zeros(D))
    np.testing.assert_array_equal(C0, np.zeros((D, D)))


# ---------------------------------------------------------------------------------------------------
# prediction
# ---------------------------------------------------------------------------------------------------


def _jacobians(scenario: Scenario, x: Array, u: Array) -> tuple[Array, Array, Array, Array]:
    ctl = scenario.make_controller()
    assert isinstance(ctl, IndividualIC)
    return ctl.velocities_and_jacobians(x, u, 0.0)


def _dense_predict(
    est: EstimateState, f: Array, J: Array, udot: Array, dt: float, Q: float
) -> tuple[Array, Array]:
    """ξ̄ = ξ̂ + T F(ξ̂), P̄ = Φ P̂ Φᵀ + T Q I with Φ = I + T J (independent dense reference)."""
    Phi = np.eye(J.shape[0]) + dt * J
    xi_bar = est.xi + dt * np.concatenate([f, udot.reshape(-1)])
    return xi_bar, Phi @ est.P @ Phi.T + dt * Q * np.eye(J.shape[0])


def test_known_input_predict_equals_the_dense_formula(cic: Scenario) -> None:
    rng = np.random.default_rng(11)
    x, u = cic.x0(), cic.u0()
    udot, f, J_fx, J_fu = _jacobians(cic, x, u)
    est = EstimateState(np.concatenate([x.reshape(-1), u.reshape(-1)]), _spd(rng, D))
    out = predict(est, f, J_fx, J_fu, udot, 0.01, 0.02)
    J = np.zeros((D, D))
    J[: 2 * M, : 2 * M], J[: 2 * M, 2 * M :] = J_fx, J_fu  # known input: the u̇ rows of J_ξ are zero
    xi_ref, P_ref = _dense_predict(est, f, J, udot, 0.01, 0.02)
    np.testing.assert_allclose(out.xi, xi_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.P, P_ref, rtol=1e-12, atol=1e-13)
    # the herder block only gains T Q I: the known input carries no uncertainty of its own
    np.testing.assert_allclose(
        out.P[2 * M :, 2 * M :], est.P[2 * M :, 2 * M :] + 0.01 * 0.02 * np.eye(2 * N), rtol=0, atol=1e-14
    )
    assert out.P is not est.P and not np.shares_memory(out.P, est.P)


def test_full_jacobian_predict_equals_the_dense_formula_and_differs_from_known_input(cic: Scenario) -> None:
    rng = np.random.default_rng(12)
    x, u = cic.x0(), cic.u0()
    udot, f, J_fx, J_fu = _jacobians(cic, x, u)
    ctl = cic.make_controller()
    rows = ic_jacobian_fd(lambda a, b: ctl.velocities(a, b, 0.0), x, u)
    assert rows[0].shape == (2 * N, 2 * M) and rows[1].shape == (2 * N, 2 * N)
    est = EstimateState(rng.standard_normal(D), _spd(rng, D))
    full = predict(est, f, J_fx, J_fu, udot, 0.01, 0.02, rows)
    J = np.zeros((D, D))
    J[: 2 * M, : 2 * M], J[: 2 * M, 2 * M :] = J_fx, J_fu
    J[2 * M :, : 2 * M], J[2 * M :, 2 * M :] = rows
    xi_ref, P_ref = _dense_predict(est, f, J, udot, 0.01, 0.02)
    np.testing.assert_allclose(full.xi, xi_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(full.P, P_ref, rtol=1e-12, atol=1e-12)
    known = predict(est, f, J_fx, J_fu, udot, 0.01, 0.02)
    np.testing.assert_array_equal(full.xi, known.xi)  # the mean does not depend on the linearisation
    # the IC law's Jacobian is large (≈ F2 = 50 s⁻¹): the herder block differs by far more than round-off
    assert np.max(np.abs(full.P[2 * M :, 2 * M :] - known.P[2 * M :, 2 * M :])) > 1e-3
    # zero u̇ rows reproduce the known-input (block-structured) step
    zero = predict(est, f, J_fx, J_fu, udot, 0.01, 0.02, (np.zeros((2 * N, 2 * M)), np.zeros((2 * N, 2 * N))))
    np.testing.assert_allclose(zero.P, known.P, rtol=1e-12, atol=1e-14)


def test_ic_jacobian_fd_is_exact_on_a_linear_law() -> None:
    rng = np.random.default_rng(13)
    A, B = rng.standard_normal((2 * N, 2 * M)), rng.standard_normal((2 * N, 2 * N))

    def law(x: Array, u: Array) -> Array:
        return (A @ x.reshape(-1) + B @ u.reshape(-1)).reshape(-1, 2)

    Jx, Ju = ic_jacobian_fd(law, rng.standard_normal((M, 2)), rng.standard_normal((N, 2)))
    np.testing.assert_allclose(Jx, A, rtol=0, atol=1e-8)
    np.testing.assert_allclose(Ju, B, rtol=0, atol=1e-8)


def test_predict_keeps_P_symmetric_positive_definite_over_many_steps(cic: Scenario) -> None:
    """1000 steps (10 s) of the real model along the truth; P stays exactly symmetric and PD, and with nothing
    measured the trace only grows (Q > 0)."""
    rng = np.random.default_rng(14)
    ctl = cic.make_controller()
    assert isinstance(ctl, IndividualIC)
    x, u = cic.x0(), cic.u0()
    est = initial_estimate(x, u, 0.5, rng)
    traces = [np.trace(est.P)]
    for k in range(1000):
        xh, uh = est.split(M)
        udot, f, J_fx, J_fu = ctl.velocities_and_jacobians(xh, uh, k * 0.01)
        est = predict(est, f, J_fx, J_fu, udot, 0.01, 0.02)
        assert np.array_equal(est.P, est.P.T)
        if k % 50 == 0:
            assert np.linalg.eigvalsh(est.P).min() > 0
            np.linalg.cholesky(est.P)
        traces.append(np.trace(est.P))
    assert np.linalg.eigvalsh(est.P).min() > 0
    assert traces[-1] > traces[0]


# ---------------------------------------------------------------------------------------------------
# NEES, initial estimate, neighbours
# ---------------------------------------------------------------------------------------------------


def test_nees_is_zero_for_a_perfect_estimate_and_the_mahalanobis_norm_otherwise() -> None:
    rng = np.random.default_rng(21)
    xi = rng.standard_normal(D)
    P = _spd(rng, D)
    assert nees(EstimateState(xi, P), xi) == 0.0
    e = rng.standard_normal(D)
    assert nees(EstimateState(xi + e, P), xi) == pytest.approx(float(e @ np.linalg.solve(P, e)), rel=1e-12)
    assert nees(EstimateState(xi + e, 4.0 * np.eye(D)), xi) == pytest.approx(float(e @ e) / 4.0, rel=1e-14)


def test_initial_estimate_statistics() -> None:
    rng = np.random.default_rng(22)
    x0, u0 = rng.standard_normal((M, 2)), rng.standard_normal((N, 2))
    truth = np.concatenate([x0.reshape(-1), u0.reshape(-1)])
    errs = np.stack([initial_estimate(x0, u0, 3.0, rng).xi - truth for _ in range(2000)])
    assert abs(errs.mean()) < 4 * 3.0 / np.sqrt(errs.size)
    np.testing.assert_allclose(errs.std(), 3.0, rtol=0.02)
    one = initial_estimate(x0, u0, 3.0, np.random.default_rng(5))
    np.testing.assert_array_equal(one.P, 9.0 * np.eye(D))
    np.testing.assert_array_equal(one.xi, initial_estimate(x0, u0, 3.0, np.random.default_rng(5)).xi)
    # σ₀ = 0: the estimate is the truth, P₀ the tiny floor (1e-3 m)² I so that it stays invertible
    exact = initial_estimate(x0, u0, 0.0, np.random.default_rng(5))
    np.testing.assert_array_equal(exact.xi, truth)
    np.testing.assert_array_equal(exact.P, 1e-6 * np.eye(D))
    xh, uh = exact.split(M)
    np.testing.assert_array_equal(xh, x0)
    np.testing.assert_array_equal(uh, u0)


def test_neighbours_filter_by_radius_include_self_and_are_sorted() -> None:
    pos = {
        3: np.array([0.0, 0.0]),
        0: np.array([6.5, 0.0]),  # exactly on the circle: a neighbour
        4: np.array([0.0, 6.5 + 1e-9]),  # just outside
        1: np.array([-3.0, 4.0]),  # 5 m
        2: np.array([100.0, 100.0]),
    }
    assert neighbours(3, pos, 6.5) == [0, 1, 3]
    assert neighbours(2, pos, 6.5) == [2]
    assert neighbours(3, pos, 0.0) == [3]
    assert neighbours(3, pos, 1e3) == [0, 1, 2, 3, 4]


# ---------------------------------------------------------------------------------------------------
# error paths
# ---------------------------------------------------------------------------------------------------


def _small_problem() -> tuple[EstimateState, Array, Array, Array, Array]:
    rng = np.random.default_rng(31)
    est = EstimateState(rng.standard_normal(D), _spd(rng, D))
    return (
        est,
        rng.standard_normal(2 * M),
        rng.standard_normal((2 * M, 2 * M)),
        rng.standard_normal((2 * M, 2 * N)),
        rng.standard_normal((N, 2)),
    )


@pytest.mark.parametrize("bad", ["xi", "P", "f", "J_fx", "J_fu", "udot", "Q"])
def test_predict_rejects_non_finite_values(bad: str) -> None:
    est, f, J_fx, J_fu, udot = _small_problem()
    args = {"xi": est.xi.copy(), "P": est.P.copy(), "f": f, "J_fx": J_fx, "J_fu": J_fu, "udot": udot}
    Q = 0.02
    if bad == "Q":
        Q = float("nan")
    elif bad == "P":
        args["P"][2, 3] = args["P"][3, 2] = np.inf
    else:
        args[bad] = args[bad].copy()
        args[bad].flat[0] = np.nan
    state = EstimateState(args["xi"], args["P"])
    # inputs are checked before any arithmetic (no RuntimeWarning first); a NaN Q is caught on the output
    with pytest.raises(
        EstimatorError, match=r"prediction (input .* is not finite|produced a non-finite estimate)"
    ):
        predict(state, args["f"], args["J_fx"], args["J_fu"], args["udot"], 0.01, Q)


def test_predict_full_jacobian_rejects_non_finite_rows() -> None:
    est, f, J_fx, J_fu, udot = _small_problem()
    Jx = np.zeros((2 * N, 2 * M))
    Jx[0, 0] = np.nan
    with pytest.raises(EstimatorError, match=r"non-finite estimate \(ξ̄ or P̄\)"):
        predict(est, f, J_fx, J_fu, udot, 0.01, 0.02, (Jx, np.zeros((2 * N, 2 * N))))


def test_make_info_pair_rejects_non_finite_priors_and_measurements() -> None:
    rng = np.random.default_rng(32)
    mm = MeasurementModel(M, N, 6.5, R)
    meas = mm.information(np.array([0, 1]), rng.standard_normal((2, 2)))
    xi = rng.standard_normal(D)
    xi[4] = np.nan
    with pytest.raises(EstimatorError, match=r"prior mean has 1 non-finite entry \(shape \(20,\)\)"):
        make_info_pair(EstimateState(xi, np.eye(D)), meas)
    P = np.eye(D)
    P[0, 0] = np.inf
    with pytest.raises(EstimatorError, match=r"P_bar has 1 non-finite entry"):
        make_info_pair(EstimateState(np.zeros(D), P), meas)
    c = meas[0].copy()
    c[0] = np.nan
    with pytest.raises(EstimatorError, match=r"InfoPair\.c has 1 non-finite entry"):
        make_info_pair(EstimateState(np.zeros(D), np.eye(D)), (c, meas[1]))
    with pytest.raises(EstimatorError, match=r"P_bar is not positive definite"):
        make_info_pair(EstimateState(np.zeros(D), -np.eye(D)), meas)


def test_nees_rejects_a_covariance_that_is_not_positive_definite() -> None:
    P = np.eye(D)
    P[0, 0] = -1.0
    with pytest.raises(EstimatorError, match=r"^P is not positive definite$"):
        nees(EstimateState(np.zeros(D), P), np.ones(D))


# ---------------------------------------------------------------------------------------------------
# the one-herder oracle: HerderCore.round_update == centralized EKF update
# ---------------------------------------------------------------------------------------------------


def _seeing_everything(cic: Scenario) -> Scenario:
    assert cic.estimation is not None
    return replace(cic, estimation=replace(cic.estimation, sensing_radius_m=1e3))


def _centralized_ekf(xi_bar: Array, P_bar: Array, H: Array, z: Array, r: float) -> tuple[Array, Array]:
    """P̂ = (P̄⁻¹ + Hᵀ R⁻¹ H)⁻¹, ξ̂ = P̂ (P̄⁻¹ ξ̄ + Hᵀ R⁻¹ z): plain numpy, nothing from the package."""
    Rinv = np.eye(H.shape[0]) / r
    P_hat = np.linalg.inv(np.linalg.inv(P_bar) + H.T @ Rinv @ H)
    return P_hat @ (np.linalg.solve(P_bar, xi_bar) + H.T @ Rinv @ z), P_hat


@pytest.mark.parametrize("herder", [0, 3])
def test_single_herder_round_update_equals_the_centralized_ekf(cic: Scenario, herder: int) -> None:
    scenario = _seeing_everything(cic)
    assert scenario.estimation is not None
    core = HerderCore(scenario, herder)
    rng = np.random.default_rng(41 + herder)
    # a non-trivial prior: a correlated P̄ reached by 20 predictions from a perturbed truth
    x, u = scenario.x0(), scenario.u0()
    truth = np.concatenate([x.reshape(-1), u.reshape(-1)])
    core.est = EstimateState(truth + rng.normal(0, 0.5, D), _spd(rng, D))
    for k in range(20):
        core.command(k * scenario.dt_s)
        core.predict(k * scenario.dt_s)
    prior = EstimateState(core.est.xi.copy(), core.est.P.copy())
    mm = MeasurementModel(M, N, scenario.estimation.sensing_radius_m, scenario.estimation.R)
    idx, z = mm.measure(herder, x, u, rng)
    np.testing.assert_array_equal(idx, np.arange(M + N))  # it sees every evader and every herder
    pair = core.info_pair(idx, z)
    res = core.round_update({herder: pair}, {herder: core.reported_position()})
    np.testing.assert_array_equal(res.lam, [1.0])
    H = _selection(idx, D)
    xi_ref, P_ref = _centralized_ekf(prior.xi, prior.P, H, z.reshape(-1), scenario.estimation.R)
    np.testing.assert_allclose(core.est.xi, xi_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(core.est.P, P_ref, rtol=0, atol=1e-10)
    assert [r.neighbours for r in core.fusion] == [1]


def test_round_update_ignores_herders_outside_the_communication_radius(cic: Scenario) -> None:
    """A second herder whose reported position is beyond d_c changes nothing: still the centralized update."""
    scenario = _seeing_everything(cic)
    assert scenario.estimation is not None
    rng = np.random.default_rng(51)
    core = HerderCore(scenario, 1)
    core.est = EstimateState(rng.standard_normal(D), _spd(rng, D))
    prior = EstimateState(core.est.xi.copy(), core.est.P.copy())
    mm = MeasurementModel(M, N, scenario.estimation.sensing_radius_m, scenario.estimation.R)
    x, u = scenario.x0(), scenario.u0()
    idx, z = mm.measure(1, x, u, rng)
    own = core.info_pair(idx, z)
    other_idx, other_z = mm.measure(2, x, u, rng)
    other_prior = EstimateState(rng.standard_normal(D), _spd(rng, D))
    other = make_info_pair(other_prior, mm.information(other_idx, other_z))
    here = core.reported_position()
    far = here + np.array([scenario.estimation.comm_radius_m + 0.01, 0.0])
    core.round_update({1: own, 2: other}, {1: here, 2: far})
    H = _selection(idx, D)
    xi_ref, P_ref = _centralized_ekf(prior.xi, prior.P, H, z.reshape(-1), scenario.estimation.R)
    np.testing.assert_allclose(core.est.xi, xi_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(core.est.P, P_ref, rtol=0, atol=1e-10)
    assert [r.neighbours for r in core.fusion] == [1]
