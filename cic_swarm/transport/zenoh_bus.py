"""The :class:`~cic_swarm.transport.bus.Bus` on Eclipse Zenoh (zenoh-python 1.10) — the only module that
imports zenoh.

How the pitfalls of runtime.md §5 are handled here:

- **Callbacks only enqueue.** Subscriptions use a :class:`zenoh.handlers.Callback` with ``indirect=False``
  whose whole body is the sink's ``put`` (:class:`~cic_swarm.transport.bus.Inbox` or a process inbox's
  :class:`~cic_swarm.transport.bus.Channel`: a lock, a deque append, a notify): it runs
  on the Zenoh receive thread, never blocks, never raises, and needs no extra Python thread. The caller drains
  the inbox in its own loop. Why not the Rust channels? A full :class:`~zenoh.handlers.FifoChannel` blocks the
  session's receive thread, which stalls *every* subscription of the session (measured: one full FIFO held
  back samples of another key); a :class:`~zenoh.handlers.RingChannel` drops silently, so drops could not be
  counted; and neither offers ``recv`` with a timeout. Default (``indirect=True``) Python callbacks run on a
  helper thread that keeps the interpreter from exiting if the session is not closed; ``indirect=False``
  does not, and :meth:`ZenohBus.close` undeclares everything anyway.
- **Zenoh's threads keep their Python thread state.** A callback on a thread Python did not start gets a
  thread state from ``PyGILState_Ensure`` and pyo3 frees it again at ``PyGILState_Release``: one created
  and destroyed per sample. The first callback on each Zenoh thread takes one more count of that state
  (:func:`_adopt_thread`), so it lives as long as the thread: the receive threads' CPU per lockstep round
  fell by ≈ 30 % (README, *Session 12*).
- **The first publication can be lost** if sent before the subscriber's declaration has propagated:
  :meth:`ZenohBus.wait_matching` polls the publisher's ``matching_status.matching``. ``matching_status``
  returns a ``MatchingStatus`` object (the type stub says ``bool``): it is *always truthy*, so its truthiness
  must never be tested.
- **Sessions are always closed**: :class:`ZenohBus` is a context manager and ``close()`` runs the undeclares
  and ``Session.close()`` in ``finally`` blocks.
- Control messages (``block=True``) use congestion control BLOCK; everything else DROP (the default), whose
  drops Zenoh never reports: receivers detect gaps from the k / round sequence numbers.
- Networking defaults are safe: listen on ``tcp/127.0.0.1:0`` only, multicast scouting off, gossip on.
"""

from __future__ import annotations

import ctypes
import json
import logging
import re
import socket
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Literal, Self, cast, get_args

import zenoh

from cic_swarm.errors import ConfigError
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.transport.bus import (
    DEFAULT_CAPACITY,
    Batches,
    BusClosedError,
    Channel,
    Inbox,
    LivelinessEvent,
    Queryable,
    QueryHandler,
    Received,
    Stamped,
    Subscription,
    Token,
    TransportError,
    validate_key_expr,
    wait_roster,
)
from cic_swarm.transport.messages import MAX_PAYLOAD_BYTES

__all__ = [
    "MAX_MESSAGE_BYTES",
    "BusConfig",
    "Mode",
    "ZenohBus",
    "free_port",
    "loopback_endpoint",
    "zenoh_key_intersects",
]

_log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
MODES: Final[tuple[str, ...]] = get_args(Mode)
_PROTOCOLS: Final = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "serial", "vsock")
MIN_LEASE_S: Final = 0.5
MAX_LEASE_S: Final = 600.0
_POLL_S: Final = 0.002
_QUERY_BACKLOG: Final = 256
"""Queries waiting for their reply, per queryable (more: the oldest is dropped; its querier times out)."""
_QUERY_POLL_S: Final = 0.5
_QUERY_JOIN_S: Final = 2.0
DEFAULT_LISTEN: Final[tuple[str, ...]] = ("tcp/127.0.0.1:0",)
MAX_MESSAGE_BYTES: Final = MAX_PAYLOAD_BYTES + 64 * 1024
"""The largest message a session takes in (``transport/link/rx/max_message_size``): the decoder's payload limit
(4 MiB; the largest real message, the information pair at d = 110, is ~100 kB) plus 64 KiB for key and headers.
Zenoh's default is 1 GiB: a 50 MB payload was reassembled, then rejected by the decoder."""


