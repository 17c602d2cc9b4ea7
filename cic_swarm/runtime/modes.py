"""Stepping modes: when the world steps and when a herder commands (runtime.md §4) — one object per side.

A mode is a name, a start lead, and two policies: a :class:`WorldPolicy` that decides when the world
publishes a tick and integrates, and an :class:`AgentPolicy` that decides what a herder does at a tick and
when a round is over. The world and the agents expose their step logic (:class:`WorldSteps`,
:class:`HerderSteps`); the policies only sequence it. Modes are chosen once, by name (``Start.mode``), from
:data:`MODES`; adding one is one :class:`Mode` here and its test.

- ``lockstep``: the world waits (bounded) for every live herder's command for a step — and at a round tick
  for its status — before integrating (a herder that lets the wait run out is dropped from the roster until
  its next command, so a frozen or cut-off herder costs the run one wait, not one per step); herders fuse a round (bounded wait for the pairs) before commanding.
  Same seed ⇒ same result, and the same numbers as ``cic-swarm sim`` (which is this mode on a virtual clock).
- ``realtime``: the world steps on its clock every dt whatever has arrived (a missing command reuses the
  last; a world that fell behind its clock integrates on to now and skips the late steps' ticks, a herder
  that fell behind skips stale ticks to the newest — overload costs steps, not a growing backlog); a herder's commands reach past the next round tick, so a round's fusion never delays a command: it
  is fused on the round's prior when the pairs are in (or at a deadline) and the plan is sent again.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Protocol

from cic_swarm.errors import ConfigError
from cic_swarm.transport.messages import Start, Tick

__all__ = [
    "MODES",
    "AgentPolicy",
    "HerderSteps",
    "Mode",
    "WorldPolicy",
    "WorldSteps",
    "get_mode",
    "plan_end",
]

MAX_START_LEAD_S: Final = 10.0
"""A start's t0 further ahead than this is taken as this (a skewed clock must not stall the run)."""


# ---------------------------------------------------------------------------------------------------------
# What the policies see of the world and of a herder
# ---------------------------------------------------------------------------------------------------------
class WorldSteps(Protocol):
    """The world's step logic (see :class:`cic_swarm.world.main.World`)."""

    K: int
    dt: float

    @property
    def k(self) -> int:
        """The open step: the truth is at step k, its commands are being collected."""
        ...

    def now(self) -> float: ...
    def wall(self) -> float: ...
    def record_truth(self) -> None: ...
    def is_round(self, k: int) -> bool: ...
    def covered(self, k: int) -> bool: ...
    def waiting_for(self, k: int) -> set[int]: ...
    def complete(self, k: int) -> bool: ...
    def publish_tick(self) -> None: ...
    def count_missed(self, herders: set[int], *, log_timeout_s: float | None = None) -> None: ...
    def lose_silent(self, herders: set[int], why: str) -> None: ...
    def wait_s(self, default: float) -> float: ...
    def note_tick_lateness(self, seconds: float) -> None: ...
    def note_skipped_tick(self) -> None: ...
    def integrate(self) -> None: ...
    def close_round(self, k: int) -> None: ...
    def close_all_rounds(self) -> None: ...
    def finish(self) -> None: ...


class HerderSteps(Protocol):
    """A herder agent's step logic (see :class:`cic_swarm.agent.main.Agent`)."""

    K: int
    dt: float
    round_every: int
    planned_to: int
    start_t0: float

    def wall(self) -> float: ...
    def is_round(self, k: int) -> bool: ...
    def horizon(self, k: int) -> int: ...
    def estimating(self) -> bool: ...
    def open_round(self, tick: Tick, wait_s: float) -> None: ...
    def finish_round(self) -> tuple[int, float | None, float]: ...
    def command_stretch(self, tick: Tick, *, fused: tuple[float | None, float] | None = None) -> None: ...
    def command_first(self, tick: Tick) -> None: ...
    def plan_from_prior(self, tick: Tick, end: int) -> None: ...
    def replan_after_round(self, tick: Tick, end: int, nees: float | None, age: float) -> None: ...
    def plan_ahead_of_start(self, end: int) -> None: ...


class WorldPolicy(Protocol):
    def begin(self, world: WorldSteps, start: Start) -> None: ...
    def on_input(self, world: WorldSteps) -> None: ...
    def deadline(self) -> float | None: ...
    def on_time(self, world: WorldSteps, now: float) -> None: ...


class AgentPolicy(Protocol):
    periodic: bool
    """Whether the world's ticks come every dt whatever happens (realtime): a herder that hears none for a
    while has lost the world; in lockstep the world may wait a long time for another herder."""

    def begin(self, agent: HerderSteps) -> None: ...
    def stale(self, agent: HerderSteps, tick: Tick) -> bool: ...
    def on_tick(self, agent: HerderSteps, tick: Tick) -> None: ...
    def on_round_ready(self, agent: HerderSteps, tick: Tick) -> None: ...


