"""The plant: ground truth of evaders and herder bodies, integrated by forward Euler (spec §3 step 7).

Pure step logic, no I/O: the world process and the in-process ``sim`` both drive this class.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cic_swarm.core.estimator import MeasurementModel
from cic_swarm.core.models import Array
from cic_swarm.scenario import Scenario

NOISE_STREAM = 2
"""Child stream of the scenario seed that draws the measurement noise (the world's only randomness)."""


class Plant:
    """Truth x (M, 2), u (N, 2) at tick k (t = k·dt). ``step`` applies herder velocities for one tick."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.model = scenario.herd_model()
        self.core = scenario.core_backend()  # the per-step core ([core] backend)
        self.dt = scenario.dt_s
        self.v_max = scenario.v_max
        self.x: Array = scenario.x0()
        self.u: Array = scenario.u0()
        self.k = 0
        self.goal = scenario.make_goal()  # the world's own view of the task, on the truth (for the verdict)
        est = scenario.estimation
        self.sensors = (
            None if est is None else MeasurementModel(scenario.M, scenario.N, est.sensing_radius_m, est.R)
        )
        self.round_every = 0 if est is None else round(est.comm_period_s / scenario.dt_s)
        self.rng = np.random.default_rng([scenario.seed, NOISE_STREAM])

    def is_round(self, k: int | None = None) -> bool:
        """True at communication-round ticks (k = 0, R, 2R, …) of an estimating scenario."""
        k = self.k if k is None else k
        return self.round_every > 0 and k % self.round_every == 0

    def measure_all(self, herders: list[int] | None = None) -> dict[int, tuple[NDArray[np.int_], Array]]:
        """Noisy measurements of the listed herders (default all), drawn in ascending herder order."""
        assert self.sensors is not None
        ids = range(self.scenario.N) if herders is None else sorted(herders)
        return {i: self.sensors.measure(i, self.x, self.u, self.rng) for i in ids}

    @property
    def t(self) -> float:
        return self.k * self.dt

    def step(self, udot: Array) -> None:
        """x ← x + T f(x, u); u ← u + T clip(u̇); k ← k + 1. ``udot`` is (N, 2), clipped here to v_max."""
        if udot.shape != self.u.shape:
            raise ValueError(f"udot has shape {udot.shape}, expected {self.u.shape}")
        self.x, self.u = self.core.plant_step(self.model, self.x, self.u, udot, self.dt, self.v_max)
        self.k += 1

    def min_distance(self) -> float:
        """Smallest herder–evader distance now [m]."""
        d = self.x[None, :, :] - self.u[:, None, :]
        return float(np.sqrt((d**2).sum(axis=2).min()))
