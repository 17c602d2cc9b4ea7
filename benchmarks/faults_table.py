"""The README's fault table: how CIC (paper-cic-5x5-inverse) degrades with gossip loss, latency, a partition,
a killed herder and a restart — seeds 0–7, each row one `cic-swarm sim` command per seed.

    python benchmarks/faults_table.py [--seeds 8] [--out runs/faults-table.json]

Loss, partitions, kills and restarts run the reference (lockstep) protocol: the numbers are those of
`cic-swarm up --mode lockstep` with the same scenario. Latency changes nothing in lockstep (every wait is
waited out), so its rows run the realtime protocol on the virtual clock (`sim --protocol realtime`): the
pairs arrive late against the realtime fusion deadline, deterministically (computing takes no time there).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim

SCENARIO = "paper-cic-5x5-inverse"
PARTITION = [
    "faults=[{kind='partition', at_s=10.0, duration_s=3.0, groups=[[0, 1], [2, 3, 4]]}]",
]
KILL = ["faults=[{kind='kill', herder=2, at_s=5.0}]"]
RESTART = ["faults=[{kind='kill', herder=2, at_s=5.0}, {kind='restart', herder=2, at_s=8.0}]"]

ROWS: list[tuple[str, str, list[str]]] = [
    ("clean", "lockstep", []),
    ("drop 0.1", "lockstep", ["network.drop=0.1"]),
    ("drop 0.2", "lockstep", ["network.drop=0.2"]),
    ("drop 0.4", "lockstep", ["network.drop=0.4"]),
    ("3 s partition {0,1} | {2,3,4} at 10 s", "lockstep", PARTITION),
    ("kill herder 2 at 5 s", "lockstep", KILL),
    ("kill herder 2 at 5 s, restart at 8 s", "lockstep", RESTART),
    ("latency 0 ms", "realtime", []),
    ("latency 20 ± 5 ms", "realtime", ["network.latency_ms=20", "network.jitter_ms=5"]),
    ("latency 50 ± 5 ms", "realtime", ["network.latency_ms=50", "network.jitter_ms=5"]),
    ("latency 100 ± 5 ms", "realtime", ["network.latency_ms=100", "network.jitter_ms=5"]),
]


def command(protocol: str, sets: list[str]) -> str:
    opts = " ".join(f'--set "{s}"' for s in sets)
    proto = "" if protocol == "lockstep" else " --protocol realtime"
    return f"cic-swarm sim {SCENARIO}{proto} {opts} --seed S".replace("  ", " ")


def run_row(protocol: str, sets: list[str], seeds: int) -> dict[str, Any]:
    runs = []
    for seed in range(seeds):
        sc = load_scenario(SCENARIO, seed=seed, overrides=sets)
        s = run_sim(sc, protocol=protocol).summary
        est = s["estimation"]
        back = [r["rounds"] for r in est.get("reconverge_rounds", [])]
        runs.append(
            {
                "seed": seed,
                "success": bool(s["success"]),
                "final_error_max_m": s["final_error_max_m"],
                "rmse_steady_m": est["rmse_evaders_steady_mean_m"],
                "anees": est["nees_mean"],
                "reconverge_rounds": back,
                "rounds_without_every_neighbour": s["faults"]["rounds_without_every_neighbour"],
            }
        )
        print(".", end="", file=sys.stderr, flush=True)
    backs = [b for r in runs for b in r["reconverge_rounds"]]
    return {
        "success": sum(r["success"] for r in runs),
        "final_error_max_m_median": statistics.median(r["final_error_max_m"] for r in runs),
        "rmse_steady_m_median": statistics.median(r["rmse_steady_m"] for r in runs),
        "anees_median": statistics.median(r["anees"] for r in runs),
        "reconverge_rounds_max": (None if any(b is None for b in backs) else max(backs)) if backs else None,
        "runs": runs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("runs/faults-table.json"))
    ap.add_argument("--table", type=Path, help="only print the table of a JSON file this script wrote")
    args = ap.parse_args()
    if args.table is not None:
        saved = json.loads(args.table.read_text(encoding="utf-8"))
        print_table(saved, len(saved[0]["runs"]))
        return
    table = []
    for name, protocol, sets in ROWS:
        print(f"{name} ({protocol}) ", end="", file=sys.stderr, flush=True)
        row = {"row": name, "protocol": protocol, "command": command(protocol, sets)}
        row |= run_row(protocol, sets, args.seeds)
        print(file=sys.stderr)
        table.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(table, indent=2) + "\n", encoding="utf-8")
    print_table(table, args.seeds)


def print_table(table: list[dict[str, Any]], n: int) -> None:
    print(
        f"| row | protocol | herding success (of {n}) | median final max error | steady evader RMSE | ANEES | rounds to re-converge |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in table:
        back = r["reconverge_rounds_max"]
        name = r["row"].replace("|", "\\|")
        print(
            f"| {name} | {r['protocol']} | {r['success']} | {r['final_error_max_m_median']:.3f} m"
            f" | {r['rmse_steady_m_median']:.3f} m | {r['anees_median']:.1f} | {'—' if back is None else back} |"
        )


if __name__ == "__main__":
    main()
