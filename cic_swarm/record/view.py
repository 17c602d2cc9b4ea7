"""``cic-swarm view --connect EP --run RUN``: the derived channels of a live run, served to Foxglove over its
WebSocket protocol (foxglove-sdk's server).

The view is its own process, a read-only Zenoh client like ``echo``: it subscribes to ``cic/@v1/RUN/**``,
asks the world for the scenario, runs the same :class:`~cic_swarm.record.derive.Deriver` as the recorder,
and logs each derived message on a Foxglove channel. Every channel is advertised when the server starts, so
a client sees the layout before the run does anything; the run never waits for the view.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Final

import foxglove

from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.record.derive import ERROR_SCHEMA, ESTIMATION_SCHEMA, NEES_SCHEMA, SCENE_SCHEMA, Deriver
from cic_swarm.record.mcapio import DerivedSchema, to_ns
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.scenario import loads_scenario
from cic_swarm.transport.bus import Bus, Subscription
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import ScenarioDoc, Start, Stop, WorldStatus, decode

log = logging.getLogger(__name__)

CHANNELS: Final[dict[str, DerivedSchema]] = {
    "/scene": SCENE_SCHEMA,
    "/scene/estimates": SCENE_SCHEMA,
    "/metrics/error": ERROR_SCHEMA,
    "/metrics/estimation": ESTIMATION_SCHEMA,
    "/metrics/nees": NEES_SCHEMA,
}
VIEW_TOKEN: Final = "view"


@dataclass(frozen=True)
class ViewConfig:
    run: str
    host: str = "127.0.0.1"
    port: int = 8765
    duration_s: float = 0.0
    """Stop after this long (0: until interrupted; the view outlives runs: start the next with the same id)."""

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port must be in [0, 65535], got {self.port}")


class View:
    """A Foxglove WebSocket server with the derived channels of one run (use as a context manager)."""

    def __init__(self, cfg: ViewConfig) -> None:
        self.cfg = cfg
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=f"cic-swarm {cfg.run}", host=cfg.host, port=cfg.port, context=self.context
            )
        except RuntimeError as e:  # the port is taken, the host cannot be bound
            raise ConfigError(f"view: cannot serve on {cfg.host}:{cfg.port}: {e}") from None
        self.channels = {
            topic: foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                message_encoding=s.message_encoding,
                context=self.context,
            )
            for topic, s in CHANNELS.items()
        }
        self.deriver: Deriver | None = None
        self.logged = 0

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.host}:{self.port}"

    def set_scenario(self, toml: str) -> None:
        self.deriver = Deriver(loads_scenario(toml, f"run {self.cfg.run} scenario"))

    def feed(self, msg: Any, log_ns: int) -> None:
        if self.deriver is None:
            return
        for topic, _schema, data in self.deriver.feed(msg):
            self.channels[topic].log(data, log_time=log_ns)
            self.logged += 1

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.server.stop()

    def __enter__(self) -> View:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fetch(bus: Bus, view: View, keys: Keys, timeout_s: float) -> None:
    raw = bus.get(keys.world_scenario, timeout_s)
    if raw is None:
        return
    try:
        view.set_scenario(decode(raw, run=keys.run, expect=ScenarioDoc).toml)
    except DecodeError as e:
        log.warning("the world's scenario reply does not decode: %s", e)


def serve_view(bus: Bus, view: View, clock: Clock | None = None) -> None:
    """Feed ``view`` from run ``view.cfg.run`` on ``bus`` until ``duration_s`` (or an interrupt)."""
    clock = clock if clock is not None else WallClock()
    keys = Keys(view.cfg.run)
    with bus.subscribe(keys.all, capacity=1 << 16) as sub, bus.declare_token(keys.monitor_token(VIEW_TOKEN)):
        _fetch(bus, view, keys, 0.5)
        _loop(bus, sub, view, keys, clock)


def _loop(bus: Bus, sub: Subscription[Any], view: View, keys: Keys, clock: Clock) -> None:
    end = clock.now() + view.cfg.duration_s if view.cfg.duration_s > 0 else float("inf")
    next_fetch = clock.now()
    while (now := clock.now()) < end:
        got = sub.recv(min(0.2, end - now))
        if got is None:
            continue
        try:
            msg = decode(got[1], run=keys.run)
        except DecodeError:
            continue
        if isinstance(msg, ScenarioDoc):
            view.set_scenario(msg.toml)
        elif isinstance(msg, Start):
            view.deriver = None  # a new run under this id: its scenario may differ
            _fetch(bus, view, keys, 1.0)
            next_fetch = clock.now() + 1.0
        elif view.deriver is None and isinstance(msg, WorldStatus) and clock.now() >= next_fetch:
            _fetch(bus, view, keys, 1.0)
            next_fetch = clock.now() + 1.0
        if not isinstance(msg, Stop):
            view.feed(msg, to_ns(clock.wall()))
