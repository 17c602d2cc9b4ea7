"""Benchmark of the CO-DKF prior fusion: the fast solver against the CVXPY/Clarabel SDP (spec co-dkf.md §4).

For every (d, k) it draws random CIC-like fusion problems, times :func:`cic_swarm.core.fusion.solve_fast`
(median over repeats) and :func:`cic_swarm.core.fusion.solve_cvxpy` (in a child process with a memory limit
and a wall-clock budget), and compares the objectives evaluated exactly at both λ.

The module also holds the problem generator shared with the tests and the loader of recorded problems
(``tests/data/fusion_recorded.npz``).
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import pickle
import re
import resource
import statistics
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cic_swarm.core.backend import FastCore, core_backend
from cic_swarm.core.fusion import OBJECTIVES, solve_cvxpy, solve_fast
from cic_swarm.errors import FusionError

Array = NDArray[np.float64]


class FusionBenchRow(TypedDict):
    """One (d, k) cell of the fusion benchmark (a plain dict at run time)."""

    d: int
    k: int
    objective: str
    problems: int
    fast_median_ms: float
    """the fast solver on the numpy reference evaluations (the oracle)."""
    compiled_median_ms: float
    """the compiled quasi-Newton solver (``FastCore.quasi_newton``, from the diagonal surrogate's optimum; the
    runs' ``FastCore.newton`` uses it from ``kernels.QUASI_NEWTON_MIN_DIM`` = 48 on and the previous solver
    below), timed alternately with the others."""
    previous_median_ms: float
    """the previous compiled solver (``FastCore.newton_previous``: exact Newton from the uniform λ)."""
    compiled_speedup: float
    """fast_median_ms / compiled_median_ms."""
    previous_speedup: float
    """previous_median_ms / compiled_median_ms (the two timed in the same run, alternately)."""
    compiled_rel_diff_max: float
    """max over the problems of |f(λ_compiled) − f(λ_reference)| / |f(λ_reference)| (and the same for the
    previous compiled solver, whichever is larger)."""
    fast_max_iterations: int
    """max Newton iterations of the reference (and of the previous compiled solver, the same method)."""
    compiled_max_iterations: int
    """max quasi-Newton steps of the compiled solver."""
    fast_max_gap: float
    """max over the problems of the fast solver's Frank–Wolfe gap (absolute)."""
    cvxpy_status: str
    """``ok`` | ``partial`` (budget hit after ≥ 1 solve) | ``timeout`` | ``memory`` | ``killed`` | ``error``
    | ``skipped`` (a smaller cell already exceeded the budget)."""
    cvxpy_solved: int
    cvxpy_median_ms: float | None
    """median over the solved problems; None when CVXPY exceeded the budget (``cvxpy_solved == 0``)."""
    ratio: float | None
    """cvxpy median / fast median (the reference evaluations)."""
    compiled_ratio: float | None
    """cvxpy median / compiled median."""
    rel_diff_max: float | None
    """max over the solved problems of |f(λ_fast) − f(λ_cvxpy)| / |f(λ_fast)|, both evaluated exactly."""
    cvxpy_detail: str


# --------------------------------------------------------------------------------------------------------
# problems


