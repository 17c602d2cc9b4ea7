"""Every wire schema of cic_swarm, each declared once, with one generic encoder and one strict decoder.

A message is a frozen dataclass whose fields are declared by field specs — ``k: int = uint(...)``,
``x: FloatArray = f64(("M", 2), ...)``, ``S = sym("D", ..., definite=True)`` — and all else follows from that
one declaration: the constructor's validation, ``encode()``, :func:`decode`, the checks against the
scenario's :class:`Limits`, and the tables of ``SCHEMA.md`` (:func:`schema_markdown`;
``python -m cic_swarm.transport.messages`` rewrites them).

Shapes use symbols. Upper-case ones are the scenario's (``M`` evaders, ``N`` herders, ``D`` = 2M + 2N, even
and >= 4), checked against :class:`Limits` when :func:`decode` is given them; lower-case ones (``n``, ``h``)
are bound by their first use. Either kind must agree wherever it recurs within one message.

Constructing a message validates everything that does not depend on the scenario and raises
``ValueError``/``TypeError`` naming the type and field (``tick.x: ...``); :func:`decode` raises only
:class:`~cic_swarm.errors.DecodeError`, whose ``reason`` is one of :data:`REJECT_REASONS`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Final, Literal, TypeAlias, TypeVar, cast, dataclass_transform, overload

import msgpack
import numpy as np
import numpy.typing as npt
from scipy.linalg.lapack import dpotrf as _potrf

from cic_swarm.core.errors import REASON_MEANINGS, REJECT_REASONS
from cic_swarm.core.kalman import InfoPair
from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.transport.keys import validate_run

__all__ = [
    "INFO_CAPACITY",
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "REJECT_REASONS",
    "SCHEMA_VERSION",
    "Command",
    "HerderStatus",
    "Info",
    "Limits",
    "Measurement",
    "Message",
    "Roster",
    "ScenarioDoc",
    "Start",
    "Stop",
    "SubInfo",
    "Tick",
    "WorldStatus",
    "decode",
    "peek",
    "schema_markdown",
    "to_jsonable",
    "write_schema",
]

SCHEMA_VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 4 * 1024 * 1024
"""Larger payloads are rejected before parsing (the largest real message, Info at d = 110, is ~100 kB)."""
INFO_CAPACITY: Final = 1024
"""Information pairs a process holds undelivered (the oldest is dropped beyond): 10 rounds of 100 herders, at
most 1024 × :data:`MAX_PAYLOAD_BYTES` in memory under a flood (the transport refuses larger messages)."""
MAX_ENTITIES: Final = 10_000
"""Bound on herder ids (and twice it on entity indices) when no :class:`Limits` are given."""
MAX_DIM: Final = 4 * MAX_ENTITIES
"""Bound on every array dimension and list length."""
MAX_INT: Final = 2**53
"""Integers (ticks, rounds, counts) must be in [0, 2**53): exact in a float64 / JavaScript number."""
MAX_SHORT_STR: Final = 1024
MAX_TOML_CHARS: Final = 1_000_000
MAX_DETAIL_ITEMS: Final = 64
MODE_PATTERN: Final = r"[a-z][a-z0-9_]{0,31}"
"""A stepping mode is a short registered name (the registry lives with the runtime, not on the wire)."""

FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.int64]
WorldState = Literal["waiting", "running", "done", "failed"]
WORLD_STATES: Final[tuple[str, ...]] = ("waiting", "running", "done", "failed")
RunMode: TypeAlias = str
"""A stepping mode name matching :data:`MODE_PATTERN`."""
DetailValue: TypeAlias = float | str | None
Payload: TypeAlias = bytes | bytearray | memoryview
Dims: TypeAlias = dict[str, tuple[int, str]]
"""Symbol -> (its size, the field that bound it), while one message is checked."""

_LITTLE: Final = sys.byteorder == "little"
_REQUIRED: Final[Any] = dataclasses.MISSING


@dataclasses.dataclass(frozen=True)
class Limits:
    """The sizes a scenario fixes, against which :func:`decode` checks every message.

    Parameters
    ----------
    evaders
        M, the number of evaders (>= 1).
    herders
        N, the number of herders (>= 1).
    """

    evaders: int
    herders: int

    def __post_init__(self) -> None:
        for name in ("evaders", "herders"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_ENTITIES:
                raise ConfigError(f"Limits.{name} must be an int in [1, {MAX_ENTITIES}], got {value!r}")

    @property
    def entities(self) -> int:
        """M + N: the number of entity indices a measurement may carry."""
        return self.evaders + self.herders

    @property
    def d(self) -> int:
        """2M + 2N: the dimension of the stacked state ξ = [x; u]."""
        return 2 * self.entities


@dataclasses.dataclass(frozen=True)
class _Size:
    """A size the scenario fixes: a shape symbol (M, N, D) or the bound of an id (N, M+N)."""

    what: str
    of: Callable[[Limits], int]
    cap: int
    """The bound of an id below this size when no limits are given."""
    even_from: int = 0
    """If > 0, the size must be even and at least this (the state dimension)."""


_SCENARIO: Final[Mapping[str, _Size]] = {
    "M": _Size("M evaders", lambda lim: lim.evaders, MAX_ENTITIES),
    "N": _Size("N herders", lambda lim: lim.herders, MAX_ENTITIES),
    "M+N": _Size("M + N entities", lambda lim: lim.entities, 2 * MAX_ENTITIES),
    "D": _Size("D = 2M + 2N", lambda lim: lim.d, MAX_DIM, even_from=4),
}


class _Unfit(Exception):
    """A value that does not fit the scenario's :class:`Limits` (reason ``limits``; not a ValueError)."""


def _bind(dims: Dims, limits: Limits | None, key: str, pattern: str, sym: str, size: int) -> None:
    """Bind the symbol ``sym`` to ``size`` in this message, or check it against its earlier binding."""
    seen = dims.get(sym)
    if seen is not None:
        if seen[0] != size:
            raise ValueError(f"shape {pattern} has {sym} = {size}, but {seen[1]} has {sym} = {seen[0]}")
        return
    if size > MAX_DIM:
        raise ValueError(f"shape {pattern} has {sym} = {size}, more than {MAX_DIM}")
    scenario = _SCENARIO.get(sym)
    if scenario is not None:
        if scenario.even_from and (size < scenario.even_from or size % 2):
            raise ValueError(f"shape {pattern} has {sym} = {size}: {scenario.what} must be even and >= 4")
        if limits is not None and size != scenario.of(limits):
            want = f"{scenario.of(limits)} ({scenario.what})"
            raise _Unfit(f"shape {pattern} has {sym} = {size}, but the scenario has {want}")
    dims[sym] = (size, key)


def _below(limits: Limits | None, bound: str | None, value: int) -> None:
    """Check an id against the scenario size it is declared below, if limits are given."""
    if bound is not None and limits is not None and value >= _SCENARIO[bound].of(limits):
        raise _Unfit(f"{value} out of range [0, {_SCENARIO[bound].of(limits)}) ({_SCENARIO[bound].what})")


def _frozen_layout(a: np.ndarray[Any, Any]) -> bool:
    return not a.flags.writeable and a.flags.c_contiguous


