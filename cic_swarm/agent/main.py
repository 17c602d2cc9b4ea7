"""The herder agent: ``run_agent(config, bus, clock)`` (free of argv and of Zenoh).

:class:`Agent` is a reactor (:class:`~cic_swarm.runtime.loop.Process`) around herder i's step logic
(:class:`~cic_swarm.agent.herder.HerderCore`): it reacts to the world's ticks and measurements, the other
herders' information pairs, the control messages and the roster, and to its own deadlines. What it does at
a tick and when a round is over is the mode's :class:`~cic_swarm.runtime.modes.AgentPolicy`; the steps are
here:

1. at a round tick: take its measurement, publish its information pair with its reported position, gather
   the pairs of the live herders of this round (bounded wait), filter by communication radius, fuse the
   round's prior, update;
2. run IC on its own estimate (or on the truth, without estimation) and predict, step by step up to the next
   round tick — nothing new reaches an estimating herder before then — and publish its own commands for all
   those steps in one message (a plan; without estimation, the command of this step only);
3. publish its status (posterior summary, fusion certificate, NEES instrumentation).

The process (:func:`run_agent`) subscribes, fetches the scenario from the world's queryable, declares its
liveliness token and serves its one event stream until the run's stop. A message that fails validation is
counted by the endpoint and never reaches the estimate.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from cic_swarm.agent.herder import HerderCore, TeamCommand
from cic_swarm.core.estimator import EstimateState
from cic_swarm.core.faults import LinkFaults
from cic_swarm.core.kalman import InfoPair
from cic_swarm.core.models import Array
from cic_swarm.errors import DecodeError, RunError
from cic_swarm.runtime.authority import AgentGuard
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.runtime.endpoint import Endpoint, Event, Lost
from cic_swarm.runtime.loop import serve
from cic_swarm.runtime.modes import AgentPolicy, Timing, get_mode
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.bus import Bus, LivelinessEvent
from cic_swarm.transport.messages import (
    INFO_CAPACITY,
    Command,
    HerderStatus,
    Info,
    Limits,
    Measurement,
    Roster,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    decode,
)

log = logging.getLogger("cic_swarm.agent")


@dataclass(frozen=True)
class AgentConfig:
    """Everything a herder process needs; picklable."""

    run: str
    herder: int
    join_timeout_s: float = 60.0  # scenario fetch, start and roster
    tick_timeout_s: float = 10.0  # no tick (nor news of the world's token) this long → the world is gone
    # running: the world's token gone this long (realtime: or no tick), or a live neighbour unheard this long
    # (and DEAF_ROUNDS rounds) → SessionBroken: a fresh session
    reconnect_after_s: float = 5.0
    linger_s: float = 5.0  # after the last tick, wait this long for the world's stop
    timing: Timing = field(default_factory=Timing)
    seed: int | None = None


AWAKE_S = 1.0
"""A running herder wakes at least this often (a deadline of its own), so that ..."""
PAUSE_S = 2.5
"""... one that handled nothing for this long was not running: frozen, or starved of CPU."""
RECONNECTS = 3
"""How many fresh sessions a herder process opens after :class:`SessionBroken` before it gives up."""


class SessionBroken(RunError):
    """A running herder's session looks like one Zenoh will not mend: the process entry (`cic-swarm agent`)
    opens a fresh session and joins again — as a restarted herder does."""


class WorldUnreachable(SessionBroken):
    """A running herder has not seen the world's token for :attr:`AgentConfig.reconnect_after_s` — or, in
    realtime, where ticks come every dt, no tick for that long (a thawed process's session, seen about once in
    ten realtime freezes: it heard nothing of the world again, with or without its token going)."""


class PeersUnheard(SessionBroken):
    """A running lockstep herder has heard no pair of a neighbour the world lists as live for
    :data:`DEAF_ROUNDS` rounds in a row and :attr:`AgentConfig.reconnect_after_s` (a pair that came late, or
    that the simulated network lost, counts as heard): its session no longer gets that herder's samples,
    though the world does (seen after a link cut between two hosts: a herder's session heard two far herders
    no more, while theirs heard it — and waited 2 s for them in every round). Lockstep only: there the world
    drops a herder silent for its 3 s command wait, so a listed neighbour is one the world hears; a realtime
    world keeps a frozen herder listed until its token's lease runs out (which a Zenoh configuration may make
    long), and a deaf link costs a realtime round only those pairs, never time."""


DEAF_ROUNDS = 3
"""See :class:`PeersUnheard`."""

_NO_WEIGHTS: Final = np.zeros(0)
"""The fusion weights of a herder that has not fused (shared: made read-only below)."""
_NO_WEIGHTS.setflags(write=False)


@dataclass
class PendingRound:
    """A communication round opened at its tick: its prior, then its own pair, while the others' come in."""

    r: int
    tick: Tick
    prior: EstimateState
    wait_s: float
    deadline: float  # for the measurement, then (once the own pair is out) for the neighbours' pairs
    own: InfoPair | None = None
    position: Array | None = None
    t_sent: float = 0.0
    t_open: float = 0.0  # when the round's tick came


