"""Figures of a finished run (``cic-swarm plot DIR``): headless PNGs from DIR/timeseries.npz.

Markers follow the paper's Table I: evaders are triangles, herders circles; hollow = start, filled = end;
targets are stars.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from cic_swarm.errors import ConfigError


def plot_run(run_dir: Path) -> list[Path]:
    """Write trajectories.png, errors.png (and estimation.png when the run estimated). Returns the paths."""
    ts_path, sum_path = run_dir / "timeseries.npz", run_dir / "summary.json"
    if not ts_path.is_file() or not sum_path.is_file():
        raise ConfigError(f"{run_dir}: not a run directory (needs summary.json and timeseries.npz)")
    summary = json.loads(sum_path.read_text(encoding="utf-8"))
    ts = np.load(ts_path)
    t, x, u, x_ref = ts["t"], ts["x"], ts["u"], ts["x_ref"]
    M, N = x.shape[1], u.shape[1]
    title = f"{summary['scenario']} ({summary['mode']}, seed {summary['seed']})"
    out: list[Path] = []

    fig, ax = plt.subplots(figsize=(6.5, 6.0), constrained_layout=True)
    ecol: Any = plt.cm.viridis(np.linspace(0.0, 0.9, M)) if M <= 10 else ["tab:blue"] * M
    thin = 0.6 if M > 10 else 1.2
    for j in range(M):
        ax.plot(x[:, j, 0], x[:, j, 1], "-", color=ecol[j], lw=thin, alpha=0.8)
    ax.scatter(
        x[0, :, 0], x[0, :, 1], marker="^", facecolors="none", edgecolors=ecol, s=40, label="evader start"
    )
    ax.scatter(x[-1, :, 0], x[-1, :, 1], marker="^", c=ecol, s=40, label="evader end")
    refs = np.unique(np.round(x_ref[-1], 9), axis=0)
    ax.scatter(refs[:, 0], refs[:, 1], marker="*", c="k", s=110, label="target (end)", zorder=5)
    if np.ptp(x_ref, axis=0).max() > 1e-9 and M <= 10:
        for j in range(M):
            ax.plot(x_ref[:, j, 0], x_ref[:, j, 1], ":", color="k", lw=0.8)
    for i in range(N):
        ax.plot(u[:, i, 0], u[:, i, 1], "-", color="tab:red", lw=1.0, alpha=0.7)
    ax.scatter(
        u[0, :, 0],
        u[0, :, 1],
        marker="o",
        facecolors="none",
        edgecolors="tab:red",
        s=50,
        label="herder start",
    )
    ax.scatter(u[-1, :, 0], u[-1, :, 1], marker="o", c="tab:red", s=50, label="herder end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    p = run_dir / "trajectories.png"
    fig.savefig(p, dpi=150)
    plt.close(fig)
    out.append(p)

    fig, ax = plt.subplots(figsize=(7.0, 3.8), constrained_layout=True)
    err = ts["output_err"]
    if summary.get("control", "individual") == "individual":
        for j in range(err.shape[1]):
            ax.plot(t, err[:, j], color=ecol[j], lw=1.2, label=f"evader {j}")
    else:
        ax.plot(t, ts["member_err"], color="0.75", lw=0.4)
        for g in range(err.shape[1]):
            ax.plot(t, err[:, g], lw=1.8, label=("herd centroid / sub-herd 1" if g == 0 else "sub-herd 2"))
    ax.axhline(summary["tolerance_m"], color="k", ls="--", lw=0.8, label="tolerance")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance to target [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2)
    p = run_dir / "errors.png"
    fig.savefig(p, dpi=150)
    plt.close(fig)
    out.append(p)

    if "est_rmse_evaders" in ts.files:
        out.append(_estimation_figure(run_dir, ts, summary, title))
    return out


def _estimation_figure(run_dir: Path, ts: Any, summary: dict[str, Any], title: str) -> Path:
    """The paper's estimation figure — every herder's RMSE of its evader estimates against time, with √R —
    and below it the NEES averaged over herders against the 95 % interval of χ²(d), d = 2M + 2N."""
    from scipy.special import gammaincinv

    has_nees = "nees" in ts.files and np.isfinite(ts["nees"]).any()
    fig, axes = plt.subplots(
        2 if has_nees else 1,
        1,
        figsize=(7.0, 6.4 if has_nees else 3.8),
        constrained_layout=True,
        squeeze=False,
    )
    ax = axes[0, 0]
    te = ts["est_t"]
    per = ts["est_rmse_evaders_per_herder"] if "est_rmse_evaders_per_herder" in ts.files else None
    if per is not None:
        for i in range(per.shape[1]):
            ax.plot(te, per[:, i], lw=0.8, alpha=0.7, label=f"herder {i}" if per.shape[1] <= 10 else None)
    ax.plot(te, ts["est_rmse_evaders"], color="k", lw=1.6, label="evaders, mean over herders")
    ax.plot(te, ts["est_rmse_herders"], color="0.5", lw=1.2, ls="-.", label="herders, mean over herders")
    if "est_noise_std" in ts.files:
        ax.axhline(float(ts["est_noise_std"]), color="k", ls="--", lw=0.8, label="sensor noise std √R")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("RMSE of the position estimates [m]")
    ax.set_title(f"Estimation — {title}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    if has_nees:
        ax = axes[1, 0]
        nees, k = ts["nees"], ts["nees_k"]
        dt = float(te[1] - te[0]) / max(1, int(k[1] - k[0])) if len(k) > 1 else 1.0
        n = np.isfinite(nees).sum(axis=1)
        with np.errstate(all="ignore"):
            mean = np.nanmean(np.where(np.isfinite(nees), nees, np.nan), axis=1)
        d = int(
            summary.get("estimation", {}).get("nees_dof") or 2 * (summary["evaders"] + summary["herders"])
        )
        ok = n > 0
        # one herder's NEES is χ²(d) when its filter is consistent: its 95 % interval (the herders' errors are
        # correlated — they fuse each other's information — so the mean has no narrower band of its own)
        lo, hi = (2.0 * gammaincinv(d / 2.0, q) for q in (0.025, 0.975))
        t = k[ok] * dt
        ax.axhspan(lo, hi, color="tab:green", alpha=0.15, label=f"95 % interval of χ²({d})")
        ax.plot(t, mean[ok], color="tab:green", lw=1.2, label="NEES, mean over herders")
        ax.axhline(d, color="k", ls=":", lw=0.8, label="d")
        ax.set_yscale("log")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("NEES of ξ")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    p = run_dir / "estimation.png"
    fig.savefig(p, dpi=150)
    plt.close(fig)
    return p
