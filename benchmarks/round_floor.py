"""The transport's floor under a lockstep round: the default run's message pattern between seven processes
(a router, a world, five herders) over the runtime's own `ZenohBus` (peer mode, loopback, the callback → inbox
→ woken thread path), with payloads of the real messages' sizes and nothing else — no decoding, no checks, no
estimator, no IC. Each process only reads a payload's round number and answers when its round is complete.

The rounds per second it reaches, times the 0.1 simulated s of a round, bound the real-time factor of any
runtime on this transport, machine and pattern, and the CPU of the world and the herders per round (the router only relays discovery: the peers talk
directly) is what the messages alone cost. Two patterns, alternated run by run (``--repeat``):

- ``split`` (today's wire): the world publishes the tick and five measurements; each herder, with both, its
  information pair; with the four others' pairs, its command and its status; the world, with the five
  commands and statuses, the next tick;
- ``merged``: the same round with the measurements inside the tick and the status inside the command (a
  change of the wire contract: ten fewer deliveries and five fewer publications a round; the merged messages'
  bytes are the parts' less ≈ 60 B of envelope each).

From the floor it also prints the ceiling of "lockstep `up`, reference core over compiled core", given the
cores' own CPU per round (``--ref-ms``, ``--fast-ms``: `cic-swarm sim` CPU per simulated second of each core,
divided by 10; the defaults are session 13's 171 and 37 ms per simulated second): with both cores busy the
round takes ≈ (core + floor CPU) / 2 cores, so the ratio is at most (ref + floor)/(fast + floor).

    python benchmarks/round_floor.py --rounds 3000 --repeat 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import subprocess
import sys
import time

import numpy as np

from cic_swarm.core.kalman import InfoPair
from cic_swarm.transport import messages as m
from cic_swarm.transport.bus import EventInbox
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

N = 5
P = "bench/floor"
HEAD = struct.Struct("<q")
ENVELOPE = 60
"""Bytes of a message's envelope (version, type, run id, keys) that a merged message carries once, not twice."""


def sizes() -> dict[str, int]:
    """Bytes of each message of a default round, from real encoded messages (d = 20)."""
    rng, run, d = np.random.default_rng(0), "run-00000000", 20
    a = rng.normal(size=(d, d))
    pair = InfoPair(
        rng.normal(size=d), np.diag(rng.uniform(0, 1, d)), rng.normal(size=d), a @ a.T + d * np.eye(d)
    )
    x = rng.normal(size=(5, 2))
    msgs = {
        "tick": m.Tick(run=run, k=30, t=0.3, x=x, u=x, x_ref=x, xdot_ref=x),
        "meas": m.Measurement(
            run=run, k=30, herder=1, indices=np.arange(6), z=rng.normal(size=(6, 2)), R=0.07
        ),
        "info": m.Info(run=run, round=3, herder=1, k=30, position=np.array([1.0, 2.0]), pair=pair),
        "cmd": m.Command(run=run, k=30, herder=1, udot=np.array([0.1, 0.2]), plan=rng.normal(size=(9, 2))),
        "status": m.HerderStatus(
            run=run,
            k=30,
            herder=1,
            x_hat=x,
            u_hat=x,
            trace_P=0.1,
            lam=np.full(5, 0.2),
            neighbours=[0, 1, 2, 3, 4],
            gap=1e-9,
            solve_ms=0.3,
            rejected=0,
            nees=12.0,
        ),
    }
    return {name: len(msg.encode()) for name, msg in msgs.items()}


def _payload(k: int, size: int) -> bytes:
    return HEAD.pack(k) + bytes(max(0, size - HEAD.size))


def _round(payload: bytes) -> int:
    return int(HEAD.unpack_from(payload)[0])


def world(endpoint: str, pattern: str, rounds: int, warm: int) -> None:
    sz = sizes()
    with ZenohBus(BusConfig(connect=(endpoint,))) as bus:
        inbox = EventInbox()
        bus.subscribe(f"{P}/h/*/cmd", sink=inbox.channel("cmd"))
        if pattern == "split":
            bus.subscribe(f"{P}/h/*/status", sink=inbox.channel("status"))
        wanted = N * (2 if pattern == "split" else 1)
        print("ready", flush=True)
        sys.stdin.readline()  # (every herder is up)
        time.sleep(1.0)
        t0 = c0 = 0.0
        for k in range(rounds):
            if k == warm:
                t0, c0 = time.perf_counter(), time.process_time()
            if pattern == "split":
                bus.publish(f"{P}/tick", _payload(k, sz["tick"]))
                for i in range(N):
                    bus.publish(f"{P}/h/{i}/meas", _payload(k, sz["meas"]))
            else:
                bus.publish(f"{P}/tick", _payload(k, sz["tick"] + N * (sz["meas"] - ENVELOPE)))
            got = 0
            while got < wanted:
                ev = inbox.next(10.0)
                if ev is None:
                    raise SystemExit(f"world: round {k} timed out")
                got += _round(ev[1][1]) == k
        print(f"done {time.perf_counter() - t0:.6f} {time.process_time() - c0:.6f}", flush=True)


