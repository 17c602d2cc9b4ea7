"""The fast core compiles (or loads) only what a run calls, before the run: ``Scenario.core_backend`` prepares
:func:`cic_swarm.core.backend.run_kernels`, and a run then reaches no other kernel — followed on real runs of
the CIC scenarios (Newton and quasi-Newton rounds) and of a perfect-information one."""

from __future__ import annotations

import pytest

from cic_swarm.core import backend, kernels
from cic_swarm.scenario import loads_scenario
from cic_swarm.sim import run_sim
from tests.component.test_lockstep_memory import short


@pytest.mark.parametrize(
    ("name", "duration", "overrides"),
    [
        (
            "paper-cic-5x5-inverse",
            1.0,
            (),
        ),  # the default: stretches in one call, exact-Newton rounds (d = 20)
        ("paper-cic-5x5-exponential", 1.0, ()),
        ("paper-cic-5x5-inverse", 1.0, ('estimation.linearisation="full_jacobian"',)),  # step by step
        ("cic-massive-50x5", 0.3, ()),  # centroid IC step by step, quasi-Newton rounds (d = 110)
        ("paper-5x5-inverse", 1.0, ()),  # perfect information
        ("massive-50x5-exact-centroid", 0.3, ()),
    ],
)
def test_a_run_calls_only_the_kernels_prepared_for_it(
    name: str, duration: float, overrides: tuple[str, ...], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(backend, "_FAST", [])  # a fresh core: its kernels namespace records every first use
    text = short(name, duration).replace("split_at_s = 60.0", f"split_at_s = {duration / 2}")
    sc = loads_scenario(text, name, overrides=overrides)
    core = sc.core_backend()
    assert isinstance(core, backend.FastCore)
    prepared = {n for n in vars(core._k) if n in kernels.SIGNATURES}
    dim, estimates = 2 * (sc.M + sc.N), sc.estimation is not None
    assert prepared == set(backend.run_kernels(dim, estimates=estimates, stretch=sc.fused_stretch))
    run_sim(sc)
    reached = {n for n in vars(core._k) if n in kernels.SIGNATURES}
    assert reached == prepared, (
        f"the run reached kernels not prepared before it: {sorted(reached - prepared)}"
    )
