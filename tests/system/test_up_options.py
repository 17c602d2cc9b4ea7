"""`up` hands its options to the child processes: --set reaches the world and every herder (they fetch the
overridden scenario from the world), --log-level / -v reaches their logs."""

from __future__ import annotations

import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import assert_same_numbers
from tests.system.conftest import CLI, load_summary, run_cli, wait_for, write_short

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


def _interrupt_when(args: list[str], log_line: str, tmp_path: Path) -> tuple[int, str]:
    """Start ``cic-swarm -v ARGS``, SIGINT it once its stderr (or the world's log) shows ``log_line``.

    The child gets SIGINT's default disposition whatever this process inherited: a suite started with ``&``
    by a non-interactive shell ignores SIGINT, and so would the child (`sim` then ran to its end, 15 s after
    the signal — seen in a clean-clone CI run started that way)."""
    err = tmp_path / "stderr.txt"
    with err.open("w") as fh:
        proc = subprocess.Popen(
            [*CLI, "-v", *args],
            stdout=subprocess.DEVNULL,
            stderr=fh,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    try:
        world_log = tmp_path / "out" / "logs" / "world.log"
        wait_for(
            lambda: log_line in err.read_text() or (world_log.exists() and log_line in world_log.read_text()),
            90.0,
            log_line,
        )
        proc.send_signal(signal.SIGINT)
        code = proc.wait(15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    return code, err.read_text()


@pytest.mark.parametrize("command", ["sim", "up"])
def test_ctrl_c_writes_a_partial_summary_and_says_so(command: str, tmp_path: Path) -> None:
    out = tmp_path / "out"
    # 300 s simulated: with the compiled core a 30 s sim can end (≈ 1 s) before the interrupt reaches it
    code, stderr = _interrupt_when(
        [command, "paper-cic-5x5-inverse", "--set", "duration_s=300", "--out", str(out), "--quiet"],
        "starts (lockstep)",
        tmp_path,
    )
    assert code == 130, stderr
    s = load_summary(out)
    assert s["complete"] is False and s["success"] is False
    assert 0.0 <= s["sim_time_s"] < 300.0
    assert re.search(rf"interrupted at t = {s['sim_time_s']:.2f} s of 300 s", stderr), stderr
    assert f'partial {out / "summary.json"} ("complete": false)' in stderr
    ts = np.load(out / "timeseries.npz")
    assert ts["t"][-1] == pytest.approx(s["sim_time_s"])
    if command == "up":  # every child's log says why it stopped
        for log in (out / "logs").glob("*.log"):
            assert "SIGTERM received, stopping" in log.read_text(), log.name
