"""The message bus interface, and an in-memory bus with the semantics of the Zenoh one.

Everything above the transport (world, agents, CLI) talks to a :class:`Bus`. There are two implementations:
:class:`InMemoryBus` here (tests, ``cic-swarm sim``) and :class:`~cic_swarm.transport.zenoh_bus.ZenohBus`.
Both follow the same rules, and ``tests/unit/test_bus_memory.py`` / ``tests/integration/test_zenoh_bus.py``
hold them to it:

- **Pull, never push.** :meth:`Bus.subscribe` returns a :class:`Subscription`, a bounded FIFO the caller
  drains in its own loop (``try_recv``, ``recv(timeout_s)``, ``drain``). Nothing of the caller runs on a
  network thread. When a subscription is full the *oldest* sample is dropped and counted in ``dropped``: a
  stalled consumer never stalls the network (a full Zenoh FIFO channel would block the session's receive
  thread, and every other subscription with it).
- **One event stream per process.** Given a ``sink`` (a :class:`Channel` of an :class:`EventInbox`), a
  subscription delivers into the process's single inbox instead: every subscription of the process is one
  channel of it (its own capacity and drop count), and the process waits on all of them with one blocking
  :meth:`EventInbox.next`, oldest event first. No polling loops.
- **Time** goes through an injected :class:`~cic_swarm.runtime.clock.Clock` (default: the wall clock).
- **Key expressions** follow Zenoh: ``/``-separated non-empty chunks; ``*`` matches exactly one chunk, ``**``
  zero or more; neither matches a *verbatim* chunk (one starting with ``@``, like ``@v1``). ``$*`` sub-chunk
  wildcards are not used by cic_swarm and are rejected. Publications, queryables and tokens use concrete
  keys; subscriptions, gets and rosters may use wildcards.
- **Delivery** goes to every matching subscription, including the publisher's own (Zenoh's default locality).
- **Liveliness**: :meth:`Bus.declare_token` keeps a key alive until the token or the bus is closed;
  :meth:`Bus.roster` lists live keys; :meth:`Bus.subscribe_liveliness` delivers :class:`LivelinessEvent`
  put/delete events (with ``history``, the tokens alive at declaration first).
- **Every wait is bounded**: ``recv``, ``get``, ``wait_matching`` and ``wait_roster`` take a timeout.
"""

from __future__ import annotations

import collections
import functools
import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Generic, Protocol, Self, TypeAlias, TypeVar

from cic_swarm.errors import ConfigError, RunError
from cic_swarm.runtime.clock import Clock, WallClock

__all__ = [
    "DEFAULT_CAPACITY",
    "Batches",
    "Bus",
    "BusClosedError",
    "Channel",
    "EventInbox",
    "InMemoryBus",
    "InMemoryNetwork",
    "Inbox",
    "LivelinessEvent",
    "QueryHandler",
    "Queryable",
    "Received",
    "Sink",
    "Stamped",
    "Subscription",
    "Token",
    "TransportError",
    "key_intersects",
    "validate_key_expr",
    "wait_roster",
]

_log = logging.getLogger(__name__)

DEFAULT_CAPACITY: Final = 4096
"""Default subscription capacity: 40 s of one 100 Hz topic, far more than a healthy consumer ever holds."""

Received: TypeAlias = tuple[str, bytes]
"""One sample: the concrete key it was published on, and its payload."""
Stamped: TypeAlias = tuple[str, bytes, int | None]
"""One sample of :meth:`Bus.subscribe_batches`: key, payload, and the time the network stamped on it (ns since
the UNIX epoch: a Zenoh router's timestamp of when it received it), or None where it has none."""

Deliver: TypeAlias = "Callable[[Sink[Any], Any, str, str], None]"
"""A simulated network's delivery: ``deliver(sink, item, sender, receiver)`` (see InMemoryNetwork.deliver)."""

QueryHandler: TypeAlias = Callable[[str], bytes]
"""Answers a query (given the query's key expression) with a payload. Must be fast and thread-safe."""

