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
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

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
HERD_CONTROLS = ("individual", "centroid", "centroid_exact")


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


@dataclass(frozen=True)
class HerdSpec:
    control: str = "individual"  # individual | centroid | centroid_exact
    theta: float = 1.2  # gain of the virtual centroid evader (centroid model)
    goal: tuple[float, float] | None = None
    split_at_s: float | None = None
    subgoals: tuple[tuple[float, float], tuple[float, float]] | None = None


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
    source: str = "<memory>"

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
        if h.control == "individual":
            return IndividualIC(self.herd_model(), self.gains(), goal)
        if h.control == "centroid":
            cm = HerdModel.uniform(
                1, "inverse", theta=h.theta, saturation=self.control.saturation, v_max=self.v_max
            )
            return CentroidIC(cm, self.gains(), goal)
        return ExactCentroidIC(self.herd_model(), self.gains(), goal)


# ----------------------------------------------------------------------------------------------------------
# Loading


class _Reader:
    """Reads one TOML table, tracking which keys were used so the rest can be reported as unknown."""

    def __init__(self, data: Mapping[str, Any], where: str, src: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{src}: {where or 'top level'}: expected a table, got {type(data).__name__}")
        self.data, self.where, self.src, self.used = data, where, src, set[str]()

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.src}: {self._name(key)}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                typo = difflib.get_close_matches(
                    key, [k for k in self.data if k not in self.used], n=1, cutoff=0.8
                )
                hint = f"; the table has {typo[0]!r}: a typo?" if typo else ""
                raise self.err(key, "missing (required)" + hint)
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> float:
        v = self.raw(key, default)
        if v is None:
            return v  # type: ignore[return-value]  # an explicit None default passes through
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(key, f"expected a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(key, f"must be finite, got {v}")
        if positive and v <= 0:
            raise self.err(key, f"must be > 0, got {v}")
        if nonneg and v < 0:
            raise self.err(key, f"must be ≥ 0, got {v}")
        return v

    def integer(self, key: str, default: Any = ..., *, nonneg: bool = False) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"expected an integer, got {type(v).__name__} {v!r}")
        if nonneg and v < 0:
            raise self.err(key, f"must be ≥ 0, got {v}")
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, f"expected true or false, got {type(v).__name__} {v!r}")
        return v

    def string(self, key: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.err(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.err(key, f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    def point(self, key: str, default: Any = ...) -> tuple[float, float]:
        if key not in self.data:
            self.used.add(key)
            if default is ...:
                raise self.err(key, "missing (required)")
            return default  # type: ignore[no-any-return]
        return _point(self.raw(key), lambda m: self.err(key, m))

    def numbers(self, key: str, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if not isinstance(v, list):
            raise self.err(key, f"expected a list of numbers, got {type(v).__name__}")
        out = []
        for i, a in enumerate(v):
            if isinstance(a, bool) or not isinstance(a, int | float) or not math.isfinite(float(a)):
                raise self.err(f"{key}[{i}]", f"expected a finite number, got {a!r}")
            out.append(float(a))
        return tuple(out)

    def table(self, key: str) -> _Reader | None:
        v = self.raw(key, None)
        if v is None:
            return None
        if not isinstance(v, Mapping):
            raise self.err(key, f"expected a table, got {type(v).__name__}")
        return _Reader(v, self._name(key), self.src)

    def tables(self, key: str) -> list[_Reader]:
        v = self.raw(key, [])
        if not isinstance(v, list) or not all(isinstance(t, Mapping) for t in v):
            raise self.err(key, "expected an array of tables ([[...]])")
        return [_Reader(t, f"{self._name(key)}[{i}]", self.src) for i, t in enumerate(v)]

    def done(self, hint: str = "") -> None:
        """Raise for the first key that was never read (``hint`` is appended to the message)."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            also = "" if len(extra) == 1 else f" (also: {', '.join(extra[1:])})"
            near = difflib.get_close_matches(extra[0], sorted(self.used), n=1, cutoff=0.8)
            mean = f"; did you mean {near[0]!r}?" if near else ""
            raise self.err(extra[0], "unknown key" + mean + also + (f"; {hint}" if hint else ""))


def _point(v: Any, err: Any) -> tuple[float, float]:
    if not isinstance(v, list):
        raise err(f"expected 2 numbers [x, y], got {type(v).__name__} {v!r}")
    if len(v) != 2:
        raise err(f"expected 2 numbers [x, y], got {len(v)}")
    if any(isinstance(a, bool) or not isinstance(a, int | float) for a in v):
        raise err(f"expected 2 numbers [x, y], got {v!r}")
    if not all(math.isfinite(float(a)) for a in v):
        raise err(f"must be finite, got {v!r}")
    return (float(v[0]), float(v[1]))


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


def parse_scenario(data: Mapping[str, Any], source: str = "<memory>") -> Scenario:
    """Build a validated :class:`Scenario` from parsed TOML data; ``source`` names the file in errors."""
    top = _Reader(data, "", source)
    name = top.string("name")
    seed = top.integer("seed", 0, nonneg=True)
    duration = top.number("duration_s", positive=True)
    dt = top.number("dt_s", 0.01, positive=True)
    v_max = top.number("v_max", 0.4, positive=True)
    tol = top.number("tolerance_m", 0.05, positive=True)
    checkpoints = top.numbers("checkpoints_s", [])
    for i, c in enumerate(checkpoints):
        if not 0 <= c <= duration:
            raise top.err(f"checkpoints_s[{i}]", f"must lie in [0, duration_s={duration}], got {c}")
    rng = np.random.default_rng(seed)
    control = _control(top)
    est = _estimation(top, dt)
    herd, evaders = _herd(top, [_evader(r) for r in top.tables("evaders")], rng)
    if not evaders:
        raise top.err("evaders", "at least one evader is required ([[evaders]] or [herd.cloud])")
    herders = _herders(top, evaders)
    cohesion = _cohesion(top)
    network = _network(top)
    faults = _faults(top, len(herders), duration)
    top.done()
    s = Scenario(
        name=name,
        seed=seed,
        duration_s=duration,
        dt_s=dt,
        v_max=v_max,
        tolerance_m=tol,
        control=control,
        evaders=tuple(evaders),
        herders=tuple(herders),
        estimation=est,
        herd=herd,
        cohesion=cohesion,
        checkpoints_s=checkpoints,
        network=network,
        faults=faults,
        source=source,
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
    )
    et.done()
    ratio = est.comm_period_s / dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise et.err("comm_period_s", f"must be a whole multiple of dt_s={dt}, got {est.comm_period_s}")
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
            raise ht.err("subgoals", "expected two points [[x, y], [x, y]]")
        subgoals = (
            _point(sub[0], lambda m: ht.err("subgoals[0]", m)),
            _point(sub[1], lambda m: ht.err("subgoals[1]", m)),
        )
    if control_kind != "individual" and goal is None:
        raise ht.err("goal", f"required when control = {control_kind!r}")
    if (split is None) != (subgoals is None):
        raise ht.err("split_at_s" if split is None else "subgoals", "split_at_s and subgoals go together")
    herd = HerdSpec(control_kind, ht.number("theta", 1.2, positive=True), goal, split, subgoals)
    cloud = ht.table("cloud")
    if cloud is not None:
        if evaders:
            raise cloud.err("count", "give either [[evaders]] or [herd.cloud], not both")
        evaders = _cloud(cloud, rng)
    ht.done()
    return herd, evaders


def _cloud(cloud: _Reader, rng: np.random.Generator) -> list[EvaderSpec]:
    """``[herd.cloud]``: ``count`` evaders ~ N(mean, std² I) of one model (its keys as an evader's)."""
    count = cloud.integer("count")
    if count < 1:
        raise cloud.err("count", f"must be ≥ 1, got {count}")
    mean = np.array(cloud.point("mean"))
    std = cloud.number("std_m", 1.0, positive=True)
    cloud_model = cloud.string("model", "inverse", choices=tuple(MODELS))
    keys = ["model", *(p.name for p in model_class(cloud_model).params)]
    proto = {k: cloud.data[k] for k in keys if k in cloud.data}
    cloud.used.update(proto)
    pts = rng.normal(mean, std, size=(count, 2))
    evaders = [
        _evader(_Reader({**proto, "position": [float(a), float(b)]}, "herd.cloud", cloud.src)) for a, b in pts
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
            raise ring.err("radius_m", "give either [[herders]] or [herder_ring], not both")
        radius = ring.number("radius_m", positive=True)
        angles = ring.numbers("angles_deg")
        centre = ring.point("center", None)
        ring.done()
        centre_xy = (
            np.array([e.position for e in evaders]).mean(axis=0) if centre is None else np.array(centre)
        )
        herders = [
            (
                float(centre_xy[0] + radius * math.cos(math.radians(a))),
                float(centre_xy[1] + radius * math.sin(math.radians(a))),
            )
            for a in angles
        ]
    if not herders:
        raise top.err("herders", "at least one herder is required ([[herders]] or [herder_ring])")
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
            raise nt.err(key, f"must be a probability below 1, got {probability[key]}")
    latency = nt.number("latency_ms", 0.0, nonneg=True)
    jitter = nt.number("jitter_ms", 0.0, nonneg=True)
    apply_to = nt.raw("apply_to", ["info"])
    if not isinstance(apply_to, list) or not apply_to or not all(isinstance(a, str) for a in apply_to):
        raise nt.err("apply_to", f"expected a non-empty list of {', '.join(FAMILIES)}, got {apply_to!r}")
    for i, family in enumerate(apply_to):
        if family not in FAMILIES:
            raise nt.err(f"apply_to[{i}]", f"must be one of {', '.join(FAMILIES)}; got {family!r}")
    if len(set(apply_to)) != len(apply_to):
        raise nt.err("apply_to", f"lists a family twice: {apply_to}")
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
        if at >= duration:
            raise ft.err("at_s", f"must be before duration_s={duration}, got {at}")
        timed = kind in ("partition", "freeze")
        span = ft.number("duration_s", positive=True) if timed else 0.0
        herder = None if kind == "partition" else ft.integer("herder", nonneg=True)
        if herder is not None and herder >= n_herders:
            raise ft.err("herder", f"must be a herder id below {n_herders}, got {herder}")
        groups = _groups(ft, n_herders) if kind == "partition" else ()
        ft.done(f"a {kind} takes {_FAULT_KEYS[kind]}")
        if kind == "restart" and not any(
            f.kind == "kill" and f.herder == herder and f.at_s < at for f in out
        ):
            raise ft.err(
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
    if not isinstance(raw, list) or len(raw) < 2 or not all(isinstance(g, list) and g for g in raw):
        raise ft.err("groups", f"expected at least two non-empty lists of herder ids, got {raw!r}")
    seen: list[int] = []
    for gi, group in enumerate(raw):
        for hi, h in enumerate(group):
            if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h < n_herders:
                raise ft.err(f"groups[{gi}][{hi}]", f"expected a herder id below {n_herders}, got {h!r}")
            seen.append(h)
    if sorted(seen) != list(range(n_herders)):
        raise ft.err("groups", f"must list every herder 0 … {n_herders - 1} exactly once, got {raw}")
    return tuple(tuple(g) for g in raw)


def _validate_scenario(s: Scenario) -> None:
    src = s.source
    if s.steps < 1:
        raise ConfigError(f"{src}: duration_s: shorter than one control step dt_s={s.dt_s}")
    if s.herd.control != "individual" and s.herd.split_at_s is not None and s.herd.split_at_s >= s.duration_s:
        raise ConfigError(
            f"{src}: herd.split_at_s: {s.herd.split_at_s} is not before duration_s={s.duration_s}"
        )
    if s.herd.control != "individual" and s.estimation is not None:
        raise ConfigError(f"{src}: estimation: not supported with herd.control = {s.herd.control!r} (yet)")
    x0, u0 = s.x0(), s.u0()
    dmin = np.min(np.linalg.norm(x0[:, None, :] - u0[None, :, :], axis=2))
    if dmin < 1e-6:
        raise ConfigError(f"{src}: herders: a herder starts on an evader (distance {dmin:.2e} m)")


def load_scenario(name_or_path: str | Path, *, seed: int | None = None) -> Scenario:
    """Load an embedded scenario by name (see :func:`embedded_scenarios`) or a TOML file by path.

    ``seed`` replaces the file's seed before anything random (evader clouds, noise) is drawn.
    """
    p = Path(name_or_path)
    text: str
    if p.suffix == ".toml" or p.exists():
        if p.is_dir():
            raise ConfigError(f"{p}: is a directory, not a scenario file (a .toml file or an embedded name)")
        if not p.is_file():
            raise ConfigError(f"{p}: no such scenario file")
        try:
            text, source = p.read_text(encoding="utf-8"), p.name
        except UnicodeDecodeError as e:
            raise ConfigError(
                f"{p}: not a text (UTF-8) TOML file: byte {e.start} is 0x{e.object[e.start]:02x}"
            ) from None
        except OSError as e:
            raise ConfigError(f"{p}: cannot be read: {e.strerror or e}") from None
    else:
        names = embedded_scenarios()
        if str(name_or_path) not in names:
            raise ConfigError(
                f"unknown scenario {str(name_or_path)!r}: not a file, and not one of {', '.join(names)}"
            )
        text = resources.files("cic_swarm.scenarios").joinpath(f"{name_or_path}.toml").read_text("utf-8")
        source = f"{name_or_path}.toml"
    return loads_scenario(text, source, seed=seed)


def loads_scenario(text: str, source: str = "<string>", *, seed: int | None = None) -> Scenario:
    """Parse scenario TOML text; syntax errors become ConfigError naming the source."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    if seed is not None:
        if seed < 0:
            raise ConfigError(
                f"the seed override must be ≥ 0, got {seed} (the scenario {source} is not at fault)"
            )
        data["seed"] = seed
    return parse_scenario(data, source)


def embedded_scenarios() -> list[str]:
    """Names of the scenarios shipped inside the package."""
    files = resources.files("cic_swarm.scenarios").iterdir()
    return sorted(f.name[: -len(".toml")] for f in files if f.name.endswith(".toml"))


def scenario_text(name_or_path: str | Path) -> str:
    """The TOML text of a scenario (embedded name or path) — what the world serves to agents."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p.read_text(encoding="utf-8")
    return resources.files("cic_swarm.scenarios").joinpath(f"{name_or_path}.toml").read_text("utf-8")


def apply_overrides(raw: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the scenario table ``raw`` (as parsed from TOML) with each dotted path of ``overrides`` set.

    ``estimation.R`` sets ``R`` in ``[estimation]`` (the table is created if the file has none); a number
    indexes an array of tables (``evaders.0.theta``) and ``*`` all of its elements (``evaders.*.theta``). The
    result is validated like the file by :func:`parse_scenario` (an unknown key is an error there).

    Raises
    ------
    ConfigError
        Naming the override, if its path crosses a value that is not a table or an array of tables, or
        indexes past the array's end.
    """
    out = copy.deepcopy(raw)
    for path, value in overrides.items():
        parts = path.split(".")
        if not path or any(not p for p in parts):
            raise ConfigError(f"override {path!r}: not a dotted path of scenario keys (e.g. estimation.R)")
        _set_path(out, parts, value, path)
    return out


def _set_path(node: Any, parts: list[str], value: Any, path: str) -> None:
    head, rest = parts[0], parts[1:]
    if isinstance(node, list):
        if head == "*":
            targets = list(range(len(node)))
        elif head.isdecimal() and int(head) < len(node):
            targets = [int(head)]
        else:
            raise ConfigError(
                f"override {path!r}: {head!r} is not an index of an array of {len(node)} tables"
            )
        for i in targets:
            if not rest:
                node[i] = copy.deepcopy(value)
            else:
                _set_path(node[i], rest, value, path)
        return
    if not isinstance(node, dict):
        raise ConfigError(f"override {path!r}: {head!r} is inside a value that is not a table")
    if not rest:
        node[head] = copy.deepcopy(value)
        return
    child = node.setdefault(head, {})
    _set_path(child, rest, value, path)
