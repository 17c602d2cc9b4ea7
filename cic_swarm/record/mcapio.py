"""The recording file: MCAP with zstd chunks, written with ``mcap``, read back even after a crash.

Layout (the README's channel table):

- **wire channels**: one per Zenoh key (``cic/@v1/RUN/herder/3/info``, …), message encoding ``msgpack``, every
  payload exactly as it was sent (SCHEMA.md); the channel's schema is named after the message type (``tick``,
  ``info``, …), encoding ``jsonschema``: the envelope and fields of that type, each with its wire type, rule
  and meaning. Log time = when the recorder received the message (its clock: wall time over Zenoh, the
  virtual clock in ``sim``); publish time = the message's own simulated time (``t``, or ``k·dt``), or the
  log time for messages that have none (``start``, ``stop``, ``scenario``).
- **derived channels** (:mod:`cic_swarm.record.derive`): Foxglove's well-known schemas, for the panels.
- metadata ``cic_swarm``: the run id, where the recording was made (``sim``, ``record``), the version.

The writer flushes a chunk at least every ``flush_every_s`` of its clock, so a recorder that is killed
leaves a file readable up to its last complete chunk; :func:`read_recording` reads such a file to that point
(and says it was ``truncated``) instead of failing.
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from cic_swarm.errors import ConfigError
from cic_swarm.transport.messages import MESSAGE_TYPES, SCHEMA_VERSION
from cic_swarm.transport.messages import Message as WireMessage

log = logging.getLogger(__name__)

WIRE_ENCODING: Final = "msgpack"
"""The message encoding of the wire channels (the payloads as sent, SCHEMA.md)."""
METADATA_NAME: Final = "cic_swarm"
"""The name of the MCAP metadata record describing the run."""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cic-swarm")
    except PackageNotFoundError:  # a source tree that is not installed
        return "unknown"


LIBRARY: Final = f"cic-swarm {_version()}"
CHUNK_BYTES: Final = 512 * 1024
"""Uncompressed chunk size before a chunk is closed (zstd per chunk)."""
FLUSH_EVERY_S: Final = 1.0
"""A chunk is closed at least this often (of the writer's clock): what a crash can lose."""

NS: Final = 1_000_000_000


def to_ns(seconds: float) -> int:
    return max(0, round(seconds * NS))


def sim_time_s(msg: WireMessage, dt: float | None) -> float | None:
    """A message's own simulated time: ``t`` if it has one, else ``k·dt`` (None without either)."""
    return message_time(getattr(msg, "TYPE", ""), getattr(msg, "t", None), getattr(msg, "k", None), dt)


def message_time(type_name: str, t: object, k: object, dt: float | None) -> float | None:
    """:func:`sim_time_s` of a message's type and its ``t`` and ``k`` fields (a start's ``t0`` is wall time)."""
    if isinstance(t, float) and type_name != "start":
        return t
    if isinstance(k, int) and not isinstance(k, bool) and dt is not None:
        return k * dt
    return None


def wire_schema(type_name: str) -> bytes:
    """The JSON Schema of one wire message type: the msgpack map's keys, each with its wire type, rule and
    meaning from the message declaration (the same text as SCHEMA.md)."""
    cls = MESSAGE_TYPES[type_name]
    props: dict[str, Any] = {
        "v": {"const": SCHEMA_VERSION, "description": "schema version"},
        "type": {"const": cls.TYPE, "description": "message type"},
        "run": {"type": "string", "description": "run id"},
    }
    for leaf in cls.LEAVES:
        props[leaf.key] = {"description": f"{leaf.wire}; {leaf.rule}; {leaf.doc}".replace("`", "")}
    doc = " ".join((cls.__doc__ or "").split("\n\n")[0].split())
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": cls.TYPE,
        "description": f"cic_swarm wire message {cls.__name__} (msgpack map, SCHEMA.md): {doc}",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }
    return json.dumps(schema, ensure_ascii=False).encode()


@dataclass(frozen=True)
class DerivedSchema:
    """The schema of a derived channel (a Foxglove well-known schema or a JSON Schema)."""

    name: str
    encoding: str  # schema encoding: "protobuf", "jsonschema"
    data: bytes
    message_encoding: str  # "protobuf", "json"