def _frozen(a: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _finite(flat: np.ndarray[Any, Any]) -> bool:
    """Whether every entry of a 1-D array is finite (count_nonzero costs half of ``.all()``)."""
    return bool(np.count_nonzero(np.isfinite(flat)) == flat.size)


def _first_bad(flat: np.ndarray[Any, Any]) -> int:
    return int(np.flatnonzero(~np.isfinite(flat))[0])


def _retyped(exc: Exception, message: str) -> Exception:
    """A TypeError or ValueError like ``exc``, with a message that says where it happened."""
    return (TypeError if isinstance(exc, TypeError) else ValueError)(message)


# ---------------------------------------------------------------------------------------------------------
# Field specs
# ---------------------------------------------------------------------------------------------------------
class _Field:
    """A field spec: checks a Python value, reads one from the wire map, packs it, and describes itself.

    ``key`` is its attribute and wire name and ``path`` where a message holds its value (``pair.c`` in a
    group), both set when the message class is declared; ``wire`` and ``rule`` are its SCHEMA.md columns.
    """

    key = path = wire = rule = ""
    below: str | None = None
    """The scenario size (``N``, ``M+N``) an id must be below."""

    def __init__(self, doc: str, default: Any = _REQUIRED, **options: Any) -> None:
        self.doc, self.default = doc, default
        vars(self).update(options)

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> Any:
        """The canonical ``value``: ValueError or TypeError if invalid, _Unfit if not the scenario's."""
        raise NotImplementedError

    def read(self, raw: Any, dims: Dims, limits: Limits | None) -> Any:
        """The value of the msgpack object ``raw`` (a scalar is read as the constructor checks it)."""
        return self.check(raw, dims, limits)

    def pack(self, value: Any) -> Any:
        """The msgpack object of ``value`` (this one, ``value`` itself, stays out of the compiled encoder)."""
        return value


class _Int(_Field):
    hi = MAX_INT

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> int:
        out: int = value
        if type(value) is not int:
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"expected an int, got {type(value).__name__}")
            out = int(value)
        if not 0 <= out < self.hi:
            raise ValueError(f"{out} out of range [0, {self.hi})")
        _below(limits, self.below, out)
        return out


class _Real(_Field):
    ge: float | None = None
    gt: float | None = None
    nullable = False

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> float | None:
        if value is None and self.nullable:
            return None
        out: float = value
        if type(value) is not float:
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise TypeError(f"expected a float, got {type(value).__name__}")
            out = float(value)
        if not math.isfinite(out):
            raise ValueError(f"{out} is not finite")
        if self.gt is not None and out <= self.gt:
            raise ValueError(f"{out} must be > {self.gt:g}")
        if self.ge is not None and out < self.ge:
            raise ValueError(f"{out} must be >= {self.ge:g}")
        return out


class _Text(_Field):
    max_len = MAX_SHORT_STR
    choices: tuple[str, ...] = ()
    pattern: str | None = None

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> str:
        if not isinstance(value, str):
            raise TypeError(f"expected a str, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise ValueError(f"{len(value)} characters, more than {self.max_len}")
        if self.choices and value not in self.choices:
            raise ValueError(f"{value!r} is not one of {self.choices}")
        if self.pattern is not None and not re.fullmatch(self.pattern, value):
            raise ValueError(f"{value!r} does not match {self.pattern}")
        return value


class _Ids(_Field):
    below = "N"
    length: str | None = None
    min_len = 0

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> tuple[int, ...]:
        if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
            raise TypeError(f"expected an array of ints, got {type(value).__name__}")
        if not self.min_len <= len(value) <= MAX_DIM:
            raise ValueError(f"has {len(value)} entries, must have {self.min_len} to {MAX_DIM}")
        for j, item in enumerate(value):
            if type(item) is bool or not isinstance(item, int | np.integer) or not 0 <= item < MAX_ENTITIES:
                raise ValueError(f"entry {j} = {item!r:.20} is not an id in [0, {MAX_ENTITIES})")
        out = tuple(map(int, value))
        if len(set(out)) != len(out):
            raise ValueError(f"has duplicate entries: {list(out)}")
        if self.length is not None:
            _bind(dims, limits, self.key, f"({self.length},)", self.length, len(out))
        if out:
            _below(limits, self.below, max(out))
        return out


class _Detail(_Field):
    def check(self, value: Any, dims: Dims, limits: Limits | None) -> dict[str, DetailValue]:
        if not isinstance(value, Mapping):
            raise TypeError(f"expected a map of str to float | str | None, got {type(value).__name__}")
        if len(value) > MAX_DETAIL_ITEMS:
            raise ValueError(f"has {len(value)} entries, more than {MAX_DETAIL_ITEMS}")
        out: dict[str, DetailValue] = {}
        for key, item in value.items():
            spec = _TEXT if isinstance(item, str) else _FLOAT
            try:
                out[_KEY.check(key, dims, None)] = None if item is None else spec.check(item, dims, None)
            except (ValueError, TypeError) as exc:
                raise _retyped(exc, f"[{key!r:.70}]: {exc}") from None
        return out


_KEY: Final = _Text("", max_len=64)
_TEXT: Final = _Text("")
_FLOAT: Final = _Real("")


def _array_map(raw: Any, keys: frozenset[str], dtype: str) -> bytes:
    """The ``data`` of a wire array map, after checking its keys and dtype."""
    if type(raw) is not dict:
        raise TypeError(f"expected an array map {{{', '.join(sorted(keys))}}}, got {type(raw).__name__}")
    if raw.keys() != keys:
        raise ValueError(f"array map must have exactly the keys {sorted(keys)}, got {sorted(map(str, raw))}")
    if raw["dtype"] != dtype:
        raise ValueError(f"dtype must be {dtype!r}, got {raw['dtype']!r:.40}")
    if type(raw["data"]) is not bytes:
        raise TypeError(f"array data must be msgpack bin, got {type(raw['data']).__name__}")
    data: bytes = raw["data"]
    return data


class _Array(_Field):
    """A dense ``<f8`` array (finite) or ``<i8`` array (unique ids ``below`` a size) of a symbolic shape."""

    def __init__(self, doc: str, default: Any, dtype: str, shape: tuple[int | str, ...], below: str | None):
        pattern = "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"
        rule = "finite" if dtype == "<f8" else f"unique, each < {below}"
        super().__init__(doc, default, below=below, wire=f"`{dtype}` {pattern}", rule=rule)
        self.dtype, self.shape, self.pattern = dtype, shape, pattern
        self.fixed = tuple((i, size) for i, size in enumerate(shape) if isinstance(size, int))
        self.symbols = tuple((i, sym) for i, sym in enumerate(shape) if isinstance(sym, str))
        self.np_dtype = np.dtype(np.float64 if dtype == "<f8" else np.int64)

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> np.ndarray[Any, Any]:
        a = value  # read-only, C-contiguous, of the dtype (decoded, or another message's): kept as it is
        if type(a) is not np.ndarray or a.dtype != self.np_dtype or not _frozen_layout(a):
            a = np.asarray(value)
            if a.dtype.kind not in ("fiu" if self.dtype == "<f8" else "iu") and a.size:
                kind = "a real numeric" if self.dtype == "<f8" else "an integer"
                raise TypeError(f"expected {kind} array, got dtype {a.dtype}")
            a = _frozen(np.array(a, dtype=self.np_dtype, copy=True))
        self._check(a, a.reshape(-1), dims, limits)
        return a

    def _check(self, a: npt.NDArray[Any], flat: npt.NDArray[Any], dims: Dims, limits: Limits | None) -> None:
        shape = a.shape
        if len(shape) != len(self.shape) or (self.fixed and any(shape[i] != n for i, n in self.fixed)):
            raise ValueError(f"must have shape {self.pattern}, got {shape}")
        for i, sym in self.symbols:
            _bind(dims, limits, self.key, self.pattern, sym, shape[i])
        if self.dtype == "<f8":
            if not _finite(flat):
                raise ValueError(f"has a non-finite value at flat index {_first_bad(flat)}")
        elif a.size:
            lo, hi, cap = int(a.min()), int(a.max()), _SCENARIO[self.below or "M+N"].cap
            if lo < 0 or hi >= cap:
                raise ValueError(f"has a value out of range [0, {cap}): min {lo}, max {hi}")
            if np.unique(a).size != a.size:
                raise ValueError("has duplicate values")
            _below(limits, self.below, hi)

    def read(self, raw: Any, dims: Dims, limits: Limits | None) -> np.ndarray[Any, Any]:
        data, shape = _array_map(raw, _DENSE, self.dtype), raw["shape"]
        if type(shape) is not list or len(shape) != len(self.shape):
            raise ValueError(f"shape must be a list of {len(self.shape)} ints, got {shape!r:.80}")
        for n in shape:
            if type(n) is not int or not 0 <= n <= MAX_DIM:
                raise ValueError(f"shape {shape!r:.80} has an invalid dimension {n!r:.20}")
        if len(data) != 8 * math.prod(shape):
            raise ValueError(f"data has {len(data)} bytes, shape {shape} needs {8 * math.prod(shape)}")
        flat = np.frombuffer(data, dtype=self.dtype)
        a = flat.reshape(shape)
        self._check(a, flat, dims, limits)
        return a

    def pack(self, value: Any) -> Any:
        data = value.tobytes() if _LITTLE else value.astype(self.dtype).tobytes()
        return {"dtype": self.dtype, "shape": list(value.shape), "data": data}


_DENSE: Final = frozenset({"dtype", "shape", "data"})
_SYM: Final = frozenset({"dtype", "sym", "data"})
_GATHER_MAX: Final = 512
"""Largest order whose (n, n) gather map is cached; larger matrices are mirrored through their mask."""


@functools.lru_cache(maxsize=16)
def _upper(n: int) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.intp]]:
    """The upper-triangle mask of order n (True row by row, as on the wire) and the (n, n) gather map."""
    mask = np.triu(np.ones((n, n), dtype=bool))
    rows, cols = np.nonzero(mask)
    gather = np.empty((n, n), dtype=np.intp)
    gather[rows, cols] = gather[cols, rows] = np.arange(rows.size)
    return _frozen(mask), _frozen(gather)


