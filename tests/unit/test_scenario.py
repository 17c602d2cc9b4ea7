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
