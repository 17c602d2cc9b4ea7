"""The herder agent process: ``run_agent(config, bus, clock)`` (free of argv and of Zenoh).

It joins the run (liveliness token declared *after* its subscriptions, so whoever sees the token can reach
them), fetches the scenario from the world's queryable, waits for the start, and then, for every tick the
world publishes (in order):

1. at a round tick: take its measurement, publish its information pair with its reported position, gather the
   pairs of the live herders of this round (bounded wait), filter by communication radius, fuse, update;
2. run IC on its own estimate (or on the truth, without estimation) and predict, step by step up to the next
   round tick — nothing new reaches an estimating herder before then — and publish its own commands for all
   those steps in one message (a plan; without estimation, the command of this step only);
3. publish its status (posterior summary, fusion certificate, NEES instrumentation).

So in lockstep the world publishes a tick only where a command is still missing: once per round for an
estimating team. Realtime: the command (and plan) of a round tick goes out first, from the prior; the round is
fused when its pairs are in, and the plan is sent again from the posterior.

A message that fails validation is counted and dropped; it never reaches the estimate.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cic_swarm.agent.herder import HerderCore
from cic_swarm.core.estimator import EstimateState, nees
from cic_swarm.core.kalman import InfoPair as CorePair
from cic_swarm.core.models import Array
from cic_swarm.errors import DecodeError, RunError
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.bus import Bus
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import (
    Command,
    HerderStatus,
    InfoPair,
    Limits,
    Measurement,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    decode,
)

log = logging.getLogger("cic_swarm.agent")


@dataclass
class PendingRound:
    """A communication round whose own pair is out and whose neighbours' pairs are being collected."""

    r: int
    tick: Tick
    prior: EstimateState  # the own prior at the round's tick (the update applies to it)
    own: CorePair
    position: Array
    t_sent: float
    deadline: float


@dataclass(frozen=True)
class AgentConfig:
    """Everything a herder process needs; picklable."""

    run: str
    herder: int
    join_timeout_s: float = 60.0  # scenario fetch and start
    tick_timeout_s: float = 10.0  # no tick for this long after the start → the world is gone
    lockstep_round_timeout_s: float = 2.0  # wait for the neighbours' pairs (bounded)
    realtime_round_wait_s: float = 0.08  # realtime: fuse with what has arrived by then (< the 0.1 s round)
    seed: int | None = None


