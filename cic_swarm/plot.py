"""Figures of a finished run (``cic-swarm plot DIR``): headless PNGs from DIR/timeseries.npz and summary.json.

- ``trajectories.png``: evaders coloured by model, herders each in its own colour and labelled by id; start
  hollow, end filled (the paper's Table I: evaders triangles, herders circles); targets (or the herd's goal
  before the split and the sub-goals after it) as stars; moving references as dotted paths.
- ``errors.png``: every output's distance to its reference (log scale) with the tolerance, the checkpoints,
  the settling time, the start of the moving references and the split marked, and the scenario's bars.
- ``estimation.png``: the RMSE of the herders' estimates against the sensor noise √R, and the NEES averaged
  over the herders with its two-sided 95 % χ² band (consistency).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import ticker
from matplotlib.figure import Figure

from cic_swarm.errors import ConfigError

MODEL_COLOURS = ("tab:blue", "tab:green", "tab:olive", "tab:cyan", "tab:gray")
"""Evader colours, one per model (in order of first appearance)."""
HERDER_COLOURS = ("tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "crimson", "darkgoldenrod")
"""Herder colours, one per herder (cycled past seven)."""


def plot_run(run_dir: Path) -> list[Path]:
    """Write trajectories.png, errors.png (and estimation.png when the run estimated). Returns the paths."""
    out = []
    for name, fig in figures(run_dir).items():
        p = run_dir / f"{name}.png"
        fig.savefig(p, dpi=150)
        plt.close(fig)
        out.append(p)
    return out


def figures(run_dir: Path) -> dict[str, Figure]:
    """The figures of a run directory by name (``trajectories``, ``errors``, ``estimation``), not saved."""
    ts_path, sum_path = run_dir / "timeseries.npz", run_dir / "summary.json"
    if not ts_path.is_file() or not sum_path.is_file():
        raise ConfigError(f"{run_dir}: not a run directory (needs summary.json and timeseries.npz)")
    summary = json.loads(sum_path.read_text(encoding="utf-8"))
    with np.load(ts_path) as f:
        ts = {k: f[k] for k in f.files}
    title = f"{summary['scenario']} ({summary['mode']}, seed {summary['seed']})"
    if not summary.get("complete", True):
        title += f" — interrupted at {summary['sim_time_s']:g} s"
    out = {"trajectories": trajectories(ts, summary, title), "errors": errors(ts, summary, title)}
    if "est_rmse_evaders" in ts:
        out["estimation"] = estimation(ts, summary, title)
    return out


def _decimal_log_axis(ax: Any) -> None:
    """Log-scale y ticks at 1, 2, 5 × 10^n written as plain decimals (0.05, 0.1, 0.2 …), all alike."""
    ax.yaxis.set_major_locator(ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())


def _model_colours(models: list[str]) -> dict[str, str]:
    order = list(dict.fromkeys(models))
    return {m: MODEL_COLOURS[i % len(MODEL_COLOURS)] for i, m in enumerate(order)}


def trajectories(ts: dict[str, Any], summary: dict[str, Any], title: str) -> Figure:
    x, u, x_ref = ts["x"], ts["u"], ts["x_ref"]
    M, N = x.shape[1], u.shape[1]
    models = summary.get("evader_models") or ["evader"] * M
    colour = _model_colours(models)
    many = M > 10
    fig, ax = plt.subplots(figsize=(8.6, 6.2), constrained_layout=True)
    for m, c in colour.items():  # one legend entry per model: its path, start (hollow) and end (filled)
        js = [j for j in range(M) if models[j] == m]
        for j in js:
            ax.plot(x[:, j, 0], x[:, j, 1], "-", color=c, lw=0.6 if many else 1.2, alpha=0.8)
        ax.scatter(x[0, js, 0], x[0, js, 1], marker="^", facecolors="none", edgecolors=c, s=40)
        ax.scatter(
            x[-1, js, 0], x[-1, js, 1], marker="^", color=c, s=36, zorder=6, label=f"{m} evader ({len(js)})"
        )  # above the targets' stars, which an evader that arrived covers
    if not many:
        for j in range(M):
            ax.annotate(
                f"e{j}",
                x[0, j],
                textcoords="offset points",
                xytext=(5, -10),
                fontsize=7,
                color=colour[models[j]],
            )
    _targets(ax, x, x_ref, ts["t"], summary)
    for i in range(N):
        c = HERDER_COLOURS[i % len(HERDER_COLOURS)]
        ax.plot(u[:, i, 0], u[:, i, 1], "-", color=c, lw=1.0, alpha=0.75)
        ax.scatter(u[0, i, 0], u[0, i, 1], marker="o", facecolors="none", edgecolors=c, s=55)
        ax.scatter(
            u[-1, i, 0], u[-1, i, 1], marker="o", color=c, s=55, label=f"herder {i}" if N <= 10 else None
        )
        ax.annotate(
            f"H{i}", u[0, i], textcoords="offset points", xytext=(6, 4), fontsize=8, color=c, weight="bold"
        )
    if N > 10:
        ax.scatter([], [], marker="o", color=HERDER_COLOURS[0], s=55, label=f"herders ({N})")
    # the marker convention, once (grey: it holds for every colour)
    ax.scatter([], [], marker="^", facecolors="none", edgecolors="0.4", s=40, label="start: hollow")
    ax.scatter([], [], marker="^", color="0.4", s=40, label="end: filled")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    return fig


def _targets(ax: Any, x: Any, x_ref: Any, t: Any, summary: dict[str, Any]) -> None:
    """Static targets, moving reference paths, or the herd goal before the split and the sub-goals after it
    (with the path of the herd centroid, and of each sub-herd's after the split)."""
    if summary.get("control", "individual") != "individual":
        split_t = next((e["t"] for e in summary.get("events", []) if e.get("event") == "split"), None)
        start = np.unique(np.round(x_ref[0], 9), axis=0)
        label = "herd goal (before the split)" if split_t is not None else "herd goal"
        ax.scatter(
            start[:, 0],
            start[:, 1],
            marker="*",
            facecolors="none",
            edgecolors="k",
            s=220,
            zorder=5,
            label=label,
        )
        before = t <= (split_t if split_t is not None else np.inf)
        c = x[before].mean(axis=1)
        ax.plot(c[:, 0], c[:, 1], "-", color="k", lw=1.4, label="herd centroid")
        if split_t is not None:
            ends, group = np.unique(np.round(x_ref[-1], 9), axis=0, return_inverse=True)
            ax.scatter(
                ends[:, 0],
                ends[:, 1],
                marker="*",
                color="k",
                s=150,
                zorder=5,
                label="sub-herd goals (after the split)",
            )
            for g in range(ends.shape[0]):
                cg = x[~before][:, group.ravel() == g].mean(axis=1)
                ax.plot(
                    cg[:, 0],
                    cg[:, 1],
                    "--",
                    color="k",
                    lw=1.2,
                    label="sub-herd centroids" if g == 0 else None,
                )
        return
    if np.ptp(x_ref, axis=0).max() > 1e-9:  # moving references
        for j in range(x_ref.shape[1]):
            ax.plot(
                x_ref[:, j, 0],
                x_ref[:, j, 1],
                ":",
                color="k",
                lw=0.9,
                label="reference path x*(t)" if j == 0 else None,
            )
        ax.scatter(
            x_ref[0, :, 0],
            x_ref[0, :, 1],
            marker="*",
            facecolors="none",
            edgecolors="k",
            s=120,
            zorder=5,
            label="target (static phase)",
        )
        ax.scatter(
            x_ref[-1, :, 0],
            x_ref[-1, :, 1],
            marker="*",
            color="k",
            s=120,
            zorder=5,
            label="reference at the end",
        )
    else:
        ax.scatter(x_ref[-1, :, 0], x_ref[-1, :, 1], marker="*", color="k", s=120, zorder=5, label="target")


def _reference_start(t: Any, x_ref: Any) -> float | None:
    """When the references start to move (the first tick whose reference differs from the static one)."""
    moved = np.flatnonzero(np.abs(x_ref - x_ref[0]).max(axis=(1, 2)) > 1e-12)
    return float(t[moved[0] - 1]) if moved.size else None


def errors(ts: dict[str, Any], summary: dict[str, Any], title: str) -> Figure:
    t, err = ts["t"], ts["output_err"]
    models = summary.get("evader_models") or []
    fig, ax = plt.subplots(figsize=(8.6, 4.2), constrained_layout=True)
    if summary.get("control", "individual") == "individual":
        col: Any = plt.cm.viridis(np.linspace(0.0, 0.9, err.shape[1]))
        for j in range(err.shape[1]):
            what = f" ({models[j]})" if j < len(models) else ""
            ax.plot(
                t, err[:, j], color=col[j], lw=1.2, label=f"evader {j}{what}" if err.shape[1] <= 10 else None
            )
    else:
        ax.plot(t, ts["member_err"], color="0.8", lw=0.4)
        ax.plot([], [], color="0.8", lw=0.8, label="each evader to its (sub-)herd goal")
        for g in range(err.shape[1]):
            ax.plot(t, err[:, g], lw=1.8, label=("herd centroid / sub-herd 1" if g == 0 else "sub-herd 2"))
    ax.axhline(
        summary["tolerance_m"], color="k", ls="--", lw=0.8, label=f"tolerance {summary['tolerance_m']:g} m"
    )
    _marks(ax, t, ts["x_ref"], summary)
    ax.set_yscale("log")
    _decimal_log_axis(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance to reference [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="major")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    return fig


def _marks(ax: Any, t: Any, x_ref: Any, summary: dict[str, Any]) -> None:
    """Checkpoints, the settling time, the start of the moving references, the split and the bars."""
    cps = {float(k): v for k, v in summary.get("checkpoints", {}).items() if v is not None}
    if cps:
        ax.scatter(
            list(cps),
            list(cps.values()),
            marker="o",
            facecolors="white",
            edgecolors="k",
            s=28,
            zorder=6,
            label="max error at the checkpoints",
        )
    settle = summary.get("settling_time_s")
    if settle is not None:
        ax.axvline(
            settle, color="tab:green", lw=1.0, label=f"settled (all below tolerance) at {settle:.2f} s"
        )
    ref0 = _reference_start(t, x_ref) if summary.get("control", "individual") == "individual" else None
    if ref0 is not None:
        ax.axvline(ref0, color="tab:purple", ls="-.", lw=1.0, label=f"references start moving at {ref0:g} s")
    if "tracking_from_s" in summary:
        ax.axvspan(
            summary["tracking_from_s"],
            float(t[-1]),
            color="tab:purple",
            alpha=0.07,
            label=f"tracking RMS window ({summary.get('tracking_rms_m', float('nan')):.4f} m)",
        )
    for e in summary.get("events", []):
        if e.get("event") == "split":
            ax.axvline(e["t"], color="tab:red", ls=":", lw=1.2, label=f"split at {e['t']:g} s")
    for b in summary.get("bars", []):
        if b["bar"].startswith("max_error_at_"):
            t_s = float(b["bar"][len("max_error_at_") : -len("s_m")])
            ax.scatter(
                [t_s],
                [b["limit"]],
                marker="v",
                color="tab:green" if b["met"] else "tab:red",
                s=60,
                zorder=7,
                label=f"bar: max error at {t_s:g} s < {b['limit']:g} m ({'met' if b['met'] else 'missed'})",
            )


def estimation(ts: dict[str, Any], summary: dict[str, Any], title: str) -> Figure:
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8.6, 6.4), sharex=True, constrained_layout=True)
    te = ts["est_t"]
    ax.plot(te, ts["est_rmse_evaders"], lw=1.4, label="evaders")
    ax.plot(te, ts["est_rmse_herders"], lw=1.4, label="herders")
    if "est_noise_std" in ts:
        ax.axhline(
            float(ts["est_noise_std"]),
            color="k",
            ls="--",
            lw=0.8,
            label=f"sensor noise std √R = {float(ts['est_noise_std']):.3f} m",
        )
    ax.set_yscale("log")
    _decimal_log_axis(ax)
    ax.set_ylabel("RMSE of the estimates,\naveraged over herders [m]")
    ax.set_title(f"Estimation — {title}")
    ax.grid(alpha=0.3, which="major")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    _nees_panel(bx, ts, summary)
    bx.set_xlabel("t [s]")
    return fig


