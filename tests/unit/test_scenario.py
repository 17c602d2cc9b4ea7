"""Scenario loading: every embedded file loads; every kind of mistake gives one clear ConfigError."""

from __future__ import annotations

from pathlib import Path

import pytest

from cic_swarm.errors import ConfigError
from cic_swarm.scenario import embedded_scenarios, load_scenario, loads_scenario, scenario_text

REPO = Path(__file__).resolve().parents[2]

GOOD = """
name = "t"
duration_s = 1.0
[[evaders]]
position = [1.0, 0.0]
target = [0.0, 0.0]
[[herders]]
position = [-3.0, 0.0]
"""


def test_every_embedded_scenario_loads_and_deploy_points_at_them() -> None:
    names = embedded_scenarios()
    assert {
        "paper-5x5-inverse",
        "paper-5x5-exponential",
        "paper-3x3-heterogeneous",
        "paper-massive-50x5",
        "paper-cic-5x5-inverse",
        "paper-cic-5x5-exponential",
    } <= set(names)
    deployed = sorted(p.stem for p in (REPO / "deploy" / "scenarios").glob("*.toml"))
    assert deployed == names
    for n in names:
        s = load_scenario(n)
        assert s.name == n
        assert s.M >= 1 and s.N >= 1
        assert load_scenario(REPO / "deploy" / "scenarios" / f"{n}.toml") == s.__class__(
            **{**s.__dict__, "source": f"{n}.toml"}
        )


def test_expanded_rings_and_clouds() -> None:
    s = load_scenario("paper-3x3-heterogeneous")
    assert s.N == 3 and [e.model for e in s.evaders] == ["inverse", "inverse", "exponential"]
    m = load_scenario("paper-massive-50x5")
    assert m.M == 50 and m.N == 5
    assert load_scenario("paper-massive-50x5", seed=1).x0().tolist() != m.x0().tolist()
    assert load_scenario("paper-massive-50x5", seed=0).x0().tolist() == m.x0().tolist()


