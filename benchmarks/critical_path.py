"""The lockstep round's cost, process by process, for each core: what `up` can gain from a faster core.

One lockstep virtual run of a scenario (`cic_swarm.sim.build_swarm`) with every message **encoded and
decoded** as over Zenoh, in this one process, with each process's work — its endpoint's `accept` (decode,
checks) and its `handle` — timed by `time.thread_time` and charged to the round it falls in. Per round it
reports:

- **all**: the CPU of the whole team (world + herders) — on a machine with fewer cores than processes, `up`
  is CPU-bound and its round takes at least all / cores (plus what Zenoh, the kernel and the wake-ups add);
- **accept**: of *all*, the endpoints' share: decoding and checking the messages received;
- **path**: world + the slowest herder — a lower bound of the round with a core per process and no network
  latency (the world cannot tick before the commands are in, no herder can fuse before the tick).

Both for each `[core] backend`, alternated (`--repeat` rounds of all of them), and the ratio of the medians
reference / fast of each figure: what a faster core can give lockstep `up` on each kind of machine, before the
transport's own cost.

    OPENBLAS_NUM_THREADS=1 python benchmarks/critical_path.py --duration 60 --repeat 3
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import build_swarm


def _timed(fn: Callable[..., Any], charge: Callable[[float], None]) -> Callable[..., Any]:
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            charge(time.thread_time() - t0)

    return timed


def measure(scenario: str, core: str, duration_s: float) -> dict[str, float]:
    """One encoded lockstep virtual run with ``core``: the medians over its rounds, ms (see the module)."""
    sets = [f'core.backend="{core}"', f"duration_s={duration_s}", f"checkpoints_s=[{duration_s}]"]
    sc = load_scenario(scenario, overrides=sets)
    if sc.estimation is None:
        raise SystemExit(f"{scenario} has no [estimation]: no communication rounds to measure")
    swarm = build_swarm(sc, objects=False)
    world = swarm.world
    every = world.plant.round_every
    cpu: defaultdict[tuple[str, int], float] = defaultdict(float)

    def charge_to(name: str, accepting: bool) -> Callable[[float], None]:
        def charge(dt: float) -> None:
            r = world.plant.k // every
            cpu[(name, r)] += dt
            if accepting:
                cpu[("accept", r)] += dt

        return charge

    actors = [("world", world, world.ep)] + [(f"h{a.i}", a, a.ep) for a in swarm.agents]
    for name, process, endpoint in actors:  # instance attributes: what the run calls from now on
        process.handle = _timed(process.handle, charge_to(name, False))  # type: ignore[method-assign]
        endpoint.accept = _timed(endpoint.accept, charge_to(name, True))  # type: ignore[method-assign]
    swarm.run()
    rounds = sorted({r for _, r in cpu})[2:-1]
    accept = np.array([cpu[("accept", r)] for r in rounds])  # the first rounds warm up; the last is partial
    w = np.array([cpu[("world", r)] for r in rounds])
    h = np.array([[cpu[(f"h{a.i}", r)] for a in swarm.agents] for r in rounds])
    return {
        "rounds": float(len(rounds)),
        "all": float(np.median(w + h.sum(axis=1))) * 1e3,
        "accept": float(np.median(accept)) * 1e3,
        "world": float(np.median(w)) * 1e3,
        "herder": float(np.median(h)) * 1e3,
        "path": float(np.median(w + h.max(axis=1))) * 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-cic-5x5-inverse")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each core, alternated")
    ap.add_argument("--cores", default="fast,reference")
    args = ap.parse_args()
    cores = args.cores.split(",")
    measure(args.scenario, cores[0], 1.0)  # imports, numba's cache
    runs: dict[str, list[dict[str, float]]] = {c: [] for c in cores}
    for r in range(args.repeat):
        for core in cores:
            m = measure(args.scenario, core, args.duration)
            runs[core].append(m)
            print(
                f"run {r + 1} {core:>9}: {m['rounds']:.0f} rounds, ms per round: all {m['all']:.2f}, "
                f"of which accept {m['accept']:.2f}; world {m['world']:.2f}, herder {m['herder']:.2f}, path {m['path']:.2f}",
                flush=True,
            )
    med = {c: {k: statistics.median(m[k] for m in runs[c]) for k in ("all", "path")} for c in cores}
    for core in cores:
        print(f"median {core:>9}: all {med[core]['all']:.2f} ms, path {med[core]['path']:.2f} ms")
    if {"fast", "reference"} <= set(cores):
        for k in ("all", "path"):
            print(f"reference / fast, {k}: {med['reference'][k] / med['fast'][k]:.2f}x")


if __name__ == "__main__":
    main()
