"""`bench ic`'s whole-run table: what it times (the runs themselves are real `sim` runs; here a fake stands in)."""

from __future__ import annotations

import io
from types import SimpleNamespace
from typing import Any

import pytest
from rich.console import Console

from cic_swarm.bench import ic
from cic_swarm.scenario import Scenario


class _FakeSim:
    """``run_sim`` that costs ``first`` CPU seconds at a backend's first call (its compile) and 1 s after."""

    def __init__(self, first: float) -> None:
        self.first, self.cpu_s = first, 0.0
        self.calls: list[tuple[str, float]] = []

    def __call__(self, sc: Scenario) -> Any:
        seen = any(core == sc.core for core, _ in self.calls)
        self.calls.append((sc.core, sc.duration_s))
        self.cpu_s += 1.0 if seen else self.first
        summary = {"sim_time_s": sc.duration_s, "wall_time_s": 1.0, "real_time_factor": 1.0, "success": True}
        return SimpleNamespace(summary=summary | {"x": 1.0})


def test_whole_runs_are_timed_after_an_untimed_warm_up_of_each_core(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeSim(first=50.0)  # a compile fifty times the run itself
    monkeypatch.setattr(ic, "run_sim", fake)
    monkeypatch.setattr(ic, "SIM_SCENARIOS", ("paper-cic-5x5-inverse",))
    out = io.StringIO()
    rows = ic._sim_runs(lambda: 0.0, Console(file=out, width=200), cpu=lambda: fake.cpu_s)
    (row,) = rows
    shown = out.getvalue()  # progress before the table: the timed runs take minutes
    assert "paper-cic-5x5-inverse: an untimed 1 s run of each core" in shown
    assert f"30 s with each core ({ic._TIMED_RUNS}/{ic._TIMED_RUNS})" in shown
    assert shown.index("with each core (1/") < shown.index("reference / fast")
    assert [d for _, d in fake.calls[:2]] == [ic._WARM_UP_S] * 2
    assert {core for core, _ in fake.calls[:2]} == {"reference", "fast"}
    assert [d for _, d in fake.calls[2:]] == [30.0] * 2 * ic._TIMED_RUNS
    # every timed run cost 1 s: the compile is not in the ratio
    assert row["cpu_ms_per_sim_s_fast"] == pytest.approx(1e3 / 30.0)
    assert row["ratio"] == pytest.approx(1.0)


def test_one_disturbed_run_does_not_move_the_reported_cost(monkeypatch: pytest.MonkeyPatch) -> None:
    """The median of the timed runs of each core: a run that took three times as long (the machine's load, not
    the code) leaves the figure and the ratio where the other runs put them."""
    fake = _FakeSim(first=1.0)
    slow_call = 4  # the second timed run of the reference (calls: 2 warm-ups, then reference, fast, ...)

    def cpu() -> float:  # 2 s more from that run's end on: that run alone took 3 s
        return fake.cpu_s + (2.0 if len(fake.calls) > slow_call else 0.0)

    monkeypatch.setattr(ic, "run_sim", fake)
    monkeypatch.setattr(ic, "SIM_SCENARIOS", ("paper-cic-5x5-inverse",))
    (row,) = ic._sim_runs(lambda: 0.0, Console(file=io.StringIO()), cpu=cpu)
    assert fake.calls[slow_call][0] == "reference"
    assert row["cpu_ms_per_sim_s_reference"] == pytest.approx(1e3 / 30.0)
    assert row["ratio"] == pytest.approx(1.0)
