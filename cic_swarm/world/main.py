"""The world process: ground truth, sensors, the scenario queryable and the verdict (runtime.md §1, §4).

:class:`World` is a reactor (:class:`~cic_swarm.runtime.loop.Process`): it reacts to the herders' commands
and statuses, the control messages and the roster, and to its own deadlines; when it publishes a tick and
when it integrates is the mode's :class:`~cic_swarm.runtime.modes.WorldPolicy`. The same object runs in a
world process (:func:`run_world`, over Zenoh, on the wall clock) and inside ``cic-swarm sim`` (on a virtual
clock, over the in-memory network) — one world step, one message count, one summary.

Per step k the world records the truth; unless every live herder's command for k is already in (a
``Command`` carries a plan of the steps after its own), it publishes ``Tick`` (and, at round ticks, every
live herder's ``Measurement``); it integrates with every live herder's command (a missing one reuses the
last; lost herders stand still). It does not subscribe to the information pairs: it counts them from the
round statuses (:meth:`World._count_pair`).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cic_swarm.core.estimator import stack
from cic_swarm.core.faults import FAMILIES, WORLD, LinkFaults
from cic_swarm.core.fusion import support
from cic_swarm.core.models import Array
from cic_swarm.errors import RunError
from cic_swarm.metrics import (
    EstimationRecorder,
    FusionRecord,
    Recorder,
    fusion_summary,
    summarize,
    write_outputs,
)
from cic_swarm.runtime.authority import WorldGuard
from cic_swarm.runtime.clock import Clock, Stopwatch, WallClock, stopwatch
from cic_swarm.runtime.endpoint import Endpoint, Event, Lost
from cic_swarm.runtime.loop import serve
from cic_swarm.runtime.modes import Timing, WorldPolicy, get_mode
from cic_swarm.scenario import EstimationSpec, Scenario, loads_scenario
from cic_swarm.transport.bus import Bus, LivelinessEvent
from cic_swarm.transport.messages import (
    INFO_CAPACITY,
    Command,
    HerderStatus,
    Info,
    Limits,
    Measurement,
    Message,
    Roster,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    WorldStatus,
)
from cic_swarm.world.plant import Plant

log = logging.getLogger("cic_swarm.world")

TRUTH_EVERY_S = 0.1
"""How often the world publishes the truth on ``world/truth`` (simulated seconds; 10 Hz, like the rounds)."""

_FROM_HERDERS: frozenset[type] = frozenset({Command, HerderStatus})
"""The messages a herder sends the world: any of them shows it is alive (see ``lose_silent``)."""
REJOIN_WAIT_S = 30.0
"""lockstep: how long the world waits, at a scenario's restart (or the end of its freeze), for that herder's
first command (a new process starts, imports, fetches the scenario; a thawed one catches up): so that the run
goes on as ``sim`` does, with it back from the same step."""

START_ROSTER_GRACE_S = 5.0
"""After a start, how long the world waits for the liveliness of the herders it names (whoever sent the start
saw them; this world's session may learn of them a moment later)."""

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world process needs; picklable (it crosses a spawn boundary)."""

    run: str
    scenario_toml: str
    scenario_source: str = "<scenario>"
    seed: int | None = None
    out_dir: str | None = None
    autostart: bool = False  # start by itself once every herder is alive (no `up` to send ctl/start)
    mode: str = "lockstep"  # used with autostart
    start_timeout_s: float = 60.0
    timing: Timing = field(default_factory=Timing)
    status_every_s: float = 0.25

    def scenario(self) -> Scenario:
        return loads_scenario(self.scenario_toml, self.scenario_source, seed=self.seed)


@dataclass
class Counters:
    messages: int = 0
    missed_commands: int = 0
    late_commands: int = 0
    skipped_ticks: int = 0
    lateness_ms: list[float] = field(default_factory=list)
    tick_lateness_ms: list[float] = field(default_factory=list)
    gossip_age_ms: list[float] = field(default_factory=list)
    faults: collections.Counter[str] = field(default_factory=collections.Counter)
    """What the fault layer did, by ``family.what`` — every receiver's, counted here with the same fate
    function (the world hears every pair and sends every measurement)."""


class World:
    """The world's step logic and its reactions (the math is in Plant, the metrics in the recorders)."""

    def __init__(
        self,
        config: WorldConfig,
        scenario: Scenario,
        endpoint: Endpoint,
        *,
        stopwatch: Stopwatch = stopwatch,
        progress: Progress | None = None,
    ) -> None:
        self.cfg = config
        self.sc = scenario
        self.ep = endpoint
        self.clock = endpoint.clock
        self.keys = endpoint.keys
        self.stopwatch = stopwatch
        self.progress = progress
        self.K, self.dt = scenario.steps, scenario.dt_s
        self.limits = Limits(evaders=scenario.M, herders=scenario.N)
        endpoint.limits = self.limits
        self.plant = Plant(scenario)
        self._init_steps(scenario)
        self._init_faults(scenario, endpoint)
        self.step_hook: Callable[[World], None] | None = None
        """Called after every integrated step (``sim`` schedules its process faults with it)."""
        self._reactions = self._reaction_table()
        self.rec = Recorder(scenario)
        self.erec = EstimationRecorder(scenario, self.plant.round_every) if scenario.estimation else None
        self.count = Counters()
        self.alive: set[int] = set()
        self.live: set[int] = set()  # herders taking part (started and not lost)
        self.awaited: set[int] = set()  # herders restarted or thawed by the scenario, awaited back
        self.last_cmd: dict[int, Array] = {}
        self.plans: dict[int, dict[int, Array | None]] = {}  # herder → step → u̇ (None: lost on the way)
        self.events: list[dict[str, Any]] = []
        self.fusion: list[FusionRecord] = []
        self.agent_rejected: dict[int, int] = {}
        self.agent_missed_rounds: dict[int, int] = {}
        self.round_statuses: dict[int, dict[int, HerderStatus]] = {}
        self.host = socket.gethostname()[:64]
        self.mode = ""
        self.policy: WorldPolicy | None = None
        self.summary: dict[str, Any] | None = None
        self.done = False  # the run is over, its verdict in summary (an attribute: read for every message)
        self._start: Start | None = None
        self._start_deadline = self.clock.now() + config.start_timeout_s
        self._next_status = self.clock.now()
        self._t0 = 0.0
        self._progress_every = max(1, self.K // 100)
        self._truth_every = max(1, round(TRUTH_EVERY_S / self.dt))
        self._truth_key = self.keys.world_truth
        # a 'done' stop it did not send, commands for steps no plan reaches (plus 1 s of its own lateness)
        reach = 2 * max(self.plant.round_every, 1) + 2 + math.ceil(1.0 / self.dt)
        endpoint.add_check(WorldGuard(self, reach))

    def _init_steps(self, scenario: Scenario) -> None:
        """The state of the open step (what each message of a step reads)."""
        self.k = self.plant.k  # the open step (the plant's, kept here as it moves: read for every message)
        self._still = (np.zeros(2),) * scenario.N  # every herder's u̇ until its command says otherwise
        self._responded: set[int] = set()  # herders whose command came since the last tick
        self._heard: set[int] = set()  # herders a command or a status came from since then
        self._last_msg: dict[int, Command] = {}  # each herder's last command (a duplicate is the same object)
        self._tick_sent = 0.0
        self._tick_now: Tick | None = None
        self._refs: tuple[int, Array, Array] | None = None  # step k's references, as recorded (record_truth)
        self._lacking: int | None = None  # a live herder complete() last found without a command

    def _init_faults(self, scenario: Scenario, endpoint: Endpoint) -> None:
        """The scenario's fault model: the world's own fault layer (commands; the pairs' fates it counts from
        the statuses), the times it sends a status at (whoever does the process faults acts on it at once),
        and the restarts and thaws it awaits back in lockstep."""
        self.link_faults = LinkFaults(scenario.seed, scenario.network, scenario.faults, scenario.dt_s)
        endpoint.inject_faults(self.link_faults, WORLD, ("cmd",))
        self._fault_times = sorted(
            {f.at_s for f in scenario.faults if f.kind != "partition"}
            | {f.end_s for f in scenario.faults if f.kind == "freeze"}
        )
        self._comebacks = sorted(
            [(f.at_s, f.herder) for f in scenario.faults if f.kind == "restart"]
            + [(f.end_s, f.herder) for f in scenario.faults if f.kind == "freeze"],
            key=lambda c: c[0],
        )

    def _reaction_table(self) -> dict[type, Callable[[Any], None]]:
        """A message's reaction, by its type."""
        return {
            Command: self._on_command,
            HerderStatus: self._on_status,
            Start: self._on_start,
            Stop: self._on_stop,
        }

    # -- the reactor ------------------------------------------------------------------------------------
    def handle(self, event: Event) -> None:
        if type(event) is tuple or not isinstance(event, LivelinessEvent | Lost):
            msg = event[1]
            kind = type(msg)
            if kind in _FROM_HERDERS:
                self._heard.add(msg.herder)  # type: ignore[union-attr]
            react = self._reactions.get(kind)
            if react is not None:
                react(msg)
        elif isinstance(event, LivelinessEvent):
            self._on_liveness(event)
        else:
            self._on_lost(event)
        if self.policy is not None and not self.done:
            self.policy.on_input(self)

    def deadline(self) -> float | None:
        if self.done:
            return None
        if self.policy is None:
            return min(self._start_deadline, self._next_status)
        return self.policy.deadline()

    def on_time(self, now: float) -> None:
        if self.policy is not None:
            self.policy.on_time(self, now)
            return
        if now >= self._start_deadline:
            if self._start is not None:
                missing = sorted(set(self._start.herders) - self.alive)
                raise RunError(f"world: herders {missing} are not alive at the start")
            missing = sorted(set(range(self.sc.N)) - self.alive)
            raise RunError(
                f"world: no start within {self.cfg.start_timeout_s:g} s (herders missing: {missing})"
            )
        self._status("waiting", alive=len(self.alive), expected=self.sc.N)
        self._next_status = now + self.cfg.status_every_s

    # -- reactions --------------------------------------------------------------------------------------
    def _on_liveness(self, ev: LivelinessEvent) -> None:
        i = self.keys.parse_alive_key(ev.key)
        if i is None:
            return
        if ev.alive:
            self.alive.add(i)
            if self.policy is not None and self._start is not None and i in self._start.herders:
                if i not in self.live:  # a restarted herder: the roster without it says it is late, the start
                    self._publish_roster()  # lets it join, the open step's tick gives it a step to join at;
                    self.ep.publish(self.keys.ctl_start, self._start, block=True)  # it is taken back at its
                    if self._tick_now is not None and self._tick_now.k == self.plant.k:  # first command
                        self.ep.publish(self.keys.world_tick, self._tick_now)
                        self.count.messages += 1
        else:
            self.alive.discard(i)
            if i in self.live:
                self.lose({i}, "left the roster")
        self._begin_if_ready()
        if self.cfg.autostart and self._start is None and set(range(self.sc.N)) <= self.alive:
            mode = get_mode(self.cfg.mode)
            start = Start(
                run=self.cfg.run,
                mode=mode.name,
                t0=self.clock.wall() + mode.start_lead_s,
                herders=list(range(self.sc.N)),
            )
            self.ep.publish(self.keys.ctl_start, start, block=True)
            self._on_start(start)

    def _on_start(self, start: Start) -> None:
        if self.policy is not None or self._start is not None:
            return  # our own autostart coming back, or a repeated start
        get_mode(start.mode)  # an unknown mode fails now
        self._start = start
        # The start can overtake a herder's liveliness token (another session saw the whole roster first):
        # wait for the named herders, bounded, before starting.
        self._start_deadline = min(self._start_deadline, self.clock.now() + START_ROSTER_GRACE_S)
        self._begin_if_ready()

    def _begin_if_ready(self) -> None:
        start = self._start
        if start is None or self.policy is not None or not set(start.herders) <= self.alive:
            return
        mode = get_mode(start.mode)
        self.live = set(start.herders)
        self.mode = mode.name
        self._responded = set(self.live)  # commands before the first tick are not timed
        self._t0 = self.stopwatch()
        self.policy = mode.world(self.cfg.timing)
        self._publish_roster()
        log.info("run %s starts (%s) with herders %s", self.cfg.run, mode.name, sorted(self.live))
        self.policy.begin(self, start)

    def _on_stop(self, stop: Stop) -> None:
        if stop.reason == "done":
            return  # our own
        # a stop mid-run (an operator's, or one that only access control can refuse: runtime/authority.py)
        # still leaves the summary of what was run, marked incomplete
        self.events.append({"t": float(self.plant.t), "event": "stopped", "reason": stop.reason[:200]})
        self.write_partial()
        raise RunError(
            f"world: stopped ({stop.reason})"
            if self.policy
            else f"world: stopped before the start ({stop.reason})"
        )

    def _on_command(self, c: Command) -> None:
        """File a command's steps (its own and its plan's) from the open step on; count latency (from the
        last tick to each herder's next command) and lateness. A command that starts before the open step
        arrived late: it is counted, and only its rows from the open step on are kept."""
        k, h, ck, count = self.plant.k, c.herder, c.k, self.count
        if self._last_msg.get(h) is c:
            return  # the same message again: the fault layer's duplicate (not sent twice, not counted)
        self._last_msg[h] = c
        if h not in self.live and not self._rejoins(c):
            return
        if ck < k:
            count.late_commands += 1
        else:
            count.messages += 1
        if h not in self._responded:  # the herder's first command since the last tick
            self._responded.add(h)
            count.lateness_ms.append((self.clock.now() - self._tick_sent) * 1e3)
        plan = self.plans.get(h)
        if plan is None:
            plan = self.plans[h] = {}
        plan[ck] = c.udot
        if len(c.plan):
            for j, row in enumerate(c.plan, start=ck + 1):
                plan[j] = row
        if ck < k:
            for j in range(ck, k):
                plan.pop(j, None)

    def _rejoins(self, c: Command) -> bool:
        """A command of a herder of the run that is not live (lost, frozen, restarted): it is back in the loop,
        so it is taken back (if alive) — its rows for steps already closed are dropped as any late ones, and
        from the next step on the world waits for it again."""
        start = self._start
        if (
            start is None
            or self.policy is None
            or c.herder not in start.herders
            or c.herder not in self.alive
        ):
            return False  # (a command before the run began is not a comeback)
        if self.plant.k >= self.K:
            return False
        self.live.add(c.herder)
        self.awaited.discard(c.herder)
        self.events.append({"t": float(self.plant.t), "event": "herder_rejoined", "herder": c.herder})
        log.warning("herder %d is back at t = %.2f s; moving its body again", c.herder, self.plant.t)
        self._publish_roster()
        return True

    def _on_lost(self, lost: Lost) -> None:
        """A message the fault layer lost (simulated): a command's steps are marked lost — the world reuses
        the herder's last command there instead of waiting for it."""
        msg = lost.msg
        if isinstance(msg, Command) and msg.herder in self.live:
            self.count.messages += 1  # (its loss is counted by this world's fault layer)
            plan = self.plans.setdefault(msg.herder, {})
            for j in range(max(msg.k, self.plant.k), msg.k + msg.steps):
                plan.setdefault(j, None)

    def _count_pair(self, st: HerderStatus) -> None:
        """Count the information pair of a round status's round.

        The world does not subscribe to the pairs (only herders fuse them; at d = 110 each is 97 KiB): a
        herder publishes its status of round k after its pair of round k, in every mode, and no other
        status at a round tick — so one round status, one pair. With what the fault layer does to that pair
        on its way to every other live herder (the receivers' own fate function: the same counts)."""
        if not self.is_round(st.k):
            return
        self.count.messages += 1
        if self.link_faults.active:
            for i in self.live:
                if i != st.herder:
                    self._count_fate("info", st.herder, i, st.k)

    def _count_fate(self, family: str, sender: int, receiver: int, k: int) -> None:
        fate = self.link_faults.fate(family, sender, receiver, k)
        what = fate.cause or ("duplicated" if fate.copies > 1 else "delayed" if fate.delay_s > 0 else "")
        if what:
            self.count.faults[f"{family}.{what}"] += 1
        if fate.copies > 1 and fate.delay_s > 0:
            self.count.faults[f"{family}.delayed"] += 1

    def lose_silent(self, herders: set[int], why: str) -> None:
        """:meth:`lose` those of ``herders`` that sent nothing at all since the last tick (one that sent its
        pair is alive, and waiting for a neighbour's); stop awaiting a restarted one that did not come."""
        if given_up := herders & self.awaited:
            log.warning("herder %s did not rejoin after its restart; going on without it", sorted(given_up))
            self.awaited -= given_up
        self.lose(herders - self._heard, why)

    def wait_s(self, default: float) -> float:
        """lockstep: how long to wait for the open step's commands (longer while a restart is awaited)."""
        return REJOIN_WAIT_S if self.awaited else default

    def lose(self, herders: set[int], why: str) -> None:
        """Stop stepping with ``herders`` (their bodies stand still) until a command of theirs comes again."""
        herders = herders & self.live
        if not herders:
            return
        self.live -= herders
        for i in sorted(herders):
            self.events.append({"t": float(self.plant.t), "event": "herder_lost", "herder": i})
            log.warning("herder %d %s at t = %.2f s; holding its body still", i, why, self.plant.t)
        self._publish_roster()

    def _publish_roster(self) -> None:
        self.ep.publish(
            self.keys.world_roster, Roster(run=self.cfg.run, k=self.plant.k, live=sorted(self.live))
        )

    def _on_status(self, st: HerderStatus) -> None:
        self._count_pair(st)
        self.agent_rejected[st.herder] = max(self.agent_rejected.get(st.herder, 0), st.rejected)
        self.agent_missed_rounds[st.herder] = max(
            self.agent_missed_rounds.get(st.herder, 0), st.missed_rounds
        )
        if st.gossip_age_ms > 0:
            self.count.gossip_age_ms.append(st.gossip_age_ms)
        if self.plant.is_round(st.k) and st.k <= self.plant.k and st.herder in self.live:
            self.round_statuses.setdefault(st.k, {})[st.herder] = st  # late ones too (realtime)

    # -- the step logic the mode sequences (runtime.modes.WorldSteps) -------------------------------------
    def now(self) -> float:
        return self.clock.now()

    def wall(self) -> float:
        return self.clock.wall()

    def is_round(self, k: int) -> bool:
        """Whether step k is a round tick whose statuses the verdict needs (estimating scenarios only)."""
        return self.erec is not None and self.plant.is_round(k)

    def record_truth(self) -> None:
        """Record step k's truth for the verdict, and publish it on ``world/truth`` every
        :data:`TRUTH_EVERY_S` of simulated time (and at the last step) for monitors and recorders."""
        p = self.plant
        outputs = self.rec.record(p.k, p.x, p.u, p.goal)
        if p.goal.kind == "individual":  # its references at step k, for the tick (x* and ẋ* of each evader)
            self._refs = (p.k, outputs[1], outputs[2])
        if p.k % self._truth_every == 0 or p.k == self.K:
            self.ep.publish(self._truth_key, self._tick())  # monitoring: not counted in comm.messages

    def covered(self, k: int) -> bool:
        """Whether every live (or awaited) herder's command for step k is in."""
        plans = self.plans
        for herders in (self.live, self.awaited):
            for i in herders:
                plan = plans.get(i)
                if plan is None or k not in plan:
                    return False
        return True

    def _lacks(self, i: int, k: int, statuses: dict[int, HerderStatus] | None) -> bool:
        """Whether herder i's command for step k (k < K), or its status of round k, is still missing
        (``statuses``: round k's, or None when k needs none — see :meth:`_statuses_due`)."""
        return (k < self.K and k not in self.plans.get(i, ())) or (statuses is not None and i not in statuses)

    def _statuses_due(self, k: int) -> dict[int, HerderStatus] | None:
        return self.round_statuses.get(k, {}) if self.is_round(k) else None

    def waiting_for(self, k: int) -> set[int]:
        """Live herders whose command for k (k < K), or whose status of round k, is still missing."""
        statuses = self._statuses_due(k)
        return {i for i in self.live | self.awaited if self._lacks(i, k, statuses)}

    def complete(self, k: int) -> bool:
        """Whether :meth:`waiting_for` is empty, without building the set (it runs for every event)."""
        if not self.awaited and k < self.K and (self.erec is None or not self.plant.is_round(k)):
            plans, hint = self.plans, self._lacking  # the common case, in one loop
            if hint is not None and hint in self.live:  # the herder found missing last: still missing?
                plan = plans.get(hint)
                if plan is None or k not in plan:
                    return False
            lacking = None
            for i in self.live:  # (the last one missing is the likeliest to be missing at the next call)
                plan = plans.get(i)
                if plan is None or k not in plan:
                    lacking = i
            self._lacking = lacking
            return lacking is None
        statuses = self._statuses_due(k)
        if self.awaited:
            return not any(self._lacks(i, k, statuses) for i in self.live | self.awaited)
        return not any(self._lacks(i, k, statuses) for i in self.live)

    def _tick(self) -> Tick:
        """The truth of the open step as a Tick, built once per step (the tick and ``world/truth`` share it)."""
        p, tick = self.plant, self._tick_now
        if tick is None or tick.k != p.k:
            refs = self._refs
            x_ref, xd = (refs[1], refs[2]) if refs is not None and refs[0] == p.k else self._refs_at(p.t)
            tick = Tick.trusted(run=self.cfg.run, k=p.k, t=float(p.t), x=p.x, u=p.u, x_ref=x_ref, xdot_ref=xd)
            self._tick_now = tick
        return tick

    def publish_tick(self) -> None:
        p = self.plant
        tick = self._tick()
        self._tick_sent = self.clock.now()
        self._responded = set()
        self._heard = set()
        self.ep.publish(self.keys.world_tick, tick)
        self.count.messages += 1
        if p.is_round():
            R = self.sc.estimation.R  # type: ignore[union-attr]
            for i, (idx, z) in p.measure_all(sorted(self.live)).items():
                m = Measurement.trusted(run=self.cfg.run, k=p.k, herder=i, indices=idx, z=z, R=float(R))
                self.ep.publish(self.keys.herder_meas(i), m)
                self.count.messages += 1
                if self.link_faults.active:
                    self._count_fate("meas", WORLD, i, p.k)

    def _refs_at(self, t: float) -> tuple[Array, Array]:
        _y, ref, yd, _ydd = self.plant.goal.outputs(self.plant.x, t)
        if self.plant.goal.kind == "individual":
            return ref, yd
        g = self.plant.goal.group_of(self.sc.M)
        return ref[g], yd[g]

    def count_missed(self, herders: set[int], *, log_timeout_s: float | None = None) -> None:
        missed = {i for i in herders if self.plant.k < self.K and self.plant.k not in self.plans.get(i, ())}
        self.count.missed_commands += len(missed)
        if herders and log_timeout_s is not None:
            log.warning(
                "tick %d: nothing from herders %s within %.1f s", self.plant.k, sorted(herders), log_timeout_s
            )

    def note_tick_lateness(self, seconds: float) -> None:
        self.count.tick_lateness_ms.append(seconds * 1e3)

    def note_skipped_tick(self) -> None:
        self.count.skipped_ticks += 1

    def integrate(self) -> None:
        """Integrate step k with every live herder's command for it (a missing one reuses its last)."""
        k = self.plant.k
        rows = list(self._still)  # lost herders (and never-heard ones) stand still
        plans, last = self.plans, self.last_cmd
        for i in self.live:
            plan = plans.get(i)
            c = None if plan is None else plan.pop(k, None)
            if c is None:
                c = last.get(i)
            if c is not None:
                rows[i] = c
                last[i] = c
        self.plant.step(np.array(rows, dtype=np.float64))
        self.k = self.plant.k
        if self.step_hook is not None:
            self.step_hook(self)
        while self._comebacks and self.plant.t >= self._comebacks[0][0] - 1e-9:
            h = self._comebacks.pop(0)[1]
            if h is not None and h not in self.live and self.mode == "lockstep":
                self.awaited.add(h)
        due = bool(self._fault_times) and self.plant.t >= self._fault_times[0] - 1e-9
        while self._fault_times and self.plant.t >= self._fault_times[0] - 1e-9:
            self._fault_times.pop(0)
        if due or self.clock.now() >= self._next_status:
            self._status("running", force=due)
        if self.progress is not None and k % self._progress_every == 0:
            self.progress(k, self.K)

    def close_round(self, k: int) -> None:
        """Record the herders' posteriors of round tick k (whatever statuses came for it) against its truth."""
        statuses = self.round_statuses.pop(k, None)
        if self.erec is None or not statuses:
            return
        order = sorted(statuses)  # (Python ints: numpy integers are slow dictionary keys)
        xi = np.stack([stack(statuses[i].x_hat, statuses[i].u_hat) for i in order])
        nees_row = np.array([np.nan if statuses[i].nees is None else statuses[i].nees for i in order])
        self.erec.record(k, xi, self.rec.x[k], self.rec.u[k], np.array(order), nees=nees_row)
        self.fusion.extend(_fusion_record(statuses[i]) for i in order)

    def close_all_rounds(self) -> None:
        for k in sorted(self.round_statuses):
            self.close_round(k)

    def finish(self) -> None:
        """The run is over: the verdict (summary), the final status, the stop, the outputs."""
        summary = self._summary(self.stopwatch() - self._t0)
        comm = summary["comm"]
        self._status(  # the counts only the world knows go on the wire: a recording's report reads them
            "done",
            success=1.0 if summary["success"] else 0.0,
            final_error_max_m=summary["final_error_max_m"],
            comm_dropped=comm["dropped"],
            rejected_by_world=comm["rejected_by_world"],
        )
        self.ep.publish(self.keys.ctl_stop, Stop(run=self.cfg.run, reason="done"), block=True)
        if self.cfg.out_dir:
            write_outputs(Path(self.cfg.out_dir), summary, self.rec, self.series())
        if self.progress is not None:
            self.progress(self.K, self.K)
        log.info(
            "run %s done: %s, max error %.3f m",
            self.cfg.run,
            "success" if summary["success"] else "failed",
            summary["final_error_max_m"],
        )
        self.summary, self.done = summary, True

    def write_partial(self) -> dict[str, Any] | None:
        """After an interrupt: the summary of the ticks recorded so far (``"complete": false``, the simulated
        time reached), written to out_dir like a whole one; None if the run had not started or is over."""
        k = self.rec.last_k
        if self.done or self.policy is None or k < 0:
            return None
        self.close_all_rounds()
        summary = self._summary(self.stopwatch() - self._t0, upto=k)
        if self.cfg.out_dir:
            write_outputs(Path(self.cfg.out_dir), summary, self.rec, self.series(upto=k), upto=k)
        log.warning(
            "run %s interrupted at t = %.2f s: partial summary written", self.cfg.run, summary["sim_time_s"]
        )
        return summary

    # -- reporting --------------------------------------------------------------------------------------
    def _status(self, state: str, *, force: bool = False, **detail: Any) -> None:
        now = self.clock.now()
        if state == "running" and now < self._next_status and not force:
            return
        self._next_status = now + self.cfg.status_every_s
        msg = WorldStatus(
            run=self.cfg.run,
            k=self.plant.k,
            t=float(self.plant.t),
            state=state,  # type: ignore[arg-type]
            detail={"host": self.host, "seed": self.sc.seed, **detail},
        )
        self.ep.publish(self.keys.world_status, msg)

    def _summary(self, wall: float, upto: int | None = None) -> dict[str, Any]:
        c = self.count
        herders_rejected = sum(self.agent_rejected.values())
        extra: dict[str, Any] = {
            "comm": {
                "messages": c.messages,
                "dropped": self.ep.dropped("cmd", "status"),
                "rejected": self.ep.rejected_total + herders_rejected,
                "rejected_by_world": self.ep.rejected_total,
                "rejected_reasons": dict(sorted(self.ep.rejected.items())),
                "rejected_by_herders": dict(sorted(self.agent_rejected.items())),
            },
            "runtime": {
                "missed_commands": c.missed_commands,
                "late_commands": c.late_commands,
                "skipped_ticks": c.skipped_ticks,
                **_percentiles("command_latency_ms", c.lateness_ms),
                **_percentiles("tick_lateness_ms", c.tick_lateness_ms),
                "missed_rounds": sum(self.agent_missed_rounds.values()),
                **_percentiles("gossip_age_ms", c.gossip_age_ms),
            },
        }
        events = sorted(self.events + self._scheduled_events(), key=lambda e: e["t"])
        if upto is not None:  # an interrupted run: what happened until then
            events = [e for e in events if e["t"] <= upto * self.dt + 1e-9]
        extra["faults"] = self._fault_summary(events)
        est = self.sc.estimation
        if self.erec is not None and est is not None:
            extra.update(self._estimation_summary(est, events, upto))
        s = summarize(self.rec, mode=self.mode, wall_time_s=wall, extra=extra, upto=upto)
        s["protocol"] = self.mode  # the stepping protocol ("mode" says sim for an in-process run)
        s["events"] = sorted(s["events"] + events, key=lambda e: e["t"])
        return s

    def _estimation_summary(
        self, est: EstimationSpec, events: list[dict[str, Any]], upto: int | None
    ) -> dict[str, Any]:
        """``estimation.*``, ``fusion.*`` and ``linearisation`` (an interrupted run before its first round has
        no ``estimation``)."""
        assert self.erec is not None
        out: dict[str, Any] = {}
        noise = float(np.sqrt(est.R))
        try:
            out["estimation"] = self.erec.summary(noise, 2 * (self.sc.M + self.sc.N))
            out["estimation"]["reconverge_rounds"] = self.erec.reconverge_rounds(events, noise)
        except ValueError:
            if upto is None:
                raise
        out["fusion"] = fusion_summary(est.solver, est.fusion, self.fusion)
        out["linearisation"] = est.linearisation
        return out

    def _scheduled_events(self) -> list[dict[str, Any]]:
        """The scenario's partitions that began (and ended) within the run, as events."""
        out: list[dict[str, Any]] = []
        for f in self.sc.faults:
            if f.kind != "partition":
                continue
            groups = [list(g) for g in f.groups]
            out.append({"t": f.at_s, "event": "partition_start", "groups": groups})
            if f.end_s <= self.sc.duration_s:
                out.append({"t": f.end_s, "event": "partition_end", "groups": groups})
        return out

    def _fault_summary(self, events: list[dict[str, Any]]) -> dict[str, Any]:
        """``faults.*``: what the fault layer did per family, who was lost and taken back, and the rounds
        fused without every neighbour's pair."""
        counts = collections.Counter(self.count.faults)
        counts.update({k: v for k, v in self.ep.fault_counts.items() if k.startswith("cmd.")})
        table = {
            what: {fam: counts.get(f"{fam}.{key}", 0) for fam in FAMILIES}
            for what, key in (
                ("dropped", "drop"),
                ("partitioned", "partition"),
                ("delayed", "delayed"),
                ("duplicated", "duplicated"),
            )
        }
        return {
            **table,
            "herders_lost": sum(1 for e in events if e["event"] == "herder_lost"),
            "herders_rejoined": sum(1 for e in events if e["event"] == "herder_rejoined"),
            "rounds_without_every_neighbour": sum(self.agent_missed_rounds.values()),
        }

    def series(self, upto: int | None = None) -> dict[str, Array]:
        """The estimation time series for timeseries.npz (empty without estimation; to tick ``upto``)."""
        if self.erec is None or self.sc.estimation is None:
            return {}
        return self.erec.series(float(np.sqrt(self.sc.estimation.R)), upto)


def _fusion_record(st: HerderStatus) -> FusionRecord:
    return FusionRecord(
        gap=st.gap, support=support(st.lam), solve_ms=st.solve_ms, neighbours=len(st.neighbours)
    )


def _percentiles(name: str, v: list[float]) -> dict[str, float | None]:
    """``{name}_p50`` and ``{name}_p99`` of ``v`` (None if empty), from one array."""
    if not v:
        return {f"{name}_p50": None, f"{name}_p99": None}
    p50, p99 = np.percentile(np.asarray(v), [50, 99])
    return {f"{name}_p50": float(p50), f"{name}_p99": float(p99)}


def subscribe(endpoint: Endpoint, *, pairs: bool = False) -> None:
    """The world's subscriptions (all into its one event stream). The information pairs only with ``pairs``
    (``up --record``: the world's recording is the run's), and then only recorded: the world counts the
    pairs from the round statuses either way (:meth:`World._count_pair`)."""
    k = endpoint.keys
    endpoint.subscribe(k.herders("cmd"), Command, tag="cmd")
    endpoint.subscribe(k.herders("status"), HerderStatus, tag="status")
    if pairs:
        endpoint.subscribe(k.herders("info"), Info, capacity=INFO_CAPACITY, tag="info")
    endpoint.subscribe(k.ctl_all, Start, Stop, tag="ctl")
    endpoint.subscribe_liveliness(k.alive_herders, history=True)


def run_world(
    config: WorldConfig,
    bus: Bus,
    clock: Clock | None = None,
    *,
    tap: Callable[[str, bytes, Message | None], None] | None = None,
) -> dict[str, Any]:
    """Run the world of one run over ``bus`` until the end; returns the summary (also written to out_dir).
    ``tap`` sees every sample the world receives or sends, as bytes (:attr:`Endpoint.tap`: ``up --record``).

    On any error the world tells the run (``world/status`` state ``failed`` with the reason) before raising.
    """
    clock = clock if clock is not None else WallClock()
    sc = config.scenario()
    doc = ScenarioDoc(run=config.run, toml=config.scenario_toml).encode()
    with Endpoint(bus, config.run, clock) as ep:
        ep.tap = tap
        world = World(config, sc, ep)
        try:
            subscribe(ep, pairs=tap is not None)
            k = ep.keys
            with bus.declare_queryable(k.world_scenario, lambda _q: doc), bus.declare_token(k.alive_world):
                log.info("serving scenario %s (%d × %d) on run %s", sc.name, sc.N, sc.M, config.run)
                for key in [k.world_tick, k.world_truth, k.world_status] + [
                    k.herder_meas(i) for i in range(sc.N)
                ]:
                    bus.prepare(key)
                serve(world, ep, clock)
            assert world.summary is not None
            return world.summary
        except BaseException as e:
            if isinstance(e, KeyboardInterrupt | SystemExit):  # Ctrl-C, or SIGTERM (from `up`)
                try:
                    world.write_partial()
                except Exception:
                    log.exception("could not write the partial summary")
            with contextlib.suppress(Exception):
                msg = WorldStatus(
                    run=config.run,
                    k=world.plant.k,
                    t=float(world.plant.t),
                    state="failed",
                    detail={"error": f"{type(e).__name__}: {e}"[:1000]},
                )
                bus.publish(k.world_status, msg.encode(), block=True)
            raise
