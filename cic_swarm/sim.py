"""The in-process reference run (``cic-swarm sim``): the world's plant and the herders' step logic in one
process, in the order the distributed lockstep run executes them.

With perfect information (no ``[estimation]``) every herder evaluates the same controller on the same truth,
so the team's command is computed once and each herder applies its own row — bit-identical to N agents each
computing it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cic_swarm.agent.herder import HerderCore
from cic_swarm.core.estimator import nees
from cic_swarm.core.models import Array
from cic_swarm.metrics import EstimationRecorder, Recorder, fusion_summary, summarize
from cic_swarm.scenario import Scenario
from cic_swarm.world.plant import Plant

Progress = Callable[[int, int], None]


@dataclass
class RunResult:
    summary: dict[str, Any]
    recorder: Recorder
    series: dict[str, Array]


def run_sim(
    scenario: Scenario,
    *,
    progress: Progress | None = None,
    clock: Callable[[], float] = time.perf_counter,
    record_problems: list[Array] | None = None,
) -> RunResult:
    """Run a whole scenario in this process; ``progress(k, K)`` is called every 1 % of the run.

    ``record_problems``, when given a list, receives every fusion problem (k, d, d) solved (for tests).
    """
    if scenario.estimation is None:
        return _run_perfect(scenario, progress, clock)
    return _run_cic(scenario, progress, clock, record_problems)


def _run_perfect(scenario: Scenario, progress: Progress | None, clock: Callable[[], float]) -> RunResult:
    plant = Plant(scenario)
    rec = Recorder(scenario)
    controller = scenario.make_controller()
    K = scenario.steps
    every = max(1, K // 100)
    t0 = clock()
    for k in range(K):
        rec.record(k, plant.x, plant.u, plant.goal)
        udot = controller.velocities(plant.x, plant.u, plant.t)
        plant.step(udot)
        if progress is not None and k % every == 0:
            progress(k, K)
    rec.record(K, plant.x, plant.u, plant.goal)
    wall = clock() - t0
    if progress is not None:
        progress(K, K)
    msgs = (
        K + 1
    ) + K * scenario.N  # a tick with the truth every tick (the last included), one command per herder
    return RunResult(
        summarize(rec, mode="sim", wall_time_s=wall, extra={"comm": comm_summary(msgs)}), rec, {}
    )


def comm_summary(messages: int, dropped: int = 0, rejected: int = 0) -> dict[str, int]:
    return {"messages": messages, "dropped": dropped, "rejected": rejected}


def _run_cic(
    scenario: Scenario,
    progress: Progress | None,
    clock: Callable[[], float],
    record_problems: list[Array] | None,
) -> RunResult:
    """CIC: every herder estimates with its own CO-DKF and runs IC on its own estimate (paper IV-C)."""
    est = scenario.estimation
    assert est is not None
    plant = Plant(scenario)
    rec = Recorder(scenario)
    erec = EstimationRecorder(scenario, plant.round_every)
    herders = [HerderCore(scenario, i, clock=clock) for i in range(scenario.N)]
    K, N = scenario.steps, scenario.N
    every = max(1, K // 100)
    xi_true = np.empty(2 * (scenario.M + N))
    messages = 0
    t0 = clock()
    for k in range(K + 1):
        rec.record(k, plant.x, plant.u, plant.goal)
        if plant.is_round(k):
            xi_true[: 2 * scenario.M] = plant.x.reshape(-1)
            xi_true[2 * scenario.M :] = plant.u.reshape(-1)
            meas = plant.measure_all()
            pairs = {h.i: h.info_pair(*meas[h.i]) for h in herders}
            positions = {h.i: h.reported_position() for h in herders}
            if record_problems is not None:
                from cic_swarm.core.estimator import neighbours

                for h in herders:
                    ids = neighbours(h.i, positions, est.comm_radius_m)
                    if len(ids) > 1:
                        record_problems.append(np.stack([pairs[j].S for j in ids]))
            for h in herders:
                h.round_update(pairs, positions)
            ests = [h.est for h in herders if h.est is not None]
            erec.record(
                k,
                np.stack([e.xi for e in ests]),
                plant.x,
                plant.u,
                nees=np.array([nees(e, xi_true) for e in ests]),
            )
            messages += 2 * N  # a measurement to and an information pair from every herder
        if k == K:
            messages += 1  # the last tick (no commands follow it)
            break
        t = plant.t
        cmd = np.empty((N, 2))
        for h in herders:
            cmd[h.i] = h.own_command(h.command(t))
        for h in herders:
            h.predict(t)
        plant.step(cmd)
        if k % plant.round_every == 0:
            messages += 1 + N  # a tick, and every herder's plan up to the next round (one command each)
        if progress is not None and k % every == 0:
            progress(k, K)
    wall = clock() - t0
    if progress is not None:
        progress(K, K)
    noise_std = float(np.sqrt(est.R))
    d = 2 * (scenario.M + N)
    gaps = [g for h in herders for g in h.stats.gaps]
    extra = {
        "estimation": erec.summary(noise_std, d),
        "fusion": fusion_summary(
            est.solver,
            est.fusion,
            gaps,
            [s for h in herders for s in h.stats.supports],
            [m for h in herders for m in h.stats.solve_ms],
            [n for h in herders for n in h.stats.neighbours],
        ),
        "comm": comm_summary(messages),
        "linearisation": est.linearisation,
    }
    return RunResult(summarize(rec, mode="sim", wall_time_s=wall, extra=extra), rec, erec.series(noise_std))
