"""``cic-swarm bench local``: full-state against local (sub-state) estimation on the ring (docs/scaling.md §4).

**An in-process experiment driver, not ``sim``.** The agents of ``sim`` and ``up`` gossip full-state
``Info`` pairs and report full-state statuses, so local estimation does not run there yet
(``[estimation] scope = "local"`` is refused by :class:`~cic_swarm.agent.herder.HerderCore`). This driver
reuses the world's plant and sensors (:class:`~cic_swarm.world.plant.Plant`: the same truth, the same
noise stream, measured in the same order as the world) and the core functions, in the order of a lockstep
round (co-dkf.md §3; :mod:`cic_swarm.agent.herder`): at a round tick every herder measures, rescopes (local
only), builds its pairs from its prior, then every herder fuses and updates; at every tick every herder
evaluates IC on its estimate, applies its own row and predicts. Both scopes run through the same code —
``full`` is :mod:`cic_swarm.core.local_estimator` with every entity within reach, which is the full-state
CO-DKF (tests/unit/test_local_estimator.py, to 1e-9) — so CPU times compare like with like. The pairs are
encoded as they would travel (``Info`` broadcast, counted once per receiver; ``SubInfo`` per receiver) to
count the wire bytes; the encoding is not timed.
"""

from __future__ import annotations

import functools
import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table

from cic_swarm.agent.herder import shared_initial_estimate
from cic_swarm.bench.runtime import cic_ring_scenario
from cic_swarm.core import local_estimator as le
from cic_swarm.core.estimator import neighbours
from cic_swarm.core.herding import IndividualIC
from cic_swarm.core.models import Array, HerdModel
from cic_swarm.errors import ConfigError
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.transport.messages import Info, SubInfo
from cic_swarm.world.plant import Plant

Meas = tuple[le.IntArray, Array]
"""One herder's measurement: entity indices (n,) and positions (n, 2)."""

SCOPES = ("full", "local")
RUN = "bench-local"
AFTER_ROUNDS = (1, 2, 4)
Progress_ = Callable[[int, int], None]


@dataclass
class _Herder:
    """One herder of the driver: its sub-state, its fusion warm start, its taken evader models."""

    i: int
    est: le.LocalEstimate
    lam_prev: dict[int, float] = field(default_factory=dict)
    models: dict[tuple[int, ...], HerdModel] = field(default_factory=dict)

    def model_for(self, full: HerdModel, M: int) -> HerdModel | None:
        """The evader model of the evaders it knows (taken once per set; None if it knows none)."""
        E = tuple(int(e) for e in self.est.ids[self.est.ids < M])
        if not E:
            return None
        if E not in self.models:
            self.models[E] = full.take(np.array(E))
        return self.models[E]

    def warm_start(self, ids: list[int]) -> Array | None:
        """Last round's λ on ``ids`` (newcomers at 1/k), renormalised — as HerderCore.round_update does."""
        if not self.lam_prev:
            return None
        prev = np.array([self.lam_prev.get(j, 0.0) for j in ids])
        fresh = np.array([j not in self.lam_prev for j in ids])
        if fresh.any():
            prev[fresh] = 1.0 / len(ids)
        return prev / prev.sum() if prev.sum() > 0 else None


@dataclass
class _Tally:
    """What one run accumulates, per round (rows) and herder (columns)."""

    rmse: list[list[float]] = field(default_factory=list)
    nees: list[list[float]] = field(default_factory=list)
    dof: list[list[int]] = field(default_factory=list)
    known: list[list[int]] = field(default_factory=list)
    shared: list[float] = field(default_factory=list)
    wire_bytes: list[int] = field(default_factory=list)
    cpu_rounds_s: float = 0.0
    cpu_steps_s: float = 0.0
    own_weight: list[float] = field(default_factory=list)
    model_error: list[float] = field(default_factory=list)


def ring_scenario(herders: int, evaders: int, duration_s: float, seed: int, core: str = "fast") -> Scenario:
    """``cic_ring_scenario(herders, duration_s, evaders)`` with its seed replaced."""
    text = cic_ring_scenario(herders, duration_s, evaders, core=core)
    return loads_scenario(text, f"cic-ring-{herders}x{evaders}", seed=seed)


def _own_position(h: _Herder, M: int, meas: Meas) -> Array:
    """The position herder i reports: its measurement of itself, else its estimate (HerderCore's rule)."""
    own = np.flatnonzero(np.asarray(meas[0]) == M + h.i)
    if own.size:
        mine: Array = np.asarray(meas[1][own[0]], dtype=np.float64)
        return mine
    estimated: Array = le.entity_positions(h.est)[int(h.est.index_of(np.array([M + h.i]))[0])].copy()
    return estimated


