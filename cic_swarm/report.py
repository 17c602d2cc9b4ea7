"""Console rendering of a finished run: the verdict table a newcomer can read."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table


def _fmt(v: Any, unit: str = "", digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


BAR_LABELS = {"tracking_rms_m": "moving-reference tracking RMS"}


def _bar_label(name: str) -> str:
    if name in BAR_LABELS:
        return BAR_LABELS[name]
    if name.startswith("max_error_at_") and name.endswith("s_m"):
        return f"max error at {name[len('max_error_at_') : -len('s_m')]} s"
    return name


def passed(summary: dict[str, Any]) -> bool:
    """Whether the run met its scenario: whole, within its herding tolerance, and every other bar met."""
    return bool(summary.get("complete", True) and summary["success"] and summary.get("bars_met", True))


def exit_code(summary: dict[str, Any]) -> int:
    """The command's exit code for a finished run: 0 if it met its scenario (:func:`passed`), else 1."""
    return 0 if passed(summary) else 1


def _verdict(s: dict[str, Any]) -> str:
    what = "(sub-)herd centroid" if s.get("control", "individual") != "individual" else "evader"
    within = f"every {what} within {s['tolerance_m']} m of its target at t = {s['sim_time_s']:g} s"
    if not s.get("complete", True):
        return f"[yellow]INTERRUPTED[/yellow] at t = {s['sim_time_s']:g} s: no verdict"
    if not s["success"]:
        return (
            f"[red]FAILED[/red]: some {what} is farther than {s['tolerance_m']} m from its target at the end"
        )
    missed = [b for b in s.get("bars", []) if not b["met"]]
    if missed:
        names = ", ".join(_bar_label(b["bar"]) for b in missed)
        return f"[red]FAILED[/red] a bar of the scenario ({escape(names)}), though {within}"
    bars = " and every bar of the scenario met" if s.get("bars") else ""
    return f"[green]SUCCESS[/green]: {within}{bars}"


def verdict_table(summary: dict[str, Any]) -> Table:
    s = summary
    title = f"{s['scenario']} — {s['mode']} — seed {s['seed']}"
    t = Table(title=title, show_header=False, title_justify="left")
    t.add_column("metric", style="bold")
    t.add_column("value")
    t.add_row("herders × evaders", f"{s['herders']} × {s['evaders']}")
    what = "(sub-)herd centroid" if s.get("control", "individual") != "individual" else "evader"
    t.add_row("verdict", _verdict(s))
    for b in s.get("bars", []):
        mark = "[green]met[/green]" if b["met"] else "[red]missed[/red]"
        value = "not reached" if b["value"] is None else f"{b['value']:.4f} m"
        t.add_row(f"bar: {_bar_label(b['bar'])} < {b['limit']:g} m", f"{value} — {mark}")
    errs = ", ".join(f"{e:.3f}" for e in s["final_error_m"])
    t.add_row(
        escape(f"final {what} errors [m]"),
        errs if len(s["final_error_m"]) <= 10 else f"max {s['final_error_max_m']:.3f}",
    )
    t.add_row("final max error", _fmt(s["final_error_max_m"], " m"))
    if "member_final_error_m" in s:
        me = s["member_final_error_m"]
        t.add_row(
            "evaders to their (sub-)herd goal",
            f"median {sorted(me)[len(me) // 2]:.2f} m, max {max(me):.2f} m",
        )
    t.add_row("settling time (all below tolerance)", _fmt(s["settling_time_s"], " s", 2))
    for c, v in s.get("checkpoints", {}).items():
        t.add_row(f"max error at {c} s", _fmt(v, " m"))
    if "tracking_rms_m" in s:
        t.add_row(
            f"moving-reference RMS error (t ≥ {s['tracking_from_s']:g} s)", _fmt(s["tracking_rms_m"], " m")
        )
    t.add_row("min herder–evader distance", _fmt(s["min_herder_evader_distance_m"], " m"))
    est = s.get("estimation")
    if isinstance(est, dict):
        t.add_row(
            "estimation RMSE evaders / herders",
            f"{est['rmse_evaders_m']:.3f} m / {est['rmse_herders_m']:.3f} m",
        )
        noise = est.get("noise_std_m")
        conv = est["convergence_time_s"]
        t.add_row(
            "estimate within sensor noise" + (f" (RMSE < √R = {noise:.2f} m)" if noise else ""),
            "never"
            if conv is None
            else f"from t = {conv:.2f} s on, after each round's fusion"
            + (" (from the first round)" if conv == 0.0 else ""),
        )
        t.add_row(
            "average NEES (χ² 95 % upper bound)",
            f"{est['nees_mean']:.2f} ({est.get('nees_upper_95', float('nan')):.2f})",
        )
    fus = s.get("fusion")
    if isinstance(fus, dict):
        t.add_row(
            "fusion",
            f"{fus['objective']} via {fus['solver']}: gap ≤ {fus['gap_max']:.1e}, median {fus['solve_ms_median']:.2f} ms",
        )
    _fault_rows(t, s)
    for ev in s.get("events", []):
        t.add_row(f"event at {ev['t']:g} s", ", ".join(f"{k}={v}" for k, v in ev.items() if k != "t"))
    t.add_row("simulated / wall time", f"{s['sim_time_s']:g} s / {s['wall_time_s']:.2f} s")
    if s.get("real_time_factor"):
        t.add_row("real-time factor", f"{s['real_time_factor']:.1f}×")
    return t


