"""The IC law, speed clip, references and the centroid controllers."""

from __future__ import annotations

import numpy as np
import pytest

from cic_swarm.core.control import ICGains, References, averaging_matrix, clip_speeds, ic_law
from cic_swarm.core.herding import ExactCentroidIC, Goal, split_groups
from cic_swarm.core.models import Cohesion, HerdModel, evader_jacobians, evader_velocity


def test_clip_keeps_direction_and_bounds_norm() -> None:
    u = np.array([[3.0, 4.0], [0.1, 0.0], [0.0, 0.0]])
    c = clip_speeds(u, 0.4)
    np.testing.assert_allclose(c[0], [0.24, 0.32])
    np.testing.assert_allclose(c[1], [0.1, 0.0])
    np.testing.assert_array_equal(c[2], [0.0, 0.0])


def test_ic_law_achieves_desired_output_dynamics_when_unclipped() -> None:
    """Unclipped, J_x f + J_u u̇ = −F2 h: the law's defining equation (eq. 5) up to the damping."""
    model = HerdModel.uniform(2, "inverse", saturation=True)
    x = np.array([[0.0, 0.0], [1.0, 1.0]])
    u = np.array([[-2.0, 0.0], [3.0, 1.0], [0.0, 3.0]])
    x_ref = x + 1e-4
    gains = ICGains(F2=1e-3, damping=0.0, v_max=1e9)
    udot = ic_law(model, gains, x, u, x_ref, np.zeros_like(x))
    f, Jfx, Ju = evader_jacobians(model, x, u)
    h = f + gains.F1 * (x - x_ref).reshape(-1)
    lhs = (Jfx + gains.F1 * np.eye(4)) @ f + Ju @ udot.reshape(-1)
    np.testing.assert_allclose(lhs, -gains.F2 * h, rtol=1e-6, atol=1e-9)


def test_ic_law_clips_every_herder() -> None:
    model = HerdModel.uniform(5, "inverse")
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 2))
    u = 4 * rng.normal(size=(5, 2))
    udot = ic_law(model, ICGains(), x, u, x + 1.0, np.zeros_like(x))
    assert np.linalg.norm(udot, axis=1).max() <= 0.4 + 1e-12


def test_sinusoid_reference_is_continuous_and_consistent() -> None:
    refs = References(
        target=np.array([[1.0, 2.0], [0.0, 0.0]]),
        start_s=np.array([60.0, np.inf]),
        v=np.array([0.05, 0.0]),
        amplitude=np.array([0.5, 0.0]),
        w=np.array([0.1, 0.0]),
        phase=np.array([2 * np.pi, 0.0]),
    )
    before, _, _ = refs.at(59.999)
    at, _, _ = refs.at(60.0)
    np.testing.assert_allclose(before, at)
    x1, v1, _ = refs.at(70.0)
    x2, _, _ = refs.at(70.0 + 1e-5)
    np.testing.assert_allclose((x2 - x1) / 1e-5, v1, atol=1e-6)
    np.testing.assert_array_equal(x1[1], [0.0, 0.0])


def test_a_stretch_of_references_equals_them_time_by_time() -> None:
    """References.stretch (a herder's plan of one round) is :meth:`References.at` at each time, to the bit:
    standing still throughout (the static fast path), across the first switch, and moving."""
    refs = References(
        target=np.array([[1.0, 2.0], [0.5, -0.5]]),
        start_s=np.array([0.35, np.inf]),
        v=np.array([0.05, 0.0]),
        amplitude=np.array([0.5, 0.0]),
        w=np.array([0.1, 0.0]),
        phase=np.array([0.3, 0.0]),
    )
    for t0 in (0.0, 0.3, 0.4):  # before the switch, across it, after it
        times = [t0 + 0.01 * j for j in range(10)]
        x_ref, xd, xdd = refs.stretch(times)
        assert x_ref.shape == xd.shape == xdd.shape == (10, 2, 2)
        assert x_ref.flags.c_contiguous
        for j, t in enumerate(times):
            want = refs.at(t)
            for got, w in zip((x_ref[j], xd[j], xdd[j]), want, strict=True):
                np.testing.assert_array_equal(got, w)
    static = References.static(np.array([[1.0, 2.0]]))
    x_ref, xd, _ = static.stretch([0.0, 0.01])
    np.testing.assert_array_equal(x_ref, [[[1.0, 2.0]], [[1.0, 2.0]]])
    np.testing.assert_array_equal(xd, np.zeros((2, 1, 2)))
    assert not (x_ref.flags.writeable or xd.flags.writeable)  # made once per length, shared: read-only
    assert static.stretch([0.5, 0.6])[0] is x_ref


