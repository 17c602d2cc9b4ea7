"""Every wire schema of cic_swarm, with one validating decoder.

The full schema, written for a client in any language, is ``cic_swarm/transport/SCHEMA.md``; this docstring is
the short form.

A message is a msgpack map with string keys::

    {"v": 1, "type": "<type>", "run": "<run id>", <fields...>}

Arrays are maps ``{"dtype": "<f8" | "<i8", "shape": [n0, n1, ...], "data": <bin>}`` holding the C-order
little-endian bytes; symmetric matrices are ``{"dtype": "<f8", "sym": n, "data": <bin>}`` holding the
n(n+1)/2 entries of the upper triangle, row by row (``A[0,0], A[0,1], ..., A[0,n-1], A[1,1], ...``).

=================  =====================  ================================================================
type               class                  fields (M evaders, N herders, d = 2M + 2N)
=================  =====================  ================================================================
``tick``           :class:`Tick`          k, t, x (M,2), u (N,2), x_ref (M,2), xdot_ref (M,2)
``meas``           :class:`Measurement`   k, herder, indices (n,) int, z (n,2), R
``info``           :class:`InfoPair`      round, herder, k, position (2,), c (d,), C sym d, s (d,), S sym d
``cmd``            :class:`Command`       k, herder, udot (2,)
``herder_status``  :class:`HerderStatus`  k, herder, x_hat (M,2), u_hat (N,2), trace_P, lam (n,),
                                          neighbours [int]*n, gap, solve_ms, rejected, nees | nil,
                                          missed_rounds, gossip_age_ms
``world_status``   :class:`WorldStatus`   k, t, state, detail {str: float | str | nil}
``start``          :class:`Start`         mode, t0, herders [int]
``stop``           :class:`Stop`          reason
``scenario``       :class:`ScenarioDoc`   toml
=================  =====================  ================================================================

Constructing a message validates everything that does not depend on the scenario (types, shapes relative to
each other, finite values, ranges) and raises ``ValueError``/``TypeError``; :func:`decode` additionally
checks the version, the run id, unknown or missing fields, and, given :class:`Limits`, every size and index
against the scenario. :func:`decode` raises only :class:`~cic_swarm.errors.DecodeError`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Final, Literal, TypeAlias, TypeVar, cast, overload

import msgpack
import numpy as np
import numpy.typing as npt
from scipy.linalg.lapack import dpotrf as _potrf

from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.transport.keys import validate_run

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "Command",
    "HerderStatus",
    "InfoPair",
    "Limits",
    "Measurement",
    "Message",
    "ScenarioDoc",
    "Start",
    "Stop",
    "Tick",
    "WorldStatus",
    "decode",
    "to_jsonable",
]

SCHEMA_VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 4 * 1024 * 1024
"""Larger payloads are rejected before parsing (the largest real message, InfoPair at d = 110, is ~100 kB)."""
MAX_ENTITIES: Final = 10_000
"""Bound on M, N and any array length when no :class:`Limits` are given."""
MAX_INT: Final = 2**53
"""Integers (ticks, rounds, counts) must be in [0, 2**53): exact in a float64 / JavaScript number."""
MAX_SHORT_STR: Final = 1024
MAX_TOML_CHARS: Final = 1_000_000
MAX_DETAIL_ITEMS: Final = 64

FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.int64]
WorldState = Literal["waiting", "running", "done", "failed"]
WORLD_STATES: Final[tuple[str, ...]] = ("waiting", "running", "done", "failed")
RunMode = Literal["lockstep", "realtime"]
RUN_MODES: Final[tuple[str, ...]] = ("lockstep", "realtime")
DetailValue: TypeAlias = float | str | None
Payload: TypeAlias = bytes | bytearray | memoryview

_F8: Final = "<f8"
_I8: Final = "<i8"
_ENVELOPE: Final = frozenset({"v", "type", "run"})


@dataclass(frozen=True)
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


# ---------------------------------------------------------------------------------------------------------
# Field coercion used by the constructors (ValueError / TypeError; decode() turns them into DecodeError).
# ---------------------------------------------------------------------------------------------------------
def _int(name: str, value: object, *, lo: int = 0, hi: int = MAX_INT) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    out = int(value)
    if not lo <= out < hi:
        raise ValueError(f"{name}={out} out of range [{lo}, {hi})")
    return out


def _float(name: str, value: object, *, lo: float = -math.inf, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a float, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name}={out} is not finite")
    if positive and out <= 0.0:
        raise ValueError(f"{name}={out} must be > 0")
    if out < lo:
        raise ValueError(f"{name}={out} must be >= {lo}")
    return out


def _str(name: str, value: object, *, max_len: int = MAX_SHORT_STR, choices: Sequence[str] = ()) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a str, got {type(value).__name__}")
    if len(value) > max_len:
        raise ValueError(f"{name} has {len(value)} characters, more than {max_len}")
    if choices and value not in choices:
        raise ValueError(f"{name}={value!r} is not one of {tuple(choices)}")
    return value


def _ids(name: str, value: object, *, max_len: int = MAX_ENTITIES) -> tuple[int, ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise TypeError(f"{name} must be a sequence of ints, got {type(value).__name__}")
    items = list(value)
    if len(items) > max_len:
        raise ValueError(f"{name} has {len(items)} entries, more than {max_len}")
    out = tuple(_int(f"{name}[{j}]", v, hi=MAX_ENTITIES) for j, v in enumerate(items))
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has duplicate entries: {list(out)}")
    return out


def _frozen(a: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


_EMPTY_PLAN: Final = _frozen(np.zeros((0, 2)))
"""The plan of a command that covers its own step only (shared, read-only)."""


def _float_array(name: str, value: object, shape: tuple[int | None, ...]) -> FloatArray:
    """Copy ``value`` to a read-only float64 array of the given shape pattern (None = any length).

    A read-only C-contiguous float64 array (what decoding makes, or a field of another message) is taken as
    it is, without a copy.
    """
    if (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and not value.flags.writeable
        and value.flags.c_contiguous
    ):
        _check_shape(name, value, shape)
        _check_finite(name, value)
        return value
    raw = np.asarray(value)
    if raw.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real numeric array, got dtype {raw.dtype}")
    _check_shape(name, raw, shape)
    out = np.array(raw, dtype=np.float64, copy=True)
    _check_finite(name, out)
    return _frozen(out)


def _check_shape(name: str, a: np.ndarray[Any, Any], shape: tuple[int | None, ...]) -> None:
    if a.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(a.shape, shape, strict=True)
    ):
        pattern = tuple("n" if n is None else n for n in shape)
        raise ValueError(f"{name} must have shape {pattern}, got {a.shape}".replace("'n'", "n"))
    if any(n > MAX_ENTITIES * 4 for n in a.shape):
        raise ValueError(f"{name} shape {a.shape} is too large")


def _check_finite(name: str, a: FloatArray) -> None:
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise ValueError(f"{name} has a non-finite value at flat index {bad}")


def _index_array(name: str, value: object) -> IntArray:
    raw = np.asarray(value)
    if raw.size == 0 and raw.ndim == 1:
        raw = raw.astype(np.int64)
    if raw.dtype.kind not in "iu":
        raise TypeError(f"{name} must be an integer array, got dtype {raw.dtype}")
    if raw.ndim != 1:
        raise ValueError(f"{name} must have shape (n,), got {raw.shape}")
    if raw.size > MAX_ENTITIES * 2:
        raise ValueError(f"{name} has {raw.size} entries, too many")
    out = np.array(raw, dtype=np.int64, copy=True)
    if out.size and (out.min() < 0 or out.max() >= 2 * MAX_ENTITIES):
        raise ValueError(f"{name} has an entity index out of range: min {out.min()}, max {out.max()}")
    if np.unique(out).size != out.size:
        raise ValueError(f"{name} has duplicate entity indices")
    return _frozen(out)


def _sym_matrix(name: str, value: object, n: int, *, definite: bool) -> FloatArray:
    """A read-only symmetric (n, n) matrix: the upper triangle of ``value`` mirrored.

    The upper triangle is what goes on the wire, so mirroring here makes a message equal to its decoded copy.
    A matrix that is not symmetric to 1e-9 relative is an error, not silently symmetrized.
    """
    a = _float_array(name, value, (n, n))
    if np.array_equal(a, a.T):  # exactly symmetric (always, after decoding): nothing to mirror
        out = a
    else:
        scale = max(1.0, float(np.abs(a).max(initial=0.0)))
        if float(np.abs(a - a.T).max(initial=0.0)) > 1e-9 * scale:
            raise ValueError(f"{name} is not symmetric (max |A - A^T| = {float(np.abs(a - a.T).max()):.3g})")
        out = np.triu(a) + np.triu(a, 1).T
    _check_definite(name, out, definite=definite)
    return _frozen(out)


def _check_state_dim(d: int) -> None:
    if d < 4 or d % 2:
        raise ValueError(f"c has length {d}: the state dimension d = 2M + 2N must be even and >= 4")


def _check_definite(name: str, out: FloatArray, *, definite: bool) -> None:
    diag = np.diagonal(out)
    if definite:
        if np.any(diag <= 0.0):
            raise ValueError(f"{name} must be positive definite (diagonal entry <= 0)")
        _factor, info = _potrf(out, lower=True, clean=False)  # LAPACK directly: no wrapper, no copy back
        if info != 0:
            raise ValueError(f"{name} must be positive definite (Cholesky failed)")
    elif np.any(diag < 0.0):
        raise ValueError(f"{name} must be positive semi-definite (negative diagonal entry)")


def _detail(name: str, value: object) -> dict[str, DetailValue]:
    if not isinstance(value, Mapping):
        raise TypeError(f"{name} must be a map of str to float | str | None, got {type(value).__name__}")
    if len(value) > MAX_DETAIL_ITEMS:
        raise ValueError(f"{name} has {len(value)} entries, more than {MAX_DETAIL_ITEMS}")
    out: dict[str, DetailValue] = {}
    for key, item in value.items():
        key_s = _str(f"{name} key", key, max_len=64)
        if item is None:
            out[key_s] = None
        elif isinstance(item, str):
            out[key_s] = _str(f"{name}[{key_s!r}]", item)
        else:
            out[key_s] = _float(f"{name}[{key_s!r}]", item)
    return out


# ---------------------------------------------------------------------------------------------------------
# Wire packing
# ---------------------------------------------------------------------------------------------------------
def _pack_array(a: np.ndarray[Any, Any], dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": list(a.shape), "data": np.ascontiguousarray(a, dtype=dtype).tobytes()}


@functools.lru_cache(maxsize=16)
def _triu(n: int) -> tuple[IntArray, IntArray]:
    rows, cols = np.triu_indices(n)
    return _frozen(rows.astype(np.int64)), _frozen(cols.astype(np.int64))


def _pack_sym(a: FloatArray) -> dict[str, Any]:
    n = a.shape[0]
    rows, cols = _triu(n)
    return {"dtype": _F8, "sym": n, "data": np.ascontiguousarray(a[rows, cols], dtype=_F8).tobytes()}


@functools.lru_cache(maxsize=16)
def _tri_map(n: int) -> IntArray:
    """(n, n) indices into the packed upper triangle: A = packed[_tri_map(n)] is the mirrored matrix."""
    rows, cols = _triu(n)
    out = np.empty((n, n), dtype=np.intp)
    idx = np.arange(rows.size, dtype=np.intp)
    out[rows, cols] = idx
    out[cols, rows] = idx
    return _frozen(out)


_TRI_MAP_MAX = 512
"""Largest order whose index map is cached (an n² map; larger matrices are mirrored in place)."""


def _unpack_sym(data: bytes, n: int) -> FloatArray:
    values = np.frombuffer(data, dtype=_F8)
    if n <= _TRI_MAP_MAX:
        return _frozen(values[_tri_map(n)])  # one gather, exactly symmetric
    rows, cols = _triu(n)
    out = np.zeros((n, n), dtype=np.float64)
    out[rows, cols] = values
    out[cols, rows] = values
    return _frozen(out)


class _Reader:
    """Pulls typed fields out of a decoded map, naming the message and field in every error."""

    def __init__(self, type_name: str, fields: dict[str, Any]) -> None:
        self._type = type_name
        self._fields = fields
        self._seen: set[str] = set(_ENVELOPE)

    def _fail(self, name: str, why: str) -> DecodeError:
        return DecodeError(f"{self._type}.{name}: {why}")

    def raw(self, name: str) -> Any:
        if name not in self._fields:
            raise DecodeError(f"{self._type}: missing field {name!r}")
        self._seen.add(name)
        return self._fields[name]

    def int_(self, name: str, *, lo: int = 0, hi: int = MAX_INT) -> int:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._fail(name, f"expected an integer, got {type(value).__name__}")
        if not lo <= value < hi:
            raise self._fail(name, f"{value} out of range [{lo}, {hi})")
        return value

    def float_(self, name: str) -> float:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self._fail(name, f"expected a float, got {type(value).__name__}")
        if not math.isfinite(value):
            raise self._fail(name, f"{value} is not finite")
        return float(value)

    def str_(self, name: str) -> str:
        value = self.raw(name)
        if not isinstance(value, str):
            raise self._fail(name, f"expected a string, got {type(value).__name__}")
        return value

    def int_list(self, name: str) -> list[int]:
        value = self.raw(name)
        if not isinstance(value, list):
            raise self._fail(name, f"expected an array of integers, got {type(value).__name__}")
        if len(value) > MAX_ENTITIES:
            raise self._fail(name, f"{len(value)} entries, more than {MAX_ENTITIES}")
        for j, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, int):
                raise self._fail(name, f"entry {j} is {type(item).__name__}, expected an integer")
        return value

    def map_(self, name: str) -> dict[str, Any]:
        value = self.raw(name)
        if not isinstance(value, dict):
            raise self._fail(name, f"expected a map, got {type(value).__name__}")
        return value

    def _array_map(self, name: str, keys: frozenset[str]) -> dict[str, Any]:
        value = self.raw(name)
        if not isinstance(value, dict):
            raise self._fail(
                name, f"expected an array map {{{', '.join(sorted(keys))}}}, got {type(value).__name__}"
            )
        if set(value) != keys:
            raise self._fail(
                name, f"array map must have exactly the keys {sorted(keys)}, got {sorted(value)}"
            )
        if not isinstance(value["data"], bytes):
            raise self._fail(name, f"array data must be msgpack bin, got {type(value['data']).__name__}")
        return value

    def array(self, name: str, dtype: str, ndim: int) -> np.ndarray[Any, Any]:
        """A dense array of ``ndim`` dimensions (shapes are checked by the constructor and limits)."""
        m = self._array_map(name, frozenset({"dtype", "shape", "data"}))
        if m["dtype"] != dtype:
            raise self._fail(name, f"dtype must be {dtype!r}, got {m['dtype']!r}")
        shape = m["shape"]
        if not isinstance(shape, list) or len(shape) != ndim:
            raise self._fail(name, f"shape must be a list of {ndim} integers, got {shape!r}")
        for n in shape:
            if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 4 * MAX_ENTITIES:
                raise self._fail(name, f"shape {shape!r} has an invalid dimension {n!r}")
        count = math.prod(shape)
        if len(m["data"]) != 8 * count:
            raise self._fail(name, f"data has {len(m['data'])} bytes, shape {shape} needs {8 * count}")
        return np.frombuffer(m["data"], dtype=dtype).reshape(shape)

    def sym(self, name: str) -> FloatArray:
        m = self._array_map(name, frozenset({"dtype", "sym", "data"}))
        if m["dtype"] != _F8:
            raise self._fail(name, f"dtype must be {_F8!r}, got {m['dtype']!r}")
        n = m["sym"]
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 4 * MAX_ENTITIES:
            raise self._fail(name, f"sym must be a matrix order in [0, {4 * MAX_ENTITIES}], got {n!r}")
        need = 8 * n * (n + 1) // 2
        if len(m["data"]) != need:
            raise self._fail(
                name, f"sym data has {len(m['data'])} bytes, the upper triangle of n={n} needs {need}"
            )
        return _unpack_sym(m["data"], n)

    def finish(self) -> None:
        extra = set(self._fields) - self._seen
        if extra:
            raise DecodeError(f"{self._type}: unknown field(s) {sorted(extra)}")


def _limit(type_name: str, name: str, value: int, bound: int, what: str) -> None:
    if value >= bound:
        raise DecodeError(f"{type_name}.{name}: {value} out of range [0, {bound}) ({what})")


def _rows(type_name: str, name: str, a: np.ndarray[Any, Any], rows: int, what: str) -> None:
    if a.shape[0] != rows:
        raise DecodeError(f"{type_name}.{name}: expected {rows} rows ({what}), got shape {a.shape}")


# ---------------------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------------------
class _Message:
    """Base of the message dataclasses: envelope, equality that understands arrays, encode()."""

    TYPE: ClassVar[str]
    run: str

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(cast(Any, self)):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)) or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def _set(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)

    def _check_run(self) -> None:
        self._set("run", validate_run(self.run))

    def _wire(self) -> dict[str, Any]:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    @classmethod
    def _read(cls, r: _Reader, run: str) -> _Message:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    def _check_limits(self, limits: Limits) -> None:
        """Raise DecodeError if the message does not fit the scenario (default: nothing to check)."""

    def encode(self) -> bytes:
        """The msgpack bytes of this message (see the module docstring for the schema)."""
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE, "run": self.run}
        body.update(self._wire())
        return cast(bytes, msgpack.packb(body, use_bin_type=True))


@dataclass(frozen=True, eq=False)
class Tick(_Message):
    """World -> all, every control step k: the lockstep clock and the true positions.

    Perfect-information agents (scenarios without ``[estimation]``) control on ``x`` and ``u``; estimating
    agents use only ``k``/``t`` and the reference. The same schema is published on ``world/truth``.

    Parameters
    ----------
    k
        Control step index (t = k dt).
    t
        Simulated time in s.
    x, u
        True evader (M, 2) and herder (N, 2) positions in m.
    x_ref, xdot_ref
        Evader reference positions (M, 2) in m and their velocities (M, 2) in m/s at time t.
    """

    TYPE: ClassVar[str] = "tick"
    run: str
    k: int
    t: float
    x: FloatArray
    u: FloatArray
    x_ref: FloatArray
    xdot_ref: FloatArray

    def __post_init__(self) -> None:
        self._check_run()
        self._set("k", _int("k", self.k))
        self._set("t", _float("t", self.t, lo=0.0))
        self._set("x", _float_array("x", self.x, (None, 2)))
        self._set("u", _float_array("u", self.u, (None, 2)))
        m = self.x.shape[0]
        self._set("x_ref", _float_array("x_ref", self.x_ref, (m, 2)))
        self._set("xdot_ref", _float_array("xdot_ref", self.xdot_ref, (m, 2)))

    def _wire(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "t": self.t,
            "x": _pack_array(self.x, _F8),
            "u": _pack_array(self.u, _F8),
            "x_ref": _pack_array(self.x_ref, _F8),
            "xdot_ref": _pack_array(self.xdot_ref, _F8),
        }

    @classmethod
    def _read(cls, r: _Reader, run: str) -> Tick:
        return cls(
            run=run,
            k=r.int_("k"),
            t=r.float_("t"),
            x=r.array("x", _F8, 2),
            u=r.array("u", _F8, 2),
            x_ref=r.array("x_ref", _F8, 2),
            xdot_ref=r.array("xdot_ref", _F8, 2),
        )

    def _check_limits(self, limits: Limits) -> None:
        _rows(self.TYPE, "x", self.x, limits.evaders, "M evaders")
        _rows(self.TYPE, "u", self.u, limits.herders, "N herders")


@dataclass(frozen=True, eq=False)
class Measurement(_Message):
    """World -> herder i: the noisy positions of the entities within its sensing radius at step k.

    Parameters
    ----------
    k
        Control step of the measurement.
    herder
        The measuring herder i.
    indices
        (n,) entity indices into ξ's entity list: evader j is j, herder j is M + j. Unique.
    z
        (n, 2) measured positions in m, row r of entity ``indices[r]``.
    R
        Noise variance per coordinate in m² (R_i = R I).
    """

    TYPE: ClassVar[str] = "meas"
    run: str
    k: int
    herder: int
    indices: IntArray
    z: FloatArray
    R: float

    def __post_init__(self) -> None:
        self._check_run()
        self._set("k", _int("k", self.k))
        self._set("herder", _int("herder", self.herder, hi=MAX_ENTITIES))
        self._set("indices", _index_array("indices", self.indices))
        self._set("z", _float_array("z", self.z, (self.indices.shape[0], 2)))
        self._set("R", _float("R", self.R, positive=True))

    def _wire(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "herder": self.herder,
            "indices": _pack_array(self.indices, _I8),
            "z": _pack_array(self.z, _F8),
            "R": self.R,
        }

    @classmethod
    def _read(cls, r: _Reader, run: str) -> Measurement:
        return cls(
            run=run,
            k=r.int_("k"),
            herder=r.int_("herder", hi=MAX_ENTITIES),
            indices=r.array("indices", _I8, 1),
            z=r.array("z", _F8, 2),
            R=r.float_("R"),
        )

    def _check_limits(self, limits: Limits) -> None:
        _limit(self.TYPE, "herder", self.herder, limits.herders, "N herders")
        if self.indices.size and int(self.indices.max()) >= limits.entities:
            raise DecodeError(
                f"{self.TYPE}.indices: entity index {int(self.indices.max())} out of range "
                f"[0, {limits.entities}) (M + N entities)"
            )


@dataclass(frozen=True, eq=False)
class InfoPair(_Message):
    """Herder i -> all, every communication round: its information pair (co-dkf.md §3, step 2).

    Parameters
    ----------
    round
        Communication round number (0, 1, ...).
    herder
        The sender i.
    k
        The control step of the round.
    position
        (2,) the sender's own position estimate in m (neighbours keep it if within d_c).
    c, C
        Local measurement information c_i = H_iᵀ R_i⁻¹ z_i (d,) and C_i = H_iᵀ R_i⁻¹ H_i (d, d), PSD.
    s, S
        Prior information s̄_i = P̄_i⁻¹ ξ̄_i (d,) and S̄_i = P̄_i⁻¹ (d, d), positive definite.
    """

    TYPE: ClassVar[str] = "info"
    run: str
    round: int
    herder: int
    k: int
    position: FloatArray
    c: FloatArray
    C: FloatArray
    s: FloatArray
    S: FloatArray

    def __post_init__(self) -> None:
        self._check_run()
        self._set("round", _int("round", self.round))
        self._set("herder", _int("herder", self.herder, hi=MAX_ENTITIES))
        self._set("k", _int("k", self.k))
        self._set("position", _float_array("position", self.position, (2,)))
        self._set("c", _float_array("c", self.c, (None,)))
        d = self.c.shape[0]
        _check_state_dim(d)
        self._set("C", _sym_matrix("C", self.C, d, definite=False))
        self._set("s", _float_array("s", self.s, (d,)))
        self._set("S", _sym_matrix("S", self.S, d, definite=True))

    @property
    def d(self) -> int:
        """The state dimension 2M + 2N."""
        return int(self.c.shape[0])

    def _wire(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "herder": self.herder,
            "k": self.k,
            "position": _pack_array(self.position, _F8),
            "c": _pack_array(self.c, _F8),
            "C": _pack_sym(self.C),
            "s": _pack_array(self.s, _F8),
            "S": _pack_sym(self.S),
        }

    @classmethod
    def _read(cls, r: _Reader, run: str) -> InfoPair:
        # The hot path of every round (each herder decodes every pair, the world too): the reader has made
        # read-only float64 arrays and exactly symmetric matrices, so only what they cannot guarantee is
        # checked here — the same checks, in the same order and words, as the constructor.
        msg = object.__new__(cls)
        msg._set("run", run)
        msg._set("round", r.int_("round"))
        msg._set("herder", r.int_("herder", hi=MAX_ENTITIES))
        msg._set("k", r.int_("k"))
        position = r.array("position", _F8, 1)
        _check_shape("position", position, (2,))
        _check_finite("position", position)
        c = r.array("c", _F8, 1)
        _check_finite("c", c)
        d = c.shape[0]
        _check_state_dim(d)
        C = r.sym("C")
        _check_shape("C", C, (d, d))
        _check_finite("C", C)
        _check_definite("C", C, definite=False)
        s = r.array("s", _F8, 1)
        _check_shape("s", s, (d,))
        _check_finite("s", s)
        S = r.sym("S")
        _check_shape("S", S, (d, d))
        _check_finite("S", S)
        _check_definite("S", S, definite=True)
        for name, value in (("position", position), ("c", c), ("C", C), ("s", s), ("S", S)):
            msg._set(name, value)
        return msg

    def _check_limits(self, limits: Limits) -> None:
        _limit(self.TYPE, "herder", self.herder, limits.herders, "N herders")
        if self.d != limits.d:
            raise DecodeError(
                f"{self.TYPE}.c: state dimension {self.d}, the scenario has d = 2M + 2N = {limits.d}"
            )


@dataclass(frozen=True, eq=False)
class Command(_Message):
    """Herder i -> world: the velocity u̇_i (m/s, (2,)) to apply at control step k, and its plan after k.

    ``plan`` (h, 2) holds the commands for steps k+1 … k+h, computed ahead by the herder (h = 0: none). An
    estimating herder learns nothing new between two communication rounds — its commands there follow from
    its estimate and its own prediction alone — so it sends the whole stretch to the next round at once, and
    the world applies each row at its step. A later command overrides an earlier one for the same step.
    """

    TYPE: ClassVar[str] = "cmd"
    run: str
    k: int
    herder: int
    udot: FloatArray
    plan: FloatArray = dataclasses.field(default_factory=lambda: _EMPTY_PLAN)

    def __post_init__(self) -> None:
        self._check_run()
        self._set("k", _int("k", self.k))
        self._set("herder", _int("herder", self.herder, hi=MAX_ENTITIES))
        self._set("udot", _float_array("udot", self.udot, (2,)))
        if self.plan is not _EMPTY_PLAN:
            self._set("plan", _float_array("plan", self.plan, (None, 2)))

    @property
    def steps(self) -> int:
        """How many control steps this command covers (1 + the plan's length)."""
        return 1 + int(self.plan.shape[0])

    def _wire(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "herder": self.herder,
            "udot": _pack_array(self.udot, _F8),
            "plan": _pack_array(self.plan, _F8),
        }

    @classmethod
    def _read(cls, r: _Reader, run: str) -> Command:
        return cls(
            run=run,
            k=r.int_("k"),
            herder=r.int_("herder", hi=MAX_ENTITIES),
            udot=r.array("udot", _F8, 1),
            plan=r.array("plan", _F8, 2),
        )

    def _check_limits(self, limits: Limits) -> None:
        _limit(self.TYPE, "herder", self.herder, limits.herders, "N herders")


@dataclass(frozen=True, eq=False)
class HerderStatus(_Message):
    """Herder i -> monitors: a summary of its estimate after step k.

    Parameters
    ----------
    x_hat, u_hat
        (M, 2) estimated evader and (N, 2) herder positions in m.
    trace_P
        Trace of the estimate covariance in m² (>= 0; 0 for perfect-information agents).
    lam
        (n,) fusion weights λ of the last round, aligned with ``neighbours``.
    neighbours
        The herder ids of the last fusion set J_i (including i), in the order of ``lam``; empty if no fusion.
    gap
        Optimality gap certificate of the last fusion (co-dkf.md §4).
    solve_ms
        Wall time of the last fusion solve in ms (>= 0).
    rejected
        Messages this herder rejected so far (>= 0).
    nees
        NEES eᵀP⁻¹e of the whole estimate at a round tick, against the truth of the tick (instrumentation for
        the verdict; the estimator never sees the truth), or None (no round at k, or no estimator).
    missed_rounds
        Rounds so far in which a live herder's information pair did not arrive before the deadline (>= 0).
    gossip_age_ms
        Age of the oldest information pair fused in the last round, from its round's tick (ms, >= 0).
    host
        The name of the machine the herder runs on (for monitors; may be empty).
    """

    TYPE: ClassVar[str] = "herder_status"
    run: str
    k: int
    herder: int
    x_hat: FloatArray
    u_hat: FloatArray
    trace_P: float
    lam: FloatArray
    neighbours: Sequence[int]
    gap: float
    solve_ms: float
    rejected: int
    nees: float | None = None
    missed_rounds: int = 0
    gossip_age_ms: float = 0.0
    host: str = ""

    def __post_init__(self) -> None:
        self._check_run()
        self._set("k", _int("k", self.k))
        self._set("herder", _int("herder", self.herder, hi=MAX_ENTITIES))
        if self.nees is not None:
            self._set("nees", _float("nees", self.nees, lo=0.0))
        self._set("missed_rounds", _int("missed_rounds", self.missed_rounds))
        self._set("gossip_age_ms", _float("gossip_age_ms", self.gossip_age_ms, lo=0.0))
        self._set("host", _str("host", self.host))
        self._set("x_hat", _float_array("x_hat", self.x_hat, (None, 2)))
        self._set("u_hat", _float_array("u_hat", self.u_hat, (None, 2)))
        self._set("trace_P", _float("trace_P", self.trace_P, lo=0.0))
        self._set("lam", _float_array("lam", self.lam, (None,)))
        self._set("neighbours", _ids("neighbours", self.neighbours))
        if len(self.neighbours) != self.lam.shape[0]:
            raise ValueError(
                f"lam has {self.lam.shape[0]} weights but neighbours has {len(self.neighbours)} ids; "
                "they must be aligned"
            )
        self._set("gap", _float("gap", self.gap))
        self._set("solve_ms", _float("solve_ms", self.solve_ms, lo=0.0))
        self._set("rejected", _int("rejected", self.rejected))

    def _wire(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "herder": self.herder,
            "x_hat": _pack_array(self.x_hat, _F8),
            "u_hat": _pack_array(self.u_hat, _F8),
            "trace_P": self.trace_P,
            "lam": _pack_array(self.lam, _F8),
            "neighbours": list(self.neighbours),
            "gap": self.gap,
            "solve_ms": self.solve_ms,
            "rejected": self.rejected,
            "nees": self.nees,
            "missed_rounds": self.missed_rounds,
            "gossip_age_ms": self.gossip_age_ms,
            "host": self.host,
        }

    @classmethod
    def _read(cls, r: _Reader, run: str) -> HerderStatus:
        return cls(
            run=run,
            k=r.int_("k"),
            herder=r.int_("herder", hi=MAX_ENTITIES),
            x_hat=r.array("x_hat", _F8, 2),
            u_hat=r.array("u_hat", _F8, 2),
            trace_P=r.float_("trace_P"),
            lam=r.array("lam", _F8, 1),
            neighbours=r.int_list("neighbours"),
            gap=r.float_("gap"),
            solve_ms=r.float_("solve_ms"),
            rejected=r.int_("rejected"),
            nees=None if r.raw("nees") is None else r.float_("nees"),
            missed_rounds=r.int_("missed_rounds"),
            gossip_age_ms=r.float_("gossip_age_ms"),
            host=r.str_("host"),
        )

    def _check_limits(self, limits: Limits) -> None:
        _limit(self.TYPE, "herder", self.herder, limits.herders, "N herders")
        _rows(self.TYPE, "x_hat", self.x_hat, limits.evaders, "M evaders")
        _rows(self.TYPE, "u_hat", self.u_hat, limits.herders, "N herders")
        for j in self.neighbours:
            _limit(self.TYPE, "neighbours", j, limits.herders, "N herders")


@dataclass(frozen=True, eq=False)
class WorldStatus(_Message):
    """World -> monitors: its state at step k, with free-form numeric or text details (e.g. metrics)."""

    TYPE: ClassVar[str] = "world_status"
    run: str
    k: int
    t: float
    state: WorldState
    detail: Mapping[str, DetailValue] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self._check_run()
        self._set("k", _int("k", self.k))
        self._set("t", _float("t", self.t, lo=0.0))
        self._set("state", _str("state", self.state, choices=WORLD_STATES))
        self._set("detail", _detail("detail", self.detail))

    def _wire(self) -> dict[str, Any]:
        return {"k": self.k, "t": self.t, "state": self.state, "detail": dict(self.detail)}

    @classmethod
    def _read(cls, r: _Reader, run: str) -> WorldStatus:
        return cls(
            run=run,
            k=r.int_("k"),
            t=r.float_("t"),
            state=cast(WorldState, r.str_("state")),
            detail=r.map_("detail"),
        )


@dataclass(frozen=True, eq=False)
class Start(_Message):
    """CLI -> all: start the run in ``mode`` at wall time ``t0`` (Unix s) with these herders."""

    TYPE: ClassVar[str] = "start"
    run: str
    mode: RunMode
    t0: float
    herders: Sequence[int]

    def __post_init__(self) -> None:
        self._check_run()
        self._set("mode", _str("mode", self.mode, choices=RUN_MODES))
        self._set("t0", _float("t0", self.t0, lo=0.0))
        self._set("herders", _ids("herders", self.herders))
        if not self.herders:
            raise ValueError("herders must list at least one herder id")

    def _wire(self) -> dict[str, Any]:
        return {"mode": self.mode, "t0": self.t0, "herders": list(self.herders)}

    @classmethod
    def _read(cls, r: _Reader, run: str) -> Start:
        return cls(
            run=run, mode=cast(RunMode, r.str_("mode")), t0=r.float_("t0"), herders=r.int_list("herders")
        )

    def _check_limits(self, limits: Limits) -> None:
        for j in self.herders:
            _limit(self.TYPE, "herders", j, limits.herders, "N herders")


@dataclass(frozen=True, eq=False)
class Stop(_Message):
    """CLI (or world) -> all: stop the run; ``reason`` is for humans."""

    TYPE: ClassVar[str] = "stop"
    run: str
    reason: str

    def __post_init__(self) -> None:
        self._check_run()
        self._set("reason", _str("reason", self.reason))

    def _wire(self) -> dict[str, Any]:
        return {"reason": self.reason}

    @classmethod
    def _read(cls, r: _Reader, run: str) -> Stop:
        return cls(run=run, reason=r.str_("reason"))


@dataclass(frozen=True, eq=False)
class ScenarioDoc(_Message):
    """World -> querier: the scenario TOML, the reply of the ``world/scenario`` queryable."""

    TYPE: ClassVar[str] = "scenario"
    run: str
    toml: str

    def __post_init__(self) -> None:
        self._check_run()
        self._set("toml", _str("toml", self.toml, max_len=MAX_TOML_CHARS))

    def _wire(self) -> dict[str, Any]:
        return {"toml": self.toml}

    @classmethod
    def _read(cls, r: _Reader, run: str) -> ScenarioDoc:
        return cls(run=run, toml=r.str_("toml"))


Message: TypeAlias = (
    Tick | Measurement | InfoPair | Command | HerderStatus | WorldStatus | Start | Stop | ScenarioDoc
)
MESSAGE_TYPES: Final[Mapping[str, type[Message]]] = {
    cls.TYPE: cls
    for cls in (Tick, Measurement, InfoPair, Command, HerderStatus, WorldStatus, Start, Stop, ScenarioDoc)
}

_M = TypeVar("_M", bound=_Message)


def _unique_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate key in a msgpack map")
    return out


def _unpack(payload: object) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size == 0:
        raise DecodeError("empty payload")
    if size > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_unique_map
        )
    # The one boundary with an untrusted third-party parser: it documents that "other exceptions can be
    # raised during unpacking", so everything it raises becomes a DecodeError here.
    except Exception as exc:
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"not a msgpack map (top level is {type(obj).__name__})")
    return obj