Received = tuple[InfoPair, Array, float]  # a neighbour's pair, its reported position, its arrival time


class Agent:
    """Herder i of a run, as a reactor (see the module docstring)."""

    def __init__(
        self, config: AgentConfig, scenario: Scenario, endpoint: Endpoint, *, core: HerderCore | None = None
    ) -> None:
        if not 0 <= config.herder < scenario.N:
            raise RunError(
                f"herder id {config.herder} is out of range: the scenario has {scenario.N} herders"
            )
        self.cfg = config
        self.sc = scenario
        self.ep = endpoint
        self.clock = endpoint.clock
        self.keys = endpoint.keys
        self.i = config.herder
        self.core = core if core is not None else HerderCore(scenario, self.i)
        self.K, self.dt = scenario.steps, scenario.dt_s
        self.round_every = (
            0 if scenario.estimation is None else round(scenario.estimation.comm_period_s / self.dt)
        )
        self._every = self.round_every if self.core.estimating else 0  # rounds of this herder's own estimate
        endpoint.limits = Limits(evaders=scenario.M, herders=scenario.N)
        self._info_key = self.keys.herder_info(self.i)
        self._cmd_key = self.keys.herder_cmd(self.i)
        self._status_key = self.keys.herder_status(self.i)
        endpoint.ignore(self._info_key)  # the own pair comes back (Zenoh delivers locally)
        faults = LinkFaults(scenario.seed, scenario.network, scenario.faults, self.dt)
        endpoint.inject_faults(faults, self.i, ("info", "meas"))
        self.host = socket.gethostname()[:64]
        self.state = "starting"  # → running → lingering → done (stop())
        self.done = False  # (state "done": an attribute, read for every message)
        self.policy: AgentPolicy | None = None
        self.participants: set[int] = set()
        self.alive: set[int] = set()
        self.world_alive = False
        self.world_live: set[int] | None = None  # the world's roster (None: none heard yet — everyone)
        self.rejoined_at: int | None = None  # the tick this herder joined a running run at (a restart)
        self.start_t0 = 0.0  # the start's wall-clock time (realtime: when step 0 was due)
        self.skipped_ticks = 0  # stale ticks skipped (realtime: this herder fell behind)
        self.meas: dict[int, Measurement | None] = {}  # round tick → its measurement (None: lost on the way)
        self.pairs: dict[int, dict[int, Received]] = {}  # round → herder → pair
        self.lost_pairs: dict[int, set[int]] = {}  # round → herders whose pair the fault layer lost
        self.pending: PendingRound | None = None
        self.early: list[Tick] = []  # ticks that came before this herder saw the whole roster
        self.next_k = 0
        self.processed = 0
        self.planned_to = -1  # the last step the commands sent so far cover
        self.missed_rounds = 0
        self._closed: PendingRound | None = None  # the round finish_round took last
        self._deadline = self.clock.now() + config.join_timeout_s
        self._last_tick = self.clock.now()
        self._world_gone_at: float | None = None  # running: when the world's token went (None: it is there)
        self._active = self.clock.now()  # when this process last handled anything (see _woke)
        self._heard: set[int] = set()  # herders a pair of whose came since the last fusion (PeersUnheard)
        self._unheard: dict[int, tuple[float, int]] = {}  # herder → (since when, rounds) without its pair
        self._last_close = self.clock.now()  # when the last round was fused
        self._deaf: list[int] = []  # the neighbours the last round found unheard too long
        self._reactions = self._reaction_table()
        endpoint.add_check(AgentGuard(self))  # ticks, stops, pairs the world or a neighbour cannot have sent

    def _reaction_table(self) -> dict[type, Callable[[Any], None]]:
        """A message's reaction, by its type."""
        return {
            Tick: self._on_tick,
            Measurement: self._on_measurement,
            Info: self._on_info,
            Roster: self._on_roster,
            Start: self._on_start,
            Stop: self._on_stop,
        }

    # -- the reactor ------------------------------------------------------------------------------------
    def stop(self) -> None:
        """The process is over: it handles nothing more (the world's stop, the end of its linger, or — in a
        virtual run — a scenario's kill)."""
        self.state = "done"
        self.done = True

    def handle(self, event: Event) -> None:
        now = self.clock.now()
        if now - self._active > PAUSE_S:
            self._woke(now)
        self._active = now
        if type(event) is tuple:
            react = self._reactions.get(type(event[1]))
            if react is not None:
                react(event[1])
        elif isinstance(event, LivelinessEvent):
            self._on_alive(event)
            return
        elif isinstance(event, Lost):
            self._on_lost(event)
            return
        if self.pending is not None:
            self._pump_round()

    def _on_measurement(self, msg: Measurement) -> None:
        if msg.herder == self.i:
            self.meas[msg.k] = msg

    def _on_info(self, msg: Info) -> None:
        now = self.clock.now()
        self.pairs.setdefault(msg.round, {})[msg.herder] = (msg.pair, np.asarray(msg.position), now)
        self._heard.add(msg.herder)

    def _on_roster(self, msg: Roster) -> None:
        self.world_live = set(msg.live)

    def _on_stop(self, msg: Stop) -> None:
        self.stop()

    def _on_lost(self, lost: Lost) -> None:
        """A message the (simulated) network lost: the round stops waiting for it."""
        msg = lost.msg
        if isinstance(msg, Info):
            self.lost_pairs.setdefault(msg.round, set()).add(msg.herder)
            self._heard.add(msg.herder)  # (it reached this session: the link works)
        elif isinstance(msg, Measurement) and msg.herder == self.i:
            self.meas.setdefault(msg.k, None)
        self._pump_round()

    def deadline(self) -> float | None:
        if self.state == "running":
            tick_due = self._last_tick + self.cfg.tick_timeout_s
            if (gone := self._world_gone()) is not None:
                tick_due = min(tick_due, gone + self.cfg.reconnect_after_s)
            tick_due = min(tick_due, self._active + AWAKE_S)  # (a wake-up a second: see _woke)
            return tick_due if self.pending is None else min(tick_due, self.pending.deadline)
        return None if self.state == "done" else self._deadline

    def _woke(self, now: float) -> None:
        """A process that did not run for :data:`PAUSE_S` (frozen, or starved of CPU) counts the world's silence
        from now: what it did not hear while it was not running says nothing about its session yet."""
        if now - self._active > PAUSE_S and self.state == "running":
            log.warning("herder %d: did not run for %.1f s", self.i, now - self._active)
            self._last_tick = max(self._last_tick, now)
            self._unheard.clear()  # (nor what it did not hear from its neighbours)
        self._active = now

    def on_time(self, now: float) -> None:
        self._woke(now)
        if self.state == "starting":
            if self.policy is None:
                raise RunError(f"herder {self.i}: no start within {self.cfg.join_timeout_s:g} s")
            missing = [f"herder/{j}" for j in sorted(self.participants - self.alive)]
            raise RunError(
                f"herder {self.i}: peers missing at the start: {missing + ([] if self.world_alive else ['world'])}"
            )
        if self.state == "lingering":
            self.stop()
        elif self.pending is not None and now >= self.pending.deadline:
            self._pump_round()
        elif (gone := self._world_gone()) is not None and now >= gone + self.cfg.reconnect_after_s:
            what = "token has been gone" if self._world_gone_at is not None else "ticks have stopped"
            raise WorldUnreachable(
                f"herder {self.i}: the world's {what} for {self.cfg.reconnect_after_s:g} s"
            )
        elif now >= self._last_tick + self.cfg.tick_timeout_s:
            raise RunError(f"herder {self.i}: no tick from the world for {self.cfg.tick_timeout_s:g} s")

    def _world_gone(self) -> float | None:
        """Since when the world seems gone to a running herder: its token went, or (realtime) its last tick."""
        if self._world_gone_at is not None:
            return self._world_gone_at
        return self._last_tick if self.policy is not None and self.policy.periodic else None

    # -- joining ----------------------------------------------------------------------------------------
    def _on_start(self, start: Start) -> None:
        if self.policy is not None:
            return
        self.participants = set(start.herders)
        self.start_t0 = start.t0
        self.policy = get_mode(start.mode).agent(self.cfg.timing)
        log.info("herder %d: start (%s) with herders %s", self.i, start.mode, sorted(self.participants))
        self._check_roster()

    def _on_alive(self, ev: LivelinessEvent) -> None:
        j = self.keys.parse_alive_key(ev.key)
        if j is None:
            self.world_alive = ev.alive
            if self.state == "running":
                # news of the link: the tick timeout counts from here, so a thawed herder whose session the
                # router closed (its lease ran out) has a whole timeout to connect again
                self._last_tick = self.clock.now()
                self._world_gone_at = None if ev.alive else self.clock.now()
                log.warning("herder %d: the world's token %s", self.i, "is back" if ev.alive else "is gone")
        elif ev.alive:
            self.alive.add(j)
        else:
            self.alive.discard(j)
        self._check_roster()
        self._pump_round()  # a neighbour that left is no longer waited for

    def _check_roster(self) -> None:
        if self.state != "starting" or self.policy is None:
            return
        if self.world_live is not None and self.i not in self.world_live:  # a run under way without it
            if self.world_alive and self.early:  # (a restart): it joins at the newest tick
                tick, self.early = self.early[-1], []
                self._rejoin(tick)
                self._on_tick(tick)
            return
        if not (self.participants <= self.alive and self.world_alive):
            return
        self.state = "running"
        log.info("herder %d: running (every participant and the world are alive)", self.i)
        self._last_tick = self.clock.now()
        self.policy.begin(self)
        early, self.early = self.early, []
        for tick in early:
            self._on_tick(tick)

    # -- ticks ------------------------------------------------------------------------------------------
    def _on_tick(self, tick: Tick) -> None:
        if self.state == "starting":
            self.early.append(tick)
            self._check_roster()
            return
        if self.state != "running" or tick.k < self.next_k:
            return  # a duplicate or stale tick (or one this herder planned ahead)
        assert self.policy is not None
        if self.policy.stale(self, tick):
            self.skipped_ticks += 1  # a newer one is behind it: catch up to now, not replay every step
            return
        self._last_tick = self._active  # (now: every event sets it)
        if self.pending is not None:  # a tick while a round is open (the next round's): close it first
            self._close_round()
        if tick.k > self.next_k:  # ticks that never arrived (realtime, DROP)
            self.core.predict_through(self.next_k, tick.k)
        self.next_k = tick.k + (1 if self._every == 0 else max(self.horizon(tick.k), 1))  # (1: every tick)
        self.processed += 1
        self.policy.on_tick(self, tick)
        if self.next_k > self.K:
            self._maybe_linger()

    def _rejoin(self, tick: Tick) -> None:
        """Join a running run at ``tick``: from a wide prior (the estimate it would have had is lost), with
        nothing planned; the world takes this herder back at its first command."""
        log.warning("herder %d: joining the run under way at step %d (t = %.2f s)", self.i, tick.k, tick.t)
        assert self.policy is not None
        self.state = "running"
        self.rejoined_at = tick.k
        self.next_k = tick.k
        self.core.rejoin()
        self._last_tick = self.clock.now()

    def _maybe_linger(self) -> None:
        """After the last tick, stay alive (token up) until the world's stop, so it gets every last status."""
        if self.state == "running" and self.next_k > self.K and self.pending is None:
            self.state = "lingering"
            self._deadline = self.clock.now() + self.cfg.linger_s

    # -- the step logic the mode sequences (runtime.modes.HerderSteps) -------------------------------------
    def estimating(self) -> bool:
        return self._every > 0

    def is_round(self, k: int) -> bool:
        return self._every > 0 and k % self._every == 0

    def wall(self) -> float:
        return self.clock.wall()

    def horizon(self, k: int) -> int:
        if self._every == 0:  # (perfect information: every step on its own tick)
            return 1 if k < self.K else 0
        return horizon(k, self.K, self._every)

    def open_round(self, tick: Tick, wait_s: float) -> None:
        """Open round k/R at tick k on the prior now; its own pair goes out once the measurement is in."""
        prior = self.core.snapshot()
        assert prior is not None
        r = tick.k // self.round_every
        now = self.clock.now()
        self.pending = PendingRound(r, tick, prior, wait_s, now + wait_s, t_open=now)

    def _pump_round(self) -> None:
        """Move the open round on: send the own pair (measurement in, or its wait over), then, with every
        live participant's pair in (or the wait over), hand it to the mode."""
        p = self.pending
        if p is None or self.state != "running":
            return
        if p.own is None:
            measured = self.world_live is None or self.i in self.world_live  # the world measures its roster
            if measured and p.tick.k not in self.meas and self.clock.now() < p.deadline:
                return
            self._send_own_pair(p)
        if self._round_complete(p) or self.clock.now() >= p.deadline:
            self._close_round()

    def _close_round(self) -> None:
        p = self.pending
        assert p is not None and self.policy is not None
        if p.own is None:
            self._send_own_pair(p)
        self.policy.on_round_ready(self, p.tick)
        if self._deaf:  # (after the round's commands are out)
            raise PeersUnheard(
                f"herder {self.i}: no pair of herders {self._deaf} for {DEAF_ROUNDS}+ rounds and "
                f"{self.cfg.reconnect_after_s:g}+ s, though the world lists them live"
            )
        self._maybe_linger()

    def _send_own_pair(self, p: PendingRound) -> None:
        m = self.meas.pop(p.tick.k, None)
        idx = np.asarray(m.indices, dtype=np.int64) if m is not None else np.zeros(0, dtype=np.int64)
        z = np.asarray(m.z) if m is not None else np.zeros((0, 2))
        p.own = self.core.info_pair(idx, z, prior=p.prior)
        p.position = self.core.reported_position(prior=p.prior)
        msg = Info.trusted(
            run=self.cfg.run, round=p.r, herder=self.i, k=p.tick.k, position=p.position, pair=p.own
        )
        self.ep.publish(self._info_key, msg)
        p.t_sent = self.clock.now()
        p.deadline = p.t_sent + p.wait_s

    def _wanted(self) -> set[int]:
        """Whose pairs a round is for: the other participants alive and on the world's roster."""
        wanted = self.participants & self.alive
        if self.world_live is not None:
            wanted &= self.world_live
        wanted.discard(self.i)  # (a fresh set: changed in place)
        return wanted

    def _expected(self, r: int) -> set[int]:
        """Whose pairs round r waits for: :meth:`_wanted` but for those the fault layer lost."""
        return self._wanted() - self.lost_pairs.get(r, set())

    def _forget_before(self, r: int, k: int) -> None:
        """Drop what is left of rounds before r (stale pairs are never fused) and measurements before k."""
        for old in [q for q in self.pairs if q < r]:
            del self.pairs[old]
        for old in [q for q in self.lost_pairs if q < r]:
            del self.lost_pairs[old]
        for old in [q for q in self.meas if q < k]:
            del self.meas[old]

    def _round_complete(self, p: PendingRound) -> bool:
        return self._expected(p.r) <= self.pairs.get(p.r, {}).keys()

    def finish_round(self) -> tuple[int, float | None, float]:
        """Fuse what arrived for the open round on its prior (eq. 10); returns (round, NEES, gossip age ms)."""
        p = self.pending
        assert p is not None and p.own is not None and p.position is not None
        self.pending = None
        self._closed = p
        got = self.pairs.pop(p.r, {})
        lost = self.lost_pairs.pop(p.r, set())
        self._forget_before(p.r, p.tick.k)
        lacking = sorted(self._wanted() - set(got))
        self._count_unheard(set(got))
        if lacking:
            self.missed_rounds += 1
            if set(lacking) - lost:  # not only pairs the simulated network lost (those are counted there)
                log.warning(
                    "herder %d: round %d fused without the pairs of herders %s (%.1f ms after its own)",
                    self.i,
                    p.r,
                    lacking,
                    (self.clock.now() - p.t_sent) * 1e3,
                )
        got[self.i] = (p.own, p.position, p.t_sent)  # whatever else claimed this id
        pairs = {j: v[0] for j, v in got.items() if j in self.participants or j == self.i}
        positions = {j: v[1] for j, v in got.items() if j in pairs}
        self.core.fuse(p.prior, pairs, positions)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("herder %d: round %d fused the pairs of %s", self.i, p.r, sorted(pairs))
        age = max(max((v[2] - p.t_sent) * 1e3 for v in got.values()), 0.0)
        assert self.core.est is not None
        return p.r, self.core.core.nees(self.core.est, np.asarray(p.tick.x), np.asarray(p.tick.u)), float(age)

    def _count_unheard(self, got: set[int]) -> None:
        """At a round's fusion: the rounds each wanted neighbour has gone unheard — no pair of its in the round
        nor since the last round was fused (a late one counts) — and those gone unheard too long
        (:class:`PeersUnheard`)."""
        now, last = self.clock.now(), self._last_close
        heard, self._heard = self._heard | got, set()
        self._last_close = now
        if self.policy is None or self.policy.periodic:  # realtime: see PeersUnheard
            return
        wanted = self._wanted()
        for j in [j for j in self._unheard if j not in wanted]:
            del self._unheard[j]
        for j in wanted:
            if j in heard:
                self._unheard.pop(j, None)
            else:
                since, n = self._unheard.get(j, (last, 0))
                self._unheard[j] = (since, n + 1)
        self._deaf = sorted(
            j
            for j, (since, n) in self._unheard.items()
            if n >= DEAF_ROUNDS and now - since >= self.cfg.reconnect_after_s
        )

    def command_stretch(self, tick: Tick, *, fused: tuple[float | None, float] | None = None) -> None:
        """Command (and predict) from tick k to the next round tick and publish it as one plan; publish the
        status after a round (``fused`` = its NEES and gossip age) and every 10th tick."""
        k = tick.k
        truth = (tick.x, tick.u)  # (arrays: a message's arrays are)
        status = None
        if fused is not None or k % 10 == 0 or k == self.K:
            nees_k, age = fused if fused is not None else (None, 0.0)
            status = self._status(k, nees_k, age, truth)
        steps = (1 if k < self.K else 0) if self._every == 0 else self.horizon(k)  # (horizon(k), inline)
        rows, _ = self.core.plan(k, steps, tick.t, truth)
        if len(rows) == 1:  # (_publish_plan of one row)
            self.ep.publish(
                self._cmd_key, Command.trusted(run=self.cfg.run, k=k, herder=self.i, udot=rows[0])
            )
        else:
            self._publish_plan(k, rows)
        if status is not None:  # the world records rounds; monitors 10 Hz
            self.ep.publish(self._status_key, status)

    def command_first(self, tick: Tick) -> None:
        """Realtime, a round tick no plan covers: command step k from the prior at once."""
        udot = self.core.command(tick.t)
        self._publish_plan(tick.k, [self.core.own_command(udot)])
        self.planned_to = max(self.planned_to, tick.k)

    def plan_from_prior(self, tick: Tick, end: int) -> None:
        """Realtime, after :meth:`command_first`: plan steps k+1 … ``end`` from the prior."""
        k = tick.k
        self.core.predict(tick.t)
        rows, _ = self.core.plan(k + 1, max(0, end - k), (k + 1) * self.dt)
        self._publish_plan(k + 1, rows)
        self.planned_to = max(self.planned_to, k + len(rows))

    def plan_ahead_of_start(self, steps: int) -> None:
        """Realtime, before step 0: the plan of steps 0 … from the shared initial estimate alone."""
        before = self.core.snapshot()
        rows, _ = self.core.plan(0, steps, 0.0)
        self.core.restore(before)
        self._publish_plan(0, rows)
        self.planned_to = len(rows) - 1

    def replan_after_round(self, tick: Tick, end: int, nees_k: float | None, age: float) -> None:
        """Realtime: report the fused round of tick k and plan again from its posterior.

        The plan runs from step k (commanded already, from the prior: not sent again) through ``end``: the
        rows from the next round tick on follow the prediction without that round's update — exactly the
        commands the herder would issue if its fusion came late. The estimate is left at the next round
        tick, its prior."""
        k = tick.k
        truth = (np.asarray(tick.x), np.asarray(tick.u))
        self.ep.publish(self._status_key, self._status(k, nees_k, age, truth))
        steps = max(0, end - k + 1)
        rows, prior_next = self.core.plan(k, steps, tick.t, keep_at=min(k + self.round_every, self.K))
        self.core.restore(prior_next)
        # Rows for steps the world has closed meanwhile are of no use: send from the step before the one the
        # herder's own clock says is open (the world and the herder count steps at the same rate).
        elapsed = int((self.clock.now() - self._closed.t_open) / self.dt) if self._closed else 0
        first = max(1, elapsed)
        if len(rows) > first:
            self._publish_plan(k + first, rows[first:])
            self.planned_to = max(self.planned_to, k + len(rows) - 1)

    def _publish_plan(self, k: int, rows: Array | list[Array]) -> None:
        """One command for step k carrying the rows for k+1 … as its plan (nothing when there are no rows);
        ``rows`` (steps, 2), or a list of (2,) rows."""
        if len(rows) == 0:
            return
        if len(rows) == 1:
            cmd = Command.trusted(run=self.cfg.run, k=k, herder=self.i, udot=rows[0])
        else:
            rows = np.asarray(rows)  # (a stacked plan: its rows are views, never written)
            cmd = Command.trusted(run=self.cfg.run, k=k, herder=self.i, udot=rows[0], plan=rows[1:])
        self.ep.publish(self._cmd_key, cmd)

    def _status(self, k: int, nees_k: float | None, age: float, truth: tuple[Array, Array]) -> HerderStatus:
        core = self.core
        if core.est is not None:
            x_hat, u_hat = core.est.split(core.M)
            trace_p = float(core.est.P.trace())
        else:
            x_hat, u_hat = truth
            trace_p = 0.0
        weights = core.last_weights
        last = core.last_fusion
        return HerderStatus.trusted(
            run=self.cfg.run,
            k=k,
            herder=self.i,
            x_hat=x_hat,
            u_hat=u_hat,
            trace_P=trace_p,
            lam=np.array(list(weights.values()), dtype=np.float64) if weights else _NO_WEIGHTS,
            neighbours=tuple(weights.keys()),
            gap=float(last.gap) if last else 0.0,
            solve_ms=float(last.solve_ms) if last else 0.0,
            rejected=self.ep.rejected_total,
            nees=nees_k,
            missed_rounds=self.missed_rounds,
            gossip_age_ms=age,
            host=self.host,
        )


