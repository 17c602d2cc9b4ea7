"""``cic-swarm report FILE.mcap --out DIR``: summary.json, timeseries.npz and the figures from a recording alone.

The world's verdict reads its truth at every step, but the wire carries the truth only every 0.1 s
(``world/truth``) and at the ticks the world publishes; what determines every step is on the wire: the
scenario (``world/scenario``, the seed in the world's status), the start, and every herder's commands and
statuses. So the report runs the world itself — the same :class:`~cic_swarm.world.main.World`, in lockstep,
on a virtual clock, its publications going nowhere — and hands it the recorded commands, statuses and pairs
in step order. Its plant integrates the recorded commands, its recorders and ``_summary`` build the verdict
(one copy of the metrics: :mod:`cic_swarm.metrics`), and every recorded ``world/truth`` is checked against
its truth, bit for bit. The counts only the live world knew (drops and rejections at its endpoint) come
from its final status; the wall time is the recording's span (``sim``: its measured wall time), and the
world's latency percentiles (``runtime.*_ms_*``), measured on its clock, are null.

A realtime run steps on the world's clock whatever has arrived, which a recording cannot replay: its
report is refused (a lockstep ``up``, a ``sim`` and a ``record`` of either are reported).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cic_swarm.errors import ConfigError, DecodeError, RunError
from cic_swarm.metrics import write_outputs
from cic_swarm.plot import plot_run
from cic_swarm.record.mcapio import NS, Recording, read_recording
from cic_swarm.runtime.clock import VirtualClock
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.bus import InMemoryNetwork, LivelinessEvent
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import (
    Command,
    HerderStatus,
    Info,
    Message,
    ScenarioDoc,
    Start,
    Tick,
    WorldStatus,
    decode,
)
from cic_swarm.world.main import World, WorldConfig

_INPUTS = (Command, HerderStatus, Info)
"""What the world reacts to during a run (besides the start and the roster)."""


@dataclass
class _Decoded:
    run: str
    scenario: Scenario
    toml: str
    start: Start
    inputs: list[tuple[str, Message]]
    truth: dict[int, Tick]
    done: WorldStatus | None
    span_s: float


def _decode_all(rec: Recording, source: str) -> _Decoded:
    run = rec.run or (rec.wire[0].key.split("/")[2] if rec.wire else "")
    if not run:
        raise ConfigError(f"{source}: the recording holds no message")
    doc: ScenarioDoc | None = None
    start: Start | None = None
    done: WorldStatus | None = None
    seed: int | None = None
    inputs: list[tuple[str, Message]] = []
    truth: dict[int, Tick] = {}
    t_first = t_last = None
    for w in rec.wire:
        try:
            msg = decode(w.payload, run=run)
        except DecodeError:
            continue  # what the live world would have rejected too
        t_first = w.log_ns if t_first is None else t_first
        t_last = w.log_ns
        if isinstance(msg, ScenarioDoc):
            doc = doc or msg
        elif isinstance(msg, Start):
            start = start or msg
        elif isinstance(msg, WorldStatus):
            s = msg.detail.get("seed")
            seed = int(s) if isinstance(s, float) else seed
            done = msg if msg.state == "done" else done
        elif isinstance(msg, Tick):
            truth.setdefault(msg.k, msg)
        elif isinstance(msg, _INPUTS):
            inputs.append((w.key, msg))
    if doc is None:
        raise ConfigError(f"{source}: no scenario in the recording (world/scenario): was the world up?")
    if start is None:
        raise ConfigError(f"{source}: the recording has no start (ctl/start): it began after the run did")
    if start.mode != "lockstep":
        raise ConfigError(
            f"{source}: a {start.mode} run steps on the world's clock, which a recording cannot replay; "
            "report needs a lockstep run (up --mode lockstep, or sim)"
        )
    sc = loads_scenario(doc.toml, f"{source} scenario", seed=seed)
    span = 0.0 if t_first is None or t_last is None else (t_last - t_first) / NS
    return _Decoded(run, sc, doc.toml, start, inputs, truth, done, span)


def _replay_world(d: _Decoded) -> World:
    """The world of the recorded run, fed its recorded inputs in step order (stable: per sender as sent)."""
    clock = VirtualClock()
    ep = Endpoint(InMemoryNetwork(objects=True).bus("world"), d.run, clock)
    cfg = WorldConfig(run=d.run, scenario_toml=d.toml, start_timeout_s=float("inf"))
    world = World(cfg, d.scenario, ep, stopwatch=lambda: 0.0)
    keys = Keys(d.run)
    for i in d.start.herders:
        world.handle(LivelinessEvent(keys.alive_herder(i), True))
    world.handle((keys.ctl_start, d.start))
    for key, msg in sorted(d.inputs, key=lambda km: km[1].k):  # type: ignore[union-attr]
        if world.done:
            break
        world.handle((key, msg))
    if world.summary is None:
        raise RunError(
            f"the recording ends before the run does (its world stops at step {world.k} of {world.K}): "
            "a recording started late, cut short, or missing messages"
        )
    return world


def _check_truth(world: World, truth: dict[int, Tick]) -> int:
    """Every recorded truth equals the replayed world's (bit for bit); how many were checked."""
    n = 0
    for k, tick in sorted(truth.items()):
        if k > world.K:
            continue
        if not (np.array_equal(world.rec.x[k], tick.x) and np.array_equal(world.rec.u[k], tick.u)):
            raise RunError(f"the recording's truth at step {k} differs from the replayed world's")
        n += 1
    if n == 0:
        raise RunError("the recording holds no truth (world/truth) to check its replay against")
    return n


def report_summary(rec: Recording, source: str = "<recording>") -> tuple[dict[str, Any], World]:
    """The summary of a recorded run (and the replayed world, whose recorders hold the time series)."""
    d = _decode_all(rec, source)
    world = _replay_world(d)
    _check_truth(world, d.truth)
    summary = world.summary
    assert summary is not None
    summary["mode"] = "sim" if rec.info.get("source") == "sim" else d.start.mode
    if rec.info.get("source") == "sim" and "cic_swarm.sim" in rec.metadata:
        wall = float(rec.metadata["cic_swarm.sim"].get("wall_time_s", "0") or 0)
    else:
        wall = d.span_s
    summary["wall_time_s"] = wall
    summary["real_time_factor"] = summary["sim_time_s"] / wall if wall > 0 else None
    if d.done is not None:  # what only the live world counted
        comm = summary["comm"]
        dropped, by_world = d.done.detail.get("comm_dropped"), d.done.detail.get("rejected_by_world")
        if isinstance(dropped, float):
            comm["dropped"] = int(dropped)
        if isinstance(by_world, float):
            comm["rejected_by_world"] = int(by_world)
            comm["rejected"] = int(by_world) + sum(comm["rejected_by_herders"].values())
    for key in list(summary["runtime"]):  # the world's own latency measurements: not in a recording
        if "_ms_" in key:
            summary["runtime"][key] = None
    summary["recording"] = {"file": source, "truncated": rec.truncated, "truth_checked": len(d.truth)}
    return summary, world


def report_recording(path: str | Path, out_dir: Path) -> tuple[dict[str, Any], list[Path]]:
    """Write DIR/summary.json, DIR/timeseries.npz and the figures of the recording at ``path``."""
    rec = read_recording(path)
    summary, world = report_summary(rec, str(path))
    write_outputs(out_dir, summary, world.rec, world.series())
    return summary, plot_run(out_dir)
