"""Recording a run: ``cic-swarm record`` (its own process, subscribed to ``cic/@v1/RUN/**`` like any
monitor) and the in-process tap of ``cic-swarm sim --record``.

Both hand every sample to one :class:`Tap`, which writes it on the wire channel of its key as it was sent
(in ``sim``, where messages travel as objects, it encodes them: the same bytes a Zenoh run sends) and feeds
the decoded message to the :class:`~cic_swarm.record.derive.Deriver` for the derived channels.

``cic-swarm record`` beside a live run does as little as it can while the run goes on — its CPU is the
run's on a machine the run keeps busy: it writes each sample as sent at once (its type from its key, its
simulated time read without checking the message: :func:`~cic_swarm.transport.messages.peek`), and decodes
the samples and derives the channels from them after the run's stop (or once :data:`DEFER_BYTES` have
piled up, so a long recording holds a bounded amount in memory). The derived messages keep their receive
times as log times; they come later in the file than the wire messages of the same time (MCAP readers
order by log time through the index).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.record.derive import Deriver
from cic_swarm.record.mcapio import NS, RecordingWriter, message_time, sim_time_s, to_ns
from cic_swarm.runtime.authority import FAMILY_TYPES
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.bus import Batches, Bus, InMemoryNetwork, Subscription
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Message, ScenarioDoc, Stop, decode, peek

log = logging.getLogger(__name__)

DEFER_BYTES = 64 * 1024 * 1024
"""The samples ``cic-swarm record`` holds undecoded (their bytes) before it decodes and derives from them."""
POLL_S = 0.05
"""How often ``cic-swarm record`` takes the samples queued since (a sample's log time is its router's stamp,
so the batching does not delay it)."""
RECORDER_TOKEN = "record"
"""The monitor name of a recorder (its liveliness token ``cic/@v1/RUN/monitor/record``)."""


class Tap:
    """Writes the samples of one run into a :class:`RecordingWriter`, with the derived channels."""

    def __init__(self, writer: RecordingWriter, run: str, *, derived: bool = True) -> None:
        self.w = writer
        self.keys = Keys(run)
        self.run = run
        self.derived = derived
        self.scenario: Scenario | None = None
        self.deriver: Deriver | None = None
        self.types: dict[str, str] = {}
        self.undecodable = 0
        self.run_ns = 0
        """The latest simulated time of any message so far (the log time of an in-process run)."""
        self._later: list[tuple[bytes | Message, int]] = []  # written, not derived from: (sample, log_ns)
        self._later_bytes = 0

    def set_scenario(self, toml: str, source: str = "<recorded scenario>") -> None:
        """The run's scenario (from its ScenarioDoc): the simulated times and the derived channels need it."""
        if self.scenario is not None:
            return
        self.scenario = loads_scenario(toml, source)
        if self.derived:
            self.deriver = Deriver(self.scenario)

    def write_scenario(self, doc: ScenarioDoc, log_ns: int | None) -> None:
        """The scenario document on ``world/scenario`` (the reply a recorder got to its query)."""
        self.sample(self.keys.world_scenario, doc.encode(), log_ns)

    def sample(self, key: str, payload: bytes | Message, log_ns: int | None) -> Message | None:
        """Write one sample (bytes, or a message object of an in-process run); the decoded message, or None
        if it does not decode (it is recorded all the same, as sent).

        ``log_ns``: when it was received; None: on the run's simulated clock (the latest simulated time of
        any message so far, this one included) — in ``sim``, where a lockstep message takes no time."""
        msg: Message | None
        if isinstance(payload, bytes | bytearray | memoryview):
            data = bytes(payload)
            try:
                msg = decode(data, run=self.run)
            except DecodeError:
                msg = None
                self.undecodable += 1
        else:
            msg, data = payload, payload.encode()
        type_name = self._channel_type(key, msg)
        if isinstance(msg, ScenarioDoc):
            self.set_scenario(msg.toml)
        t = None if msg is None else sim_time_s(msg, self.scenario.dt_s if self.scenario else None)
        if t is not None:
            self.run_ns = max(self.run_ns, to_ns(t))
        if log_ns is None:
            log_ns = self.run_ns
        self.w.write_wire(key, data, type_name, log_ns, log_ns if t is None else to_ns(t))
        if msg is not None and self.deriver is not None:
            for topic, schema, blob in self.deriver.feed(msg):
                self.w.write_derived(topic, schema, blob, log_ns)
        return msg

    def sample_later(
        self, key: str, payload: bytes | bytearray | memoryview, log_ns: int, msg: Message | None = None
    ) -> str:
        """Write one received sample as sent, now; decode it (unless ``msg``, its decoded message, is given)
        and derive from it in :meth:`catch_up`. Its wire channel's type: :meth:`_channel_type`; its publish
        time is its own simulated time as it claims it. Returns the type the sample claims ("" if it is not a
        msgpack map)."""
        data = bytes(payload)
        if msg is not None:
            name, t, k = msg.TYPE, getattr(msg, "t", None), getattr(msg, "k", None)
        else:
            head = peek(data)
            name, t, k = head if head is not None else ("", None, None)
        if name == "scenario":
            self.sample(key, data, log_ns)  # the scenario it needs at once (a reply, seldom a sample)
            return name
        type_name = self._channel_type(key, msg)
        sim_t = message_time(name, t, k, self.scenario.dt_s if self.scenario else None)
        self.w.write_wire(key, data, type_name, log_ns, log_ns if sim_t is None else to_ns(sim_t))
        self._later.append((data if msg is None else msg, log_ns))
        self._later_bytes += len(data)
        if self._later_bytes > DEFER_BYTES:
            self.catch_up()
        return name

    def _channel_type(self, key: str, msg: Message | None) -> str:
        """The message type of ``key``'s wire channel, fixed at its first sample: the one type its key family
        carries; off the families, the first sample's decoded type (``invalid`` if it did not decode)."""
        type_name = self.types.get(key)
        if type_name is None:
            family = self.keys.family(key)
            type_name = (
                FAMILY_TYPES[family[0]].TYPE
                if family is not None
                else (msg.TYPE if msg is not None else "invalid")
            )
            self.types[key] = type_name
        return type_name

    def catch_up(self) -> None:
        """Decode what :meth:`sample_later` wrote (counting what does not decode) and write the derived
        messages it gives rise to, at the samples' receive times."""
        later, self._later, self._later_bytes = self._later, [], 0
        for data, log_ns in later:
            if isinstance(data, bytes):
                try:
                    msg = decode(data, run=self.run)
                except DecodeError:
                    self.undecodable += 1
                    continue
            else:
                msg = data
            if self.deriver is not None:
                for topic, schema, blob in self.deriver.feed(msg):
                    self.w.write_derived(topic, schema, blob, log_ns)

    def finish(self, log_ns: int | None = None) -> None:
        self.catch_up()
        log_ns = self.run_ns if log_ns is None else log_ns
        if self.deriver is not None:
            for topic, schema, blob in self.deriver.finish():
                self.w.write_derived(topic, schema, blob, log_ns)


