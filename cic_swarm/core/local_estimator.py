"""Local (sub-state) CO-DKF: herder i estimates only the entities within its reach (docs/scaling.md §4).

Pure numpy, no I/O, no clock, no randomness. The full-state CO-DKF (:mod:`cic_swarm.core.estimator`,
:func:`cic_swarm.core.kalman.codkf_update`) is the special case where every entity is within reach; the
functions here then compute exactly what the full-state ones do (same calls on the same arrays).

Entities are numbered as in :class:`~cic_swarm.core.estimator.MeasurementModel`: evader j is entity j
(0 ≤ j < M), herder j is entity M + j. A sub-state lists its entity ids in ascending order, so evaders come
first and the stacked layout is the full state's, ξ_i = [x_E; u_H] with E, H the known evaders and herders
(d_i = 2|E| + 2|H|).

One round of herder i (co-dkf.md §3 on sub-states):

1. reach: A_i = {i} ∪ {entities i measured} ∪ {herders reported within d_c} ∪ {entities of A_i that are
   still within their radius (d_m for evaders, d_c for herders) plus ``margin`` of i, by i's estimate}
   (:func:`reach`);
2. rescope: the estimate is marginalised onto A_i ∩ A_i⁻ (a Gaussian's marginal is its sub-block of P̄)
   and each entity entering is appended, uncorrelated, with the mean of its measurement (or of the
   position it reported) and a wide variance (:func:`rescope`) — wide, so that this round's measurement,
   which is also in the update, is not counted twice in effect;
3. pairs: to neighbour j, the marginal on A_i ∩ A_j — S = (P̄_i[A_i∩A_j])⁻¹, s = S ξ̄_i[A_i∩A_j] — with the
   measurement information of the entities of A_i ∩ A_j that i measured (:func:`local_pair`);
4. update: y, Y = Σ_j c_j, Σ_j C_j and covariance intersection of the priors, each neighbour's pair padded
   with zeros onto A_i (:func:`local_update`), then eq. 10.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cic_swarm.core.backend import CoreBackend, ReferenceCore
from cic_swarm.core.control import ICGains
from cic_swarm.core.errors import EstimatorError
from cic_swarm.core.estimator import EstimateState, nees, predict
from cic_swarm.core.fusion import FusionResult
from cic_swarm.core.kalman import InfoPair, prior_information
from cic_swarm.core.models import Array, HerdModel

__all__ = [
    "LocalCommand",
    "LocalEstimate",
    "SubPair",
    "coordinates",
    "entity_positions",
    "local_command",
    "local_nees",
    "local_pair",
    "local_predict",
    "local_update",
    "marginal",
    "reach",
    "rescope",
]

IntArray = NDArray[np.int_]
_XY = np.arange(2)
_XY.setflags(write=False)


def coordinates(positions: IntArray) -> IntArray:
    """Coordinate indices (2p, 2p + 1 for every position p in the id list), shape (2n,)."""
    out: IntArray = (2 * np.asarray(positions, dtype=np.intp)[:, None] + _XY).reshape(-1)
    return out


@dataclass(frozen=True)
class LocalEstimate:
    """One herder's sub-state estimate.

    Attributes
    ----------
    ids : (n,) entity ids, ascending and unique (evader j = j, herder j = M + j).
    xi : (2n,) mean, the positions of those entities stacked [m].
    P : (2n, 2n) covariance [m²].
    """

    ids: IntArray
    xi: Array
    P: Array

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int_).reshape(-1)
        if ids.size and (np.any(np.diff(ids) <= 0) or ids[0] < 0):
            raise ValueError(f"LocalEstimate.ids must be ascending, unique and >= 0, got {ids.tolist()}")
        d = 2 * ids.size
        if self.xi.shape != (d,):
            raise ValueError(
                f"LocalEstimate.xi must have shape ({d},) for {ids.size} ids, got {self.xi.shape}"
            )
        if self.P.shape != (d, d):
            raise ValueError(f"LocalEstimate.P must have shape ({d}, {d}), got {self.P.shape}")
        object.__setattr__(self, "ids", ids)

    @classmethod
    def trusted(cls, ids: IntArray, xi: Array, P: Array) -> LocalEstimate:
        """A LocalEstimate of arrays already consistent (this module's own results), built without checks."""
        est = object.__new__(cls)
        object.__setattr__(est, "ids", ids)
        object.__setattr__(est, "xi", xi)
        object.__setattr__(est, "P", P)
        return est

    @property
    def d(self) -> int:
        """The sub-state dimension d_i = 2n."""
        return int(self.xi.shape[0])

    def index_of(self, ids: IntArray) -> IntArray:
        """Positions of ``ids`` (k,) in :attr:`ids`; ValueError naming the ids this estimate lacks."""
        ids = np.asarray(ids, dtype=np.int_).reshape(-1)
        pos = np.searchsorted(self.ids, ids)
        ok = pos < self.ids.size
        ok[ok] = self.ids[pos[ok]] == ids[ok]
        if not ok.all():
            raise ValueError(
                f"entities {ids[~ok].tolist()} are not in this estimate (ids {self.ids.tolist()})"
            )
        out: IntArray = pos
        return out

    def state(self) -> EstimateState:
        """The sub-state as a plain (ξ, P) estimate (the full-state functions' type)."""
        return EstimateState(self.xi, self.P)


def entity_positions(est: LocalEstimate) -> Array:
    """(n, 2) estimated positions of the entities of ``est``, in the order of ``est.ids``."""
    return est.xi.reshape(-1, 2)


def marginal(est: LocalEstimate, keep: IntArray) -> LocalEstimate:
    """Marginalise ``est`` onto the entities ``keep`` (ascending, a subset of ``est.ids``).

    ``ξ_K = ξ[K]``,  ``P_K = P[K, K]``   (the marginal of a Gaussian is its sub-block; nothing else changes)
    """
    keep = np.asarray(keep, dtype=np.int_).reshape(-1)
    cols = coordinates(est.index_of(keep))
    return LocalEstimate(keep, est.xi[cols], est.P[np.ix_(cols, cols)])


def _append(est: LocalEstimate, new: IntArray, means: Array, var: float) -> LocalEstimate:
    """``est`` with the entities ``new`` (k,) appended, mean ``means`` (k, 2), covariance var·I, uncorrelated
    with the rest; the ids re-sorted ascending."""
    if new.size == 0:
        return est
    ids = np.concatenate((est.ids, new))
    xi = np.concatenate((est.xi, np.asarray(means, dtype=np.float64).reshape(-1)))
    d0, d = est.d, 2 * ids.size
    P = np.zeros((d, d))
    P[:d0, :d0] = est.P
    P[d0:, d0:] = var * np.eye(d - d0)
    order = np.argsort(ids, kind="stable")
    cols = coordinates(order)
    return LocalEstimate(ids[order], xi[cols], P[np.ix_(cols, cols)])


def reach(
    own: int,
    est: LocalEstimate,
    M: int,
    own_position: Array,
    measured: IntArray,
    reported: Mapping[int, Array],
    radii: tuple[float, float],
    margin_m: float,
) -> IntArray:
    """The entities herder ``own`` estimates this round, ascending.

    A_i = {M + own} ∪ measured ∪ {M + j : ‖p_j − p_i‖ ≤ d_c, j reported} ∪ {e ∈ est.ids : ‖ξ̂_e − p_i‖ ≤ r_e + margin}

    Parameters
    ----------
    own : herder index i.   est : its estimate before the round.   M : number of evaders.
    own_position : (2,) p_i, the position herder i reports (its measurement of itself) [m].
    measured : (k,) entity ids herder i measured this round (all within d_m of it).
    reported : herder index j → (2,) position j reported this round (the herders i heard).
    radii : (d_m, d_c) [m]: r_e = d_m for an evader, d_c for a herder.
    margin_m : hysteresis [m]: a known entity is kept until it is farther than its radius plus this.
    """
    d_m, d_c = radii
    p = np.asarray(own_position, dtype=np.float64)
    heard = [M + j for j, q in reported.items() if float(np.hypot(*(np.asarray(q) - p))) <= d_c]
    pos = entity_positions(est) - p
    dist = np.hypot(pos[:, 0], pos[:, 1])
    radius = np.where(est.ids < M, d_m, d_c) + margin_m
    kept = est.ids[dist <= radius]
    out: IntArray = np.union1d(np.union1d(kept, np.asarray(measured, dtype=np.int_)), [M + own, *heard])
    return out.astype(np.int_)


def rescope(
    est: LocalEstimate,
    ids: IntArray,
    measured: tuple[IntArray, Array],
    reported: Mapping[int, Array],
    M: int,
    init_var: float,
) -> tuple[LocalEstimate, IntArray]:
    """The estimate on the entities ``ids``: leavers marginalised out, newcomers initialised.

    An entity entering gets the mean of herder i's measurement of it (``measured`` = (indices (n,), z (n, 2)))
    or, for a herder it did not measure, the position that herder reported, and covariance
    ``init_var · I₂``, uncorrelated with the rest. Returns (estimate, the ids that entered).

    Raises
    ------
    EstimatorError
        If an entering entity was neither measured nor reported (nothing to initialise it from).
    """
    ids = np.asarray(ids, dtype=np.int_).reshape(-1)
    stay = np.intersect1d(ids, est.ids)
    new = np.setdiff1d(ids, est.ids)
    kept = marginal(est, stay) if stay.size != est.ids.size else est
    if new.size == 0:
        return kept, new
    idx, z = np.asarray(measured[0], dtype=np.int_), np.asarray(measured[1], dtype=np.float64)
    means = np.empty((new.size, 2))
    for r, e in enumerate(new.tolist()):
        hit = np.flatnonzero(idx == e)
        if hit.size:
            means[r] = z[hit[0]]
        elif e >= M and (e - M) in reported:
            means[r] = reported[e - M]
        else:
            raise EstimatorError(f"entity {e} enters the estimate but was neither measured nor reported")
    return _append(kept, new, means, init_var), new


@dataclass(frozen=True)
class LocalCommand:
    """IC on a sub-state: u̇ (h, 2) of the known herders, f (2e,), ∂f/∂x (2e, 2e), ∂f/∂u (2e, 2h)."""

    udot: Array
    f: Array
    J_fx: Array
    J_fu: Array


def local_command(
    est: LocalEstimate,
    M: int,
    model: HerdModel | None,
    gains: ICGains,
    refs: tuple[Array, Array, Array],
    core: CoreBackend | None = None,
) -> LocalCommand:
    """The IC law (implicit-control.md §3) evaluated on the entities of ``est`` only; the others are absent.

    Parameters
    ----------
    est : the sub-state (its evaders E and herders H).   M : number of evaders in the scenario.
    model : the evader model of the evaders E in their order (``HerdModel.take(E)``), None when E is empty.
    gains : the IC gains.
    refs : (x* (M, 2), ẋ* (M, 2), ẍ* (M, 2)) the references of every evader at t; rows E are used.
    core : the per-step backend (default: the numpy reference).

    Returns
    -------
    LocalCommand — with no evader known, u̇ = 0 and empty f and Jacobians.
    """
    core = core or ReferenceCore()
    n_e = int(np.searchsorted(est.ids, M))
    n_h = est.ids.size - n_e
    pos = entity_positions(est)
    if n_e == 0 or model is None:
        return LocalCommand(np.zeros((n_h, 2)), np.zeros(0), np.zeros((0, 0)), np.zeros((0, 2 * n_h)))
    E = est.ids[:n_e]
    x, u = pos[:n_e], pos[n_e:]
    f, J_fx, J_fu = core.evader_jacobians(model, x, u)
    x_ref, xd, xdd = (np.asarray(r)[E] for r in refs)
    udot = core.ic_law_from_jacobians(f, J_fx, J_fu, gains, x, x_ref, xd, xdd if gains.feedforward else None)
    return LocalCommand(udot, f, J_fx, J_fu)


def local_predict(
    est: LocalEstimate, cmd: LocalCommand, dt: float, Q: float, core: CoreBackend | None = None
) -> LocalEstimate:
    """One known-input prediction step (paper eq. 7, co-dkf.md §1) of the sub-state, with ``cmd`` from
    :func:`local_command` on the same estimate: :func:`cic_swarm.core.estimator.predict` on (ξ_i, P_i)."""
    if cmd.f.size == 0:  # no evader known: the herders move by u̇ = 0, P grows by T Q
        out = predict(est.state(), cmd.f, cmd.J_fx, cmd.J_fu, cmd.udot, dt, Q)
    else:
        out = (core or ReferenceCore()).predict(est.state(), cmd.f, cmd.J_fx, cmd.J_fu, cmd.udot, dt, Q)
    return LocalEstimate.trusted(est.ids, out.xi, out.P)


@dataclass(frozen=True)
class SubPair:
    """An information pair on the entities ``ids`` (n,): ``pair`` is (c, C, s̄, S̄) of dimension 2n."""

    ids: IntArray
    pair: InfoPair

    def __post_init__(self) -> None:
        if self.pair.dim != 2 * np.asarray(self.ids).size:
            raise ValueError(
                f"SubPair: {np.asarray(self.ids).size} ids need a pair of dimension "
                f"{2 * np.asarray(self.ids).size}, got {self.pair.dim}"
            )


def local_pair(est: LocalEstimate, shared: IntArray, measured: tuple[IntArray, Array], R: float) -> SubPair:
    """The pair herder i sends to a neighbour with whom it shares the entities ``shared`` (co-dkf.md §3 step 1).

    ``S̄ = (P̄[K, K])⁻¹``,  ``s̄ = S̄ ξ̄[K]``          (the marginal of the prior on K = ``shared``)
    ``c = H_Kᵀ R⁻¹ z``,  ``C = H_Kᵀ R⁻¹ H_K``       (i's measurements of the entities of K, diagonal R)

    ``measured`` is herder i's measurement (indices (k,), z (k, 2)); ``R`` its noise variance per coordinate.
    With ``shared`` = ``est.ids`` this is :func:`cic_swarm.core.estimator.make_info_pair` on the sub-state.
    """
    shared = np.asarray(shared, dtype=np.int_).reshape(-1)
    sub = est if np.array_equal(shared, est.ids) else marginal(est, shared)
    s, S = prior_information(sub.xi, sub.P, validate=False)
    c, C = np.zeros(sub.d), np.zeros((sub.d, sub.d))
    idx, z = np.asarray(measured[0], dtype=np.int_), np.asarray(measured[1], dtype=np.float64)
    if idx.size:
        pos = np.searchsorted(shared, idx)
        hit = pos < shared.size
        hit[hit] = shared[pos[hit]] == idx[hit]
        cols = coordinates(pos[hit])
        c[cols] = z[hit].reshape(-1) / R
        C[cols, cols] = 1.0 / R
    return SubPair(shared, InfoPair.trusted(c, C, s, S))


def _padded(own: LocalEstimate, sp: SubPair) -> InfoPair:
    """``sp`` written on the entities of ``own``: zero information on the ids it does not carry."""
    if np.array_equal(sp.ids, own.ids):
        return sp.pair
    cols = coordinates(own.index_of(sp.ids))
    d = own.d
    c, s = np.zeros(d), np.zeros(d)
    C, S = np.zeros((d, d)), np.zeros((d, d))
    c[cols], s[cols] = sp.pair.c, sp.pair.s
    C[np.ix_(cols, cols)] = sp.pair.C
    S[np.ix_(cols, cols)] = sp.pair.S
    return InfoPair.trusted(c, C, s, S)


def local_update(
    own: LocalEstimate,
    pairs: Sequence[SubPair],
    herders: Sequence[int],
    objective: str = "trace_cov",
    lam0: Array | None = None,
    core: CoreBackend | None = None,
) -> tuple[LocalEstimate, FusionResult]:
    """The CO-DKF update of a sub-state from the neighbours' marginals (co-dkf.md §3 steps 3–5).

    Every pair is padded onto A_i = ``own.ids`` with zeros on the entities it does not carry (zero
    information: "knows nothing there"), then the full-state update runs on A_i:

    ``y = Σ_j c̃_j``,  ``Y = Σ_j C̃_j``,  ``S* = Σ_j λ_j S̃_j``,  ``s* = Σ_j λ_j s̃_j``,  λ on the simplex
    ``P̂ = (S* + Y)⁻¹``,  ``ξ̂ = ξ* + P̂ (y − Y ξ*)``, ``ξ* = S*⁻¹ s*``                          (eq. 10)

    **How the fused shared block and the rest combine.** Let B be the entities some neighbour shares with
    i and R = A_i \\ B those nobody shares; S = P̄_i⁻¹ is i's own prior information. Only i's own pair has
    rows on R, so S*_RR = λ_i S_RR and S*_RB = λ_i S_RB. By the Schur complement this update is exactly

    1. covariance intersection of the *marginals* on B — own (P̄_i[B, B])⁻¹ and each neighbour's, padded
       within B: (P*_BB)⁻¹ = λ_i (P̄_i[B, B])⁻¹ + Σ_{j≠i} λ_j S̃_j[B, B] — giving (ξ*_B, P*_BB);
    2. the rest by conditioning on it with i's own gain K = P̄_RB P̄_BB⁻¹ and i's own conditional
       covariance inflated by 1/λ_i:
       ξ*_R = ξ̄_R + K (ξ*_B − ξ̄_B),  P*_RR = (P̄_RR − K P̄_BR) / λ_i + K P*_BB Kᵀ,  P*_RB = K P*_BB.

    So i keeps its own estimate of R and of its correlation with B (the same K), moved by what the fusion
    taught it about B. Keeping the conditional covariance un-inflated (a Schmidt-style "keep the rest")
    would be tighter but not consistent: the conditional residual of R is uncorrelated with i's own error
    on B, not with the neighbours' errors, which are correlated with it in unknown ways. The padded form is
    covariance intersection of consistent estimates (an estimate with zero information on some entities is
    consistent whatever its mean there), so for ANY λ on the simplex the fused prior bounds the true error
    covariance (for a with cov(a_j) ⪯ S̃_j: cov(Σ λ_j a_j) ⪯ Σ λ_j cov(a_j), whatever the correlations), as in
    the full-state filter. With every entity shared by every neighbour the padding is the identity and this
    is :func:`cic_swarm.core.kalman.codkf_update` on the same pairs. The objective is evaluated on all of
    A_i, so it sees the 1/λ_i inflation of R and keeps λ_i away from 0 when R is not empty.

    Parameters
    ----------
    own : herder i's prior on A_i (only its ids are used here; the prior enters through ``pairs[0]``).
    pairs : herder i's own pair on A_i first (:func:`local_pair` with ``shared = own.ids``), then one per
        neighbour, each on a subset of A_i.
    herders : the herder index of each pair (the ``trace_info`` tie-break order, as in the full filter).
    objective : ``"trace_cov"`` or ``"logdet"`` (``"trace_info"`` selects one prior; a neighbour's padded one
        is singular on R, so it is refused here).
    lam0 : (k,) warm start in the order of ``pairs``.   core : the backend (default: the numpy reference).

    Raises
    ------
    ValueError
        If ``pairs[0]`` is not on A_i, a pair carries an entity outside A_i, or ``herders`` has the wrong length.
    EstimatorError
        If the fused or the posterior information is not positive definite.
    """
    if not pairs or not np.array_equal(pairs[0].ids, own.ids):
        raise ValueError("pairs[0] must be the herder's own pair on all of its entities")
    if objective not in ("trace_cov", "logdet"):
        raise ValueError(f"local_update: objective must be 'trace_cov' or 'logdet', got {objective!r}")
    padded = [_padded(own, sp) for sp in pairs]
    xi, P, res = (core or ReferenceCore()).codkf_update(
        padded,
        objective,  # type: ignore[arg-type]
        "fast",
        lam0,
        list(herders),
        validate=False,  # own pair from prior_information; neighbours' from theirs (or a decoded message)
    )
    return LocalEstimate.trusted(own.ids, xi, P), res


def local_nees(est: LocalEstimate, truth: Array) -> float:
    """NEES eᵀ P⁻¹ e of the sub-state against the true positions of every entity ``truth`` (M + N, 2) (d_i dof)."""
    return nees(est.state(), np.asarray(truth, dtype=np.float64)[est.ids].reshape(-1))
