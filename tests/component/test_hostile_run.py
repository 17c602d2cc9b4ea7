"""A hostile peer during a run, each forgery one well-formed message (issue 10): every one is rejected by the code
— without any cryptography — and counted, and the run's numbers equal the clean run's."""

from __future__ import annotations

import threading

import numpy as np

from cic_swarm.core.kalman import InfoPair
from cic_swarm.scenario import loads_scenario
from cic_swarm.transport.bus import InMemoryNetwork
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Command, Info, Stop, Tick, decode
from tests.component.test_lockstep_memory import assert_same_numbers, run_distributed, short


def forgeries(keys: Keys, tick: Tick, M: int, N: int) -> list[tuple[str, bytes]]:
    """The attacks of the issue, as a hostile process on the network would send them at step ``tick.k``."""
    d = 2 * (M + N)
    pair = InfoPair(c=np.ones(d), C=np.eye(d), s=np.ones(d) * 50.0, S=np.eye(d) * 1e3)
    r = tick.k // 10 + 1  # the next round's pair, claiming herder 1, on herder 3's key
    return [
        (keys.herder_cmd(3), Command(run=keys.run, k=tick.k, herder=1, udot=np.array([0.4, 0.0])).encode()),
        (
            keys.herder_info(3),
            Info(run=keys.run, round=r, herder=1, k=10 * r, position=np.zeros(2), pair=pair).encode(),
        ),
        (keys.ctl_stop, Stop(run=keys.run, reason="done").encode()),
        (
            keys.world_tick,
            Tick(
                run=keys.run,
                k=2990,
                t=29.9,
                x=np.asarray(tick.x),
                u=np.asarray(tick.u),
                x_ref=np.asarray(tick.x_ref),
                xdot_ref=np.asarray(tick.xdot_ref),
            ).encode(),
        ),
    ]


def test_forged_cmd_pair_stop_and_tick_are_rejected_and_counted_and_change_nothing() -> None:
    toml = short("paper-cic-5x5-inverse", 3.0)
    sc = loads_scenario(toml, "hostile")
    clean = run_distributed(toml, sc.N)
    keys = Keys("t1")
    sent: list[str] = []
    stop = threading.Event()

    def hostile(net: InMemoryNetwork) -> None:
        with net.bus("hostile") as b, b.subscribe(keys.world_tick) as ticks:
            while not stop.is_set():
                got = ticks.recv(0.05)
                if got is None:
                    continue
                t = decode(got[1], run="t1", expect=Tick)
                if t.k >= 50:  # mid-run
                    for key, payload in forgeries(keys, t, sc.M, sc.N):
                        b.publish(key, payload)
                        sent.append(key)
                    return

    attacked = run_distributed(toml, sc.N, side=hostile, stop=stop)
    assert len(sent) == 4
    comm = attacked["comm"]
    # the world: the command on herder 3's key claiming herder 1, and a 'done' it did not send (it does not
    # subscribe to the pairs: the forged pair is the herders' to reject)
    assert comm["rejected_reasons"] == {"identity": 1, "implausible": 1}
    # every herder: the tick far ahead and the early 'done'; all but herder 3 (which drops its own key
    # undecoded) the pair claiming herder 1
    assert comm["rejected_by_herders"] == {0: 3, 1: 3, 2: 3, 3: 2, 4: 3}
    assert comm["rejected"] == 2 + 14
    assert clean["comm"]["rejected"] == 0
    assert_same_numbers(clean, attacked, ignore=frozenset({"comm.rejected"}))
    # (without the checks, the same four messages end the herders at t = 0.5 s and the run fails)
