"""Scenario files (TOML): typed, frozen, validated once (spec runtime.md §7).

Every mistake — an unknown key, a wrong type, a wrong length, a non-finite number, a negative radius — raises
:class:`~cic_swarm.errors.ConfigError` whose message names the file and the field, e.g.
``paper-5x5.toml: evaders[2].position: expected 2 numbers, got 3``.

Embedded scenarios live in ``cic_swarm/scenarios/*.toml`` (``deploy/scenarios`` points there); a scenario is
named either by its embedded name or by a path.
"""

from __future__ import annotations

import copy
import difflib
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import tomli_w

from cic_swarm.core.backend import BACKENDS, CoreBackend, core_backend, run_kernels
from cic_swarm.core.control import ICGains, References
from cic_swarm.core.faults import FAMILIES, FAULT_KINDS, FaultSpec, NetworkSpec
from cic_swarm.core.herding import CentroidIC, Controller, ExactCentroidIC, Goal, IndividualIC
from cic_swarm.core.models import EVADER_MODELS, Array, Cohesion, HerdModel, model_class
from cic_swarm.errors import ConfigError

DEFAULT_SCENARIO = "paper-cic-5x5-inverse"
MODELS = EVADER_MODELS
"""The evader models a scenario may name (the live registry of :mod:`cic_swarm.core.models`)."""
FUSION_OBJECTIVES = ("trace_info", "trace_cov", "logdet")
FUSION_SOLVERS = ("fast", "cvxpy")
LINEARISATIONS = ("known_input", "full_jacobian")
ESTIMATION_SCOPES = ("full", "local")
"""``full``: every herder estimates every entity (co-dkf.md); ``local``: only those within its reach
(docs/scaling.md §4, :mod:`cic_swarm.core.local_estimator`)."""
HERD_CONTROLS = ("individual", "centroid", "centroid_exact")

_T = TypeVar("_T")

TRACKING_SETTLE_S = 20.0
"""The moving-reference tracking RMS is measured from this long after the references start moving (the
transient of the switch excluded, implicit-control.md §7): RMS over time and evaders of ‖x_j − x*_j‖."""


@dataclass(frozen=True)
class ReferenceSpec:
    kind: str  # "sinusoid"
    start_s: float
    v: float
    amplitude: float
    w: float
    phase: float | None  # None → 2π/j (j = 1-based evader index, paper IV-A)


@dataclass(frozen=True)
class EvaderSpec:
    """One evader: its model's registered name, that model's parameters (every declared one, defaults filled
    in, in declaration order), start, target and optional moving reference."""

    model: str
    params: tuple[tuple[str, float], ...]
    position: tuple[float, float]
    target: tuple[float, float]
    reference: ReferenceSpec | None = None

    def param(self, name: str) -> float:
        """The value of parameter ``name`` of this evader's model (KeyError if the model has none)."""
        for k, v in self.params:
            if k == name:
                return v
        raise KeyError(f"evader model {self.model!r} has no parameter {name!r}")


@dataclass(frozen=True)
class ControlSpec:
    F1: float = 0.25
    F2: float = 50.0
    damping: float = 1e-3
    saturation: bool = True
    feedforward: bool = False


@dataclass(frozen=True)
class EstimationSpec:
    comm_period_s: float = 0.1
    Q: float = 0.02
    R: float = 0.07
    sensing_radius_m: float = 6.5
    comm_radius_m: float = 6.5
    fusion: str = "trace_cov"
    solver: str = "fast"
    init_std_m: float = 3.0
    linearisation: str = "known_input"
    scope: str = "full"  # full | local (ESTIMATION_SCOPES)
    reach_margin_m: float = 1.0  # local scope: a known entity is kept until its radius plus this


@dataclass(frozen=True)
class HerdSpec:
    control: str = "individual"  # individual | centroid | centroid_exact
    theta: float = 1.2  # gain of the virtual centroid evader (centroid model)
    goal: tuple[float, float] | None = None
    split_at_s: float | None = None
    subgoals: tuple[tuple[float, float], tuple[float, float]] | None = None


@dataclass(frozen=True)
class BarsSpec:
    """Pass bars of a scenario besides ``tolerance_m`` (the ``[bars]`` table; implicit-control.md §7): a run
    that misses one fails, even within its tolerance at the end."""

    tracking_rms_m: float | None = None  # the moving-reference tracking RMS (``tracking_rms_m``) below this
    max_error_at: tuple[tuple[float, float], ...] = ()  # (t [s], bar [m]): the max error at t below the bar

    def __bool__(self) -> bool:
        return self.tracking_rms_m is not None or bool(self.max_error_at)


