"""``cic-swarm sweep``: Monte-Carlo studies — every combination of ``--set`` values × every seed, each run with
``sim``, on a local process pool or a Dask cluster; a table of runs and a summary per combination.

Paired design: a run's scenario seed is its seed, so the same seed gives the same initial conditions and noise
for every parameter value. Runs are independent (one process each), so the study scales with workers: a local
:class:`~concurrent.futures.ProcessPoolExecutor` (spawned workers) by default, or — the same code path —
the :class:`~concurrent.futures.Executor` of a ``dask.distributed`` client (``--scheduler tcp://host:8786``).

``DIR/runs.parquet`` (and ``runs.csv``) hold one row per run; it is rewritten as results come in, so an
interrupted sweep keeps its finished runs and a re-run skips them (resumable). ``DIR/sweep.json`` summarises
each combination: success rate with its Wilson 95 % interval, median and quartiles of the final max error,
mean RMSE and ANEES; ``DIR/sweep.png`` draws both.
"""

from __future__ import annotations

import itertools
import json
import math
import multiprocessing
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from cic_swarm.errors import CicError, ConfigError
from cic_swarm.runtime.clock import Stopwatch, WallClock, stopwatch
from cic_swarm.scenario import parse_scenario, scenario_text, set_values

RUNS_FILE: Final = "runs.parquet"
SAVE_EVERY_S: Final = 5.0
"""The table is rewritten at least this often while runs come in (what an interruption can lose)."""

Progress = Callable[[int, int], None]


# ---------------------------------------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------------------------------------
def parse_seeds(text: str) -> tuple[int, ...]:
    """``0-99``, ``3``, ``0,5,7-9`` → the seeds, in order, each once."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ConfigError(f"--seeds: {part!r} is not N or N-M (e.g. 0-99, or 0,3,5-7)") from None
        if a < 0 or b < a:
            raise ConfigError(f"--seeds: {part!r} is not a range of seeds ≥ 0")
        seeds.extend(s for s in range(a, b + 1) if s not in seeds)
    return tuple(seeds)


def _value(text: str) -> Any:
    """A TOML value (``0.07``, ``true``, ``"logdet"``, ``[1, 2]``); anything else is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _split_values(text: str) -> list[str]:
    """Split ``V1,V2,…`` at the commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [v.strip() for v in out]


def parse_set(items: Sequence[str]) -> dict[str, list[Any]]:
    """``["estimation.R=0.03,0.07", "control.F2=40,50"]`` → ``{"estimation.R": [0.03, 0.07], …}``."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=V1,V2,… (e.g. estimation.R=0.03,0.07,0.12)")
        if key in grid:
            raise ConfigError(f"--set {key}: given twice")
        if key == "seed":
            raise ConfigError("--set seed: seeds are --seeds")
        vals = [_value(v) for v in _split_values(values)]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            if any(isinstance(v, float) for v in vals):
                vals = [float(v) for v in vals]  # one column type in the table
        grid[key] = vals
    return grid


def combinations(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid's values (one empty combination for an empty grid)."""
    keys = list(grid)
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*(grid[k] for k in keys))]


# ---------------------------------------------------------------------------------------------------------
# One run (a top-level function: it crosses process and machine boundaries)
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    scenario_toml: str
    source: str
    params: dict[str, Any]
    seed: int

    @property
    def key(self) -> str:
        return run_key(self.params, self.seed)


def run_key(params: Mapping[str, Any], seed: int) -> str:
    return json.dumps({"params": dict(params), "seed": seed}, sort_keys=True)


def build_scenario(scenario_toml: str, source: str, params: Mapping[str, Any], seed: int) -> Any:
    """The scenario of one run: the file, the overrides, the seed — validated like the file."""
    try:
        raw = tomllib.loads(scenario_toml)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    raw = set_values(raw, {**params, "seed": seed}, source)
    where = f"{source} with " + ", ".join(f"{k}={v!r}" for k, v in params.items()) if params else source
    return parse_scenario(raw, where)


def run_one(spec: RunSpec, clock: Stopwatch = stopwatch) -> dict[str, Any]:
    """One row of the table: the parameters, the seed, and the run's verdict (or the error that ended it)."""
    from cic_swarm.sim import run_sim  # in the worker

    row: dict[str, Any] = {**spec.params, "seed": spec.seed}
    t0 = clock()
    try:
        s = run_sim(build_scenario(spec.scenario_toml, spec.source, spec.params, spec.seed)).summary
    except CicError as e:
        return row | _EMPTY | {"error": f"{type(e).__name__}: {e}"[:500], "wall_time_s": clock() - t0}
    est = s.get("estimation") or {}
    return row | {
        "success": bool(s["success"]),
        "final_error_max_m": s["final_error_max_m"],
        "settling_time_s": s["settling_time_s"],
        "min_herder_evader_distance_m": s["min_herder_evader_distance_m"],
        "rmse_evaders_m": est.get("rmse_evaders_m"),
        "rmse_herders_m": est.get("rmse_herders_m"),
        "anees": est.get("nees_mean"),
        "convergence_time_s": est.get("convergence_time_s"),
        "wall_time_s": s["wall_time_s"],
        "error": None,
    }


