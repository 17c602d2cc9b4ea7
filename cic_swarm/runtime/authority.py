"""Who may say what, and what can be true: the checks every received message passes after it is decoded.

Two kinds of rule, both without any cryptography (runtime.md §5a):

- **Authority** (:func:`check_key`, stateless, in every process): the key of a message says who published it
  — its *family* (:data:`cic_swarm.transport.keys.PUBLISHERS`: ``world/*`` the world, ``herder/i/*`` herder i
  (``meas``: the world), ``ctl/*`` the operator or the world) — and each family carries exactly one message
  type (:data:`FAMILY_TYPES`). A message of another type on a key (a stop on ``ctl/start``, a command on a
  measurement key: reason ``type``), of another run than its key's (``run``), or naming another herder than
  its key's (``identity``: one herder speaking for another, e.g. a command for herder 1 on ``herder/3/cmd``)
  is rejected. So a herder never takes another's command, and the world never files a command for herder i
  that came on herder j's key.
- **Plausibility** (:class:`AgentGuard`, in a herder): what no genuine world or neighbour can send in the
  run's present state — a tick far ahead of the step the world can have reached (a forged ``k = 2990``
  made every herder skip to the end), a ``done`` stop before the world can be at its last step, a second
  information pair (or measurement) for one round from one sender. Each is rejected with reason
  ``implausible``.

What these rules cannot do: tell a forger from the genuine sender of a message that is plausible — a well-
formed command on ``herder/1/cmd`` for the open step *is* herder 1's as far as any code can see. That needs
to know who is on the other end of a link: the certificates and access control of a secure run
(:mod:`cic_swarm.security`), which enforce the same table in Zenoh itself.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, Protocol, TypeAlias

from cic_swarm.errors import DecodeError
from cic_swarm.runtime.clock import Clock
from cic_swarm.transport.bus import LivelinessEvent
from cic_swarm.transport.keys import Family, Keys, run_of
from cic_swarm.transport.messages import (
    Command,
    HerderStatus,
    Info,
    Measurement,
    Message,
    Roster,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    WorldStatus,
)

__all__ = [
    "FAMILY_TYPES",
    "AgentGuard",
    "GuardConfig",
    "GuardedAgent",
    "GuardedWorld",
    "Plausibility",
    "WorldGuard",
    "check_key",
]

log = logging.getLogger("cic_swarm.authority")

FAMILY_TYPES: Final[Mapping[Family, type[Message]]] = {
    "world/tick": Tick,
    "world/truth": Tick,
    "world/status": WorldStatus,
    "world/scenario": ScenarioDoc,
    "herder/meas": Measurement,
    "herder/info": Info,
    "herder/cmd": Command,
    "herder/status": HerderStatus,
    "world/roster": Roster,
    "ctl/start": Start,
    "ctl/stop": Stop,
}
"""The one message type each key family carries."""


def check_key(family: tuple[Family, int | None] | None, key: str, msg: Message) -> DecodeError | None:
    """The authority rules (module docstring) for ``msg`` received on ``key`` of ``family``
    (:meth:`~cic_swarm.transport.keys.Keys.family`); ``None`` if it passes."""
    return check_known_key(family, run_of(key), key, msg)


def check_known_key(
    family: tuple[Family, int | None] | None, key_run: str | None, key: str, msg: Message
) -> DecodeError | None:
    """:func:`check_key` with the key's family and run (:func:`~cic_swarm.transport.keys.run_of`) known."""
    if key_run != msg.run:
        return DecodeError(f"a {msg.TYPE!r} of run {msg.run!r} on the key {key}", reason="run")
    if family is None:
        return None  # not a data key of the run (the endpoint's subscription decides)
    name, i = family
    want = FAMILY_TYPES[name]
    if type(msg) is not want:
        return DecodeError(f"a {msg.TYPE!r} on {key}, which carries {want.TYPE!r} only", reason="type")
    herder = getattr(msg, "herder", None)
    if i is not None and herder != i:
        return DecodeError(f"a {msg.TYPE!r} of herder {herder} on the key {key}", reason="identity")
    return None


_UNBOUNDED: Final = 2**62


class Plausibility(Protocol):
    """A stateful check an :class:`~cic_swarm.runtime.endpoint.Endpoint` runs on every event it accepts."""

    def __call__(self, key: str, msg: Message | LivelinessEvent) -> DecodeError | None:
        """The reason to reject this event, or ``None``; sees liveliness events too (never rejected)."""
        ...


Rule: TypeAlias = Callable[[str, Any], "DecodeError | None"]
"""One rule of a plausibility check, for the events of one type: ``rule(key, event)`` → the reason to reject
it, or ``None``."""


