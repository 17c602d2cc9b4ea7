"""The runtime benchmark's table and argument checks (the runs themselves are exercised by tests/system)."""

from __future__ import annotations

import pytest
from rich.console import Console

from cic_swarm.bench.runtime import cic_ring_scenario, render_runtime_tables, run_runtime_bench
from cic_swarm.scenario import loads_scenario


def _mode(rtf: float, **extra: object) -> dict[str, object]:
    row: dict[str, object] = {
        "wall_s": 10.0 / rtf,
        "rtf": rtf,
        "latency_p50_ms": 10.0,
        "latency_p99_ms": 30.0,
        "tick_late_p50_ms": 0.1,
        "tick_late_p99_ms": 3.0,
        "missed_commands": 0,
        "commands": 5000,
        "missed_rounds": 0,
        "gossip_age_p50_ms": 5.0,
        "gossip_age_p99_ms": None,
    }
    row.update(extra)
    return row


def test_table_shows_the_median_run_and_the_range() -> None:
    rows = [
        {
            "herders": 5,
            "sim_wall_s": 0.5,
            "ratio_lockstep_over_sim": 2.8,
            "lockstep": _mode(
                7.2,
                rtf_all=[6.9, 7.2, 7.5],
                msg_per_s=1400.0,
                kib_per_s=1600.0,
                msg_per_sim_s=212.0,
                cpu_ms_per_sim_s=231.0,
                cpu_ms_per_sim_s_all=[229.6, 231.0, 244.4],
            ),
            "realtime": _mode(1.0),
        }
    ]
    console = Console(record=True, width=300)
    console.print(render_runtime_tables(rows, 10.0))
    text = console.export_text()
    assert "7.2× (6.9–7.5)" in text and "0 / 5000" in text and "5.0 / —" in text
    assert "231 (230–244)" in text  # the CPU of all the run's processes per simulated second, ms