def random_fusion_problem(rng: np.random.Generator, d: int, k: int, block: int = 2) -> Array:
    """A random, CIC-like fusion problem: k correlated prior informations of dimension d.

    Each prior covariance shares a common part C (random orientation, spectrum spread over 0.5–3 decades,
    drawn per problem) and adds its own: per entity block of ``block`` coordinates, a small or a large extra
    variance (the neighbour sees or does not see that entity), plus a random rank-2 correlated term.
    S_j = P_j⁻¹ (through Cholesky), symmetrised. Condition numbers of S_j range over ≈ 10¹–10⁴.

    Parameters
    ----------
    rng : the random generator (never the global state).
    d : state dimension.
    k : number of neighbours (priors).
    block : coordinates per entity (2 for planar positions).

    Returns
    -------
    (k, d, d) symmetric positive definite information matrices.
    """
    if d < 1 or k < 1 or block < 1:
        raise FusionError(f"random_fusion_problem needs d, k, block >= 1, got d={d}, k={k}, block={block}")
    U = np.linalg.qr(rng.standard_normal((d, d)))[0]
    spread = rng.uniform(0.5, 3.0)
    C = (U * 10.0 ** rng.uniform(-spread, 0.0, d)) @ U.T
    n_blocks = -(-d // block)
    out = np.empty((k, d, d))
    for j in range(k):
        seen = rng.random(n_blocks) < 0.5
        per_block = np.where(
            seen, 10.0 ** rng.uniform(-2.5, -1.0, n_blocks), 10.0 ** rng.uniform(-0.5, 1.0, n_blocks)
        )
        D = np.repeat(per_block, block)[:d]
        B = 0.3 * rng.standard_normal((d, 2))
        P_j = C + np.diag(D) + B @ B.T
        cf = scipy.linalg.cho_factor(P_j, lower=True)
        S_j = scipy.linalg.cho_solve(cf, np.eye(d))
        out[j] = 0.5 * (S_j + S_j.T)
    return out


def random_fusion_problems(seed: int, d: int, k: int, n: int) -> list[Array]:
    """``n`` problems of :func:`random_fusion_problem` from ``numpy.random.default_rng([seed, d, k])``."""
    rng = np.random.default_rng([seed, d, k])
    return [random_fusion_problem(rng, d, k) for _ in range(n)]


_RECORDED_KEY = re.compile(r"S_(\d+)")


def load_recorded_problems(path: str | Path) -> list[Array]:
    """Load recorded fusion problems: every array ``S_<n>`` of shape (k, d, d) of an ``.npz``, in order of n.

    Parameters
    ----------
    path : the ``.npz`` file (e.g. ``tests/data/fusion_recorded.npz``); loaded without pickle.

    Returns
    -------
    list of (k, d, d) float64 arrays (validated by the solvers, not here).

    Raises
    ------
    FileNotFoundError
        When the file does not exist.
    FusionError
        When an ``S_<n>`` array is not (k, d, d) or the file holds none.
    """
    with np.load(Path(path), allow_pickle=False) as data:
        names = sorted(data.files)
        keys = sorted(
            (int(m.group(1)), key) for key in data.files if (m := _RECORDED_KEY.fullmatch(key)) is not None
        )
        problems: list[Array] = []
        for _, key in keys:
            arr = np.asarray(data[key], dtype=np.float64)
            if arr.ndim != 3 or arr.shape[1] != arr.shape[2] or arr.shape[0] < 1:
                raise FusionError(f"{path}: {key} must have shape (k, d, d), got shape {arr.shape}")
            problems.append(arr)
    if not problems:
        raise FusionError(f"{path}: no arrays named S_<n> (found {names})")
    return problems


# --------------------------------------------------------------------------------------------------------
# the CVXPY child


def _cvxpy_worker(conn: Connection, problems: list[Array], objective: str, memory_budget_mb: int) -> None:
    """Child process: cap the address space, then solve the problems one by one, reporting each."""
    failure: tuple[str, str] | None = None
    # the report of a MemoryError, pickled while memory is still there: under the cap, pickling it (or
    # anything) can fail again, and the parent would only see the child exit without a word
    memory_report = pickle.dumps(("memory", f"MemoryError under RLIMIT_AS = {memory_budget_mb} MiB"))
    try:
        # import CVXPY and touch BLAS/LAPACK before the cap: the budget is for the solves, and OpenBLAS spins
        # (instead of failing) when it cannot allocate its first buffers
        importlib.import_module("cvxpy")
        scipy.linalg.cho_factor(np.eye(4) @ np.eye(4))
        # numpy's own OpenBLAS too: the priors' check (fusion._as_stack) factorises with it
        np.linalg.cholesky(np.eye(4)[None])
        _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        limit = int(memory_budget_mb) * 2**20
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
        for i, S in enumerate(problems):
            t0 = time.perf_counter()
            res = solve_cvxpy(S, objective)
            conn.send(("ok", i, time.perf_counter() - t0, res.objective))
        conn.send(("done", ""))
    except MemoryError:
        with contextlib.suppress(Exception):
            conn.send_bytes(memory_report)  # (what conn.send would write: the parent's recv unpickles it)
        conn.close()
        return
    except Exception as exc:  # reported to the parent, which decides; the child must not hang
        failure = ("error", f"{type(exc).__name__}: {exc}")
    # outside the handlers the traceback (and the solver's arrays it holds) is gone: memory to report with
    if failure is not None:
        with contextlib.suppress(Exception):
            conn.send(failure)
    conn.close()


class _ChildOutcome(TypedDict):
    status: str
    detail: str
    seconds: dict[int, float]
    objective: dict[int, float]


def _run_cvxpy_child(
    problems: list[Array],
    objective: str,
    time_budget_s: float,
    memory_budget_mb: int,
    on_solved: Callable[[int], None],
) -> _ChildOutcome:
    """Run :func:`_cvxpy_worker` in a spawned child; kill it when the wall-clock budget runs out.

    The budget is real (monotonic) time, including the child's start-up and CVXPY import: it is a resource
    guard, so it does not follow an injected clock.
    """
    ctx = multiprocessing.get_context("spawn")
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(
        target=_cvxpy_worker, args=(sender, problems, objective, memory_budget_mb), daemon=True
    )
    out: _ChildOutcome = {"status": "ok", "detail": "", "seconds": {}, "objective": {}}
    deadline = time.monotonic() + time_budget_s
    proc.start()
    sender.close()
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                out["status"], out["detail"] = "timeout", f"wall-clock budget {time_budget_s:g} s"
                break
            if not receiver.poll(min(remaining, 0.25)):
                continue
            try:
                msg = receiver.recv()
            except EOFError:  # the child died without a word (signal, abort in native code, OOM killer)
                proc.join(timeout=5.0)
                code = proc.exitcode
                if code is not None and code < 0:  # SIGABRT: Rust/C allocation failure; SIGKILL: OOM killer
                    out["status"], out["detail"] = "killed", f"child killed by signal {-code}"
                else:
                    out["status"], out["detail"] = "error", f"child exited with code {code} without a report"
                break
            if msg[0] == "ok":
                _, i, seconds, value = msg
                out["seconds"][int(i)] = float(seconds)
                out["objective"][int(i)] = float(value)
                on_solved(len(out["seconds"]))
            elif msg[0] == "done":
                break
            else:
                out["status"], out["detail"] = str(msg[0]), str(msg[1])
                break
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10.0)
        receiver.close()
    if out["status"] == "timeout" and out["seconds"]:
        out["status"] = "partial"
    return out