T = TypeVar("T")
T_contra = TypeVar("T_contra", contravariant=True)
E = TypeVar("E")


class TransportError(RunError):
    """The bus failed: a session could not be opened, a publication or declaration was refused."""


class BusClosedError(TransportError):
    """An operation was attempted on a closed bus."""


@dataclass(frozen=True)
class LivelinessEvent:
    """A liveliness change: ``key`` appeared (``alive``) or disappeared (not ``alive``)."""

    key: str
    alive: bool


# ---------------------------------------------------------------------------------------------------------
# Key expressions
# ---------------------------------------------------------------------------------------------------------
_FORBIDDEN: Final = frozenset("#?$")


def validate_key_expr(expr: str, *, wildcards: bool = True) -> str:
    """Return ``expr`` if it is a canonical key expression (concrete if not ``wildcards``).

    Raises
    ------
    ConfigError
        Naming what is wrong: empty chunk, forbidden character, a ``*`` inside a chunk, a non-canonical
        ``**/**`` or ``**/*``, or any wildcard where a concrete key is required.
    """
    if not isinstance(expr, str):
        raise ConfigError(f"key expression must be a str, got {type(expr).__name__}")
    chunks = expr.split("/")
    if any(c == "" for c in chunks):
        raise ConfigError(f"invalid key expression {expr!r}: empty chunk (or leading/trailing '/')")
    bad = _FORBIDDEN.intersection(expr)
    if bad:
        raise ConfigError(f"invalid key expression {expr!r}: forbidden character(s) {sorted(bad)}")
    for j, chunk in enumerate(chunks):
        if "*" in chunk and chunk not in ("*", "**"):
            raise ConfigError(f"invalid key expression {expr!r}: '*' may only form a whole chunk")
        if chunk == "**" and j + 1 < len(chunks) and chunks[j + 1] in ("*", "**"):
            raise ConfigError(f"invalid key expression {expr!r}: not canonical (write '*/**', not '**/*')")
        if not wildcards and chunk in ("*", "**"):
            raise ConfigError(f"a concrete key is required here, got the wildcard expression {expr!r}")
    return expr


@functools.lru_cache(maxsize=4096)
def _concrete(key: str) -> str:
    """:func:`validate_key_expr` of a concrete key, remembered (a process publishes on a few keys, often)."""
    return validate_key_expr(key, wildcards=False)


@functools.lru_cache(maxsize=4096)
def key_intersects(a: str, b: str) -> bool:
    """Whether two (canonical) key expressions share at least one concrete key, as Zenoh defines it."""
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


def _chunk_match(x: str, y: str) -> bool:
    if x == y:
        return True
    if x == "*":
        return not y.startswith("@")
    if y == "*":
        return not x.startswith("@")
    return False


@functools.lru_cache(maxsize=16384)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    if a[0] == "**":
        # ** matches nothing (skip it) or swallows b's first chunk (unless verbatim) and stays
        return _intersects(a[1:], b) or (not b[0].startswith("@") and _intersects(a, b[1:]))
    if b[0] == "**":
        return _intersects(a, b[1:]) or (not a[0].startswith("@") and _intersects(a[1:], b))
    return _chunk_match(a[0], b[0]) and _intersects(a[1:], b[1:])


