"""``cic-swarm bench scale``: how the cost of CIC grows with the herd (M evaders) and the team (N herders).

For every (N, M) of a grid it runs the ring scenario of :func:`cic_swarm.bench.runtime.cic_ring_scenario`
(N herders around M inverse evaders, every herder estimating all d = 2M + 2N coordinates) in ``sim`` for a few
simulated seconds, and measures — per herder and per communication round, in CPU time — the round's control
steps as the run does them (IC and prediction, one compiled call per stretch) and the fusion update; then,
at the run's final estimate, one IC step (Jacobians + law) and one prediction on their own (medians of
repeated calls, times the steps of a round), to split the control steps' cost; the bytes of one
information pair on the wire (an encoded ``Info`` message: d(d+1) + 2d floats); the messages per simulated
second; ``sim``'s real-time factor, and optionally lockstep ``up``'s. Then it fits the growth exponents: the
per-herder costs against d (log–log least squares over the grid) and the whole team's CPU per simulated
second against N at the smallest herd, and draws them (a PNG).
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from cic_swarm.agent.herder import HerderCore
from cic_swarm.bench.runtime import cic_ring_scenario
from cic_swarm.scenario import Scenario, loads_scenario
from cic_swarm.sim import build_swarm
from cic_swarm.transport.messages import Info

HERDERS = (3, 5, 10, 20)
EVADERS = (5, 20, 50)


@dataclass
class _Timer:
    """CPU seconds spent in the wrapped methods of every herder of a run, by phase."""

    cpu: Callable[[], float]
    seconds: dict[str, float] = field(default_factory=lambda: {"steps": 0.0, "fuse": 0.0})

    def wrap(self, core: HerderCore) -> None:
        for attr, phase in (("plan", "steps"), ("predict_through", "steps"), ("round_update", "fuse")):
            inner = getattr(core, attr)

            def timed(*a: Any, _inner: Any = inner, _phase: str = phase, **kw: Any) -> Any:
                t0 = self.cpu()
                try:
                    return _inner(*a, **kw)
                finally:
                    self.seconds[_phase] += self.cpu() - t0

            setattr(core, attr, timed)


def info_bytes(sc: Scenario) -> int:
    """The encoded size of one ``Info`` message of the scenario (its information pair at d = 2M + 2N)."""
    d = 2 * (sc.M + sc.N)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(d, d))
    S = A @ A.T + np.eye(d)
    from cic_swarm.core.kalman import InfoPair

    pair = InfoPair(np.zeros(d), np.zeros((d, d)), rng.normal(size=d), 0.5 * (S + S.T))
    return len(Info(run="bench", round=0, herder=0, k=0, position=np.zeros(2), pair=pair).encode())


def measure_cell(
    n: int, m: int, duration_s: float, *, cpu: Callable[[], float] = time.process_time, core: str = "fast"
) -> dict[str, Any]:
    """One (N, M) cell: the run's per-herder, per-round CPU by phase, pair bytes, messages, real-time factor."""
    sc = loads_scenario(cic_ring_scenario(n, duration_s, m, core=core, name=f"ring-{n}x{m}"), f"ring-{n}x{m}")
    sc.core_backend()  # loaded (or compiled) before the clock starts
    swarm = build_swarm(sc)
    timer = _Timer(cpu)
    for agent in swarm.agents:
        timer.wrap(agent.core)
    wall0, cpu0 = time.perf_counter(), cpu()
    summary = swarm.run()
    wall, used = time.perf_counter() - wall0, cpu() - cpu0
    assert sc.estimation is not None
    rounds = max(1, round(sc.duration_s / sc.estimation.comm_period_s))
    per = {k: 1e3 * v / (n * rounds) for k, v in timer.seconds.items()}
    steps_per_round = round(sc.estimation.comm_period_s / sc.dt_s)
    ic_s, predict_s = _step_costs(swarm.agents[0].core)
    return {
        "herders": n,
        "evaders": m,
        "d": 2 * (n + m),
        "steps_ms": per["steps"],
        "predict_ms": 1e3 * predict_s * steps_per_round,
        "ic_ms": 1e3 * ic_s * steps_per_round,
        "fuse_ms": per["fuse"],
        "herder_ms_per_round": sum(per.values()),
        "cpu_s_per_sim_s": used / sc.duration_s,
        "info_bytes": info_bytes(sc),
        "messages_per_sim_s": summary["comm"]["messages"] / sc.duration_s,
        "info_bytes_per_sim_s": info_bytes(sc) * n / sc.estimation.comm_period_s,
        "neighbours_mean": summary["fusion"]["neighbours_mean"],
        "sim_rtf": sc.duration_s / wall,
        "success": summary["success"],
    }