def herder(endpoint: str, pattern: str, i: int, rounds: int, warm: int) -> None:
    sz = sizes()
    with ZenohBus(BusConfig(connect=(endpoint,))) as bus:
        inbox = EventInbox()
        bus.subscribe(f"{P}/tick", sink=inbox.channel("tick"))
        if pattern == "split":
            bus.subscribe(f"{P}/h/{i}/meas", sink=inbox.channel("meas"))
        bus.subscribe(f"{P}/h/*/info", sink=inbox.channel("info"))
        print("ready", flush=True)
        need_world = 2 if pattern == "split" else 1
        cmd_bytes = sz["cmd"] + (0 if pattern == "split" else sz["status"] - ENVELOPE)
        world_msgs: dict[int, int] = {}
        pairs: dict[int, int] = {}
        c0, k, sent = 0.0, 0, -1  # sent: the last round whose pair is out
        while k < rounds:
            ev = inbox.next(30.0)
            if ev is None:
                raise SystemExit(f"herder {i}: round {k} timed out")
            ch, (key, payload) = ev
            if ch.tag == "info" and key == f"{P}/h/{i}/info":
                continue  # its own echo
            r = _round(payload)
            book = pairs if ch.tag == "info" else world_msgs
            book[r] = book.get(r, 0) + 1
            while k < rounds:
                if sent < k and world_msgs.get(k, 0) == need_world:
                    if k == warm:
                        c0 = time.process_time()
                    bus.publish(f"{P}/h/{i}/info", _payload(k, sz["info"]))
                    sent = k
                if sent == k and pairs.get(k, 0) == N - 1:
                    bus.publish(f"{P}/h/{i}/cmd", _payload(k, cmd_bytes))
                    if pattern == "split":
                        bus.publish(f"{P}/h/{i}/status", _payload(k, sz["status"]))
                    world_msgs.pop(k, None)
                    pairs.pop(k, None)
                    k += 1
                    continue
                break
        print(f"done {time.process_time() - c0:.6f}", flush=True)


def router(endpoint: str) -> None:
    with ZenohBus(BusConfig(mode="router", listen=(endpoint,))):
        print("ready", flush=True)
        sys.stdin.readline()


def _child(*args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, __file__, "--role", *args]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _ready(p: subprocess.Popen[str], what: str) -> None:
    assert p.stdout is not None
    if not p.stdout.readline().startswith("ready"):
        raise RuntimeError(f"{what} did not come up")


def run(pattern: str, rounds: int, warm: int) -> tuple[float, float]:
    """Rounds per second and CPU of the world and the herders per round (ms) of one run."""
    endpoint = loopback_endpoint()
    procs = [_child("router", endpoint)]
    try:
        _ready(procs[0], "the router")
        herders = [_child("herder", endpoint, pattern, str(i), str(rounds), str(warm)) for i in range(N)]
        procs += herders
        w = _child("world", endpoint, pattern, str(rounds), str(warm))
        procs.append(w)
        for p in [*herders, w]:
            _ready(p, "a process")
        assert w.stdin is not None and w.stdout is not None
        w.stdin.write("go\n")
        w.stdin.flush()
        _, wall, cpu_w = w.stdout.readline().split()
        cpu = float(cpu_w)
        for h in herders:
            assert h.stdout is not None
            cpu += float(h.stdout.readline().split()[1])
        n = rounds - warm
        return n / float(wall), cpu / n * 1e3
    finally:
        for p in procs:
            if p.poll() is None and p.stdin is not None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--role":
        role, *rest = sys.argv[2:]
        if role == "router":
            router(rest[0])
        elif role == "world":
            world(rest[0], rest[1], int(rest[2]), int(rest[3]))
        else:
            herder(rest[0], rest[1], int(rest[2]), int(rest[3]), int(rest[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ref-ms", type=float, default=17.1, help="reference core's CPU per round, ms")
    ap.add_argument("--fast-ms", type=float, default=3.7, help="compiled core's CPU per round, ms")
    args = ap.parse_args()
    warm = max(1, args.rounds // 10)
    print(f"load average {os.getloadavg()[0]:.2f}; message bytes {sizes()}")
    out: dict[str, list[tuple[float, float]]] = {"split": [], "merged": []}
    for _ in range(args.repeat):
        for pattern in out:
            rate, cpu = run(pattern, args.rounds, warm)
            out[pattern].append((rate, cpu))
            print(
                f"{pattern:>6}: {rate:7.1f} rounds/s (≤ {rate / 10:5.1f}× real time), {cpu:5.2f} ms CPU a round"
            )
    for pattern, rows in out.items():
        rate = statistics.median(r for r, _ in rows)
        cpu = statistics.median(c for _, c in rows)
        ceiling = (args.ref_ms + cpu) / (args.fast_ms + cpu)
        print(
            f"median {pattern:>6}: {rate:7.1f} rounds/s, {cpu:5.2f} ms CPU a round; "
            f"reference/compiled ceiling on this floor {ceiling:4.2f}×"
        )
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
