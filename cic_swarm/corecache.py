"""The compiled core readied before a run — on a fresh install, in two processes at once.

A run's kernels (:func:`cic_swarm.core.backend.run_kernels`) are compiled once per install into numba's cache:
≈ 35 s of CPU for the default CIC run, which one after the other is most of a newcomer's first ``cic-swarm
up``. :func:`ready` loads the run's smallest kernel first; when that was not in the cache (a fresh install, or
``kernels.py`` edited), the round's kernels — about half of the compile — are compiled by a second process
while this one compiles the others, and this one then loads them.

The second process writes into a cache directory of its own, never into ours: numba numbers a function's
cache entries in one index file per function, and the two halves compile shared helpers (``_cholesky``, say)
for different argument types, so two processes saving one helper's index at once could pair an entry with
another's code. A public kernel's entry holds the machine code of the helpers it calls, so copying the round
kernels' own entries (index and data files, each by a write to a temporary name and a rename) into our cache
is enough. Whatever goes wrong there — the child fails or times out, numba's cache layout is not the one
read here — only costs time: the kernels not adopted are compiled in this process, as before.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from cic_swarm.core.backend import CoreBackend
from cic_swarm.scenario import Scenario

__all__ = ["SECOND_PROCESS", "Spawn", "adopt", "cache_entries", "compile_and_report", "ready"]

_log = logging.getLogger(__name__)

SECOND_PROCESS = frozenset({"codkf_round", "codkf_round_qn"})
"""The kernels compiled by the second process (with the kernels they call): the round, ≈ half of the
default run's compile (fusion_newton 9.7 s, codkf_round 8.5 s of CPU, against 16 s for all the others)."""

CHILD_TIMEOUT_S = 900.0
"""How long :func:`ready` waits for the second process (then compiles what is missing itself)."""

Spawn = Callable[[Sequence[str], Mapping[str, str]], "subprocess.Popen[str]"]
"""(kernel names, environment) → the second process, started: ``cic-swarm compile-kernels NAMES`` with its
stdout and stderr piped (the supervisor's :func:`~cic_swarm.supervisor.compile_spawner` builds it, so that it
runs the parent's very code)."""


def ready(scenario: Scenario, spawn: Spawn, *, cold: bool | None = None) -> CoreBackend:
    """``scenario.core_backend()`` with its kernels compiled or loaded — the round's by a second process when
    the cache turns out cold (``cold``: decide that instead of probing, for tests)."""
    if scenario.core != "fast":
        return scenario.core_backend()
    from cic_swarm.core import kernels

    names = scenario.run_kernels
    second = [n for n in names if n in SECOND_PROCESS]
    first = [n for n in names if n not in SECOND_PROCESS]
    if not second or not first:
        return scenario.core_backend()
    if cold is None:
        if set(names) <= kernels.prepared():
            return scenario.core_backend()
        probe = first[-1]  # the NEES or the IC law: small, a second or two to compile
        kernels.prepare(probe)
        cold = bool(getattr(kernels, probe).stats.cache_misses)
    if cold:
        _compile_beside(kernels, first, second, spawn)
    return scenario.core_backend()


def _compile_beside(kernels: Any, first: Sequence[str], second: Sequence[str], spawn: Spawn) -> None:
    """``first`` compiled here while a child compiles ``second`` into its own cache; then its entries adopted."""
    tmp = tempfile.mkdtemp(prefix="cic-swarm-numba-")
    try:
        try:
            child = spawn(second, {**os.environ, "NUMBA_CACHE_DIR": tmp})
        except OSError as exc:
            _log.warning("could not start the second compiling process (%s): compiling here", exc)
            return
        _log.info("compiling %s here and %s in process %d", ", ".join(first), ", ".join(second), child.pid)
        try:
            for name in first:
                kernels.prepare(name)
        except BaseException:  # a Ctrl-C or a failure here: the child's work is moot, do not wait for it
            child.kill()
            child.communicate()
            raise
        out, err = _finish(child)
        if child.returncode != 0 or out is None:
            _log.warning(
                "the second compiling process failed (exit %s): compiling here\n%s", child.returncode, err
            )
            return
        try:
            adopted = adopt(json.loads(out), kernels)
        except (OSError, ValueError, KeyError, AttributeError) as exc:
            _log.warning("could not adopt the second process's kernels (%s): compiling here", exc)
            return
        _log.info("adopted the compiled %s", ", ".join(adopted))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _finish(child: subprocess.Popen[str]) -> tuple[str | None, str]:
    try:
        out, err = child.communicate(timeout=CHILD_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        child.kill()
        child.communicate()
        return None, f"no result after {CHILD_TIMEOUT_S:g} s"
    return out, err


def cache_entries(kernels: Any, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Where numba keeps each kernel's cache entry: its directory and file names (the index and its data)."""
    entries = {}
    for name in names:
        cache_file = getattr(kernels, name)._cache._cache_file
        folder, index = Path(cache_file._cache_path), cache_file._index_name
        data = sorted(p.name for p in folder.glob(cache_file._data_name_pattern.replace("{number:d}", "*")))
        entries[name] = {"dir": str(folder), "files": [index, *data]}
    return entries


def adopt(entries: Mapping[str, Mapping[str, Any]], kernels: Any) -> list[str]:
    """Copy the kernels' cache entries (:func:`cache_entries` of another cache) into this process's cache."""
    for name, entry in entries.items():
        mine = cache_entries(kernels, [name])[name]
        if mine["files"][0] != entry["files"][0]:
            raise KeyError(f"{name}: index {entry['files'][0]!r} is not this cache's {mine['files'][0]!r}")
        dest = Path(mine["dir"])
        dest.mkdir(parents=True, exist_ok=True)
        for fname in entry["files"][1:] + entry["files"][:1]:  # the index last: it names the data files
            tmp = dest / f"{fname}.tmp.{os.getpid()}"
            shutil.copyfile(Path(entry["dir"]) / fname, tmp)
            os.replace(tmp, dest / fname)
    return list(entries)


def compile_and_report(names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The second process's work: prepare ``names`` (and what they call) and say where their entries are."""
    from cic_swarm.core import kernels

    for name in names:
        kernels.prepare(name)
    return cache_entries(kernels, sorted(kernels.prepared()))