class RecordingWriter:
    """Appends wire and derived messages to an MCAP file; use as a context manager (``close`` writes the
    summary and footer; without it the file is still readable up to the last flushed chunk)."""

    def __init__(
        self,
        path: str | Path,
        now: Callable[[], float],
        info: dict[str, str],
        *,
        flush_every_s: float = FLUSH_EVERY_S,
        chunk_bytes: int = CHUNK_BYTES,
    ) -> None:
        path = Path(path)
        if path.is_dir():
            raise ConfigError(f"--record/-o: {path} is a directory, not a file")
        try:
            self._file: IO[bytes] = open(path, "wb")
        except OSError as e:
            raise ConfigError(f"cannot write the recording {path}: {e.strerror or e}") from None
        self.path = path
        self.now = now
        """The writer's clock, in seconds (flushes are scheduled on it): the recorder's, or a run's simulated time."""
        self._w = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=LIBRARY)
        self._w.add_metadata(METADATA_NAME, {"version": _version(), **info})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._flush_every = flush_every_s
        self._next_flush = now() + flush_every_s
        self.messages = 0
        self.closed = False

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._w.register_schema(name, encoding, data)
        return sid

    def _channel(self, topic: str, schema_id: int, message_encoding: str, metadata: dict[str, str]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._w.register_channel(
                topic, message_encoding, schema_id, metadata
            )
        return cid

    def _add(self, cid: int, data: bytes, log_ns: int, publish_ns: int) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_ns, data, publish_ns, sequence=seq)
        self.messages += 1
        now = self.now()
        if now >= self._next_flush:
            self._next_flush = now + self._flush_every
            self._w.flush()  # type: ignore[no-untyped-call]

    def write_wire(self, key: str, payload: bytes, type_name: str, log_ns: int, publish_ns: int) -> None:
        """One wire message on the channel of its key (registered on first use)."""
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schema(type_name, "jsonschema", wire_schema(type_name))
            cid = self._channel(key, sid, WIRE_ENCODING, {"kind": "wire", "message_type": type_name})
        self._add(cid, payload, log_ns, publish_ns)

    def write_derived(self, topic: str, schema: DerivedSchema, data: bytes, log_ns: int) -> None:
        """One derived message (log time = publish time)."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema(schema.name, schema.encoding, schema.data)
            cid = self._channel(topic, sid, schema.message_encoding, {"kind": "derived"})
        self._add(cid, data, log_ns, log_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WireRecord:
    """One recorded wire message."""

    key: str
    payload: bytes
    type: str
    log_ns: int
    publish_ns: int


@dataclass(frozen=True)
class DerivedRecord:
    topic: str
    schema: str
    encoding: str
    data: bytes
    log_ns: int


@dataclass
class Recording:
    """What a recording holds, in the order it was written (the order the recorder received it)."""

    info: dict[str, str]
    wire: list[WireRecord] = field(default_factory=list)
    derived: list[DerivedRecord] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    """The file ends before its footer (its writer was killed): read up to the last complete record."""

    @property
    def run(self) -> str:
        return self.info.get("run", "")

    def channels(self) -> dict[str, str]:
        """Wire key → message type."""
        return {r.key: r.type for r in self.wire}


def _records(stream: StreamReader, path: Path, rec: Recording) -> Iterator[Any]:
    n = 0
    try:
        for r in stream.records:
            n += 1
            yield r
    except (McapError, struct.error, EOFError) as e:  # a file cut by a crash: keep what is complete
        if n == 0:
            raise ConfigError(f"{path}: not an MCAP recording ({type(e).__name__}: {e})") from None
        rec.truncated = True
        log.warning("%s ends early (%s): read up to the last complete chunk", path, type(e).__name__)


def read_recording(path: str | Path, *, derived: bool = False) -> Recording:
    """Every wire message (and with ``derived``, every derived one) of the MCAP file at ``path``.

    Raises
    ------
    ConfigError
        If ``path`` is not a readable MCAP file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such recording")
    rec = Recording(info={})
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        for r in _records(StreamReader(f), path, rec):
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Metadata):
                rec.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, Message):
                _file_message(rec, r, channels, schemas, derived)
    rec.info = rec.metadata.get(METADATA_NAME, {})
    return rec


def _file_message(
    rec: Recording, m: Message, channels: dict[int, Channel], schemas: dict[int, Schema], derived: bool
) -> None:
    ch = channels[m.channel_id]
    schema = schemas.get(ch.schema_id)
    if ch.message_encoding == WIRE_ENCODING:
        type_name = schema.name if schema is not None else ""
        rec.wire.append(WireRecord(ch.topic, bytes(m.data), type_name, m.log_time, m.publish_time))
    elif derived:
        name = schema.name if schema is not None else ""
        rec.derived.append(DerivedRecord(ch.topic, name, ch.message_encoding, bytes(m.data), m.log_time))


RUN_DEPENDENT: Final[dict[str, tuple[str, ...] | None]] = {
    "world_status": None,  # its rate follows the world's own clock (wall time over Zenoh, none in sim)
    "herder_status": ("solve_ms", "gossip_age_ms", "host"),  # measured wall times, the machine
    "start": ("t0",),  # a wall-clock instant
}
"""What of a run's messages depends on where and when it ran (whole types: None), for :func:`wire_streams`."""


def wire_streams(
    rec: Recording, *, drop: dict[str, tuple[str, ...] | None] | None = None
) -> dict[str, list[Any]]:
    """Each wire channel's messages as comparable values, keyed by the key after ``cic/@v1/RUN/``: the decoded
    message as JSON (without its run id) and its publish time when it has a simulated one. ``drop`` (default
    :data:`RUN_DEPENDENT`) leaves out whole types (None) or fields. Two runs of one scenario and seed — ``sim``
    and lockstep ``up``, or a run and its replay — give equal streams."""
    from cic_swarm.transport.messages import decode, to_jsonable

    skip = RUN_DEPENDENT if drop is None else drop
    out: dict[str, list[Any]] = {}
    for w in rec.wire:
        if w.type in skip and skip[w.type] is None:
            continue
        run, tail = w.key.split("/", 3)[2:]
        msg = to_jsonable(decode(w.payload, run=run))
        del msg["run"]
        for f in skip.get(w.type) or ():
            msg.pop(f, None)
        timed = w.type not in ("start", "stop", "scenario")
        out.setdefault(tail, []).append((msg, w.publish_ns if timed else None))
    return out