# --------------------------------------------------------------------------------------------------------
# the benchmark


def run_fusion_bench(
    dims: Sequence[int] = (20, 40, 110),
    neighbours: Sequence[int] = (2, 3, 4, 5, 6),
    problems: int = 3,
    seed: int = 0,
    cvxpy_time_budget_s: float = 60.0,
    cvxpy_memory_budget_mb: int = 4096,
    console: Console | None = None,
    *,
    objective: str = "trace_cov",
    repeats: int = 5,
    clock: Callable[[], float] = time.perf_counter,
) -> list[FusionBenchRow]:
    """Time the fast fusion solver against the CVXPY/Clarabel SDP on random CIC-like problems.

    For each d in ``dims`` and k in ``neighbours`` (ascending), ``problems`` problems are drawn by
    :func:`random_fusion_problems` (seeded by ``(seed, d, k)``). The fast solver runs cold (uniform start)
    ``repeats`` times per problem (median over all runs). The CVXPY solves of a cell run in one spawned child
    process with ``RLIMIT_AS = cvxpy_memory_budget_mb`` and a wall-clock budget of ``cvxpy_time_budget_s``
    for the whole cell (start-up included); whatever did not finish is reported as exceeded. Once a cell
    (d, k) solved nothing within the budget, every cell (d' ≥ d, k' ≥ k) is reported ``skipped`` without
    trying. Objectives are compared as f evaluated exactly at both λ.

    Meant as CLI options (``cic-swarm bench fusion``): ``dims``, ``neighbours``, ``problems``, ``seed``,
    ``cvxpy_time_budget_s``, ``cvxpy_memory_budget_mb``, ``objective``, ``repeats``. ``console`` (progress
    and the summary line go there; default: a console on stderr) and ``clock`` (times the fast solver;
    inject a fake in tests) are for callers, not the command line.

    Run it with ``OPENBLAS_NUM_THREADS=1`` (set before numpy is imported) to measure what a herder process
    pays: on this 2-vCPU machine a threaded OpenBLAS call (gemm at d ≥ ~100, potrs at d ≥ ~40) can wait
    ~24 ms for its second thread, which makes the d = 110 timings 10–100× slower and erratic.

    Parameters
    ----------
    dims : state dimensions d (d = 2M + 2N; 20 for the 5×5 CIC).
    neighbours : neighbour counts k = |J_i| (self included).
    problems : problems per (d, k) cell.
    seed : base seed of the problem generator.
    cvxpy_time_budget_s : wall-clock budget of the CVXPY child per cell [s].
    cvxpy_memory_budget_mb : address-space limit of the CVXPY child [MiB].
    console : rich console for the progress display.
    objective : ``"trace_cov"`` (default, the SDP with the LMI), ``"logdet"`` or ``"trace_info"``.
    repeats : timed runs of the fast solver per problem.
    clock : seconds, monotonic; times the fast solver.

    Returns
    -------
    list of FusionBenchRow
        One row per (d, k), in order; render with :func:`render_fusion_table`.

    Raises
    ------
    FusionError
        On an unknown objective or non-positive sizes / budgets.
    """
    if objective not in OBJECTIVES:
        raise FusionError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if problems < 1 or repeats < 1:
        raise FusionError(f"problems and repeats must be >= 1, got problems={problems}, repeats={repeats}")
    if not cvxpy_time_budget_s > 0.0 or cvxpy_memory_budget_mb < 1:
        raise FusionError(
            f"cvxpy budgets must be > 0, got time {cvxpy_time_budget_s!r} s, "
            f"memory {cvxpy_memory_budget_mb!r} MiB"
        )
    if not dims or not neighbours or min(dims) < 1 or min(neighbours) < 1:
        raise FusionError(f"dims and neighbours must be non-empty and >= 1, got {dims!r} and {neighbours!r}")
    console = console if console is not None else Console(stderr=True)
    compiled = core_backend("fast")
    assert isinstance(compiled, FastCore)
    warm = random_fusion_problems(seed, 2, 2, 1)[0]
    for kern in (compiled.newton_previous, compiled.quasi_newton):  # untimed: the kernels' compile or load
        solve_fast(warm, objective, kernels=kern)
    cells = [(d, k) for d in sorted(set(dims)) for k in sorted(set(neighbours))]
    exceeded: list[tuple[int, int]] = []
    rows: list[FusionBenchRow] = []
    t_start = clock()
    columns: list[Any] = [
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    ]
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("fusion bench", total=len(cells))
        for d, k in cells:
            label = f"d={d} k={k}"
            progress.update(task, description=f"{label}: fast")
            batch = random_fusion_problems(seed, d, k, problems)
            times: list[float] = []
            times_c: list[float] = []
            times_p: list[float] = []
            iters_c: list[int] = []
            f_fast: list[float] = []
            gaps: list[float] = []
            iters: list[int] = []
            rel_c: list[float] = []
            for S in batch:
                for _ in range(repeats):  # reference, previous and compiled alternately
                    t0 = clock()
                    res = solve_fast(S, objective)
                    times.append(clock() - t0)
                    t0 = clock()
                    res_p = solve_fast(S, objective, kernels=compiled.newton_previous)
                    times_p.append(clock() - t0)
                    t0 = clock()
                    res_c = solve_fast(S, objective, kernels=compiled.quasi_newton)
                    times_c.append(clock() - t0)
                f_fast.append(res.objective)
                gaps.append(max(res.gap, res_p.gap, res_c.gap))
                iters.append(max(res.iterations, res_p.iterations))
                iters_c.append(res_c.iterations)
                scale = max(abs(res.objective), 1e-300)
                rel_c.append(
                    max(abs(res_c.objective - res.objective), abs(res_p.objective - res.objective)) / scale
                )
            fast_ms = 1e3 * statistics.median(times)
            compiled_ms = 1e3 * statistics.median(times_c)
            previous_ms = 1e3 * statistics.median(times_p)

            if any(d0 <= d and k0 <= k for d0, k0 in exceeded):
                d0, k0 = next((d0, k0) for d0, k0 in exceeded if d0 <= d and k0 <= k)
                outcome: _ChildOutcome = {
                    "status": "skipped",
                    "detail": f"d={d0} k={k0} already exceeded the budget",
                    "seconds": {},
                    "objective": {},
                }
            else:
                progress.update(task, description=f"{label}: cvxpy 0/{problems}")

                def on_solved(n: int, label: str = label) -> None:
                    progress.update(task, description=f"{label}: cvxpy {n}/{problems}")

                outcome = _run_cvxpy_child(
                    batch, objective, cvxpy_time_budget_s, cvxpy_memory_budget_mb, on_solved
                )
            solved = sorted(outcome["seconds"])
            if not solved:
                exceeded.append((d, k))
            cvx_ms = 1e3 * statistics.median(outcome["seconds"][i] for i in solved) if solved else None
            rel = (
                max(abs(f_fast[i] - outcome["objective"][i]) / max(abs(f_fast[i]), 1e-300) for i in solved)
                if solved
                else None
            )
            rows.append(
                FusionBenchRow(
                    d=d,
                    k=k,
                    objective=objective,
                    problems=problems,
                    fast_median_ms=fast_ms,
                    compiled_median_ms=compiled_ms,
                    previous_median_ms=previous_ms,
                    compiled_speedup=fast_ms / max(compiled_ms, 1e-12),
                    previous_speedup=previous_ms / max(compiled_ms, 1e-12),
                    compiled_rel_diff_max=max(rel_c),
                    fast_max_iterations=max(iters),
                    compiled_max_iterations=max(iters_c),
                    fast_max_gap=max(gaps),
                    cvxpy_status=outcome["status"],
                    cvxpy_solved=len(solved),
                    cvxpy_median_ms=cvx_ms,
                    ratio=None if cvx_ms is None else cvx_ms / max(fast_ms, 1e-12),
                    compiled_ratio=None if cvx_ms is None else cvx_ms / max(compiled_ms, 1e-12),
                    rel_diff_max=rel,
                    cvxpy_detail=outcome["detail"],
                )
            )
            progress.advance(task)
        progress.update(task, description="fusion bench")
    console.print(f"fusion bench: {len(rows)} cells in {clock() - t_start:.1f} s")
    return rows