def _mask(n: int) -> npt.NDArray[np.bool_]:
    return _upper(n)[0] if n <= _GATHER_MAX else np.triu(np.ones((n, n), dtype=bool))


class _Sym(_Array):
    """A symmetric float64 matrix of order ``dim`` sent as its upper triangle: PSD, or positive definite."""

    def __init__(self, doc: str, dim: str, definite: bool) -> None:
        super().__init__(doc, _REQUIRED, "<f8", (dim, dim), None)
        self.dim, self.definite, self.wire = dim, definite, f"sym `<f8` {self.pattern}"
        self.rule = "positive definite" if definite else "positive semi-definite"

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> FloatArray:
        a: FloatArray = super().check(value, dims, limits)
        if not np.array_equal(a, a.T):  # mirror the upper triangle (what is sent) if nearly symmetric
            asym = float(np.abs(a - a.T).max())
            if asym > 1e-9 * max(1.0, float(np.abs(a).max())):
                raise ValueError(f"is not symmetric (max |A - A^T| = {asym:.3g})")
            a = _frozen(np.triu(a) + np.triu(a, 1).T)
        self._definite(a)
        return a

    def read(self, raw: Any, dims: Dims, limits: Limits | None) -> FloatArray:
        data, n = _array_map(raw, _SYM, "<f8"), raw["sym"]
        if type(n) is not int or not 0 <= n <= MAX_DIM:
            raise ValueError(f"sym must be a matrix order in [0, {MAX_DIM}], got {n!r:.20}")
        if len(data) != 4 * n * (n + 1):
            raise ValueError(f"sym data has {len(data)} bytes, the triangle of n={n} needs {4 * n * (n + 1)}")
        packed = np.frombuffer(data, dtype="<f8")
        if not _finite(packed):
            raise ValueError(f"has a non-finite value at packed index {_first_bad(packed)}")
        _bind(dims, limits, self.key, self.pattern, self.dim, n)
        if n <= _GATHER_MAX:
            a: FloatArray = packed[_upper(n)[1]]  # one gather: exactly symmetric
        else:  # the transpose's upper triangle is the lower one, in the same order
            a = np.empty((n, n))
            a[_mask(n)] = a.T[_mask(n)] = packed
        a.setflags(write=False)
        self._definite(a)
        return a

    def _definite(self, a: FloatArray) -> None:
        if self.definite:  # LAPACK directly: no wrapper, no copy back
            if a.size and _potrf(a, lower=True, clean=False)[1] != 0:
                raise ValueError("must be positive definite (Cholesky failed)")
        elif a.size and a.diagonal().min() < 0.0:
            raise ValueError("must be positive semi-definite (negative diagonal entry)")

    def pack(self, value: Any) -> Any:
        upper = value[_mask(value.shape[0])]
        data = upper.tobytes() if _LITTLE else upper.astype("<f8").tobytes()
        return {"dtype": "<f8", "sym": value.shape[0], "data": data}


class _Group(_Field):
    """One attribute of type ``kind`` that travels as the flat wire fields ``parts``, rebuilt by ``make``."""

    def __init__(self, doc: str, kind: type, make: Callable[..., Any], parts: dict[str, _Field]) -> None:
        super().__init__(doc)
        self.kind, self.make, self.parts = kind, make, tuple(parts.values())
        for key, part in parts.items():
            part.key = key

    def check(self, value: Any, dims: Dims, limits: Limits | None) -> Any:
        if not isinstance(value, self.kind):
            raise TypeError(f"expected {self.kind.__name__}, got {type(value).__name__}")
        old, new = [getattr(value, part.key) for part in self.parts], []
        for part, item in zip(self.parts, old, strict=True):
            try:
                new.append(part.check(item, dims, limits))
            except (ValueError, TypeError) as exc:
                raise _retyped(exc, f"{part.key} {exc}") from None
        return value if all(a is b for a, b in zip(old, new, strict=True)) else self.make(*new)


# The field specifiers (dataclass_transform): each makes a spec, typed Any for ``k: int = uint(...)``.
def uint(doc: str, *, below: str | None = None, default: Any = _REQUIRED) -> Any:
    """An int in [0, 2**53), or an id below a scenario size (``below="N"``: a herder id < N)."""
    hi, rule = (MAX_INT, "") if below is None else (_SCENARIO[below].cap, f"< {below}")
    return _Int(doc, default, below=below, hi=hi, wire="int", rule=rule)


def real(
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    nullable: bool = False,
    default: Any = _REQUIRED,
) -> Any:
    """A finite float (an int is accepted), >= ``ge`` or > ``gt`` if given, or None if ``nullable``."""
    rule = (f"> {gt:g}" if gt is not None else "" if ge is None else f"≥ {ge:g}") + " or nil" * nullable
    return _Real(doc, default, ge=ge, gt=gt, nullable=nullable, wire="float", rule=rule)


def text(
    doc: str,
    *,
    max_len: int = MAX_SHORT_STR,
    choices: Sequence[str] = (),
    pattern: str = "",
    default: Any = _REQUIRED,
) -> Any:
    """A str of at most ``max_len`` characters, one of ``choices`` or matching ``pattern`` if given."""
    rule = (
        "one of " + ", ".join(f"`{c}`" for c in choices)
        if choices
        else f"matches `{pattern}`" * bool(pattern)
    )
    rule = rule or ("" if max_len == MAX_SHORT_STR else f"≤ {max_len:_} characters".replace("_", " "))
    options = {"max_len": max_len, "choices": tuple(choices), "pattern": pattern or None}
    return _Text(doc, default, wire="str", rule=rule, **options)


def ids(doc: str, *, length: str | None = None, min_len: int = 0) -> Any:
    """A list of unique herder ids (< N), of the length symbol ``length`` if given."""
    rule = f"{'' if length is None else f'({length},) '}unique, each < N{', non-empty' if min_len else ''}"
    return _Ids(doc, length=length, min_len=min_len, wire="array of int", rule=rule)