def _step_costs(core: HerderCore, min_total_s: float = 0.05) -> tuple[float, float]:
    """Median CPU seconds of one IC step (Jacobians + law) and of one prediction on the herder's estimate."""
    assert core.est is not None and core.herd_model is not None and core.cfg is not None
    est, model, b = core.est, core.herd_model, core.core
    x, u = est.split(core.M)
    gains = core.scenario.gains()
    x_ref = core.scenario.references().target
    f, J_fx, J_u = b.evader_jacobians(model, x, u)
    udot = b.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, np.zeros_like(x))

    def ic() -> None:
        f, J_fx, J_u = b.evader_jacobians(model, x, u)
        b.ic_law_from_jacobians(f, J_fx, J_u, gains, x, x_ref, np.zeros_like(x))

    def predict() -> None:
        b.predict(est, f, J_fx, J_u, udot, core.dt, core.cfg.Q if core.cfg else 0.0)

    return _median_cpu(ic, min_total_s), _median_cpu(predict, min_total_s)


def _median_cpu(fn: Callable[[], None], min_total_s: float) -> float:
    samples: list[float] = []
    spent = 0.0
    while spent < min_total_s or len(samples) < 5:
        t0 = time.process_time()
        for _ in range(10):
            fn()
        dt = time.process_time() - t0
        samples.append(dt / 10)
        spent += dt
    return float(np.median(samples))


def growth_exponent(x: Sequence[float], y: Sequence[float]) -> float:
    """The slope b of log y = a + b log x by least squares (NaN with fewer than two distinct x)."""
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    keep = (xa > 0) & (ya > 0)
    lx, ly = np.log(xa[keep]), np.log(ya[keep])
    if len(set(lx.tolist())) < 2:
        return math.nan
    return float(np.polyfit(lx, ly, 1)[0])


def lockstep_rtf(n: int, m: int, duration_s: float) -> float:
    """Lockstep ``up`` of the cell (one OS process per herder over Zenoh on loopback): its real-time factor."""
    from cic_swarm.supervisor import UpConfig, run_up
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

    with tempfile.TemporaryDirectory(prefix="cic-scale-") as tmp:
        path = Path(tmp) / f"ring-{n}x{m}.toml"
        path.write_text(cic_ring_scenario(n, duration_s, m, name=f"ring-{n}x{m}"))
        sc = loads_scenario(path.read_text(), path.name)
        cfg = UpConfig(scenario_ref=str(path), scenario=sc, out_dir=Path(tmp) / "out", mode="lockstep")
        out = run_up(cfg, lambda c: ZenohBus(BusConfig(mode="client", connect=tuple(c))), loopback_endpoint())
        return float(out["real_time_factor"])


def run_scale_bench(
    herders: Sequence[int] = HERDERS,
    evaders: Sequence[int] = EVADERS,
    duration_s: float = 2.0,
    *,
    lockstep_up_to: int = 0,
    console: Console | None = None,
    figure: Path | None = None,
    json_path: Path | None = None,
) -> dict[str, Any]:
    """Every (N, M) cell in ``sim`` (and lockstep ``up`` for N ≤ ``lockstep_up_to``), the fitted exponents,
    the table, the figure (written to ``figure`` when given) and the results as JSON (to ``json_path``)."""
    console = console or Console()
    rows = []
    for n in herders:
        for m in evaders:
            console.print(f"[bold]N = {n}, M = {m}[/bold] (d = {2 * (n + m)}): sim …")
            row = measure_cell(n, m, duration_s)
            row["lockstep_rtf"] = lockstep_rtf(n, m, duration_s) if n <= lockstep_up_to else None
            rows.append(row)
    d = [r["d"] for r in rows]
    fits = {
        f"{k}_vs_d": growth_exponent(d, [r[f"{k}_ms"] for r in rows])
        for k in ("predict", "ic", "steps", "fuse")
    }
    m0 = min(evaders)
    small = [r for r in rows if r["evaders"] == m0]
    fits["team_cpu_vs_N"] = growth_exponent(
        [r["herders"] for r in small], [r["cpu_s_per_sim_s"] for r in small]
    )
    console.print(render_scale_table(rows, fits, duration_s))
    out = {"rows": rows, "fits": fits, "duration_s": duration_s}
    if figure is not None:
        draw_scale_figure(rows, fits, figure)
        console.print(f"wrote {figure}")
    if json_path is not None:
        json_path.write_text(json.dumps(out, indent=1))
        console.print(f"wrote {json_path}")
    return out


