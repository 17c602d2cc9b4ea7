"""Where the CPU of a lockstep `up` goes, thread by thread: each process's main thread, Zenoh's receive (rx)
and transmit (tx) threads and the rest, over a window in the middle of a run.

Starts `cic-swarm up -q --mode lockstep` (with the extra arguments given), waits ``--delay`` seconds, reads
`/proc/<pid>/task/*/stat` of every process of the run twice, ``--window`` seconds apart, and prints each
process's CPU in that window by thread group, then the whole run's real-time factor and, from it, the CPU of
one communication round (0.1 simulated s) by thread group over all processes.

    python benchmarks/thread_cpu.py -- --set duration_s=150
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")
ROUND_S = 0.1


def _tree(root: int) -> set[int]:
    """``root`` and its descendants (from /proc/<pid>/stat's parent ids)."""
    parent = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        parent[int(stat.parent.name)] = int(text.rsplit(")", 1)[1].split()[1])
    out, grew = {root}, True
    while grew:
        new = {p for p, pp in parent.items() if pp in out} - out
        out |= new
        grew = bool(new)
    return out


def _group(name: str) -> str:
    return name if name in ("rx", "tx") else "main" if name.startswith("python") else "other"


def _snapshot(pids: set[int]) -> dict[tuple[int, str], float]:
    """CPU seconds by (pid, thread group)."""
    out: dict[tuple[int, str], float] = defaultdict(float)
    for pid in pids:
        for stat in Path(f"/proc/{pid}/task").glob("*/stat"):
            try:
                text = stat.read_text()
            except OSError:
                continue
            name = text[text.index("(") + 1 : text.rindex(")")].rstrip("0123456789-")
            fields = text.rsplit(")", 1)[1].split()
            out[pid, _group(name)] += (int(fields[11]) + int(fields[12])) / TICK
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--delay", type=float, default=9.0, help="seconds from the start to the window")
    ap.add_argument("--window", type=float, default=5.0)
    ap.add_argument("up_args", nargs="*", help="more arguments of `cic-swarm up` (after --)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "cic_swarm.cli", "up", "-q", "--mode", "lockstep", "-o", out]
        child = subprocess.Popen([*cmd, *args.up_args], stdout=subprocess.DEVNULL)
        try:
            time.sleep(args.delay)
            pids = _tree(child.pid)
            a = _snapshot(pids)
            time.sleep(args.window)
            b = _snapshot(pids)
            child.wait(3600)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
        summary = json.loads((Path(out) / "summary.json").read_text())
    by_pid: dict[int, dict[str, float]] = defaultdict(dict)
    for (pid, group), cpu in b.items():
        by_pid[pid][group] = cpu - a.get((pid, group), 0.0)
    totals: dict[str, float] = defaultdict(float)
    for pid, groups in sorted(by_pid.items()):
        print(f"{pid:8d} " + "  ".join(f"{g} {v:5.2f} s" for g, v in sorted(groups.items())))
        for g, v in groups.items():
            totals[g] += v
    rounds = args.window * summary["real_time_factor"] / ROUND_S
    print(
        f"all processes, {args.window:g} s: {sum(totals.values()):.2f} CPU-s; real time ×{summary['real_time_factor']:.1f}"
    )
    print(
        f"per round (≈ {rounds:.0f} in the window): "
        + "  ".join(f"{g} {v / rounds * 1e3:.2f} ms" for g, v in sorted(totals.items()))
        + f"  all {sum(totals.values()) / rounds * 1e3:.2f} ms"
    )


if __name__ == "__main__":
    main()