# ---------------------------------------------------------------------------------------------------------
# Pull handlers shared by both buses
# ---------------------------------------------------------------------------------------------------------
class Inbox(Generic[T]):
    """A thread-safe bounded FIFO that drops (and counts) its oldest item when full.

    :meth:`put` never blocks and never raises, so it is the only thing a network callback calls.
    """

    def __init__(self, capacity: int, clock: Clock | None = None) -> None:
        _check_capacity(capacity)
        self._clock: Clock = clock if clock is not None else WallClock()
        self._items: collections.deque[T] = collections.deque()
        self._capacity = capacity
        self._cond = threading.Condition(threading.Lock())
        self._received = 0
        self._dropped = 0
        self._closed = False

    @property
    def capacity(self) -> int:
        return self._capacity

    @property
    def received(self) -> int:
        """Items put since creation (including those dropped later)."""
        return self._received

    @property
    def dropped(self) -> int:
        """Items discarded because the inbox was full."""
        return self._dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item: T) -> None:
        with self._cond:
            if self._closed:
                return
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self._dropped += 1
            self._items.append(item)
            self._received += 1
            self._cond.notify()

    def try_recv(self) -> T | None:
        with self._cond:
            return self._items.popleft() if self._items else None

    def recv(self, timeout_s: float) -> T | None:
        """The next item, waiting at most ``timeout_s`` s; ``None`` on timeout or once closed and empty."""
        deadline = self._clock.now() + max(0.0, timeout_s)
        with self._cond:
            while not self._items:
                remaining = deadline - self._clock.now()
                if self._closed or remaining <= 0.0:
                    return None
                self._clock.wait(self._cond, remaining)
            return self._items.popleft()

    def drain(self, max_items: int | None = None) -> list[T]:
        """Every queued item (at most ``max_items``), oldest first, without waiting."""
        with self._cond:
            n = len(self._items) if max_items is None else min(max_items, len(self._items))
            return [self._items.popleft() for _ in range(n)]

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def _check_capacity(capacity: object) -> None:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ConfigError(f"subscription capacity must be a positive int, got {capacity!r}")


class Sink(Protocol[T_contra]):
    """Where a subscription delivers: :meth:`put` never blocks and never raises (a network callback calls it)."""

    def put(self, item: T_contra) -> None: ...

    def close(self) -> None: ...


class Channel(Generic[T]):
    """One source of an :class:`EventInbox` (one subscription): its own capacity and counters.

    When the channel holds ``capacity`` undelivered items, its *oldest* is dropped (and counted), so a flood
    on one key never evicts the events of another.
    """

    def __init__(self, inbox: EventInbox, tag: str, capacity: int) -> None:
        _check_capacity(capacity)
        self.inbox = inbox
        self.tag = tag
        self.capacity = capacity
        self.queued = 0
        self.received = 0
        self.dropped = 0
        self.closed = False
        self.put = functools.partial(inbox._put, self)  # type: ignore[method-assign]  # one call, not two

    def put(self, item: T) -> None:
        self.inbox._put(self, item)

    def close(self) -> None:
        self.closed = True

    def __repr__(self) -> str:
        return f"Channel({self.tag!r}, queued={self.queued}, dropped={self.dropped})"


