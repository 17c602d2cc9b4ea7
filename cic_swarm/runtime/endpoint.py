"""A process's one event stream: its subscriptions, decoded and checked in one place, and its publications.

Every subscription of a process delivers into one :class:`~cic_swarm.transport.bus.EventInbox` (the network
callbacks only enqueue); :meth:`Endpoint.next` pops the oldest sample, decodes and validates it against the
message type its key carries and the scenario's limits, then against the authority of its key
(:func:`~cic_swarm.runtime.authority.check_key`: the key family's one message type, the key's run, the key's
herder id — a pair, command, measurement or status of herder j on herder i's key is rejected as
``identity``) and the process's plausibility checks (:meth:`Endpoint.add_check`), and returns it as an event —
or counts it by reason, logs it once per key, and goes on waiting. Nothing that failed validation ever
reaches a process.

Events are ``(key, message)`` pairs for samples and :class:`~cic_swarm.transport.bus.LivelinessEvent` for
roster changes; processes dispatch them by type.

**The fault layer** (:meth:`Endpoint.inject_faults`, scenario ``[network]`` and partitions) sits here, on the
receiving side, between the bus and the process: each valid pair, command or measurement meets its link's
fate (:class:`~cic_swarm.core.faults.LinkFaults`, a function of the seed, the link and the step) — lost, held
for its latency on the process's clock, or delivered twice. A lost message becomes a :class:`Lost` notice, so
a process need not wait out a bounded deadline for a message the simulated network has already lost (what
keeps a lockstep run with 20 % loss at its pace, and equal to ``sim``). Counted per family and cause.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self, TypeAlias

from cic_swarm.core.faults import WORLD, LinkFaults
from cic_swarm.errors import DecodeError
from cic_swarm.runtime.authority import Plausibility, Rule, RuleBook, check_known_key
from cic_swarm.runtime.clock import Clock
from cic_swarm.transport.bus import (
    DEFAULT_CAPACITY,
    Bus,
    Channel,
    EventInbox,
    LivelinessEvent,
    Subscription,
    key_intersects,
)
from cic_swarm.transport.keys import Family, Keys, run_of
from cic_swarm.transport.messages import Command, Info, Limits, Measurement, Message, decode

__all__ = ["Endpoint", "Event", "Lost"]

log = logging.getLogger("cic_swarm.endpoint")


@dataclass(frozen=True)
class Lost:
    """A valid message the fault layer lost on its way to this process (``cause``: drop or partition).

    Only simulated faults produce it; a process may use it to stop waiting for that message, never its
    content."""

    key: str
    msg: Message
    cause: str


Event: TypeAlias = "tuple[str, Message] | LivelinessEvent | Lost"
"""What a process receives: a validated message with the key it came on, a liveliness change, or a notice of
a message the fault layer lost."""
_KeyInfo: TypeAlias = "tuple[tuple[Family, int | None] | None, str | None]"

_FAMILY: dict[type[Message], str] = {Info: "info", Command: "cmd", Measurement: "meas"}


@dataclass(frozen=True)
class _Route:
    expect: tuple[type[Message], ...]  # the message types this subscription may carry
    liveliness: bool = False
    types: frozenset[type[Message]] = field(init=False)  # the same, as a set (for ``type(msg) in``)
    known: dict[str, _Known] = field(init=False)  # key → what passes on it (see Endpoint.accept)

    def __post_init__(self) -> None:
        object.__setattr__(self, "types", frozenset(self.expect))
        object.__setattr__(self, "known", {})


@dataclass(frozen=True)
class _Known:
    """A message object on one key of one subscription that passes the key's authority and the subscription's
    types: exactly of type ``kind``, of run ``run``, naming ``herder`` (None: any) — learnt from the first
    such message; then the rules of the checks for ``kind``."""

    kind: type[Message]
    run: str | None
    herder: int | None
    rules: tuple[Rule, ...]


class Endpoint:
    """One process's view of the network (see the module docstring).

    Parameters
    ----------
    bus
        The network (Zenoh, or in memory).
    run
        The run id; messages of other runs are rejected.
    clock
        The process's clock: every wait of :meth:`next` is on it.
    limits
        The scenario's sizes, once known (set :attr:`limits` later if the scenario is fetched first).
    """

    def __init__(self, bus: Bus, run: str, clock: Clock, *, limits: Limits | None = None) -> None:
        self.bus = bus
        self.keys = Keys(run)
        self.run = self.keys.run
        self.clock = clock
        self.limits = limits
        self.inbox = EventInbox(clock)
        self.rejected: collections.Counter[str] = collections.Counter()
        """Rejected messages by reason (:attr:`cic_swarm.errors.DecodeError.reason`)."""
        self._routes: dict[Channel[Any], _Route] = {}
        self._subs: list[Subscription[Any]] = []
        self._ignored: set[str] = set()
        self._key_info: dict[str, _KeyInfo] = {}  # key → its family and run (remembered: a few keys, often)
        self._checks: list[Plausibility] = []
        self._rules: dict[type, tuple[Rule, ...]] = {}  # event type → the checks' rules for it
        self._logged: set[str] = set()
        network = getattr(bus, "network", None)
        self._objects = bool(getattr(network, "objects", False))
        poster = getattr(bus, "poster", None) if self._objects else None
        self._post: Callable[[str, Message], None] | None = poster() if poster is not None else None
        """Publishes a message object (an in-process network: the object itself, undecoded)."""
        self.faults: LinkFaults | None = None
        self.me = WORLD
        self.fault_counts: collections.Counter[str] = collections.Counter()
        """Messages the fault layer lost, delayed or duplicated, by ``family.what`` (e.g. ``info.drop``)."""
        self._families: frozenset[str] = frozenset()
        self._held: list[tuple[float, int, tuple[str, Message]]] = []
        self._seq = itertools.count()
        self.tap: Callable[[str, bytes, Message | None], None] | None = None
        """Sees every sample as it crosses this endpoint, as bytes with its message (None where it does not
        decode): a recording of this process's traffic — each one published, and each one received, whatever
        the checks say of it, but for its own publications coming back (Zenoh delivers them to the process's
        own matching subscriptions)."""
        self._heard_back: dict[str, bool] = {}
        self._echoes: collections.Counter[tuple[str, bytes]] = collections.Counter()

    def inject_faults(self, faults: LinkFaults, me: int, families: tuple[str, ...]) -> None:
        """Put the fault layer between the bus and this process (participant ``me``: a herder id, or
        :data:`~cic_swarm.core.faults.WORLD`), for the message ``families`` it receives as a participant (a
        process that only observes a family — the world counting the pairs — sees it as sent)."""
        self.faults = faults if faults.active else None
        self.me = me
        self._families = frozenset(families)

    # -- declarations -----------------------------------------------------------------------------------
    def subscribe(
        self, key_expr: str, *expect: type[Message], capacity: int = DEFAULT_CAPACITY, tag: str = ""
    ) -> Channel[Any]:
        """Receive the messages on ``key_expr``; any type not in ``expect`` is rejected (reason ``type``)."""
        if not expect:
            raise TypeError("subscribe needs at least one expected message type")
        channel = self.inbox.channel(tag or key_expr, capacity)
        self._subs.append(self.bus.subscribe(key_expr, capacity=capacity, sink=channel))
        self._routes[channel] = _Route(tuple(expect))
        return channel

    def subscribe_liveliness(self, key_expr: str, *, history: bool = True) -> Channel[Any]:
        """Receive the roster changes on ``key_expr`` (the live tokens first, with ``history``)."""
        channel = self.inbox.channel(f"alive:{key_expr}", DEFAULT_CAPACITY)
        self._subs.append(self.bus.subscribe_liveliness(key_expr, history=history, sink=channel))
        self._routes[channel] = _Route((), liveliness=True)
        return channel

    def ignore(self, key: str) -> None:
        """Drop samples on the concrete ``key`` undecoded (a process's own publications coming back)."""
        self._ignored.add(key)
        self._forget_known()

    # -- receiving --------------------------------------------------------------------------------------
    def next(self, timeout_s: float) -> Event | None:
        """The next valid event, waiting at most ``timeout_s`` of the clock; ``None`` on timeout."""
        clock = self.clock
        deadline = clock.now() + max(0.0, timeout_s)
        while True:
            if (held := self.release()) is not None:
                return held
            until = deadline if not self._held else min(deadline, self._held[0][0])
            got = self.inbox.next(until - clock.now())
            if got is None:
                if clock.now() >= deadline:
                    return self.release()
                continue
            event = self.accept(*got)
            if event is not None:
                return event

    def try_next(self) -> Event | None:
        """The next valid event already queued (or held and due), or ``None`` at once."""
        if (held := self.release()) is not None:
            return held
        while True:
            got = self.inbox.try_next()
            if got is None:
                return None
            event = self.accept(*got)
            if event is not None:
                return event

    def held_until(self) -> float | None:
        """When the next message the fault layer holds is due (``None``: it holds none)."""
        return self._held[0][0] if self._held else None

    def release(self) -> Event | None:
        """The oldest held message that is due now, or ``None``."""
        if self._held and self._held[0][0] <= self.clock.now():
            return heapq.heappop(self._held)[2]
        return None

    def accept(self, channel: Channel[Any], item: Any) -> Event | None:
        """The event of one sample of ``channel`` — decoded and checked — or None (rejected, ignored)."""
        route = self._routes[channel]
        if not route.liveliness:
            known = route.known.get(item[0])
            msg = item[1]
            if (  # an object of a kind already seen on this key: its authority decided as then
                known is not None
                and type(msg) is known.kind
                and msg.run == known.run
                and (known.herder is None or msg.herder == known.herder)  # type: ignore[union-attr]
            ):
                for rule in known.rules:
                    if (error := rule(item[0], msg)) is not None:
                        self._reject(item[0], error)
                        return None
                return item if self.faults is None else self._through_faults(item[0], msg)
            return self._accept_sample(route, item)
        if not isinstance(item, LivelinessEvent):
            return None
        for check in self._rules_for(LivelinessEvent):
            check(item.key, item)
        return item

    def _accept_sample(self, route: _Route, item: tuple[str, Any]) -> Event | None:
        """:meth:`accept` of a sample, in full: decoded (bytes), then the key's authority, the subscription's
        types, the plausibility checks and the fault layer."""
        key, payload = item
        if key in self._ignored:
            self._tap_received(key, payload, None)
            return None
        if isinstance(payload, bytes):
            try:
                msg = decode(payload, run=self.run, limits=self.limits)
            except DecodeError as exc:
                self._tap_received(key, payload, None)
                self._reject(key, exc)
                return None
            self._tap_received(key, payload, msg)
        else:  # an in-process run hands message objects over, already valid
            msg = payload
        info = self._key_info.get(key)
        if info is None:
            info = self._learn_key(key)
        error = self._key_error(info, key, msg, route)
        rules = self._rules_for(type(msg))
        if error is None and msg is payload and len(route.known) < 4096:  # next time: _Known
            route.known[key] = _Known(type(msg), info[1], None if info[0] is None else info[0][1], rules)
        for rule in rules:
            if error is not None:
                break
            error = rule(key, msg)
        if error is not None:
            self._reject(key, error)
            return None
        if self.faults is not None:
            return self._through_faults(key, msg)
        return item if msg is payload else (key, msg)

    @staticmethod
    def _key_error(info: _KeyInfo, key: str, msg: Message, route: _Route) -> DecodeError | None:
        """The authority rules of ``key`` (:func:`~cic_swarm.runtime.authority.check_known_key`), then the
        subscription's expected types, for ``msg``."""
        error = check_known_key(info[0], info[1], key, msg)
        if error is None and not isinstance(msg, route.expect):
            names = ", ".join(t.TYPE for t in route.expect)
            error = DecodeError(f"a {msg.TYPE!r} message on {key} (expected {names})", reason="type")
        return error

    def _through_faults(self, key: str, msg: Message) -> Event | None:
        """The fault layer: the message now, a :class:`Lost` notice, or None (held for its latency)."""
        family = _FAMILY.get(type(msg))
        if family is None or self.faults is None or family not in self._families:
            return key, msg
        sender = WORLD if family == "meas" else msg.herder  # type: ignore[union-attr]
        if sender == self.me:
            return key, msg
        fate = self.faults.fate(family, sender, self.me, msg.k)  # type: ignore[union-attr]
        if fate.copies == 0:
            self.fault_counts[f"{family}.{fate.cause}"] += 1
            return Lost(key, msg, fate.cause)
        if fate.copies > 1:
            self.fault_counts[f"{family}.duplicated"] += 1
        if fate.delay_s <= 0 and fate.copies == 1:
            return key, msg
        if fate.delay_s > 0:
            self.fault_counts[f"{family}.delayed"] += 1
        due = self.clock.now() + fate.delay_s
        for _ in range(fate.copies):
            heapq.heappush(self._held, (due, next(self._seq), (key, msg)))
        return None

    def _tap_received(self, key: str, payload: Any, msg: Message | None) -> None:
        if self.tap is None or not isinstance(payload, bytes):
            return
        echo = (key, payload)
        if echo in self._echoes:  # its own publication, tapped when it was sent
            self._echoes[echo] -= 1
            if self._echoes[echo] <= 0:
                del self._echoes[echo]
            return
        self.tap(key, payload, msg)

    def add_check(self, check: Plausibility) -> None:
        """Run ``check`` on every event this endpoint accepts, after the authority rules (a rejection is
        counted by its reason like any other). A :class:`~cic_swarm.runtime.authority.RuleBook` is asked for
        its rule for each type of event once, and that rule is called."""
        self._checks.append(check)
        self._rules.clear()
        self._forget_known()

    def _forget_known(self) -> None:
        for route in self._routes.values():
            route.known.clear()

    def _rules_for(self, kind: type) -> tuple[Rule, ...]:
        """What to call on an event of type ``kind``, in the order the checks were added (remembered)."""
        rules = self._rules.get(kind)
        if rules is not None:
            return rules
        out: list[Rule] = []
        for check in self._checks:
            if isinstance(check, RuleBook):
                rule = check.rule_for(kind)
                if rule is not None:
                    out.append(rule)
            else:
                out.append(check)
        self._rules[kind] = rules = tuple(out)
        return rules

    def _learn_key(self, key: str) -> _KeyInfo:
        """The key family of ``key`` with its herder id, and the key's run (remembered per key)."""
        info = (self.keys.family(key), run_of(key))
        if len(self._key_info) < 4096:
            self._key_info[key] = info
        return info

    def reject(self, key: str, exc: DecodeError) -> None:
        """Count (and log once per key) a message rejected after the endpoint delivered it."""
        self._reject(key, exc)

    def _reject(self, key: str, exc: DecodeError) -> None:
        self.rejected[exc.reason] += 1
        if key not in self._logged:
            self._logged.add(key)
            log.warning("rejected a message on %s: %s", key, exc)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def dropped(self, *tags: str) -> int:
        """Samples dropped because a channel was full (the channels with these tags, or all)."""
        return sum(ch.dropped for ch in self.inbox.channels if not tags or ch.tag in tags)

    # -- sending ----------------------------------------------------------------------------------------
    def publish(self, key: str, msg: Message, *, block: bool = False) -> None:
        """Send ``msg`` on ``key`` (encoded, or as the object itself on an in-process network)."""
        if self._post is not None:  # (an in-memory publication never waits: ``block`` makes no difference)
            self._post(key, msg)
            return
        data = msg.encode()
        if self.tap is not None:
            self.tap(key, data, msg)
            if self._hears(key):  # it comes back: not tapped twice
                if len(self._echoes) > 256:  # (bounded, should a transport not deliver them back)
                    self._echoes.clear()
                self._echoes[key, data] += 1
        self.bus.publish(key, data, block=block)

    def _hears(self, key: str) -> bool:
        """Whether a subscription of this endpoint matches ``key`` (its own publication comes back to it)."""
        hears = self._heard_back.get(key)
        if hears is None:
            hears = self._heard_back[key] = any(key_intersects(sub.key, key) for sub in self._subs)
        return hears

    # -- life cycle -------------------------------------------------------------------------------------
    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        self.inbox.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
