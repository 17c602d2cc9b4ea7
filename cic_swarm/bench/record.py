"""``cic-swarm bench record``: what recording costs a lockstep run — ``up`` of one scenario alternately
without and with ``--record``, in the same minutes, so both see the same machine load.

Two times per run: the run's own wall time (the world's ``wall_time_s``, from the start to the last step —
what the recorder must not slow) and the whole ``up`` (its start-up and shut-down too, where the recorder
finishes its file: it decodes and derives after the run's stop, :mod:`cic_swarm.record.recorder`).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from cic_swarm.bench.runtime import up_once
from cic_swarm.record.mcapio import read_recording
from cic_swarm.scenario import load_scenario, scenario_text

__all__ = ["render_record_table", "run_record_bench"]


def run_record_bench(
    scenario_ref: str, pairs: int = 3, console: Console | None = None, *, mode: str = "lockstep"
) -> dict[str, Any]:
    """``pairs`` × (``up`` without, ``up`` with ``--record``), alternating which goes first in each pair;
    the medians and every run's times."""
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    console = console or Console()
    sc = load_scenario(scenario_ref)
    runs: dict[str, list[dict[str, float]]] = {"without": [], "with": []}
    recorded: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="cic-bench-record-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(scenario_text(scenario_ref), encoding="utf-8")
        for r in range(pairs):
            order = ("without", "with") if r % 2 == 0 else ("with", "without")
            for how in order:
                console.print(f"up --mode {mode} {how} --record ({r + 1}/{pairs}) …")
                run_dir = Path(tmp) / f"{how}-{r}"
                mcap = Path(tmp) / f"{r}.mcap" if how == "with" else None
                t0 = time.monotonic()
                s = up_once(path, sc, run_dir, mode, count_traffic=False, record=mcap)
                runs[how].append({"run_s": s["wall_time_s"], "up_s": time.monotonic() - t0})
                if mcap is not None and not recorded:
                    rec = read_recording(mcap, derived=True)
                    recorded = {
                        "wire_messages": len(rec.wire),
                        "derived_messages": len(rec.derived),
                        "file_mib": mcap.stat().st_size / 2**20,
                        "truncated": rec.truncated,
                    }
    out: dict[str, Any] = {"scenario": sc.name, "mode": mode, "pairs": pairs, "runs": runs, **recorded}
    for key in ("run_s", "up_s"):
        a = statistics.median(x[key] for x in runs["without"])
        b = statistics.median(x[key] for x in runs["with"])
        out[key] = {"without": a, "with": b, "cost": b / a - 1.0}
    console.print(render_record_table(out))
    return out


def render_record_table(r: dict[str, Any]) -> Table:
    t = Table(title=f"Recording cost: {r['scenario']}, up --mode {r['mode']}, {r['pairs']} alternated pairs")
    for c in (
        "time (median)",
        "without --record [s]",
        "with --record [s]",
        "cost",
        "every run without / with [s]",
    ):
        t.add_column(c, justify="right" if c != "time (median)" else "left")
    for key, label in (
        ("run_s", "the run (world's wall time)"),
        ("up_s", "the whole up (start-up, shut-down)"),
    ):
        m = r[key]
        every = " / ".join(", ".join(f"{x[key]:.2f}" for x in r["runs"][how]) for how in ("without", "with"))
        t.add_row(label, f"{m['without']:.2f}", f"{m['with']:.2f}", f"{m['cost']:+.1%}", every)
    if "wire_messages" in r:
        t.caption = (
            f"recording: {r['wire_messages']} wire + {r['derived_messages']} derived messages, "
            f"{r['file_mib']:.1f} MiB"
        )
    return t
