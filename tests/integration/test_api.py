"""The Python API as the README shows it: `from cic_swarm import run_sim, load_scenario`, the README's pandas
example run as written, and timeseries.npz documented array by array (name, shape, unit)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text(encoding="utf-8")


def _section(title: str) -> str:
    start = README.index(f"### {title}\n")
    return README[start : README.index("\n##", start + 5)]


def test_the_api_is_importable_from_the_package_lazily() -> None:
    """`import cic_swarm` stays cheap (every command and child imports it); the API comes when used."""
    code = (
        "import sys, cic_swarm; assert 'cic_swarm.sim' not in sys.modules; "
        "from cic_swarm import run_sim, load_scenario, RunResult, RunInterrupted; "
        "import cic_swarm.sim as s; assert run_sim is s.run_sim; print(sorted(cic_swarm.__all__))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    with pytest.raises(ImportError):
        exec("from cic_swarm import no_such_thing", {})


def test_the_readme_pandas_example_runs_as_written() -> None:
    pytest.importorskip("pandas")  # in the test extra: this only skips outside it
    block = re.search(r"```python\n(.*?)```", _section("Python API"), re.S)
    assert block is not None
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 5
    ns: dict[str, object] = {}
    exec(compile(code, "README.md", "exec"), ns)
    errors = ns["errors"]
    result = ns["result"]
    assert errors.shape == (2001, 5) and list(errors.columns) == [f"evader {j}" for j in range(5)]  # type: ignore[attr-defined]
    assert errors.index.name == "t [s]" and errors.index[-1] == pytest.approx(20.0)  # type: ignore[attr-defined]
    assert errors.max(axis=1).iloc[-1] == pytest.approx(result.summary["final_error_max_m"])  # type: ignore[attr-defined]


def _documented() -> dict[str, tuple[str, str]]:
    """array → (shape, unit) from the README's timeseries.npz table."""
    rows = re.findall(r"^\| `(\w+)` \| (\([^)]*\)) \| ([^|]+) \|", _section("`timeseries.npz`"), re.M)
    return {name: (shape, unit.strip()) for name, shape, unit in rows}


def _shape(doc: str, dims: dict[str, int]) -> tuple[int, ...]:
    parts = [p.strip() for p in doc.strip("()").split(",") if p.strip()]
    return tuple(int(eval(p, {}, dims)) for p in parts)  # "K+1", "M", "2"


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper-cic-5x5-inverse", ["duration_s=1", "checkpoints_s=[]"]),
        (
            "paper-massive-50x5",
            ["duration_s=1", "checkpoints_s=[]", "herd.split_at_s=0.5", "bars.max_error_at=[]"],
        ),
    ],
)
def test_every_array_of_timeseries_npz_is_documented_with_its_shape(
    name: str, sets: list[str], tmp_path: Path
) -> None:
    from cic_swarm import load_scenario, run_sim

    sc = load_scenario(name, overrides=sets)
    run_sim(sc).write(tmp_path)
    ts = np.load(tmp_path / "timeseries.npz")
    doc = _documented()
    assert set(ts.files) <= set(doc), f"undocumented arrays: {sorted(set(ts.files) - set(doc))}"
    K = sc.steps
    every = 1 if sc.estimation is None else round(sc.estimation.comm_period_s / sc.dt_s)
    dims = {"K": K, "M": sc.M, "N": sc.N, "G": sc.M if sc.herd.control == "individual" else 2}
    dims["R"] = K // every + 1
    for a in ts.files:
        assert ts[a].shape == _shape(doc[a][0], dims), (a, ts[a].shape, doc[a][0])
        assert doc[a][1] in {"s", "m", "1", "tick"}, (a, doc[a][1])
    if sc.estimation is not None:
        assert set(doc) == set(ts.files)  # and nothing documented that the file does not hold