def render_scale_table(rows: list[dict[str, Any]], fits: dict[str, float], duration_s: float) -> Table:
    t = Table(
        title=f"CIC cost growth (ring scenarios, {duration_s:g} s simulated; CPU per herder per round). "
        + ", ".join(f"{k}: exponent {v:.2f}" for k, v in fits.items())
    )
    for c in (
        "N",
        "M",
        "d",
        "steps (run) [ms]",
        "predict [ms]",
        "IC [ms]",
        "fuse [ms]",
        "pair [KiB]",
        "msgs / sim s",
        "pairs KiB / sim s",
        "neighbours",
        "team CPU / sim s [s]",
        "sim × real time",
        "lockstep × real time",
    ):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(
            str(r["herders"]),
            str(r["evaders"]),
            str(r["d"]),
            f"{r['steps_ms']:.2f}",
            f"{r['predict_ms']:.2f}",
            f"{r['ic_ms']:.2f}",
            f"{r['fuse_ms']:.2f}",
            f"{r['info_bytes'] / 1024:.1f}",
            f"{r['messages_per_sim_s']:.0f}",
            f"{r['info_bytes_per_sim_s'] / 1024:.0f}",
            f"{r['neighbours_mean']:.1f}",
            f"{r['cpu_s_per_sim_s']:.2f}",
            f"{r['sim_rtf']:.2f}",
            "—" if r["lockstep_rtf"] is None else f"{r['lockstep_rtf']:.2f}",
        )
    return t


def draw_scale_figure(rows: list[dict[str, Any]], fits: dict[str, float], path: Path) -> None:
    """Two log–log panels: per-herder CPU per round by phase against d; the team's CPU per simulated second
    against N, one line per herd size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    d = np.array([r["d"] for r in rows], dtype=float)
    grid = np.geomspace(d.min(), d.max(), 20)
    for key, label, marker in (
        ("predict", "predict (10 steps)", "o"),
        ("ic", "IC + Jacobians (10 steps)", "s"),
        ("steps", "control steps as run (fused)", "^"),
        ("fuse", "fusion update", "D"),
    ):
        y = np.array([r[f"{key}_ms"] for r in rows])
        slope = fits[f"{key}_vs_d"]
        (line,) = a.loglog(d, y, marker, ls="none", label=f"{label}: exponent {slope:.2f}")
        ok = y > 0
        if ok.sum() >= 2 and math.isfinite(slope):
            intercept = float(np.mean(np.log(y[ok]) - slope * np.log(d[ok])))
            a.loglog(grid, np.exp(intercept) * grid**slope, "--", color=line.get_color(), lw=1)
    a.set_xlabel("state dimension d = 2M + 2N")
    a.set_ylabel("CPU per herder per round [ms]")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    for m in sorted({r["evaders"] for r in rows}):
        sel = [r for r in rows if r["evaders"] == m]
        b.loglog([r["herders"] for r in sel], [r["cpu_s_per_sim_s"] for r in sel], "o-", label=f"M = {m}")
    b.set_xlabel("herders N")
    b.set_ylabel("team CPU per simulated second [s]")
    b.axhline(2.0, color="k", ls=":", lw=1)
    b.text(b.get_xlim()[0], 2.05, " 2 cores: real time", fontsize=8)
    b.grid(True, which="both", alpha=0.3)
    b.legend(fontsize=8)
    fig.suptitle(
        f"CIC cost growth (team CPU vs N at M = {min(r['evaders'] for r in rows)}: "
        f"exponent {fits['team_cpu_vs_N']:.2f})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
