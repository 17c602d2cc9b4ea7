"""``cic-swarm bench runtime``: the in-process ``sim`` against the distributed runtime, in one run.

For 3, 5 and 10 herders (CIC, one OS process each, over Zenoh on loopback): ``sim`` wall time, lockstep ``up``
wall time, their ratio, the CPU of all of ``up``'s processes per simulated second from the run's start to its
end (which the machine's other load moves much less than the wall time), messages and bytes per second on the
wire; then ``realtime`` mode: command latency and tick lateness (p50/p99), commands that missed their tick,
rounds with a missing pair, gossip age.

With several cores (``--core reference,fast``) each later row is paired with the first, run by run, and gets
an estimate of the most its ratio could be on this machine: both rows pay the same distributed runtime, so
with the later core free the ratio of their lockstep CPU would be the first row's CPU over what the later row
spends outside its in-process ``sim`` (its lockstep CPU less its ``sim`` CPU, per simulated second). The
estimate charges the later core only its ``sim`` CPU; among the run's processes a core costs more than in
``sim`` (cold caches), so the true ceiling is somewhat higher. A ceiling near or below the goal says the
runtime, not the core, bounds the ratio.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from cic_swarm.scenario import Scenario, load_scenario, loads_scenario, scenario_text
from cic_swarm.sim import run_sim


def ready_core(sc: Scenario) -> None:
    """The scenario's compiled kernels loaded (compiled on a cold cache) before ``sim`` is timed, as ``cic-swarm
    sim`` and ``up`` do before their runs: the timed ``sim`` is the run, not numba's compile."""
    from cic_swarm.corecache import ready
    from cic_swarm.supervisor import compile_spawner

    ready(sc, compile_spawner())


def cic_ring_scenario(
    n: int, duration_s: float, evaders: int | None = None, *, core: str = "fast", name: str | None = None
) -> str:
    """A CIC scenario with n herders and ``evaders`` evaders (default n): the paper's 5×5 for 5 and 5, a ring
    layout otherwise — evaders on a circle of radius 1.6 m, each with a target 25° further on a circle of
    1.1 m, herders on a circle of 4 m between them. ``core`` is the scenario's ``[core] backend``."""
    m = n if evaders is None else evaders
    if n < 1 or m < 1:
        raise ValueError(f"a ring needs at least one herder and one evader, got {n} and {m}")
    core_table = ["[core]", f'backend = "{core}"']
    if n == 5 and m == 5 and name is None:
        lines = scenario_text("paper-cic-5x5-inverse").splitlines()
        out = [
            f"duration_s = {duration_s}" if ln.startswith("duration_s") else ln
            for ln in lines
            if not ln.startswith("checkpoints_s")
        ]
        return "\n".join([*out, *core_table]) + "\n"
    parts = [
        f'name = "{name or f"cic-ring-{n}x{m}"}"',
        "seed = 0",
        f"duration_s = {duration_s}",
        "tolerance_m = 0.15",
        "[estimation]",
        'fusion = "trace_cov"',
        *core_table,
    ]
    for j in range(m):
        a = 2 * math.pi * j / m
        b = a + math.radians(25)
        parts += [
            "[[evaders]]",
            'model = "inverse"',
            f"position = [{1.6 * math.cos(a):.4f}, {1.6 * math.sin(a):.4f}]",
            f"target = [{1.1 * math.cos(b):.4f}, {1.1 * math.sin(b):.4f}]",
        ]
    for i in range(n):
        a = 2 * math.pi * (i + 0.5) / n
        parts += ["[[herders]]", f"position = [{4.0 * math.cos(a):.4f}, {4.0 * math.sin(a):.4f}]"]
    return "\n".join(parts) + "\n"


def run_runtime_bench(
    herder_counts: tuple[int, ...] = (3, 5, 10),
    duration_s: float = 10.0,
    console: Console | None = None,
    repeat: int = 1,
    secure: bool = False,
    *,
    evaders: int | None = None,
    cores: tuple[str, ...] = ("fast",),
) -> list[dict[str, Any]]:
    """``repeat`` timed runs of each mode per herder count; the median run is reported — by wall time in
    lockstep, by missed commands in realtime; the upper median for an even count — and the lockstep cell shows
    the range over all runs. ``secure``: each run again over mutual TLS with access control (``up --secure``),
    right after its plain twin, so both see the same machine load. ``evaders``: the ring's evader count
    (default: as many as herders); ``cores``: the ``[core] backend`` of each row (several: one row per backend
    and herder count). With several cores their runs alternate — one run of each core per repeat, the order
    reversed every other repeat (ABBA) — so that each pair of runs sees the same machine, and each row after
    the first gets ``paired``: its lockstep real-time factor over the first core's, repeat by repeat."""
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    console = console or Console()
    rows: list[dict[str, Any]] = []
    variants = ("tcp", "tls") if secure else ("tcp",)
    with tempfile.TemporaryDirectory(prefix="cic-bench-") as tmp:
        for n in herder_counts:
            rows += _herder_count(n, duration_s, console, repeat, variants, evaders, cores, Path(tmp))
    console.print(render_runtime_tables(rows, duration_s))
    for line in paired_lines(rows):
        console.print(line)
    return rows