def detail(doc: str, *, default: Any = _REQUIRED) -> Any:
    """A small map of str to float, str or None."""
    rule = f"≤ {MAX_DETAIL_ITEMS} str keys (≤ 64 characters) to float, str or nil"
    return _Detail(doc, default, wire="map", rule=rule)


def f64(shape: tuple[int | str, ...], doc: str, *, default: Any = _REQUIRED) -> Any:
    """A finite float64 array of the symbolic ``shape``."""
    return _Array(doc, default, "<f8", shape, None)


def i64(shape: tuple[int | str, ...], doc: str, *, below: str) -> Any:
    """An int64 array of unique values below a scenario size (``below="M+N"``: entity indices)."""
    return _Array(doc, _REQUIRED, "<i8", shape, below)


def sym(dim: str, doc: str, *, definite: bool) -> Any:
    """A symmetric (dim, dim) float64 matrix: positive definite if ``definite``, else PSD (diagonal >= 0)."""
    return _Sym(doc, dim, definite)


def group(kind: type, make: Callable[..., Any], doc: str, **parts: Any) -> Any:
    """An attribute of type ``kind`` sent as the flat fields ``parts``, rebuilt by ``make(*parts)``."""
    return _Group(doc, kind, make, parts)


# ---------------------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------------------
def _default_maker(f: dataclasses.Field[Any]) -> Callable[[], Any] | None:
    if f.default is not dataclasses.MISSING:
        return functools.partial(_same, f.default)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory
    return None


def _same(value: Any) -> Any:
    return value


def _equal(a: Any, b: Any) -> bool:
    return bool(np.array_equal(a, b) if isinstance(a, np.ndarray) or isinstance(b, np.ndarray) else a == b)


