"""Ctrl-C of a run: what was simulated is summarised (``"complete": false``, the simulated time reached) and
written like a whole run; a whole run says ``"complete": true``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cic_swarm.scenario import load_scenario, loads_scenario
from cic_swarm.sim import RunInterrupted, run_sim
from tests.component.test_lockstep_memory import short

SETS = ["duration_s=4", "checkpoints_s=[1.0, 3.0]"]


def _interrupt_at(k_stop: int):  # type: ignore[no-untyped-def]
    def progress(k: int, K: int) -> None:
        if k >= k_stop:
            raise KeyboardInterrupt

    return progress


def test_an_interrupted_sim_gives_its_partial_result(tmp_path: Path) -> None:
    sc = load_scenario("paper-cic-5x5-inverse", overrides=SETS)
    with pytest.raises(RunInterrupted) as ei:
        run_sim(sc, progress=_interrupt_at(200))
    assert isinstance(ei.value, KeyboardInterrupt)
    r = ei.value.result
    assert r is not None and r.upto is not None
    s = r.summary
    assert s["complete"] is False and s["success"] is False and s["mode"] == "sim"
    assert 2.0 <= s["sim_time_s"] < 4.0 and s["sim_time_s"] == pytest.approx(r.upto * sc.dt_s)
    assert list(s["checkpoints"]) == ["1"]  # 3 s not reached
    assert s["estimation"]["rmse_evaders_m"] < 0.3  # the estimation up to there
    r.write(tmp_path)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["complete"] is False and on_disk["sim_time_s"] == s["sim_time_s"]
    ts = np.load(tmp_path / "timeseries.npz")
    assert ts["t"].shape == (r.upto + 1,) and ts["t"][-1] == pytest.approx(s["sim_time_s"])
    assert ts["x"].shape[0] == r.upto + 1 and np.all(np.isfinite(ts["output_err"]))
    assert ts["est_t"][-1] <= s["sim_time_s"] and np.all(np.isfinite(ts["est_rmse_evaders"]))
    # the same ticks as the whole run's (an interrupt changes nothing before it)
    whole = run_sim(sc)
    assert whole.summary["complete"] is True
    np.testing.assert_array_equal(ts["x"], whole.recorder.x[: r.upto + 1])


def test_an_interrupt_at_the_first_step_summarises_that_step() -> None:
    sc = load_scenario("paper-5x5-inverse", overrides=["duration_s=1", "checkpoints_s=[]"])

    def stop_at_once(k: int, K: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as ei:  # (progress is first called at k = 0, after the first step)
        run_sim(sc, progress=stop_at_once)
    r = ei.value.result
    assert r is not None and r.upto == 0 and r.summary["sim_time_s"] == 0.0


def test_a_stop_mid_run_leaves_the_partial_summary(tmp_path: Path) -> None:
    """A ctl/stop from anyone but the world (an operator's — or a forged one, which only access control can
    refuse) ends the run with a RunError, and the summary of what was run is written, marked incomplete."""
    from cic_swarm.errors import RunError
    from cic_swarm.sim import SIM_RUN, build_swarm
    from cic_swarm.transport.messages import Stop
    from cic_swarm.world.main import World, WorldConfig

    sc = loads_scenario(short("paper-cic-5x5-inverse", 3.0), "stop")
    cfg = WorldConfig(run=SIM_RUN, scenario_toml="", autostart=True, out_dir=str(tmp_path))
    swarm = build_swarm(sc, world_config=cfg)
    operator = swarm.network.bus("operator")

    def stop_at_one_second(world: World) -> None:
        if world.plant.k == 100:
            operator.publish(world.keys.ctl_stop, Stop(run=SIM_RUN, reason="operator: enough").encode())

    swarm.world.step_hook = stop_at_one_second
    with pytest.raises(RunError, match="stopped"):
        swarm.run()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["complete"] is False and 1.0 <= s["sim_time_s"] < 1.2
    assert [e["reason"] for e in s["events"] if e["event"] == "stopped"] == ["operator: enough"]


def test_a_real_ctrl_c_stops_the_run_between_two_events_and_the_handler_is_put_back() -> None:
    """SIGINT during `sim` sets a flag; the virtual run raises KeyboardInterrupt before its next event, not
    wherever the signal lands (inside a compiled kernel's call back into Python it surfaced as a SystemError).
    Here the signal comes from inside the run's progress callback, which goes on to its end untouched; the run
    stops right after it; SIGINT's handler is Python's default again after."""
    import os
    import signal

    sc = load_scenario("paper-cic-5x5-inverse", overrides=SETS)
    after_the_signal: list[int] = []

    def ctrl_c_at(k: int, K: int) -> None:
        if k >= 200 and not after_the_signal:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # (a signal is handled between bytecodes: this loop gives it time)
                pass
            after_the_signal.append(k)  # reached: the handler did not raise here

    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)  # (a suite run with & ignores it)
    try:
        with pytest.raises(RunInterrupted) as ei:
            run_sim(sc, progress=ctrl_c_at)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, inherited)
    r = ei.value.result
    assert after_the_signal and r is not None and r.upto is not None
    assert after_the_signal[0] <= r.upto <= after_the_signal[0] + 10  # within the step (10 ms) it came in