# ---------------------------------------------------------------------------------------------------------
# The in-process tap (sim --record)
# ---------------------------------------------------------------------------------------------------------
class SimTap:
    """A subscriber of an in-memory network that records every sample of the run, logged on the run's
    simulated clock (a lockstep message takes no virtual time: the virtual clock stays at 0).

    It is a plain sink: :class:`~cic_swarm.runtime.loop.VirtualRun` hands it each sample when it delivers
    it, in delivery order, as it hands the processes theirs.
    """

    def __init__(self, tap: Tap, clock: Clock) -> None:
        self.tap = tap
        self.clock = clock
        self.closed = False

    def put(self, item: tuple[str, Any]) -> None:
        key, payload = item
        self.tap.sample(key, payload, None)  # on the run's simulated clock (lockstep takes no virtual time)

    def close(self) -> None:
        self.closed = True


@dataclass(frozen=True)
class SimRecord:
    """Where ``sim --record`` writes, and the scenario text it records (the ``world/scenario`` reply)."""

    path: Path
    scenario_toml: str


def attach_sim_recorder(
    network: InMemoryNetwork, clock: Clock, run: str, target: SimRecord
) -> tuple[Tap, Subscription[Any]]:
    """Subscribe a recorder to every key of ``run`` on ``network``; close with :func:`close_sim_recorder`."""
    writer = RecordingWriter(target.path, clock.now, {"run": run, "source": "sim"})
    tap = Tap(writer, run)
    writer.now = lambda: tap.run_ns / NS  # chunks flushed every simulated second
    tap.write_scenario(ScenarioDoc(run=run, toml=target.scenario_toml), None)
    # a plain sink where a channel of a process's inbox would go: the run hands it every sample as delivered
    sub = network.bus("recorder").subscribe(tap.keys.all, sink=cast(Any, SimTap(tap, clock)))
    return tap, sub


def close_sim_recorder(tap: Tap, sub: Subscription[Any], clock: Clock, summary: dict[str, Any]) -> None:
    sub.close()
    tap.finish()
    tap.w.add_metadata("cic_swarm.sim", {"wall_time_s": repr(summary.get("wall_time_s"))})
    tap.w.close()


# ---------------------------------------------------------------------------------------------------------
# A process's own traffic (up --record: the world's)
# ---------------------------------------------------------------------------------------------------------
class ProcessRecorder:
    """Records what one process sends and receives, from inside it (:attr:`Endpoint.tap
    <cic_swarm.runtime.endpoint.Endpoint.tap>`): ``up --record`` records the world's traffic, which is the
    whole run's — the world hears every command and status (and, recording, every pair: it subscribes to
    them then) and sends everything else — at no cost to the network (a recorder of its own is one more
    receiver of every message: every publisher sends each message once more). What the world does not
    subscribe to (a forged measurement to a herder) is not in it; ``cic-swarm record`` hears everything.
    Log time = when the world received (or sent) it."""

    def __init__(self, path: Path, run: str, scenario_toml: str, clock: Clock, source: str = "world") -> None:
        self.clock = clock
        self.writer = RecordingWriter(
            path, clock.now, {"run": run, "source": source, "host": os.uname().nodename}
        )
        self.tap = Tap(self.writer, run)
        self.tap.write_scenario(ScenarioDoc(run=run, toml=scenario_toml), to_ns(clock.wall()))

    def __call__(self, key: str, payload: bytes, msg: Message | None) -> None:
        self.tap.sample_later(key, payload, to_ns(self.clock.wall()), msg)

    def close(self) -> None:
        """Decode and derive what was written, and close the file (summary and footer)."""
        if self.writer.closed:
            return
        try:
            self.tap.finish(to_ns(self.clock.wall()))
        finally:
            self.writer.close()


