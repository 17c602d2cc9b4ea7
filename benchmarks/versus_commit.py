"""This checkout's lockstep `up` against an earlier commit's, on the same machine, the two alternated.

Checks the commit out into a temporary git worktree, then runs ``python -m cic_swarm.cli up -q --mode lockstep``
(with the extra arguments given) from each tree in turn — ABBA, so that each pair sees the same machine — with
that tree first on ``PYTHONPATH`` (the supervisor puts its own tree first for its children too). Prints each
run's real-time factor, the pairs' ratios (this tree over the commit) and their median, and checks that both
trees end with the same final error. The worktree is removed afterwards.

    python benchmarks/versus_commit.py 04fbb8a --repeat 3 -- --set duration_s=30

(04fbb8a is `main` just before issue 13's compiled core: "the CIC default's current real-time factor" when that
issue was filed. The earlier tree uses the packages installed here.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def _up(tree: Path, out: Path, extra: list[str]) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "cic_swarm.cli", "up", "-q", "--mode", "lockstep", "-o", str(out), *extra]
    done = subprocess.run(cmd, env=env, cwd=tree, timeout=1800, capture_output=True, text=True)
    if not (out / "summary.json").exists():  # (a run that fails its verdict still writes one: it counts)
        raise SystemExit(
            f"`up` from {tree} wrote no summary (exit {done.returncode}):\n{done.stderr[-2000:]}"
        )
    s = json.loads((out / "summary.json").read_text())
    return {"rtf": s["real_time_factor"], "error": s["final_error_max_m"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("commit", help="the earlier commit (any git revision)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each tree (default 3)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)  # after --: the arguments for `up`
    args = ap.parse_args(argv[:cut])
    args.extra = argv[cut + 1 :]
    with tempfile.TemporaryDirectory(prefix="cic-versus-") as tmp:
        old = Path(tmp) / "tree"
        subprocess.run(
            ["git", "-C", str(HERE), "worktree", "add", "--detach", str(old), args.commit], check=True
        )
        try:
            trees = {"this": HERE, args.commit: old}
            runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
            for r in range(args.repeat):
                for name in list(trees) if r % 2 == 0 else list(trees)[::-1]:
                    got = _up(trees[name], Path(tmp) / f"{name}-{r}", args.extra)
                    runs[name].append(got)
                    print(f"run {r + 1}: {name:>12}  ×{got['rtf']:.1f} real time", flush=True)
        finally:
            subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(old)], check=False)
    this, before = runs["this"], runs[args.commit]
    ratios = [a["rtf"] / b["rtf"] for a, b in zip(this, before, strict=True)]
    each = ", ".join(f"{x:.2f}" for x in ratios)
    print(
        f"lockstep real-time factor, this tree / {args.commit}: median {statistics.median(ratios):.2f}× ({each})"
    )
    errors = {round(x["error"], 9) for x in this + before}
    print(
        f"final error of every run: {sorted(errors)} m"
        + ("" if len(errors) == 1 else "  (the trees differ!)")
    )
    return 0 if len(errors) == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