BAD = [
    ("unknown top key", "colour = 3\n" + GOOD, r"t\.toml: colour: unknown key"),
    ("unknown nested key", GOOD + "\n[control]\nF3 = 1.0\n", r"control\.F3: unknown key"),
    ("missing name", GOOD.replace('name = "t"', ""), r"name: missing"),
    ("missing duration", GOOD.replace("duration_s = 1.0", ""), r"duration_s: missing"),
    ("wrong type", GOOD.replace("duration_s = 1.0", 'duration_s = "long"'), r"duration_s: expected a number"),
    (
        "bool for number",
        GOOD.replace("duration_s = 1.0", "duration_s = true"),
        r"duration_s: expected a number",
    ),
    (
        "wrong length",
        GOOD.replace("position = [1.0, 0.0]", "position = [1.0, 0.0, 2.0]"),
        r"evaders\[0\]\.position: expected 2 numbers \[x, y\], got 3",
    ),
    (
        "non-finite",
        GOOD.replace("target = [0.0, 0.0]", "target = [nan, 0.0]"),
        r"evaders\[0\]\.target: must be finite",
    ),
    ("inf number", GOOD.replace("duration_s = 1.0", "duration_s = inf"), r"duration_s: must be finite"),
    (
        "negative radius",
        GOOD + "\n[estimation]\nsensing_radius_m = -1.0\n",
        r"estimation\.sensing_radius_m: must be > 0",
    ),
    (
        "bad model",
        GOOD.replace("position = [1.0", 'model = "linear"\nposition = [1.0', 1),
        r"evaders\[0\]\.model: must be one of inverse, exponential",
    ),
    ("bad fusion", GOOD + '\n[estimation]\nfusion = "median"\n', r"estimation\.fusion: must be one of"),
    ("no herders", GOOD.split("[[herders]]")[0], r"herders: at least one herder"),
    ("negative seed", "seed = -1\n" + GOOD, r"seed: must be ≥ 0"),
    (
        "comm not multiple of dt",
        GOOD + "\n[estimation]\ncomm_period_s = 0.015\n",
        r"comm_period_s: must be a whole multiple",
    ),
    (
        "bad scope",
        GOOD + '\n[estimation]\nscope = "global"\n',
        r"estimation\.scope: must be one of full, local",
    ),
    (
        "local scope with trace_info",
        GOOD + '\n[estimation]\nscope = "local"\nfusion = "trace_info"\n',
        r"estimation\.scope: 'local' needs fusion 'trace_cov' or 'logdet'",
    ),
    (
        "local scope with centroid control",
        GOOD + '\n[estimation]\nscope = "local"\n[herd]\ncontrol = "centroid"\ngoal = [0.0, 0.0]\n',
        r"estimation\.scope: 'local' needs herd control 'individual', not 'centroid'",
    ),
    (
        "negative reach margin",
        GOOD + '\n[estimation]\nscope = "local"\nreach_margin_m = -0.5\n',
        r"estimation\.reach_margin_m: must be ≥ 0",
    ),
    ("not TOML", "name = \n", r"t\.toml: not valid TOML"),
    ("herder on evader", GOOD.replace("[-3.0, 0.0]", "[1.0, 0.0]"), r"herders: a herder starts on an evader"),
    (
        "split without subgoals",
        GOOD + '\n[herd]\ncontrol = "centroid"\ngoal = [0.0, 0.0]\nsplit_at_s = 0.5\n',
        r"split_at_s and subgoals go together",
    ),
    ("centroid without goal", GOOD + '\n[herd]\ncontrol = "centroid"\n', r"herd\.goal: required"),
    ("table expected", "control = 3\n" + GOOD, r"control: expected a table"),
    ("checkpoint outside", "checkpoints_s = [5.0]\n" + GOOD, r"checkpoints_s\[0\]: must lie in"),
    (
        "parameter of another model",
        GOOD.replace("position = [1.0", "beta = 0.5\nposition = [1.0", 1),
        r"t\.toml: evaders\[0\]\.beta: unknown key; model 'inverse' takes theta$",
    ),
    (
        "unknown evader key",
        GOOD.replace("position = [1.0", 'model = "exponential"\ngamma = 0.5\nposition = [1.0', 1),
        r"evaders\[0\]\.gamma: unknown key; model 'exponential' takes theta, beta, tau, sigma$",
    ),
    (
        "model parameter out of its domain",
        GOOD.replace("position = [1.0", 'model = "exponential"\nsigma = 0.0\nposition = [1.0', 1),
        r"evaders\[0\]\.sigma: must be > 0, got 0\.0",
    ),
    (
        "cloud key of another model",
        GOOD.split("[[evaders]]")[0]
        + "[[herders]]\nposition = [-3.0, 0.0]\n[herd.cloud]\ncount = 2\nmean = [0.0, 0.0]\ntau = 1.0\n",
        r"herd\.cloud\.tau: unknown key; model 'inverse' takes theta$",
    ),
]