class RuleBook:
    """A plausibility check made of one rule per event type (:meth:`rules`); an event of a type with no rule
    passes. :meth:`rule_for` lets the endpoint call an event's rule directly (found once per type)."""

    def rules(self) -> dict[type, Rule]:
        """The rule of each event type (exact types; a subclass follows its base's)."""
        raise NotImplementedError

    _book: dict[type, Rule | None] | None = None  # the rules, and what each other type was found to follow

    def rule_for(self, kind: type) -> Rule | None:
        """The rule for events of type ``kind``, or None (they pass)."""
        book = self._book
        if book is None:
            book = self._book = dict(self.rules())
        try:
            return book[kind]
        except KeyError:
            rule = book[kind] = next((r for t, r in list(book.items()) if r and issubclass(kind, t)), None)
            return rule

    def __call__(self, key: str, msg: Message | LivelinessEvent) -> DecodeError | None:
        rule = self.rule_for(type(msg))
        return None if rule is None else rule(key, msg)


class GuardedAgent(Protocol):
    """What :class:`AgentGuard` reads of a herder (:class:`cic_swarm.agent.main.Agent`)."""

    K: int
    dt: float
    round_every: int
    i: int
    next_k: int
    clock: Clock
    keys: Keys


@dataclass(frozen=True)
class GuardConfig:
    """The margins of :class:`AgentGuard` (seconds), generous: a genuine message must never be rejected."""

    min_cmd_timeout_s: float = 0.5
    """lockstep: the shortest command timeout a world may use (the default is 2 s). Within this long of its
    last tick a herder is still waited for, so the world cannot be past the steps it commanded; once it has
    been silent longer, the world may have dropped it after one wait and gone on, anywhere."""
    max_latency_s: float = 2.0
    """realtime: the longest a tick may take to reach this herder (by then it is useless anyway)."""
    resync_after_s: float = 2.0
    """Ticks that all look ahead for this long, with no plausible one among them, are taken as the world's
    (the world went on without this herder: it was frozen, cut off, or joined late)."""