def test_a_process_s_cpu_is_read_while_it_runs() -> None:
    """The supervisor's reading of a child's CPU (/proc/<pid>/stat): a child that spins ≈ 0.3 s, then waits."""
    import subprocess
    import sys

    from cic_swarm.supervisor import process_cpu_s

    spin = "import sys, time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\nprint(flush=True)\nsys.stdin.read()"
    child = subprocess.Popen([sys.executable, "-c", spin], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert child.stdout is not None and child.stdout.readline()  # it has spun
        cpu = process_cpu_s(child.pid)
        assert cpu is not None and 0.29 <= cpu < 10.0
    finally:
        child.kill()
        child.wait()
    assert process_cpu_s(child.pid) is None  # gone (and reaped)


def test_the_bench_reports_the_median_cpu_of_the_runs_that_measured_it() -> None:
    from cic_swarm.bench.runtime import _cpu_ms

    runs = [{"runtime": {"processes_cpu_s": c}} for c in (3.0, 6.0, 4.5)] + [{"runtime": {}}]
    assert _cpu_ms(runs, 30.0) == pytest.approx(150.0)
    assert _cpu_ms([{"runtime": {}}], 30.0) is None


def test_ring_scenarios_are_valid_and_the_paper_case_is_the_paper() -> None:
    for n in (3, 10):
        sc = loads_scenario(cic_ring_scenario(n, 2.0), f"ring-{n}")
        assert sc.N == n and sc.M == n and sc.duration_s == 2.0 and sc.estimation is not None
    assert loads_scenario(cic_ring_scenario(5, 3.0), "p").name == "paper-cic-5x5-inverse"
    ring = loads_scenario(cic_ring_scenario(20, 2.0, 10, core="reference"), "ring")
    assert (ring.N, ring.M, ring.name, ring.core) == (20, 10, "cic-ring-20x10", "reference")
    assert loads_scenario(cic_ring_scenario(5, 3.0, core="reference"), "p").core == "reference"
    with pytest.raises(ValueError, match="at least one herder"):
        cic_ring_scenario(3, 1.0, 0)


def test_embedded_ring_scenario_is_the_generator_s() -> None:
    """cic-ring-20x10 is what ``cic_ring_scenario(20, 30.0, 10)`` generates (kept in sync by this test)."""
    from cic_swarm.scenario import load_scenario

    embedded = load_scenario("cic-ring-20x10")
    generated = loads_scenario(cic_ring_scenario(20, 30.0, 10), "gen")
    assert embedded.evaders == generated.evaders and embedded.herders == generated.herders
    assert (embedded.estimation, embedded.duration_s) == (generated.estimation, generated.duration_s)


def test_repeat_must_be_positive() -> None:
    with pytest.raises(ValueError, match="repeat must be >= 1"):
        run_runtime_bench((3,), 1.0, repeat=0)


def test_the_record_bench_table_shows_medians_cost_and_every_run() -> None:
    from cic_swarm.bench.record import render_record_table, run_record_bench

    runs = {
        "without": [{"run_s": 3.0, "up_s": 7.0}, {"run_s": 2.0, "up_s": 6.0}],
        "with": [{"run_s": 3.3, "up_s": 7.7}, {"run_s": 2.2, "up_s": 6.6}],
    }
    result = {
        "scenario": "s",
        "mode": "lockstep",
        "pairs": 2,
        "runs": runs,
        "run_s": {"without": 2.5, "with": 2.75, "cost": 0.1},
        "up_s": {"without": 6.5, "with": 7.15, "cost": 0.1},
        "wire_messages": 10,
        "derived_messages": 4,
        "file_mib": 0.5,
    }
    console = Console(record=True, width=200)
    console.print(render_record_table(result))
    text = console.export_text()
    assert "+10.0%" in text and "3.00, 2.00 / 3.30, 2.20" in text and "10 wire + 4 derived" in text
    with pytest.raises(ValueError, match="pairs must be >= 1"):
        run_record_bench("paper-cic-5x5-inverse", 0)


def _fake_summary(rtf: float) -> dict[str, object]:
    keys = ("missed_commands", "missed_rounds", "command_latency_ms_p50", "command_latency_ms_p99")
    keys += ("tick_lateness_ms_p50", "tick_lateness_ms_p99", "gossip_age_ms_p50", "gossip_age_ms_p99")
    return {
        "wall_time_s": 2.0 / rtf,
        "real_time_factor": rtf,
        "success": True,
        "final_error_max_m": 0.1,
        "runtime": {k: 0 for k in keys} | {"processes_cpu_s": 2.0 / rtf},
        "traffic": {"messages": 100, "bytes": 1000},
    }


def test_several_cores_alternate_run_by_run_and_the_later_row_is_paired(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The two cores' runs go reference, fast, fast, reference, … (ABBA); the fast row's ``paired`` divides its
    run r by the reference's run r — here the machine gets slower run after run, which the pairs cancel."""
    import cic_swarm.bench.runtime as bench

    order: list[tuple[str, str, bool]] = []
    speed = iter(range(100, 0, -1))  # each run a little slower than the one before

    def fake_up(path, sc, out, mode, *, count_traffic, tls_dir=None, record=None):  # type: ignore[no-untyped-def]
        order.append((sc.core, mode, count_traffic))
        return _fake_summary(next(speed) * (2.0 if sc.core == "fast" else 1.0) / 10.0)

    readied: list[str] = []

    def fake_sim(sc):  # type: ignore[no-untyped-def]
        assert readied[-1:] == [sc.core]  # its kernels loaded before it is timed
        return type("R", (), {"summary": _fake_summary(50.0)})()

    monkeypatch.setattr(bench, "up_once", fake_up)
    monkeypatch.setattr(bench, "ready_core", lambda sc: readied.append(sc.core))
    monkeypatch.setattr(bench, "run_sim", fake_sim)
    console = Console(record=True, width=300)
    rows = run_runtime_bench((5,), 2.0, console, repeat=4, cores=("reference", "fast"))
    timed = [(core, mode) for core, mode, counted in order if not counted]
    assert timed[:4] == [
        ("reference", "lockstep"),
        ("fast", "lockstep"),
        ("fast", "lockstep"),
        ("reference", "lockstep"),
    ]
    assert timed[8:12] == [
        ("reference", "realtime"),
        ("fast", "realtime"),
        ("fast", "realtime"),
        ("reference", "realtime"),
    ]
    ref, fast = rows
    assert "paired" not in ref["lockstep"]
    paired = fast["lockstep"]["paired"]
    # run r of each core: reference speeds 100, 97, 96, 93; fast 99, 98, 95, 94 (×2)
    assert paired["over"] == "reference"
    assert paired["all"] == pytest.approx([2 * 99 / 100, 2 * 98 / 97, 2 * 95 / 96, 2 * 94 / 93])
    assert paired["median"] == pytest.approx((2 * 99 / 100 + 2 * 98 / 97) / 2)  # (the middle two)
    assert readied == ["reference", "fast"]
    text = console.export_text()
    assert "fast core / reference core, run by run: median 2.00× (1.98, 2.02, 1.98, 2.02)" in text
    assert paired["cpu_ratio"] == pytest.approx(
        ref["lockstep"]["cpu_ms_per_sim_s"] / fast["lockstep"]["cpu_ms_per_sim_s"]
    )


def test_the_paired_row_s_ceiling_is_the_first_row_s_cpu_over_the_runtime_s_own() -> None:
    """Lockstep CPU 300 (reference) and 150 ms per simulated s (fast), the fast sim 30: the runtime's own is 120,
    so a free fast core would give ≈ 300 / 120 = 2.5×."""
    from cic_swarm.bench.runtime import _pair, paired_lines

    def row(core: str, cpu: float | None, sim_cpu: float) -> dict[str, object]:
        return {
            "herders": 5,
            "core": core,
            "transport": "tcp",
            "sim_cpu_ms_per_sim_s": sim_cpu,
            "lockstep": {"cpu_ms_per_sim_s": cpu},
        }

    runs = {("reference", "tcp"): [_fake_summary(5.0)], ("fast", "tcp"): [_fake_summary(10.0)]}
    rows = {("reference", "tcp"): row("reference", 300.0, 100.0), ("fast", "tcp"): row("fast", 150.0, 30.0)}
    _pair(rows, runs, ("reference", "fast"), ("tcp",))  # type: ignore[arg-type]
    p = rows["fast", "tcp"]["lockstep"]["paired"]  # type: ignore[index]
    assert (p["median"], p["cpu_ratio"], p["runtime_cpu_ms_per_sim_s"]) == pytest.approx((2.0, 2.0, 120.0))
    assert p["ceiling"] == pytest.approx(2.5)
    (line,) = paired_lines(list(rows.values()))
    assert (
        "median 2.00× (2.00); lockstep CPU reference / fast 2.00×; with a free fast core ≈ 2.50× on this machine"
        in line
    )
    rows["fast", "tcp"]["lockstep"] = {"cpu_ms_per_sim_s": None}
    _pair(rows, runs, ("reference", "fast"), ("tcp",))  # type: ignore[arg-type]
    assert rows["fast", "tcp"]["lockstep"]["paired"]["ceiling"] is None  # type: ignore[index]
    assert "free" not in paired_lines(list(rows.values()))[0]
