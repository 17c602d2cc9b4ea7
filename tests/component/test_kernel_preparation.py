"""The fast core compiles (or loads) only what a run calls, before the run: ``Scenario.core_backend`` prepares
:func:`cic_swarm.core.backend.run_kernels`, and a run then reaches no other kernel — followed on real runs of
the CIC scenarios (Newton and quasi-Newton rounds) and of a perfect-information one."""

from __future__ import annotations

import threading

import numba
import numpy as np
import pytest

from cic_swarm.agent.main import warm_up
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


@pytest.mark.parametrize("name", ["paper-cic-5x5-inverse", "paper-5x5-inverse"])
def test_a_herder_process_warms_up_on_the_kernels_of_its_run(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``warm_up`` (a herder process, before it joins) runs the run's own path: on a fresh install it must not
    compile kernels the run never calls (each herder process would)."""
    monkeypatch.setattr(backend, "_FAST", [])
    sc = loads_scenario(short(name, 1.0), name)
    core = sc.core_backend()
    assert isinstance(core, backend.FastCore)
    prepared = {n for n in vars(core._k) if n in kernels.SIGNATURES}
    warm_up(sc, 0, "run-test")
    reached = {n for n in vars(core._k) if n in kernels.SIGNATURES}
    assert reached == prepared, f"warm_up reached kernels the run does not call: {sorted(reached - prepared)}"


def _twice(x: np.ndarray) -> np.ndarray:
    return 2.0 * x


def test_a_kernel_prepared_from_many_threads_at_once_compiles_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Herders run as threads of one process in tests: six threads preparing one fresh kernel at once (it is
    compiled for ≈ 0.1 s, uncached) must all get it, compiled once — not "compilation disabled" for the
    threads that come after the first has compiled and closed it."""
    fresh = numba.njit(cache=False)(_twice)
    monkeypatch.setitem(vars(kernels), "_test_twice", fresh)
    monkeypatch.setitem(kernels.SIGNATURES, "_test_twice", numba.float64[::1](numba.float64[::1]))
    errors: list[BaseException] = []
    barrier = threading.Barrier(6)

    def go() -> None:
        try:
            barrier.wait(timeout=60)
            np.testing.assert_array_equal(kernels.prepare("_test_twice")(np.ones(3)), 2.0)
        except BaseException as exc:  # (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    kernels._PREPARED.discard("_test_twice")
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)
    assert len(fresh.signatures) == 1
