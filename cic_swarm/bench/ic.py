"""``cic-swarm bench ic``: the cost of one control step — the compiled core against the numpy reference, and
analytic Jacobians against central finite differences — and of whole ``sim`` runs, in one run.

The authors' code differentiates the evader model numerically (central differences); cic_swarm uses the
analytic Jacobians of spec §2, evaluated by one of two :mod:`cic_swarm.core.backend` implementations: the
numpy reference (the oracle) and the compiled ``fast`` core. All are timed here in the same run on the same
model and states (the backends alternately, so that other load on the machine hits both alike), and the
ratios are reported; then the CPU time per simulated second of ``sim`` on the paper's scenarios (CIC
included) with each backend, run alternately, and the largest difference of their summary numbers.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from cic_swarm.core.backend import CoreBackend, core_backend
from cic_swarm.core.control import ICGains, ic_output_law
from cic_swarm.core.estimator import EstimateState
from cic_swarm.core.models import Array, HerdModel, evader_jacobians, evader_velocity
from cic_swarm.scenario import Scenario, load_scenario
from cic_swarm.sim import run_sim

SIM_SCENARIOS = (
    "paper-cic-5x5-inverse",
    "paper-5x5-inverse",
    "paper-5x5-exponential",
    "paper-3x3-heterogeneous",
    "paper-massive-50x5",
)
TIMING_KEYS = frozenset({"wall_time_s", "real_time_factor", "runtime", "fusion"})
"""Summary keys that measure the machine, not the run (left out of the fast-vs-reference comparison)."""
_WARM_UP_S = 1.0
"""Simulated seconds of the untimed run of each core before a scenario's timed runs: without it the first timed
run of the fast core carried the kernels' compile (a 0.23× "speed-up" was printed so, session 9)."""
_TIMED_RUNS = 3
"""Timed runs of each core per scenario, alternately; the median is reported (of two, the median was their mean:
one disturbed run — a second of the machine's load — moved the ratio by 10–15 %, session 10)."""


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


def _core_step(
    core: CoreBackend, model: HerdModel, gains: ICGains, x: Array, u: Array, x_ref: Array
) -> Array:
    """One herder control step on a backend: f and the Jacobians, then the IC law (what the herder runs)."""
    f, J_fx, J_u = core.evader_jacobians(model, x, u)
    return core.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, np.zeros_like(x))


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
    fast, ref = core_backend("fast"), core_backend("reference")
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
        d = 2 * (M + N)
        A = rng.normal(size=(d, d))
        est = EstimateState(rng.normal(size=d), A @ A.T / d + np.eye(d))
        f, J_fx, J_u = ref.evader_jacobians(model, x, u)
        udot = ref.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, np.zeros_like(x))
        step = {c.name: functools.partial(_core_step, c, *args) for c in (ref, fast)}
        pred = {
            c.name: functools.partial(c.predict, est, f, J_fx, J_u, udot, 0.01, 0.02) for c in (ref, fast)
        }
        t_step = _alternate(step, clock)
        t_pred = _alternate(pred, clock)
        tf = _time(lambda args=args: _ic_step(fd_jacobians, *args), clock)  # type: ignore[misc]
        ua = _ic_step(evader_jacobians, model, gains, x, u, x_ref)
        uf = _ic_step(fd_jacobians, model, gains, x, u, x_ref)
        cases.append(
            {
                "case": label,
                "d": d,
                "analytic_us": t_step["reference"] * 1e6,
                "fast_us": t_step["fast"] * 1e6,
                "fast_speedup": t_step["reference"] / t_step["fast"],
                "fast_udot_diff": float(np.abs(_core_step(fast, *args) - _core_step(ref, *args)).max()),
                "predict_reference_us": t_pred["reference"] * 1e6,
                "predict_fast_us": t_pred["fast"] * 1e6,
                "predict_speedup": t_pred["reference"] / t_pred["fast"],
                "fd_us": tf * 1e6,
                "speedup": tf / t_step["reference"],
                "udot_diff": float(np.abs(ua - uf).max()),
            }
        )
    console.print(_ic_table(cases))
    sims = _sim_runs(clock, console) if include_sim else []
    return {"ic_step": cases, "sim": sims}


