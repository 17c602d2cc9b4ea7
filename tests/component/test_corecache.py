"""Readying the compiled core on a fresh install: the round's kernels compiled by a second process into its own
cache and adopted (cic_swarm.corecache), and every way that can fail falling back to compiling here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from cic_swarm import corecache
from cic_swarm.bench.ic import summary_difference
from cic_swarm.core import kernels
from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from cic_swarm.supervisor import child_env, compile_spawner

COLD_RUN = """
import json
from cic_swarm import corecache
from cic_swarm.core import kernels
from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim
from cic_swarm.supervisor import compile_spawner
sc = load_scenario("paper-cic-5x5-inverse", overrides=["duration_s=1.0", "checkpoints_s=[1.0]"])
corecache.ready(sc, compile_spawner())
stats = {n: (len(getattr(kernels, n).stats.cache_hits), len(getattr(kernels, n).stats.cache_misses))
         for n in ("codkf_round", "fusion_newton", "plant_step", "herder_plan")}
print(json.dumps({"stats": stats, "summary": run_sim(sc).summary}))
"""


def _run_fresh(cache: Path) -> dict[str, object]:
    env = child_env({**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    p = subprocess.run(
        [sys.executable, "-P", "-c", COLD_RUN], env=env, capture_output=True, text=True, timeout=900
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out: dict[str, object] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


def test_a_cold_cache_compiles_the_round_in_a_second_process(tmp_path: Path) -> None:
    before = set(Path(tempfile.gettempdir()).glob("cic-swarm-numba-*"))
    cold = _run_fresh(tmp_path)
    assert set(Path(tempfile.gettempdir()).glob("cic-swarm-numba-*")) == before  # its own cache: removed
    stats = cold["stats"]
    assert isinstance(stats, dict)
    # the round's kernels came from the cache (the second process's entries, adopted), the others compiled here
    assert stats["codkf_round"] == [1, 0] and stats["fusion_newton"] == [1, 0]
    assert stats["plant_step"][1] == 1 and stats["herder_plan"][1] == 1
    # ours now holds every entry: a second run loads them all
    warm = _run_fresh(tmp_path)
    assert all(hits == 1 and misses == 0 for hits, misses in warm["stats"].values())  # type: ignore[union-attr]
    # and the adopted machine code computes what this process's (compiled here, one after the other) does
    here = run_sim(
        load_scenario("paper-cic-5x5-inverse", overrides=["duration_s=1.0", "checkpoints_s=[1.0]"])
    ).summary
    for run in (cold, warm):
        assert summary_difference(_untimed(run["summary"]), _untimed(here)) == 0.0  # type: ignore[arg-type]


def _untimed(summary: Mapping[str, object]) -> dict[str, object]:
    from cic_swarm.bench.ic import TIMING_KEYS

    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


class _Fake:
    """A spawner whose second process does ``code`` (a Python one-liner) instead of compiling."""

    def __init__(self, code: str | None) -> None:
        self.code, self.calls = code, 0

    def __call__(self, names: Sequence[str], env: Mapping[str, str]) -> subprocess.Popen[str]:
        self.calls += 1
        if self.code is None:
            raise FileNotFoundError("no such interpreter")
        return subprocess.Popen(
            [sys.executable, "-c", self.code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )


@pytest.mark.parametrize(
    "code",
    [
        "import sys; sys.exit(3)",  # fails
        "print('not json')",  # says nothing usable
        "import json; print(json.dumps({'codkf_round': {'dir': '/nonexistent', 'files': ['x.nbi']}}))",  # wrong
        None,  # cannot be started
    ],
)
def test_a_second_process_that_fails_costs_only_time(
    code: str | None, caplog: pytest.LogCaptureFixture
) -> None:
    sc = load_scenario("paper-cic-5x5-inverse")
    fake = _Fake(code)
    core = corecache.ready(sc, fake, cold=True)
    assert fake.calls == 1 and core.name == "fast"
    assert {"codkf_round", "herder_plan", "plant_step", "nees"} <= kernels.prepared()
    assert "compiling here" in caplog.text or "could not" in caplog.text


def test_a_warm_cache_starts_no_second_process() -> None:
    fake = _Fake("import sys; sys.exit(3)")
    corecache.ready(load_scenario("paper-cic-5x5-inverse"), fake, cold=False)
    corecache.ready(load_scenario("paper-5x5-inverse"), fake)  # perfect information: no round to compile
    assert fake.calls == 0


def test_the_spawner_runs_the_hidden_compile_command() -> None:
    p = compile_spawner()(["nees"], dict(os.environ))
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    entries = json.loads(out)
    assert set(entries) == {"nees"} and entries["nees"]["files"][0].endswith(".nbi")
    assert corecache.cache_entries(kernels, ["nees"])["nees"]["files"][0] == entries["nees"]["files"][0]


def test_an_interrupt_while_compiling_here_ends_the_second_process(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _Fake("import time; time.sleep(600)")
    started: list[subprocess.Popen[str]] = []

    def spawn(names: Sequence[str], env: Mapping[str, str]) -> subprocess.Popen[str]:
        started.append(fake(names, env))
        return started[-1]

    def interrupted(name: str) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(kernels, "prepare", interrupted)
    with pytest.raises(KeyboardInterrupt):
        corecache.ready(load_scenario("paper-cic-5x5-inverse"), spawn, cold=True)
    (child,) = started
    assert child.returncode is not None and child.returncode != 0  # killed, not waited for