def _pairs(
    sc: Scenario,
    herders: list[_Herder],
    meas: dict[int, Meas],
    nb: dict[int, list[int]],
) -> tuple[dict[tuple[int, int], le.SubPair], float]:
    """Every pair of the round, keyed (sender, receiver) — (i, i) the own pair — and the mean dimension of the
    neighbours' pairs."""
    assert sc.estimation is not None
    R = sc.estimation.R
    out: dict[tuple[int, int], le.SubPair] = {}
    dims = []
    for h in herders:
        out[(h.i, h.i)] = le.local_pair(h.est, h.est.ids, meas[h.i], R)
    for h in herders:  # j sends to i its marginal on A_i ∩ A_j
        for j in nb[h.i]:
            if j == h.i:
                continue
            src = herders[j]
            shared = np.intersect1d(h.est.ids, src.est.ids)
            if shared.size:
                same = np.array_equal(shared, src.est.ids)
                out[(j, h.i)] = out[(j, j)] if same else le.local_pair(src.est, shared, meas[j], R)
                dims.append(2 * shared.size)
    return out, float(np.mean(dims)) if dims else 0.0


def _wire_bytes(
    pairs: dict[tuple[int, int], le.SubPair], positions: dict[int, Array], k: int, r: int, scope: str
) -> int:
    """Bytes the round's pairs take on the wire, delivered: full — one ``Info`` per sender, a copy per
    receiver (Zenoh peer mode); local — one ``SubInfo`` per (sender, receiver)."""
    total = 0
    if scope == "full":
        size: dict[int, int] = {}
        for (j, i), sp in pairs.items():
            if j == i:
                continue
            if j not in size:
                msg = Info.trusted(run=RUN, round=r, herder=j, k=k, position=positions[j], pair=sp.pair)
                size[j] = len(msg.encode())
            total += size[j]
        return total
    for (j, i), sp in pairs.items():
        if j != i:
            sub = SubInfo.trusted(
                run=RUN, round=r, herder=j, to=i, k=k, position=positions[j], ids=sp.ids, pair=sp.pair
            )
            total += len(sub.encode())
    return total


