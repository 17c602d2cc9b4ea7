"""The figures of `cic-swarm plot` say what they show: herders by id, evaders by model, references, the goal
before the split; checkpoints, settling, the references' start and the split marked; a NEES panel with its χ²
band; log axes with plain decimal tick labels; legends outside the data."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pytest

from cic_swarm.plot import figures, plot_run
from cic_swarm.scenario import load_scenario
from cic_swarm.sim import run_sim

RUNS = {
    "moving": (
        "paper-3x3-heterogeneous",
        ["duration_s=27", "checkpoints_s=[2.0, 12.0]", "bars.tracking_rms_m=0.5"]
        + [f"evaders[{j}].reference.start_s=5.0" for j in range(3)]
        + ["bars.max_error_at=[{t_s=4.0, below_m=0.01}]"],
    ),
    "split": (
        "paper-massive-50x5",
        ["duration_s=2", "checkpoints_s=[1.5]", "herd.split_at_s=1.0", "bars.max_error_at=[]"],
    ),
    "cic": ("paper-cic-5x5-inverse", ["duration_s=2", "checkpoints_s=[1.0]"]),
    "settled": ("paper-5x5-inverse", []),
}


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for key, (name, sets) in RUNS.items():
        d = tmp_path_factory.mktemp(key)
        run_sim(load_scenario(name, overrides=sets)).write(d)
        out[key] = d
    return out


def _labels(ax: Any) -> list[str]:
    legend = ax.get_legend()
    assert legend is not None
    return [t.get_text() for t in legend.get_texts()]


def _legend_outside(ax: Any) -> bool:
    fig = ax.figure
    fig.canvas.draw()
    box = ax.get_legend().get_window_extent()
    return bool(box.x0 >= ax.get_window_extent().x1)


def test_trajectories_name_herders_evader_models_references(run_dirs: dict[str, Path]) -> None:
    figs = figures(run_dirs["moving"])
    ax = figs["trajectories"].axes[0]
    labels = _labels(ax)
    assert {"herder 0", "herder 1", "herder 2", "inverse evader (2)", "exponential evader (1)"} <= set(labels)
    assert {"reference path x*(t)", "target (static phase)", "start: hollow", "end: filled"} <= set(labels)
    assert {"H0", "H1", "H2", "e0", "e1", "e2"} <= {t.get_text() for t in ax.texts}
    assert _legend_outside(ax)
    split = figures(run_dirs["split"])["trajectories"].axes[0]
    assert {"herd goal (before the split)", "sub-herd goals (after the split)", "herd centroid"} <= set(
        _labels(split)
    )
    plt.close("all")


def test_errors_mark_checkpoints_settling_reference_start_split_and_bars(run_dirs: dict[str, Path]) -> None:
    ax = figures(run_dirs["moving"])["errors"].axes[0]
    labels = _labels(ax)
    assert "evader 2 (exponential)" in labels and "max error at the checkpoints" in labels
    assert "references start moving at 5 s" in labels
    assert "bar: max error at 4 s < 0.01 m (missed)" in labels
    assert any(lab.startswith("tracking RMS window") for lab in labels)
    split = _labels(figures(run_dirs["split"])["errors"].axes[0])
    assert "split at 1 s" in split
    settled = _labels(figures(run_dirs["settled"])["errors"].axes[0])
    assert "settled (all below tolerance) at 17.08 s" in settled and "tolerance 0.05 m" in settled
    assert not any(lab.startswith("settled") for lab in labels)  # the short 3×3 run never settles
    plt.close("all")


def test_estimation_has_a_nees_panel_with_its_chi2_band_and_the_legend_off_the_data(
    run_dirs: dict[str, Path],
) -> None:
    fig = figures(run_dirs["cic"])["estimation"]
    rmse, nees = fig.axes
    assert "sensor noise std √R = 0.265 m" in _labels(rmse)
    assert {"95 % χ² band (consistent)", "expected: d = 20", "NEES averaged over herders"} <= set(
        _labels(nees)
    )
    assert _legend_outside(rmse) and _legend_outside(nees)
    for ax in (rmse, nees):  # log axes labelled alike: plain decimals, no mixed 10^n / m×10^n
        texts = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
        assert texts and all("$" not in t and "×" not in t for t in texts), texts
    plt.close("all")


def test_plot_writes_the_pngs(run_dirs: dict[str, Path]) -> None:
    paths = plot_run(run_dirs["cic"])
    assert [p.name for p in paths] == ["trajectories.png", "errors.png", "estimation.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