def _endpoints(name: str, value: object) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(
            f"BusConfig.{name} must be a list of endpoints like 'tcp/127.0.0.1:7447', got {value!r}"
        )
    out = tuple(value)
    for ep in out:
        if (
            not isinstance(ep, str)
            or "/" not in ep
            or ep.split("/", 1)[0] not in _PROTOCOLS
            or not ep.split("/", 1)[1]
        ):
            raise ConfigError(
                f"BusConfig.{name}: endpoint {ep!r} is not of the form <protocol>/<address> "
                f"with protocol in {_PROTOCOLS}"
            )
    return out


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the Zenoh network (picklable; validated on construction).

    Parameters
    ----------
    mode
        ``peer`` (agents, world), ``client`` (monitors) or ``router`` (a rendezvous for other machines).
    listen
        Endpoints this session listens on. Default: an ephemeral port on loopback only (clients: none).
    connect
        Endpoints to connect to (the seed: a router or the world).
    multicast
        Multicast scouting. Off by default: it cannot work on loopback or in many containers, and it would
        join any Zenoh network on the LAN. Opt in for one LAN.
    gossip
        Gossip scouting (peers learn each other's locators through the seed). On by default.
    lease_s
        Transport lease in seconds (Zenoh ``transport/link/tx/lease``, in ms; keep-alives go 4 times per
        lease): a frozen or unplugged process drops out of every roster within about one lease.
    config_file
        A Zenoh JSON5 file read first; the fields above are then written over it. Use :meth:`from_file`
        to take the fields from the file instead.
    max_message_bytes
        The largest message this session reassembles (Zenoh ``transport/link/rx/max_message_size``): a
        larger one is dropped by the transport, fragment by fragment, before it is ever whole in memory.
        Default: :data:`MAX_MESSAGE_BYTES`, the decoder's payload limit plus room for the headers.
    settings
        Zenoh settings written last, as ``(path, JSON value)`` pairs — the secure profile's TLS and access
        control (:func:`cic_swarm.security.acl.zenoh_settings`).
    """

    mode: Mode = "peer"
    listen: Sequence[str] = DEFAULT_LISTEN
    connect: Sequence[str] = ()
    multicast: bool = False
    gossip: bool = True
    lease_s: float = 2.5
    config_file: str | None = field(default=None)
    max_message_bytes: int = 0  # 0: MAX_MESSAGE_BYTES (set in __post_init__)
    settings: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"BusConfig.mode must be one of {MODES}, got {self.mode!r}")
        listen = _endpoints("listen", self.listen)
        if self.mode == "client" and listen == DEFAULT_LISTEN:
            listen = ()  # a client needs no listener; only an explicit one is kept
        object.__setattr__(self, "listen", listen)
        object.__setattr__(self, "connect", _endpoints("connect", self.connect))
        for name in ("multicast", "gossip"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"BusConfig.{name} must be a bool, got {getattr(self, name)!r}")
        lease = self.lease_s
        if (
            isinstance(lease, bool)
            or not isinstance(lease, int | float)
            or not MIN_LEASE_S <= lease <= MAX_LEASE_S
        ):
            raise ConfigError(f"BusConfig.lease_s must be in [{MIN_LEASE_S}, {MAX_LEASE_S}] s, got {lease!r}")
        if self.mode == "client" and not self.connect:
            raise ConfigError("BusConfig: client mode needs at least one connect endpoint")
        size = self.max_message_bytes or MAX_MESSAGE_BYTES
        if isinstance(size, bool) or not isinstance(size, int) or not 4096 <= size <= 2**30:
            raise ConfigError(f"BusConfig.max_message_bytes must be an int in [4096, 2**30], got {size!r}")
        object.__setattr__(self, "max_message_bytes", size)
        object.__setattr__(self, "settings", tuple((str(k), str(v)) for k, v in self.settings))
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise ConfigError(f"BusConfig.config_file {self.config_file!r} does not exist")
            object.__setattr__(self, "config_file", str(path))

    @classmethod
    def from_file(cls, path: str | Path, **overrides: Any) -> BusConfig:
        """A config whose fields come from a Zenoh JSON5 file (then ``overrides``).

        Settings the file leaves out take *this* class's defaults, not Zenoh's — in particular multicast
        scouting stays off unless the file turns it on.

        Raises
        ------
        ConfigError
            If the file is missing or Zenoh rejects it (unknown key, bad value); the message names the file.
        """
        conf = _load_file(path)

        def get(key: str) -> Any:
            return json.loads(conf.get_json(key))

        mode = get("mode") or "peer"
        values: dict[str, Any] = {"mode": mode, "config_file": str(path)}
        for name in ("listen", "connect"):
            endpoints = get(f"{name}/endpoints")
            if isinstance(endpoints, dict):  # per-mode form {"router": [...], "peer": [...]}
                endpoints = endpoints.get(mode)
            if endpoints is not None:
                values[name] = tuple(endpoints)
        for name, key in (("multicast", "scouting/multicast/enabled"), ("gossip", "scouting/gossip/enabled")):
            flag = get(key)
            if isinstance(flag, dict):
                flag = flag.get(mode)
            if flag is not None:
                values[name] = flag
        lease_ms = get("transport/link/tx/lease")
        if lease_ms is not None:
            values["lease_s"] = lease_ms / 1000.0
        values.update(overrides)
        return cls(**values)

    def to_zenoh(self) -> zenoh.Config:
        """The :class:`zenoh.Config` of this configuration."""
        conf = _load_file(self.config_file) if self.config_file is not None else zenoh.Config()
        settings: dict[str, object] = {
            "mode": self.mode,
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "scouting/multicast/enabled": self.multicast,
            "scouting/gossip/enabled": self.gossip,
            "transport/link/tx/lease": round(self.lease_s * 1000.0),
            "transport/link/rx/max_message_size": self.max_message_bytes,
            # a round's burst must fit in a link's queue: at a round tick every herder sends its pair at once,
            # and a d = 110 pair is ≈ 100 kB (two 64 kB batches). Zenoh's default of 2 batches per priority
            # made the router drop round-0 pairs of cic-massive-50x5 in 6 of 8 lockstep runs at load 3–5
            # (lockstep ≠ sim); 16 (Zenoh's maximum, ≈ 1 MB per link) dropped none.
            "transport/link/tx/queue/size/data": DATA_QUEUE_BATCHES,
        }
        if conf.get_json("connect/retry") == "null":  # a file's own retry policy stays
            # a session the far end closed (a lease that ran out: a frozen process, a cut link) is connected
            # again within about a second of the link's return, not Zenoh's default of up to 4 s
            settings["connect/retry"] = {
                "period_init_ms": 250,
                "period_max_ms": 1000,
                "period_increase_factor": 2,
            }
        pairs = [(key, json.dumps(value)) for key, value in settings.items()] + list(self.settings)
        for key, text in pairs:
            try:
                conf.insert_json5(key, text)
            except zenoh.ZError as exc:
                raise ConfigError(f"zenoh rejected {key} = {text[:200]}: {_zerror(exc)}") from None
        return conf


def _load_file(path: str | Path) -> zenoh.Config:
    if not Path(path).is_file():
        raise ConfigError(f"zenoh config file {str(path)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config file {str(path)!r} is invalid: {exc}") from None


DATA_QUEUE_BATCHES: Final = 16
"""Batches of a link's transmission queue for data (``transport/link/tx/queue/size/data``; Zenoh: 1–16,
default 2): room for one round's information pairs."""