def _jsonable(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else list(value) if type(value) is tuple else value


def _encoder(type_name: str, leaves: tuple[_Field, ...]) -> Callable[[Any], bytes]:
    """The ``encode`` of a message class: one msgpack map display of its wire fields, in wire order.

    Compiled from the declaration as ``dataclasses`` compiles ``__init__``: as fast as one written by hand.
    """
    env: dict[str, Any] = {"packb": msgpack.packb}
    items = [f"'v': {SCHEMA_VERSION}", f"'type': {type_name!r}", "'run': self.run"]
    for j, leaf in enumerate(leaves):
        value = f"self.{leaf.path}"
        if type(leaf).pack is not _Field.pack:
            env[f"pack{j}"] = leaf.pack
            value = f"pack{j}({value})"
        items.append(f"{leaf.key!r}: {value}")
    exec(f"def encode(self):\n    return packb({{{', '.join(items)}}}, use_bin_type=True)", env)
    encode: Callable[[Any], bytes] = env["encode"]
    encode.__doc__ = _Message.encode.__doc__
    return encode


def _trusted_maker(cls: type[Any]) -> Callable[..., Any]:
    """The ``trusted`` constructor of a message class: keyword arguments straight into the instance's
    ``__dict__``, a default for each field left out (the shared one, or a fresh one from its factory).

    Compiled from the declaration as :func:`_encoder` is; anything else — a missing or an unknown field —
    goes to :meth:`_Message._trusted_slowly`, which names it. (Its own names start with ``__``, which no
    field's does.)
    """
    env: dict[str, Any] = {
        "__new": object.__new__,
        "__missing": _REQUIRED,
        "__slowly": cls._trusted_slowly,
        "__cls": cls,
    }
    params, checks, stores = [], [], []
    for j, (name, make) in enumerate(cls._DEFAULTS.items()):
        if name.startswith("__"):
            raise TypeError(f"{cls.__name__}: a field name may not start with '__' ({name!r})")
        if make is None:  # required
            params.append(f"{name}=__missing")
            checks.append(f"{name} is __missing")
        elif name in cls._SHARED:
            env[f"__d{j}"] = cls._SHARED[name]
            params.append(f"{name}=__d{j}")
        else:  # a fresh default per message
            env[f"__f{j}"] = make
            params.append(f"{name}=__missing")
            stores.append(f"    if {name} is __missing:\n        {name} = __f{j}()")
        stores.append(f"    __values[{name!r}] = {name}")
    given = ", ".join(f"{name!r}: {name}" for name in cls._DEFAULTS)
    test = " or ".join(["__unknown", *checks])
    body = [
        f"def trusted(*, {', '.join(params)}, **__unknown):",
        f"    if {test}:",
        f"        return __slowly({{**{{{given}}}, **__unknown}})",
        "    __msg = __new(__cls)",
        "    __values = __msg.__dict__",
        *stores,
        "    return __msg",
    ]
    exec("\n".join(body), env)
    trusted: Callable[..., Any] = env["trusted"]
    trusted.__doc__ = _Message.trusted.__doc__
    return trusted


class _ReaderSource:
    """The source of one message class's compiled fast reader (see :func:`_reader`), leaf by leaf.

    ``body`` checks the structure, sizes and scalars; ``late`` runs after one finiteness check of all the
    message's float data (the gathers and factorisations of the symmetric matrices); every failed check is
    ``return None``. ``env`` holds the names the source uses.
    """

    def __init__(self) -> None:
        self.env: dict[str, Any] = {
            "__fb": np.frombuffer, "__f8": np.dtype("<f8"), "__i8": np.dtype("<i8"), "__unique": np.unique,
            "__isfinite": math.isfinite, "__finite": _finite, "__join": b"".join, "__DENSE": _DENSE,
            "__SYM": _SYM, "__upper": _upper, "__potrf": _potrf,
        }  # fmt: skip
        self.body: list[str] = []
        self.late: list[str] = []
        self.floats: list[str] = []  # the names of the float data buffers
        self.bound: dict[str, str] = {}  # shape symbol -> the name of its size

    def fail(self, cond: str, pad: str = "    ") -> None:
        self.body += [f"{pad}if {cond}:", f"{pad}    return None"]

    def size_of(self, symbol: str) -> str:
        """The name of the function of the limits that gives the scenario size ``symbol``."""
        name = "__of_" + symbol.replace("+", "_")
        self.env[name] = _SCENARIO[symbol].of
        return name

    def bind(self, sym: str, size: str) -> None:
        """The rules of :func:`_bind`: a symbol's first size binds it; a scenario size is the limits'."""
        if sym in self.bound:
            self.fail(f"{size} != {self.bound[sym]}")
            return
        name = self.bound[sym] = f"s{len(self.bound)}"
        self.body.append(f"    {name} = {size}")
        self.fail(f"{name} > {MAX_DIM}")
        scenario = _SCENARIO.get(sym)
        if scenario is not None:
            if scenario.even_from:
                self.fail(f"{name} < {scenario.even_from} or {name} % 2")
            self.fail(f"limits is not None and {name} != {self.size_of(sym)}(limits)")

    def below(self, value: str, symbol: str | None, pad: str = "    ", guard: str = "") -> None:
        """An id (``value``) below the scenario size ``symbol``, when the limits are given (and ``guard``)."""
        if symbol is not None:
            self.fail(f"{guard}limits is not None and {value} >= {self.size_of(symbol)}(limits)", pad)

    def leaf(self, j: int, leaf: Any) -> bool:
        """Add the checks of leaf ``j`` (its raw value ``r{j}``, its value ``v{j}``); False if not compiled."""
        r, v, kind = f"r{j}", f"v{j}", type(leaf)
        if kind is _Int:
            self.body.append(f"    {v} = {r}")
            self.fail(f"type({v}) is not int or not 0 <= {v} < {leaf.hi}")
            self.below(v, leaf.below)
        elif kind is _Real:
            test = f"type({v}) is not float or not __isfinite({v})"
            test += f" or {v} <= {leaf.gt!r}" if leaf.gt is not None else ""
            test += f" or {v} < {leaf.ge!r}" if leaf.ge is not None else ""
            self.body.append(f"    {v} = {r}")
            self.fail(f"{v} is not None and ({test})" if leaf.nullable else test)
        elif kind is _Text and not leaf.choices and leaf.pattern is None:
            self.body.append(f"    {v} = {r}")
            self.fail(f"type({v}) is not str or len({v}) > {leaf.max_len}")
        elif kind is _Ids:
            self.ids(r, v, leaf)
        elif kind is _Sym:
            self.sym(j, r, v, leaf)
        elif kind is _Array:
            self.array(j, r, v, leaf)
        else:  # a detail map, a text with choices or a pattern
            return False
        return True

    def ids(self, r: str, v: str, leaf: Any) -> None:
        self.fail(f"type({r}) is not list or not {leaf.min_len} <= len({r}) <= {MAX_DIM}")
        self.fail(f"not all(type(x) is int for x in {r})")
        self.body.append(f"    {v} = tuple({r})")
        self.fail(f"{v} and (min({v}) < 0 or max({v}) >= {MAX_ENTITIES}) or len(set({v})) != len({v})")
        if leaf.length is not None:
            self.bind(leaf.length, f"len({v})")
        self.below(f"max({v})", leaf.below, guard=f"{v} and ")  # (an empty list has no id to bound)

    def sym(self, j: int, r: str, v: str, leaf: Any) -> None:
        n = f"n{j}"
        self.fail(f"type({r}) is not dict or {r}.keys() != __SYM or {r}['dtype'] != '<f8'")
        self.body.append(f"    d{j}, {n} = {r}['data'], {r}['sym']")
        self.fail(f"type(d{j}) is not bytes or type({n}) is not int or not 0 <= {n} <= {_GATHER_MAX}")
        self.fail(f"len(d{j}) != 4 * {n} * ({n} + 1)")
        self.bind(leaf.dim, n)
        self.floats.append(f"d{j}")
        self.late += [f"    {v} = __fb(d{j}, __f8)[__upper({n})[1]]", f"    {v}.setflags(write=False)"]
        test = (
            f"__potrf({v}, lower=True, clean=False)[1] != 0"
            if leaf.definite
            else f"{v}.diagonal().min() < 0.0"
        )
        self.late += [f"    if {n} and {test}:", "        return None"]

    def array(self, j: int, r: str, v: str, leaf: Any) -> None:
        nd = len(leaf.shape)
        dims = [f"m{j}_{i}" for i in range(nd)]
        self.fail(f"type({r}) is not dict or {r}.keys() != __DENSE or {r}['dtype'] != {leaf.dtype!r}")
        self.body.append(f"    d{j}, h{j} = {r}['data'], {r}['shape']")
        self.fail(f"type(d{j}) is not bytes or type(h{j}) is not list or len(h{j}) != {nd}")
        self.body.append(f"    {', '.join(dims)}{',' * (nd == 1)} = h{j}")
        for dim, size in zip(dims, leaf.shape, strict=True):
            self.fail(f"type({dim}) is not int or not 0 <= {dim} <= {MAX_DIM}")
            if isinstance(size, int):
                self.fail(f"{dim} != {size}")
            else:
                self.bind(size, dim)
        self.fail(f"len(d{j}) != 8 * {' * '.join(dims)}")
        typed = f"__fb(d{j}, {'__f8' if leaf.dtype == '<f8' else '__i8'})"
        self.body.append(f"    {v} = {typed}" + ("" if nd == 1 else f".reshape({', '.join(dims)})"))
        if leaf.dtype == "<f8":
            self.floats.append(f"d{j}")
            return
        cap = _SCENARIO[leaf.below or "M+N"].cap
        self.body += [f"    if {v}.size:", f"        lo{j}, hi{j} = int({v}.min()), int({v}.max())"]
        self.fail(f"lo{j} < 0 or hi{j} >= {cap} or __unique({v}).size != {v}.size", pad="        ")
        self.below(f"hi{j}", leaf.below, pad="        ")

    def finite(self) -> list[str]:
        if not self.floats:
            return []
        data = self.floats[0] if len(self.floats) == 1 else f"__join(({', '.join(self.floats)},))"
        return [f"    if not __finite(__fb({data}, __f8)):", "        return None"]


def _reader(cls: type[Any]) -> Callable[[dict[str, Any], Limits | None], Any] | None:
    """The fast path of :meth:`_Message._from_wire` for a message class: its wire map's checks, compiled from
    the declaration as :func:`_encoder` is — the message if every rule holds, else None (and the generic
    reader, which names what is wrong, runs instead). It never accepts what the generic reader rejects
    (``tests/unit/test_messages.py`` compares them on valid and broken maps); it may leave a valid map to it
    (an int sent for a float, a matrix of order > 512). None for a class it cannot compile (a detail map, a
    class with checks of its own)."""
    generic = cast(Any, _Message._from_wire).__func__
    if getattr(getattr(cls, "_from_wire", None), "__func__", None) is not generic:
        return None  # checks of its own (SubInfo's ids and e = 2n), or of a base: the generic path only
    src, leaves = _ReaderSource(), cls.LEAVES
    if not all(src.leaf(j, leaf) for j, leaf in enumerate(leaves)):
        return None
    head = [f"    if len(wire) != {3 + len(leaves)}:", "        return None", "    try:"]
    head += [f"        r{j} = wire[{leaf.key!r}]" for j, leaf in enumerate(leaves)]
    head += ["    except KeyError:", "        return None"]
    groups = [spec for spec in cls.FIELDS if isinstance(spec, _Group)]
    parts = {id(part) for spec in groups for part in spec.parts}
    index = {id(leaf): j for j, leaf in enumerate(leaves)}
    store = ["    msg = __new(__cls)", "    values = msg.__dict__", "    values['run'] = wire['run']"]
    store += [f"    values[{leaf.key!r}] = v{j}" for j, leaf in enumerate(leaves) if id(leaf) not in parts]
    for g, spec in enumerate(groups):  # as the generic reader: the parts joined by the group's constructor
        src.env[f"__make{g}"] = spec.make
        store.append(
            f"    values[{spec.key!r}] = __make{g}({', '.join(f'v{index[id(p)]}' for p in spec.parts)})"
        )
    src.env.update({"__new": object.__new__, "__cls": cls})
    lines = ["def fast(wire, limits):", *head, *src.body, *src.finite(), *src.late, *store, "    return msg"]
    exec("\n".join(lines), src.env)
    fast: Callable[[dict[str, Any], Limits | None], Any] = src.env["fast"]
    return fast


_FIELDS_HEADING: Final = "\n\n    Fields\n    ------\n"
"""Where the generated field list starts in a message's docstring."""


@dataclass_transform(
    frozen_default=True,
    eq_default=False,
    field_specifiers=(uint, real, text, ids, detail, f64, i64, sym, group),
)
class _Declared:
    """Makes each subclass a frozen dataclass of the field specs in its body, and compiles its encoder."""

    TYPE: ClassVar[str] = ""
    """The ``type`` of the message on the wire."""
    FIELDS: ClassVar[tuple[_Field, ...]] = ()
    LEAVES: ClassVar[tuple[_Field, ...]] = ()
    """The wire fields, in wire order (a group's parts in its place)."""
    _GET: ClassVar[operator.attrgetter[Any]]
    """``run`` and the values of :attr:`LEAVES`, as a tuple."""
    _DEFAULTS: ClassVar[dict[str, Callable[[], Any] | None]] = {}
    """Every field → a maker of its default (None: required), for :meth:`_Message.trusted`."""
    _SHARED: ClassVar[dict[str, Any]] = {}
    """The defaults that are one shared value (every default of a declared field: an immutable value, or an
    array never mutated), filled in by :meth:`_Message.trusted` before the given values."""
    _FAST: ClassVar[Callable[[dict[str, Any], Limits | None], Any] | None] = None
    """The compiled fast path of decoding (:func:`_reader`), or None."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        specs = {key: spec for key, spec in vars(cls).items() if isinstance(spec, _Field)}
        for key, spec in specs.items():
            spec.key = spec.path = key
            if spec.default is _REQUIRED:
                delattr(cls, key)
            elif type(spec.default).__hash__ is None:  # an array or a dict: one shared, never mutated
                setattr(cls, key, dataclasses.field(default_factory=functools.partial(_same, spec.default)))
            else:
                setattr(cls, key, spec.default)
            for part in spec.parts if isinstance(spec, _Group) else ():
                part.path = f"{key}.{part.key}"
        dataclasses.dataclass(frozen=True, eq=False)(cls)
        if not specs:
            if cls._DEFAULTS:  # a subclass of a message: its own constructor and reader, of its own class
                setattr(cls, "trusted", staticmethod(_trusted_maker(cls)))  # noqa: B010
                cls._set_reader()
            return
        if undeclared := {f.name for f in dataclasses.fields(cast(Any, cls))} - {"run", *specs}:
            raise TypeError(f"{cls.__name__}: fields {sorted(undeclared)} have no field spec")
        cls.FIELDS = tuple(specs.values())
        cls.LEAVES = tuple(p for s in cls.FIELDS for p in (s.parts if isinstance(s, _Group) else (s,)))
        cls._GET = operator.attrgetter("run", *(leaf.path for leaf in cls.LEAVES))
        cls._DEFAULTS = {f.name: _default_maker(f) for f in dataclasses.fields(cast(Any, cls))}
        cls._SHARED = {
            name: make()
            for name, make in cls._DEFAULTS.items()
            if isinstance(make, functools.partial) and make.func is _same
        }
        setattr(cls, "encode", _encoder(cls.TYPE, cls.LEAVES))  # noqa: B010 (mypy: not a method assignment)
        setattr(cls, "trusted", staticmethod(_trusted_maker(cls)))  # noqa: B010 (the same)
        cls._set_reader()
        fields = "".join(f"    {spec.key}\n        {spec.doc}\n" for spec in cls.FIELDS)
        cls.__doc__ = f"{cls.__doc__ or ''}{_FIELDS_HEADING}{fields}"

    @classmethod
    def _set_reader(cls) -> None:
        """Compile the class's fast reader (:func:`_reader`) into :attr:`_FAST`."""
        fast = _reader(cls)
        cls._FAST = None if fast is None else staticmethod(fast)


class _Message(_Declared):
    """Base of the messages: the envelope, validation, equality comparing arrays, encode() and decoding."""

    run: str

    def __post_init__(self) -> None:
        values = self.__dict__
        values["run"] = validate_run(self.run)
        dims: Dims = {}
        for spec in self.FIELDS:
            try:
                values[spec.key] = spec.check(values[spec.key], dims, None)
            except (ValueError, TypeError) as exc:
                raise _retyped(exc, f"{self.TYPE}.{spec.key}: {exc}") from None

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(a, b) for a, b in zip(self._GET(self), self._GET(other), strict=True))

    @classmethod
    def trusted(cls: type[_M], **values: Any) -> _M:
        """A message of values its sender made itself from its own valid state — no checks, no copies.

        For the hot paths of the world and the agents (a tick, a command plan, a pair, a status per round):
        the receiver's :func:`decode` checks everything on the wire, and in one process (``sim``) the objects
        are handed over as they are. The arrays must not be mutated afterwards (the step logic never
        mutates an array in place). Fields left out take their defaults. (Each class compiles its own, from
        its declaration: :func:`_trusted_maker`.)
        """
        return cls._trusted_slowly(values)

    @classmethod
    def _trusted_slowly(cls: type[_M], values: dict[str, Any]) -> _M:
        """:meth:`trusted` of ``values`` (a field missing from them is :data:`_REQUIRED`): its defaults filled
        in, or a ``TypeError`` that names the missing or unknown fields."""
        values = {name: v for name, v in values.items() if v is not _REQUIRED}
        msg = object.__new__(cls)
        d = msg.__dict__
        if len(values) < len(cls._DEFAULTS):
            d.update(cls._SHARED)
        d.update(values)
        if d.keys() != cls._DEFAULTS.keys():
            for name, default in cls._DEFAULTS.items():
                if name not in d:
                    if default is None:
                        raise TypeError(f"{cls.__name__}.trusted: missing field {name!r}")
                    d[name] = default()
            if unknown := set(d) - set(cls._DEFAULTS):
                raise TypeError(f"{cls.__name__}.trusted: unknown fields {sorted(unknown)}")
        return msg

    def encode(self) -> bytes:
        """The msgpack bytes of this message (the layout is ``SCHEMA.md``); each class compiles its own."""
        raise NotImplementedError

    @classmethod
    def _from_wire(cls, wire: dict[str, Any], limits: Limits | None) -> Any:
        """The message of a map whose envelope is checked: each leaf read and checked once, no constructor."""
        msg = object.__new__(cls)
        values = msg.__dict__
        values["run"] = wire["run"]
        dims: Dims = {}
        for leaf in cls.LEAVES:
            raw = wire.get(leaf.key, _REQUIRED)
            if raw is _REQUIRED:
                raise DecodeError(f"{cls.TYPE}.{leaf.key}: missing field")
            try:
                values[leaf.key] = leaf.read(raw, dims, limits)
            except _Unfit as exc:
                raise DecodeError(f"{cls.TYPE}.{leaf.key}: {exc}", "limits") from None
            except (ValueError, TypeError) as exc:
                raise DecodeError(f"{cls.TYPE}.{leaf.key}: {exc}") from None
        if len(wire) != 3 + len(cls.LEAVES):
            extra = sorted(map(str, set(wire) - {"v", "type", "run"} - {leaf.key for leaf in cls.LEAVES}))
            raise DecodeError(f"{cls.TYPE}: unknown field(s) {extra}")
        for spec in cls.FIELDS:  # a group's parts were read as leaves: its trusted constructor joins them
            if isinstance(spec, _Group):
                values[spec.key] = spec.make(*(values.pop(part.key) for part in spec.parts))
        return msg


