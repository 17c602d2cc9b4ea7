"""cic_swarm — reference runtime for distributed multi-robot herding (Implicit Control + CO-DKF).

The Python API (README, *Python API*)::

    from cic_swarm import load_scenario, run_sim
    result = run_sim(load_scenario("paper-cic-5x5-inverse", overrides=["duration_s=10"]))
    result.summary["final_error_max_m"], result.timeseries()["output_err"]

Every matrix here is small (10×10 to 110×110) and every process already owns a core, so threaded BLAS only
adds contention: under load, OpenBLAS threads made a 100×100 solve ~100× slower (``cic-swarm bench ic``).
Unless the caller chose otherwise, BLAS runs single-threaded (effective when cic_swarm is imported before
numpy, as in the ``cic-swarm`` command and its child processes).
"""

from __future__ import annotations

import os as _os
from typing import TYPE_CHECKING, Any

for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

if TYPE_CHECKING:
    from cic_swarm.scenario import Scenario, load_scenario, loads_scenario
    from cic_swarm.sim import RunInterrupted, RunResult, run_sim

# The API is imported when first used, so that `import cic_swarm` (every command, every child process)
# stays cheap: run_sim pulls in the whole runtime, load_scenario numpy.
_API = {
    "load_scenario": "cic_swarm.scenario",
    "loads_scenario": "cic_swarm.scenario",
    "Scenario": "cic_swarm.scenario",
    "run_sim": "cic_swarm.sim",
    "RunResult": "cic_swarm.sim",
    "RunInterrupted": "cic_swarm.sim",
}
__all__ = [
    "RunInterrupted",
    "RunResult",
    "Scenario",
    "__version__",
    "load_scenario",
    "loads_scenario",
    "run_sim",
]


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cic_swarm' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
