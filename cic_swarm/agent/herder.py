"""One herder's step logic — the same object runs inside ``cic-swarm sim`` and inside an agent process.

Per tick k the order is fixed (so the in-process and the distributed runs agree to the last bit):

1. at a round tick: build the information pair from the prior and the measurement (:meth:`info_pair`),
   exchange pairs with the neighbours, fuse and update (:meth:`round_update`);
2. evaluate IC on the own estimate (or on the truth without estimation) → u̇ for every herder
   (:meth:`command`); apply only the own row;
3. predict the estimate to tick k+1 with those u̇ as a known input (:meth:`predict`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from cic_swarm.core.backend import StretchPlan
from cic_swarm.core.estimator import (
    EstimateState,
    MeasurementModel,
    ic_jacobian_fd,
    initial_estimate,
    neighbours,
    stack,
)
from cic_swarm.core.fusion import FusionResult
from cic_swarm.core.herding import IndividualIC
from cic_swarm.core.kalman import InfoPair
from cic_swarm.core.models import Array
from cic_swarm.errors import ConfigError
from cic_swarm.metrics import FusionRecord
from cic_swarm.runtime.clock import Stopwatch, stopwatch
from cic_swarm.scenario import Scenario

REJOIN_STD_M = 10.0
"""The prior standard deviation, per coordinate, of a herder that rejoins a run (m): about the arena's size."""

INIT_STREAM = 1
"""Child stream of the scenario seed that draws the common initial estimate (see :func:`shared_initial_estimate`)."""


def shared_initial_estimate(scenario: Scenario) -> EstimateState:
    """The initial estimate every herder starts from: truth + N(0, init_std²), drawn once from the seed.

    All herders share it, so at round 0 every prior is the same (spec co-dkf.md §3: the tie-break case).
    """
    est = scenario.estimation
    if est is None:
        raise ConfigError(f"{scenario.source}: estimation: the scenario has no [estimation] table")
    rng = np.random.default_rng([scenario.seed, INIT_STREAM])
    return initial_estimate(scenario.x0(), scenario.u0(), est.init_std_m, rng)


