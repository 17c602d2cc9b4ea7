""":func:`cic_swarm.core.kernels.prepare`: a kernel is compiled for its one signature when first prepared (not
at import), the public kernels it calls are prepared before it (:data:`~cic_swarm.core.kernels.CALLS`, checked
against the sources), and a prepared kernel takes writeable arrays without compiling another version."""

from __future__ import annotations

import inspect
import re

import numpy as np
import pytest

from cic_swarm.core import kernels

_CALL = re.compile(r"(?<![\w.])([A-Za-z_]\w*)\(")


def _called(name: str, seen: set[str]) -> set[str]:
    """The public kernels that kernel or helper ``name`` calls, through any chain of the module's helpers."""
    source = inspect.getsource(getattr(kernels, name).py_func)
    body = source.split(":\n", 1)[1]  # past the signature line(s)
    found: set[str] = set()
    for callee in set(_CALL.findall(body)) - seen:
        obj = getattr(kernels, callee, None)
        if obj is None or not hasattr(obj, "py_func"):
            continue  # numpy, math, builtins
        seen.add(callee)
        if callee in kernels.SIGNATURES:
            found.add(callee)
        found |= _called(callee, seen)
    return found


@pytest.mark.parametrize("name", sorted(kernels.SIGNATURES))
def test_calls_lists_the_public_kernels_each_kernel_reaches(name: str) -> None:
    assert _called(name, {name}) == set(kernels.CALLS.get(name, ())), name


def test_the_calls_table_names_kernels() -> None:
    for name, callees in kernels.CALLS.items():
        assert name in kernels.SIGNATURES
        assert set(callees) <= set(kernels.SIGNATURES)


def test_a_prepared_kernel_has_its_one_signature_and_converts_writeable_arrays() -> None:
    k = kernels.prepare("clip_speeds")
    assert kernels.prepare("clip_speeds") is k  # once per process
    assert [str(s) for s in k.signatures] == [str(kernels.SIGNATURES["clip_speeds"].args)]
    udot = np.array([[3.0, 4.0], [0.1, 0.0]])  # writeable: converts to the read-only signature
    out = k(udot, 1.0)
    np.testing.assert_allclose(out, [[0.6, 0.8], [0.1, 0.0]])
    assert len(k.signatures) == 1  # no second version compiled
    with pytest.raises(TypeError):
        k(udot.astype(np.float32), 1.0)  # compilation is disabled: the backend converts such arrays


def test_prepare_names_only_kernels() -> None:
    with pytest.raises(KeyError, match="not a kernel"):
        kernels.prepare("_cholesky")
