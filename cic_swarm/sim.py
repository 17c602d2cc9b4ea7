"""The in-process reference run (``cic-swarm sim``): the world and every herder agent — the very objects a
distributed run uses — in one process, on a virtual clock, over the in-memory network, in lockstep.

There is one orchestration of a round: the lockstep mode's (:mod:`cic_swarm.runtime.modes`), driving the
world's step logic and each agent's; one message count and one summary, the world's. ``sim`` differs from
``cic-swarm up --mode lockstep`` only in how messages travel (as objects, not encoded: there is nobody to
distrust in one process) and in that perfect-information herders, which all evaluate the same controller on
the same truth, share one evaluation per tick (:class:`~cic_swarm.agent.herder.TeamCommand`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cic_swarm.agent.herder import HerderCore, TeamCommand
from cic_swarm.agent.main import Agent, AgentConfig
from cic_swarm.agent.main import subscribe as agent_subscribe
from cic_swarm.core.models import Array
from cic_swarm.errors import RunError
from cic_swarm.metrics import Recorder, timeseries, write_outputs
from cic_swarm.record.recorder import SimRecord, attach_sim_recorder, close_sim_recorder
from cic_swarm.runtime.clock import Stopwatch, VirtualClock, stopwatch
from cic_swarm.runtime.endpoint import Endpoint
from cic_swarm.runtime.loop import DelayModel, VirtualRun
from cic_swarm.scenario import Scenario
from cic_swarm.transport.bus import InMemoryNetwork
from cic_swarm.world.main import World, WorldConfig
from cic_swarm.world.main import subscribe as world_subscribe

Progress = Callable[[int, int], None]

SIM_RUN = "sim"
"""The run id of an in-process run (it never leaves the process)."""


@dataclass
class RunResult:
    """What :func:`run_sim` returns: the summary (the keys of summary.json), the world's recorder (the truth
    and errors at every tick) and the estimation series; :meth:`timeseries` and :meth:`write` give the
    arrays and the files that ``cic-swarm sim`` writes."""

    summary: dict[str, Any]
    recorder: Recorder
    series: dict[str, Array]
    upto: int | None = None  # the last tick reached, when the run was interrupted

    def timeseries(self) -> dict[str, Array]:
        """The arrays of timeseries.npz by name (README, *timeseries.npz*: dimensions and units)."""
        return timeseries(self.recorder, self.series, self.upto)

    def write(self, out_dir: Path) -> None:
        """Write ``out_dir/summary.json`` and ``out_dir/timeseries.npz``."""
        write_outputs(out_dir, self.summary, self.recorder, self.series, self.upto)


class RunInterrupted(KeyboardInterrupt):
    """:func:`run_sim` was interrupted (Ctrl-C): ``result`` is the partial run (``"complete": false``, the
    simulated time reached), or None if it was interrupted before its first step."""

    def __init__(self, result: RunResult | None) -> None:
        super().__init__("interrupted")
        self.result = result


@dataclass
class VirtualSwarm:
    """A world and its agents on one virtual clock and network, ready to :meth:`run` (tests use it directly
    to run the realtime mode, or a lossy network, deterministically)."""

    world: World
    agents: list[Agent]
    runner: VirtualRun
    clock: VirtualClock
    network: InMemoryNetwork

    def run(self, until_s: float | None = None) -> dict[str, Any]:
        self.runner.run(until_s)
        if self.world.summary is None:
            raise RunError("the virtual run stopped before the world finished")
        return self.world.summary


def build_swarm(
    scenario: Scenario,
    *,
    mode: str = "lockstep",
    delay: DelayModel | None = None,
    objects: bool = True,
    stopwatch: Stopwatch = stopwatch,
    progress: Progress | None = None,
    record_problems: list[Array] | None = None,
    world_config: WorldConfig | None = None,
    agent_config: Callable[[int], AgentConfig] | None = None,
) -> VirtualSwarm:
    """The world and one agent per herder of ``scenario`` on a virtual clock (see :class:`VirtualSwarm`).

    ``objects``: messages travel as objects (``False``: encoded and decoded, as over Zenoh). ``delay``: the
    network's latency model (default: instantaneous).
    """
    clock = VirtualClock()
    net = InMemoryNetwork(objects=objects)
    runner = VirtualRun(clock, net, delay)
    wcfg = world_config or WorldConfig(run=SIM_RUN, scenario_toml="", autostart=True, mode=mode)
    wbus = net.bus("world")
    wep = Endpoint(wbus, wcfg.run, clock)
    world = World(wcfg, scenario, wep, stopwatch=stopwatch, progress=progress)
    world_subscribe(wep)
    team = TeamCommand(scenario) if scenario.estimation is None else None

    def make_agent(i: int, name: str) -> Agent:
        acfg = agent_config(i) if agent_config is not None else AgentConfig(run=wcfg.run, herder=i)
        ep = Endpoint(net.bus(name), wcfg.run, clock)
        agent_subscribe(ep, i)
        core = HerderCore(scenario, i, stopwatch=stopwatch, team=team, problems=record_problems)
        return Agent(acfg, scenario, ep, core=core)

    agents = [make_agent(i, f"herder-{i}") for i in range(scenario.N)]
    tokens = {a.i: a.ep.bus.declare_token(a.keys.alive_herder(a.i)) for a in agents}  # the roster
    wbus.declare_token(world.keys.alive_world)
    runner.add(world, wep)
    for a in agents:
        runner.add(a, a.ep)
    swarm = VirtualSwarm(world, agents, runner, clock, net)
    if any(f.kind != "partition" for f in scenario.faults):
        world.step_hook = ProcessFaults(swarm, make_agent, tokens)
    return swarm


class ProcessFaults:
    """The scenario's kills, restarts and freezes, done to the agents of a virtual run when the world's
    simulated time reaches them (``cic-swarm up`` does them to the processes: SIGKILL, a new process,
    SIGSTOP/SIGCONT)."""

    def __init__(
        self, swarm: VirtualSwarm, make_agent: Callable[[int, str], Agent], tokens: dict[int, Any]
    ) -> None:
        self.swarm, self.make_agent, self.tokens = swarm, make_agent, tokens
        self.todo = sorted(
            [(f.at_s, f.kind, f.herder) for f in swarm.world.sc.faults if f.kind != "partition"]
            + [(f.end_s, "thaw", f.herder) for f in swarm.world.sc.faults if f.kind == "freeze"],
            key=lambda a: a[0],
        )
        self.current = {a.i: a for a in swarm.agents}

    def __call__(self, world: World) -> None:
        while self.todo and self.todo[0][0] <= world.plant.t + 1e-9:
            _t, kind, h = self.todo.pop(0)
            assert h is not None
            agent = self.current[h]
            if kind == "kill":
                self.tokens.pop(h).close()  # the others see its token go, as when a process dies
                agent.ep.close()
                agent.stop()
            elif kind == "restart":
                fresh = self.make_agent(h, f"herder-{h}-restart")
                self.swarm.agents.append(fresh)
                self.current[h] = fresh
                self.swarm.runner.add(fresh, fresh.ep)
                self.tokens[h] = fresh.ep.bus.declare_token(fresh.keys.alive_herder(h))
            elif kind == "freeze":
                self.swarm.runner.freeze(agent)
            else:
                self.swarm.runner.thaw(agent)
            world.events.append({"t": float(world.plant.t), "event": kind, "herder": h})


def run_sim(
    scenario: Scenario,
    *,
    progress: Progress | None = None,
    clock: Stopwatch = stopwatch,
    record_problems: list[Array] | None = None,
    protocol: str = "lockstep",
    record: SimRecord | None = None,
) -> RunResult:
    """Run a whole scenario in this process; ``progress(k, K)`` is called every 1 % of the run. Ctrl-C
    raises :class:`RunInterrupted` (a KeyboardInterrupt) that holds the partial result.

    ``clock`` measures the wall time; ``record_problems``, when given a list, receives every fusion problem
    (k, d, d) solved (for tests and benchmarks). ``protocol``: the stepping mode the world and the agents
    follow on the virtual clock — ``lockstep`` (the reference, = ``up --mode lockstep``) or ``realtime`` (the
    realtime protocol, deterministically: the network's latency from ``[network]`` is virtual time too; the
    herders' computing takes none). ``record``: write every message of the run (and the derived channels) to
    an MCAP file (:mod:`cic_swarm.record`).
    """
    t0 = clock()
    swarm = build_swarm(
        scenario, mode=protocol, stopwatch=clock, progress=progress, record_problems=record_problems
    )
    tap = attach_sim_recorder(swarm.network, swarm.clock, SIM_RUN, record) if record else None
    upto: int | None = None
    try:
        with swarm.runner.interrupt_on_sigint():
            summary = swarm.run()
    except KeyboardInterrupt:
        partial = swarm.world.write_partial()
        if tap is not None:
            close_sim_recorder(*tap, swarm.clock, partial or {})
        if partial is None:
            raise RunInterrupted(None) from None
        summary, upto = partial, swarm.world.rec.last_k
        result = RunResult(summary, swarm.world.rec, swarm.world.series(upto), upto)
        _timing(summary, clock() - t0)
        raise RunInterrupted(result) from None
    _timing(summary, clock() - t0)
    if tap is not None:
        close_sim_recorder(*tap, swarm.clock, summary)
    return RunResult(summary, swarm.world.rec, swarm.world.series())


def _timing(summary: dict[str, Any], wall: float) -> None:
    summary["mode"] = "sim"
    summary["wall_time_s"] = wall
    summary["real_time_factor"] = summary["sim_time_s"] / wall if wall > 0 else None