def horizon(k: int, K: int, round_every: int) -> int:
    """How many steps a herder commands at step k: to the next round tick (or the end) when it estimates
    (``round_every`` > 0: nothing new reaches it before then), else just step k; 0 at the last tick K."""
    if k >= K:
        return 0
    if round_every <= 0:
        return 1
    return min((k // round_every + 1) * round_every, K) - k


def subscribe(endpoint: Endpoint, i: int) -> None:
    """A herder's subscriptions (all into its one event stream)."""
    k = endpoint.keys
    endpoint.subscribe(k.world_tick, Tick, tag="tick")
    endpoint.subscribe(k.world_roster, Roster, tag="roster")
    endpoint.subscribe(k.herder_meas(i), Measurement, tag="meas")
    endpoint.subscribe(k.herders("info"), Info, capacity=INFO_CAPACITY, tag="info")
    endpoint.subscribe(k.ctl_all, Start, Stop, tag="ctl")
    endpoint.subscribe_liveliness(k.alive_all, history=True)


def fetch_scenario(endpoint: Endpoint, config: AgentConfig, deadline: float) -> Scenario:
    """Ask the world's queryable for the scenario until it answers (bounded by ``deadline``)."""
    clock, key = endpoint.clock, endpoint.keys.world_scenario
    while clock.now() < deadline:
        raw = endpoint.bus.get(key, timeout_s=min(2.0, max(0.1, deadline - clock.now())))
        if raw is not None:
            try:
                doc = decode(raw, run=config.run, expect=ScenarioDoc)
                return loads_scenario(doc.toml, f"run {config.run} scenario", seed=config.seed)
            except DecodeError as e:
                endpoint.rejected[e.reason] += 1
                log.warning("herder %d: bad scenario reply: %s", config.herder, e)
        clock.sleep_until(clock.now() + 0.05)
    raise RunError(f"herder {config.herder}: no world answered {key} within {config.join_timeout_s:g} s")


def warm_up(sc: Scenario, i: int, run: str) -> None:
    """Run the code of one round (decode, information pair, fusion, IC, prediction, encode) once on
    throwaway copies before joining, so lazy imports and first-call costs do not make the first realtime
    round late."""
    limits = Limits(evaders=sc.M, herders=sc.N)
    core = HerderCore(sc, i)
    x0, u0 = sc.x0(), sc.u0()
    tick = Tick(run=run, k=0, t=0.0, x=x0, u=u0, x_ref=x0, xdot_ref=np.zeros_like(x0))
    decode(tick.encode(), run=run, expect=Tick, limits=limits)
    if core.est is not None:
        other = HerderCore(sc, (i + 1) % sc.N)
        assert other.est is not None  # a different prior, so the fusion runs its general (non-tie) path
        d = other.est.P.shape[0]
        other.restore(EstimateState(other.est.xi, other.est.P + np.diag(np.linspace(0.0, 1.0, d))))
        pairs, positions = {}, {}
        for h in (core, other):
            own = h.info_pair(np.array([sc.M + h.i]), u0[h.i : h.i + 1])
            msg = Info(run=run, round=0, herder=h.i, k=0, position=u0[h.i], pair=own)
            pairs[h.i] = decode(msg.encode(), run=run, expect=Info, limits=limits).pair
            positions[h.i] = u0[h.i]
        core.round_update(pairs, positions)
    steps = 1 if sc.estimation is None else round(sc.estimation.comm_period_s / sc.dt_s)
    rows, _ = core.plan(0, steps, 0.0, truth=(x0, u0))  # the run's path (one stretch call, or step by step)
    cmd = Command(run=run, k=0, herder=i, udot=np.asarray(rows[0]), plan=np.zeros((3, 2)))
    decode(cmd.encode(), run=run, expect=Command, limits=limits)


def run_agent(config: AgentConfig, bus: Bus, clock: Clock | None = None) -> int:
    """Run herder ``config.herder`` of run ``config.run`` over ``bus``; returns the ticks processed."""
    clock = clock if clock is not None else WallClock()
    with Endpoint(bus, config.run, clock) as ep:
        subscribe(ep, config.herder)  # before the token: whoever sees the token can reach the subscriptions
        deadline = clock.now() + config.join_timeout_s
        sc = fetch_scenario(ep, config, deadline)
        log.info("herder %d: scenario %s from the world (%d × %d)", config.herder, sc.name, sc.N, sc.M)
        agent = Agent(config, sc, ep)
        warm_up(sc, config.herder, config.run)
        k = ep.keys
        for key in (k.herder_cmd(agent.i), k.herder_info(agent.i), k.herder_status(agent.i)):
            bus.prepare(key)
        agent._deadline = deadline
        with bus.declare_token(k.alive_herder(agent.i)):
            log.info("herder %d: joined run %s", agent.i, config.run)
            serve(agent, ep, clock)
        log.info("herder %d: done, %d ticks processed", agent.i, agent.processed)
        return agent.processed


__all__ = [
    "DEAF_ROUNDS",
    "RECONNECTS",
    "Agent",
    "AgentConfig",
    "PeersUnheard",
    "PendingRound",
    "SessionBroken",
    "TeamCommand",
    "WorldUnreachable",
    "horizon",
    "run_agent",
]
