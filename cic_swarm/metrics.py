"""Recording a run and turning it into the verdict: ``summary.json`` keys of runtime.md §6 and timeseries.

Used by the in-process ``sim`` and by the world process alike, so both write the same numbers.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cic_swarm.core.estimator import stack
from cic_swarm.core.models import Array
from cic_swarm.scenario import TRACKING_SETTLE_S, Scenario


@dataclass
class Recorder:
    """Collects the truth and the task errors at every tick 0..K (preallocated).

    What depends on the recorded truth alone is derived when it is read, for all ticks at once (the same
    numbers, elementwise): :attr:`min_dist` always, and for individually controlled evaders (outputs = the
    evader positions) the errors ‖x_j − x*_j‖ of :attr:`output_err` and :attr:`member_err`.
    """

    scenario: Scenario
    t: Array = field(init=False)
    x: Array = field(init=False)
    u: Array = field(init=False)
    x_ref: Array = field(init=False)
    events: list[dict[str, Any]] = field(default_factory=list)
    last_k: int = field(init=False, default=-1)
    """The last tick recorded (−1 before the first): a run that was interrupted is summarised up to it."""
    _output_err: Array = field(init=False, repr=False)
    _member_err: Array = field(init=False, repr=False)
    _pending: list[int] = field(init=False, repr=False, default_factory=list)  # ticks with errors to derive

    def __post_init__(self) -> None:
        s = self.scenario
        K, M, N = s.steps, s.M, s.N
        G = M if s.herd.control == "individual" else 2
        self.t = np.arange(K + 1, dtype=np.float64) * s.dt_s
        self.x = np.zeros((K + 1, M, 2))
        self.u = np.zeros((K + 1, N, 2))
        self.x_ref = np.zeros((K + 1, M, 2))
        self._output_err = np.full((K + 1, G), np.nan)
        self._member_err = np.zeros((K + 1, M))

    @property
    def output_err(self) -> Array:
        """(K + 1, G) distance of every output to its reference [m]; NaN where not recorded (or no output)."""
        self._derive_errors()
        return self._output_err

    @property
    def member_err(self) -> Array:
        """(K + 1, M) distance of every evader to its own target (or its (sub-)herd goal) [m]."""
        self._derive_errors()
        return self._member_err

    def _derive_errors(self) -> None:
        """‖x_j − x*_j‖ of the individually controlled ticks recorded since the last read."""
        if not self._pending:
            return
        ks = np.array(self._pending)
        self._pending.clear()
        e = self.x[ks] - self.x_ref[ks]
        err = np.sqrt(np.add.reduce(e * e, axis=2))  # e_x² + e_y², as one reduction
        self._output_err[ks] = err
        self._member_err[ks] = err

    @property
    def min_dist(self) -> Array:
        """(K + 1,) smallest herder–evader distance at every tick [m], from the recorded truth (computed on
        demand, all ticks at once; ticks not recorded yet hold zeros, as do their positions)."""
        dx = self.x[:, None, :, 0] - self.u[:, :, None, 0]  # (K + 1, N, M): x_j − u_i, per coordinate
        dy = self.x[:, None, :, 1] - self.u[:, :, None, 1]
        out: Array = np.sqrt((dx * dx + dy * dy).min(axis=(1, 2)))  # (= the sum of squares over the pair)
        return out

    def record(self, k: int, x: Array, u: Array, goal: Any) -> tuple[Array, Array, Array, Array]:
        """Store tick k: truth x (M, 2), u (N, 2), the references and (centroid goals) the errors; then let
        the goal split if due. Returns the goal's outputs at tick k (y, y*, ẏ*, ÿ*: before the split)."""
        t = self.t[k]
        self.x[k], self.u[k] = x, u
        if k > self.last_k:
            self.last_k = k
        outputs = goal.outputs(x, t)
        y, ref = outputs[0], outputs[1]
        if goal.kind == "individual":
            self.x_ref[k] = ref  # the errors ‖x − x*‖ follow from x and x* when read
            self._pending.append(k)
        else:
            e = y - ref
            self._output_err[k, : e.shape[0]] = np.sqrt(np.add.reduce(e * e, axis=1))  # ‖y − y*‖ per output
            self.x_ref[k] = ref[goal.group_of(x.shape[0])]
            self._member_err[k] = np.linalg.norm(x - self.x_ref[k], axis=1)
        # The split (if due) takes effect from the next record: the errors of tick k are those of the
        # outputs that were controlled up to tick k (so "centroid error at 60 s" is the pre-split centroid).
        if goal.update(x, t):
            self.events.append({"t": float(t), "event": "split", "sizes": np.bincount(goal.groups).tolist()})
        return outputs  # type: ignore[no-any-return]


