"""What one delivery costs the receiving process, by the way it is received: a 3.9 kB sample (a d = 20
information pair's size) published every 0.4 ms by this process, received by a child process over loopback,
whose CPU is read per thread group (main, Zenoh's rx and tx, the rest) from ``/proc/self/task/*/stat`` over
the last nine tenths of the samples and divided by their number.

Variants (``--variant``, repeatable; default all):

- ``bus``: the runtime's path — ``ZenohBus.subscribe`` into an ``EventInbox`` channel, drained by the main
  thread with ``EventInbox.next`` (a Python callback on Zenoh's thread, the inbox, the woken main thread);
- ``noop``: a Python callback that does nothing (what Zenoh plus pyo3's call into Python cost);
- ``copy``: a Python callback that reads the key and copies the payload (``ZenohBus``'s callback without
  the inbox);
- ``fifo``: Zenoh's own FIFO channel, ``recv()`` by the main thread, key and payload read (no Python on
  Zenoh's thread — the runtime cannot use it: zenoh-python has no wait with a timeout, nor on several
  subscriptions).

    python benchmarks/zenoh_rx.py --samples 8000
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from cic_swarm.transport.bus import EventInbox
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

KEY = "bench/rx/data"
TICK = os.sysconf("SC_CLK_TCK")
VARIANTS = ("bus", "noop", "copy", "fifo")
GROUPS = ("main", "rx", "tx", "other")


def _threads() -> dict[str, float]:
    """This process's CPU seconds by thread group."""
    out = dict.fromkeys(GROUPS, 0.0)
    for stat in Path("/proc/self/task").glob("*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name = text[text.index("(") + 1 : text.rindex(")")].rstrip("0123456789-")
        group = name if name in ("rx", "tx") else "main" if name.startswith("python") else "other"
        fields = text.rsplit(")", 1)[1].split()
        out[group] += (int(fields[11]) + int(fields[12])) / TICK
    return out


def _callback_run(
    session: zenoh.Session, n: int, copy: bool
) -> tuple[dict[str, float], dict[str, float], int]:
    count = [0]
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if copy:
            str(sample.key_expr)
            sample.payload.to_bytes()
        count[0] += 1
        if count[0] >= n:
            done.set()

    with session.declare_subscriber(KEY, zenoh.handlers.Callback(on_sample, lambda: None, indirect=False)):
        print("ready", flush=True)
        while count[0] < n // 10 and not done.wait(0.01):
            pass
        t0, c0 = _threads(), count[0]
        done.wait(120.0)
        return t0, _threads(), count[0] - c0


def _fifo_run(session: zenoh.Session, n: int) -> tuple[dict[str, float], dict[str, float], int]:
    with session.declare_subscriber(KEY) as sub:
        print("ready", flush=True)
        t0, got, c0 = _threads(), 0, 0
        while got < n:
            sample = sub.recv()
            str(sample.key_expr)
            sample.payload.to_bytes()
            got += 1
            if got == n // 10:
                t0, c0 = _threads(), got
        return t0, _threads(), got - c0


def _bus_run(bus: ZenohBus, n: int) -> tuple[dict[str, float], dict[str, float], int]:
    inbox = EventInbox()
    with bus.subscribe(KEY, sink=inbox.channel("data")):
        print("ready", flush=True)
        t0, got, c0 = _threads(), 0, 0
        while got < n and inbox.next(5.0) is not None:
            got += 1
            if got == n // 10:
                t0, c0 = _threads(), got
        return t0, _threads(), got - c0


def receive(variant: str, endpoint: str, n: int) -> None:
    with ZenohBus(BusConfig(listen=(endpoint,))) as bus:
        session = bus._session  # (the raw variants: what ZenohBus adds is what they leave out)
        if variant == "bus":
            t0, t1, m = _bus_run(bus, n)
        elif variant == "fifo":
            t0, t1, m = _fifo_run(session, n)
        else:
            t0, t1, m = _callback_run(session, n, copy=variant == "copy")
    per = {g: (t1[g] - t0[g]) / max(m, 1) * 1e6 for g in GROUPS}
    cells = "  ".join(f"{g} {per[g]:5.1f}" for g in GROUPS)
    print(
        f"{variant:>5}: {cells}  all {sum(per.values()):5.1f} µs of CPU a delivery ({m} samples)", flush=True
    )


def run(variant: str, n: int) -> None:
    endpoint = loopback_endpoint()
    child = subprocess.Popen(
        [sys.executable, __file__, "--receive", variant, endpoint, str(n)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        if not child.stdout.readline().startswith("ready"):
            raise RuntimeError("the receiver did not come up")
        with ZenohBus(BusConfig(connect=(endpoint,), listen=())) as bus:
            time.sleep(1.0)  # (the subscription reaches this session)
            data = bytes(3900)
            for _ in range(n + 50):
                bus.publish(KEY, data)
                time.sleep(0.0004)
        print(child.stdout.read().strip(), flush=True)
        child.wait(30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--receive":
        receive(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", action="append", choices=VARIANTS, help="repeatable; default: all")
    ap.add_argument("--samples", type=int, default=8000)
    args = ap.parse_args()
    for variant in args.variant or VARIANTS:
        run(variant, args.samples)


if __name__ == "__main__":
    main()
