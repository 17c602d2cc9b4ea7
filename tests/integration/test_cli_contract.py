"""The CLI's conventions through Typer's CliRunner: exit codes (an internal error is its own), choices, units in
option help, shell completion, logging flags, --json, --set."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import pytest
from typer.models import OptionInfo
from typer.testing import CliRunner

from cic_swarm import cli
from cic_swarm.cli import EXIT_CODES, EXIT_INTERNAL, ModeName, Objective, app
from cic_swarm.runtime.modes import MODES
from cic_swarm.scenario import FUSION_OBJECTIVES, embedded_scenarios

runner = CliRunner()
REPO = Path(__file__).resolve().parents[2]


def _options() -> list[tuple[str, str, Any, Any]]:
    """(command, parameter, its type, its typer.Option) of every option of every command, from the
    annotations of the command functions (independent of Typer's internals)."""
    groups = [("", app)] + [(g.name or "", g.typer_instance) for g in app.registered_groups]
    out = []
    for prefix, group in groups:
        for info in group.registered_commands:
            fn = info.callback
            assert fn is not None
            name = f"{prefix} {info.name or fn.__name__}".strip()
            for param, hint in get_type_hints(fn, include_extras=True).items():
                if get_origin(hint) is Annotated:
                    base, *meta = get_args(hint)
                    opts = [m for m in meta if isinstance(m, OptionInfo)]
                    if opts:
                        out.append((name, param, base, opts[0]))
    return out


def test_an_unexpected_exception_is_one_line_naming_the_log_its_own_exit_code(monkeypatch: Any) -> None:
    def boom(*a: Any, **k: Any) -> None:
        raise ZeroDivisionError("the solver divided by zero\nsecond line")

    monkeypatch.setattr("cic_swarm.sim.run_sim", boom)
    r = runner.invoke(app, ["sim", "paper-5x5-inverse", "--quiet", "--out", "/tmp/cic-swarm-never-written"])
    assert r.exit_code == EXIT_INTERNAL == 3
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1, r.output
    m = re.search(r"the traceback is in (\S+\.log)", lines[0])
    assert m and "internal error: ZeroDivisionError: the solver divided by zero" in lines[0]
    log = Path(m.group(1))
    try:
        text = log.read_text()
        assert "Traceback (most recent call last)" in text and "ZeroDivisionError" in text
        assert "second line" in text and "cic-swarm" in text.splitlines()[1]
    finally:
        log.unlink()


def test_exit_codes_are_documented_in_help_and_readme() -> None:
    assert set(EXIT_CODES) == {0, 1, 2, 3, 130}
    r = runner.invoke(app, ["--help"], terminal_width=400)
    readme = (REPO / "README.md").read_text()
    for code, meaning in EXIT_CODES.items():
        assert f"{code} {meaning}" in " ".join(r.output.split()), code
        assert re.search(rf"\| `{code}` \|", readme), f"README's exit-code table lacks {code}"


def test_fixed_choices_are_typer_choices() -> None:
    assert {m.value for m in ModeName} == set(MODES)
    assert {o.value for o in Objective} == set(FUSION_OBJECTIVES)
    r = runner.invoke(app, ["up", "--mode", "fast"])
    assert r.exit_code == 2 and "lockstep" in r.output and "realtime" in r.output
    r = runner.invoke(app, ["bench", "fusion", "--objective", "median"])
    assert r.exit_code == 2 and "trace_cov" in r.output
    r = runner.invoke(app, ["--log-level", "loud", "scenarios"])
    assert r.exit_code == 2 and "debug" in r.output


def test_every_option_has_help_and_every_float_option_its_unit() -> None:
    options = _options()
    assert len(options) > 40 and {c for c, *_ in options} >= {"sim", "up", "list", "hz", "bench fusion"}
    for command, param, base, opt in options:
        assert opt.help, f"{command} --{param}: no help"
        if base is float or base == float | None:
            assert re.search(r"\[(s|m|m/s|MiB|ms|d|×)\]", opt.help), (  # × : a dimensionless ratio
                f"{command} --{param}: no unit in {opt.help!r}"
            )


def test_the_units_show_in_the_rendered_help() -> None:
    """Rich reads a bracketed lower-case word as a style tag and drops it: the help must escape it (``\\[s]``),
    else `--help` printed "Simulated time per run ." for "[s]" (found in session 9)."""
    checked = 0
    for command, param, _, opt in _options():
        for token in re.findall(r"\\?\[[a-z#/@][^\[\]]*\]", opt.help or ""):
            shown = token.removeprefix("\\")
            r = runner.invoke(app, [*command.split(), "--help"], terminal_width=400)
            assert r.exit_code == 0
            assert shown in r.output, f"{command} --{param}: {shown!r} missing from its rendered help"
            checked += 1
    assert checked >= 10


def test_list_documents_its_real_arguments() -> None:
    r = runner.invoke(app, ["list", "--help"], terminal_width=200)
    assert r.exit_code == 0
    assert "--connect" in r.output and "--json" in r.output and "--for" in r.output
    assert "Arguments" not in r.output and "ENDPOINT" not in r.output.replace("--connect", "")


def test_shell_completion_completes_commands_scenarios_and_choices() -> None:
    def complete(words: str, cword: int) -> list[str]:
        env = {"_CIC_SWARM_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": str(cword)}
        r = runner.invoke(app, [], env=env, prog_name="cic-swarm")
        return r.output.split()

    assert "scenarios" in complete("cic-swarm sc", 1)
    assert complete("cic-swarm sim paper-5", 2) == [
        n for n in embedded_scenarios() if n.startswith("paper-5")
    ]
    assert complete("cic-swarm up --mode ", 3) == ["lockstep", "realtime"]
    r = runner.invoke(app, ["--show-completion", "bash"], prog_name="cic-swarm")
    assert r.exit_code == 0 and "_CIC_SWARM_COMPLETE" in r.output


def test_verbose_and_log_level_set_the_log_level() -> None:
    root = logging.getLogger()
    before = root.level
    try:
        for args, level in ((["-v"], logging.INFO), (["-vv"], logging.DEBUG), ([], logging.WARNING)):
            assert runner.invoke(app, [*args, "scenarios", "--json"]).exit_code == 0
            assert root.level == level, args
        assert runner.invoke(app, ["-vv", "--log-level", "error", "scenarios", "--json"]).exit_code == 0
        assert root.level == logging.ERROR  # --log-level wins over -v
    finally:
        root.setLevel(before)
        for h in [h for h in root.handlers if isinstance(h, cli._StderrHandler)]:
            root.removeHandler(h)


def test_scenarios_json() -> None:
    r = runner.invoke(app, ["scenarios", "--json"])
    assert r.exit_code == 0
    rows = json.loads(r.stdout)
    assert [row["name"] for row in rows] == embedded_scenarios()
    default = [row for row in rows if row["default"]]
    assert [row["name"] for row in default] == ["paper-cic-5x5-inverse"]
    assert default[0]["herders"] == 5 and default[0]["fusion"] == "trace_cov"


def test_sim_set_overrides_scenario_fields_and_bad_ones_exit_2_naming_the_field(tmp_path: Path) -> None:
    out = tmp_path / "o"
    r = runner.invoke(
        app,
        [
            "sim",
            "paper-5x5-inverse",
            "--set",
            "duration_s=2",
            "--set",
            "checkpoints_s=[1.0]",
            "--set",
            "v_max=0.3",
            "--quiet",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code in (0, 1), r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["sim_time_s"] == 2.0 and list(s["checkpoints"]) == ["1"]
    r = runner.invoke(app, ["sim", "--set", "estimation.RR=0.1", "--set", "v_max=fast", "--quiet"])
    assert r.exit_code == 2
    assert "estimation.RR: unknown key" in r.output and "(--set estimation.RR=0.1)" in r.output
    assert "v_max: expected a number, got str 'fast' (--set v_max=fast)" in r.output
    r = runner.invoke(app, ["up", "--set", "nonsense", "--out", str(tmp_path / "never")])
    assert r.exit_code == 2 and "expected KEY=VALUE" in r.output
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("command", ["sim", "up", "world"])
def test_set_is_on_the_commands_that_load_a_scenario(command: str) -> None:
    r = runner.invoke(app, [command, "--help"], terminal_width=200)
    assert "--set" in r.output and "KEY=VALUE" in r.output


def test_a_run_within_its_tolerance_that_misses_another_bar_is_not_a_success(tmp_path: Path) -> None:
    """The 3×3 herd with its references moving from t = 0, a generous tolerance, and a tracking bar it cannot
    meet: every evader is within tolerance at the end, yet the run failed its scenario (exit 1)."""
    sets = [
        "duration_s=22",
        "tolerance_m=5.0",
        "checkpoints_s=[]",
        "bars.max_error_at=[]",
        "bars.tracking_rms_m=0.0001",
        *(f"evaders[{j}].reference.start_s=0.0" for j in range(3)),
    ]
    out = tmp_path / "bar"
    args = [a for o in sets for a in ("--set", o)]
    r = runner.invoke(
        app, ["sim", "paper-3x3-heterogeneous", *args, "--quiet", "--out", str(out)], terminal_width=200
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] is True and s["final_error_max_m"] < 5.0  # within the herding tolerance …
    assert s["bars"] == [
        {"bar": "tracking_rms_m", "limit": 0.0001, "value": s["tracking_rms_m"], "met": False}
    ]
    assert s["bars_met"] is False  # … but not within its tracking bar
    assert r.exit_code == 1, r.output
    verdict = next(line for line in r.output.splitlines() if "verdict" in line)
    assert (
        "SUCCESS" not in verdict and "FAILED a bar of the scenario (moving-reference tracking RMS)" in verdict
    )
    assert "missed" in r.output


def test_an_agent_that_loses_the_world_opens_a_fresh_session_and_joins_again(monkeypatch: Any) -> None:
    """`cic-swarm agent`: a broken session (WorldUnreachable: the world's token gone 5 s while running;
    PeersUnheard: a live neighbour unheard) → a fresh session and a join like a restart's, at most RECONNECTS
    times; then a one-line error."""
    import cic_swarm.agent.main as agent_main
    import cic_swarm.transport.zenoh_bus as zenoh_bus

    opened: list[object] = []

    class FakeBus:
        def __init__(self, conf: object) -> None:
            opened.append(conf)

        def __enter__(self) -> FakeBus:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

    outcomes: list[int | None] = [None, None, 7]  # a broken session twice (each kind once), then a whole run

    def fake_run_agent(cfg: object, bus: object) -> int:
        got = outcomes.pop(0) if outcomes else None
        if got is None:
            if len(opened) % 2:
                raise agent_main.WorldUnreachable("herder 0: the world's token has been gone for 5 s")
            raise agent_main.PeersUnheard("herder 0: no pair of herders [3] for 3+ rounds and 5+ s")
        return got

    monkeypatch.setattr(zenoh_bus, "ZenohBus", FakeBus)
    monkeypatch.setattr(agent_main, "run_agent", fake_run_agent)
    args = ["agent", "--run", "r1", "--id", "0", "--connect", "tcp/127.0.0.1:9"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert len(opened) == 3 and "processed 7 ticks" in r.output
    assert "opening a fresh session to join again (2/3)" in " ".join(r.output.split())
    opened.clear()
    r = CliRunner().invoke(app, args)  # never reachable: gives up after RECONNECTS fresh sessions
    assert r.exit_code != 0 and len(opened) == agent_main.RECONNECTS + 1
    assert f"after {agent_main.RECONNECTS} fresh sessions" in " ".join(r.output.split())


def test_bench_fusion_prints_its_table_once() -> None:
    r = runner.invoke(
        app,
        ["bench", "fusion", "--dims", "4", "--neighbours", "2", "--problems", "1", "--time-budget", "60"],
        terminal_width=300,
    )
    assert r.exit_code == 0, r.output
    assert r.output.count("CO-DKF prior fusion (trace_cov)") == 1
    assert "previous" in r.output and "quasi-Newton" in r.output