class EventInbox:
    """The one event stream of a process: a FIFO fed by many channels, drained by one :meth:`next`.

    Thread-safe: channels are fed from network threads, :meth:`next` runs in the process's own loop. Every
    wait is bounded and goes through the process's clock.
    """

    def __init__(self, clock: Clock | None = None) -> None:
        self.clock: Clock = clock if clock is not None else WallClock()
        self._items: collections.deque[tuple[Channel[Any], Any]] = collections.deque()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._waiting = 0  # threads in next(): a put notifies only then (the common case has none)
        self._closed = False
        self.channels: list[Channel[Any]] = []

    def channel(self, tag: str, capacity: int = DEFAULT_CAPACITY) -> Channel[Any]:
        """A new source (one per subscription), tagged so the process knows what arrived where."""
        ch: Channel[Any] = Channel(self, tag, capacity)
        self.channels.append(ch)
        return ch

    def _put(self, channel: Channel[Any], item: Any) -> None:
        with self._lock:
            if self._closed or channel.closed:
                return
            if channel.queued >= channel.capacity:
                self._drop_oldest(channel)
            self._items.append((channel, item))
            channel.queued += 1
            channel.received += 1
            if self._waiting:
                self._cond.notify()

    def _drop_oldest(self, channel: Channel[Any]) -> None:
        for j, (ch, _item) in enumerate(self._items):
            if ch is channel:
                del self._items[j]
                channel.queued -= 1
                channel.dropped += 1
                return

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def __bool__(self) -> bool:
        """Whether an event is queued (a hint without the lock: the deque's own truth is atomic)."""
        return bool(self._items)

    def try_next(self) -> tuple[Channel[Any], Any] | None:
        """The oldest event, or ``None`` at once."""
        with self._lock:
            if not self._items:
                return None
            ch, item = self._items.popleft()
            ch.queued -= 1
            return ch, item

    def next(self, timeout_s: float) -> tuple[Channel[Any], Any] | None:
        """The oldest event, waiting at most ``timeout_s`` of the clock's time; ``None`` on timeout or once
        closed and empty."""
        deadline = self.clock.now() + max(0.0, timeout_s)
        with self._cond:
            while not self._items:
                remaining = deadline - self.clock.now()
                if self._closed or remaining <= 0.0:
                    return None
                self._waiting += 1
                try:
                    self.clock.wait(self._cond, remaining)
                finally:
                    self._waiting -= 1
            ch, item = self._items.popleft()
            ch.queued -= 1
            return ch, item

    @property
    def dropped(self) -> int:
        """Events dropped by all channels (each channel was full)."""
        return sum(ch.dropped for ch in self.channels)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _Handle:
    """Something declared on a bus, undeclared by ``close()`` (idempotent) or on context exit."""

    def __init__(self, key: str, on_close: Callable[[], None]) -> None:
        self._key = key
        self._on_close: Callable[[], None] | None = on_close
        self._lock = threading.Lock()

    @property
    def key(self) -> str:
        """The key expression this was declared on."""
        return self._key

    @property
    def closed(self) -> bool:
        return self._on_close is None

    def close(self) -> None:
        with self._lock:
            on_close, self._on_close = self._on_close, None
        if on_close is not None:
            on_close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Subscription(_Handle, Generic[T]):
    """A pull handler: a bounded FIFO of received items, drained by the caller.

    Created by :meth:`Bus.subscribe` (items are :data:`Received` ``(key, payload)`` pairs) and
    :meth:`Bus.subscribe_liveliness` (items are :class:`LivelinessEvent`). A subscription made with a
    ``sink`` delivers into that :class:`Channel` of a process's :class:`EventInbox` (read the inbox, not the
    subscription).
    """

    def __init__(self, key: str, inbox: Inbox[T] | Channel[T], on_close: Callable[[], None]) -> None:
        super().__init__(key, on_close)
        self._inbox = inbox

    @property
    def inbox(self) -> Inbox[T]:
        if not isinstance(self._inbox, Inbox):
            raise TransportError(f"the subscription on {self.key!r} delivers into a process inbox")
        return self._inbox

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    def __len__(self) -> int:
        return self._inbox.queued if isinstance(self._inbox, Channel) else len(self._inbox)

    def try_recv(self) -> T | None:
        """The oldest queued item, or ``None`` at once."""
        return self.inbox.try_recv()

    def recv(self, timeout_s: float) -> T | None:
        """The oldest item, waiting at most ``timeout_s``; ``None`` on timeout."""
        return self.inbox.recv(timeout_s)

    def drain(self, max_items: int | None = None) -> list[T]:
        """All queued items, oldest first."""
        return self.inbox.drain(max_items)

    def close(self) -> None:
        super().close()
        self._inbox.close()


class Batches(_Handle):
    """A subscription read in batches, for a consumer that must cost the network's other processes as little
    as it can (a recorder): samples queue inside the transport with nothing of this process run per sample,
    and :meth:`take` hands over everything queued, oldest first. A full queue drops its oldest samples
    (``capacity``: a consumer that falls that far behind loses history, the run never waits for it)."""

    def __init__(self, key: str, take: Callable[[int], list[Stamped]], on_close: Callable[[], None]) -> None:
        super().__init__(key, on_close)
        self._take = take

    def take(self, max_items: int = 1 << 16) -> list[Stamped]:
        """Every sample queued now (at most ``max_items``), oldest first; an empty list at once if none."""
        return [] if self.closed else self._take(max_items)


