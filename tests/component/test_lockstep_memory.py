"""World + N agents over the in-memory bus (threads): lockstep reproduces ``sim`` on every summary number."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import pytest

from cic_swarm.agent.main import AgentConfig, run_agent
from cic_swarm.scenario import loads_scenario, scenario_text
from cic_swarm.sim import run_sim
from cic_swarm.transport.bus import InMemoryNetwork
from cic_swarm.transport.keys import Keys
from cic_swarm.world.main import WorldConfig, run_world

TIMING = {
    "mode",
    "protocol",
    "wall_time_s",
    "real_time_factor",
    "runtime",
    "fusion.solve_ms_median",
    "fusion.solve_ms_p99",
    "comm.rejected_by_world",
    "comm.rejected_by_herders",
    "comm.rejected_reasons",
}


def short(name: str, duration: float) -> str:
    """Scenario ``name`` cut to ``duration``, without what refers to the whole run (checkpoints, [bars])."""
    lines = []
    in_bars = False
    for line in scenario_text(name).splitlines():
        if line.startswith("["):
            in_bars = line.strip() == "[bars]"
        if in_bars:
            continue
        if line.startswith("duration_s"):
            line = f"duration_s = {duration}"
        if line.startswith("checkpoints_s"):
            continue
        lines.append(line)
    return "\n".join(lines) + "\n"


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("checkpoints", "rmse_evaders_after_round"):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def run_distributed(
    toml: str,
    n: int,
    side: Callable[[InMemoryNetwork], None] | None = None,
    stop: threading.Event | None = None,
) -> dict[str, Any]:
    """World + n agents in threads over one in-memory network; ``side`` runs alongside (e.g. a fuzzer)
    until ``stop`` is set when the run ends."""
    net = InMemoryNetwork()
    out: dict[str, Any] = {}
    errors: list[BaseException] = []

    def world() -> None:
        try:
            with net.bus("world") as b:
                out["summary"] = run_world(
                    WorldConfig(run="t1", scenario_toml=toml, autostart=True, start_timeout_s=20), b
                )
        except BaseException as e:
            errors.append(e)

    def agent(i: int) -> None:
        try:
            with net.bus(f"herder{i}") as b:
                run_agent(AgentConfig(run="t1", herder=i, join_timeout_s=20), b)
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=world)] + [threading.Thread(target=agent, args=(i,)) for i in range(n)]
    extra = threading.Thread(target=side, args=(net,)) if side is not None else None
    if extra is not None:
        extra.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    if stop is not None:
        stop.set()
    if extra is not None:
        extra.join(10)
    assert not any(t.is_alive() for t in threads), "a participant did not finish within 120 s"
    if errors:
        raise errors[0]
    return out["summary"]  # type: ignore[no-any-return]


def assert_same_numbers(a: dict[str, Any], b: dict[str, Any], ignore: frozenset[str] = frozenset()) -> None:
    fa, fb = flatten(a), flatten(b)
    skip = TIMING | ignore
    keys = {k for k in set(fa) | set(fb) if not any(k == t or k.startswith(t + ".") for t in skip)}
    for k in sorted(keys):
        va, vb = fa.get(k), fb.get(k)
        if isinstance(va, float) and isinstance(vb, float):
            assert va == pytest.approx(vb, rel=1e-9, abs=1e-12), k
        else:
            assert va == vb, k


@pytest.mark.parametrize(
    ("name", "duration"),
    [("paper-5x5-inverse", 3.0), ("paper-cic-5x5-inverse", 3.0), ("paper-cic-5x5-exponential", 1.5)],
)
def test_lockstep_over_memory_bus_reproduces_sim(name: str, duration: float) -> None:
    toml = short(name, duration)
    sc = loads_scenario(toml, name)
    distributed = run_distributed(toml, sc.N)
    reference = run_sim(sc).summary
    assert distributed["mode"] == "lockstep"
    assert distributed["comm"]["rejected"] == 0
    assert distributed["runtime"]["missed_commands"] == 0
    assert_same_numbers(reference, distributed)


def test_centroid_control_on_estimates_over_memory_bus_reproduces_sim() -> None:
    """cic-massive-50x5 (centroid control on each herder's CO-DKF estimate, d = 110), shortened with the split
    inside the run: lockstep over the in-memory bus equals sim on every summary number."""
    lines = []
    for line in short("cic-massive-50x5", 0.6).splitlines():
        lines.append("split_at_s = 0.3" if line.startswith("split_at_s") else line)
    toml = "\n".join(lines) + "\n"
    sc = loads_scenario(toml, "cic-massive-short")
    assert sc.estimation is not None and sc.herd.control == "centroid" and sc.M == 50
    distributed = run_distributed(toml, sc.N)
    reference = run_sim(sc).summary
    assert distributed["runtime"]["missed_commands"] == 0
    assert [e["event"] for e in reference["events"]] == ["split"]  # the split came within the run
    assert_same_numbers(reference, distributed)


def test_the_world_hears_no_pair_yet_counts_every_one() -> None:
    """The world does not subscribe to the information pairs (only herders fuse them) and counts each from its
    herder's round status: comm.messages is still every tick, measurement, command and pair sent."""
    toml = short("paper-cic-5x5-inverse", 2.0)
    sc = loads_scenario(toml, "pairs")
    keys = Keys("t1")
    sent: dict[str, int] = {"tick": 0, "meas": 0, "cmd": 0, "info": 0}
    receivers: list[tuple[str, ...]] = []
    stop = threading.Event()

    def monitor(net: InMemoryNetwork) -> None:  # counts every sample of the counted families
        with net.bus("monitor") as b, b.subscribe(keys.all) as sub:
            while not stop.is_set() or len(sub):
                got = sub.recv(0.05)
                if got is not None and (family := got[0].rsplit("/", 1)[-1]) in sent:
                    sent[family] += 1
                    if family == "info" and not receivers:  # who a pair reaches, while the run is on
                        receivers.append(net._route(keys.herder_info(0)).receivers)

    summary = run_distributed(toml, sc.N, side=monitor, stop=stop)
    assert sorted(receivers[0]) == [f"herder{i}" for i in range(sc.N)] + ["monitor"]  # not the world
    assert sent["info"] == sent["meas"] > 0  # a pair from each herder measured in a round
    assert summary["comm"]["messages"] == sum(sent.values())