@pytest.mark.parametrize(("label", "text", "match"), BAD, ids=[b[0] for b in BAD])
def test_bad_scenarios_give_one_line_errors(label: str, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as ei:
        loads_scenario(text, "t.toml")
    msg = str(ei.value)
    assert "\n" not in msg.strip() or label == "not TOML"
    assert msg.startswith("t.toml: ")


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        load_scenario("nope")


def test_evader_keys_come_from_the_model_declaration() -> None:
    """Every declared parameter is read (default when omitted), in declaration order; the herd groups by model."""
    s = load_scenario("paper-3x3-heterogeneous")
    assert [e.params for e in s.evaders] == [
        (("theta", 1.0),),
        (("theta", 1.0),),
        (("theta", 0.5), ("beta", 0.5), ("tau", 1.0), ("sigma", 2.0)),
    ]
    assert s.evaders[2].param("sigma") == 2.0
    with pytest.raises(KeyError, match="no parameter 'sigma'"):
        s.evaders[0].param("sigma")
    herd = s.herd_model()
    assert [m.name for m in herd.models] == ["inverse", "exponential"]
    assert [i.tolist() for i in herd.members or ()] == [[0, 1], [2]]
    e = loads_scenario(GOOD.replace("position = [1.0", 'model = "exponential"\nposition = [1.0', 1), "t.toml")
    assert dict(e.evaders[0].params) == {"theta": 0.5, "beta": 0.5, "tau": 1.0, "sigma": 2.0}
    cloud = load_scenario("paper-massive-50x5")
    assert {e.params for e in cloud.evaders} == {(("theta", 1.2),)}
    assert len(cloud.herd_model().models) == 1


def test_a_directory_or_a_binary_file_as_the_scenario_says_what_it_is(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory, not a scenario file"):
        load_scenario(tmp_path)
    binary = tmp_path / "blob.toml"
    binary.write_bytes(b"name = \xff\xfe\x00")
    with pytest.raises(ConfigError, match=r"blob.toml: not a text \(UTF-8\) TOML file: byte 7 is 0xff"):
        load_scenario(binary)


def test_a_negative_seed_override_is_not_blamed_on_the_file() -> None:
    with pytest.raises(
        ConfigError, match=r"the seed override must be ≥ 0, got -1 \(the scenario x.toml is not"
    ):
        loads_scenario("name = 'x'\n", "x.toml", seed=-1)


def test_a_typo_in_a_key_is_named_with_a_did_you_mean() -> None:
    text = scenario_text("paper-5x5-inverse").replace("duration_s", "durration_s")
    with pytest.raises(
        ConfigError, match=r"duration_s: missing \(required\); the table has 'durration_s': a typo\?"
    ):
        loads_scenario(text, "t.toml")
    text = scenario_text("paper-5x5-inverse").replace("tolerance_m", "tolerance_m = 0.1\ntolerence_m")
    with pytest.raises(ConfigError, match=r"tolerence_m: unknown key; did you mean 'tolerance_m'\?"):
        loads_scenario(text, "t.toml")


def test_every_error_of_a_file_is_reported_at_once_each_naming_its_field() -> None:
    text = (
        scenario_text("paper-cic-5x5-inverse")
        .replace("duration_s", "durration_s")
        .replace('fusion = "trace_cov"', 'fusion = "trace-cov"')
        .replace("R = 0.07", "R = -1.0")
        .replace("position = [2.1, 0.7]", "position = [2.1]")
        .replace("F1 = 0.25", "F3 = 0.25")
    )
    with pytest.raises(ConfigError) as ei:
        loads_scenario(text, "t.toml")
    e = ei.value
    assert [f for f, _ in e.problems] == [
        "duration_s",
        "control.F3",
        "estimation.R",
        "estimation.fusion",
        "evaders[0].position",
        "durration_s",
    ]
    lines = str(e).splitlines()
    assert lines[0] == f"t.toml: {len(e.problems)} errors"
    assert all(line.startswith("t.toml: ") for line in lines)
    assert "t.toml: durration_s: unknown key; did you mean 'duration_s'?" in lines
    assert any("estimation.fusion: must be one of" in x and "did you mean 'trace_cov'?" in x for x in lines)
    assert "t.toml: estimation.R: must be > 0, got -1.0" in lines


def test_several_unknown_keys_each_get_their_own_line() -> None:
    with pytest.raises(ConfigError) as ei:
        loads_scenario("colour = 1\ntolerence_m = 0.1\n" + GOOD, "t.toml")
    assert ei.value.problems == (
        ("colour", "unknown key"),
        ("tolerence_m", "unknown key; did you mean 'tolerance_m'?"),
    )


def test_one_error_stays_one_line() -> None:
    with pytest.raises(ConfigError) as ei:
        loads_scenario(GOOD.replace("duration_s = 1.0", "duration_s = -1.0"), "t.toml")
    assert str(ei.value) == "t.toml: duration_s: must be > 0, got -1.0"


def test_overrides_set_any_field_by_its_dotted_path_as_toml_values() -> None:
    base = load_scenario("paper-cic-5x5-inverse")
    s = load_scenario(
        "paper-cic-5x5-inverse",
        overrides=[
            "estimation.R=0.05",
            "duration_s=10",
            "checkpoints_s=[1.0, 10]",
            "estimation.fusion=logdet",  # a bare word is a string
            'estimation.solver="fast"',
            "control.saturation=false",
            "evaders[2].position=[0.5, -0.5]",
            "evaders[2].reference = { start_s = 5.0, w = 0.1 }",
        ],
    )
    assert s.estimation is not None and base.estimation is not None
    assert s.estimation.R == 0.05 and s.duration_s == 10.0 and s.checkpoints_s == (1.0, 10.0)
    assert s.estimation.fusion == "logdet" and s.control.saturation is False
    assert s.evaders[2].position == (0.5, -0.5) and s.evaders[1] == base.evaders[1]
    assert s.evaders[2].reference is not None and s.evaders[2].reference.start_s == 5.0
    assert s.estimation.Q == base.estimation.Q  # the rest untouched
    # a table that was not there is created (perfect information → estimating)
    e = load_scenario("paper-5x5-inverse", overrides=["estimation.R=0.05"])
    assert load_scenario("paper-5x5-inverse").estimation is None
    assert e.estimation is not None and e.estimation.R == 0.05
    # later ones win; the seed option (--seed) comes after them
    assert load_scenario("paper-5x5-inverse", overrides=["seed=3", "seed=4"]).seed == 4
    assert load_scenario("paper-5x5-inverse", seed=1, overrides=["seed=3"]).seed == 1


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (
            ["estimation.RR=0.05"],
            r"^paper-cic-5x5-inverse\.toml: estimation\.RR: unknown key.* \(--set estimation\.RR=0\.05\)$",
        ),
        (["estimation.R=-1"], r"estimation\.R: must be > 0, got -1\.0 \(--set estimation\.R=-1\)$"),
        (["duration_s=oops"], r"duration_s: expected a number, got str 'oops' \(--set duration_s=oops\)$"),
        (
            ["duration_s=10"],
            r"checkpoints_s\[2\]: must lie in \[0, duration_s=10\.0\], got 20\.0 \(--set duration_s=10\)",
        ),
        (
            ["evaders[9].theta=1"],
            r"^--set evaders\[9\]\.theta=1: evaders\[9\]: paper-cic-5x5-inverse\.toml has 5",
        ),
        (["seed.x=1"], r"^--set seed\.x=1: seed is not a table"),
        (["duration_s"], r"^--set 'duration_s': expected KEY=VALUE"),
        (["estimation.R=0.0.5"], r"^--set estimation\.R=0\.0\.5: '0\.0\.5' is not a TOML value"),
        (["a..b=1"], r"is not a dotted key path"),
    ],
)
def test_a_bad_override_is_named_like_a_bad_file(overrides: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_scenario("paper-cic-5x5-inverse", overrides=overrides)


def test_scenario_text_with_overrides_is_the_overridden_scenario() -> None:
    """What the world serves to the agents (up): loading it gives the overridden scenario."""
    o = ["estimation.R=0.05", "duration_s=12", "checkpoints_s=[1.0]"]
    text = scenario_text("paper-cic-5x5-inverse", o)
    assert loads_scenario(text, "paper-cic-5x5-inverse.toml") == load_scenario(
        "paper-cic-5x5-inverse", overrides=o
    )
    assert scenario_text("paper-cic-5x5-inverse") == scenario_text("paper-cic-5x5-inverse", ())


def test_overrides_reach_the_network_and_faults_tables() -> None:
    """Issue 9's `--set network.drop=0.2`: the fault tables are scenario fields like any other."""
    s = load_scenario(
        "paper-cic-5x5-inverse",
        overrides=[
            "network.drop=0.2",
            "network.latency_ms=20",
            'faults=[{kind = "kill", herder = 2, at_s = 5.0}]',
        ],
    )
    assert s.network is not None and s.network.drop == 0.2 and s.network.latency_ms == 20.0
    assert [(f.kind, f.herder, f.at_s) for f in s.faults] == [("kill", 2, 5.0)]
    with pytest.raises(ConfigError) as ei:
        load_scenario(
            "paper-cic-5x5-inverse",
            overrides=["network.drop=1.5", 'faults=[{kind = "kil", herder = 2, at_s = 100.0}]'],
        )
    assert [f for f, _ in ei.value.problems] == ["network.drop", "faults[0].kind", "faults[0].at_s"]
    assert "did you mean 'kill'?" in str(ei.value)


def test_the_estimation_scope_defaults_to_full_and_local_is_refused_by_the_agents() -> None:
    from cic_swarm.agent.herder import HerderCore

    full = loads_scenario(GOOD + "\n[estimation]\n", "t.toml")
    assert full.estimation is not None and full.estimation.scope == "full"
    local = loads_scenario(GOOD + '\n[estimation]\nscope = "local"\nreach_margin_m = 0.5\n', "t.toml")
    assert local.estimation is not None and local.estimation.scope == "local"
    assert local.estimation.reach_margin_m == 0.5
    with pytest.raises(
        ConfigError, match=r"t\.toml: estimation\.scope = 'local' runs only in `cic-swarm bench local`"
    ):
        HerderCore(local, 0)
