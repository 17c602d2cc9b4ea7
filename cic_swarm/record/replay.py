"""``cic-swarm replay FILE.mcap``: republish a recording's wire channels on their recorded clock.

Every wire message is published on its key, in the order it was recorded, at its log time (relative to the
first, divided by ``speed``); the scenario the recording holds answers ``world/scenario`` queries, and the
run's liveliness tokens (world and herders) are declared while it plays — so ``list``, ``echo``, ``hz`` and
``record`` see it as they would the live run. ``run``: republish under another run id (keys and payloads
rewritten; everything else byte for byte). The derived channels are not republished: a viewer derives them.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack

from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.record.mcapio import NS, WireRecord, read_recording
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.transport.bus import Bus
from cic_swarm.transport.keys import Keys, validate_run
from cic_swarm.transport.messages import ScenarioDoc, Start, decode

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayConfig:
    path: Path
    speed: float = 1.0
    run: str | None = None
    """Republish as this run (default: the recorded run id)."""
    wait_s: float = 5.0
    """Wait this long for a subscriber of the run before the first message (then play regardless)."""

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ConfigError(f"--speed must be > 0, got {self.speed!r}")
        if self.run is not None:
            validate_run(self.run)


def rerun(payload: bytes, run: str) -> bytes:
    """The payload with its ``run`` field replaced (the msgpack map otherwise as it was, in its order)."""
    wire = msgpack.unpackb(payload, raw=False)
    if not isinstance(wire, dict) or "run" not in wire:
        raise DecodeError("not a message map with a run id", "payload")
    wire["run"] = run
    out: bytes = msgpack.packb(wire, use_bin_type=True)
    return out


@dataclass
class ReplayStats:
    published: int
    skipped: int
    duration_s: float


def _rewriter(old: str, new: str) -> Callable[[WireRecord], tuple[str, bytes] | None]:
    old_root, new_root = Keys(old).root, Keys(new).root

    def rewrite(w: WireRecord) -> tuple[str, bytes] | None:
        if not w.key.startswith(old_root + "/"):
            return None
        key = new_root + w.key[len(old_root) :]
        if old == new:
            return key, w.payload
        try:
            return key, rerun(w.payload, new)
        except (DecodeError, ValueError, msgpack.UnpackException):
            return None  # a payload that was not a message: it cannot be re-addressed

    return rewrite


def replay(bus: Bus, cfg: ReplayConfig, clock: Clock | None = None) -> ReplayStats:
    """Play the recording at ``cfg.path`` into ``bus``; returns what was published."""
    clock = clock if clock is not None else WallClock()
    rec = read_recording(cfg.path)
    if not rec.wire:
        raise ConfigError(f"{cfg.path}: no wire message to replay")
    old = rec.run or rec.wire[0].key.split("/")[2]
    new = cfg.run or old
    keys, rewrite = Keys(new), _rewriter(old, new)
    scenario = next((w for w in rec.wire if w.type == "scenario"), None)
    doc = None if scenario is None else rewrite(scenario)
    start = next((w for w in rec.wire if w.type == "start"), None)
    herders = [] if start is None else list(decode(start.payload, run=old, expect=Start).herders)
    plays = [w for w in rec.wire if w.type != "scenario"]  # a query's reply, not a publication
    with contextlib.ExitStack() as stack:
        if doc is not None:
            reply = doc[1]
            decode(reply, run=new, expect=ScenarioDoc)
            stack.enter_context(bus.declare_queryable(keys.world_scenario, lambda _q: reply))
        for token in [keys.alive_world, *(keys.alive_herder(i) for i in herders)]:
            stack.enter_context(bus.declare_token(token))
        old_root = Keys(old).root + "/"
        new_keys = sorted(
            {keys.root + "/" + w.key[len(old_root) :] for w in plays if w.key.startswith(old_root)}
        )
        for key in new_keys:
            bus.prepare(
                key
            )  # publishers declared before the first message (Zenoh may lose one declared late)
        if new_keys and not bus.wait_matching(new_keys[0], cfg.wait_s):
            log.warning("no subscriber of run %s after %.1f s: playing regardless", new, cfg.wait_s)
        return _play(bus, plays, rewrite, cfg.speed, clock)


def _play(
    bus: Bus,
    plays: list[WireRecord],
    rewrite: Callable[[WireRecord], tuple[str, bytes] | None],
    speed: float,
    clock: Clock,
) -> ReplayStats:
    t0, log0 = clock.now(), plays[0].log_ns
    published = skipped = 0
    for w in plays:
        out = rewrite(w)
        if out is None:
            skipped += 1
            continue
        due = t0 + (w.log_ns - log0) / NS / speed
        if due > clock.now():
            clock.sleep_until(due)
        bus.publish(out[0], out[1], block=w.type in ("start", "stop"))
        published += 1
    return ReplayStats(published, skipped, clock.now() - t0)