def _alternate(
    fns: Mapping[str, Callable[[], Any]], clock: Callable[[], float], rounds: int = 3
) -> dict[str, float]:
    """Median seconds per call of each function, timed in alternation (``rounds`` times each, then the
    median of those), so that load that comes and goes on a shared machine falls on all of them alike."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            times[k].append(_time(fn, clock, min_total_s=0.1))
    return {k: statistics.median(v) for k, v in times.items()}


def _ic_table(cases: list[dict[str, Any]]) -> Table:
    table = Table(
        title="One control step: compiled core vs numpy reference vs central differences (same run)"
    )
    for c in (
        "case",
        "d",
        "IC step reference [µs]",
        "IC step fast [µs]",
        "fast speed-up",
        "predict reference [µs]",
        "predict fast [µs]",
        "fast speed-up ",
        "finite diff. [µs]",
        "analytic vs FD",
        "max |Δu̇| fast−ref / FD−analytic [m/s]",
    ):
        table.add_column(c, justify="right")
    for case in cases:
        table.add_row(
            str(case["case"]),
            str(case["d"]),
            f"{case['analytic_us']:.1f}",
            f"{case['fast_us']:.1f}",
            f"{case['fast_speedup']:.1f}×",
            f"{case['predict_reference_us']:.1f}",
            f"{case['predict_fast_us']:.1f}",
            f"{case['predict_speedup']:.1f}×",
            f"{case['fd_us']:.1f}",
            f"{case['speedup']:.1f}×",
            f"{case['fast_udot_diff']:.1e} / {case['udot_diff']:.1e}",
        )
    return table


def _numbers(d: Any, prefix: str = "") -> Iterator[tuple[str, float]]:
    """Every number of a summary (nested dicts and lists flattened), timing keys left out."""
    if isinstance(d, dict):
        for k, v in d.items():
            if not prefix and k in TIMING_KEYS:
                continue
            yield from _numbers(v, f"{prefix}{k}.")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _numbers(v, f"{prefix}{i}.")
    elif isinstance(d, int | float) and not isinstance(d, bool):
        yield prefix.rstrip("."), float(d)


def summary_difference(a: dict[str, Any], b: dict[str, Any]) -> float:
    """max |a − b| / max(|a|, 1e-12) over the numbers of two summaries (timings left out); inf when their
    keys or non-numeric values differ."""
    na, nb = dict(_numbers(a)), dict(_numbers(b))
    if na.keys() != nb.keys():
        return float("inf")
    return max((abs(na[k] - nb[k]) / max(abs(na[k]), 1e-12) for k in na), default=0.0)


def _cpu_run(sc: Scenario, cpu: Callable[[], float]) -> tuple[float, dict[str, Any]]:
    c0 = cpu()
    summary = run_sim(sc).summary
    return cpu() - c0, summary


def _sim_runs(
    clock: Callable[[], float], console: Console, cpu: Callable[[], float] = time.process_time
) -> list[dict[str, Any]]:
    """Whole ``sim`` runs of :data:`SIM_SCENARIOS` with each core, alternately (reference, fast, reference,
    fast, …), after a short untimed run of each (:data:`_WARM_UP_S`): CPU time per simulated second of each
    (the median of its :data:`_TIMED_RUNS` runs), their ratio, the real-time factor of the fast runs and the largest relative
    difference of the two summaries."""
    st = Table(
        title="cic-swarm sim: CPU per simulated second, numpy reference vs compiled core (alternately)"
    )
    for c in (
        "scenario",
        "sim time [s]",
        "reference [ms CPU / sim s]",
        "fast [ms CPU / sim s]",
        "reference / fast",
        "real-time factor (fast)",
        "max rel. diff. of summary",
        "success",
    ):
        st.add_column(c, justify="right")
    sims = []
    for name in SIM_SCENARIOS:
        base = load_scenario(name)
        cpu_s: dict[str, list[float]] = {"reference": [], "fast": []}
        summaries: dict[str, dict[str, Any]] = {}
        console.print(f"[bold]{name}[/bold]: an untimed {_WARM_UP_S:g} s run of each core …")
        for backend in ("reference", "fast"):  # untimed: the kernels' compile or load, first-call imports
            run_sim(dataclasses.replace(base, core=backend, duration_s=min(base.duration_s, _WARM_UP_S)))
        for n in range(_TIMED_RUNS):
            console.print(
                f"[bold]{name}[/bold]: {base.duration_s:g} s with each core ({n + 1}/{_TIMED_RUNS}) …"
            )
            for backend in ("reference", "fast"):
                used, summaries[backend] = _cpu_run(dataclasses.replace(base, core=backend), cpu)
                cpu_s[backend].append(used)
        r = summaries["fast"]
        per_s = {k: 1e3 * statistics.median(v) / r["sim_time_s"] for k, v in cpu_s.items()}
        diff = summary_difference(summaries["reference"], r)
        sims.append(
            {
                "scenario": name,
                "sim_time_s": r["sim_time_s"],
                "cpu_ms_per_sim_s_reference": per_s["reference"],
                "cpu_ms_per_sim_s_fast": per_s["fast"],
                "ratio": per_s["reference"] / per_s["fast"],
                "wall_time_s": r["wall_time_s"],
                "real_time_factor": r["real_time_factor"],
                "summary_max_rel_diff": diff,
                "success": r["success"],
            }
        )
        st.add_row(
            name,
            f"{r['sim_time_s']:g}",
            f"{per_s['reference']:.1f}",
            f"{per_s['fast']:.1f}",
            f"{per_s['reference'] / per_s['fast']:.2f}×",
            f"{r['real_time_factor']:.0f}×",
            f"{diff:.1e}",
            "yes" if r["success"] else "no",
        )
    console.print(st)
    return sims