class Tick(_Message):
    """World -> all, every step whose commands are not yet in: the lockstep clock and the true positions.

    Perfect-information agents (scenarios without ``[estimation]``) control on ``x`` and ``u``; estimating
    agents use only ``k``/``t`` and the reference. The same schema is published on ``world/truth``.
    """

    TYPE: ClassVar[str] = "tick"
    k: int = uint("control step index (t = k dt)")
    t: float = real("simulated time, s", ge=0)
    x: FloatArray = f64(("M", 2), "true evader positions, m")
    u: FloatArray = f64(("N", 2), "true herder positions, m")
    x_ref: FloatArray = f64(("M", 2), "evader reference positions at t, m")
    xdot_ref: FloatArray = f64(("M", 2), "their velocities, m/s")


class Measurement(_Message):
    """World -> herder i: the noisy positions of the entities within its sensing radius at step k."""

    TYPE: ClassVar[str] = "meas"
    k: int = uint("control step of the measurement")
    herder: int = uint("the measuring herder i", below="N")
    indices: IntArray = i64(("n",), "entity indices: evader j is j, herder j is M + j", below="M+N")
    z: FloatArray = f64(("n", 2), "measured positions, m, row r of entity `indices[r]`")
    R: float = real("noise variance per coordinate, m² (R_i = R I)", gt=0)


