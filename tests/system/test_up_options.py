"""`up` hands its options to the child processes: --set reaches the world and every herder (they fetch the
overridden scenario from the world), --log-level / -v reaches their logs."""

from __future__ import annotations

from pathlib import Path

import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.system.conftest import load_summary, run_cli, write_short

pytestmark = pytest.mark.system


def test_up_set_reaches_world_and_agents_and_verbose_reaches_their_logs(tmp_path: Path) -> None:
    path = write_short(tmp_path, "paper-cic-5x5-inverse", 2.0)
    sets = ["estimation.R=0.05", "estimation.init_std_m=2.0", "duration_s=1.5"]
    out = tmp_path / "up"
    args = [a for o in sets for a in ("--set", o)]
    r = run_cli(["-v", "up", str(path), *args, "--out", str(out), "--quiet"])
    assert r.returncode in (0, 1), r.stdout + r.stderr
    s = load_summary(out)
    assert s["sim_time_s"] == pytest.approx(1.5)
    assert s["estimation"]["noise_std_m"] == pytest.approx(0.05**0.5)  # the world ran the overridden scenario
    # and so did every herder: their estimates (prior 2 m, R = 0.05) equal sim's with the same overrides
    assert_same_numbers(run_sim(load_scenario(path, overrides=sets)).summary, s)
    logs = out / "logs"
    assert "INFO" in (logs / "world.log").read_text()
    for i in range(5):
        text = (logs / f"herder-{i}.log").read_text()
        assert f"herder {i}: scenario paper-cic-5x5-inverse from the world" in text and "INFO" in text