_RUST_AT: Final = re.compile(r"\s+at \S+\.rs:\d+\.?\s*$")


def _zerror(exc: BaseException) -> str:
    """A Zenoh error's text without the Rust source location it ends with (of no use to a user)."""
    return _RUST_AT.sub("", str(exc))


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (for tests; bind it soon)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:<port>`` (a free port if ``port`` is None)."""
    return f"tcp/127.0.0.1:{free_port() if port is None else port}"


def zenoh_key_intersects(a: str, b: str) -> bool:
    """Zenoh's own answer to "do these key expressions intersect?" (the oracle for the in-memory bus)."""
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


def _matching(publisher: zenoh.Publisher) -> bool:
    # Publisher.matching_status is typed `bool` in the 1.10 stub but returns a MatchingStatus object, which
    # is always truthy; read its .matching attribute.
    status = cast(Any, publisher.matching_status)
    return bool(getattr(status, "matching", status is True))


_ADOPTED: set[int] = set()
"""Idents of the (Zenoh) threads whose Python thread state :func:`_adopt_thread` keeps."""


def _adopt_thread() -> None:
    """Keep this thread's Python thread state for the rest of the process (called under the GIL, in a
    callback). ``PyGILState_Ensure`` on a thread that holds the GIL only counts one more use of its state;
    that count is never given back, so pyo3's own ``PyGILState_Release`` after each callback no longer frees
    the state, and the next callback reuses it instead of building a new one. (At the interpreter's
    shutdown the states are freed like any thread's; pyo3 calls nothing on a finalized interpreter.)"""
    ctypes.pythonapi.PyGILState_Ensure()
    _ADOPTED.add(threading.get_ident())