class Info(_Message):
    """Herder i -> all, every communication round: its information pair (co-dkf.md §3, step 2)."""

    TYPE: ClassVar[str] = "info"
    round: int = uint("communication round number")
    herder: int = uint("the sender i", below="N")
    k: int = uint("the control step of the round")
    position: FloatArray = f64((2,), "the sender's own position estimate, m (kept by neighbours within d_c)")
    pair: InfoPair = group(
        InfoPair,
        InfoPair.trusted,
        "the information pair (c, C, s, S), flat on the wire",
        c=f64(("D",), "local measurement information c = Hᵀ R⁻¹ z"),
        C=sym("D", "C = Hᵀ R⁻¹ H", definite=False),
        s=f64(("D",), "prior information s = P̄⁻¹ ξ̄"),
        S=sym("D", "S = P̄⁻¹", definite=True),
    )

    @property
    def d(self) -> int:
        """The state dimension 2M + 2N."""
        return int(self.pair.c.shape[0])


class SubInfo(_Message):
    """Herder i -> herder j, every communication round of a local-estimation run (docs/scaling.md §4): i's
    information pair marginalised on the entities both estimate, with their ids.

    The receiver pads it onto its own entities (zero information elsewhere) and fuses it with
    ``core.local_estimator.local_update``. Its dimension is the shared one, 2n, not the scenario's D.
    """

    TYPE: ClassVar[str] = "subinfo"
    round: int = uint("communication round number")
    herder: int = uint("the sender i", below="N")
    to: int = uint("the receiver j", below="N")
    k: int = uint("the control step of the round")
    position: FloatArray = f64((2,), "the sender's own position estimate, m")
    ids: IntArray = i64(
        ("n",), "the shared entity ids, ascending: evader j is j, herder j is M + j", below="M+N"
    )
    pair: InfoPair = group(
        InfoPair,
        InfoPair.trusted,
        "the marginal information pair on `ids` (c, C, s, S), dimension e = 2n, flat on the wire",
        c=f64(("e",), "measurement information of the sender on `ids`, Hᵀ R⁻¹ z"),
        C=sym("e", "C = Hᵀ R⁻¹ H on `ids`", definite=False),
        s=f64(("e",), "s = S ξ̄[ids]"),
        S=sym("e", "S = (P̄[ids, ids])⁻¹, the inverse of the prior's sub-block", definite=True),
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if problem := self._inconsistent():
            raise ValueError(f"{self.TYPE}.{problem}")

    @classmethod
    def _from_wire(cls, wire: dict[str, Any], limits: Limits | None) -> Any:
        msg = super()._from_wire(wire, limits)
        if problem := msg._inconsistent():
            raise DecodeError(f"{cls.TYPE}.{problem}")
        return msg

    def _inconsistent(self) -> str | None:
        """What breaks the rules the field specs cannot say (ids ascending, e = 2n), or None."""
        n, e = int(self.ids.shape[0]), int(self.pair.c.shape[0])
        if e != 2 * n:
            return f"pair: dimension e = {e} must be twice the number of ids n = {n}"
        if n > 1 and bool(np.any(np.diff(self.ids) <= 0)):
            return f"ids: must be ascending, got {self.ids.tolist()}"
        return None


_EMPTY_PLAN: Final = _frozen(np.zeros((0, 2)))
"""The plan of a command that covers its own step only (shared, read-only)."""


class Command(_Message):
    """Herder i -> world: the velocity u̇_i to apply at control step k, and its plan after k.

    An estimating herder learns nothing new between two communication rounds — its commands there follow from
    its estimate and its own prediction alone — so it sends the whole stretch to the next round at once, and
    the world applies each row at its step. A later command overrides an earlier one for the same step.
    """

    TYPE: ClassVar[str] = "cmd"
    k: int = uint("the control step of `udot`")
    herder: int = uint("the commanded herder i", below="N")
    udot: FloatArray = f64((2,), "velocity command for step k, m/s")
    plan: FloatArray = f64(("h", 2), "the commands for steps k+1 … k+h (h ≥ 0), m/s", default=_EMPTY_PLAN)

    @property
    def steps(self) -> int:
        """How many control steps this command covers (1 + the plan's length)."""
        return 1 + int(self.plan.shape[0])


class HerderStatus(_Message):
    """Herder i -> monitors: a summary of its estimate after step k."""

    TYPE: ClassVar[str] = "herder_status"
    k: int = uint("control step of the estimate")
    herder: int = uint("the reporting herder i", below="N")
    x_hat: FloatArray = f64(("M", 2), "estimated evader positions, m")
    u_hat: FloatArray = f64(("N", 2), "estimated herder positions, m")
    trace_P: float = real("trace of the estimate covariance, m² (0 for perfect-information agents)", ge=0)
    lam: FloatArray = f64(("n",), "fusion weights λ of the last round, aligned with `neighbours`")
    neighbours: Sequence[int] = ids("the last fusion set J_i (with i), in the order of `lam`", length="n")
    gap: float = real("optimality gap certificate of the last fusion (co-dkf.md §4)")
    solve_ms: float = real("wall time of the last fusion solve, ms", ge=0)
    rejected: int = uint("messages this herder rejected so far")
    nees: float | None = real(
        "NEES eᵀP⁻¹e against the tick's truth at round ticks (instrumentation for the verdict), else nil",
        ge=0,
        nullable=True,
        default=None,
    )
    missed_rounds: int = uint("rounds whose pairs did not all arrive before the deadline", default=0)
    gossip_age_ms: float = real("age of the oldest pair fused last round, from its tick, ms", ge=0, default=0)
    host: str = text("the machine the herder runs on (may be empty)", default="")


class WorldStatus(_Message):
    """World -> monitors: its state at step k, with free-form numeric or text details (e.g. metrics)."""

    TYPE: ClassVar[str] = "world_status"
    k: int = uint("control step")
    t: float = real("simulated time, s", ge=0)
    state: WorldState = text("the world's state", choices=WORLD_STATES)
    detail: Mapping[str, DetailValue] = detail("free-form details (e.g. metrics)", default={})


class Roster(_Message):
    """World -> all: the herders it steps with from step k on — whose commands (and round statuses) it waits
    for. Sent at the start and whenever it changes (a herder lost, or taken back); herders wait in a round
    only for the pairs of neighbours it lists."""

    TYPE: ClassVar[str] = "roster"
    k: int = uint("the control step from which the roster holds")
    live: Sequence[int] = ids("the live herders")


class Start(_Message):
    """CLI -> all: start the run in ``mode`` at wall time ``t0`` with these herders."""

    TYPE: ClassVar[str] = "start"
    mode: RunMode = text(
        "the stepping mode: a registered name (`lockstep`, `realtime`, …)", pattern=MODE_PATTERN
    )
    t0: float = real("wall-clock Unix time of the start, s", ge=0)
    herders: Sequence[int] = ids("the herders of the run", min_len=1)


class Stop(_Message):
    """CLI (or world) -> all: stop the run."""

    TYPE: ClassVar[str] = "stop"
    reason: str = text("why, for humans")


class ScenarioDoc(_Message):
    """World -> querier: the scenario TOML, the reply of the ``world/scenario`` queryable."""

    TYPE: ClassVar[str] = "scenario"
    toml: str = text("the scenario file", max_len=MAX_TOML_CHARS)


Message: TypeAlias = (
    Tick
    | Measurement
    | Info
    | SubInfo
    | Command
    | HerderStatus
    | WorldStatus
    | Roster
    | Start
    | Stop
    | ScenarioDoc
)
MESSAGE_TYPES: Final[Mapping[str, type[Message]]] = {
    c.TYPE: c
    for c in (
        Tick,
        Measurement,
        Info,
        SubInfo,
        Command,
        HerderStatus,
        WorldStatus,
        Roster,
        Start,
        Stop,
        ScenarioDoc,
    )
}

_M = TypeVar("_M", bound=_Message)


# ---------------------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------------------
def _unique_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate key in a msgpack map")
    return out


def _unpack(payload: object) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, got {type(payload).__name__}", "payload")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size == 0:
        raise DecodeError("empty payload", "payload")
    if size > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}", "payload")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, object_pairs_hook=_unique_map)
    # The one boundary with an untrusted third-party parser: it documents that "other exceptions can be
    # raised during unpacking", so everything it raises becomes a DecodeError here.
    except Exception as exc:
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}: {exc}", "payload") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"not a msgpack map (top level is {type(obj).__name__})", "payload")
    return obj