# ---------------------------------------------------------------------------------------------------------
# cic-swarm record
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordConfig:
    run: str
    path: Path
    duration_s: float = 0.0
    """Stop after this long (0: at the run's stop, or Ctrl-C)."""
    linger_s: float = 0.5
    """After the run's ``ctl/stop``, how long the last statuses may still come in."""
    derived: bool = True
    capacity: int = 1 << 20
    """Samples the subscription may hold while the recorder is busy (a full one drops the oldest)."""

    def __post_init__(self) -> None:
        if self.duration_s < 0 or self.linger_s < 0:
            raise ConfigError("--duration and the linger must be ≥ 0")


@dataclass
class RecordStats:
    messages: int
    overflows: int
    """Times the recorder found its queue full (it fell behind: older samples may be lost)."""
    undecodable: int
    truncated_by_signal: bool = False


def _fetch_scenario(bus: Bus, tap: Tap, clock: Clock, timeout_s: float) -> None:
    raw = bus.get(tap.keys.world_scenario, timeout_s)
    if raw is None:
        return
    try:
        doc = decode(raw, run=tap.run, expect=ScenarioDoc)
    except DecodeError as e:
        log.warning("the world's scenario reply does not decode: %s", e)
        return
    tap.write_scenario(doc, to_ns(clock.wall()))


def record_run(bus: Bus, cfg: RecordConfig, clock: Clock | None = None) -> RecordStats:
    """Record run ``cfg.run`` from ``bus`` into ``cfg.path`` until its stop (+ linger), ``duration_s`` or
    an interrupt; the file is closed (summary and footer written) on every way out, a signal included."""
    clock = clock if clock is not None else WallClock()
    keys = Keys(cfg.run)
    writer = RecordingWriter(
        cfg.path, clock.now, {"run": cfg.run, "source": "record", "host": os.uname().nodename}
    )
    tap = Tap(writer, cfg.run, derived=cfg.derived)
    with writer, bus.subscribe_batches(keys.all, capacity=cfg.capacity) as sub:
        loop = _RecordLoop(bus, sub, tap, cfg, clock)
        try:
            with bus.declare_token(keys.monitor_token(RECORDER_TOKEN)):
                _fetch_scenario(bus, tap, clock, 0.5)
                loop.run()
        finally:
            loop.take()  # what came in before the end
            tap.finish(to_ns(clock.wall()))
        return RecordStats(writer.messages, loop.overflows, tap.undecodable)


class _RecordLoop:
    """Every :data:`POLL_S`, the batch of samples queued since: written at once (:meth:`Tap.sample_later`),
    logged at the time the router stamped on each (the recorder's own clock for a sample without one)."""

    def __init__(self, bus: Bus, sub: Batches, tap: Tap, cfg: RecordConfig, clock: Clock) -> None:
        self.bus, self.sub, self.tap, self.cfg, self.clock = bus, sub, tap, cfg, clock
        self.end = clock.now() + cfg.duration_s if cfg.duration_s > 0 else float("inf")
        self.next_fetch = clock.now()
        self.overflows = 0
        """Batches that came full (the transport's queue may have dropped older samples meanwhile)."""

    def run(self) -> None:
        while self.clock.now() < self.end:
            if not self.take():
                self.clock.sleep_until(min(self.clock.now() + POLL_S, self.end))

    def take(self) -> int:
        batch = self.sub.take(self.cfg.capacity)
        if len(batch) >= self.cfg.capacity:
            self.overflows += 1
            log.warning("the recorder fell %d samples behind: older ones may be lost", len(batch))
        tap, clock = self.tap, self.clock
        for key, payload, stamp in batch:
            claims = tap.sample_later(key, payload, stamp if stamp is not None else to_ns(clock.wall()))
            if (
                tap.scenario is None
                and claims in ("world_status", "start")
                and clock.now() >= self.next_fetch
            ):
                _fetch_scenario(
                    self.bus, tap, clock, 1.0
                )  # the world is up: ask it (samples queue meanwhile)
                self.next_fetch = clock.now() + 1.0
            if claims == "stop" and _is_stop(payload, tap.run):
                self.end = min(self.end, clock.now() + self.cfg.linger_s)
        return len(batch)


def _is_stop(payload: bytes, run: str) -> bool:
    """Whether a sample that claims to be a stop is a valid stop of the run."""
    try:
        decode(payload, run=run, expect=Stop)
    except DecodeError:
        return False
    return True
