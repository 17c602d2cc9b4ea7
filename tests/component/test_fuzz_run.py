"""Fuzz during a run: thousands of malformed messages on every key the processes subscribe to.

Nothing crashes, every bad message is rejected (counted), and the result equals the clean run's.
"""

from __future__ import annotations

import threading

import msgpack
import numpy as np

from cic_swarm.core.kalman import InfoPair
from cic_swarm.errors import DecodeError
from cic_swarm.scenario import loads_scenario
from cic_swarm.transport.bus import InMemoryNetwork
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Command, Info, Limits, Measurement, Start, Stop, Tick, decode
from tests.component.test_lockstep_memory import assert_same_numbers, run_distributed, short


def malformed(run: str, M: int, N: int, rng: np.random.Generator) -> list[bytes]:
    """Bad payloads of every kind: garbage, wrong version/run/type, wrong shapes, NaN, bad ids, oversize."""
    d = 2 * (M + N)
    good = {
        "tick": Tick(
            run=run,
            k=0,
            t=0.0,
            x=np.zeros((M, 2)),
            u=np.zeros((N, 2)),
            x_ref=np.zeros((M, 2)),
            xdot_ref=np.zeros((M, 2)),
        ).encode(),
        "meas": Measurement(
            run=run, k=0, herder=0, indices=np.array([0]), z=np.zeros((1, 2)), R=0.07
        ).encode(),
        "info": Info(
            run=run,
            round=0,
            herder=0,
            k=0,
            position=np.zeros(2),
            pair=InfoPair(c=np.zeros(d), C=np.eye(d), s=np.zeros(d), S=np.eye(d)),
        ).encode(),
        "cmd": Command(run=run, k=0, herder=0, udot=np.zeros(2)).encode(),
        "start": Start(run=run, mode="lockstep", t0=0.0, herders=[0]).encode(),
        "stop": Stop(run=run, reason="x").encode(),
    }
    out: list[bytes] = [
        b"",
        b"\x00",
        b"\xff" * 7,
        b"not msgpack at all",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": 1}),
        b"\x00" * (5 * 1024 * 1024),
    ]
    for name, payload in good.items():
        m = msgpack.unpackb(payload, raw=False)
        variants = [{**m, "v": 2}, {**m, "run": "another-run"}, {**m, "type": "bogus"}, {**m, "extra": 1}]
        for field, value in m.items():
            if isinstance(value, dict) and "data" in value:
                bad = dict(value)
                bad["data"] = np.full(len(value["data"]) // 8, np.nan).tobytes()
                variants.append({**m, field: bad})
                cut = dict(value)
                cut["data"] = value["data"][:-8]
                variants.append({**m, field: cut})
                if "shape" in value:
                    variants.append({**m, field: {**value, "shape": [s + 1 for s in value["shape"]]}})
            if field in ("herder", "k", "round"):
                variants.append({**m, field: -1})
                variants.append({**m, field: 10_000 if field == "herder" else "zero"})
        if name == "cmd":  # a well-formed command from a herder id the scenario does not have
            variants.append({**m, "herder": N + 3})
        out += [msgpack.packb(v) for v in variants]
        out += [payload[: int(n)] for n in rng.integers(1, len(payload), size=3)]
        flipped = bytearray(payload)
        for _ in range(3):
            j = int(rng.integers(0, len(flipped)))
            flipped[j] ^= 0xFF
        out.append(bytes(flipped))
    # keep only what is malformed: a bit flip inside array data can leave a valid (if wrong) message, which is
    # an impersonation, not a malformed one
    limits = Limits(evaders=M, herders=N)

    def invalid(p: bytes) -> bool:
        try:
            decode(p, run=run, limits=limits)
        except DecodeError:
            return True
        return False

    return [p for p in out if invalid(p)]


def test_fuzzed_run_equals_clean_run() -> None:
    toml = short("paper-cic-5x5-inverse", 3.0)  # long enough for thousands of malformed messages
    sc = loads_scenario(toml, "fuzz")
    clean = run_distributed(toml, sc.N)

    keys = Keys("t1")
    targets = [keys.world_tick, keys.world_status, keys.ctl_start, keys.ctl_stop] + [
        f(i)
        for i in range(sc.N)
        for f in (keys.herder_meas, keys.herder_info, keys.herder_cmd, keys.herder_status)
    ]
    rng = np.random.default_rng(7)
    bad = malformed("t1", sc.M, sc.N, rng)
    assert len(bad) > 60
    sent = {"n": 0}
    stop = threading.Event()

    def fuzzer(net: InMemoryNetwork) -> None:
        with net.bus("fuzzer") as b:
            while not stop.is_set() and sent["n"] < 20_000:
                for key in targets:
                    b.publish(key, bad[int(rng.integers(0, len(bad)))])
                    sent["n"] += 1
                stop.wait(0.0005)

    fuzzed = run_distributed(toml, sc.N, side=fuzzer, stop=stop)
    assert sent["n"] >= 2000, sent
    assert clean["comm"]["rejected"] == 0
    assert fuzzed["comm"]["rejected"] > 1000
    assert fuzzed["comm"]["rejected_by_world"] > 0 and sum(fuzzed["comm"]["rejected_by_herders"].values()) > 0
    assert_same_numbers(clean, fuzzed, ignore=frozenset({"comm.rejected"}))