def render_fusion_table(rows: Sequence[FusionBenchRow], console: Console | None = None) -> Table:
    """The benchmark as a rich table (printed to ``console`` when given).

    Columns: d, k, the medians [ms] of the fast solver on the numpy reference, of the previous compiled
    solver (exact Newton) and of the compiled one (quasi-Newton), the ratios reference/compiled and
    previous/compiled (same run), cvxpy median [ms] (or "exceeded (<why>)"; "(n/m)" when only n of the m
    problems finished), the ratios cvxpy/fast and cvxpy/compiled, max |f_fast − f_cvxpy|/|f|, max
    |f_compiled − f_fast|/|f|, the max gap, and the max iterations (Newton; quasi-Newton).
    """
    objective = rows[0]["objective"] if rows else "?"
    table = Table(
        title=f"CO-DKF prior fusion ({objective}): the fast solver on the numpy reference, the previous compiled "
        "(Newton) and the compiled (quasi-Newton) core, vs CVXPY/Clarabel"
    )
    for name in (
        "d",
        "k",
        "fast median [ms]",
        "previous compiled [ms]",
        "compiled median [ms]",
        "reference / compiled",
        "previous / compiled",
        "cvxpy median [ms]",
        "cvxpy / fast",
        "cvxpy / compiled",
        "|Δf|/|f| cvxpy",
        "|Δf|/|f| compiled",
        "gap",
        "iters (Newton; quasi-Newton)",
    ):
        table.add_column(name, justify="right")
    for r in rows:
        if r["cvxpy_median_ms"] is None:
            cvx = f"exceeded ({r['cvxpy_status']})"
        else:
            cvx = f"{r['cvxpy_median_ms']:.1f}"
            if r["cvxpy_solved"] < r["problems"]:
                cvx += f" ({r['cvxpy_solved']}/{r['problems']})"
        table.add_row(
            str(r["d"]),
            str(r["k"]),
            f"{r['fast_median_ms']:.2f}",
            f"{r['previous_median_ms']:.2f}",
            f"{r['compiled_median_ms']:.2f}",
            f"{r['compiled_speedup']:.1f}×",
            f"{r['previous_speedup']:.2f}×",
            cvx,
            "—" if r["ratio"] is None else f"{r['ratio']:.0f}×",
            "—" if r["compiled_ratio"] is None else f"{r['compiled_ratio']:.0f}×",
            "—" if r["rel_diff_max"] is None else f"{r['rel_diff_max']:.1e}",
            f"{r['compiled_rel_diff_max']:.1e}",
            f"{r['fast_max_gap']:.1e}",
            f"{r['fast_max_iterations']}; {r['compiled_max_iterations']}",
        )
    if console is not None:
        console.print(table)
    return table
