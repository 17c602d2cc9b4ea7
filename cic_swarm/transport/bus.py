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
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Final, Generic, Protocol, Self, TypeAlias, TypeVar

from cic_swarm.errors import ConfigError, RunError

__all__ = [
    "DEFAULT_CAPACITY",
    "Bus",
    "BusClosedError",
    "InMemoryBus",
    "InMemoryNetwork",
    "Inbox",
    "LivelinessEvent",
    "QueryHandler",
    "Queryable",
    "Received",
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

QueryHandler: TypeAlias = Callable[[str], bytes]
"""Answers a query (given the query's key expression) with a payload. Must be fast and thread-safe."""

T = TypeVar("T")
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

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ConfigError(f"subscription capacity must be a positive int, got {capacity!r}")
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
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._items:
                remaining = deadline - time.monotonic()
                if self._closed or remaining <= 0.0:
                    return None
                self._cond.wait(remaining)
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
    :meth:`Bus.subscribe_liveliness` (items are :class:`LivelinessEvent`).
    """

    def __init__(self, key: str, inbox: Inbox[T], on_close: Callable[[], None]) -> None:
        super().__init__(key, on_close)
        self._inbox = inbox

    @property
    def inbox(self) -> Inbox[T]:
        return self._inbox

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    def __len__(self) -> int:
        return len(self._inbox)

    def try_recv(self) -> T | None:
        """The oldest queued item, or ``None`` at once."""
        return self._inbox.try_recv()

    def recv(self, timeout_s: float) -> T | None:
        """The oldest item, waiting at most ``timeout_s``; ``None`` on timeout."""
        return self._inbox.recv(timeout_s)

    def drain(self, max_items: int | None = None) -> list[T]:
        """All queued items, oldest first."""
        return self._inbox.drain(max_items)

    def close(self) -> None:
        super().close()
        self._inbox.close()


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

    def subscribe(self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY) -> Subscription[Received]:
        """A pull subscription on ``key_expr`` (wildcards allowed)."""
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
        self, key_expr: str, *, history: bool = True, capacity: int = DEFAULT_CAPACITY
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


def wait_roster(bus: Bus, expected: Iterable[str], timeout_s: float) -> set[str]:
    """Wait until every key in ``expected`` is alive on ``bus``; return those still missing at the deadline.

    Event driven: one liveliness subscription (with history) on the keys' common prefix, so it neither polls
    the network nor misses a token that appears between two polls.
    """
    wanted = {validate_key_expr(k, wildcards=False) for k in expected}
    if not wanted:
        return set()
    deadline = time.monotonic() + max(0.0, timeout_s)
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
            remaining = deadline - time.monotonic()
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
class InMemoryNetwork:
    """A shared, thread-safe "network": every :class:`InMemoryBus` made by :meth:`bus` sees the others.

    Use one network per simulated run; give each participant (world, agent, CLI) its own bus handle, so that
    closing one handle removes exactly that participant's subscriptions, queryables and tokens.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.RLock())
        self._subs: list[tuple[str, Inbox[Received], InMemoryBus]] = []
        self._routes: dict[str, list[Inbox[Received]]] = {}  # key -> matching inboxes; reset on (un)subscribe
        self._live_subs: list[tuple[str, Inbox[LivelinessEvent], InMemoryBus]] = []
        self._queryables: list[tuple[str, QueryHandler, InMemoryBus, int]] = []
        self._tokens: dict[int, tuple[str, InMemoryBus]] = {}
        self._token_count: collections.Counter[str] = collections.Counter()
        self._next_id = 0
        self.published = 0
        """Number of publications (for statistics)."""

    def bus(self, name: str = "") -> InMemoryBus:
        """A new participant handle."""
        return InMemoryBus(self, name=name)

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id

    # All the methods below are called by InMemoryBus with its own checks done.
    def _publish(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.published += 1
            route = self._routes.get(key)
            if route is None:
                route = self._routes[key] = [
                    inbox for expr, inbox, _ in self._subs if key_intersects(expr, key)
                ]
            for inbox in route:
                inbox.put((key, payload))

    def _subscribe(self, expr: str, inbox: Inbox[Received], owner: InMemoryBus) -> Callable[[], None]:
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
        for expr, inbox, _ in self._live_subs:
            if key_intersects(expr, key):
                inbox.put(LivelinessEvent(key, alive))

    def _roster(self, expr: str) -> set[str]:
        with self._cond:
            return {k for k in self._token_count if key_intersects(expr, k)}

    def _subscribe_liveliness(
        self, expr: str, inbox: Inbox[LivelinessEvent], owner: InMemoryBus, *, history: bool
    ) -> Callable[[], None]:
        entry = (expr, inbox, owner)
        with self._cond:
            if history:  # atomically with the registration: no event can slip between the two
                for key in sorted(self._token_count):
                    if key_intersects(expr, key):
                        inbox.put(LivelinessEvent(key, True))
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
        self._check_open()
        validate_key_expr(key, wildcards=False)
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        self._network._publish(key, bytes(payload))

    def subscribe(self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY) -> Subscription[Received]:
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[Received] = Inbox(capacity)
        sub = Subscription(key_expr, inbox, self._network._subscribe(key_expr, inbox, self))
        self._track(sub)
        return sub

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
        self, key_expr: str, *, history: bool = True, capacity: int = DEFAULT_CAPACITY
    ) -> Subscription[LivelinessEvent]:
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[LivelinessEvent] = Inbox(capacity)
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