class AgentGuard(RuleBook):
    """The plausibility rules of herder i (module docstring), on the herder's own clock.

    The world cannot be further than :meth:`bound` steps: in ``lockstep`` it waits for this herder's
    commands, so it is not past the steps this herder commanded (``next_k``) while it waits — within the
    shortest command timeout of the herder's last tick; after that, and while the world's roster leaves the
    herder out, it may be anywhere; in ``realtime`` it steps every dt from the start, so it is at most ``(now − t₀)/dt`` with t₀ no
    earlier than any tick's arrival minus its step's time, nor than the start's ``t0`` (less the latency
    margin). Before the start both bounds apply and the larger wins. The world leaving the roster lifts the
    bound for the next tick (a herder that lost the world takes its next tick, wherever it is), and a world
    roster without this herder lifts the lockstep bound until one names it again (the world steps without
    it: a herder that was lost, or restarted, joins the run where it is).
    """

    def __init__(self, agent: GuardedAgent, config: GuardConfig | None = None) -> None:
        self.agent = agent
        self.cfg = config if config is not None else GuardConfig()
        now = agent.clock.now()
        self.mode: str | None = None
        self._k_anchor = 0
        self._t_anchor = now  # the last tick accepted (or the guard's creation: the world waits for us)
        self._t0 = now  # realtime: the earliest the world's step 0 can have been, on this herder's clock
        self._ahead_since: float | None = None
        self._free = False  # the next tick is taken as it comes (the world came back)
        self._dropped = False  # the world's roster leaves this herder out: it does not wait for it
        self._pairs: dict[int, set[int]] = {}  # round tick → senders heard (herder ids; -1: the world)
        self._alive_world = agent.keys.alive_world

    # -- the world's reach ------------------------------------------------------------------------------
    def bound(self, now: float) -> int:
        """The furthest step the world can have reached by ``now``."""
        a, c = self.agent, self.cfg
        slack = 2 * max(a.round_every, 1) + 2
        lockstep = max(a.next_k, self._k_anchor) + 1
        if self._dropped or now - self._t_anchor >= c.min_cmd_timeout_s:
            lockstep = _UNBOUNDED
        if self.mode == "lockstep":
            return lockstep + slack
        realtime = int((now - self._t0) / a.dt) + math.ceil(c.max_latency_s / a.dt)
        if self.mode == "realtime":
            return realtime + slack
        return max(lockstep, realtime) + slack

    def _take(self, tick: Tick, now: float) -> None:
        self._k_anchor, self._t_anchor = tick.k, now
        self._t0 = min(self._t0, now - tick.k * self.agent.dt)
        self._ahead_since = None
        self._free = False

    def _tick(self, tick: Tick, now: float) -> DecodeError | None:
        bound = self.bound(now)
        if self._free or tick.k <= bound:
            self._take(tick, now)
            return None
        if self._ahead_since is None:
            self._ahead_since = now
        elif now - self._ahead_since >= self.cfg.resync_after_s:
            log.warning(
                "herder %d: ticks ahead of step %d for %.1f s: taking the world's tick %d",
                self.agent.i,
                bound,
                now - self._ahead_since,
                tick.k,
            )
            self._take(tick, now)
            return None
        return DecodeError(
            f"tick {tick.k} is beyond step {bound}, the furthest the world can have reached", "implausible"
        )

    # -- the checks -------------------------------------------------------------------------------------
    def rules(self) -> dict[type, Rule]:
        return {
            LivelinessEvent: self._on_liveliness,
            Tick: self._on_tick,
            Info: self._on_round_message,
            Measurement: self._on_round_message,
            Stop: self._on_stop,
            Roster: self._on_roster,
            Start: self._on_start,
        }

    def _on_liveliness(self, key: str, ev: LivelinessEvent) -> None:
        if not ev.alive and ev.key == self._alive_world:
            self._free = True

    def _on_tick(self, key: str, tick: Tick) -> DecodeError | None:
        agent, k = self.agent, tick.k
        now = agent.clock.now()
        if k > agent.next_k:
            return self._tick(tick, now)
        if k >= self._k_anchor:  # at or behind the frontier: plausible; the newest anchors the reach
            self._k_anchor, self._t_anchor = k, now  # (_take, inline: every tick comes here)
            t0 = now - k * agent.dt
            if t0 < self._t0:
                self._t0 = t0
            self._ahead_since = None
            self._free = False
        return None

    def _on_round_message(self, key: str, msg: Info | Measurement) -> DecodeError | None:
        return self._round_message(msg, self.agent.clock.now())

    def _on_stop(self, key: str, msg: Stop) -> DecodeError | None:
        now = self.agent.clock.now()
        if msg.reason == "done" and self.bound(now) < self.agent.K:
            return DecodeError(
                f"a 'done' stop while the world can be at step {self.bound(now)} at most, of {self.agent.K}",
                "implausible",
            )
        return None

    def _on_roster(self, key: str, msg: Roster) -> DecodeError | None:
        now = self.agent.clock.now()
        dropped = self.agent.i not in msg.live  # the world says it steps without us: wherever it is
        if not dropped and msg.k > self.bound(now):
            return DecodeError(f"a roster of step {msg.k}, beyond the world's reach", "implausible")
        self._dropped = dropped
        if not dropped and msg.k > self._k_anchor:  # (taken back:) the world steps with us from k on
            self._k_anchor, self._t_anchor = msg.k, now
        return None

    def _on_start(self, key: str, msg: Start) -> None:
        if self.mode is None:
            self.mode = msg.mode
            # step 0 is at the start's t0 on the world's clock (or later): no earlier than its receipt here,
            # nor than t0 read on this herder's clock (a herder restarted in a run receives the start late)
            # (but never further back than the run lasts: its steps are all that can have passed)
            ago = min(max(0.0, self.agent.clock.wall() - msg.t0), self.agent.K * self.agent.dt)
            self._t0 = self.agent.clock.now() - ago

    def _round_message(self, msg: Info | Measurement, now: float) -> DecodeError | None:
        """A pair or a measurement: of a round tick the world can have reached, and the only one of its
        sender for that round (each herder sends one pair a round, the world one measurement)."""
        every = self.agent.round_every
        if every and msg.k % every:
            return DecodeError(f"a {msg.TYPE!r} at step {msg.k}, not a round tick", "implausible")
        if isinstance(msg, Info) and msg.round * every != msg.k:
            return DecodeError(f"an info pair of round {msg.round} at step {msg.k}", "implausible")
        if msg.k > self.bound(now):
            return DecodeError(
                f"a {msg.TYPE!r} of step {msg.k}, beyond the furthest the world can have reached",
                "implausible",
            )
        seen = self._pairs.setdefault(msg.k, set())
        sender = msg.herder if isinstance(msg, Info) else -1
        if sender in seen:
            return DecodeError(f"a second {msg.TYPE!r} of one sender for step {msg.k}", "implausible")
        seen.add(sender)
        if len(self._pairs) > 16:  # rounds far behind are of no use (their steps are bounded above)
            for k in sorted(self._pairs)[:-16]:
                del self._pairs[k]
        return None


class GuardedWorld(Protocol):
    """What :class:`WorldGuard` reads of the world (:class:`cic_swarm.world.main.World`)."""

    K: int

    @property
    def k(self) -> int:
        """The open step."""
        ...

    @property
    def done(self) -> bool: ...


class WorldGuard(RuleBook):
    """The plausibility rules of the world: a ``done`` stop is only ever its own (it stops serving once it has
    sent it), and no herder commands — or reports — a step further ahead of the open one than a plan reaches
    (a round and the realtime margin; ``reach_steps``)."""

    def __init__(self, world: GuardedWorld, reach_steps: int) -> None:
        self.world = world
        self.reach = reach_steps

    def rules(self) -> dict[type, Rule]:
        return {Stop: self._on_stop, Command: self._on_step_message, HerderStatus: self._on_step_message}

    def _on_stop(self, key: str, msg: Stop) -> DecodeError | None:
        if msg.reason == "done" and not self.world.done:
            return DecodeError("a 'done' stop the world did not send (it sends the only one)", "implausible")
        return None

    def _on_step_message(self, key: str, msg: Command | HerderStatus) -> DecodeError | None:
        if msg.k > self.world.k + self.reach:
            return DecodeError(
                f"a {msg.TYPE!r} for step {msg.k} while step {self.world.k} is open (plans reach "
                f"{self.reach} steps)",
                "implausible",
            )
        return None