@overload
def decode(payload: Payload, *, run: str, expect: type[_M], limits: Limits | None = None) -> _M: ...
@overload
def decode(payload: Payload, *, run: str, expect: None = None, limits: Limits | None = None) -> Message: ...
def decode(
    payload: Payload, *, run: str, expect: type[_Message] | None = None, limits: Limits | None = None
) -> _Message:
    """Decode and validate one message; raise :class:`DecodeError` saying what is wrong.

    Parameters
    ----------
    payload
        The raw bytes of a sample (``bytes``, ``bytearray`` or ``memoryview``).
    run
        The run id the receiver belongs to; a message of another run is rejected.
    expect
        The message class the key carries (e.g. :class:`InfoPair` on ``herder/*/info``); another type is
        rejected. ``None`` accepts any known type (monitors).
    limits
        The scenario's sizes; without them only internal consistency is checked.

    Raises
    ------
    DecodeError
        For every defect: not msgpack, not a map, unknown version or type, wrong run, missing, unknown or
        ill-typed field, wrong dtype or shape, a non-finite value, an out-of-range integer, oversize payload.
    """
    validate_run(run)
    fields = _unpack(payload)
    version = fields.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DecodeError(f"missing or non-integer version field 'v' (got {version!r})")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"unsupported schema version v={version}; this build speaks v={SCHEMA_VERSION}")
    type_name = fields.get("type")
    if not isinstance(type_name, str) or type_name not in MESSAGE_TYPES:
        raise DecodeError(f"unknown message type {type_name!r}; known: {sorted(MESSAGE_TYPES)}")
    cls = MESSAGE_TYPES[type_name]
    if expect is not None and cls is not expect:
        raise DecodeError(f"expected a {expect.TYPE!r} message, got {type_name!r}")
    sender_run = fields.get("run")
    if sender_run != run:
        raise DecodeError(f"{type_name}: run id mismatch: message is for run {sender_run!r}, this is {run!r}")
    reader = _Reader(type_name, fields)
    try:
        msg = cls._read(reader, run)
    except DecodeError:
        raise
    except (ValueError, TypeError) as exc:
        raise DecodeError(f"{type_name}: {exc}") from None
    reader.finish()
    if limits is not None:
        msg._check_limits(limits)
    return msg


def _jsonable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, Mapping):
        return dict(value)
    return value


def to_jsonable(msg: Message) -> dict[str, Any]:
    """A JSON-serialisable view of ``msg`` (arrays as nested lists, symmetric matrices in full).

    Used by ``cic-swarm echo``; the keys are the wire field names plus the envelope ``v``, ``type``, ``run``.
    """
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": msg.TYPE}
    for f in dataclasses.fields(msg):
        out[f.name] = _jsonable(getattr(msg, f.name))
    return out
