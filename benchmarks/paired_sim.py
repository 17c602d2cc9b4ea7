"""``sim`` of one scenario with two code trees, measured side by side: alone one after the other, and both at
once (one process per core), so that both see the same machine.

On the 2-core machines we use, the speed of one process drifts by up to 2x within minutes; a comparison made
alternately then says more about the moment than the code. Running the two trees at the same time, on the two
cores, gives both the same conditions (and the same neighbour). This prints both ways, round by round.

    git worktree add ../prev bdf692c          # the code to compare against (here: before the seams)
    python benchmarks/paired_sim.py ../prev . --scenario paper-5x5-inverse --rounds 4

Each measurement is a fresh process that imports the tree (``PYTHONPATH``), runs the scenario once to warm up
(imports, numba's cache), then five times: the least CPU time of the five (``time.process_time``; the run is
single-threaded, so CPU time is its wall time without the waits for the CPU).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

CODE = """
import pathlib, time
import cic_swarm
if not pathlib.Path(cic_swarm.__file__).resolve().is_relative_to({tree!r}):
    raise SystemExit(f"imported {{cic_swarm.__file__}}, not the tree {tree!r}")
from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
sc = load_scenario({scenario!r})
run_sim(sc)
best = min(
    (lambda t0: (run_sim(sc), time.process_time() - t0)[1])(time.process_time()) for _ in range({repeat})
)
print(best, sc.duration_s)
"""


def _start(tree: Path, scenario: str, repeat: int) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
    code = CODE.format(scenario=scenario, repeat=repeat, tree=str(tree.resolve()))
    # -P: no working directory in front of PYTHONPATH (run from inside a checkout, `python -c` would import
    # that checkout's cic_swarm for both trees — the first version of this script measured one tree twice so)
    cmd = [sys.executable, "-P", "-c", code]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)


def _read(p: subprocess.Popen[str]) -> tuple[float, float]:
    out, _ = p.communicate(timeout=900)
    if p.returncode != 0:
        raise SystemExit(f"a measurement failed (exit {p.returncode})")
    cpu, duration = out.split()[-2:]
    return float(cpu), float(duration)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="the code tree to compare against (a checkout's root)")
    ap.add_argument("b", type=Path, help="the code tree measured (a checkout's root)")
    ap.add_argument("--scenario", default="paper-5x5-inverse")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5, help="runs per measurement (the least CPU time counts)")
    args = ap.parse_args()
    for tree in (args.a, args.b):
        if not (tree / "cic_swarm" / "sim.py").is_file():
            raise SystemExit(f"{tree} is not a cic_swarm checkout (no cic_swarm/sim.py)")
    print(
        f"sim {args.scenario}: least CPU of {args.repeat} runs [ms] (real-time factor); load "
        f"{os.getloadavg()[0]:.2f}"
    )
    for r in range(1, args.rounds + 1):
        alone = [_read(_start(t, args.scenario, args.repeat)) for t in (args.a, args.b)]
        both = [_read(p) for p in [_start(t, args.scenario, args.repeat) for t in (args.a, args.b)]]
        for how, (a, b) in (("alone, one after the other", alone), ("at once, one per core", both)):
            print(
                f"round {r}, {how}: a {a[0] * 1e3:.0f} ({a[1] / a[0]:.0f}x), b {b[0] * 1e3:.0f} "
                f"({b[1] / b[0]:.0f}x), b/a {b[0] / a[0]:.2f}"
            )
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
