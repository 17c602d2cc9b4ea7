"""Unit tests of cic_swarm.core.local_estimator (docs/scaling.md §4): with every entity within reach it is
the full-state CO-DKF (prediction, pairs, fusion, update, over several rounds, on every backend);
marginalisation drops exactly the sub-block; an entering entity starts from its measurement; the fusion of
two herders that share part of their entities is the zero-padded covariance intersection and decomposes as
the docstring says (CI of the shared marginals, the rest conditioned with the own gain, inflated by 1/λ_i);
the reach rule and its hysteresis; every error path."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from cic_swarm.agent.herder import shared_initial_estimate
from cic_swarm.bench.runtime import cic_ring_scenario
from cic_swarm.core import local_estimator as le
from cic_swarm.core.backend import core_backend
from cic_swarm.core.estimator import EstimateState, MeasurementModel, make_info_pair, nees
from cic_swarm.core.herding import IndividualIC
from cic_swarm.core.kalman import codkf_update
from cic_swarm.errors import EstimatorError
from cic_swarm.scenario import loads_scenario

Array = NDArray[np.float64]
R = 0.07


def _spd(rng: np.random.Generator, d: int, scale: float = 1.0) -> Array:
    A = rng.standard_normal((d, d))
    return scale * (A @ A.T / d + 0.5 * np.eye(d))


def _estimate(rng: np.random.Generator, ids: list[int], scale: float = 0.3) -> le.LocalEstimate:
    d = 2 * len(ids)
    return le.LocalEstimate(np.array(ids), rng.normal(size=d), _spd(rng, d, scale))


# ---------------------------------------------------------------------------------------------------
# every entity within reach: the full-state filter
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_with_every_entity_in_reach_it_is_the_full_state_codkf(backend: str) -> None:
    sc = loads_scenario(cic_ring_scenario(4, 1.0, 3, core=backend), "ring.toml")
    assert sc.estimation is not None
    M, N, Q = sc.M, sc.N, sc.estimation.Q
    core = core_backend(backend)
    ctl = sc.make_controller()
    assert isinstance(ctl, IndividualIC) and ctl.goal.refs is not None
    mm = MeasurementModel(M, N, sc.estimation.sensing_radius_m, R)
    rng = np.random.default_rng(7)
    ids = np.arange(M + N)
    start = shared_initial_estimate(sc)
    full = []  # every herder's own full-state estimate, perturbed so that the fusion has work to do
    for _ in range(N):
        A = 0.05 * rng.standard_normal((start.P.shape[0],) * 2)
        full.append(EstimateState(start.xi + 0.2 * rng.normal(size=start.xi.size), start.P + A @ A.T))
    local = [le.LocalEstimate(ids, e.xi.copy(), e.P.copy()) for e in full]
    x, u = sc.x0(), sc.u0()
    for step in range(25):
        t = step * sc.dt_s
        if step % 10 == 0:  # a round: pairs, fusion, update
            meas = [mm.measure(i, x, u, rng) for i in range(N)]
            pf = [make_info_pair(full[i], mm.information(*meas[i])) for i in range(N)]
            pl = [le.local_pair(local[i], ids, meas[i], R) for i in range(N)]
            for a, b in zip(pf, pl, strict=True):
                for name in ("c", "C", "s", "S"):
                    np.testing.assert_allclose(getattr(b.pair, name), getattr(a, name), rtol=0, atol=1e-9)
            for i in range(N):
                order = [i] + [j for j in range(N) if j != i]
                xi, P, rf = codkf_update(
                    [pf[j] for j in order], ids=order, kernels=getattr(core, "newton", None)
                )
                local[i], rl = le.local_update(local[i], [pl[j] for j in order], order, core=core)
                full[i] = EstimateState(xi, P)
                np.testing.assert_allclose(rl.lam, rf.lam, atol=1e-9)
        for i in range(N):
            x_hat, u_hat = full[i].split(M)
            udot, f, J_fx, J_fu = ctl.velocities_and_jacobians(x_hat, u_hat, t)
            cmd = le.local_command(local[i], M, ctl.model, ctl.gains, ctl.goal.refs.at(t), core)
            np.testing.assert_allclose(cmd.udot, udot, rtol=0, atol=1e-9)
            full[i] = core.predict(full[i], f, J_fx, J_fu, udot, sc.dt_s, Q)
            local[i] = le.local_predict(local[i], cmd, sc.dt_s, Q, core)
            np.testing.assert_allclose(local[i].xi, full[i].xi, rtol=0, atol=1e-9)
            np.testing.assert_allclose(local[i].P, full[i].P, rtol=0, atol=1e-9)
    truth = np.concatenate((x, u))
    assert le.local_nees(local[0], truth) == pytest.approx(nees(full[0], truth.reshape(-1)), rel=1e-9)


# ---------------------------------------------------------------------------------------------------
# bookkeeping
# ---------------------------------------------------------------------------------------------------


def test_marginalisation_drops_exactly_the_sub_block() -> None:
    rng = np.random.default_rng(1)
    est = _estimate(rng, [0, 2, 5, 7, 8])
    out = le.marginal(est, np.array([2, 7, 8]))
    cols = np.array([2, 3, 6, 7, 8, 9])  # entities 2, 7, 8 are at positions 1, 3, 4
    assert out.ids.tolist() == [2, 7, 8]
    np.testing.assert_array_equal(out.xi, est.xi[cols])
    np.testing.assert_array_equal(out.P, est.P[np.ix_(cols, cols)])


def test_rescope_marginalises_leavers_and_initialises_an_entering_entity_from_its_measurement() -> None:
    rng = np.random.default_rng(2)
    est = _estimate(rng, [0, 1, 4, 5])  # M = 3: evaders 0, 1; herders 4, 5 (= herders 1, 2)
    z = np.array([[9.0, -1.0], [3.5, 2.5]])
    out, new = le.rescope(
        est, np.array([1, 2, 4, 6]), (np.array([2, 4]), z), {3: np.array([7.0, 8.0])}, 3, 9.0
    )
    assert new.tolist() == [2, 6] and out.ids.tolist() == [1, 2, 4, 6]
    np.testing.assert_array_equal(out.xi[2:4], z[0])  # evader 2 from herder i's measurement of it
    np.testing.assert_array_equal(out.xi[6:8], [7.0, 8.0])  # herder 3 (entity 6) from its reported position
    np.testing.assert_array_equal(out.P[2:4, 2:4], 9.0 * np.eye(2))
    assert not out.P[2:4, [0, 1, 4, 5, 6, 7]].any() and not out.P[6:8, :6].any()  # uncorrelated
    kept = le.marginal(est, np.array([1, 4]))  # the entities that stay keep their joint marginal
    np.testing.assert_array_equal(out.P[np.ix_([0, 1, 4, 5], [0, 1, 4, 5])], kept.P)
    np.testing.assert_array_equal(out.xi[[0, 1, 4, 5]], kept.xi)


def test_rescope_refuses_an_entity_with_nothing_to_start_from() -> None:
    est = _estimate(np.random.default_rng(3), [0, 3])
    with pytest.raises(
        EstimatorError, match="entity 1 enters the estimate but was neither measured nor reported"
    ):
        le.rescope(est, np.array([0, 1, 3]), (np.zeros(0, dtype=int), np.zeros((0, 2))), {}, 3, 9.0)


def test_reach_adds_measured_and_heard_entities_and_keeps_known_ones_within_the_margin() -> None:
    M = 3
    # own herder 0 = entity 3 at the origin; known: evader 0 at 7.0 m, evader 1 at 8.0 m, herder 2
    # (entity 5) at 7.4 m; d_m = d_c = 6.5 m with a 1 m margin
    xi = np.array([7.0, 0.0, 8.0, 0.0, 0.0, 0.0, 0.0, 7.4])
    est = le.LocalEstimate(np.array([0, 1, 3, 5]), xi, np.eye(8))
    out = le.reach(
        0,
        est,
        M,
        np.zeros(2),
        np.array([2]),
        {1: np.array([0.0, 6.0]), 3: np.array([0.0, 6.6])},
        (6.5, 6.5),
        1.0,
    )
    # kept: evader 0 (7.0 ≤ 7.5) and herder 2 (7.4 ≤ 7.5); dropped: evader 1 (8.0 > 7.5); measured: evader 2;
    # heard: herder 1 (6.0 ≤ 6.5) but not herder 3 (6.6 > 6.5); without the margin only the measured and self
    assert out.tolist() == [0, 2, 3, 4, 5]
    assert le.reach(0, est, M, np.zeros(2), np.array([2]), {}, (6.5, 6.5), 0.0).tolist() == [2, 3]


def test_local_pair_is_the_inverse_of_the_shared_sub_block_with_the_shared_measurements() -> None:
    rng = np.random.default_rng(4)
    est = _estimate(rng, [0, 1, 2, 4])
    shared = np.array([1, 4])
    z = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    sp = le.local_pair(est, shared, (np.array([0, 4, 2]), z), R)
    cols = np.array([2, 3, 6, 7])
    P_K = est.P[np.ix_(cols, cols)]
    np.testing.assert_allclose(sp.pair.S, np.linalg.inv(P_K), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sp.pair.s, np.linalg.solve(P_K, est.xi[cols]), rtol=1e-10)
    np.testing.assert_array_equal(sp.pair.c, [0.0, 0.0, 3.0 / R, 4.0 / R])  # entity 4 measured, 1 not
    np.testing.assert_array_equal(sp.pair.C, np.diag([0.0, 0.0, 1 / R, 1 / R]))


# ---------------------------------------------------------------------------------------------------
# fusion of two herders that share some entities
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("objective", ["trace_cov", "logdet"])
def test_shared_id_fusion_is_ci_of_the_shared_marginals_and_conditions_the_rest(objective: str) -> None:
    rng = np.random.default_rng(5)
    mine = _estimate(rng, [0, 1, 3, 4], 0.5)  # M = 3: evaders 0, 1 and herders 0, 1 (entities 3, 4)
    theirs = _estimate(rng, [1, 2, 3, 4], 0.2)  # shares evader 1 and both herders, not evader 0
    shared = np.array([1, 3, 4])
    z_mine = (np.array([0, 3]), np.array([[0.3, 0.1], [-4.0, 0.2]]))
    z_theirs = (np.array([1, 2]), np.array([[1.1, 0.4], [2.0, 2.0]]))
    own = le.local_pair(mine, mine.ids, z_mine, R)
    nb = le.local_pair(theirs, shared, z_theirs, R)
    post, res = le.local_update(mine, [own, nb], [0, 1], objective)
    lam = np.asarray(res.lam)
    assert post.ids.tolist() == [0, 1, 3, 4] and res.gap <= 1e-8 and np.isclose(lam.sum(), 1.0)
    # the oracle: CI of the zero-padded informations with the same λ, then eq. 10, written out
    B, Rr = np.array([2, 3, 4, 5, 6, 7]), np.array([0, 1])  # coordinates: shared (1, 3, 4) and the rest (0)
    S_nb, s_nb, C_nb, c_nb = (np.zeros((8, 8)), np.zeros(8), np.zeros((8, 8)), np.zeros(8))
    S_nb[np.ix_(B, B)], s_nb[B], C_nb[np.ix_(B, B)], c_nb[B] = nb.pair.S, nb.pair.s, nb.pair.C, nb.pair.c
    S_star = lam[0] * own.pair.S + lam[1] * S_nb
    xi_star = np.linalg.solve(S_star, lam[0] * own.pair.s + lam[1] * s_nb)
    P_hat = np.linalg.inv(S_star + own.pair.C + C_nb)
    xi_hat = xi_star + P_hat @ (own.pair.c + c_nb - (own.pair.C + C_nb) @ xi_star)
    np.testing.assert_allclose(post.P, P_hat, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(post.xi, xi_hat, rtol=1e-9, atol=1e-12)
    # the decomposition of the docstring: the fused prior on B is CI of the marginals on B …
    P_bar = mine.P
    P_star = np.linalg.inv(S_star)
    ci_B = lam[0] * np.linalg.inv(P_bar[np.ix_(B, B)]) + lam[1] * nb.pair.S
    np.testing.assert_allclose(P_star[np.ix_(B, B)], np.linalg.inv(ci_B), rtol=1e-9)
    # … and the rest is conditioned on it with the own gain, its conditional covariance inflated by 1/λ_i
    K = P_bar[np.ix_(Rr, B)] @ np.linalg.inv(P_bar[np.ix_(B, B)])
    cond = P_bar[np.ix_(Rr, Rr)] - K @ P_bar[np.ix_(B, Rr)]
    PBB = P_star[np.ix_(B, B)]
    np.testing.assert_allclose(P_star[np.ix_(Rr, Rr)], cond / lam[0] + K @ PBB @ K.T, rtol=1e-9)
    np.testing.assert_allclose(P_star[np.ix_(Rr, B)], K @ PBB, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(xi_star[Rr], mine.xi[Rr] + K @ (xi_star[B] - mine.xi[B]), rtol=1e-9)
    assert lam[0] > 0.05  # the objective sees the inflation of the rest and keeps the own weight


def test_a_neighbour_that_shares_everything_but_knows_better_takes_the_weight() -> None:
    rng = np.random.default_rng(6)
    mine = _estimate(rng, [0, 3], 4.0)
    theirs = le.LocalEstimate(np.array([0, 3, 4]), rng.normal(size=6), 0.01 * np.eye(6))
    nothing = (np.zeros(0, dtype=int), np.zeros((0, 2)))
    post, res = le.local_update(
        mine, [le.local_pair(mine, mine.ids, nothing, R), le.local_pair(theirs, mine.ids, nothing, R)], [0, 1]
    )
    assert res.lam[1] > 0.99
    np.testing.assert_allclose(post.xi, theirs.xi[:4], atol=0.05)


def test_local_update_error_paths() -> None:
    rng = np.random.default_rng(8)
    mine = _estimate(rng, [0, 3])
    nothing = (np.zeros(0, dtype=int), np.zeros((0, 2)))
    own = le.local_pair(mine, mine.ids, nothing, R)
    stray = le.local_pair(_estimate(rng, [0, 5]), np.array([0, 5]), nothing, R)
    with pytest.raises(ValueError, match="pairs\\[0\\] must be the herder's own pair"):
        le.local_update(mine, [stray], [0])
    with pytest.raises(ValueError, match="entities \\[5\\] are not in this estimate"):
        le.local_update(mine, [own, stray], [0, 1])
    with pytest.raises(ValueError, match="objective must be 'trace_cov' or 'logdet', got 'trace_info'"):
        le.local_update(mine, [own], [0], "trace_info")
    with pytest.raises(ValueError, match="SubPair: 1 ids need a pair of dimension 2, got 4"):
        le.SubPair(np.array([0]), own.pair)
    with pytest.raises(ValueError, match="ids must be ascending, unique"):
        le.LocalEstimate(np.array([3, 0]), np.zeros(4), np.eye(4))
    with pytest.raises(ValueError, match=r"LocalEstimate\.P must have shape \(4, 4\)"):
        le.LocalEstimate(np.array([0, 3]), np.zeros(4), np.eye(3))


def test_a_herder_that_knows_no_evader_stands_still_and_grows_its_covariance() -> None:
    est = le.LocalEstimate(np.array([3, 4]), np.arange(4.0), np.eye(4))
    sc = loads_scenario(cic_ring_scenario(2, 1.0, 3, core="reference"), "ring.toml")
    ctl = sc.make_controller()
    assert isinstance(ctl, IndividualIC) and ctl.goal.refs is not None
    cmd = le.local_command(est, 3, None, ctl.gains, ctl.goal.refs.at(0.0))
    assert cmd.udot.shape == (2, 2) and not cmd.udot.any()
    out = le.local_predict(est, cmd, 0.01, 0.02)
    np.testing.assert_array_equal(out.xi, est.xi)
    np.testing.assert_allclose(out.P, (1 + 0.01 * 0.02) * np.eye(4))