class LocalExperiment:
    """One seeded run of a ring scenario with every herder estimating in ``scope`` ("full" or "local")."""

    def __init__(self, sc: Scenario, scope: str, *, cpu: Callable[[], float] = time.process_time) -> None:
        if scope not in SCOPES:
            raise ConfigError(f"scope must be one of {SCOPES}, got {scope!r}")
        if sc.estimation is None:
            raise ConfigError(f"{sc.source}: bench local needs an [estimation] table")
        ctl = sc.make_controller()
        if not isinstance(ctl, IndividualIC) or ctl.goal.refs is None:
            raise ConfigError(f"{sc.source}: bench local needs herd control 'individual'")
        self.sc, self.scope, self.cfg, self.ctl, self.cpu = sc, scope, sc.estimation, ctl, cpu
        self.core = sc.core_backend()
        self.plant = Plant(sc)
        self.M, self.N = sc.M, sc.N
        init = shared_initial_estimate(sc)
        everything = le.LocalEstimate(np.arange(self.M + self.N), init.xi, init.P)
        self.herders = [_Herder(i, self._initial(everything, i)) for i in range(self.N)]
        self.tally = _Tally()

    def _initial(self, everything: le.LocalEstimate, i: int) -> le.LocalEstimate:
        """The shared initial estimate, marginalised on herder i's reach at t = 0 (local scope)."""
        if self.scope == "full":
            return everything
        u0 = self.sc.u0()
        reported = {j: u0[j] for j in range(self.N) if j != i}
        ids = le.reach(i, everything, self.M, u0[i], np.zeros(0, dtype=np.int_), reported, self._radii(), 0.0)
        return le.marginal(everything, ids)

    def _radii(self) -> tuple[float, float]:
        return self.cfg.sensing_radius_m, self.cfg.comm_radius_m

    def run(self, progress: Progress_ | None = None) -> dict[str, Any]:
        """The whole scenario; returns :meth:`summary`. ``progress(k, K)`` every 1 % of the run."""
        K = self.sc.steps
        every = max(1, K // 100)
        for k in range(K):
            if self.plant.is_round(k):
                self.round(k)
            self.steps(k)
            if progress is not None and (k % every == 0 or k == K - 1):
                progress(k + 1, K)
        return self.summary()

    def round(self, k: int) -> None:
        """Measure, rescope, build the pairs from the priors, fuse and update; record against the truth."""
        r = k // self.plant.round_every
        meas = self.plant.measure_all()
        t0 = self.cpu()
        positions = {h.i: _own_position(h, self.M, meas[h.i]) for h in self.herders}
        nb = {h.i: neighbours(h.i, positions, self.cfg.comm_radius_m) for h in self.herders}
        if self.scope == "local":
            for h in self.herders:
                self._rescope(h, meas[h.i], {j: positions[j] for j in nb[h.i] if j != h.i}, positions[h.i])
        pairs, shared = _pairs(self.sc, self.herders, meas, nb)
        for h in self.herders:
            ids = [h.i] + [j for j in nb[h.i] if j != h.i and (j, h.i) in pairs]
            got = [pairs[(j, h.i)] for j in ids]
            lam0 = h.warm_start(ids)
            h.est, res = le.local_update(h.est, got, ids, self.cfg.fusion, lam0, self.core)
            h.lam_prev = dict(zip(ids, (float(v) for v in res.lam), strict=True))
            if len(ids) > 1:
                self.tally.own_weight.append(float(res.lam[0]))
        self.tally.cpu_rounds_s += self.cpu() - t0
        self.tally.wire_bytes.append(_wire_bytes(pairs, positions, k, r, self.scope))
        self.tally.shared.append(shared)
        self._record()

    def _rescope(self, h: _Herder, meas: Meas, reported: dict[int, Array], own: Array) -> None:
        ids = le.reach(h.i, h.est, self.M, own, meas[0], reported, self._radii(), self.cfg.reach_margin_m)
        init_var = max(self.cfg.init_std_m, 10.0 * math.sqrt(self.cfg.R)) ** 2
        h.est, _ = le.rescope(h.est, ids, meas, reported, self.M, init_var)

    def _record(self) -> None:
        truth = np.concatenate((self.plant.x, self.plant.u))
        x, u = self.plant.x, self.plant.u
        f_all = self.core.evader_velocity(self.ctl.model, x, u)  # what the evaders do (every herder acts)
        rmse, nees_, dof, known = [], [], [], []
        for h in self.herders:
            ev = h.est.ids < self.M
            E, H = h.est.ids[ev], h.est.ids[~ev] - self.M
            model = h.model_for(self.ctl.model, self.M)
            if (
                model is not None
            ):  # … and what herder i's model says, at the truth, without the herders it lacks
                f_i = self.core.evader_velocity(model, x[E], u[H])
                self.tally.model_error.append(float(np.linalg.norm(f_i - f_all[E], axis=1).mean()))
            err = le.entity_positions(h.est)[ev] - truth[h.est.ids[ev]]
            n_known = int(ev.sum())  # (a herder that knows no evader has no evader error: NaN)
            rmse.append(float(np.sqrt((err * err).sum() / n_known)) if n_known else math.nan)
            nees_.append(le.local_nees(h.est, truth))
            dof.append(h.est.d)
            known.append(int(ev.sum()))
        self.tally.rmse.append(rmse)
        self.tally.nees.append(nees_)
        self.tally.dof.append(dof)
        self.tally.known.append(known)

    def steps(self, k: int) -> None:
        """One control step: every herder's IC on its estimate, its own row applied, its prediction."""
        t = k * self.sc.dt_s
        refs = self.ctl.goal.refs.at(t)  # type: ignore[union-attr]  # (checked in __init__)
        udot = np.zeros((self.N, 2))
        t0 = self.cpu()
        for h in self.herders:
            model = h.model_for(self.ctl.model, self.M)
            cmd = le.local_command(h.est, self.M, model, self.ctl.gains, refs, self.core)
            own = int(np.searchsorted(h.est.ids[h.est.ids >= self.M], self.M + h.i))
            udot[h.i] = cmd.udot[own]
            h.est = le.local_predict(h.est, cmd, self.sc.dt_s, self.cfg.Q, self.core)
        self.tally.cpu_steps_s += self.cpu() - t0
        self.plant.step(udot)

    def summary(self) -> dict[str, Any]:
        """The run's figures (docs/scaling.md §4 table)."""
        from scipy.special import gammaincinv

        tl = self.tally
        rmse, nees_, dof = np.array(tl.rmse), np.array(tl.nees), np.array(tl.dof)
        n_rounds = rmse.shape[0]
        half = n_rounds // 2
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a round where no herder knows an evader: NaN
            ex = np.nanmean(rmse, axis=1)  # evader RMSE averaged over the herders that know one, per round
            steady = float(np.nanmean(ex[half:]))
            steady_max = float(np.nanmax(rmse[half:])) if np.isfinite(rmse[half:]).any() else math.nan
        known = np.array(tl.known)
        err = self.plant.goal.errors(self.plant.x, self.plant.t)
        total_dof = float(dof.sum(axis=1).mean())
        return {
            "scenario": self.sc.name,
            "seed": self.sc.seed,
            "scope": self.scope,
            "herders": self.N,
            "evaders": self.M,
            "d_full": 2 * (self.M + self.N),
            "d_mean": float(dof.mean()),
            "shared_dim_mean": float(np.mean(tl.shared)),
            "evaders_known_min": int(known.min()),
            "evaders_known_end_mean": float(known[-1].mean()),
            "evader_coverage": float(known.mean() / self.M),
            "rmse_after_round": {str(r): _num(ex[r - 1]) for r in AFTER_ROUNDS if r <= n_rounds},
            "rmse_steady_m": _num(steady),
            "rmse_steady_max_m": _num(steady_max),
            "anees": float(nees_.mean()),
            "anees_upper_95": float(2.0 * gammaincinv(total_dof / 2.0, 0.975) / self.N),
            "rmse_by_second": [_num(v) for v in _per_second(ex, self.plant.round_every, self.sc.dt_s)],
            "herder_spread_end_m": float(
                np.linalg.norm(self.plant.u - self.plant.x.mean(axis=0), axis=1).mean()
            ),
            "final_error_max_m": float(err.max()),
            "success": bool(err.max() <= self.sc.tolerance_m),
            "cpu_ms_per_herder_round": 1e3 * (tl.cpu_rounds_s + tl.cpu_steps_s) / (self.N * n_rounds),
            "cpu_fusion_ms_per_herder_round": 1e3 * tl.cpu_rounds_s / (self.N * n_rounds),
            "wire_kib_per_round": float(np.mean(tl.wire_bytes)) / 1024.0,
            "own_weight_mean": float(np.mean(tl.own_weight)) if tl.own_weight else None,
            "model_error_mps": float(np.mean(tl.model_error)) if tl.model_error else None,
            "rounds": n_rounds,
        }


def _per_second(ex: Array, round_every: int, dt: float) -> list[float]:
    """The per-round series ``ex`` averaged over each simulated second (NaN where nobody knew an evader)."""
    per = max(1, round(1.0 / (round_every * dt)))
    out = []
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for a in range(0, ex.size, per):
            out.append(float(np.nanmean(ex[a : a + per])))
    return out


def _num(v: float) -> float | None:
    """A figure for the JSON rows: None where nobody knew an evader (NaN)."""
    return float(v) if math.isfinite(v) else None


def _advance(bar: Progress, task: TaskID, k: int, _total: int) -> None:
    bar.update(task, completed=k)


def run_local_bench(
    rings: tuple[tuple[int, int], ...] = ((20, 10),),
    duration_s: float = 30.0,
    seeds: tuple[int, ...] = (0,),
    console: Console | None = None,
    json_path: Path | None = None,
    *,
    core: str = "fast",
) -> list[dict[str, Any]]:
    """Full against local estimation on each ring (herders, evaders), same seeds; prints the table."""
    console = console or Console()
    rows: list[dict[str, Any]] = []
    with Progress(
        TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console, transient=True
    ) as bar:
        for n, m in rings:
            for seed in seeds:
                for scope in SCOPES:
                    sc = ring_scenario(n, m, duration_s, seed, core)
                    sc.core_backend()  # compiled (first run) before anything is timed
                    task = bar.add_task(f"ring {n}x{m} seed {seed} {scope}", total=sc.steps)
                    exp = LocalExperiment(sc, scope)
                    rows.append(exp.run(functools.partial(_advance, bar, task)))
                    bar.remove_task(task)
                    console.print(f"ring {n}x{m} seed {seed} {scope}: done")
    console.print(render_local_table(rows, duration_s))
    if json_path is not None:
        json_path.write_text(json.dumps(rows, indent=1))
        console.print(f"wrote {json_path}")
    return rows


LOCAL_COLUMNS = (
    "ring N×M",
    "seed",
    "scope",
    "d_i (full d)",
    "evaders known (end)",
    "RMSE r1 (m)",
    "r2",
    "r4",
    "steady (m)",
    "ANEES (≤ 95 %)",
    "end error (m)",
    "CPU/herder/round (ms)",
    "wire KiB/round",
)


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def render_local_table(rows: list[dict[str, Any]], duration_s: float) -> Table:
    """The table of docs/scaling.md §4 (one row per ring, seed and scope)."""
    t = Table(title=f"Full-state vs local estimation, ring scenarios, {duration_s:g} s simulated")
    for c in LOCAL_COLUMNS:
        t.add_column(c, justify="right")
    for r in rows:
        after = r["rmse_after_round"]
        t.add_row(
            f"{r['herders']}×{r['evaders']}",
            str(r["seed"]),
            r["scope"],
            f"{r['d_mean']:.1f} ({r['d_full']})",
            f"{r['evaders_known_end_mean']:.1f} of {r['evaders']}",
            *(_fmt(after.get(str(k))) for k in AFTER_ROUNDS),
            _fmt(r["rmse_steady_m"]),
            f"{r['anees']:.1f} ({r['anees_upper_95']:.1f})",
            f"{r['final_error_max_m']:.3f}" + ("" if r["success"] else " ✗"),
            f"{r['cpu_ms_per_herder_round']:.2f}",
            f"{r['wire_kib_per_round']:.0f}",
        )
    return t