def _herder_count(
    n: int,
    duration_s: float,
    console: Console,
    repeat: int,
    variants: tuple[str, ...],
    evaders: int | None,
    cores: tuple[str, ...],
    tmp: Path,
) -> list[dict[str, Any]]:
    """The rows of one herder count: one per core and variant, their runs alternated (see above)."""
    paths, scs, sims, rows, certs = {}, {}, {}, {}, None
    if "tls" in variants:
        from cic_swarm.security.certs import make_run_certs

        certs = make_run_certs(tmp / f"certs-{n}", n, days=1.0).directory
    for core in cores:
        path = paths[core] = tmp / f"cic-{n}-{core}.toml"
        path.write_text(cic_ring_scenario(n, duration_s, evaders, core=core))
        scs[core] = load_scenario(path)
        console.print(f"[bold]{n} herders[/bold], {core} core: sim …")
        ready_core(scs[core])
        cpu0 = time.process_time()
        sim = sims[core] = run_sim(loads_scenario(path.read_text(), path.name)).summary
        sim_cpu_ms = (time.process_time() - cpu0) / duration_s * 1e3
        for v in variants:
            rows[core, v] = {
                "herders": n,
                "evaders": scs[core].M,
                "core": core,
                "transport": v,
                "sim_wall_s": sim["wall_time_s"],
                "sim_rtf": sim["real_time_factor"],
                "sim_cpu_ms_per_sim_s": sim_cpu_ms,
            }
    lockstep: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for mode in ("lockstep", "realtime"):
        # Timed without the traffic counter (a subscriber to every key, in this process, that would compete
        # for the same 2 cores); the wire traffic comes from a second, counted lockstep run.
        runs: dict[tuple[str, str], list[dict[str, Any]]] = {key: [] for key in rows}
        for r in range(repeat):
            for core in cores if r % 2 == 0 else cores[::-1]:
                for v in variants:
                    console.print(
                        f"[bold]{n} herders[/bold]: up --mode {mode} over {v}, {core} core ({r + 1}/{repeat}) …"
                    )
                    out = tmp / f"{n}-{core}-{mode}-{v}-{r}"
                    tls = certs if v == "tls" else None
                    run = up_once(paths[core], scs[core], out, mode, count_traffic=False, tls_dir=tls)
                    runs[core, v].append(run)
        if mode == "lockstep":
            lockstep = runs
        for (core, v), row in rows.items():
            tls = certs if v == "tls" else None
            _cell(
                row, mode, runs[core, v], scs[core], n, duration_s, sims[core], paths[core], tmp, console, tls
            )
    _pair(rows, lockstep, cores, variants)
    return list(rows.values())


def _pair(
    rows: dict[tuple[str, str], dict[str, Any]],
    runs: dict[tuple[str, str], list[dict[str, Any]]],
    cores: tuple[str, ...],
    variants: tuple[str, ...],
) -> None:
    """Each later core's lockstep real-time factor over the first core's, run r against run r (``runs``: the
    lockstep summaries of each core and variant, in run order), with the ratio of their median lockstep CPU
    and its ceiling on this machine (see the module docstring; None where the CPU was not measured)."""
    for core in cores[1:]:
        for v in variants:
            mine, base = runs[core, v], runs[cores[0], v]
            ratios = [a["real_time_factor"] / b["real_time_factor"] for a, b in zip(mine, base, strict=True)]
            row, first = rows[core, v], rows[cores[0], v]
            cpu, cpu_first = (
                row["lockstep"].get("cpu_ms_per_sim_s"),
                first["lockstep"].get("cpu_ms_per_sim_s"),
            )
            measured = cpu is not None and cpu_first is not None
            runtime = cpu - row["sim_cpu_ms_per_sim_s"] if measured else None
            row["lockstep"]["paired"] = {
                "over": cores[0],
                "median": statistics.median(ratios),
                "all": ratios,
                "cpu_ratio": cpu_first / cpu if measured and cpu > 0 else None,
                "runtime_cpu_ms_per_sim_s": runtime,
                "ceiling": cpu_first / runtime if runtime is not None and runtime > 0 else None,
            }