@dataclass(frozen=True)
class Scenario:
    """A whole herding scenario. ``evaders`` and ``herders`` are always explicit (clouds and rings expanded)."""

    name: str
    seed: int
    duration_s: float
    dt_s: float
    v_max: float
    tolerance_m: float
    control: ControlSpec
    evaders: tuple[EvaderSpec, ...]
    herders: tuple[tuple[float, float], ...]
    estimation: EstimationSpec | None = None
    herd: HerdSpec = field(default_factory=HerdSpec)
    cohesion: Cohesion | None = None
    checkpoints_s: tuple[float, ...] = ()
    network: NetworkSpec | None = None
    faults: tuple[FaultSpec, ...] = ()
    bars: BarsSpec = field(default_factory=BarsSpec)
    source: str = "<memory>"
    core: str = "fast"
    """``[core] backend``: the per-step core, ``fast`` (compiled) or ``reference`` (numpy; same results)."""

    @property
    def M(self) -> int:
        return len(self.evaders)

    @property
    def N(self) -> int:
        return len(self.herders)

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.dt_s)

    def x0(self) -> Array:
        return np.array([e.position for e in self.evaders], dtype=float)

    def u0(self) -> Array:
        return np.array(self.herders, dtype=float)

    def herd_model(self) -> HerdModel:
        """The true (plant) model of the evaders, per evader (grouped by model)."""
        return HerdModel.from_evaders(
            [(e.model, dict(e.params)) for e in self.evaders],
            saturation=self.control.saturation,
            v_max=self.v_max,
            cohesion=self.cohesion,
        )

    def core_backend(self) -> CoreBackend:
        """The :class:`~cic_swarm.core.backend.CoreBackend` named by ``[core] backend``, with what this
        scenario's runs call every step ready (the fast core's kernels compiled or loaded: on a fresh install,
        the one-time compile happens here)."""
        core = core_backend(self.core)
        core.prepare(self.run_kernels)
        return core

    @property
    def run_kernels(self) -> tuple[str, ...]:
        """The fast core's kernels this scenario's runs call every step or round
        (:func:`cic_swarm.core.backend.run_kernels` of its state dimension and estimation)."""
        return run_kernels(
            2 * (self.M + self.N), estimates=self.estimation is not None, stretch=self.fused_stretch
        )

    @property
    def fused_stretch(self) -> bool:
        """Whether an estimating herder plans a stretch of control steps in one call of the core
        (:meth:`~cic_swarm.core.backend.CoreBackend.ic_plan`): IC on the individual evaders with the
        known-input linearisation. Otherwise it commands and predicts step by step."""
        e = self.estimation
        return e is not None and e.linearisation == "known_input" and self.herd.control == "individual"

    def gains(self) -> ICGains:
        c = self.control
        return ICGains(F1=c.F1, F2=c.F2, damping=c.damping, v_max=self.v_max, feedforward=c.feedforward)

    def references(self) -> References:
        M = self.M
        refs = References.static(np.array([e.target for e in self.evaders], dtype=float))
        start, v, amp, w, ph = (
            np.array(a) for a in (refs.start_s, refs.v, refs.amplitude, refs.w, refs.phase)
        )
        for j, e in enumerate(self.evaders):
            r = e.reference
            if r is not None:
                start[j], v[j], amp[j], w[j] = r.start_s, r.v, r.amplitude, r.w
                ph[j] = 2.0 * math.pi / (j + 1) if r.phase is None else r.phase
        assert start.shape == (M,)
        return References(refs.target, start, v, amp, w, ph)

    def make_goal(self) -> Goal:
        h = self.herd
        if h.control == "individual":
            return Goal("individual", refs=self.references())
        assert h.goal is not None
        return Goal(
            "centroid",
            goal=np.array(h.goal, dtype=float),
            subgoals=None if h.subgoals is None else np.array(h.subgoals, dtype=float),
            split_at_s=math.inf if h.split_at_s is None else h.split_at_s,
        )

    def make_controller(self) -> Controller:
        """A fresh controller (with its own goal state) as this scenario prescribes."""
        h = self.herd
        goal = self.make_goal()
        core = self.core_backend()
        if h.control == "individual":
            return IndividualIC(self.herd_model(), self.gains(), goal, core)
        if h.control == "centroid":
            cm = HerdModel.uniform(
                1, "inverse", theta=h.theta, saturation=self.control.saturation, v_max=self.v_max
            )
            return CentroidIC(cm, self.gains(), goal, core)
        return ExactCentroidIC(self.herd_model(), self.gains(), goal, core)


# ----------------------------------------------------------------------------------------------------------
# Loading


class _Problems:
    """Every mistake found in one scenario, in the order found, as (field, message): the loader reads the
    whole file before it raises, so a user sees every error at once (one line each), not only the first."""

    def __init__(self, src: str) -> None:
        self.src = src
        self.items: list[tuple[str, str]] = []

    def add(self, field: str, msg: str) -> None:
        if (field, msg) not in self.items:
            self.items.append((field, msg))

    def add_error(self, e: ConfigError) -> None:
        """A ConfigError raised while reading (``src: field: message``), filed under its field."""
        text = str(e).removeprefix(f"{self.src}: ")
        field, sep, msg = text.partition(": ")
        self.add(field if sep else "", msg if sep else text)

    def error(self, tag: Callable[[str, str], str] | None = None) -> ConfigError:
        """One ConfigError holding every problem, one ``src: field: message`` line each (``tag(field, msg)``
        is appended to a line, e.g. the ``--set`` override that put the value there)."""
        lines = [
            (f"{self.src}: {f}: {m}" if f else f"{self.src}: {m}") + (tag(f, m) if tag else "")
            for f, m in self.items
        ]
        head = [] if len(lines) == 1 else [f"{self.src}: {len(lines)} errors"]
        return ConfigError("\n".join(head + lines), problems=tuple(self.items))