class TeamCommand:
    """The team's command on the true state, evaluated once per tick for every in-process herder.

    Perfect-information herders all evaluate the same controller on the same truth (the tick's), so in one
    process — ``cic-swarm sim`` — they share one evaluation: the same call on the same inputs, so the same
    bits as N agents each computing it, and one controller whose state (a herd split) evolves once per tick.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.controller = scenario.make_controller()
        self._key: tuple[Array, Array, float] | None = None
        self._udot: Array = np.zeros((scenario.N, 2))

    def velocities(self, x: Array, u: Array, t: float) -> Array:
        key = self._key
        if key is None or key[0] is not x or key[1] is not u or key[2] != t:
            self._udot = self.controller.velocities(x, u, t).copy()  # (this tick's own: never written)
            self._key = (x, u, t)
        return self._udot

    def row(self, i: int, x: Array, u: Array, t: float) -> Array:
        """Herder i's row of :meth:`velocities` (2,): a view of this tick's team command, which nothing
        writes — one copy of the command per tick, not one per herder."""
        key = self._key
        if key is None or key[0] is not x or key[1] is not u or key[2] != t:
            self.velocities(x, u, t)
        row: Array = self._udot[i]
        return row


class HerderCore:
    """Herder i: its controller, its estimate (when the scenario estimates), its fusion warm start.

    Parameters
    ----------
    scenario, i
        The run's scenario and this herder's id.
    stopwatch
        Measures fusion solve times (real elapsed time).
    team
        Perfect information only: a :class:`TeamCommand` shared by the herders of one process.
    problems
        If given, every fusion problem solved is appended to it (the stack of the fused S̄_j, (k, d, d)).
    """

    def __init__(
        self,
        scenario: Scenario,
        i: int,
        *,
        stopwatch: Stopwatch = stopwatch,
        team: TeamCommand | None = None,
        problems: list[Array] | None = None,
    ) -> None:
        if not 0 <= i < scenario.N:
            raise ConfigError(f"herder id {i} is out of range [0, {scenario.N})")
        if scenario.estimation is not None and scenario.estimation.scope == "local":
            raise ConfigError(
                f"{scenario.source}: estimation.scope = 'local' runs only in `cic-swarm bench local` for now "
                "(its in-process driver); the agents of `sim` and `up` gossip full-state pairs "
                "(docs/scaling.md §4)"
            )
        self.scenario = scenario
        self.i = i
        self.M, self.N = scenario.M, scenario.N
        self.dt = scenario.dt_s
        self.core = scenario.core_backend()  # the per-step core ([core] backend), also the controller's
        self.controller = scenario.make_controller()
        self.team = team if scenario.estimation is None else None
        self.problems = problems
        self.clock = stopwatch
        self.cfg = scenario.estimation
        self.est: EstimateState | None = None
        self.meas_model: MeasurementModel | None = None
        self.fusion: list[FusionRecord] = []
        self._lam_prev: dict[int, float] = {}
        self._last: tuple[Array, Array, Array, Array] | None = None  # udot, f, J_fx, J_fu of the last command
        self._own_fix: Array | None = None  # this round's measurement of the herder's own position
        # the evader model the prediction linearises (for IC on every evader: the controller's own, shared)
        self.herd_model = self.controller.model if isinstance(self.controller, IndividualIC) else None
        if self.cfg is not None:
            if (
                self.herd_model is None
            ):  # a centroid controller: predict the whole herd with the plant's model
                self.herd_model = scenario.herd_model()
            self.est = shared_initial_estimate(scenario)
            self.meas_model = MeasurementModel(self.M, self.N, self.cfg.sensing_radius_m, self.cfg.R)

    # -- estimation ------------------------------------------------------------------------------------
    @property
    def estimating(self) -> bool:
        return self.est is not None

    def rejoin(self) -> None:
        """Start over as a herder restarted mid-run: its estimate is lost, so it takes the scenario's initial
        positions with a wide covariance (:data:`REJOIN_STD_M`) as its prior — in the next fusion the
        neighbours' priors carry the weight — and forgets its fusion warm start."""
        if self.cfg is None:
            return
        xi = stack(self.scenario.x0(), self.scenario.u0())
        self.est = EstimateState(xi, REJOIN_STD_M**2 * np.eye(xi.size))
        self._lam_prev = {}
        self._last = None
        self._own_fix = None

    def snapshot(self) -> EstimateState | None:
        """A copy of the estimate now (a round's prior), to fuse on later (:meth:`fuse`)."""
        return None if self.est is None else EstimateState(self.est.xi.copy(), self.est.P.copy())

    def restore(self, state: EstimateState | None) -> None:
        """Make ``state`` the estimate (a snapshot, or the estimate a plan kept)."""
        self.est = state

    def reported_position(self, prior: EstimateState | None = None) -> Array:
        """The position this herder reports with its gossip (2,): its measurement of itself in this round's
        measurement (every herder senses itself), else its own estimate of itself.

        The measurement (noise √R ≈ 0.26 m) is what a robot knows of where it is; the estimate can be metres
        off at round 0 (init_std 3 m), and the communication-radius filter would then drop real neighbours.
        """
        prior = self.est if prior is None else prior
        assert prior is not None
        if self._own_fix is not None:
            return self._own_fix.copy()
        return prior.xi[2 * self.M + 2 * self.i : 2 * self.M + 2 * self.i + 2].copy()

    def info_pair(self, indices: NDArray[np.int_], z: Array, prior: EstimateState | None = None) -> InfoPair:
        """(c, C, s̄, S̄) for this round from the prior (default: the estimate now) and the world's
        measurement (indices (n,), z (n, 2))."""
        prior = self.est if prior is None else prior
        assert prior is not None and self.meas_model is not None
        listed = np.asarray(indices).tolist()  # (a few ids: a Python search beats numpy's per-call cost)
        own = self.M + self.i
        self._own_fix = np.asarray(z, dtype=float)[listed.index(own)].copy() if own in listed else None
        # the own estimate is finite and exactly symmetric (every step that makes it symmetrizes and checks it)
        return self.core.make_info_pair(prior, self.meas_model.information(indices, z), validate=False)

    def round_update(self, pairs: Mapping[int, InfoPair], positions: Mapping[int, Array]) -> FusionResult:
        """Fuse the priors of the neighbours within d_c (by reported positions) and apply eq. 10.

        ``pairs`` and ``positions`` hold what was received this round (this herder's own included); herders
        that did not report (dead, late) are simply absent.
        """
        assert self.est is not None and self.cfg is not None
        nb = [j for j in neighbours(self.i, dict(positions), self.cfg.comm_radius_m) if j in pairs]
        ids = [self.i] + [j for j in nb if j != self.i]
        lam0 = None
        if self._lam_prev:  # last round's λ; a newcomer starts at 1/k (Python floats: a handful of weights)
            prev = [self._lam_prev.get(j, 1.0 / len(ids)) for j in ids]
            total = sum(prev)
            lam0 = np.array([v / total for v in prev]) if total > 0 else None
        if self.problems is not None and len(ids) > 1:
            self.problems.append(np.stack([pairs[j].S for j in ids]))
        t0 = self.clock()
        xi, P, res = self.core.codkf_update(
            [pairs[j] for j in ids],
            objective=self.cfg.fusion,  # type: ignore[arg-type]
            solver=self.cfg.solver,  # type: ignore[arg-type]
            lam0=lam0,
            ids=ids,
            validate=False,  # pairs are checked where they are made: make_info_pair, or decoding a message
        )
        solve_ms = (self.clock() - t0) * 1e3
        self.fusion.append(FusionRecord(float(res.gap), int(res.support), solve_ms, len(ids)))
        self._lam_prev = dict(zip(ids, res.lam.tolist(), strict=True))
        self.est = EstimateState(xi, P)
        return res

    def fuse(
        self, prior: EstimateState, pairs: Mapping[int, InfoPair], positions: Mapping[int, Array]
    ) -> FusionResult:
        """:meth:`round_update` applied to ``prior`` (the estimate at the round's tick, see :meth:`snapshot`)
        — the estimate becomes that round's posterior, whatever was predicted since."""
        self.est = prior
        return self.round_update(pairs, positions)

    @property
    def last_fusion(self) -> FusionRecord | None:
        """The record of the last round's fusion (None before the first)."""
        return self.fusion[-1] if self.fusion else None

    @property
    def last_weights(self) -> dict[int, float]:
        """λ of the last round by herder id (the fusion set J_i, own id first); empty before the first round."""
        return dict(self._lam_prev)

    # -- control ---------------------------------------------------------------------------------------
    def command(self, t: float, truth: tuple[Array, Array] | None = None) -> Array:
        """u̇ (N, 2) of every herder from this herder's belief (its estimate, or ``truth`` = (x, u))."""
        if self.est is None:
            if truth is None:
                raise ValueError("a perfect-information herder needs the true state")
            ctl = self.team if self.team is not None else self.controller
            udot: Array = ctl.velocities(truth[0], truth[1], t)
            return udot
        x_hat, u_hat = self.est.split(self.M)
        if isinstance(self.controller, IndividualIC):  # u̇ and the Jacobians from one linearisation
            out = self.controller.velocities_and_jacobians(x_hat, u_hat, t)
        else:  # a centroid controller on the estimate; the prediction needs the whole herd's Jacobians
            assert self.herd_model is not None
            udot_c = self.controller.velocities(x_hat, u_hat, t)
            out = (udot_c, *self.core.evader_jacobians(self.herd_model, x_hat, u_hat))
        self._last = out
        return out[0]

    def own_command(self, udot: Array) -> Array:
        """This herder's own row of the team command (2,)."""
        own: Array = udot[self.i].copy()
        return own

    def predict(self, t: float) -> None:
        """Predict the estimate one control step ahead with the last command's u̇ as a known input."""
        if self.est is None:
            return
        assert self.cfg is not None and self._last is not None
        udot, f, J_fx, J_fu = self._last
        rows = None
        if self.cfg.linearisation == "full_jacobian":
            x_hat, u_hat = self.est.split(self.M)
            ctl = self.controller
            rows = ic_jacobian_fd(lambda x, u: ctl.velocities(x, u, t), x_hat, u_hat)
        self.est = self.core.predict(self.est, f, J_fx, J_fu, udot, self.scenario.dt_s, self.cfg.Q, rows)
        self._last = None

    def plan(
        self,
        k: int,
        steps: int,
        t: float,
        truth: tuple[Array, Array] | None = None,
        keep_at: int | None = None,
    ) -> tuple[Array | list[Array], EstimateState | None]:
        """Own commands (2,) for steps k … k+steps-1 (an array (steps, 2) from the compiled stretch, else a
        list of rows), each followed by the prediction it implies; the
        estimate ends at step k+steps. Without estimation steps = 1 and the command is IC on ``truth``.

        ``t`` is the time of step k (the tick's); later steps are at j·dt. Also returns the estimate as it
        was at step ``keep_at`` (k <= keep_at <= k+steps), if asked (the next round's prior).
        """
        if self.est is None and steps == 1 and truth is not None:  # perfect information: IC on the truth
            if self.team is not None:
                return [self.team.row(self.i, truth[0], truth[1], t)], None
            return [self.controller.velocities(truth[0], truth[1], t)[self.i].copy()], None  # (own_command)
        fused = self._fused_plan(k, steps, t, keep_at)
        if fused is not None:
            return fused
        rows: list[Array] = []
        kept = None
        for j in range(k, k + steps):
            if j == keep_at:
                kept = self.est
            tj = t if j == k else j * self.dt
            udot = self.command(tj, truth=truth if self.est is None else None)
            rows.append(self.own_command(udot))
            self.predict(tj)
        if keep_at == k + steps:
            kept = self.est
        return rows, kept

    def _fused_plan(
        self, k: int, steps: int, t: float, keep_at: int | None
    ) -> tuple[Array, EstimateState | None] | None:
        """:meth:`plan` of an estimating IC herder as one call of the core (:meth:`CoreBackend.ic_plan`: the
        same steps, compiled), or None when the core has no such path (the steps then run one by one)."""
        ctl = self.controller
        cfg = self.cfg
        if self.est is None or cfg is None or not self.scenario.fused_stretch or steps < 1:
            return None
        if not isinstance(ctl, IndividualIC):
            return None
        refs = ctl.goal.refs
        assert refs is not None  # (an individual goal's)
        x_ref, xd_ref, xdd_ref = refs.stretch([t] + [j * self.dt for j in range(k + 1, k + steps)])
        ff = (ctl.gains.F1 * xd_ref + xdd_ref).reshape(steps, -1) if ctl.gains.feedforward else None
        plan = StretchPlan(
            self.est,
            x_ref,
            xd_ref,
            ff,
            self.i,
            self.dt,
            cfg.Q,
            -1 if keep_at is None else keep_at - k,
        )
        out = self.core.ic_plan(ctl.model, ctl.gains, plan)
        if out is None:
            return None
        self.est, self._last = out.est, None
        return out.rows, out.kept

    def predict_through(self, k_from: int, k_to: int) -> None:
        """Command and predict through steps k_from … k_to-1 whose ticks never came (estimating only)."""
        if self.est is None:
            return
        for j in range(k_from, k_to):
            self.command(j * self.dt)
            self.predict(j * self.dt)