def paired_lines(rows: list[dict[str, Any]]) -> list[str]:
    """One line per paired row: its lockstep real-time factor over the first core's, median and every pair."""
    out = []
    for r in rows:
        p = r["lockstep"].get("paired")
        if p:
            each = ", ".join(f"{x:.2f}" for x in p["all"])
            line = (
                f"{r['herders']} herders over {r.get('transport', 'tcp')}: lockstep real-time factor, {r['core']} "
                f"core / {p['over']} core, run by run: median {p['median']:.2f}× ({each})"
            )
            if p.get("ceiling") is not None:
                line += (
                    f"; lockstep CPU {p['over']} / {r['core']} {p['cpu_ratio']:.2f}×; with a free {r['core']} core "
                    f"≈ {p['ceiling']:.2f}× on this machine (the runtime's own "
                    f"{p['runtime_cpu_ms_per_sim_s']:.0f} ms per simulated s: lockstep CPU less sim CPU)"
                )
            out.append(line)
    return out


def _cell(
    row: dict[str, Any],
    mode: str,
    runs: list[dict[str, Any]],
    sc: Scenario,
    n: int,
    duration_s: float,
    sim: dict[str, Any],
    path: Path,
    tmp: Path,
    console: Console,
    tls_dir: Path | None,
) -> None:
    """One mode's figures of one row, from its repeated runs (and a counted lockstep run for the traffic)."""
    key = "wall_time_s" if mode == "lockstep" else "missed_commands"
    ranked = sorted(runs, key=lambda x: x[key] if mode == "lockstep" else x["runtime"][key])
    s = ranked[len(ranked) // 2]
    rt = s["runtime"]
    wall = s["wall_time_s"]
    row[mode] = {
        "wall_s": wall,
        "rtf": s["real_time_factor"],
        "success": s["success"],
        "missed_commands": rt["missed_commands"],
        "missed_rounds": rt["missed_rounds"],
        "latency_p50_ms": rt["command_latency_ms_p50"],
        "latency_p99_ms": rt["command_latency_ms_p99"],
        "tick_late_p50_ms": rt["tick_lateness_ms_p50"],
        "tick_late_p99_ms": rt["tick_lateness_ms_p99"],
        "gossip_age_p50_ms": rt["gossip_age_ms_p50"],
        "gossip_age_p99_ms": rt["gossip_age_ms_p99"],
        "final_error_max_m": s["final_error_max_m"],
        "commands": sc.steps * n,
        "repeat": len(runs),
        "rtf_all": [x["real_time_factor"] for x in runs],
        "tick_late_p99_all": [x["runtime"]["tick_lateness_ms_p99"] for x in runs],
        "missed_commands_all": [x["runtime"]["missed_commands"] for x in runs],
        "missed_rounds_all": [x["runtime"]["missed_rounds"] for x in runs],
        "cpu_ms_per_sim_s": _cpu_ms(runs, duration_s),
        "cpu_ms_per_sim_s_all": [c / duration_s * 1e3 for c in _cpu_s(runs)],
    }
    if mode == "lockstep":
        console.print(
            f"[bold]{n} herders[/bold]: up --mode lockstep over {row['transport']}, counting the traffic …"
        )
        counted = up_once(
            path,
            sc,
            tmp / f"{n}-{row['core']}-counted-{row['transport']}",
            mode,
            count_traffic=True,
            tls_dir=tls_dir,
        )
        traffic, traffic_wall = counted["traffic"], counted["wall_time_s"]
        row["ratio_lockstep_over_sim"] = wall / sim["wall_time_s"]
        row[mode]["msg_per_s"] = traffic["messages"] / traffic_wall
        row[mode]["kib_per_s"] = traffic["bytes"] / traffic_wall / 1024
        row[mode]["msg_per_sim_s"] = traffic["messages"] / duration_s


def _cpu_ms(runs: list[dict[str, Any]], duration_s: float) -> float | None:
    """The median CPU of all of a run's processes from its start to its end (its summary's
    ``runtime.processes_cpu_s``: without start-up and shutdown), ms per simulated second; None where not
    measured."""
    cpu = _cpu_s(runs)
    return statistics.median(cpu) / duration_s * 1e3 if cpu else None


def _cpu_s(runs: list[dict[str, Any]]) -> list[float]:
    return [x["runtime"]["processes_cpu_s"] for x in runs if "processes_cpu_s" in x.get("runtime", {})]


def up_once(
    path: Path,
    sc: Scenario,
    out: Path,
    mode: str,
    *,
    count_traffic: bool,
    tls_dir: Path | None = None,
    record: Path | None = None,
) -> dict[str, Any]:
    """One ``cic-swarm up`` of the scenario at ``path`` on a free loopback router (``tls_dir``: over mutual
    TLS; ``record``: with ``--record``); its summary."""
    from cic_swarm.supervisor import UpConfig, run_up
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

    cfg = UpConfig(
        scenario_ref=str(path),
        scenario=sc,
        out_dir=out,
        mode=mode,
        count_traffic=count_traffic,
        tls_dir=tls_dir,
        record=record,
    )
    router = loopback_endpoint()
    settings: tuple[tuple[str, str], ...] = ()
    if tls_dir is not None:
        from cic_swarm.security.acl import zenoh_settings
        from cic_swarm.security.certs import load_identity

        router = "tls/" + router.split("/", 1)[1]
        settings = zenoh_settings(load_identity(tls_dir, "operator"))
    return run_up(
        cfg, lambda c: ZenohBus(BusConfig(mode="client", connect=tuple(c), settings=settings)), router
    )


def _worst(row: dict[str, Any], key: str) -> str:
    """ " (worst: X)" over the repeated runs, when there were several."""
    values = [v for v in row.get(key, []) if v is not None]
    if len(values) < 2:
        return ""
    worst = max(values)
    return f" (worst {worst:.1f})" if isinstance(worst, float) else f" (worst {worst})"


def _f(v: Any, fmt: str = ".1f") -> str:
    return "—" if v is None else format(v, fmt)


def render_runtime_tables(rows: list[dict[str, Any]], duration_s: float) -> Table:
    t = Table(title=f"Runtime: sim vs processes over Zenoh (CIC, {duration_s:g} s simulated, loopback)")
    for c in (
        "herders × evaders",
        "core",
        "link",
        "sim wall [s]",
        "lockstep wall [s]",
        "lockstep / sim",
        "lockstep × real time",
        "lockstep CPU per simulated s [ms]",
        "msg/s",
        "KiB/s",
        "msgs per simulated s",
        "realtime: tick → next cmd p50/p99 [ms]",
        "tick lateness p50/p99 [ms]",
        "missed cmds",
        "missed rounds",
        "gossip age p50/p99 [ms]",
    ):
        t.add_column(c, justify="right")
    for r in rows:
        lk, rt = r["lockstep"], r["realtime"]
        t.add_row(
            f"{r['herders']} × {r.get('evaders', r['herders'])}",
            str(r.get("core", "fast")),
            r.get("transport", "tcp"),
            _f(r["sim_wall_s"], ".2f"),
            _f(lk["wall_s"], ".2f"),
            _f(r["ratio_lockstep_over_sim"], ".1f") + "×",
            _f(lk["rtf"], ".1f")
            + "×"
            + (
                f" ({min(lk['rtf_all']):.1f}–{max(lk['rtf_all']):.1f})"
                if len(lk.get("rtf_all", [])) > 1
                else ""
            ),
            _f(lk.get("cpu_ms_per_sim_s"), ".0f")
            + (
                f" ({min(lk['cpu_ms_per_sim_s_all']):.0f}–{max(lk['cpu_ms_per_sim_s_all']):.0f})"
                if len(lk.get("cpu_ms_per_sim_s_all", [])) > 1
                else ""
            ),
            _f(lk["msg_per_s"], ".0f"),
            _f(lk["kib_per_s"], ".0f"),
            _f(lk["msg_per_sim_s"], ".0f"),
            f"{_f(rt['latency_p50_ms'])} / {_f(rt['latency_p99_ms'])}",
            f"{_f(rt['tick_late_p50_ms'])} / {_f(rt['tick_late_p99_ms'])}" + _worst(rt, "tick_late_p99_all"),
            f"{rt['missed_commands']} / {rt['commands']}" + _worst(rt, "missed_commands_all"),
            str(rt["missed_rounds"]) + _worst(rt, "missed_rounds_all"),
            f"{_f(rt['gossip_age_p50_ms'])} / {_f(rt['gossip_age_p99_ms'])}",
        )
    return t
