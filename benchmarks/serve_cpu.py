"""Where each process's main thread spends its CPU in a lockstep `up`, block by block: receiving (the
endpoint's `accept`: decoding and checking a sample), of that the decoding alone, reacting (the process's
`handle`), of that the compiled core's kernel calls (none with the reference core, whose numpy counts as
reacting) and the sending (`Endpoint.publish`: encode and put), and
the loop's rest (waiting, deadlines). Timed with `time.thread_time` around those calls in every process of the
run, by a `sitecustomize` module this script puts first on the children's `PYTHONPATH` (the runtime itself
carries no such timer); each process writes its figures to its log when its loop ends. Printed per round
(0.1 simulated s), by process and in all.

    python benchmarks/serve_cpu.py -- --set duration_s=60

(The timers cost ≈ 1 µs a call; a few per sample.)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROUND_S = 0.1
BLOCKS = ("main", "accept", "decode", "handle", "kernels", "publish")

_HOOK = """
import sys, time

def _install():
    import cic_swarm.core.backend as backend
    import cic_swarm.runtime.endpoint as endpoint_mod
    import cic_swarm.runtime.loop as loop

    cpu = dict.fromkeys(("accept", "decode", "handle", "kernels", "publish"), 0.0)
    now = time.thread_time

    def timed(fn, *names):
        def wrapper(*args, **kwargs):
            t0 = now()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = now() - t0
                for name in names:
                    cpu[name] += dt
        return wrapper

    backend._call = timed(backend._call, "kernels")
    endpoint_mod.decode = timed(endpoint_mod.decode, "decode")
    serve = loop.serve

    def timed_serve(process, endpoint, clock):
        endpoint.accept = timed(endpoint.accept, "accept")
        endpoint.publish = timed(endpoint.publish, "publish")
        process.handle = timed(process.handle, "handle")
        for name in cpu:  # (the kernels' warm-up before the loop is not the loop's)
            cpu[name] = 0.0
        t0 = now()
        try:
            serve(process, endpoint, clock)
        finally:
            who = type(process).__name__ + str(getattr(process, "i", ""))
            cells = " ".join(f"{k}={v:.6f}" for k, v in cpu.items())
            sys.stderr.write(f"SERVE-CPU {who} main={now() - t0:.6f} {cells}\\n")
            sys.stderr.flush()

    loop.serve = timed_serve

try:
    _install()
except Exception as exc:  # (a process without the runtime, e.g. a failed import: no figures)
    sys.stderr.write(f"SERVE-CPU hook not installed: {exc!r}\\n")
"""

_LINE = re.compile(r"SERVE-CPU (\w+) (.*)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("up_args", nargs="*", help="more arguments of `cic-swarm up` (after --)")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sitecustomize.py").write_text(_HOOK)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (tmp, env.get("PYTHONPATH", "")) if p)
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "cic_swarm.cli", "up", "-q", "--mode", "lockstep", "-o", str(out)]
        done = subprocess.run([*cmd, *args.up_args], env=env, capture_output=True, text=True, timeout=3600)
        if done.returncode != 0:
            raise SystemExit(f"`cic-swarm up` failed ({done.returncode}):\n{done.stderr[-2000:]}")
        summary = json.loads((out / "summary.json").read_text())
        rows: dict[str, dict[str, float]] = {}
        for log in sorted((out / "logs").glob("*.log")):
            for m in _LINE.finditer(log.read_text(errors="replace")):
                rows[m.group(1)] = {k: float(v) for k, v in (c.split("=") for c in m.group(2).split())}
    if not rows:
        raise SystemExit("no process reported its figures (was the hook imported?)")
    rounds = summary["sim_time_s"] / ROUND_S
    print(
        f"real time ×{summary['real_time_factor']:.1f}; {rounds:.0f} rounds; ms of main-thread CPU a round:"
    )
    print(f"{'process':>10} " + " ".join(f"{b:>8}" for b in BLOCKS) + f" {'rest':>8}")
    total = dict.fromkeys((*BLOCKS, "rest"), 0.0)
    for who, r in sorted(rows.items()):
        r["rest"] = r["main"] - r["accept"] - r["handle"]
        for b in total:
            total[b] += r[b]
        print(f"{who:>10} " + " ".join(f"{r[b] / rounds * 1e3:8.3f}" for b in (*BLOCKS, "rest")))
    print(f"{'all':>10} " + " ".join(f"{total[b] / rounds * 1e3:8.3f}" for b in (*BLOCKS, "rest")))
    glue = total["handle"] - total["kernels"] - total["publish"]
    print(
        "shares of all: "
        + ", ".join(
            f"{name} {v / total['main'] * 100:.0f} %"
            for name, v in (
                ("receiving", total["accept"]),
                ("kernels", total["kernels"]),
                ("sending", total["publish"]),
                ("reacting otherwise", glue),
                ("loop", total["rest"]),
            )
        )
    )
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