def settling_time(t: Array, err_max: Array, tol: float) -> float | None:
    """First time from which err_max stays below tol until the end; None if it is not below at the end."""
    below = err_max < tol
    if not below[-1]:
        return None
    bad = np.flatnonzero(~below)
    return float(t[0]) if bad.size == 0 else float(t[bad[-1] + 1])


def summarize(
    rec: Recorder,
    *,
    mode: str,
    wall_time_s: float,
    extra: dict[str, Any] | None = None,
    upto: int | None = None,
) -> dict[str, Any]:
    """The summary dict (runtime.md §6 keys, plus checkpoints, tracking RMS and events).

    ``upto``: the last tick to summarise — an interrupted run (``"complete": false``, ``success`` false, the
    simulated time reached as ``sim_time_s``; checkpoints and the tracking RMS only where reached)."""
    s = rec.scenario
    complete = upto is None or upto >= s.steps
    n = s.steps + 1 if complete else max(1, (upto or 0) + 1)
    t, output_err, member_err = rec.t[:n], rec.output_err[:n], rec.member_err[:n]
    err_max = np.nanmax(output_err, axis=1)
    final = output_err[-1]
    final = final[~np.isnan(final)]
    sim_time = float(t[-1])
    out: dict[str, Any] = {
        "complete": complete,
        "scenario": s.name,
        "mode": mode,
        "seed": s.seed,
        "herders": s.N,
        "evaders": s.M,
        "sim_time_s": sim_time,
        "dt_s": s.dt_s,
        "wall_time_s": wall_time_s,
        "real_time_factor": sim_time / wall_time_s if wall_time_s > 0 else None,
        "success": complete and bool(np.all(final < s.tolerance_m)),
        "tolerance_m": s.tolerance_m,
        "control": s.herd.control,
        "evader_models": [e.model for e in s.evaders],
        "final_error_m": final.tolist(),
        "final_error_max_m": float(final.max()),
        "settling_time_s": settling_time(t, err_max, s.tolerance_m),
        "min_herder_evader_distance_m": float(rec.min_dist[:n].min()),
        "checkpoints": {
            f"{c:g}": float(err_max[round(c / s.dt_s)]) for c in s.checkpoints_s if round(c / s.dt_s) < n
        },
    }
    refs = s.references()
    tracking_from = float(np.min(refs.start_s)) + TRACKING_SETTLE_S
    if s.herd.control == "individual" and tracking_from <= sim_time:
        sel = t >= tracking_from
        out["tracking_rms_m"] = float(np.sqrt(np.mean(member_err[sel] ** 2)))
        out["tracking_from_s"] = tracking_from
    if s.herd.control != "individual":
        out["member_final_error_m"] = member_err[-1].tolist()
    out["bars"] = _bars(s, out.get("tracking_rms_m"), err_max)
    out["bars_met"] = all(b["met"] for b in out["bars"])
    out["events"] = rec.events
    if extra:
        out.update(extra)
    return out


def _bars(s: Scenario, tracking_rms: float | None, err_max: Array) -> list[dict[str, Any]]:
    """The scenario's ``[bars]`` against the run: one {bar, limit, value, met} each (value None where the
    run did not reach it — interrupted — which does not meet it)."""
    out: list[dict[str, Any]] = []

    def bar(name: str, limit: float, value: float | None) -> None:
        out.append({"bar": name, "limit": limit, "value": value, "met": value is not None and value < limit})

    if s.bars.tracking_rms_m is not None:
        bar("tracking_rms_m", s.bars.tracking_rms_m, tracking_rms)
    for t_s, below in s.bars.max_error_at:
        k = round(t_s / s.dt_s)
        bar(f"max_error_at_{t_s:g}s_m", below, float(err_max[k]) if k < err_max.shape[0] else None)
    return out


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite_or_none(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite_or_none(x) for x in v]
    return v