def _nees_panel(bx: Any, ts: dict[str, Any], summary: dict[str, Any]) -> None:
    """The NEES of ξ averaged over the herders that reported, per round, with the two-sided 95 % band of
    χ²_{n·d}/n for n herders (d = 2M + 2N): inside the band, the filters are consistent."""
    from scipy.special import gammaincinv  # the χ² quantile (as metrics does)

    nees = ts["nees"]
    te = ts["est_t"][: nees.shape[0]]
    n = np.isfinite(nees).sum(axis=1)
    ok = n > 0
    d = int((summary.get("estimation") or {}).get("nees_dof") or 2 * (ts["x"].shape[1] + ts["u"].shape[1]))
    mean = np.full(nees.shape[0], np.nan)
    mean[ok] = np.nansum(nees[ok], axis=1) / n[ok]
    lo = np.full_like(mean, np.nan)
    hi = np.full_like(mean, np.nan)
    lo[ok] = 2.0 * gammaincinv(n[ok] * d / 2.0, 0.025) / n[ok]
    hi[ok] = 2.0 * gammaincinv(n[ok] * d / 2.0, 0.975) / n[ok]
    # (the band treats the herders' errors as independent, as the summary's nees_upper_95 does)
    bx.fill_between(te, lo, hi, color="tab:green", alpha=0.15, step="mid", label="95 % χ² band (consistent)")
    bx.axhline(d, color="tab:green", lw=0.8, label=f"expected: d = {d}")
    bx.plot(te, mean, color="k", lw=1.0, label="NEES averaged over herders")
    anees = (summary.get("estimation") or {}).get("nees_mean")
    if anees is not None:
        bx.axhline(anees, color="k", ls=":", lw=0.9, label=f"time average (ANEES) {anees:.1f}")
    bx.set_yscale("log")
    _decimal_log_axis(bx)
    bx.set_ylabel("NEES of ξ")
    bx.grid(alpha=0.3, which="major")
    bx.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
