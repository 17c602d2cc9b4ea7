"""One hop of the runtime's transport: a payload from one process to another over Zenoh on loopback and back.

Two processes, each with the runtime's own `ZenohBus` (peer mode, loopback, multicast scouting off): the
first publishes a payload, the second receives it from its subscription (the callback on Zenoh's thread, the
inbox, the waiting thread woken) and publishes it back; the first waits for it the same way. One hop is about
half the round trip. The lockstep round has three such hops in sequence (tick and measurements, the pairs,
the commands), which a machine with a core per process adds to `benchmarks/critical_path.py`'s bound.

    python benchmarks/zenoh_hop.py --bytes 250,3900
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

PING, PONG = "bench/hop/ping", "bench/hop/pong"


def echo(endpoint: str, lifetime_s: float) -> None:
    with ZenohBus(BusConfig(listen=(endpoint,))) as bus:
        sub = bus.subscribe(PING)
        deadline = time.monotonic() + lifetime_s
        while time.monotonic() < deadline:
            item = sub.recv(0.5)
            if item is not None:
                bus.publish(PONG, item[1])


def round_trips(endpoint: str, size: int, count: int) -> list[float]:
    with ZenohBus(BusConfig(connect=(endpoint,), listen=())) as bus:
        sub = bus.subscribe(PONG)
        payload, out = bytes(size), []
        deadline = time.monotonic() + 60.0
        while len(out) < count and time.monotonic() < deadline:
            t0 = time.perf_counter()
            bus.publish(PING, payload)
            if sub.recv(1.0) is not None:  # (the first ones wait for the link)
                out.append(time.perf_counter() - t0)
        return out[count // 10 :]  # the warm-up left out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--bytes", default="250,3900", help="payload sizes (a command ≈ 250 B, a d = 20 pair ≈ 3.9 kB)"
    )
    ap.add_argument("--count", type=int, default=3000)
    ap.add_argument("--echo", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo:
        echo(args.echo, 120.0)
        return
    endpoint = loopback_endpoint()
    child = subprocess.Popen([sys.executable, __file__, "--echo", endpoint])
    try:
        for size in map(int, args.bytes.split(",")):
            rtt = sorted(round_trips(endpoint, size, args.count))
            if not rtt:
                raise SystemExit("no reply within 60 s")
            p90 = rtt[int(0.9 * len(rtt))]
            print(
                f"{size} B: round trip median {statistics.median(rtt) * 1e6:.0f} µs, p90 {p90 * 1e6:.0f} µs"
            )
    finally:
        child.terminate()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


if __name__ == "__main__":
    main()