def timeseries(rec: Recorder, extra_series: dict[str, Array], upto: int | None = None) -> dict[str, Array]:
    """The arrays of DIR/timeseries.npz (README, *timeseries.npz*): the truth and errors at every tick
    0..K (or 0..``upto``, for an interrupted run) and the extra (estimation) series."""
    n = None if upto is None else upto + 1
    return {
        "t": rec.t[:n],
        "x": rec.x[:n],
        "u": rec.u[:n],
        "x_ref": rec.x_ref[:n],
        "output_err": rec.output_err[:n],
        "member_err": rec.member_err[:n],
        "min_dist": rec.min_dist[:n],
        **extra_series,
    }


def write_outputs(
    out_dir: Path,
    summary: dict[str, Any],
    rec: Recorder,
    extra_series: dict[str, Array],
    upto: int | None = None,
) -> None:
    """Write DIR/summary.json (non-finite numbers as null) and DIR/timeseries.npz (:func:`timeseries`;
    ``upto``: the last tick an interrupted run reached). The summary is written last, through a temporary
    file, so a summary.json is always whole."""
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_dir / "timeseries.npz", **timeseries(rec, extra_series, upto))  # type: ignore[arg-type]  # numpy's stub types **kwds as bool
    text = json.dumps(_finite_or_none(summary), indent=2, allow_nan=False)
    tmp = out_dir / "summary.json.tmp"
    tmp.write_text(text + "\n", encoding="utf-8")
    tmp.replace(out_dir / "summary.json")


