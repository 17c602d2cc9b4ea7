"""Golden payloads of wire format v1: one ``<case>.msgpack`` per message built by :func:`cases`.

The payloads were written once by the encoder of record before the declarative rewrite of
``cic_swarm/transport/messages.py``; ``tests/unit/test_messages.py`` checks that each still decodes to the
message :func:`cases` builds and re-encodes to the identical bytes. Every value is exact in float64 on any
platform (small dyadic rationals, integer matrix products, and literal special values), so the messages do
not depend on a random generator or a libm.

Run ``python tests/data/wire_v1/generate.py --write`` to (re)write missing files only; never overwrite a
golden file to make a test pass.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from cic_swarm.core.kalman import InfoPair
from cic_swarm.transport import messages as wire

HERE = Path(__file__).resolve().parent
RUN = "golden-run_1"


def _grid(rows: int, cols: int, step: int = 7, mod: int = 11, scale: float = 0.25) -> np.ndarray[Any, Any]:
    """A deterministic (rows, cols) array of small multiples of ``scale`` (exact in float64)."""
    flat = (np.arange(rows * cols) * step) % mod - mod // 2
    return flat.reshape(rows, cols).astype(np.float64) * scale


def _spd(d: int) -> np.ndarray[Any, Any]:
    a = _grid(d, d)
    return a @ a.T + d * np.eye(d)


def _psd(d: int, rank: int) -> np.ndarray[Any, Any]:
    h = _grid(rank, d, step=5, mod=7, scale=0.5)
    return h.T @ h


def _info(m: int, n: int, *, measured: bool) -> wire.Message:
    d = 2 * (m + n)
    return _make_info(
        round=3 if measured else 0,
        herder=n - 1,
        k=30 if measured else 0,
        position=np.array([1.25, -0.5]),
        c=_grid(1, d, step=3).ravel() if measured else np.zeros(d),
        C=_psd(d, 3) if measured else np.zeros((d, d)),
        s=_grid(1, d, step=5, scale=0.125).ravel(),
        S=_spd(d),
    )


def _make_info(c: Any, C: Any, s: Any, S: Any, **fields: Any) -> wire.Message:
    return wire.Info(RUN, pair=InfoPair(c, C, s, S), **fields)


def cases() -> dict[str, wire.Message]:
    """Name -> message: every type, with the edge cases of each."""
    special = np.array([[-0.0, 5e-324], [1.7976931348623157e308, -2.5e-300], [0.1, -1e9]])
    return {
        "tick": wire.Tick(
            RUN,
            k=7,
            t=0.07,
            x=_grid(3, 2),
            u=_grid(2, 2, step=3),
            x_ref=_grid(3, 2, 5),
            xdot_ref=_grid(3, 2, 2),
        ),
        "tick_special_values": wire.Tick(
            RUN, k=2**53 - 1, t=1e9, x=special, u=special[:1], x_ref=-special, xdot_ref=special[::-1]
        ),
        "tick_1x1": wire.Tick(
            RUN,
            k=0,
            t=0.0,
            x=np.zeros((1, 2)),
            u=np.ones((1, 2)),
            x_ref=np.zeros((1, 2)),
            xdot_ref=np.zeros((1, 2)),
        ),
        "meas": wire.Measurement(
            RUN, k=10, herder=1, indices=np.array([4, 0, 2]), z=_grid(3, 2, 3, 13, 0.5), R=0.07
        ),
        "meas_empty": wire.Measurement(
            RUN, k=10, herder=0, indices=np.zeros(0, dtype=np.int64), z=np.zeros((0, 2)), R=1
        ),
        "info": _info(3, 2, measured=True),
        "info_nothing_measured": _info(3, 2, measured=False),
        "info_d4": _info(1, 1, measured=True),
        "info_d20": _info(5, 5, measured=True),
        "subinfo": wire.SubInfo(  # added in v1 with local estimation (a new type; the others unchanged)
            RUN,
            round=3,
            herder=1,
            to=0,
            k=30,
            position=np.array([1.25, -0.5]),
            ids=np.array([0, 2, 4]),
            pair=InfoPair(_grid(1, 6, step=3).ravel(), _psd(6, 3), _grid(1, 6, step=5).ravel(), _spd(6)),
        ),
        "cmd": wire.Command(RUN, k=3, herder=1, udot=np.array([0.1, -0.2])),
        "cmd_plan": wire.Command(RUN, k=40, herder=0, udot=np.array([0.5, -0.0]), plan=_grid(9, 2)),
        "cmd_plan_1": wire.Command(RUN, k=41, herder=1, udot=np.zeros(2), plan=np.array([[1.5, 2.5]])),
        "herder_status": wire.HerderStatus(
            RUN,
            k=30,
            herder=1,
            x_hat=_grid(3, 2),
            u_hat=_grid(2, 2, 3),
            trace_P=1.5,
            lam=np.array([0.25, 0.75]),
            neighbours=[1, 0],
            gap=-1e-9,
            solve_ms=0.8,
            rejected=2,
            nees=3.7,
            missed_rounds=1,
            gossip_age_ms=12.5,
            host="node-a.local",
        ),
        "herder_status_nees_none": wire.HerderStatus(
            RUN,
            k=0,
            herder=0,
            x_hat=np.zeros((3, 2)),
            u_hat=np.zeros((2, 2)),
            trace_P=0,
            lam=np.zeros(0),
            neighbours=[],
            gap=0.0,
            solve_ms=0.0,
            rejected=0,
        ),
        "world_status": wire.WorldStatus(
            RUN,
            k=100,
            t=1.0,
            state="running",
            detail={"error_max_m": 0.3, "note": "ok ✓", "settle": None, "count": 3},
        ),
        "world_status_empty": wire.WorldStatus(RUN, k=0, t=0.0, state="waiting"),
        "world_status_done": wire.WorldStatus(
            RUN, k=5000, t=50.0, state="done", detail={"verdict": "success"}
        ),
        "world_status_failed": wire.WorldStatus(
            RUN, k=1, t=0.01, state="failed", detail={"error": "x" * 1024}
        ),
        "start_lockstep": wire.Start(RUN, mode="lockstep", t0=1_700_000_000.5, herders=[0, 1]),
        "start_realtime": wire.Start(RUN, mode="realtime", t0=0, herders=[4, 2, 0]),
        "roster": wire.Roster(RUN, k=120, live=[0, 2, 4]),  # added in v1 after the rewrite (roster changes)
        "stop": wire.Stop(RUN, reason="done: success"),
        "stop_empty": wire.Stop(RUN, reason=""),
        "scenario": wire.ScenarioDoc(RUN, toml='name = "x"\nseed = 0\n\n[herders]\ncount = 2 # é\n'),
    }


def main(argv: list[str]) -> int:
    if argv != ["--write"]:
        print(__doc__)
        return 2
    for name, msg in cases().items():
        path = HERE / f"{name}.msgpack"
        if path.exists():
            print(f"keep  {path.name}")
            continue
        path.write_bytes(msg.encode())
        print(f"wrote {path.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
