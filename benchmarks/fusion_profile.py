"""Where the compiled fusion's time goes (issue 13): the cost of its building blocks at d = 20 and d = 110, the
iterations of the previous (exact Newton) and the current (quasi-Newton) compiled solvers, and both on warm
starts (last round's λ on slightly moved priors: the runs' case).

    OPENBLAS_NUM_THREADS=1 python benchmarks/fusion_profile.py [--dims 20,110] [--neighbours 2,3,5,6]

Times are the minimum over repeats (the least disturbed by other load on a shared machine), in µs or ms.
Not a test: it prints a table and asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from cic_swarm.bench.fusion import random_fusion_problems
from cic_swarm.core import fusion, kernels
from cic_swarm.core.backend import FastCore


def best(fn: Callable[[], object], repeats: int = 30) -> float:
    """Minimum wall time of ``fn`` over ``repeats`` calls [s] (after one warm-up call)."""
    fn()
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def blocks(d: int, k: int) -> str:
    """The building blocks at (d, k), µs."""
    S = random_fusion_problems(0, d, k, 1)[0]
    lam = np.full(k, 1.0 / k)
    A = S.mean(axis=0)
    P = np.linalg.inv(A)
    L = np.linalg.cholesky(A)
    parts = {
        "input validation (fusion._as_stack)": best(lambda: fusion._as_stack(S)),
        "dgemm d×d": best(lambda: A @ A),
        "stacked (kd×d)·(d×d)": best(lambda: S.reshape(k * d, d) @ P),
        "old derivatives (f, g, H)": best(lambda: kernels.fusion_derivatives(S, lam, 0)),
        "old value (trial)": best(lambda: kernels.fusion_value(S, lam, 0)),
        "new first order (f, g, gap)": best(lambda: kernels._first_order(S, lam, 0)),
        "new value (trial)": best(lambda: kernels._value_rows(S, lam, 0)),
        "exact Hessian from P": best(lambda: kernels._exact_hessian(S, P, 0)),
        "surrogate start": best(lambda: kernels.fusion_start(S, 0)),
        "L⁻¹ column-wise (old)": best(lambda: kernels._lower_inverse(L)),
        "L⁻¹ row-wise (new)": best(lambda: kernels._lower_inverse_rows(L)),
    }
    return "  ".join(f"{name} {1e6 * t:.0f}" for name, t in parts.items())


def solves(d: int, k: int, core: FastCore) -> str:
    """Cold and warm solves at (d, k) over 3 problems: ms and iterations, previous → current."""
    rng = np.random.default_rng(5)
    cells = []
    for S in random_fusion_problems(0, d, k, 3):
        prev = fusion.solve_fast(S, "trace_cov", kernels=core.newton_previous)
        new = fusion.solve_fast(S, "trace_cov", kernels=core.quasi_newton)
        t_prev = best(lambda S=S: fusion.solve_fast(S, "trace_cov", kernels=core.newton_previous), 9)
        t_new = best(lambda S=S: fusion.solve_fast(S, "trace_cov", kernels=core.quasi_newton), 9)
        S_next = S * (1.0 + 1e-3 * rng.standard_normal((k, 1, 1)))
        lam0 = new.lam.copy()
        wp = fusion.solve_fast(S_next, "trace_cov", lam0=lam0, kernels=core.newton_previous)
        wn = fusion.solve_fast(S_next, "trace_cov", lam0=lam0, kernels=core.quasi_newton)
        tw_prev = best(
            lambda S=S_next, w=lam0: fusion.solve_fast(S, "trace_cov", lam0=w, kernels=core.newton_previous),
            9,
        )
        tw_new = best(
            lambda S=S_next, w=lam0: fusion.solve_fast(S, "trace_cov", lam0=w, kernels=core.quasi_newton), 9
        )
        rel = abs(new.objective - prev.objective) / abs(prev.objective)
        cells.append(
            f"cold {1e3 * t_prev:.2f}→{1e3 * t_new:.2f} ms ({prev.iterations}→{new.iterations} it), "
            f"warm {1e3 * tw_prev:.2f}→{1e3 * tw_new:.2f} ms ({wp.iterations}→{wn.iterations} it), |Δf|/f {rel:.0e}"
        )
    return " | ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dims", default="20,110")
    parser.add_argument("--neighbours", default="2,3,5,6")
    args = parser.parse_args()
    core = FastCore()
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"load average {' '.join(load)}; OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    for d in (int(x) for x in args.dims.split(",")):
        print(f"d = {d}, k = 6 [µs]: {blocks(d, 6)}")
        for k in (int(x) for x in args.neighbours.split(",")):
            print(f"d = {d}, k = {k}: {solves(d, k, core)}")


if __name__ == "__main__":
    main()