class _Reader:
    """Reads one TOML table, tracking which keys were used so the rest can be reported as unknown.

    A wrong or missing value is filed with the problems of the file (shared by all its readers) and reading
    goes on with the key's default — or a placeholder when it has none, never used, since a scenario with
    problems is never built — so that every mistake of a file is reported at once. :meth:`failed` says
    whether a key had a problem (a check that combines keys skips it then)."""

    def __init__(
        self, data: Mapping[str, Any], where: str, src: str, problems: _Problems | None = None
    ) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{src}: {where or 'top level'}: expected a table, got {type(data).__name__}")
        self.data, self.where, self.src, self.used = data, where, src, set[str]()
        self.problems = problems if problems is not None else _Problems(src)
        self.bad: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def err(self, key: str, msg: str) -> ConfigError:
        """A ConfigError naming ``key``, to raise where reading cannot go on (the loader files it too)."""
        self.bad.add(key.split("[", 1)[0])
        return ConfigError(f"{self.src}: {self._name(key)}: {msg}")

    def report(self, key: str, msg: str, fallback: Any = None) -> Any:
        """File a problem with ``key`` (``key[i]`` for an element) and go on: returns ``fallback``."""
        self.bad.add(key.split("[", 1)[0])
        self.problems.add(self._name(key), msg)
        return fallback

    def failed(self, *keys: str) -> bool:
        """Whether any of ``keys`` had a problem."""
        return any(k in self.bad for k in keys)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        """The value of ``key``; ``default`` when absent, or ``...`` (after filing 'missing') if required."""
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                typo = difflib.get_close_matches(
                    key, [k for k in self.data if k not in self.used], n=1, cutoff=0.8
                )
                hint = f"; the table has {typo[0]!r}: a typo?" if typo else ""
                return self.report(key, "missing (required)" + hint, ...)
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> Any:
        """A finite float (an int is accepted); ``None`` passes through as an explicit default."""
        v = self.raw(key, default)
        fb = 1.0 if default is ... or default is None else default
        if v is None or v is ...:
            return fb if v is ... else None
        if isinstance(v, bool) or not isinstance(v, int | float):
            return self.report(key, f"expected a number, got {type(v).__name__} {v!r}", fb)
        v = float(v)
        if not math.isfinite(v):
            return self.report(key, f"must be finite, got {v}", fb)
        if positive and v <= 0:
            return self.report(key, f"must be > 0, got {v}", fb)
        if nonneg and v < 0:
            return self.report(key, f"must be ≥ 0, got {v}", fb)
        return v

    def integer(self, key: str, default: Any = ..., *, nonneg: bool = False) -> int:
        v = self.raw(key, default)
        fb = 1 if default is ... else default
        if v is ...:
            return fb
        if isinstance(v, bool) or not isinstance(v, int):
            return self.report(key, f"expected an integer, got {type(v).__name__} {v!r}", fb)  # type: ignore[no-any-return]
        if nonneg and v < 0:
            return self.report(key, f"must be ≥ 0, got {v}", fb)  # type: ignore[no-any-return]
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        fb = False if default is ... else default
        if v is ...:
            return fb
        if not isinstance(v, bool):
            return self.report(key, f"expected true or false, got {type(v).__name__} {v!r}", fb)  # type: ignore[no-any-return]
        return v

    def string(self, key: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        fb = (choices[0] if choices else "") if default is ... else default
        if v is ...:
            return fb
        if not isinstance(v, str):
            return self.report(key, f"expected a string, got {type(v).__name__} {v!r}", fb)  # type: ignore[no-any-return]
        if choices is not None and v not in choices:
            near = difflib.get_close_matches(v, choices, n=1, cutoff=0.6)
            mean = f"; did you mean {near[0]!r}?" if near else ""
            return self.report(key, f"must be one of {', '.join(choices)}; got {v!r}{mean}", fb)  # type: ignore[no-any-return]
        return v

    def point(self, key: str, default: Any = ...) -> Any:
        """An ``[x, y]`` pair of finite numbers (``(0, 0)`` after a problem)."""
        v = self.raw(key, default)
        if v is ... or v is default:
            return (0.0, 0.0) if v is ... else v
        problem = _point_problem(v)
        return (float(v[0]), float(v[1])) if problem is None else self.report(key, problem, (0.0, 0.0))

    def numbers(self, key: str, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if v is ...:
            return ()
        if not isinstance(v, list):
            return self.report(key, f"expected a list of numbers, got {type(v).__name__}", ())  # type: ignore[no-any-return]
        out = []
        for i, a in enumerate(v):
            if isinstance(a, bool) or not isinstance(a, int | float) or not math.isfinite(float(a)):
                self.report(f"{key}[{i}]", f"expected a finite number, got {a!r}")
            else:
                out.append(float(a))
        return tuple(out)

    def table(self, key: str) -> _Reader | None:
        v = self.raw(key, None)
        if v is None:
            return None
        if not isinstance(v, Mapping):
            return self.report(key, f"expected a table, got {type(v).__name__}")  # type: ignore[no-any-return]
        return _Reader(v, self._name(key), self.src, self.problems)

    def tables(self, key: str) -> list[_Reader]:
        v = self.raw(key, [])
        if not isinstance(v, list) or not all(isinstance(t, Mapping) for t in v):
            return self.report(key, "expected an array of tables ([[...]])", [])  # type: ignore[no-any-return]
        return [_Reader(t, f"{self._name(key)}[{i}]", self.src, self.problems) for i, t in enumerate(v)]

    def done(self, hint: str = "") -> None:
        """File every key that was never read as unknown, each with a did-you-mean (``hint`` appended)."""
        for key in sorted(set(self.data) - self.used):
            near = difflib.get_close_matches(key, sorted(self.used), n=1, cutoff=0.8)
            mean = f"; did you mean {near[0]!r}?" if near else ""
            self.report(key, "unknown key" + mean + (f"; {hint}" if hint else ""))


def _point_problem(v: Any) -> str | None:
    """What is wrong with ``v`` as a point ``[x, y]``, or None."""
    if not isinstance(v, list):
        return f"expected 2 numbers [x, y], got {type(v).__name__} {v!r}"
    if len(v) != 2:
        return f"expected 2 numbers [x, y], got {len(v)}"
    if any(isinstance(a, bool) or not isinstance(a, int | float) for a in v):
        return f"expected 2 numbers [x, y], got {v!r}"
    if not all(math.isfinite(float(a)) for a in v):
        return f"must be finite, got {v!r}"
    return None


def _model_hint(model: str) -> str:
    """What an evader of ``model`` takes besides model/position/target/reference (for unknown-key errors)."""
    return f"model {model!r} takes {model_class(model).param_names()}"


def _evader(r: _Reader, default_model: str = "inverse") -> EvaderSpec:
    """An evader table: its model (from the registry), that model's declared parameters, start and target."""
    model = r.string("model", default_model, choices=tuple(MODELS))
    params = tuple(
        (p.name, r.number(p.name, p.default, positive=p.domain == "positive", nonneg=p.domain == "nonneg"))
        for p in model_class(model).params
    )
    position = r.point("position")
    target = r.point("target", (0.0, 0.0))
    ref = None
    rt = r.table("reference")
    if rt is not None:
        ph = rt.number("phase", None)
        ref = ReferenceSpec(
            kind=rt.string("kind", "sinusoid", choices=("sinusoid",)),
            start_s=rt.number("start_s", 0.0, nonneg=True),
            v=rt.number("v", 0.05),
            amplitude=rt.number("amplitude", 0.5, nonneg=True),
            w=rt.number("w", 0.05),
            phase=ph,
        )
        rt.done()
    r.done(_model_hint(model))
    return EvaderSpec(model, params, position, target, ref)


def _collecting(problems: _Problems, read: Callable[[], _T], fallback: _T) -> _T:
    """``read()``; a ConfigError it raises (a table that cannot be read further) is filed, ``fallback`` returned."""
    try:
        return read()
    except ConfigError as e:
        problems.add_error(e)
        return fallback


def parse_scenario(
    data: Mapping[str, Any], source: str = "<memory>", *, overrides: Sequence[str] = ()
) -> Scenario:
    """Build a validated :class:`Scenario` from parsed TOML data; ``source`` names the file in errors.

    Every problem of the file is reported at once: one :class:`ConfigError` whose message has one
    ``source: field: message`` line per problem (its ``problems`` attribute holds the (field, message) pairs).
    ``overrides`` (``KEY=VALUE`` strings, see :func:`apply_overrides`) are applied to ``data`` first; a problem
    in a field they set says so.
    """
    data = apply_overrides(data, overrides, source) if overrides else data
    top = _Reader(data, "", source)
    p = top.problems
    name = top.string("name")
    seed = top.integer("seed", 0, nonneg=True)
    duration = top.number("duration_s", positive=True)
    dt = top.number("dt_s", 0.01, positive=True)
    v_max = top.number("v_max", 0.4, positive=True)
    tol = top.number("tolerance_m", 0.05, positive=True)
    checkpoints = top.numbers("checkpoints_s", [])
    for i, c in enumerate(checkpoints):
        if not top.failed("duration_s") and not 0 <= c <= duration:
            top.report(f"checkpoints_s[{i}]", f"must lie in [0, duration_s={duration}], got {c}")
    rng = np.random.default_rng(seed)
    control = _collecting(p, lambda: _control(top), ControlSpec())
    est = _collecting(p, lambda: _estimation(top, dt), None)
    evaders: list[EvaderSpec] = []
    for r in top.tables("evaders"):
        e = _collecting(p, lambda r=r: _evader(r), None)  # type: ignore[misc]  # (r bound per table)
        if e is not None:
            evaders.append(e)
    no_herd: tuple[HerdSpec, list[EvaderSpec]] = (HerdSpec(), [])
    herd, evs = _collecting(p, lambda: _herd(top, evaders, rng), no_herd)
    if not evs and not top.failed("evaders", "herd"):
        top.report("evaders", "at least one evader is required ([[evaders]] or [herd.cloud])")
    no_herders: list[tuple[float, float]] = []
    herders = _collecting(p, lambda: _herders(top, evs), no_herders)
    cohesion = _collecting(p, lambda: _cohesion(top), None)
    network = _collecting(p, lambda: _network(top), None)
    no_faults: tuple[FaultSpec, ...] = ()
    faults = _collecting(p, lambda: _faults(top, len(herders), duration), no_faults)
    bars = _collecting(p, lambda: _bars(top, duration, evs), BarsSpec())
    core = _collecting(p, lambda: _core(top), "fast")
    top.done()
    if p.items:
        raise p.error(_override_tag(overrides))
    s = Scenario(
        name=name,
        seed=seed,
        duration_s=duration,
        dt_s=dt,
        v_max=v_max,
        tolerance_m=tol,
        control=control,
        evaders=tuple(evs),
        herders=tuple(herders),
        estimation=est,
        herd=herd,
        cohesion=cohesion,
        checkpoints_s=checkpoints,
        network=network,
        faults=faults,
        bars=bars,
        source=source,
        core=core,
    )
    _validate_scenario(s)
    return s


def _control(top: _Reader) -> ControlSpec:
    """The ``[control]`` table (defaults when absent)."""
    ct = top.table("control")
    if ct is None:
        return ControlSpec()
    control = ControlSpec(
        F1=ct.number("F1", 0.25, positive=True),
        F2=ct.number("F2", 50.0, positive=True),
        damping=ct.number("damping", 1e-3, nonneg=True),
        saturation=ct.boolean("saturation", True),
        feedforward=ct.boolean("feedforward", False),
    )
    ct.done()
    return control


def _estimation(top: _Reader, dt: float) -> EstimationSpec | None:
    """The ``[estimation]`` table, or None (perfect information)."""
    et = top.table("estimation")
    if et is None:
        return None
    est = EstimationSpec(
        comm_period_s=et.number("comm_period_s", 0.1, positive=True),
        Q=et.number("Q", 0.02, positive=True),
        R=et.number("R", 0.07, positive=True),
        sensing_radius_m=et.number("sensing_radius_m", 6.5, positive=True),
        comm_radius_m=et.number("comm_radius_m", 6.5, positive=True),
        fusion=et.string("fusion", "trace_cov", choices=FUSION_OBJECTIVES),
        solver=et.string("solver", "fast", choices=FUSION_SOLVERS),
        init_std_m=et.number("init_std_m", 3.0, nonneg=True),
        linearisation=et.string("linearisation", "known_input", choices=LINEARISATIONS),
        scope=et.string("scope", "full", choices=ESTIMATION_SCOPES),
        reach_margin_m=et.number("reach_margin_m", 1.0, nonneg=True),
    )
    et.done()
    if est.scope == "local" and not et.failed("scope"):
        if est.fusion == "trace_info" and not et.failed("fusion"):
            et.report(
                "scope",
                "'local' needs fusion 'trace_cov' or 'logdet' (trace_info selects one prior, and "
                "a neighbour's marginal carries no information on the entities it does not share)",
            )
        if est.linearisation != "known_input" and not et.failed("linearisation"):
            et.report("scope", "'local' supports only linearisation 'known_input'")
    ratio = est.comm_period_s / dt
    if not (et.failed("comm_period_s") or top.failed("dt_s")) and (
        abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1
    ):
        et.report("comm_period_s", f"must be a whole multiple of dt_s={dt}, got {est.comm_period_s}")
    return est


def _herd(
    top: _Reader, evaders: list[EvaderSpec], rng: np.random.Generator
) -> tuple[HerdSpec, list[EvaderSpec]]:
    """The ``[herd]`` table and the evaders: the ``[[evaders]]`` given, or those of ``[herd.cloud]``."""
    ht = top.table("herd")
    if ht is None:
        return HerdSpec(), evaders
    control_kind = ht.string("control", "individual", choices=HERD_CONTROLS)
    goal = ht.point("goal", None)
    split = ht.number("split_at_s", None, positive=True)
    sub = ht.raw("subgoals", None)
    subgoals = None
    if sub is not None:
        if not isinstance(sub, list) or len(sub) != 2:
            ht.report("subgoals", "expected two points [[x, y], [x, y]]")
        else:
            for i, pt in enumerate(sub):
                if (m := _point_problem(pt)) is not None:
                    ht.report(f"subgoals[{i}]", m)
        if not ht.failed("subgoals"):
            subgoals = ((float(sub[0][0]), float(sub[0][1])), (float(sub[1][0]), float(sub[1][1])))
    if control_kind != "individual" and goal is None and not ht.failed("goal", "control"):
        ht.report("goal", f"required when control = {control_kind!r}")
    if (split is None) != (sub is None) and not ht.failed("split_at_s"):
        ht.report("split_at_s" if split is None else "subgoals", "split_at_s and subgoals go together")
    herd = HerdSpec(control_kind, ht.number("theta", 1.2, positive=True), goal, split, subgoals)
    cloud = ht.table("cloud")
    if cloud is not None:
        if evaders:
            cloud.report("count", "give either [[evaders]] or [herd.cloud], not both")
        evaders = _cloud(cloud, rng)
    ht.done()
    return herd, evaders


def _cloud(cloud: _Reader, rng: np.random.Generator) -> list[EvaderSpec]:
    """``[herd.cloud]``: ``count`` evaders ~ N(mean, std² I) of one model (its keys as an evader's)."""
    count = cloud.integer("count")
    if count < 1:
        count = cloud.report("count", f"must be ≥ 1, got {count}", 1)
    mean = np.array(cloud.point("mean"))
    std = cloud.number("std_m", 1.0, positive=True)
    cloud_model = cloud.string("model", "inverse", choices=tuple(MODELS))
    keys = ["model", *(p.name for p in model_class(cloud_model).params)]
    proto = {k: cloud.data[k] for k in keys if k in cloud.data}
    cloud.used.update(proto)
    pts = rng.normal(mean, std, size=(count, 2))
    # the evaders' problems are the cloud's: filed once (the problems drop repeats)
    evaders = [
        _evader(_Reader({**proto, "position": [float(a), float(b)]}, "herd.cloud", cloud.src, cloud.problems))
        for a, b in pts
    ]
    cloud.done(_model_hint(cloud_model))
    return evaders


def _herders(top: _Reader, evaders: list[EvaderSpec]) -> list[tuple[float, float]]:
    """``[[herders]]`` or ``[herder_ring]`` (around the evaders' centroid unless ``center`` is given)."""
    herders: list[tuple[float, float]] = []
    for h in top.tables("herders"):
        herders.append(h.point("position"))
        h.done()
    ring = top.table("herder_ring")
    if ring is not None:
        if herders:
            ring.report("radius_m", "give either [[herders]] or [herder_ring], not both")
        radius = ring.number("radius_m", positive=True)
        angles = ring.numbers("angles_deg")
        centre = ring.point("center", None)
        ring.done()
        centre_xy = (
            np.array([e.position for e in evaders]).mean(axis=0)
            if centre is None and evaders
            else np.array(centre or (0.0, 0.0))
        )
        herders = [
            (
                float(centre_xy[0] + radius * math.cos(math.radians(a))),
                float(centre_xy[1] + radius * math.sin(math.radians(a))),
            )
            for a in angles
        ]
    if not herders and not top.failed("herders", "herder_ring"):
        top.report("herders", "at least one herder is required ([[herders]] or [herder_ring])")
    return herders


def _cohesion(top: _Reader) -> Cohesion | None:
    """The ``[cohesion]`` table (paper eq. 11), or None."""
    co = top.table("cohesion")
    if co is None:
        return None
    cohesion = Cohesion(
        c=co.number("c", nonneg=True),
        c_r=co.number("c_r", 1.0, nonneg=True),
        c_a=co.number("c_a", 1.0, nonneg=True),
    )
    co.done()
    return cohesion


def _network(top: _Reader) -> NetworkSpec | None:
    """The ``[network]`` table (how links treat gossip, and where said commands and measurements), or None."""
    nt = top.table("network")
    if nt is None:
        return None
    probability = {"drop": 0.0, "duplicate": 0.0}
    for key in probability:
        probability[key] = nt.number(key, 0.0, nonneg=True)
        if probability[key] >= 1:
            probability[key] = nt.report(key, f"must be a probability below 1, got {probability[key]}", 0.0)
    latency = nt.number("latency_ms", 0.0, nonneg=True)
    jitter = nt.number("jitter_ms", 0.0, nonneg=True)
    apply_to = nt.raw("apply_to", ["info"])
    if not isinstance(apply_to, list) or not apply_to or not all(isinstance(a, str) for a in apply_to):
        apply_to = nt.report(
            "apply_to", f"expected a non-empty list of {', '.join(FAMILIES)}, got {apply_to!r}", ["info"]
        )
    for i, family in enumerate(apply_to):
        if family not in FAMILIES:
            nt.report(f"apply_to[{i}]", f"must be one of {', '.join(FAMILIES)}; got {family!r}")
    if len(set(apply_to)) != len(apply_to):
        nt.report("apply_to", f"lists a family twice: {apply_to}")
    nt.done()
    return NetworkSpec(
        drop=probability["drop"],
        latency_ms=latency,
        jitter_ms=jitter,
        duplicate=probability["duplicate"],
        apply_to=tuple(apply_to),
    )


def _faults(top: _Reader, n_herders: int, duration: float) -> tuple[FaultSpec, ...]:
    """The ``[[faults]]`` array: partitions, kills, restarts, freezes (checked against the herders and the
    run's duration, and a restart against an earlier kill of the same herder)."""
    out: list[FaultSpec] = []
    for ft in top.tables("faults"):
        kind = ft.string("kind", choices=FAULT_KINDS)
        at = ft.number("at_s", nonneg=True)
        if at >= duration and not (ft.failed("at_s") or top.failed("duration_s")):
            ft.report("at_s", f"must be before duration_s={duration}, got {at}")
        if ft.failed("kind"):  # the keys a fault takes follow from its kind: nothing more to check here
            ft.used.update(ft.data)
            continue
        timed = kind in ("partition", "freeze")
        span = ft.number("duration_s", positive=True) if timed else 0.0
        herder = None if kind == "partition" else ft.integer("herder", nonneg=True)
        if herder is not None and herder >= n_herders and not ft.failed("herder"):
            ft.report("herder", f"must be a herder id below {n_herders}, got {herder}")
        groups = _groups(ft, n_herders) if kind == "partition" else ()
        ft.done(f"a {kind} takes {_FAULT_KEYS[kind]}")
        if kind == "restart" and not any(
            f.kind == "kill" and f.herder == herder and f.at_s < at for f in out
        ):
            ft.report(
                "herder", f"a restart of herder {herder} needs an earlier kill of it ([[faults]] above)"
            )
        out.append(FaultSpec(kind=kind, at_s=at, duration_s=span, herder=herder, groups=groups))
    return tuple(out)


_FAULT_KEYS = {
    "partition": "kind, at_s, duration_s, groups",
    "kill": "kind, at_s, herder",
    "restart": "kind, at_s, herder",
    "freeze": "kind, at_s, duration_s, herder",
}


def _groups(ft: _Reader, n_herders: int) -> tuple[tuple[int, ...], ...]:
    raw = ft.raw("groups")
    if raw is ...:
        return ()  # (missing: filed by raw)
    if not isinstance(raw, list) or len(raw) < 2 or not all(isinstance(g, list) and g for g in raw):
        return ft.report("groups", f"expected at least two non-empty lists of herder ids, got {raw!r}", ())  # type: ignore[no-any-return]
    seen: list[int] = []
    for gi, group in enumerate(raw):
        for hi, h in enumerate(group):
            if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h < n_herders:
                ft.report(f"groups[{gi}][{hi}]", f"expected a herder id below {n_herders}, got {h!r}")
            else:
                seen.append(h)
    if sorted(seen) != list(range(n_herders)) and not ft.failed("groups"):
        ft.report("groups", f"must list every herder 0 … {n_herders - 1} exactly once, got {raw}")
    return tuple(tuple(g) for g in raw)


def _core(top: _Reader) -> str:
    """The ``[core]`` table: ``backend`` = ``fast`` (default) or ``reference`` (the numpy oracle)."""
    ct = top.table("core")
    if ct is None:
        return "fast"
    backend = ct.string("backend", "fast", choices=BACKENDS)
    ct.done()
    return backend


def _bars(top: _Reader, duration: float, evaders: list[EvaderSpec]) -> BarsSpec:
    """The ``[bars]`` table: ``tracking_rms_m`` and ``max_error_at = [{ t_s, below_m }, …]``."""
    bt = top.table("bars")
    if bt is None:
        return BarsSpec()
    tracking = bt.number("tracking_rms_m", None, positive=True)
    if tracking is not None and not bt.failed("tracking_rms_m") and not top.failed("duration_s", "evaders"):
        refs = [e.reference.start_s for e in evaders if e.reference is not None]
        if not refs or min(refs) + TRACKING_SETTLE_S > duration:
            bt.report(
                "tracking_rms_m",
                f"needs a moving reference that starts at least {TRACKING_SETTLE_S:g} s before the end, "
                f"duration_s={duration} (the tracking RMS is measured from then); no bars: --set 'bars={{}}'",
            )
    at: list[tuple[float, float]] = []
    for r in bt.tables("max_error_at"):
        t_s, below = r.number("t_s", nonneg=True), r.number("below_m", positive=True)
        r.done()
        if not r.failed("t_s") and not top.failed("duration_s") and t_s > duration:
            r.report("t_s", f"must lie in [0, duration_s={duration}], got {t_s}")
        at.append((t_s, below))
    bt.done()
    return BarsSpec(tracking, tuple(at))


def _validate_scenario(s: Scenario) -> None:
    """Checks of the built scenario as a whole (every problem of it at once)."""
    problems = _Problems(s.source)
    if s.steps < 1:
        problems.add("duration_s", f"shorter than one control step dt_s={s.dt_s}")
    if s.herd.control != "individual" and s.herd.split_at_s is not None and s.herd.split_at_s >= s.duration_s:
        problems.add("herd.split_at_s", f"{s.herd.split_at_s} is not before duration_s={s.duration_s}")
    if s.estimation is not None and s.estimation.scope == "local" and s.herd.control != "individual":
        problems.add("estimation.scope", f"'local' needs herd control 'individual', not {s.herd.control!r}")
    x0, u0 = s.x0(), s.u0()
    dmin = np.min(np.linalg.norm(x0[:, None, :] - u0[None, :, :], axis=2))
    if dmin < 1e-6:
        problems.add("herders", f"a herder starts on an evader (distance {dmin:.2e} m)")
    if problems.items:
        raise problems.error()


# ----------------------------------------------------------------------------------------------------------
# Overrides (``--set KEY=VALUE``)

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*)((?:\[\d+\])*)$")
_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")


def parse_key(key: str, text: str | None = None) -> tuple[str | int, ...]:
    """A dotted key path whose parts may index arrays of tables (``estimation.R``, ``evaders[2].theta``)."""
    path: list[str | int] = []
    for part in key.split("."):
        m = _SEGMENT.match(part.strip())
        if m is None:
            raise ConfigError(
                f"--set {text or key}: {key!r} is not a dotted key path (e.g. estimation.R, evaders[2].theta)"
            )
        path.append(m.group(1))
        path.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return tuple(path)


def parse_override(text: str) -> tuple[tuple[str | int, ...], Any]:
    """``KEY=VALUE`` → (path, value): KEY a dotted path whose parts may index arrays of tables
    (``estimation.R``, ``evaders[2].theta``), VALUE a TOML value (``0.05``, ``true``, ``[1.0, 2.0]``,
    ``"text"``, ``{ kind = "sinusoid" }``); a bare word (``logdet``) is taken as a string."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. estimation.R=0.05")
    path = parse_key(key, text)
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        if not _BARE_WORD.match(value):
            raise ConfigError(
                f'--set {text}: {value!r} is not a TOML value (a number, true/false, a "string", [a, list])'
            ) from None
        parsed = value
    return tuple(path), parsed


def _dotted(path: Sequence[str | int]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str], source: str = "<scenario>"
) -> dict[str, Any]:
    """A copy of the raw TOML ``data`` with every ``KEY=VALUE`` of ``overrides`` set, in order (later ones
    win). Missing tables on the way are created (``estimation.R`` on a scenario without ``[estimation]``
    adds the table); the result is validated as a file is, by :func:`parse_scenario`, so an unknown key or a
    wrong value is reported by its field. A path through a value that is not a table, or an index past the
    end of an array of tables, is a ConfigError naming the override."""
    parsed = [(text, *parse_override(text)) for text in overrides]
    return _set_paths(data, parsed, source)


def set_values(
    data: Mapping[str, Any], values: Mapping[str, Any], source: str = "<scenario>"
) -> dict[str, Any]:
    """:func:`apply_overrides` for values already parsed (``{"estimation.R": 0.05}``; the keys as ``--set``
    takes them) — what ``cic-swarm sweep`` applies per run."""
    return _set_paths(data, [(f"{k}={v!r}", parse_key(k), v) for k, v in values.items()], source)


def _set_paths(
    data: Mapping[str, Any], items: Sequence[tuple[str, tuple[str | int, ...], Any]], source: str
) -> dict[str, Any]:
    out: dict[str, Any] = copy.deepcopy(dict(data))
    for text, path, value in items:
        node: Any = out
        for i, part in enumerate(path[:-1]):
            where = _dotted(path[: i + 1])
            nxt = path[i + 1]
            if isinstance(part, int):
                if part >= len(node):
                    raise ConfigError(f"--set {text}: {where}: {source} has {len(node)} of them (0-based)")
                node = node[part]
            else:
                if part not in node:
                    node[part] = [] if isinstance(nxt, int) else {}
                node = node[part]
            want = list if isinstance(nxt, int) else Mapping
            if not isinstance(node, want):
                kind = "an array of tables" if want is list else "a table"
                raise ConfigError(f"--set {text}: {where} is not {kind} in {source}")
        last = path[-1]
        if isinstance(last, int):
            if last >= len(node):
                raise ConfigError(
                    f"--set {text}: {_dotted(path)}: {source} has {len(node)} of them (0-based)"
                )
        node[last] = value
    return out


def _override_tag(overrides: Sequence[str]) -> Callable[[str, str], str] | None:
    """For problem lines: ``(--set KEY=VALUE)`` after a field an override set (or a field inside it), or
    whose message names one (``checkpoints_s[2]: must lie in [0, duration_s=10.0]``)."""
    if not overrides:
        return None
    paths = [(_dotted(parse_override(o)[0]), o.strip()) for o in overrides]

    def tag(field: str, msg: str) -> str:
        hits = [
            o
            for p, o in paths
            if field == p or field.startswith((p + ".", p + "[")) or re.search(rf"\b{re.escape(p)}=", msg)
        ]
        return f" (--set {hits[-1]})" if hits else ""

    return tag


# ----------------------------------------------------------------------------------------------------------
# Files and names


def _read_source(name_or_path: str | Path) -> tuple[str, str]:
    """(TOML text, source name) of an embedded scenario name or a file path; a ConfigError says what is wrong."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if p.is_dir():
            raise ConfigError(f"{p}: is a directory, not a scenario file (a .toml file or an embedded name)")
        if not p.is_file():
            raise ConfigError(f"{p}: no such scenario file")
        try:
            return p.read_text(encoding="utf-8"), p.name
        except UnicodeDecodeError as e:
            raise ConfigError(
                f"{p}: not a text (UTF-8) TOML file: byte {e.start} is 0x{e.object[e.start]:02x}"
            ) from None
        except OSError as e:
            raise ConfigError(f"{p}: cannot be read: {e.strerror or e}") from None
    names = embedded_scenarios()
    if str(name_or_path) not in names:
        near = difflib.get_close_matches(str(name_or_path), names, n=1, cutoff=0.6)
        mean = f"; did you mean {near[0]!r}?" if near else ""
        raise ConfigError(
            f"unknown scenario {str(name_or_path)!r}{mean} (not a file, and not one of {', '.join(names)})"
        )
    text = resources.files("cic_swarm.scenarios").joinpath(f"{name_or_path}.toml").read_text("utf-8")
    return text, f"{name_or_path}.toml"


def load_scenario(
    name_or_path: str | Path, *, seed: int | None = None, overrides: Sequence[str] = ()
) -> Scenario:
    """Load an embedded scenario by name (see :func:`embedded_scenarios`) or a TOML file by path.

    ``overrides`` (``KEY=VALUE``, as ``--set``) replace any field (:func:`apply_overrides`), then ``seed``
    replaces the seed — before anything random (evader clouds, noise) is drawn.
    """
    text, source = _read_source(name_or_path)
    return loads_scenario(text, source, seed=seed, overrides=overrides)


def _toml_data(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None


def loads_scenario(
    text: str, source: str = "<string>", *, seed: int | None = None, overrides: Sequence[str] = ()
) -> Scenario:
    """Parse scenario TOML text; syntax errors become ConfigError naming the source."""
    data = _toml_data(text, source)
    if seed is not None:
        if seed < 0:
            raise ConfigError(
                f"the seed override must be ≥ 0, got {seed} (the scenario {source} is not at fault)"
            )
        overrides = (*overrides, f"seed={seed}")  # after every other override: --seed wins over --set seed
    return parse_scenario(data, source, overrides=overrides)


def embedded_scenarios() -> list[str]:
    """Names of the scenarios shipped inside the package."""
    files = resources.files("cic_swarm.scenarios").iterdir()
    return sorted(f.name[: -len(".toml")] for f in files if f.name.endswith(".toml"))


def scenario_text(name_or_path: str | Path, overrides: Sequence[str] = ()) -> str:
    """The TOML text of a scenario (embedded name or path) — what the world serves to agents. With
    ``overrides``, the text of the overridden scenario (written anew: the file's comments are not kept)."""
    text, source = _read_source(name_or_path)
    if not overrides:
        return text
    return tomli_w.dumps(apply_overrides(_toml_data(text, source), overrides, source))