def _envelope(wire: dict[str, Any], run: str, expect: type[_Message] | None) -> type[Message]:
    """The message class of a decoded map, after checking its version, type and run id."""
    version = wire.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DecodeError(f"missing or non-integer version field 'v' (got {version!r:.40})", "version")
    if version != SCHEMA_VERSION:
        speaks = f"this build speaks v={SCHEMA_VERSION}"
        raise DecodeError(f"unsupported schema version v={version}; {speaks}", "version")
    type_name = wire.get("type")
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {type_name!r:.40}; known: {sorted(MESSAGE_TYPES)}", "type")
    if expect is not None and cls is not expect:
        raise DecodeError(f"expected a {expect.TYPE!r} message, got {type_name!r}", "type")
    if wire.get("run") != run:
        got = f"{wire.get('run')!r:.80}"
        raise DecodeError(f"{type_name}: run id mismatch: message is for run {got}, this is {run!r}", "run")
    return cls


def peek(payload: Payload) -> tuple[str, float | None, int | None] | None:
    """What a sample says it is, unchecked: its ``type``, ``t`` and ``k`` (each None where absent or not of
    its kind), or None if it is not a msgpack map within :data:`MAX_PAYLOAD_BYTES` — for a recorder, which
    writes every sample as sent and decodes later (:func:`decode` is the check)."""
    try:
        obj = _unpack(payload)
    except DecodeError:
        return None
    name, t, k = obj.get("type"), obj.get("t"), obj.get("k")
    return (
        name if isinstance(name, str) else "",
        t if isinstance(t, float) else None,
        k if isinstance(k, int) and not isinstance(k, bool) else None,
    )


@overload
def decode(payload: Payload, *, run: str, expect: type[_M], limits: Limits | None = None) -> _M: ...
@overload
def decode(payload: Payload, *, run: str, expect: None = None, limits: Limits | None = None) -> Message: ...
def decode(
    payload: Payload, *, run: str, expect: type[_Message] | None = None, limits: Limits | None = None
) -> _Message:
    """Decode and validate one message; raise :class:`DecodeError` saying what is wrong and why (``reason``).

    Parameters
    ----------
    payload
        The raw bytes of a sample (``bytes``, ``bytearray`` or ``memoryview``).
    run
        The run id the receiver belongs to; a message of another run is rejected.
    expect
        The message class the key carries (e.g. :class:`Info` on ``herder/*/info``); another type is
        rejected. ``None`` accepts any known type (monitors).
    limits
        The scenario's sizes; without them only internal consistency is checked.

    Raises
    ------
    DecodeError
        For every defect; its ``reason`` is one of :data:`REJECT_REASONS` (``payload``, ``version``,
        ``type``, ``run``, ``field``, ``limits``).
    """
    validate_run(run)
    wire = _unpack(payload)
    cls = _envelope(wire, run, expect)
    msg: _Message | None = cls._FAST(wire, limits) if cls._FAST is not None else None
    return cls._from_wire(wire, limits) if msg is None else msg


def to_jsonable(msg: Message) -> dict[str, Any]:
    """A JSON-serialisable view of ``msg`` (arrays as nested lists, symmetric matrices in full).

    Used by ``cic-swarm echo``; the keys are the wire field names plus the envelope ``v``, ``type``, ``run``.
    """
    values = msg._GET(msg)
    return {"v": SCHEMA_VERSION, "type": msg.TYPE, "run": values[0]} | {
        leaf.key: _jsonable(value) for leaf, value in zip(msg.LEAVES, values[1:], strict=True)
    }


# ---------------------------------------------------------------------------------------------------------
# SCHEMA.md: prose written by hand around blocks generated from the declarations
# ---------------------------------------------------------------------------------------------------------
SCHEMA_PATH: Final = Path(__file__).with_name("SCHEMA.md")
_BLOCK: Final = re.compile(r"(<!-- generated: (\w+)[^\n]*-->\n).*?(<!-- end generated -->)", re.DOTALL)


def _message_table(cls: type[Message]) -> str:
    prose = (cls.__doc__ or "").split(_FIELDS_HEADING)[0].replace("``", "`").split("\n\n")
    summary = "\n\n".join(" ".join(paragraph.split()) for paragraph in prose)
    rows = "".join(f"| `{leaf.key}` | {leaf.wire} | {leaf.rule} | {leaf.doc} |\n" for leaf in cls.LEAVES)
    head = "| field | type | rule | meaning |\n|---|---|---|---|\n"
    return f"### `{cls.TYPE}` ({cls.__name__})\n\n{summary}\n\n{head}{rows}"


def _blocks() -> dict[str, str]:
    limits = [
        ("payload", f"at most {MAX_PAYLOAD_BYTES // 2**20} MiB ({MAX_PAYLOAD_BYTES} bytes)"),
        ("*int*", "a msgpack integer in [0, 2⁵³) unless its rule says otherwise"),
        ("*float*", "a msgpack float64 (an integer is accepted), finite; nil only where its rule says so"),
        ("*str*", f"UTF-8 text of at most {MAX_SHORT_STR} characters unless its rule says otherwise"),
        ("array", f"every dimension (and the length of every list) at most {MAX_DIM}"),
    ]
    reasons = "".join(f"| `{r}` | {REASON_MEANINGS[r]} |\n" for r in REJECT_REASONS)
    return {
        "limits": "| what | rule |\n|---|---|\n" + "".join(f"| {what} | {rule} |\n" for what, rule in limits),
        "messages": "\n".join(map(_message_table, MESSAGE_TYPES.values())),
        "reasons": f"| `reason` | the payload… |\n|---|---|\n{reasons}",
    }


def schema_markdown(document: str | None = None) -> str:
    """``SCHEMA.md`` (or ``document``) with each generated block rewritten from the declarations.

    The prose is written by hand in the file; a block, from ``<!-- generated: NAME -->`` to
    ``<!-- end generated -->``, is generated: ``limits``, ``messages`` (a table per type) and ``reasons``.
    """
    text = SCHEMA_PATH.read_text(encoding="utf-8") if document is None else document
    blocks, found = _blocks(), []

    def fill(m: re.Match[str]) -> str:
        found.append(m[2])
        return m[1] + blocks.get(m[2], "") + m[3]

    out = _BLOCK.sub(fill, text)
    if sorted(found) != sorted(blocks):
        raise ValueError(f"SCHEMA.md must hold each generated block {sorted(blocks)} once, found {found}")
    return out


def write_schema(path: Path | None = None) -> bool:
    """Rewrite the generated blocks of ``SCHEMA.md`` (or of ``path``); whether anything changed.

    ``python -m cic_swarm.transport.messages`` calls it (it takes no arguments and prints nothing).
    """
    path = SCHEMA_PATH if path is None else path
    old = path.read_text(encoding="utf-8")
    new = schema_markdown(old)
    if new != old:
        path.write_text(new, encoding="utf-8")
    return new != old


if __name__ == "__main__":
    write_schema()
