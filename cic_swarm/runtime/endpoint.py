"""A process's one event stream: its subscriptions, decoded and checked in one place, and its publications.

Every subscription of a process delivers into one :class:`~cic_swarm.transport.bus.EventInbox` (the network
callbacks only enqueue); :meth:`Endpoint.next` pops the oldest sample, decodes and validates it against the
message type its key carries and the scenario's limits — and a herder's message against the herder id of its
key (a pair, command, measurement or status of herder j on herder i's key is rejected: ``identity``) —, and
returns it as an event — or counts it by reason,
logs it once per key, and goes on waiting. Nothing that failed validation ever reaches a process.

Events are ``(key, message)`` pairs for samples and :class:`~cic_swarm.transport.bus.LivelinessEvent` for
roster changes; processes dispatch them by type.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self, TypeAlias

from cic_swarm.errors import DecodeError
from cic_swarm.runtime.clock import Clock
from cic_swarm.transport.bus import (
    DEFAULT_CAPACITY,
    Bus,
    Channel,
    EventInbox,
    LivelinessEvent,
    Subscription,
)
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Limits, Message, decode

__all__ = ["Endpoint", "Event"]

log = logging.getLogger("cic_swarm.endpoint")

Event: TypeAlias = "tuple[str, Message] | LivelinessEvent"
"""What a process receives: a validated message with the key it came on, or a liveliness change."""


@dataclass(frozen=True)
class _Route:
    expect: tuple[type[Message], ...]  # the message types this subscription may carry
    liveliness: bool = False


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
        self._key_ids: dict[str, int | None] = {}
        self._logged: set[str] = set()
        network = getattr(bus, "network", None)
        self._objects = bool(getattr(network, "objects", False))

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

    # -- receiving --------------------------------------------------------------------------------------
    def next(self, timeout_s: float) -> Event | None:
        """The next valid event, waiting at most ``timeout_s`` of the clock; ``None`` on timeout."""
        deadline = self.clock.now() + max(0.0, timeout_s)
        while True:
            got = self.inbox.next(deadline - self.clock.now())
            if got is None:
                return None
            event = self.accept(*got)
            if event is not None:
                return event

    def try_next(self) -> Event | None:
        """The next valid event already queued, or ``None`` at once."""
        while True:
            got = self.inbox.try_next()
            if got is None:
                return None
            event = self.accept(*got)
            if event is not None:
                return event

    def accept(self, channel: Channel[Any], item: Any) -> Event | None:
        """The event of one sample of ``channel`` — decoded and checked — or None (rejected, ignored)."""
        route = self._routes[channel]
        if route.liveliness:
            return item if isinstance(item, LivelinessEvent) else None
        key, payload = item
        if key in self._ignored:
            return None
        if not isinstance(payload, bytes):  # an in-process run hands message objects over, already valid
            if isinstance(payload, route.expect):
                return key, payload
            self._reject(key, DecodeError(f"unexpected {type(payload).__name__} on {key}", reason="type"))
            return None
        try:
            msg = decode(payload, run=self.run, limits=self.limits)
        except DecodeError as exc:
            self._reject(key, exc)
            return None
        herder = getattr(msg, "herder", None)
        if herder is not None and self._key_herder(key) not in (None, herder):
            self._reject(
                key, DecodeError(f"a {msg.TYPE!r} of herder {herder} on the key {key}", reason="identity")
            )
            return None
        if not isinstance(msg, route.expect):
            names = ", ".join(t.TYPE for t in route.expect)
            self._reject(
                key, DecodeError(f"a {msg.TYPE!r} message on {key} (expected {names})", reason="type")
            )
            return None
        return key, msg

    def _key_herder(self, key: str) -> int | None:
        """The herder id of a ``…/herder/<i>/…`` key (remembered per key), or None for any other key."""
        try:
            return self._key_ids[key]
        except KeyError:
            try:
                i: int | None = self.keys.parse_herder_key(key)[1]
            except DecodeError:
                i = None
            if len(self._key_ids) < 4096:
                self._key_ids[key] = i
            return i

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
        self.bus.publish(key, msg if self._objects else msg.encode(), block=block)  # type: ignore[arg-type]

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
