"""The world process: ground truth, sensors, the scenario queryable and the verdict (runtime.md §1, §4).

``run_world(config, bus, clock)`` is free of argv and of Zenoh: it talks to any :class:`Bus`. Lockstep per
tick k: record the truth → unless every live herder's command for k is already in (a ``Command`` carries a
plan of the steps after its own), publish ``Tick`` (and, at round ticks, every live herder's ``Measurement``)
and wait for the missing commands (and the round's ``HerderStatus``; bounded, a miss reuses the last command)
→ integrate. Realtime: the same on a wall-clock schedule, never waiting past the next tick.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from cic_swarm.core.models import Array
from cic_swarm.errors import DecodeError, RunError
from cic_swarm.metrics import EstimationRecorder, Recorder, fusion_summary, summarize, write_outputs
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.bus import Bus, LivelinessEvent
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import (
    Command,
    HerderStatus,
    InfoPair,
    Limits,
    Measurement,
    RunMode,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    WorldStatus,
    decode,
)
from cic_swarm.world.plant import Plant

log = logging.getLogger("cic_swarm.world")

MODES = ("lockstep", "realtime")
REALTIME_START_LEAD_S = 0.5
"""How far ahead a realtime start is scheduled (Start.t0), so that every process is in its loop at step 0."""
MAX_START_LEAD_S = 10.0
"""A start's t0 further ahead than this is taken as this (a skewed clock must not stall the run)."""


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world process needs; picklable (it crosses a spawn boundary)."""

    run: str
    scenario_toml: str
    scenario_source: str = "<scenario>"
    seed: int | None = None
    out_dir: str | None = None
    autostart: bool = False  # start by itself once every herder is alive (no `up` to send ctl/start)
    mode: str = "lockstep"  # used with autostart
    start_timeout_s: float = 60.0
    cmd_timeout_s: float = 2.0  # lockstep: how long to wait for a herder's command before counting a miss
    status_every_s: float = 0.25

    def scenario(self) -> Scenario:
        return loads_scenario(self.scenario_toml, self.scenario_source, seed=self.seed)


@dataclass
class Counters:
    messages: int = 0
    rejected: int = 0
    missed_commands: int = 0
    late_commands: int = 0
    lateness_ms: list[float] = field(default_factory=list)
    tick_lateness_ms: list[float] = field(default_factory=list)
    gossip_age_ms: list[float] = field(default_factory=list)


class World:
    """The world's step logic over a bus (kept small: the math is in Plant, the metrics in Recorder)."""

    def __init__(
        self,
        config: WorldConfig,
        bus: Bus,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = config
        self.bus = bus
        self.clock = clock
        self.wall = wall  # Unix time, only to meet the start's t0
        self.sc = config.scenario()
        self.keys = Keys(config.run)
        self.limits = Limits(evaders=self.sc.M, herders=self.sc.N)
        self.plant = Plant(self.sc)
        self.rec = Recorder(self.sc)
        self.erec = EstimationRecorder(self.sc, self.plant.round_every) if self.sc.estimation else None
        self.count = Counters()
        self.alive: set[int] = set()
        self.live: set[int] = set()  # herders taking part (started and not lost)
        self.last_cmd: dict[int, Array] = {}
        self.plans: dict[int, dict[int, Array]] = {}  # herder → step → u̇ (commands received ahead)
        self.events: list[dict[str, Any]] = []
        self.fusion_records: dict[str, list[Any]] = {
            "gaps": [],
            "supports": [],
            "solve_ms": [],
            "neighbours": [],
        }
        self.agent_rejected: dict[int, int] = {}
        self.round_statuses: dict[int, dict[int, HerderStatus]] = {}
        self.host = socket.gethostname()[:64]
        self.agent_missed_rounds: dict[int, int] = {}
        self._bad_logged: set[str] = set()
        self._last_status = -1e9
        self._responded: set[int] = set()  # herders whose command came since the last tick

    # -- messages -------------------------------------------------------------------------------------
    def _reject(self, key: str, err: DecodeError) -> None:
        self.count.rejected += 1
        if key not in self._bad_logged:
            self._bad_logged.add(key)
            log.warning("rejected a message on %s: %s", key, err)

    def _publish(self, key: str, payload: bytes, block: bool = False, *, protocol: bool = False) -> None:
        """Publish; ``protocol`` messages (ticks, measurements) count in comm.messages, monitoring ones not."""
        self.bus.publish(key, payload, block=block)
        if protocol:
            self.count.messages += 1

    def _poll_liveness(self) -> None:
        for ev in self.alive_sub.drain():
            self._on_liveness(ev)

    def _on_liveness(self, ev: LivelinessEvent) -> None:
        i = self.keys.parse_alive_key(ev.key)
        if i is None:
            return
        if ev.alive:
            self.alive.add(i)
        else:
            self.alive.discard(i)
            if i in self.live:
                self.live.discard(i)
                self.events.append({"t": float(self.plant.t), "event": "herder_lost", "herder": i})
                log.warning(
                    "herder %d left the roster at t = %.2f s; holding its body still", i, self.plant.t
                )

    def _status(self, state: str, **detail: Any) -> None:
        now = self.clock()
        if state in ("running",) and now - self._last_status < self.cfg.status_every_s:
            return
        self._last_status = now
        msg = WorldStatus(
            run=self.cfg.run,
            k=self.plant.k,
            t=float(self.plant.t),
            state=state,  # type: ignore[arg-type]
            detail={"host": self.host, **detail},
        )
        self._publish(self.keys.world_status, msg.encode())

    # -- the run ----------------------------------------------------------------------------------------
    def serve(self) -> dict[str, Any]:
        """Declare everything, wait for the start, run, publish the verdict; return the summary."""
        doc = ScenarioDoc(run=self.cfg.run, toml=self.cfg.scenario_toml).encode()
        k = self.keys
        with (
            self.bus.subscribe(k.herders("cmd")) as self.cmd_sub,
            self.bus.subscribe(k.herders("status")) as self.status_sub,
            self.bus.subscribe(k.herders("info"), capacity=65536) as self.info_sub,
            self.bus.subscribe(k.ctl_all) as self.ctl_sub,
            self.bus.subscribe_liveliness(k.alive_herders, history=True) as self.alive_sub,
            self.bus.declare_queryable(k.world_scenario, lambda _q: doc),
            self.bus.declare_token(k.alive_world),
        ):
            for key in [k.world_tick, k.world_status] + [k.herder_meas(i) for i in range(self.sc.N)]:
                self.bus.prepare(key)
            start = self._wait_start()
            self.live = set(start.herders) & self.alive if start.herders else set(self.alive)
            missing = set(start.herders) - self.live
            if missing:
                raise RunError(f"world: herders {sorted(missing)} are not alive at the start")
            if start.mode == "lockstep":
                t0 = self.clock()
                self._run_lockstep()
            else:  # step 0 at the start's t0 (bounded): every process is in its loop by then
                t0 = self.clock() + min(max(0.0, start.t0 - self.wall()), MAX_START_LEAD_S)
                self._run_realtime(t0)
            wall = self.clock() - t0
            summary = self._summary(start.mode, wall)
            self._status(
                "done",
                success=1.0 if summary["success"] else 0.0,
                final_error_max_m=summary["final_error_max_m"],
            )
            self._publish(k.ctl_stop, Stop(run=self.cfg.run, reason="done").encode(), block=True)
            if self.cfg.out_dir:
                write_outputs(Path(self.cfg.out_dir), summary, self.rec, self._series())
            return summary

    def _wait_start(self) -> Start:
        deadline = self.clock() + self.cfg.start_timeout_s
        expected = set(range(self.sc.N))
        while self.clock() < deadline:
            self._poll_liveness()
            for key, payload in self.ctl_sub.drain():
                try:
                    msg = decode(payload, run=self.cfg.run, limits=self.limits)
                except DecodeError as e:
                    self._reject(key, e)
                    continue
                if isinstance(msg, Start):
                    return msg
                if isinstance(msg, Stop):
                    raise RunError(f"world: stopped before the start ({msg.reason})")
            if self.cfg.autostart and expected <= self.alive:
                lead = REALTIME_START_LEAD_S if self.cfg.mode == "realtime" else 0.0
                start = Start(
                    run=self.cfg.run,
                    mode=cast(RunMode, self.cfg.mode),
                    t0=self.wall() + lead,
                    herders=sorted(expected),
                )
                self._publish(self.keys.ctl_start, start.encode(), block=True)
                return start
            self._status("waiting", alive=len(self.alive), expected=self.sc.N)
            ev = self.alive_sub.recv(0.05)  # wake on liveliness changes, bounded
            if ev is not None:
                self._on_liveness(ev)
        missing = sorted(expected - self.alive)
        raise RunError(f"world: no start within {self.cfg.start_timeout_s:g} s (herders missing: {missing})")

    def _check_stop(self) -> None:
        for key, payload in self.ctl_sub.drain():
            try:
                msg = decode(payload, run=self.cfg.run, limits=self.limits)
            except DecodeError as e:
                self._reject(key, e)
                continue
            if isinstance(msg, Stop) and msg.reason != "done":
                raise RunError(f"world: stopped ({msg.reason})")

    def _publish_tick(self) -> float:
        p = self.plant
        x_ref, xd, _ = self.sc_refs_at(p.t)
        tick = Tick(run=self.cfg.run, k=p.k, t=float(p.t), x=p.x, u=p.u, x_ref=x_ref, xdot_ref=xd)
        sent = self.clock()
        self._responded = set()
        self._publish(self.keys.world_tick, tick.encode(), protocol=True)
        if p.is_round():
            for i, (idx, z) in p.measure_all(sorted(self.live)).items():
                m = Measurement(run=self.cfg.run, k=p.k, herder=i, indices=idx, z=z, R=self.sc.estimation.R)  # type: ignore[union-attr]
                self._publish(self.keys.herder_meas(i), m.encode(), protocol=True)
        return sent

    def sc_refs_at(self, t: float) -> tuple[Array, Array, Array]:
        _y, ref, yd, ydd = self.plant.goal.outputs(self.plant.x, t)
        if self.plant.goal.kind == "individual":
            return ref, yd, ydd
        g = self.plant.goal.group_of(self.sc.M)
        return ref[g], yd[g], ydd[g]

    def _collect(self, k: int, statuses: dict[int, HerderStatus], sent: float) -> None:
        for key, payload in self.cmd_sub.drain():
            try:
                c = decode(payload, run=self.cfg.run, expect=Command, limits=self.limits)
            except DecodeError as e:
                self._reject(key, e)
                continue
            self._on_command(c, k, sent)
        for key, payload in self.status_sub.drain():
            try:
                s = decode(payload, run=self.cfg.run, expect=HerderStatus, limits=self.limits)
            except DecodeError as e:
                self._reject(key, e)
                continue
            self._on_status(s, statuses, k)
        for key, payload in self.info_sub.drain():  # information pairs are only validated and counted here
            try:
                decode(payload, run=self.cfg.run, expect=InfoPair, limits=self.limits)
            except DecodeError as e:
                self._reject(key, e)
                continue
            self.count.messages += 1

    def _on_command(self, c: Command, k: int, sent: float) -> None:
        """File a command's steps (its own and its plan's) from the open step k on; count latency (from the
        last tick to each herder's next command) and lateness.

        A command that starts before step k arrived late: it is counted, and only its rows for steps >= k
        are kept (the plan part may still be useful).
        """
        if c.herder not in self.live:
            return
        if c.k < k:
            self.count.late_commands += 1
        else:
            self.count.messages += 1
        if c.herder not in self._responded:  # the herder's first command since the last tick
            self._responded.add(c.herder)
            self.count.lateness_ms.append((self.clock() - sent) * 1e3)
        plan = self.plans.setdefault(c.herder, {})
        plan[c.k] = c.udot
        for j, row in enumerate(c.plan, start=c.k + 1):
            plan[j] = row
        if c.k < k:
            for j in range(c.k, k):
                plan.pop(j, None)

    def _covered(self, i: int, k: int) -> bool:
        """Whether herder i's command for step k is in."""
        return k in self.plans.get(i, ())

    def _on_status(self, st: HerderStatus, statuses: dict[int, HerderStatus], k: int) -> None:
        self.agent_rejected[st.herder] = max(self.agent_rejected.get(st.herder, 0), st.rejected)
        self.agent_missed_rounds[st.herder] = max(
            self.agent_missed_rounds.get(st.herder, 0), st.missed_rounds
        )
        if st.gossip_age_ms > 0:
            self.count.gossip_age_ms.append(st.gossip_age_ms)
        if st.k == k and st.herder in self.live:
            statuses[st.herder] = st
        if self.plant.is_round(st.k) and st.k <= self.plant.k and st.herder in self.live:
            self.round_statuses.setdefault(st.k, {})[st.herder] = st  # late ones too (realtime)

    def _record_round(self, k: int) -> None:
        """Record the herders' posteriors of round tick k (whatever statuses came for it) against tick k's truth."""
        statuses = self.round_statuses.pop(k, {})
        if self.erec is None or not statuses:
            return
        ids = np.array(sorted(statuses))
        xi = np.stack(
            [
                np.concatenate([np.asarray(statuses[i].x_hat).ravel(), np.asarray(statuses[i].u_hat).ravel()])
                for i in ids
            ]
        )
        nees_row = np.array([np.nan if statuses[i].nees is None else statuses[i].nees for i in ids])
        self.erec.record(k, xi, self.rec.x[k], self.rec.u[k], ids, nees=nees_row)
        for i in ids:
            st = statuses[i]
            self.fusion_records["gaps"].append(st.gap)
            self.fusion_records["supports"].append(int(np.sum(np.asarray(st.lam) > 1e-9)))
            self.fusion_records["solve_ms"].append(st.solve_ms)
            self.fusion_records["neighbours"].append(len(st.neighbours))

    def _step(self) -> None:
        """Integrate step k with every live herder's command for it (a missing one reuses its last)."""
        k = self.plant.k
        udot = np.zeros((self.sc.N, 2))
        for i in range(self.sc.N):
            if i in self.live:
                c = self.plans.get(i, {}).pop(k, None)
                if c is None:
                    c = self.last_cmd.get(i)
                if c is not None:
                    udot[i] = c
                    self.last_cmd[i] = c
        self.plant.step(udot)  # lost herders (and never-heard ones) stand still

    def _run_lockstep(self) -> None:
        """Per step k: publish tick k unless every live herder's command for k is already in (planned ahead
        at the last round), wait for the missing commands (and the round statuses), integrate."""
        K = self.sc.steps
        for k in range(K + 1):
            self.rec.record(k, self.plant.x, self.plant.u, self.plant.goal)
            self._poll_liveness()
            self._check_stop()
            statuses: dict[int, HerderStatus] = {}
            self._collect(k, statuses, self.clock())
            need_cmd = k < K
            need_status = self.erec is not None and self.plant.is_round(k)
            if need_cmd and not need_status and all(self._covered(i, k) for i in self.live):
                self._step()  # planned ahead: no tick, no wait
                self._status("running")
                continue
            sent = self._publish_tick()
            deadline = self.clock() + self.cfg.cmd_timeout_s
            while True:
                self._collect(k, statuses, sent)
                waiting = {
                    i
                    for i in self.live
                    if (need_cmd and not self._covered(i, k)) or (need_status and i not in statuses)
                }
                if not waiting:
                    break
                if self.clock() >= deadline:
                    self.count.missed_commands += len(waiting)
                    self._poll_liveness()
                    log.warning(
                        "tick %d: no command from herders %s within %.1f s",
                        k,
                        sorted(waiting),
                        self.cfg.cmd_timeout_s,
                    )
                    break
                cmd_missing = need_cmd and any(not self._covered(i, k) for i in waiting)
                got = self.cmd_sub.recv(0.02) if cmd_missing else self.status_sub.recv(0.02)
                if got is not None:
                    self._requeue(got, statuses, k, sent)
                self._poll_liveness()
            self._record_round(k)
            if k < K:
                self._step()
            self._status("running")

    def _requeue(
        self, got: tuple[str, bytes], statuses: dict[int, HerderStatus], k: int, sent: float
    ) -> None:
        """Handle one sample taken by a blocking recv exactly as _collect would."""
        key, payload = got
        try:
            msg = decode(payload, run=self.cfg.run, limits=self.limits)
        except DecodeError as e:
            self._reject(key, e)
            return
        if isinstance(msg, Command):
            self._on_command(msg, k, sent)
        elif isinstance(msg, HerderStatus):
            self._on_status(msg, statuses, k)
        elif not isinstance(msg, Command | HerderStatus):
            self._reject(key, DecodeError(f"unexpected {type(msg).__name__} on {key}"))

    def _run_realtime(self, t_start: float) -> None:
        """Wall-clock steps: at each due time close step k-1 with the commands in by then (planned rows
        included; a missing one is counted and the last reused), then publish tick k where a command for it
        is still missing (and at every round tick, with the measurements)."""
        K, dt = self.sc.steps, self.sc.dt_s
        statuses: dict[int, HerderStatus] = {}
        sent = t_start
        self._responded = set(self.live)  # commands before the first tick are not timed
        for k in range(K + 1):
            due = t_start + k * dt
            while (now := self.clock()) < due:  # until tick k is due, take tick k-1's commands as they come
                got = self.cmd_sub.recv(due - now)
                if got is not None:  # (before step 0: plans sent ahead of the start)
                    self._requeue(got, statuses, max(k - 1, 0), sent)
            self.count.tick_lateness_ms.append((self.clock() - due) * 1e3)
            if k > 0:  # close tick k-1: whatever arrived by now
                self._collect(k - 1, statuses, sent)
                missing = {i for i in self.live if not self._covered(i, k - 1)}
                self.count.missed_commands += len(missing)
                self._step()
            self.rec.record(k, self.plant.x, self.plant.u, self.plant.goal)
            self._poll_liveness()
            self._check_stop()
            statuses = {}
            self._collect(k, statuses, sent)
            if k == K or self.plant.is_round(k) or not all(self._covered(i, k) for i in self.live):
                sent = self._publish_tick()
            self._status("running")
        # give the last round's statuses time to come in (agents gossip after commanding in realtime)
        end = self.clock() + max(dt, 0.25)
        while self.clock() < end:
            self._collect(K, statuses, sent)
            time.sleep(0.001)
        for k_round in sorted(self.round_statuses):
            self._record_round(k_round)

    # -- verdict ------------------------------------------------------------------------------------------
    def _summary(self, mode: str, wall: float) -> dict[str, Any]:
        c = self.count
        extra: dict[str, Any] = {
            "comm": {
                "messages": c.messages,
                "dropped": self.cmd_sub.dropped + self.status_sub.dropped,
                "rejected": c.rejected + sum(self.agent_rejected.values()),
                "rejected_by_world": c.rejected,
                "rejected_by_herders": dict(sorted(self.agent_rejected.items())),
            },
            "runtime": {
                "missed_commands": c.missed_commands,
                "late_commands": c.late_commands,
                "command_latency_ms_p50": _pct(c.lateness_ms, 50),
                "command_latency_ms_p99": _pct(c.lateness_ms, 99),
                "tick_lateness_ms_p50": _pct(c.tick_lateness_ms, 50),
                "tick_lateness_ms_p99": _pct(c.tick_lateness_ms, 99),
                "missed_rounds": sum(self.agent_missed_rounds.values()),
                "gossip_age_ms_p50": _pct(c.gossip_age_ms, 50),
                "gossip_age_ms_p99": _pct(c.gossip_age_ms, 99),
            },
        }
        est = self.sc.estimation
        if self.erec is not None and est is not None:
            noise = float(np.sqrt(est.R))
            extra["estimation"] = self.erec.summary(noise, 2 * (self.sc.M + self.sc.N))
            fr = self.fusion_records
            extra["fusion"] = fusion_summary(
                est.solver, est.fusion, fr["gaps"], fr["supports"], fr["solve_ms"], fr["neighbours"]
            )
            extra["linearisation"] = est.linearisation
        s = summarize(self.rec, mode=mode, wall_time_s=wall, extra=extra)
        s["events"] = sorted(s["events"] + self.events, key=lambda e: e["t"])
        return s

    def _series(self) -> dict[str, Array]:
        if self.erec is None or self.sc.estimation is None:
            return {}
        return self.erec.series(float(np.sqrt(self.sc.estimation.R)))


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def run_world(
    config: WorldConfig,
    bus: Bus,
    clock: Callable[[], float] = time.monotonic,
    wall: Callable[[], float] = time.time,
) -> dict[str, Any]:
    """Run the world of one run over ``bus`` until the end; returns the summary (also written to out_dir).

    On any error the world tells the run (``world/status`` state ``failed`` with the reason) before raising.
    """
    world = World(config, bus, clock, wall)
    try:
        return world.serve()
    except BaseException as e:
        with contextlib.suppress(Exception):
            msg = WorldStatus(
                run=config.run,
                k=world.plant.k,
                t=float(world.plant.t),
                state="failed",
                detail={"error": f"{type(e).__name__}: {e}"[:1000]},
            )
            bus.publish(world.keys.world_status, msg.encode(), block=True)
        raise
