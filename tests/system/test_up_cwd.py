"""`cic-swarm up` from a directory that holds an unrelated ``cic_swarm/`` folder: the children must import the
package the supervisor runs, never the folder in their working directory (``python -m`` would put the working
directory first on ``sys.path``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.system.conftest import load_summary, write_short

pytestmark = pytest.mark.system

DECOY_MARK = "wrong package: the decoy cic_swarm"


def _installed_cli() -> list[str]:
    """The command a user types: the console script (whose ``sys.path`` does not start with the working
    directory), or the same interpreter with ``-P`` where no script was installed."""
    script = Path(sys.executable).with_name("cic-swarm")
    return [str(script)] if script.is_file() else [sys.executable, "-P", "-m", "cic_swarm.cli"]


def _decoy(where: Path) -> Path:
    pkg = where / "cic_swarm"
    pkg.mkdir(parents=True)
    boom = f"raise SystemExit({DECOY_MARK!r} + ' from ' + __file__)\n"
    (pkg / "__init__.py").write_text(boom)
    (pkg / "cli.py").write_text(boom)
    return pkg


def test_up_children_ignore_a_cic_swarm_folder_in_the_working_directory(tmp_path: Path) -> None:
    cwd = tmp_path / "clone"
    decoy = _decoy(cwd)
    scenario = write_short(tmp_path, "paper-3x3-heterogeneous", 2.0)
    out = tmp_path / "out"
    env = {**os.environ, "COLUMNS": "120"}
    # relative PYTHONPATH entries would point into the decoy's directory for the parent too
    kept = [p for p in env.pop("PYTHONPATH", "").split(os.pathsep) if p and os.path.isabs(p)]
    if kept:
        env["PYTHONPATH"] = os.pathsep.join(kept)
    r = subprocess.run(
        [*_installed_cli(), "up", str(scenario), "--out", str(out), "--quiet"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    logs = {p.name: p.read_text(errors="replace") for p in sorted((out / "logs").glob("*.log"))}
    assert r.returncode in (0, 1), r.stdout + r.stderr + "".join(f"\n--- {k}\n{v}" for k, v in logs.items())
    assert set(logs) == {"router.log", "world.log", "herder-0.log", "herder-1.log", "herder-2.log"}
    for name, text in logs.items():
        assert DECOY_MARK not in text and str(decoy) not in text, f"{name}:\n{text}"
    assert DECOY_MARK not in r.stdout + r.stderr
    summary = load_summary(out)
    assert summary["herders"] == 3 and summary["sim_time_s"] == pytest.approx(2.0)
