"""One hop of the runtime's transport: a payload from one process to another over Zenoh on loopback and back.

Two processes, each with the runtime's own `ZenohBus` (peer mode, loopback, multicast scouting off): the
first publishes a payload, the second receives it from its subscription (the callback on Zenoh's thread, the
inbox, the waiting thread woken) and publishes it back; the first waits for it the same way. One hop is about
half the round trip. The lockstep round has three such hops in sequence (tick and measurements, the pairs,
the commands), which a machine with a core per process adds to `benchmarks/critical_path.py`'s bound. The
echo process also reports its CPU (all its threads: Zenoh's receive and transmit threads, the callback, the
woken main thread) per delivery and reply — what each of a lockstep round's ≈ 50 deliveries costs a process.

    python benchmarks/zenoh_hop.py --bytes 250,3900
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time

from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

PING, PONG = "bench/hop/ping", "bench/hop/pong"
STOP = b"stop"


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def echo(endpoint: str, lifetime_s: float) -> None:
    """Reply to every ping; at a ``stop`` ping, print the CPU per delivery and reply since the first ping."""
    with ZenohBus(BusConfig(listen=(endpoint,))) as bus:
        sub = bus.subscribe(PING)
        deadline = time.monotonic() + lifetime_s
        count, cpu0 = 0, 0.0
        while time.monotonic() < deadline:
            item = sub.recv(0.5)
            if item is None:
                continue
            if item[1] == STOP:
                if count:
                    cpu = (_cpu_s() - cpu0) / count
                    print(f"echo process: {cpu * 1e6:.0f} µs of CPU per delivery and reply ({count} of them)")
                return
            if count == 0:
                cpu0 = _cpu_s()
            count += 1
            bus.publish(PONG, item[1])


def round_trips(endpoint: str, size: int, count: int, *, last: bool = False) -> list[float]:
    with ZenohBus(BusConfig(connect=(endpoint,), listen=())) as bus:
        sub = bus.subscribe(PONG)
        payload, out = bytes(size), []
        deadline = time.monotonic() + 60.0
        while len(out) < count and time.monotonic() < deadline:
            t0 = time.perf_counter()
            bus.publish(PING, payload)
            if sub.recv(1.0) is not None:  # (the first ones wait for the link)
                out.append(time.perf_counter() - t0)
        if last:
            bus.publish(PING, STOP, block=True)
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
        sizes = list(map(int, args.bytes.split(",")))
        for j, size in enumerate(sizes):
            rtt = sorted(round_trips(endpoint, size, args.count, last=j == len(sizes) - 1))
            if not rtt:
                raise SystemExit("no reply within 60 s")
            p90 = rtt[int(0.9 * len(rtt))]
            print(
                f"{size} B: round trip median {statistics.median(rtt) * 1e6:.0f} µs, p90 {p90 * 1e6:.0f} µs"
            )
    finally:
        try:
            child.wait(10)  # (it prints its CPU and exits at the stop ping)
        except subprocess.TimeoutExpired:
            child.terminate()
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


if __name__ == "__main__":
    main()