class Agent:
    def __init__(self, config: AgentConfig, bus: Bus, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = config
        self.bus = bus
        self.clock = clock
        self.keys = Keys(config.run)
        self.i = config.herder
        self.rejected = 0
        self.missed_rounds = 0
        self.alive: set[int] = set()
        self._logged: set[str] = set()
        self.pairs: dict[int, dict[int, tuple[CorePair, Array, float]]] = {}  # round → herder → pair
        self.meas: dict[int, Measurement] = {}
        self.limits: Limits | None = None
        self._planned_to = -1  # realtime: the last step the commands sent so far cover
        self._own_info_key = self.keys.herder_info(self.i)
        self.host = socket.gethostname()[:64]

    def _reject(self, key: str, err: Exception) -> None:
        self.rejected += 1
        if key not in self._logged:
            self._logged.add(key)
            log.warning("herder %d rejected a message on %s: %s", self.i, key, err)

    def _decode(self, key: str, payload: bytes, expect: type) -> object | None:
        try:
            return decode(payload, run=self.cfg.run, expect=expect, limits=self.limits)
        except DecodeError as e:
            self._reject(key, e)
            return None

    # -- joining ------------------------------------------------------------------------------------------
    def _fetch_scenario(self, deadline: float) -> Scenario:
        while self.clock() < deadline:
            raw = self.bus.get(
                self.keys.world_scenario, timeout_s=min(2.0, max(0.1, deadline - self.clock()))
            )
            if raw is not None:
                try:
                    doc = decode(raw, run=self.cfg.run, expect=ScenarioDoc)
                except DecodeError as e:
                    self._reject(self.keys.world_scenario, e)
                    time.sleep(0.05)
                    continue
                return loads_scenario(doc.toml, f"run {self.cfg.run} scenario", seed=self.cfg.seed)
            time.sleep(0.05)
        raise RunError(
            f"herder {self.i}: no world answered {self.keys.world_scenario} within {self.cfg.join_timeout_s:g} s"
        )

    def _wait_start(self, deadline: float) -> Start:
        while self.clock() < deadline:
            got = self.ctl_sub.recv(min(0.2, max(0.01, deadline - self.clock())))
            if got is None:
                continue
            msg = self._decode(got[0], got[1], Start) if got[0] == self.keys.ctl_start else None
            if isinstance(msg, Start):
                return msg
        raise RunError(f"herder {self.i}: no start within {self.cfg.join_timeout_s:g} s")

    # -- per tick -----------------------------------------------------------------------------------------
    def _drain_side(self) -> None:
        for ev in self.alive_sub.drain():
            j = self.keys.parse_alive_key(ev.key)
            if j is not None:
                (self.alive.add if ev.alive else self.alive.discard)(j)
        for key, payload in self.meas_sub.drain():
            m = self._decode(key, payload, Measurement)
            if isinstance(m, Measurement) and m.herder == self.i:
                self.meas[m.k] = m
        for key, payload in self.info_sub.drain():
            self._accept_pair(key, payload)

    def _accept_pair(self, key: str, payload: bytes) -> None:
        """Validate one gossiped information pair and file it under its round (bad ones are rejected).

        The own pair comes back too (a Zenoh session delivers its own publications to its subscribers): it
        is dropped by its key, undecoded — the herder keeps its own pair in the round anyway."""
        if key == self._own_info_key:
            return
        p = self._decode(key, payload, InfoPair)
        if not isinstance(p, InfoPair):
            return
        try:
            pair = CorePair(c=np.asarray(p.c), C=np.asarray(p.C), s=np.asarray(p.s), S=np.asarray(p.S))
        except (ValueError, ArithmeticError) as e:
            self._reject(key, e)
            return
        self.pairs.setdefault(p.round, {})[p.herder] = (pair, np.asarray(p.position), self.clock())

    def _start_round(self, core: HerderCore, tick: Tick, r: int, wait_s: float) -> PendingRound:
        """Round r at tick k: take the own measurement (bounded wait), publish the own information pair."""
        k = tick.k
        deadline = self.clock() + wait_s
        while k not in self.meas and self.clock() < deadline:
            sample = self.meas_sub.recv(0.005)
            if sample is not None:
                mm = self._decode(sample[0], sample[1], Measurement)
                if isinstance(mm, Measurement) and mm.herder == self.i:
                    self.meas[mm.k] = mm
            self._drain_side()
        m = self.meas.pop(k, None)
        idx = np.asarray(m.indices, dtype=np.int64) if m is not None else np.zeros(0, dtype=np.int64)
        z = np.asarray(m.z) if m is not None else np.zeros((0, 2))
        own = core.info_pair(idx, z)
        pos = core.reported_position()
        msg = InfoPair(
            run=self.cfg.run, round=r, herder=self.i, k=k, position=pos, c=own.c, C=own.C, s=own.s, S=own.S
        )
        self.bus.publish(self.keys.herder_info(self.i), msg.encode())
        now = self.clock()
        self.pairs.setdefault(r, {})[self.i] = (own, pos, now)  # the own pair is in its round from the start
        assert core.est is not None
        prior = EstimateState(core.est.xi.copy(), core.est.P.copy())
        return PendingRound(r, tick, prior, own, pos, now, now + wait_s)

    def _round_complete(self, pending: PendingRound, participants: set[int]) -> bool:
        self._drain_side()
        expected = (participants & self.alive) | {self.i}
        return expected <= set(self.pairs.get(pending.r, {}))

    def _finish_round(
        self, core: HerderCore, pending: PendingRound, participants: set[int]
    ) -> tuple[float | None, float]:
        """Fuse what arrived for the round and update the round's prior (eq. 10); returns (NEES, gossip age)."""
        r = pending.r
        complete = self._round_complete(pending, participants)
        got: dict[int, tuple[CorePair, Array, float]] = self.pairs.pop(r, {})
        for old in [q for q in self.pairs if q < r]:
            del self.pairs[old]
        if not complete:
            self.missed_rounds += 1
            lacking = sorted(((participants & self.alive) | {self.i}) - set(got))
            log.warning(
                "herder %d: round %d fused without the pairs of herders %s (%.1f ms after its own)",
                self.i,
                r,
                lacking,
                (self.clock() - pending.t_sent) * 1e3,
            )
        got[self.i] = (pending.own, pending.position, pending.t_sent)  # whatever else claimed this id
        pairs = {j: v[0] for j, v in got.items() if j in participants}
        positions = {j: v[1] for j, v in got.items() if j in participants}
        core.est = pending.prior
        core.round_update(pairs, positions)
        age = max((v[2] - pending.t_sent) * 1e3 for v in got.values())
        assert core.est is not None
        tick = pending.tick
        xi_true = np.concatenate([np.asarray(tick.x).reshape(-1), np.asarray(tick.u).reshape(-1)])
        return nees(core.est, xi_true), max(age, 0.0)

    def _round_lockstep(
        self, core: HerderCore, tick: Tick, r: int, participants: set[int]
    ) -> tuple[float | None, float]:
        """Lockstep: wait (bounded) for every live neighbour's pair of this round, then fuse — as ``sim`` does."""
        pending = self._start_round(core, tick, r, self.cfg.lockstep_round_timeout_s)
        while not self._round_complete(pending, participants) and self.clock() < pending.deadline:
            g = self.info_sub.recv(0.005)
            if g is not None:
                self._accept_pair(*g)
        return self._finish_round(core, pending, participants)

    def serve(self) -> int:
        """Join, run every tick until the end (or a stop); returns the number of ticks processed."""
        k_ = self.keys
        deadline = self.clock() + self.cfg.join_timeout_s
        with (
            self.bus.subscribe(k_.world_tick) as self.tick_sub,
            self.bus.subscribe(k_.herder_meas(self.i)) as self.meas_sub,
            self.bus.subscribe(k_.herders("info"), capacity=65536) as self.info_sub,
            self.bus.subscribe(k_.ctl_all) as self.ctl_sub,
            self.bus.subscribe_liveliness(k_.alive_herders, history=True) as self.alive_sub,
        ):
            sc = self._fetch_scenario(deadline)
            self.limits = Limits(evaders=sc.M, herders=sc.N)
            if not 0 <= self.i < sc.N:
                raise RunError(f"herder id {self.i} is out of range: the scenario has {sc.N} herders")
            core = HerderCore(sc, self.i)
            _warm_up(sc, self.i, self.cfg.run, self.limits)
            for key in (k_.herder_cmd(self.i), k_.herder_info(self.i), k_.herder_status(self.i)):
                self.bus.prepare(key)
            with self.bus.declare_token(k_.alive_herder(self.i)):
                start = self._wait_start(deadline)
                participants = set(start.herders)
                missing = self.bus.wait_roster(
                    {k_.alive_herder(j) for j in participants} | {k_.alive_world},
                    timeout_s=max(0.1, deadline - self.clock()),
                )
                if missing:
                    raise RunError(f"herder {self.i}: peers missing at the start: {sorted(missing)}")
                self.alive = set(participants)
                return self._loop(sc, core, participants, start.mode == "realtime")

    def _loop(self, sc: Scenario, core: HerderCore, participants: set[int], realtime: bool) -> int:
        K, dt = sc.steps, sc.dt_s
        round_every = 0 if sc.estimation is None else round(sc.estimation.comm_period_s / sc.dt_s)
        next_k, processed, last_tick = 0, 0, self.clock()
        pending: PendingRound | None = None
        if realtime and core.estimating and core.est is not None and K > 0:
            # Step 0's plan follows from the shared initial estimate alone: send it now, ahead of step 0 (the
            # start is scheduled a little ahead), so the first round — the slowest: every herder starts it
            # cold — delays no command.
            est0 = core.est
            rows, _ = self._plan(core, 0, _plan_end(0, K, round_every) + 1, 0.0, dt, (sc.x0(), sc.u0()))
            core.est = est0
            self._publish_plan(core, 0, rows)
            self._planned_to = len(rows) - 1
        while next_k <= K:
            for key, payload in self.ctl_sub.drain():
                msg = self._decode(key, payload, Stop) if key == self.keys.ctl_stop else None
                if isinstance(msg, Stop):
                    return processed
            if pending is not None:  # wake on every pair of the open round; ticks are rare meanwhile
                g = self.info_sub.recv(min(0.005, max(0.0, pending.deadline - self.clock())))
                if g is not None:
                    self._accept_pair(*g)
                got = self.tick_sub.try_recv()
            else:
                got = self.tick_sub.recv(0.05)
            self._drain_side()
            if pending is not None and (
                self._round_complete(pending, participants) or self.clock() >= pending.deadline
            ):
                self._catch_up(core, pending, participants, K, dt, round_every)
                pending = None
            if got is None:
                if pending is None and self.clock() - last_tick > self.cfg.tick_timeout_s:
                    raise RunError(
                        f"herder {self.i}: no tick from the world for {self.cfg.tick_timeout_s:g} s"
                    )
                continue
            tick = self._decode(got[0], got[1], Tick)
            if not isinstance(tick, Tick) or tick.k < next_k:
                continue  # garbage, or a duplicate / stale tick (or one this herder planned ahead)
            last_tick = self.clock()
            if pending is not None:  # a tick while a round is open (the next round's): close it first
                self._catch_up(core, pending, participants, K, dt, round_every)
                pending = None
            for j in range(next_k, tick.k if core.estimating else next_k):
                core.command(j * dt)  # ticks that never arrived (realtime, DROP): predict through them
                core.predict(j * dt)
            k, t = tick.k, tick.t
            truth = (np.asarray(tick.x), np.asarray(tick.u))
            is_round = core.estimating and round_every > 0 and k % round_every == 0
            h = _horizon(k, K, round_every if core.estimating else 0)
            if realtime and is_round:
                # The command of a round tick is already with the world: the last round's plan reached
                # through it (from the prior — the estimate at this tick before fusing — and so through the
                # next stretch). Only the first round commands first. The round is started (own pair out)
                # and finished when the pairs are in (see _catch_up), which sends the plan again from the
                # posterior: the gossip never delays a command.
                first = self._planned_to < k
                if first:
                    udot = core.command(t)
                    self._publish_plan(core, k, [core.own_command(udot)])
                    self._planned_to = k
                pending = self._start_round(core, tick, k // round_every, self.cfg.realtime_round_wait_s)
                if first and h > 1:  # and a plan from the prior, until the round's own plan comes
                    core.predict(t)
                    steps = max(0, _plan_end(k, K, round_every) - k)
                    rows, _ = self._plan(core, k + 1, steps, (k + 1) * dt, dt, truth)
                    self._publish_plan(core, k + 1, rows)
                    self._planned_to = k + len(rows)
            else:
                nees_k, age = None, 0.0
                if is_round:  # lockstep: gather the round's pairs (bounded), fuse, update — then command
                    nees_k, age = self._round_lockstep(core, tick, k // round_every, participants)
                status = (
                    self._status_msg(core, k, nees_k, age, truth)
                    if (not realtime and is_round) or k % 10 == 0 or k == K
                    else None
                )
                rows, _ = self._plan(core, k, h, t, dt, truth)
                self._publish_plan(core, k, rows)
                if status is not None:  # the world records rounds; monitors 10 Hz
                    self.bus.publish(self.keys.herder_status(self.i), status)
            next_k = k + max(h, 1)
            processed += 1
        if pending is not None:  # the last round: its pairs are still coming (bounded by its deadline)
            while not self._round_complete(pending, participants) and self.clock() < pending.deadline:
                g = self.info_sub.recv(min(0.005, max(0.0, pending.deadline - self.clock())))
                if g is not None:
                    self._accept_pair(*g)
            self._catch_up(core, pending, participants, K, dt, round_every)
        self._linger()
        return processed

    def _plan(
        self,
        core: HerderCore,
        k: int,
        h: int,
        t: float,
        dt: float,
        truth: tuple[Array, Array],
        keep_at: int | None = None,
    ) -> tuple[list[Array], EstimateState | None]:
        """Own commands for steps k … k+h-1, each followed by the prediction it implies (as ``sim`` does);
        the estimate ends at step k+h. Without estimation h = 1 and the command is IC on the tick's truth.

        Also returns the estimate as it was at step ``keep_at`` (k <= keep_at <= k+h), if asked."""
        rows, kept = [], None
        for j in range(k, k + h):
            if j == keep_at:
                kept = core.est
            tj = t if j == k else j * dt
            udot = core.command(tj, truth=truth if not core.estimating else None)
            rows.append(core.own_command(udot))
            core.predict(tj)
        if keep_at == k + h:
            kept = core.est
        return rows, kept

    def _catch_up(
        self,
        core: HerderCore,
        pending: PendingRound,
        participants: set[int],
        K: int,
        dt: float,
        round_every: int,
    ) -> None:
        """Realtime: fuse the round of tick k on its own prior, report it, and plan again from the posterior.

        The plan runs from step k (commanded already, from the prior: not sent again) through the next
        round tick k+R and half a round after it (:func:`_reach`): the rows from k+R on follow the prediction
        without the next round's update, exactly the commands a herder would issue if that round's fusion
        came late. The estimate is left at step k+R, the next round's prior."""
        nees_k, age = self._finish_round(core, pending, participants)
        k = pending.tick.k
        truth = (np.asarray(pending.tick.x), np.asarray(pending.tick.u))
        self.bus.publish(self.keys.herder_status(self.i), self._status_msg(core, k, nees_k, age, truth))
        steps = max(0, _plan_end(k, K, round_every) - k + 1)
        rows, prior_next = self._plan(
            core, k, steps, pending.tick.t, dt, truth, keep_at=min(k + round_every, K)
        )
        assert prior_next is not None
        core.est = prior_next
        if len(rows) > 1:
            self._publish_plan(core, k + 1, rows[1:])
            self._planned_to = max(self._planned_to, k + len(rows) - 1)

    def _linger(self, timeout_s: float = 5.0) -> None:
        """After the last tick stay alive (token up) until the world's stop, so it gets every last status."""
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            got = self.ctl_sub.recv(0.05)
            if (
                got is not None
                and got[0] == self.keys.ctl_stop
                and isinstance(self._decode(got[0], got[1], Stop), Stop)
            ):
                return

    def _publish_plan(self, core: HerderCore, k: int, rows: list[Array]) -> None:
        """One command for step k carrying the rows for k+1 … as its plan (nothing when there are no rows)."""
        if rows:
            plan = np.stack(rows[1:]) if len(rows) > 1 else None
            cmd = (
                Command(run=self.cfg.run, k=k, herder=self.i, udot=rows[0])
                if plan is None
                else Command(run=self.cfg.run, k=k, herder=self.i, udot=rows[0], plan=plan)
            )
            self.bus.publish(self.keys.herder_cmd(self.i), cmd.encode())

    def _status_msg(
        self, core: HerderCore, k: int, nees_k: float | None, age: float, truth: tuple[Array, Array]
    ) -> bytes:
        if core.est is not None:
            x_hat, u_hat = core.est.split(core.M)
            trace_p = float(np.trace(core.est.P))
        else:
            x_hat, u_hat = truth
            trace_p = 0.0
        weights = core.last_weights
        lam = np.array(list(weights.values())) if weights else np.zeros(0)
        st = HerderStatus(
            run=self.cfg.run,
            k=k,
            herder=self.i,
            x_hat=x_hat,
            u_hat=u_hat,
            trace_P=trace_p,
            lam=lam,
            neighbours=list(weights.keys()),
            gap=core.stats.gaps[-1] if core.stats.gaps else 0.0,
            solve_ms=core.stats.solve_ms[-1] if core.stats.solve_ms else 0.0,
            rejected=self.rejected,
            nees=nees_k,
            missed_rounds=self.missed_rounds,
            gossip_age_ms=age,
            host=self.host,
        )
        return st.encode()


def _warm_up(sc: Scenario, i: int, run: str, limits: Limits) -> None:
    """Run the code of one round (decode, information pair, fusion, IC, prediction, encode) once on throwaway
    copies before joining, so lazy imports and first-call costs do not make the first realtime round late."""
    core = HerderCore(sc, i)
    x0, u0 = sc.x0(), sc.u0()
    tick = Tick(run=run, k=0, t=0.0, x=x0, u=u0, x_ref=x0, xdot_ref=np.zeros_like(x0))
    decode(tick.encode(), run=run, expect=Tick, limits=limits)
    if core.est is not None:
        other = HerderCore(sc, (i + 1) % sc.N)
        assert other.est is not None  # a different prior, so the fusion runs its general (non-tie) path
        d = other.est.P.shape[0]
        other.est = EstimateState(other.est.xi, other.est.P + np.diag(np.linspace(0.0, 1.0, d)))
        pairs, positions = {}, {}
        for h in (core, other):
            idx = np.array([sc.M + h.i])
            own = h.info_pair(idx, u0[h.i : h.i + 1])
            msg = InfoPair(
                run=run, round=0, herder=h.i, k=0, position=u0[h.i], c=own.c, C=own.C, s=own.s, S=own.S
            )
            got = decode(msg.encode(), run=run, expect=InfoPair, limits=limits)
            pairs[h.i] = CorePair(
                c=np.asarray(got.c), C=np.asarray(got.C), s=np.asarray(got.s), S=np.asarray(got.S)
            )
            positions[h.i] = u0[h.i]
        core.round_update(pairs, positions)
    udot = core.command(0.0, truth=(x0, u0))
    core.predict(0.0)
    cmd = Command(run=run, k=0, herder=i, udot=core.own_command(udot), plan=np.zeros((3, 2)))
    decode(cmd.encode(), run=run, expect=Command, limits=limits)


def _reach(round_every: int) -> int:
    """Realtime: how far past its round tick a herder's plan reaches — through the next round tick and half a
    round beyond it, so a next round whose fusion comes up to half a round late still delays no command."""
    return round_every + max(1, round_every // 2)


def _plan_end(k: int, K: int, round_every: int) -> int:
    """Realtime: the last step a plan made at round tick k commands (never the last tick K, which has none)."""
    return min(k + _reach(round_every), K - 1)


def _horizon(k: int, K: int, round_every: int) -> int:
    """How many steps a herder commands at step k: to the next round tick (or the end) when it estimates
    (``round_every`` > 0: nothing new reaches it before then), else just step k; 0 at the last tick K."""
    if k >= K:
        return 0
    if round_every <= 0:
        return 1
    return min((k // round_every + 1) * round_every, K) - k


def run_agent(config: AgentConfig, bus: Bus, clock: Callable[[], float] = time.monotonic) -> int:
    """Run herder ``config.herder`` of run ``config.run`` over ``bus``; returns the ticks processed."""
    return Agent(config, bus, clock).serve()
