"""``cic-swarm bench ic``: the cost of one IC step, analytic Jacobians vs central finite differences.

The authors' code differentiates the evader model numerically (central differences); cic_swarm uses the
analytic Jacobians of spec §2. Both are timed here in the same run on the same model and states, and the
ratio is reported, with the real-time factor of ``sim`` on the paper's four perfect-information scenarios.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from cic_swarm.core.control import ICGains, ic_output_law
from cic_swarm.core.models import Array, HerdModel, evader_jacobians, evader_velocity
from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim

SIM_SCENARIOS = (
    "paper-5x5-inverse",
    "paper-5x5-exponential",
    "paper-3x3-heterogeneous",
    "paper-massive-50x5",
)


def fd_jacobians(model: HerdModel, x: Array, u: Array, eps: float = 1e-6) -> tuple[Array, Array, Array]:
    """f, ∂f/∂x, ∂f/∂u by central differences (2·(2M+2N) model evaluations) — the baseline."""
    f = evader_velocity(model, x, u).reshape(-1)
    xs, us = x.reshape(-1), u.reshape(-1)
    Jx = np.empty((f.size, xs.size))
    Ju = np.empty((f.size, us.size))
    for k in range(xs.size):
        xp, xm = xs.copy(), xs.copy()
        xp[k] += eps
        xm[k] -= eps
        Jx[:, k] = (
            evader_velocity(model, xp.reshape(-1, 2), u) - evader_velocity(model, xm.reshape(-1, 2), u)
        ).reshape(-1) / (2 * eps)
    for k in range(us.size):
        up, um = us.copy(), us.copy()
        up[k] += eps
        um[k] -= eps
        Ju[:, k] = (
            evader_velocity(model, x, up.reshape(-1, 2)) - evader_velocity(model, x, um.reshape(-1, 2))
        ).reshape(-1) / (2 * eps)
    return f, Jx, Ju


def _ic_step(
    jac: Callable[[HerdModel, Array, Array], tuple[Array, Array, Array]],
    model: HerdModel,
    gains: ICGains,
    x: Array,
    u: Array,
    x_ref: Array,
) -> Array:
    f, Jfx, Ju = jac(model, x, u)
    Jfx.flat[:: Jfx.shape[0] + 1] += gains.F1
    z = np.zeros_like(f)
    return ic_output_law(f, Jfx, Ju, f, x.reshape(-1), x_ref.reshape(-1), z, gains)


def _time(fn: Callable[[], Any], clock: Callable[[], float], min_total_s: float = 0.3) -> float:
    """Median seconds per call over batches (at least min_total_s of work)."""
    fn()
    n, t0 = 0, clock()
    while clock() - t0 < 0.05:
        fn()
        n += 1
    batch = max(1, n)
    samples: list[float] = []
    start = clock()
    while clock() - start < min_total_s or len(samples) < 5:
        t1 = clock()
        for _ in range(batch):
            fn()
        samples.append((clock() - t1) / batch)
    return statistics.median(samples)


def run_ic_bench(
    *,
    clock: Callable[[], float] = time.perf_counter,
    include_sim: bool = True,
    console: Console | None = None,
) -> dict[str, Any]:
    """Time IC steps (5×5 inverse and exponential, 50×5 with cohesion, the 3×3 heterogeneous herd) and,
    optionally, whole ``sim`` runs."""
    console = console or Console()
    rng = np.random.default_rng(0)
    cases = []
    for label, M, N, model in (
        ("5×5 inverse", 5, 5, HerdModel.uniform(5, "inverse", theta=1.0)),
        ("5×5 exponential", 5, 5, HerdModel.uniform(5, "exponential", theta=0.5)),
        ("50×5 inverse + cohesion", 50, 5, load_scenario("paper-massive-50x5").herd_model()),
        ("3×3 heterogeneous", 3, 3, load_scenario("paper-3x3-heterogeneous").herd_model()),
    ):
        x = rng.normal([3.0, 2.0], 1.0, size=(M, 2))
        ang = 2 * np.pi * np.arange(N) / N
        u = x.mean(axis=0) + 7.0 * np.c_[np.cos(ang), np.sin(ang)]
        x_ref = x + rng.normal(0, 0.5, size=x.shape)
        gains = ICGains()
        args = (model, gains, x, u, x_ref)
        ta = _time(lambda args=args: _ic_step(evader_jacobians, *args), clock)  # type: ignore[misc]
        tf = _time(lambda args=args: _ic_step(fd_jacobians, *args), clock)  # type: ignore[misc]
        ua = _ic_step(evader_jacobians, model, gains, x, u, x_ref)
        uf = _ic_step(fd_jacobians, model, gains, x, u, x_ref)
        cases.append(
            {
                "case": label,
                "analytic_us": ta * 1e6,
                "fd_us": tf * 1e6,
                "speedup": tf / ta,
                "udot_diff": float(np.abs(ua - uf).max()),
            }
        )
    console.print(_ic_table(cases))
    sims = _sim_runs(clock, console) if include_sim else []
    return {"ic_step": cases, "sim": sims}


def _ic_table(cases: list[dict[str, Any]]) -> Table:
    table = Table(title="One IC step: analytic Jacobians vs central differences (same run)")
    for c in ("case", "analytic [µs]", "finite diff. [µs]", "speed-up", "max |Δu̇| [m/s]"):
        table.add_column(c, justify="right")
    for case in cases:
        table.add_row(
            str(case["case"]),
            f"{case['analytic_us']:.1f}",
            f"{case['fd_us']:.1f}",
            f"{case['speedup']:.1f}×",
            f"{case['udot_diff']:.1e}",
        )
    return table


def _sim_runs(clock: Callable[[], float], console: Console) -> list[dict[str, Any]]:
    """Whole ``sim`` runs of :data:`SIM_SCENARIOS`: their real-time factors, printed as a table."""
    st = Table(title="cic-swarm sim: real-time factor (perfect information)")
    for c in ("scenario", "sim time [s]", "wall [s]", "real-time factor", "success"):
        st.add_column(c, justify="right")
    sims = []
    for name in SIM_SCENARIOS:
        r = run_sim(load_scenario(name), clock=clock).summary
        sims.append(
            {
                "scenario": name,
                "sim_time_s": r["sim_time_s"],
                "wall_time_s": r["wall_time_s"],
                "real_time_factor": r["real_time_factor"],
                "success": r["success"],
            }
        )
        st.add_row(
            name,
            f"{r['sim_time_s']:g}",
            f"{r['wall_time_s']:.2f}",
            f"{r['real_time_factor']:.0f}×",
            "yes" if r["success"] else "no",
        )
    console.print(st)
    return sims
