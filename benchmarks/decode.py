"""Decoding and encoding one message of each round type (d = 20 for the pair), timed with `timeit` (best of 5
repeats of 5 000). Run it on two trees to compare them, e.g. before and after the compiled fast path:

    python benchmarks/decode.py
    PYTHONPATH=<another tree> python benchmarks/decode.py
"""

from __future__ import annotations

import timeit

import numpy as np

from cic_swarm.core.kalman import InfoPair
from cic_swarm.transport import messages as m

RUN = "bench-decode"


def _examples(d: int = 20) -> list[m.Message]:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(d, d))
    pair = InfoPair(
        rng.normal(size=d), np.diag(rng.uniform(0, 1, d)), rng.normal(size=d), a @ a.T + d * np.eye(d)
    )
    x = rng.normal(size=(5, 2))
    return [
        m.Info(run=RUN, round=3, herder=1, k=30, position=np.array([1.0, 2.0]), pair=pair),
        m.Tick(run=RUN, k=30, t=0.3, x=x, u=x, x_ref=x, xdot_ref=x),
        m.Measurement(run=RUN, k=30, herder=1, indices=np.arange(6), z=rng.normal(size=(6, 2)), R=0.07),
        m.Command(run=RUN, k=30, herder=1, udot=np.array([0.1, 0.2]), plan=rng.normal(size=(9, 2))),
    ]


def _best_us(fn: object, n: int = 5000) -> float:
    return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6  # type: ignore[arg-type]


def main() -> None:
    limits = m.Limits(evaders=5, herders=5)
    for msg in _examples():
        payload, cls = msg.encode(), type(msg)
        fast = _best_us(lambda p=payload, c=cls: m.decode(p, run=RUN, expect=c, limits=limits))
        encode = _best_us(msg.encode)
        print(f"{msg.TYPE:>5}: {len(payload):5d} B  decode {fast:5.1f} µs  encode {encode:4.1f} µs")


if __name__ == "__main__":
    main()