_EMPTY: Final[dict[str, Any]] = dict.fromkeys(
    (
        "success",
        "final_error_max_m",
        "settling_time_s",
        "min_herder_evader_distance_m",
        "rmse_evaders_m",
        "rmse_herders_m",
        "anees",
        "convergence_time_s",
    )
) | {"success": False}
RESULT_COLUMNS: Final = (*_EMPTY, "wall_time_s", "error")


# ---------------------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------------------
def read_runs(out_dir: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    path = out_dir / RUNS_FILE
    if not path.is_file():
        return []
    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows


def write_runs(out_dir: Path, rows: list[dict[str, Any]], params: Sequence[str]) -> None:
    """``runs.parquet`` and ``runs.csv``, rows sorted by parameters then seed; replaced atomically."""
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    ordered = sorted(rows, key=lambda r: (json.dumps([r.get(p) for p in params]), r["seed"]))
    cols = [*params, "seed", *RESULT_COLUMNS]
    columns = {}
    for c in cols:
        values = [r.get(c) for r in ordered]
        arr = pa.array(values)
        if pa.types.is_list(arr.type) and pa.types.is_null(arr.type.value_type):
            arr = pa.array(values, type=pa.list_(pa.float64()))  # only empty lists (e.g. checkpoints_s=[])
        columns[c] = arr
    table = pa.table(columns)
    pq.write_table(table, out_dir / f".{RUNS_FILE}.tmp")
    flat = {  # CSV has no list type: a list-valued parameter (a position, checkpoints) as its JSON text
        c: pa.array([json.dumps(v) for v in a.to_pylist()]) if pa.types.is_list(a.type) else a
        for c, a in columns.items()
    }
    pcsv.write_csv(pa.table(flat), out_dir / ".runs.csv.tmp")
    for name in (RUNS_FILE, "runs.csv"):
        (out_dir / f".{name}.tmp").replace(out_dir / name)


# ---------------------------------------------------------------------------------------------------------
# Summaries
# ---------------------------------------------------------------------------------------------------------
def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _q(values: list[float], q: float) -> float | None:
    return float(np.quantile(values, q)) if values else None


def _mean(values: list[Any]) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarize_sweep(rows: list[dict[str, Any]], grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Per combination (grid order): runs, successes, success rate with its Wilson 95 % interval, the median
    and quartiles of the final max error, mean RMSE of the evader estimates, mean ANEES, failed runs."""
    out = []
    for combo in combinations(grid):
        mine = [r for r in rows if all(r.get(k) == v for k, v in combo.items())]
        ok = [r for r in mine if r["error"] is None]
        wins = sum(bool(r["success"]) for r in ok)
        lo, hi = wilson(wins, len(ok))
        err = [r["final_error_max_m"] for r in ok]
        out.append(
            {
                "params": combo,
                "runs": len(mine),
                "errors": len(mine) - len(ok),
                "successes": wins,
                "success_rate": wins / len(ok) if ok else None,
                "success_rate_wilson95": [lo, hi],
                "final_error_max_m": {"q25": _q(err, 0.25), "median": _q(err, 0.5), "q75": _q(err, 0.75)},
                "rmse_evaders_m_mean": _mean([r["rmse_evaders_m"] for r in ok]),
                "anees_mean": _mean([r["anees"] for r in ok]),
                "wall_time_s_mean": _mean([r["wall_time_s"] for r in mine]),
            }
        )
    return out


def plot_sweep(summary: list[dict[str, Any]], rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [", ".join(f"{k}={v}" for k, v in s["params"].items()) or "scenario" for s in summary]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    x = np.arange(len(summary))
    rate = np.array([s["success_rate"] if s["success_rate"] is not None else np.nan for s in summary])
    lo = np.array([s["success_rate_wilson95"][0] for s in summary])
    hi = np.array([s["success_rate_wilson95"][1] for s in summary])
    a1.errorbar(x, rate, yerr=[rate - lo, hi - rate], fmt="o", capsize=4)
    a1.set_ylim(-0.05, 1.05)
    a1.set_ylabel("success rate (Wilson 95 %)")
    errs = [
        [
            r["final_error_max_m"]
            for r in rows
            if r["error"] is None and all(r.get(k) == v for k, v in s["params"].items())
        ]
        for s in summary
    ]
    a2.boxplot(errs, positions=x)
    a2.set_yscale("log")
    a2.set_ylabel("final max evader error [m]")
    for a in (a1, a2):
        a.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------
# Running the sweep
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepConfig:
    scenario: str
    seeds: tuple[int, ...]
    grid: dict[str, list[Any]]
    out_dir: Path
    workers: int | None = None
    """Local pool size (default: the machine's cores); with a scheduler, ignored (the cluster decides)."""
    scheduler: str | None = None
    """A dask.distributed scheduler address (``tcp://host:8786``), or None for the local pool."""
    scenario_toml: str = field(default="", compare=False)

    def specs(self) -> list[RunSpec]:
        text = self.scenario_toml or scenario_text(self.scenario)
        return [
            RunSpec(text, Path(self.scenario).name, combo, seed)
            for combo in combinations(self.grid)
            for seed in self.seeds
        ]


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    ran: int
    skipped: int


def _collect(
    futures: list[Future[dict[str, Any]]],
    rows: list[dict[str, Any]],
    cfg: SweepConfig,
    params: list[str],
    skipped: int,
    total: int,
    progress: Progress | None,
    on_row: Callable[[dict[str, Any]], None] | None,
    clock: WallClock,
) -> int:
    """File each result as it comes (the table saved every :data:`SAVE_EVERY_S`); how many came."""
    ran, saved = 0, clock.now()
    for fut in as_completed(futures):
        rows.append(fut.result())
        ran += 1
        if progress:
            progress(skipped + ran, total)
        if on_row:
            on_row(rows[-1])
        if clock.now() - saved >= SAVE_EVERY_S:
            write_runs(cfg.out_dir, rows, params)
            saved = clock.now()
    return ran


@contextmanager
def executor(cfg: SweepConfig) -> Iterator[Executor]:
    """The local process pool (spawned workers), or the Executor of a dask.distributed client."""
    if cfg.scheduler is None:
        with ProcessPoolExecutor(
            max_workers=cfg.workers, mp_context=multiprocessing.get_context("spawn")
        ) as pool:
            yield pool
        return
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--scheduler needs dask.distributed: pip install 'cic-swarm[dask]'") from None
    try:
        client = Client(cfg.scheduler, timeout="20s")  # type: ignore[no-untyped-call]
    except OSError as e:
        raise ConfigError(f"--scheduler {cfg.scheduler}: cannot connect: {e}") from None
    with client, client.get_executor(pure=False) as ex:  # type: ignore[no-untyped-call]
        yield ex


def run_sweep(
    cfg: SweepConfig,
    *,
    progress: Progress | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    clock: WallClock | None = None,
) -> SweepResult:
    """Run every combination × seed not already in ``DIR/runs.parquet``; write the table, sweep.json, the
    figure. ``on_row`` sees each new row as it is filed (a KeyboardInterrupt from it, or from anywhere,
    stops the sweep with every finished run saved)."""
    clock = clock or WallClock()
    specs = cfg.specs()
    for combo in combinations(cfg.grid):  # every combination must be a valid scenario before anything runs
        build_scenario(specs[0].scenario_toml, specs[0].source, combo, cfg.seeds[0])
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    params = list(cfg.grid)
    rows = [r for r in read_runs(cfg.out_dir) if set(params) <= set(r)]
    done = {run_key({p: r[p] for p in params}, r["seed"]) for r in rows}
    todo = [s for s in specs if s.key not in done]
    total, skipped = len(specs), len(specs) - len(todo)
    if progress:
        progress(skipped, total)
    ran = 0
    try:
        if todo:
            with executor(cfg) as ex:
                futures: list[Future[dict[str, Any]]] = [ex.submit(run_one, s) for s in todo]
                try:
                    ran = _collect(futures, rows, cfg, params, skipped, total, progress, on_row, clock)
                except BaseException:
                    for f in futures:  # an interrupt: what has not started never will (both executors)
                        f.cancel()
                    raise
    finally:
        write_runs(cfg.out_dir, rows, params)
    wanted = {s.key for s in specs}
    mine = [r for r in rows if run_key({p: r[p] for p in params}, r["seed"]) in wanted]
    summary = summarize_sweep(mine, cfg.grid)
    doc = {"scenario": cfg.scenario, "seeds": list(cfg.seeds), "grid": cfg.grid, "combinations": summary}
    (cfg.out_dir / "sweep.json").write_text(
        json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    plot_sweep(
        summary, mine, cfg.out_dir / "sweep.png", f"{cfg.scenario}: {len(cfg.seeds)} seeds per combination"
    )
    return SweepResult(mine, summary, ran, skipped)