def _fault_rows(t: Table, s: dict[str, Any]) -> None:
    """What the network and the processes did to the run: fault counts, herders lost and taken back, rounds
    fused without every neighbour, and in realtime the commands that missed their step (overload)."""
    faults = s.get("faults") or {}
    parts = []
    for what in ("dropped", "partitioned", "delayed", "duplicated"):
        counts = {fam: n for fam, n in (faults.get(what) or {}).items() if n}
        if counts:
            parts.append(f"{what} " + ", ".join(f"{n} {fam}" for fam, n in counts.items()))
    if parts:
        t.add_row("network faults (messages)", "; ".join(parts))
    if faults.get("herders_lost") or faults.get("herders_rejoined"):
        back = {
            (e["herder"], e["t"]): e.get("rounds")
            for e in s.get("estimation", {}).get("reconverge_rounds", [])
        }
        lines = []
        for e in s.get("events", []):
            if e["event"] == "herder_lost":
                lines.append(f"herder {e['herder']} lost at {e['t']:g} s")
            elif e["event"] == "herder_rejoined":
                r = back.get((e["herder"], e["t"]))
                again = "" if r is None else f" (estimate within √R after {r} round{'s' if r != 1 else ''})"
                lines.append(f"herder {e['herder']} back at {e['t']:g} s{again}")
        t.add_row("herders lost / taken back", "; ".join(lines))
    if faults.get("rounds_without_every_neighbour"):
        t.add_row("rounds fused without every neighbour", str(faults["rounds_without_every_neighbour"]))
    rt = s.get("runtime") or {}
    if s.get("mode") == "realtime" and s.get("sim_time_s"):
        expected = max(1, round(s["sim_time_s"] / s.get("dt_s", 0.01)) * s["herders"])
        missed = rt.get("missed_commands", 0)
        share = missed / expected
        line = f"{missed} of {expected} commands missed their step ({100 * share:.1f} %)"
        if rt.get("skipped_ticks"):
            line += f", {rt['skipped_ticks']} ticks skipped by a late world"
        if share > 0.01:
            line = f"[red]overload[/red]: {line} — the machine could not keep up; the verdict reflects it"
        t.add_row("realtime", line)


def print_verdict(summary: dict[str, Any], console: Console | None = None) -> None:
    (console or Console()).print(verdict_table(summary))