def test_split_groups_seeds_and_nearest() -> None:
    x = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 0.0], [5.1, 0.0]])
    g = split_groups(x, np.array([[-1.0, 0.0], [6.0, 0.0]]))
    np.testing.assert_array_equal(g, [0, 0, 1, 1])


def test_averaging_matrix_gives_group_centroids() -> None:
    x = np.array([[0.0, 0.0], [2.0, 0.0], [10.0, 4.0]])
    A = averaging_matrix(np.array([0, 0, 1]), 2)
    np.testing.assert_allclose((A @ x.reshape(-1)).reshape(-1, 2), [[1.0, 0.0], [10.0, 4.0]])


def test_exact_centroid_chain_rule_matches_finite_differences() -> None:
    model = HerdModel.uniform(4, "inverse", theta=1.2, cohesion=Cohesion(2e-4, 1.0, 1.0))
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 2))
    u = 5 * rng.normal(size=(3, 2))
    A = averaging_matrix(np.array([0, 1, 0, 1]), 2)
    _, _Jfx, Ju = evader_jacobians(model, x, u)
    eps = 1e-6
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        fp = A @ evader_velocity(model, x, (u.reshape(-1) + e).reshape(-1, 2)).reshape(-1)
        fm = A @ evader_velocity(model, x, (u.reshape(-1) - e).reshape(-1, 2)).reshape(-1)
        cols.append((fp - fm) / (2 * eps))
    np.testing.assert_allclose(A @ Ju, np.stack(cols, 1), rtol=1e-6, atol=1e-10)
    ctl = ExactCentroidIC(model, ICGains(), Goal("centroid", goal=np.array([-3.0, -3.0])))
    assert ctl.velocities(x, u, 0.0).shape == (3, 2)


@pytest.mark.parametrize("damping", [0.0, 1e-3])
def test_damping_keeps_singular_configuration_finite(damping: float) -> None:
    model = HerdModel.uniform(2, "inverse")
    x = np.array([[0.0, 0.0], [1.0, 0.0]])
    u = np.array([[0.0, 1e-3]])  # a herder almost on top of an evader: J_u nearly singular
    udot = ic_law(model, ICGains(damping=max(damping, 1e-3)), x, u, x + 1, np.zeros_like(x))
    assert np.all(np.isfinite(udot))


def test_moving_references_use_the_absolute_time_phase_and_do_not_jump() -> None:
    """implicit-control.md §4 (corrected): ẏ* = A w cos(w t + φ) with t absolute; x* integrated from the target."""
    target = np.array([[1.0, 2.0], [0.0, -1.0]])
    refs = References(
        target=target,
        start_s=np.array([60.0, np.inf]),
        v=np.array([0.05, 0.05]),
        amplitude=np.array([0.5, 0.5]),
        w=np.array([0.05, 0.1]),
        phase=np.array([2 * np.pi, np.pi]),
    )
    x60, xd60, _ = refs.at(60.0)
    np.testing.assert_array_equal(x60, target)  # no jump at the switch
    assert xd60[0, 1] == pytest.approx(0.5 * 0.05 * np.cos(0.05 * 60.0 + 2 * np.pi))  # mid-period, absolute t
    t, h = 97.3, 1e-5
    x, xd, xdd = refs.at(t)
    fd = (refs.at(t + h)[0] - refs.at(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(xd, fd, atol=1e-9)  # the velocity is the derivative of the position
    fdd = (refs.at(t + h)[1] - refs.at(t - h)[1]) / (2 * h)
    np.testing.assert_allclose(xdd, fdd, atol=1e-8)
    np.testing.assert_array_equal(x[1], target[1])  # an infinite start never moves
    assert x[0, 0] == pytest.approx(1.0 + 0.05 * (t - 60.0))