class Token(_Handle):
    """A liveliness token: its key is in every roster until it is closed (or its bus closes or dies)."""


class Queryable(_Handle):
    """A declared queryable; ``close()`` stops answering."""


# ---------------------------------------------------------------------------------------------------------
# The interface
# ---------------------------------------------------------------------------------------------------------
class Bus(Protocol):
    """What the world, the agents and the CLI need from a network (see the module docstring)."""

    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        """Send ``payload`` on the concrete ``key``; ``block`` selects congestion control BLOCK (ctl)."""
        ...

    def subscribe(
        self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY, sink: Channel[Received] | None = None
    ) -> Subscription[Received]:
        """A pull subscription on ``key_expr`` (wildcards allowed); into ``sink`` if given."""
        ...

    def subscribe_batches(self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY) -> Batches:
        """A batch subscription on ``key_expr`` (:class:`Batches`): no callback per sample."""
        ...

    def declare_queryable(self, key: str, handler: QueryHandler) -> Queryable:
        """Answer ``get`` on ``key`` with ``handler(query_key)``; the handler must be fast and thread-safe."""
        ...

    def get(self, key: str, timeout_s: float) -> bytes | None:
        """One query: the first successful reply, or ``None`` if nobody answers within ``timeout_s``."""
        ...

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on the concrete ``key``."""
        ...

    def roster(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        """The keys of the live tokens matching ``key_expr``."""
        ...

    def subscribe_liveliness(
        self,
        key_expr: str,
        *,
        history: bool = True,
        capacity: int = DEFAULT_CAPACITY,
        sink: Channel[LivelinessEvent] | None = None,
    ) -> Subscription[LivelinessEvent]:
        """Liveliness put/delete events on ``key_expr``; with ``history``, the live tokens first."""
        ...

    def wait_matching(self, key: str, timeout_s: float) -> bool:
        """Wait until some subscriber matches ``key`` (so a first publication is not lost); ``False`` on
        timeout."""
        ...

    def prepare(self, key: str) -> None:
        """Declare the publisher of the concrete ``key`` now, so that the first :meth:`publish` on it is as
        fast as the others (call it while joining, not in a deadline)."""
        ...

    def wait_roster(self, expected: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every key of ``expected`` has a live token; return the missing ones (empty = all)."""
        ...

    def close(self) -> None:
        """Undeclare everything and leave the network. Idempotent."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


def _common_prefix(keys: Iterable[str]) -> str:
    split = [k.split("/") for k in keys]
    prefix: list[str] = []
    for chunks in zip(*split, strict=False):
        if any(c != chunks[0] for c in chunks):
            break
        prefix.append(chunks[0])
    return "/".join(prefix)


def wait_roster(bus: Bus, expected: Iterable[str], timeout_s: float, clock: Clock | None = None) -> set[str]:
    """Wait until every key in ``expected`` is alive on ``bus``; return those still missing at the deadline.

    Event driven: one liveliness subscription (with history) on the keys' common prefix, so it neither polls
    the network nor misses a token that appears between two polls.
    """
    wanted = {validate_key_expr(k, wildcards=False) for k in expected}
    if not wanted:
        return set()
    clock = clock if clock is not None else WallClock()
    deadline = clock.now() + max(0.0, timeout_s)
    prefix = _common_prefix(wanted)
    exprs = (
        [prefix if prefix in wanted and len(wanted) == 1 else f"{prefix}/**"] if prefix else sorted(wanted)
    )
    subs = [bus.subscribe_liveliness(e, history=True) for e in exprs]
    alive: set[str] = set()

    def apply(event: LivelinessEvent) -> None:
        if event.alive:
            alive.add(event.key)
        else:
            alive.discard(event.key)

    try:
        while True:
            for sub in subs:
                for event in sub.drain():
                    apply(event)
            missing = wanted - alive
            remaining = deadline - clock.now()
            if not missing or remaining <= 0.0:
                return missing
            # Block on the first subscription; with several, in short slices so the others are drained too.
            first = subs[0].recv(min(remaining, 0.05) if len(subs) > 1 else remaining)
            if first is not None:
                apply(first)
    finally:
        for sub in subs:
            sub.close()


# ---------------------------------------------------------------------------------------------------------
# In-memory implementation
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Route:
    """The subscriptions a concrete key reaches: their sinks, and the names of their participants."""

    sinks: tuple[Sink[Any], ...]
    receivers: tuple[str, ...]


class InMemoryNetwork:
    """A shared, thread-safe "network": every :class:`InMemoryBus` made by :meth:`bus` sees the others.

    Use one network per simulated run; give each participant (world, agent, CLI) its own bus handle, so that
    closing one handle removes exactly that participant's subscriptions, queryables and tokens.
    """

    def __init__(self, *, objects: bool = False) -> None:
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._subs: list[tuple[str, Sink[Any], InMemoryBus]] = []
        self._routes: dict[str, _Route] = {}  # key -> its matching sinks; reset on (un)subscribe
        self._live_subs: list[tuple[str, Sink[LivelinessEvent], InMemoryBus]] = []
        self._queryables: list[tuple[str, QueryHandler, InMemoryBus, int]] = []
        self._tokens: dict[int, tuple[str, InMemoryBus]] = {}
        self._token_count: collections.Counter[str] = collections.Counter()
        self._next_id = 0
        self.published = 0
        """Number of publications (for statistics)."""
        self.deliver: Deliver | None = None
        """If set, every sample goes through it instead of straight into the subscriber's sink (a simulated
        network: :class:`~cic_swarm.runtime.loop.VirtualRun` delays or drops it on virtual time)."""
        self.objects = objects
        """Whether publications may carry message objects instead of bytes (in-process runs skip encoding)."""
        self.ready: collections.deque[tuple[tuple[Sink[Any], ...], Any]] | None = None
        """If set, every publication and roster change is appended to it as ``(sinks, item)`` — the sinks it
        reaches, in order — instead of going through :attr:`deliver` (a simulated network that delivers at
        once: no call, no lock per sample)."""

    def bus(self, name: str = "") -> InMemoryBus:
        """A new participant handle."""
        return InMemoryBus(self, name=name)

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id

    # All the methods below are called by InMemoryBus with its own checks done.
    def _publish(self, sender: InMemoryBus, key: str, payload: object) -> None:
        if sender._closed:
            raise BusClosedError(f"{sender!r} is closed")
        ready = self.ready
        if ready is not None:  # a virtual run: every participant in the run's one thread
            self.published += 1
            route = self._routes.get(key)
            sinks = self._sinks(key) if route is None else route.sinks
            if sinks:
                ready.append((sinks, (key, payload)))  # (one item for every receiver: it is never mutated)
            return
        with self._lock:
            self.published += 1
            route = self._routes.get(key)
            if route is None:
                route = self._routes[key] = self._route(key)
            item = (key, payload)
            if self.deliver is None:
                for sink in route.sinks:
                    sink.put(item)
            else:
                deliver = self.deliver
                for sink, receiver in zip(route.sinks, route.receivers, strict=True):
                    deliver(sink, item, sender.name, receiver)

    def _sinks(self, key: str) -> tuple[Sink[Any], ...]:
        """The sinks of the subscriptions ``key`` reaches (remembered until the subscriptions change)."""
        route = self._routes.get(key)
        if route is None:
            with self._lock:
                route = self._routes[key] = self._route(key)
        return route.sinks

    def _route(self, key: str) -> _Route:
        _concrete(key)  # (publications are on concrete keys: checked once per key and subscription change)
        matching = [(sink, owner.name) for expr, sink, owner in self._subs if key_intersects(expr, key)]
        return _Route(tuple(s for s, _ in matching), tuple(n for _, n in matching))

    def _subscribe(self, expr: str, inbox: Sink[Received], owner: InMemoryBus) -> Callable[[], None]:
        entry = (expr, inbox, owner)
        with self._cond:
            self._subs.append(entry)
            self._routes.clear()
            self._cond.notify_all()
        return functools.partial(self._remove, self._subs, entry)

    def _remove(self, registry: list[E], entry: E) -> None:
        with self._cond:
            if entry in registry:
                registry.remove(entry)
            self._routes.clear()
            self._cond.notify_all()

    def _matching(self, key: str) -> bool:
        return any(key_intersects(expr, key) for expr, _, _ in self._subs)

    def _wait_matching(self, key: str, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._matching(key), timeout=max(0.0, timeout_s))

    def _declare_queryable(self, key: str, handler: QueryHandler, owner: InMemoryBus) -> Callable[[], None]:
        with self._cond:
            entry = (key, handler, owner, self._new_id())
            self._queryables.append(entry)
        return functools.partial(self._remove, self._queryables, entry)

    def _handlers(self, key: str) -> list[QueryHandler]:
        with self._cond:
            return [h for expr, h, _, _ in self._queryables if key_intersects(expr, key)]

    def _declare_token(self, key: str, owner: InMemoryBus) -> Callable[[], None]:
        with self._cond:
            token_id = self._new_id()
            self._tokens[token_id] = (key, owner)
            self._token_count[key] += 1
            if self._token_count[key] == 1:
                self._notify_live(key, alive=True)
            self._cond.notify_all()
        return functools.partial(self._undeclare_token, token_id)

    def _undeclare_token(self, token_id: int) -> None:
        with self._cond:
            entry = self._tokens.pop(token_id, None)
            if entry is None:
                return
            key = entry[0]
            self._token_count[key] -= 1
            if self._token_count[key] == 0:
                del self._token_count[key]
                self._notify_live(key, alive=False)
            self._cond.notify_all()

    def _notify_live(self, key: str, *, alive: bool) -> None:
        for expr, inbox, owner in self._live_subs:
            if key_intersects(expr, key):
                self._put_live(inbox, owner, LivelinessEvent(key, alive))

    def _put_live(self, inbox: Sink[LivelinessEvent], owner: InMemoryBus, event: LivelinessEvent) -> None:
        """A roster change, through the :attr:`deliver` hook when there is one (in order with the samples)."""
        if self.ready is not None:
            self.ready.append(((inbox,), event))
        elif self.deliver is None:
            inbox.put(event)
        else:
            self.deliver(inbox, event, "", owner.name)

    def _roster(self, expr: str) -> set[str]:
        with self._cond:
            return {k for k in self._token_count if key_intersects(expr, k)}

    def _subscribe_liveliness(
        self, expr: str, inbox: Sink[LivelinessEvent], owner: InMemoryBus, *, history: bool
    ) -> Callable[[], None]:
        entry = (expr, inbox, owner)
        with self._cond:
            if history:  # atomically with the registration: no event can slip between the two
                for key in sorted(self._token_count):
                    if key_intersects(expr, key):
                        self._put_live(inbox, owner, LivelinessEvent(key, True))
            self._live_subs.append(entry)
        return functools.partial(self._remove, self._live_subs, entry)


class InMemoryBus:
    """One participant's handle on an :class:`InMemoryNetwork`; a :class:`Bus`.

    Publication is synchronous: when :meth:`publish` returns, the sample is in every matching subscription,
    which makes in-process runs deterministic. ``block`` is accepted for interface parity (an in-memory
    publication never waits; a full subscription drops its oldest sample, exactly like the Zenoh bus).
    """

    def __init__(self, network: InMemoryNetwork | None = None, *, name: str = "") -> None:
        self._network = network if network is not None else InMemoryNetwork()
        self._name = name
        self._lock = threading.Lock()
        self._handles: list[_Handle] = []
        self._closed = False

    def __repr__(self) -> str:
        return f"InMemoryBus({self._name!r}{', closed' if self._closed else ''})"

    @property
    def name(self) -> str:
        """The participant's name (who sends and receives, for a simulated network's delay model)."""
        return self._name

    @property
    def network(self) -> InMemoryNetwork:
        return self._network

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError(f"{self!r} is closed")

    def _track(self, handle: _Handle) -> None:
        with self._lock:
            self._handles = [h for h in self._handles if not h.closed]
            self._handles.append(handle)

    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        if type(payload) is not bytes:
            payload = self._payload(payload)
        self._network._publish(self, key, payload)  # (it checks the key, once per key and subscription)

    def poster(self) -> Callable[[str, object], None]:
        """``post(key, msg)``: publish a message object on the concrete ``key`` — what :meth:`publish` does with
        an object, in one call (an in-process network, ``objects``, only)."""
        if not self._network.objects:
            raise TypeError(f"{self!r}: its network carries bytes only, not message objects")
        return functools.partial(self._network._publish, self)

    def _payload(self, payload: object) -> Any:
        """What goes on the network for a payload that is not ``bytes``: its bytes, or (in-process) the
        object itself."""
        if isinstance(payload, bytearray | memoryview):
            return bytes(payload)
        if self._network.objects:
            return payload
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")

    def subscribe(
        self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY, sink: Channel[Received] | None = None
    ) -> Subscription[Received]:
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[Received] | Channel[Received] = sink if sink is not None else Inbox(capacity)
        sub = Subscription(key_expr, inbox, self._network._subscribe(key_expr, inbox, self))
        self._track(sub)
        return sub

    def subscribe_batches(self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY) -> Batches:
        sub = self.subscribe(key_expr, capacity=capacity)  # (in memory: no network time stamps)

        def take(max_items: int) -> list[Stamped]:
            return [(key, payload, None) for key, payload in sub.drain(max_items)]

        batches = Batches(key_expr, take, sub.close)
        self._track(batches)
        return batches

    def declare_queryable(self, key: str, handler: QueryHandler) -> Queryable:
        self._check_open()
        validate_key_expr(key, wildcards=False)
        q = Queryable(key, self._network._declare_queryable(key, handler, self))
        self._track(q)
        return q

    def get(self, key: str, timeout_s: float) -> bytes | None:
        self._check_open()
        validate_key_expr(key)
        for handler in self._network._handlers(key):
            try:
                reply = handler(key)
            except Exception:
                # A queryable's failure is the replier's problem: Zenoh turns it into an error reply.
                _log.exception("queryable handler for %r failed", key)
                continue
            if isinstance(reply, bytes | bytearray | memoryview):
                return bytes(reply)
            _log.error("queryable handler for %r returned %s, not bytes", key, type(reply).__name__)
        return None

    def declare_token(self, key: str) -> Token:
        self._check_open()
        validate_key_expr(key, wildcards=False)
        token = Token(key, self._network._declare_token(key, self))
        self._track(token)
        return token

    def roster(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        self._check_open()
        validate_key_expr(key_expr)
        return self._network._roster(key_expr)

    def subscribe_liveliness(
        self,
        key_expr: str,
        *,
        history: bool = True,
        capacity: int = DEFAULT_CAPACITY,
        sink: Channel[LivelinessEvent] | None = None,
    ) -> Subscription[LivelinessEvent]:
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[LivelinessEvent] | Channel[LivelinessEvent] = (
            sink if sink is not None else Inbox(capacity)
        )
        undeclare = self._network._subscribe_liveliness(key_expr, inbox, self, history=history)
        sub = Subscription(key_expr, inbox, undeclare)
        self._track(sub)
        return sub

    def wait_matching(self, key: str, timeout_s: float) -> bool:
        self._check_open()
        validate_key_expr(key, wildcards=False)
        return self._network._wait_matching(key, timeout_s)

    def prepare(self, key: str) -> None:
        self._check_open()
        validate_key_expr(key, wildcards=False)

    def wait_roster(self, expected: Iterable[str], timeout_s: float) -> set[str]:
        self._check_open()
        return wait_roster(self, expected, timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
        for handle in handles:
            handle.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
