"""The seeded fault model (core/faults.py) and its scenario tables: deterministic, independent per link."""

from __future__ import annotations

import numpy as np
import pytest

from cic_swarm.core.faults import WORLD, FaultSpec, LinkFaults, NetworkSpec
from cic_swarm.errors import ConfigError
from cic_swarm.scenario import loads_scenario, scenario_text

LOSSY = NetworkSpec(drop=0.2, latency_ms=20.0, jitter_ms=5.0, duplicate=0.1, apply_to=("info", "cmd"))


def fates(
    model: LinkFaults, family: str, sender: int, receiver: int, steps: range
) -> list[tuple[int, float]]:
    return [(f.copies, f.delay_s) for f in (model.fate(family, sender, receiver, k) for k in steps)]


def test_fate_is_a_function_of_seed_link_family_and_step() -> None:
    a, b = LinkFaults(3, LOSSY, (), 0.01), LinkFaults(3, LOSSY, (), 0.01)
    steps = range(0, 3000, 10)
    assert fates(a, "info", 0, 1, steps) == fates(b, "info", 0, 1, steps)
    # reversed order of asking gives the same answers (no hidden state)
    assert fates(a, "info", 0, 1, steps)[::-1] == fates(b, "info", 0, 1, steps[::-1])
    assert fates(a, "info", 0, 1, steps) != fates(LinkFaults(4, LOSSY, (), 0.01), "info", 0, 1, steps)


def test_links_and_families_are_independent_with_the_stated_rates() -> None:
    model = LinkFaults(0, LOSSY, (), 0.01)
    steps = range(20_000)
    lost = {
        link: np.array([model.fate(fam, *link, k).copies == 0 for k in steps])
        for fam, link in (("info", (0, 1)), ("info", (1, 0)), ("info", (0, 2)), ("cmd", (0, WORLD)))
        for link in [link]
    }
    rows = list(lost.values())
    for r in rows:
        assert r.mean() == pytest.approx(0.2, abs=0.015)
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            both = (rows[i] & rows[j]).mean()
            assert both == pytest.approx(0.04, abs=0.01)  # independent: P(both) = 0.2 · 0.2
    delays = np.array([model.fate("info", 0, 1, k).delay_s for k in steps])
    kept = delays[[model.fate("info", 0, 1, k).copies > 0 for k in steps]]
    assert kept.min() >= 0.015 - 1e-12 and kept.max() <= 0.025 + 1e-12
    assert kept.mean() == pytest.approx(0.020, abs=5e-4)
    dup = np.mean([model.fate("cmd", 2, WORLD, k).copies == 2 for k in steps])
    assert dup == pytest.approx(0.1 * 0.8, abs=0.01)  # duplicated if not lost


def test_families_not_listed_are_untouched_and_partitions_cut_gossip_between_groups() -> None:
    part = FaultSpec(kind="partition", at_s=1.0, duration_s=0.5, groups=((0, 1), (2, 3, 4)))
    model = LinkFaults(0, LOSSY, (part,), 0.01)
    assert all(model.fate("meas", WORLD, 1, k).copies == 1 for k in range(1000))
    assert model.fate("info", 0, 2, 100).cause == "partition"  # t = 1.0 s
    assert model.fate("info", 0, 2, 149).cause == "partition"
    assert model.fate("info", 0, 2, 150).cause != "partition"  # healed at 1.5 s
    assert model.fate("info", 0, 2, 99).cause != "partition"
    assert all(model.fate("info", 2, 4, k).cause != "partition" for k in range(100, 150))  # same group
    assert not LinkFaults(0, None, (), 0.01).active and LinkFaults(0, None, (part,), 0.01).active


BASE = scenario_text("paper-cic-5x5-inverse")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("[network]\ndrop = 1.0\n", "network.drop: must be a probability below 1"),
        ("[network]\nlatency_ms = -1\n", "network.latency_ms: must be ≥ 0"),
        ('[network]\napply_to = ["gossip"]\n', "network.apply_to[0]: must be one of info, cmd, meas"),
        ("[network]\ndropp = 0.1\n", "network.dropp: unknown key; did you mean 'drop'?"),
        ('[[faults]]\nkind = "explode"\nat_s = 1\n', "faults[0].kind: must be one of"),
        (
            '[[faults]]\nkind = "kill"\nat_s = 1\nherder = 7\n',
            "faults[0].herder: must be a herder id below 5",
        ),
        ('[[faults]]\nkind = "restart"\nat_s = 1\nherder = 1\n', "needs an earlier kill"),
        ('[[faults]]\nkind = "freeze"\nat_s = 1\nherder = 1\n', "faults[0].duration_s: missing"),
        ('[[faults]]\nkind = "kill"\nat_s = 99\nherder = 1\n', "faults[0].at_s: must be before duration_s"),
        (
            '[[faults]]\nkind = "partition"\nat_s = 1\nduration_s = 1\ngroups = [[0, 1], [2, 3]]\n',
            "faults[0].groups: must list every herder 0 … 4 exactly once",
        ),
        (
            '[[faults]]\nkind = "kill"\nat_s = 1\nherder = 1\ngroups = [[0]]\n',
            "a kill takes kind, at_s, herder",
        ),
    ],
)
def test_bad_fault_tables_name_the_field(extra: str, message: str) -> None:
    with pytest.raises(
        ConfigError, match=message.replace("?", r"\?").replace("[", r"\[").replace("]", r"\]")
    ):
        loads_scenario(BASE + extra, "f.toml")


def test_fault_tables_parse() -> None:
    sc = loads_scenario(
        BASE
        + "[network]\ndrop = 0.2\nlatency_ms = 20\njitter_ms = 5\napply_to = ['info', 'cmd']\n"
        + '[[faults]]\nkind = "kill"\nherder = 2\nat_s = 5.0\n'
        + '[[faults]]\nkind = "restart"\nherder = 2\nat_s = 8.0\n'
        + '[[faults]]\nkind = "partition"\nat_s = 10\nduration_s = 3\ngroups = [[0, 1], [2, 3, 4]]\n'
    )
    assert sc.network == NetworkSpec(drop=0.2, latency_ms=20.0, jitter_ms=5.0, apply_to=("info", "cmd"))
    assert [f.kind for f in sc.faults] == ["kill", "restart", "partition"]
    assert sc.faults[2].groups == ((0, 1), (2, 3, 4)) and sc.faults[2].end_s == 13.0