_init_zenoh_log: Callable[[], object] = zenoh.try_init_log_from_env  # (untyped in zenoh's stubs)


class ZenohBus:
    """A :class:`~cic_swarm.transport.bus.Bus` over one Zenoh session.

    Parameters
    ----------
    config
        How to join the network; see :class:`BusConfig`.

    Raises
    ------
    TransportError
        If the session cannot be opened (e.g. the listen port is taken).
    """

    def __init__(self, config: BusConfig | None = None, clock: Clock | None = None) -> None:
        self._config = config if config is not None else BusConfig()
        self._clock: Clock = clock if clock is not None else WallClock()
        self._lock = threading.RLock()
        self._closed = False
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._handles: list[Subscription[Any] | Batches | Token | Queryable] = []
        self.callback_errors = 0
        """Exceptions caught inside Zenoh callbacks (should stay 0)."""
        _init_zenoh_log()  # Zenoh's own log, on stderr, only where RUST_LOG asks for it
        try:
            self._session = zenoh.open(self._config.to_zenoh())
        except zenoh.ZError as exc:
            where = f"listen {list(self._config.listen)}, connect {list(self._config.connect)}"
            check = (
                "; is a router or a peer of the run listening there? (e.g. `cic-swarm up --router-listen "
                f"{self._config.connect[0]}`)"
                if self._config.connect and self._config.mode == "client"
                else ""
            )
            if check and any(ep.startswith("tls/") for ep in self._config.connect):
                check += (
                    " Over TLS the far end also refuses a certificate of another run's authority, an expired "
                    "one, or none: use the --tls folder of the run"
                )
            raise TransportError(
                f"cannot open a zenoh {self._config.mode} session ({where}): {_zerror(exc)}{check}"
            ) from None

    def __repr__(self) -> str:
        return f"ZenohBus({self._config.mode}, zid={self.zid}{', closed' if self._closed else ''})"

    @property
    def config(self) -> BusConfig:
        return self._config

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self._session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session has a transport to."""
        return [str(z) for z in self._session.info.peers_zid()]

    def routers(self) -> list[str]:
        """Zenoh ids of the routers this session has a transport to."""
        return [str(z) for z in self._session.info.routers_zid()]

    def wait_connected(self, n: int, timeout_s: float) -> bool:
        """Wait until this session has transports to at least ``n`` peers or routers; ``False`` on timeout."""
        deadline = self._clock.now() + timeout_s
        while len(self.peers()) + len(self.routers()) < n:
            if self._clock.now() >= deadline:
                return False
            self._clock.sleep_until(self._clock.now() + _POLL_S)
        return True

    # -- helpers ------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError(f"{self!r} is closed")

    def _track(self, handle: Subscription[Any] | Batches | Token | Queryable) -> None:
        with self._lock:
            self._handles = [h for h in self._handles if not h.closed]
            self._handles.append(handle)

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """Wrap a callback so that nothing ever propagates into Zenoh (which would print and swallow it)."""

        def callback(arg: Any) -> None:
            try:
                if threading.get_ident() not in _ADOPTED:
                    _adopt_thread()
                fn(arg)
            except Exception:
                self.callback_errors += 1
                if self.callback_errors == 1:
                    _log.exception("error in a zenoh callback (logged once)")

        return callback

    def _publisher(self, key: str, block: bool) -> zenoh.Publisher:
        with self._lock:
            self._check_open()
            pub = self._publishers.get((key, block))
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                try:
                    pub = self._session.declare_publisher(key, congestion_control=cc)
                except zenoh.ZError as exc:
                    raise TransportError(f"cannot declare a publisher on {key!r}: {_zerror(exc)}") from None
                self._publishers[(key, block)] = pub
            return pub

    # -- Bus ----------------------------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        pub = self._publishers.get((key, block))  # (a declared publisher's key was checked when declared)
        if pub is None:
            validate_key_expr(key, wildcards=False)
            pub = self._publisher(key, block)
        if type(payload) is not bytes:
            if not isinstance(payload, bytearray | memoryview):
                raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
            payload = bytes(payload)
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            raise TransportError(f"publication on {key!r} failed: {_zerror(exc)}") from None

    def subscribe(
        self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY, sink: Channel[Received] | None = None
    ) -> Subscription[Received]:
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[Received] | Channel[Received] = (
            sink if sink is not None else Inbox(capacity, self._clock)
        )

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

        handler = zenoh.handlers.Callback(self._guard(on_sample), inbox.close, indirect=False)
        try:
            sub = self._session.declare_subscriber(key_expr, handler)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to {key_expr!r}: {_zerror(exc)}") from None
        handle: Subscription[Received] = Subscription(key_expr, inbox, self._undeclarer(sub))
        self._track(handle)
        return handle

    def subscribe_batches(self, key_expr: str, *, capacity: int = DEFAULT_CAPACITY) -> Batches:
        """Samples queue in Zenoh's own ring channel (no Python runs per sample, no wake-up per sample); each
        carries the router's timestamp when it passed through one (``timestamping`` is on for routers)."""
        self._check_open()
        validate_key_expr(key_expr)
        try:
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to {key_expr!r}: {_zerror(exc)}") from None

        def take(max_items: int) -> list[Stamped]:
            out: list[Stamped] = []
            while len(out) < max_items and (sample := sub.try_recv()) is not None:
                stamp = sample.timestamp
                ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else None
                out.append((str(sample.key_expr), sample.payload.to_bytes(), ns))
            return out

        handle = Batches(key_expr, take, self._undeclarer(sub))
        self._track(handle)
        return handle

    def _undeclarer(self, entity: Any) -> Callable[[], None]:
        def undeclare() -> None:
            if self._session.is_closed():
                return
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                _log.warning("undeclare failed: %s", exc)

        return undeclare

    def declare_queryable(self, key: str, handler: QueryHandler) -> Queryable:
        """Answer queries on ``key`` with ``handler``: the Zenoh callback only enqueues the query; a thread of
        this bus (not Zenoh's) runs the handler and replies, so no reply ever blocks the session."""
        self._check_open()
        validate_key_expr(key, wildcards=False)
        inbox: Inbox[zenoh.Query] = Inbox(_QUERY_BACKLOG, self._clock)

        def on_query(query: zenoh.Query) -> None:
            inbox.put(query)

        callback = zenoh.handlers.Callback(self._guard(on_query), inbox.close, indirect=False)
        try:
            q = self._session.declare_queryable(key, callback)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare a queryable on {key!r}: {_zerror(exc)}") from None
        worker = threading.Thread(
            target=self._answer, args=(key, handler, inbox), name=f"queryable {key}", daemon=True
        )
        worker.start()
        undeclare = self._undeclarer(q)

        def close() -> None:
            undeclare()
            inbox.close()
            worker.join(_QUERY_JOIN_S)

        handle = Queryable(key, close)
        self._track(handle)
        return handle

    @staticmethod
    def _answer(key: str, handler: QueryHandler, inbox: Inbox[zenoh.Query]) -> None:
        """Reply to every query of one queryable until it is closed (the queryable's own thread)."""
        while not (inbox.closed and len(inbox) == 0):
            query = inbox.recv(_QUERY_POLL_S)
            if query is None:
                continue
            try:
                query.reply(key, bytes(handler(str(query.key_expr))))
            except Exception as exc:  # the replier's failure becomes an error reply, as Zenoh does
                _log.exception("queryable handler for %r failed", key)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                except zenoh.ZError:
                    pass
            finally:
                cast(
                    Any, query
                ).drop()  # finalize now: the querier waits for every matched queryable to drop it

    def get(self, key: str, timeout_s: float) -> bytes | None:
        self._check_open()
        validate_key_expr(key)
        try:
            replies = self._session.get(key, timeout=max(0.001, timeout_s))
            # The channel closes when the query is finalized: every queryable answered, or the timeout.
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    return sample.payload.to_bytes()
                err = reply.err
                _log.warning("query %r: error reply %r", key, err.payload.to_bytes() if err else None)
        except zenoh.ZError as exc:
            raise TransportError(f"query {key!r} failed: {_zerror(exc)}") from None
        return None

    def declare_token(self, key: str) -> Token:
        self._check_open()
        validate_key_expr(key, wildcards=False)
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare a liveliness token on {key!r}: {_zerror(exc)}") from None
        handle = Token(key, self._undeclarer(token))
        self._track(handle)
        return handle

    def roster(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        self._check_open()
        validate_key_expr(key_expr)
        out: set[str] = set()
        try:
            for reply in self._session.liveliness().get(key_expr, timeout=max(0.001, timeout_s)):
                if reply.ok is not None:
                    out.add(str(reply.ok.key_expr))
        except zenoh.ZError as exc:
            raise TransportError(f"liveliness query {key_expr!r} failed: {_zerror(exc)}") from None
        return out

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
            sink if sink is not None else Inbox(capacity, self._clock)
        )

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(LivelinessEvent(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        handler = zenoh.handlers.Callback(self._guard(on_sample), inbox.close, indirect=False)
        try:
            sub = self._session.liveliness().declare_subscriber(key_expr, handler, history=history)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to liveliness of {key_expr!r}: {_zerror(exc)}") from None
        handle: Subscription[LivelinessEvent] = Subscription(key_expr, inbox, self._undeclarer(sub))
        self._track(handle)
        return handle

    def prepare(self, key: str) -> None:
        validate_key_expr(key, wildcards=False)
        self._publisher(key, False)

    def wait_matching(self, key: str, timeout_s: float) -> bool:
        """Wait until a subscriber matches ``key`` (polling ``matching_status.matching``)."""
        validate_key_expr(key, wildcards=False)
        pub = self._publisher(key, False)
        deadline = self._clock.now() + timeout_s
        while not _matching(pub):
            if self._clock.now() >= deadline:
                return False
            self._clock.sleep_until(self._clock.now() + _POLL_S)
        return True

    def wait_roster(self, expected: Iterable[str], timeout_s: float) -> set[str]:
        self._check_open()
        return wait_roster(self, expected, timeout_s, self._clock)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
            publishers, self._publishers = list(self._publishers.values()), {}
        try:
            for handle in handles:
                try:
                    handle.close()
                except Exception:
                    _log.exception("closing %r failed", handle.key)
            for pub in publishers:
                try:
                    cast(Any, pub).undeclare()  # the 1.10 stub leaves it untyped
                except zenoh.ZError as exc:
                    _log.warning("undeclaring a publisher failed: %s", exc)
        finally:
            cast(Any, self._session).close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