@dataclass
class EstimationRecorder:
    """Every herder's estimation errors at every round tick (the posterior of that round) and the NEES.

    Rounds are where the estimate changes by information; in between it is only predicted. Sampling the
    error at the rounds (10 Hz in the paper's set-up) keeps the distributed run light — the world needs one
    status per herder per round, not per tick — and gives the same numbers in ``sim`` and ``up``.
    """

    scenario: Scenario
    round_every: int
    rmse_x: Array = field(init=False)
    rmse_u: Array = field(init=False)
    nees: Array = field(init=False)

    def __post_init__(self) -> None:
        n_rounds = self.scenario.steps // self.round_every + 1
        N = self.scenario.N
        self.rmse_x = np.full((n_rounds, N), np.nan)
        self.rmse_u = np.full((n_rounds, N), np.nan)
        self.nees = np.full((n_rounds, N), np.nan)

    def record(
        self,
        k: int,
        xi_hat: Array,
        x: Array,
        u: Array,
        herders: Array | None = None,
        nees: Array | None = None,
    ) -> None:
        """Round tick k: RMSE (2-D, over entities) of every herder's estimate (rows of xi_hat (n, d)) of the
        evaders and of the herders, and their NEES (n,); ``herders`` lists the rows' ids (default 0..n−1)."""
        r = k // self.round_every
        M2 = 2 * self.scenario.M
        e = xi_hat - stack(x, u)
        e2 = e * e
        rows: slice | npt.NDArray[np.intp] = (
            slice(None) if herders is None else np.asarray(herders, dtype=np.intp)
        )
        self.rmse_x[r, rows] = np.sqrt(e2[:, :M2].sum(axis=1) / self.scenario.M)
        self.rmse_u[r, rows] = np.sqrt(e2[:, M2:].sum(axis=1) / self.scenario.N)
        if nees is not None:
            self.nees[r, rows] = nees

    def times(self) -> Array:
        return np.arange(self.rmse_x.shape[0], dtype=np.float64) * (self.round_every * self.scenario.dt_s)

    def summary(self, noise_std: float, d: int) -> dict[str, Any]:
        from scipy.special import gammaincinv  # the χ² quantile, without importing all of scipy.stats (~2 s)

        t_all = self.times()
        seen = ~np.all(np.isnan(self.rmse_x), axis=1)  # rounds with at least one herder's estimate
        if not seen.any():
            raise ValueError("no estimate was recorded")
        with np.errstate(all="ignore"):
            ex_all = np.nanmean(np.where(seen[:, None], self.rmse_x, 0.0), axis=1)
            eu_all = np.nanmean(np.where(seen[:, None], self.rmse_u, 0.0), axis=1)
        t, ex, eu = t_all[seen], ex_all[seen], eu_all[seen]
        below = ex < noise_std
        conv: float | None = None
        if below[-1]:
            bad = np.flatnonzero(~below)
            conv = float(t[0]) if bad.size == 0 else float(t[bad[-1] + 1])
        finite = self.nees[np.isfinite(self.nees)]
        n_herders = max(1, round(np.isfinite(self.nees).sum(axis=1)[seen].mean()))
        # the round r+1 happens at tick r·R (round 1 at k = 0); its posterior is row r
        after_round = {str(r + 1): float(ex_all[r]) for r in (0, 1, 3) if r < ex_all.size and seen[r]}
        steady = ex[t >= conv] if conv is not None else ex
        return {
            "rmse_evaders_m": float(ex[-1]),
            "rmse_herders_m": float(eu[-1]),
            "rounds_recorded_fraction": float(seen.mean()),
            "convergence_time_s": conv,
            "noise_std_m": noise_std,
            "nees_mean": float(finite.mean()) if finite.size else None,
            "nees_upper_95": float(2.0 * gammaincinv(d * n_herders / 2.0, 0.975) / n_herders),
            "nees_dof": d,
            "rmse_evaders_after_round": after_round,
            "rmse_evaders_steady_mean_m": float(steady.mean()),
            "rmse_evaders_steady_max_m": float(steady.max()),
        }

    def reconverge_rounds(self, events: list[dict[str, Any]], noise_std: float) -> list[dict[str, Any]]:
        """For every ``herder_rejoined`` (that herder) and ``partition_end`` (every herder) event: how many
        rounds, from the first round at or after it, until the evader RMSE is below ``noise_std`` again
        (1 = at once; None = not by the end of the run)."""
        period = self.round_every * self.scenario.dt_s
        out = []
        for ev in events:
            if ev["event"] not in ("herder_rejoined", "partition_end"):
                continue
            r0 = int(np.ceil(ev["t"] / period - 1e-9))
            rows = self.rmse_x[r0:] if ev["event"] == "partition_end" else self.rmse_x[r0:, [ev["herder"]]]
            with np.errstate(invalid="ignore"):
                ok = np.flatnonzero(np.all(~(rows >= noise_std), axis=1) & ~np.all(np.isnan(rows), axis=1))
            entry = {k: v for k, v in ev.items() if k in ("event", "t", "herder")}
            out.append({**entry, "rounds": int(ok[0]) + 1 if ok.size else None})
        return out

    def series(self, noise_std: float, upto: int | None = None) -> dict[str, Array]:
        """The estimation arrays of timeseries.npz, one row per round (those up to tick ``upto`` if given)."""
        n = None if upto is None else upto // self.round_every + 1
        x, u, nees_ = self.rmse_x[:n], self.rmse_u[:n], self.nees[:n]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a round nobody reported (realtime): NaN
            return {
                "est_t": self.times()[:n],
                "est_rmse_evaders": np.nanmean(x, axis=1),
                "est_rmse_herders": np.nanmean(u, axis=1),
                "est_rmse_evaders_per_herder": x,
                "est_rmse_herders_per_herder": u,
                "est_noise_std": np.array(noise_std),
                "nees_k": np.arange(nees_.shape[0], dtype=np.int64) * self.round_every,  # round ticks
                "nees": nees_,
            }


@dataclass(frozen=True)
class FusionRecord:
    """One herder's fusion of one round — the one shape fusion statistics have from the herder (its
    ``HerderStatus``) to ``summary.json``.

    gap: the certificate of optimality (co-dkf.md §4); support: weights λ_j > 1e-9; solve_ms: the solve's
    wall time [ms]; neighbours: the size of the fusion set J_i (the herder included).
    """

    gap: float
    support: int
    solve_ms: float
    neighbours: int


def fusion_summary(solver: str, objective: str, records: list[FusionRecord]) -> dict[str, Any]:
    """``fusion.*`` keys from every herder's per-round records."""
    gaps = [r.gap for r in records]
    solve_ms = [r.solve_ms for r in records]
    supports = np.array([r.support for r in records])
    return {
        "solver": solver,
        "objective": objective,
        "gap_max": float(max(gaps)) if gaps else None,
        "solve_ms_median": float(np.median(solve_ms)) if solve_ms else None,
        "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms else None,
        "support_le2_fraction": float(np.mean(supports <= 2)) if records else None,
        "neighbours_mean": float(np.mean([r.neighbours for r in records])) if records else None,
        "solves": len(records),
    }