@dataclass(frozen=True)
class Timing:
    """The bounded waits of a run (picklable; every value in seconds)."""

    cmd_timeout_s: float = 3.0
    """lockstep world: wait this long for a herder's command (or round status) before counting a miss —
    longer than a herder's round wait, so a herder waiting out a silent neighbour still commands in time."""
    lockstep_round_wait_s: float = 2.0
    """lockstep herder: wait this long for the measurement, then for the neighbours' pairs of a round."""
    realtime_round_wait_s: float = 0.08
    """realtime herder: fuse with what has arrived by then (less than the 0.1 s round)."""
    linger_s: float = 0.25
    """realtime world: after the last tick, how long the last round's statuses may still come in."""
    realtime_stale_s: float = 0.05
    """realtime herder: a tick handled this much later than the others were is skipped (a newer one follows)."""


# ---------------------------------------------------------------------------------------------------------
# lockstep
# ---------------------------------------------------------------------------------------------------------
class LockstepWorld:
    """Per step: integrate at once if every live herder's command is in (planned ahead) and no round status
    is due; else publish the tick and wait — bounded — for the missing commands and statuses."""

    def __init__(self, timing: Timing) -> None:
        self.timeout_s = timing.cmd_timeout_s
        self._deadline: float | None = None

    def begin(self, world: WorldSteps, start: Start) -> None:
        self._open(world)

    def _open(self, world: WorldSteps) -> None:
        while True:
            k = world.k
            world.record_truth()
            if k < world.K and not world.is_round(k) and world.covered(k):
                world.integrate()  # planned ahead: no tick, no wait
                continue
            world.publish_tick()
            self._deadline = world.now() + world.wait_s(self.timeout_s)
            return

    def on_input(self, world: WorldSteps) -> None:
        if self._deadline is not None and world.complete(world.k):
            self._close(world)

    def deadline(self) -> float | None:
        return self._deadline

    def on_time(self, world: WorldSteps, now: float) -> None:
        silent = world.waiting_for(world.k)
        world.count_missed(silent, log_timeout_s=self.timeout_s)
        # Waiting for them again at every step would stall the run (a frozen or cut-off herder): step without
        # them until a command of theirs comes again (the world takes them back then).
        world.lose_silent(silent, f"sent nothing for {self.timeout_s:g} s")
        self._close(world)

    def _close(self, world: WorldSteps) -> None:
        self._deadline = None
        k = world.k
        world.close_round(k)
        if k < world.K:
            world.integrate()
            self._open(world)
        else:
            world.finish()


class LockstepAgent:
    """At a round tick: fuse the round (bounded wait), then command to the next round tick; else command."""

    periodic = False

    def __init__(self, timing: Timing) -> None:
        self.wait_s = timing.lockstep_round_wait_s

    def begin(self, agent: HerderSteps) -> None:
        pass

    def stale(self, agent: HerderSteps, tick: Tick) -> bool:
        return False  # every tick is answered: the world waits for it

    def on_tick(self, agent: HerderSteps, tick: Tick) -> None:
        if agent.is_round(tick.k):
            agent.open_round(tick, self.wait_s)
        else:
            agent.command_stretch(tick)

    def on_round_ready(self, agent: HerderSteps, tick: Tick) -> None:
        _r, nees, age = agent.finish_round()
        agent.command_stretch(tick, fused=(nees, age))


# ---------------------------------------------------------------------------------------------------------
# realtime
# ---------------------------------------------------------------------------------------------------------
def reach(round_every: int, wait_steps: int) -> int:
    """How far past its round tick a realtime plan reaches: through the next round tick and past the latest
    moment that round's re-plan can come — its fusion deadline (``wait_steps`` control steps after the tick)
    plus two steps for the fusion and the delivery — so a next round fused at its deadline delays no command.

    (Half a round, the first version's margin, is shorter than the 80 ms fusion wait: a round that waited
    to its deadline cost every waiting herder two or three commands — found by the virtual-time test.)
    """
    return round_every + max(1, wait_steps + 2)


def plan_end(k: int, K: int, round_every: int, wait_steps: int) -> int:
    """The last step a realtime plan made at round tick k commands (never the last tick K, which has none)."""
    return min(k + reach(round_every, wait_steps), K - 1)


class RealtimeWorld:
    """Steps on the clock, every dt from the start's t0: close step k-1 with whatever commands are in (a
    missing one is counted, the last reused), then publish tick k where a command is missing or a round is
    due. After the last tick, the last statuses may still come in for ``linger_s``."""

    def __init__(self, timing: Timing) -> None:
        self.linger_s = timing.linger_s
        self.skip_after_s = timing.realtime_stale_s
        self._k = 0
        self._t_start = 0.0
        self._deadline: float | None = None

    def begin(self, world: WorldSteps, start: Start) -> None:
        lead = min(max(0.0, start.t0 - world.wall()), MAX_START_LEAD_S)
        self._t_start = world.now() + lead  # step 0 at the start's t0: every process is in its loop by then
        self._deadline = self._t_start

    def on_input(self, world: WorldSteps) -> None:
        pass

    def deadline(self) -> float | None:
        return self._deadline

    def on_time(self, world: WorldSteps, now: float) -> None:
        k = self._k
        if k > world.K:  # the linger is over
            self._deadline = None
            world.close_all_rounds()
            world.finish()
            return
        due = self._t_start + k * world.dt
        world.note_tick_lateness(now - due)
        if k > 0:
            world.count_missed(world.waiting_for(k - 1))
            world.integrate()
        world.record_truth()
        if k == world.K or world.is_round(k) or not world.covered(k):
            if now - due > self.skip_after_s and k < world.K:
                world.note_skipped_tick()  # behind the clock: integrate on to now, tick at the first on time
            else:
                world.publish_tick()
        self._k = k + 1
        self._deadline = (
            self._t_start + self._k * world.dt if self._k <= world.K else now + max(world.dt, self.linger_s)
        )


class RealtimeAgent:
    """Commands never wait for gossip: at a round tick the plan from the prior is already with the world
    (only the first round commands first); the round is fused on its prior when its pairs are in (or at a
    short deadline) and the plan is sent again from the posterior."""

    periodic = True

    def __init__(self, timing: Timing) -> None:
        self.wait_s = timing.realtime_round_wait_s
        self.stale_s = timing.realtime_stale_s
        self.wait_steps = 0
        self._base = math.inf  # the least lateness seen: the clock offset to the world plus the latency

    def stale(self, agent: HerderSteps, tick: Tick) -> bool:
        """Whether ``tick`` is handled later than its time by more than ``stale_s`` beyond the least lateness
        seen (which absorbs clock skew and network latency): a herder that fell behind (a loaded machine,
        a pause) skips its backlog of ticks to the newest, rather than commanding steps already past."""
        late = agent.wall() - (agent.start_t0 + tick.k * agent.dt)
        self._base = min(self._base, late)
        return late - self._base > self.stale_s and tick.k < agent.K

    def _end(self, agent: HerderSteps, k: int) -> int:
        return plan_end(k, agent.K, agent.round_every, self.wait_steps)

    def begin(self, agent: HerderSteps) -> None:
        self.wait_steps = math.ceil(self.wait_s / agent.dt - 1e-9)
        # Step 0's plan follows from the shared initial estimate alone: send it ahead of step 0 (the start is
        # scheduled a little ahead), so the first round — the slowest, every herder starts it cold — delays
        # no command.
        if agent.estimating() and agent.K > 0:
            agent.plan_ahead_of_start(self._end(agent, 0) + 1)

    def on_tick(self, agent: HerderSteps, tick: Tick) -> None:
        k = tick.k
        if not agent.is_round(k):
            agent.command_stretch(tick)
            return
        first = agent.planned_to < k
        if first:
            agent.command_first(tick)
        agent.open_round(tick, self.wait_s)
        if first and agent.horizon(k) > 1:  # and a plan from the prior, until the round's own plan comes
            agent.plan_from_prior(tick, self._end(agent, k))

    def on_round_ready(self, agent: HerderSteps, tick: Tick) -> None:
        _r, nees, age = agent.finish_round()
        agent.replan_after_round(tick, self._end(agent, tick.k), nees, age)


# ---------------------------------------------------------------------------------------------------------
# The registry
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mode:
    """A stepping mode: its name, how far ahead its start is scheduled, and its two policies."""

    name: str
    start_lead_s: float
    world: Callable[[Timing], WorldPolicy]
    agent: Callable[[Timing], AgentPolicy]
    help: str


MODES: Final[dict[str, Mode]] = {
    m.name: m
    for m in (
        Mode("lockstep", 0.0, LockstepWorld, LockstepAgent, "reproducible: waits for every herder (= sim)"),
        Mode("realtime", 0.5, RealtimeWorld, RealtimeAgent, "wall clock: 100 Hz control, 10 Hz rounds"),
    )
}


def get_mode(name: str) -> Mode:
    """The mode called ``name``.

    Raises
    ------
    ConfigError
        If there is none (the message lists the known modes).
    """
    try:
        return MODES[name]
    except KeyError:
        raise ConfigError(f"unknown mode {name!r}; known: {', '.join(MODES)}") from None
