"""The boundaries and conventions of style.md (and runtime.md's one-module-builds-keys rule), checked on the
source: AST only, nothing of the package is imported, the whole file runs in about a second.

Each rule is a checker ``check_<rule>(source, path) -> list[Violation]`` (or one over many files) run over the
real files by one test, and fed a synthetic violation by a self-test, so that no rule can pass vacuously. A
violation reads ``path:line: [rule] what is wrong``. Allow-lists are explicit, give their reason, and are
themselves checked for stale entries.
"""

from __future__ import annotations

import ast
import builtins
import functools
import os
import textwrap
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = "cic_swarm"


# ---------------------------------------------------------------------------------------------------------
# the machinery: violations, files, imports, qualified names


@dataclass(frozen=True, order=True)
class Violation:
    path: str
    line: int
    rule: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: [{self.rule}] {self.detail}"


Checker = Callable[[str, str], list[Violation]]


def package_files() -> list[str]:
    """Every Python file of the package, as a path relative to the repository (posix)."""
    return sorted(
        p.relative_to(ROOT).as_posix() for p in (ROOT / PKG).rglob("*.py") if "__pycache__" not in p.parts
    )


def suite_files() -> list[str]:
    return sorted(
        p.relative_to(ROOT).as_posix() for p in (ROOT / "tests").rglob("*.py") if "__pycache__" not in p.parts
    )


@functools.cache
def read(rel: str) -> str:
    return (ROOT / rel).read_text(encoding="utf-8")


@functools.cache
def parse(src: str) -> ast.Module:
    return ast.parse(src)


def run(check: Checker, paths: Iterable[str] | None = None) -> list[Violation]:
    out: set[Violation] = set()
    for rel in package_files() if paths is None else paths:
        out.update(check(read(rel), rel))
    return sorted(out)


def explain(violations: list[Violation], rule: str) -> str:
    return f"{len(violations)} violation(s) of {rule!r} (style.md):\n" + "\n".join(map(str, violations))


def module_name(rel: str) -> tuple[str, bool]:
    """``cic_swarm/agent/main.py`` → (``cic_swarm.agent.main``, False); a package's ``__init__`` → True."""
    parts = rel.removesuffix(".py").split("/")
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


@dataclass(frozen=True)
class Imported:
    line: int
    module: str  # absolute; "<dynamic>" for importlib.import_module(<not a literal>)
    names: tuple[str, ...] = ()  # the names of ``from module import a, b``


def imports(tree: ast.Module, rel: str) -> list[Imported]:
    """Every import of a file, wherever it is (functions, ``if TYPE_CHECKING:``), relative ones resolved, and
    ``importlib.import_module("x")`` / ``__import__("x")`` counted as imports of ``x``."""
    mod, is_pkg = module_name(rel)
    package = mod if is_pkg else mod.rpartition(".")[0]
    out: list[Imported] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [Imported(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            out.append(Imported(node.lineno, base, tuple(a.name for a in node.names)))
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func):
            arg = node.args[0] if node.args else None
            name = arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else "<dynamic>"
            out.append(Imported(node.lineno, name))
    return out


def _is_dynamic_import(func: ast.expr) -> bool:
    return (isinstance(func, ast.Name) and func.id in ("__import__", "import_module")) or (
        isinstance(func, ast.Attribute) and func.attr == "import_module"
    )


def project_targets(imp: Imported) -> list[str]:
    """The project modules an import reaches (``from cic_swarm import cli`` reaches ``cic_swarm.cli``)."""
    if imp.module == PKG and imp.names:
        return [f"{PKG}.{n}" for n in imp.names]
    return [imp.module] if under(imp.module, PKG) else []


def aliases(tree: ast.Module) -> dict[str, str]:
    """Local name → the fully qualified name an import binds it to (``np`` → ``numpy``, ``sleep`` →
    ``time.sleep``), from every import of the file."""
    out: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    out[a.asname] = a.name
                else:
                    top = a.name.split(".")[0]
                    out[top] = top
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def qualname(node: ast.AST, names: Mapping[str, str]) -> str | None:
    """``np.random.seed`` → ``numpy.random.seed`` when ``np`` is ``numpy``; None for what no import binds."""
    if isinstance(node, ast.Name):
        return names.get(node.id)
    if isinstance(node, ast.Attribute):
        base = qualname(node.value, names)
        return f"{base}.{node.attr}" if base else None
    return None


def references(tree: ast.Module) -> Iterator[tuple[int, str]]:
    """(line, qualified name) of every use of an imported name, and of every ``from m import n``."""
    names = aliases(tree)
    for node in ast.walk(tree):
        if isinstance(node, ast.Name | ast.Attribute):
            q = qualname(node, names)
            if q is not None:
                yield node.lineno, q
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                yield node.lineno, f"{node.module}.{a.name}"


def own_nodes(fn: ast.AST) -> Iterator[ast.AST]:
    """The nodes of a function's body, not descending into nested functions, lambdas or classes."""
    stack = list(ast.iter_child_nodes(fn))
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda | ast.ClassDef):
            stack.extend(ast.iter_child_nodes(node))


def functions(tree: ast.Module) -> Iterator[ast.FunctionDef | ast.AsyncFunctionDef]:
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def enclosing_function(tree: ast.Module) -> dict[int, str]:
    """id(node) → the name of the innermost function around it (absent at module level)."""
    out: dict[int, str] = {}
    for fn in functions(tree):
        for node in own_nodes(fn):
            out[id(node)] = fn.name
    return out


def body_without_docstring(body: list[ast.stmt]) -> list[ast.stmt]:
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        return body[1:]
    return body


def is_logging_call(node: ast.AST) -> bool:
    """``_log.exception(...)``, ``logger.warning(...)``, ``logging.error(...)``, ``warnings.warn(...)``."""
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
        return False
    receiver = ast.unparse(node.func.value)
    if node.func.attr == "warn" and receiver == "warnings":
        return True
    return node.func.attr in _LOG_METHODS and "log" in receiver.lower()


_LOG_METHODS = frozenset({"debug", "info", "warning", "error", "exception", "critical", "log"})


# ---------------------------------------------------------------------------------------------------------
# rule: only zenoh_bus.py imports zenoh

ZENOH_MODULE = "cic_swarm/transport/zenoh_bus.py"


def check_zenoh_import(src: str, rel: str) -> list[Violation]:
    if rel == ZENOH_MODULE:
        return []
    return [
        Violation(
            rel,
            imp.line,
            "zenoh-only-in-zenoh_bus",
            f"imports {imp.module!r}: only {ZENOH_MODULE} touches Zenoh; use the Bus interface",
        )
        for imp in imports(parse(src), rel)
        if under(imp.module, "zenoh")
    ]


def test_only_zenoh_bus_imports_zenoh() -> None:
    found = run(check_zenoh_import)
    assert not found, explain(found, "zenoh-only-in-zenoh_bus")
    tree = parse(read(ZENOH_MODULE))
    assert any(under(i.module, "zenoh") for i in imports(tree, ZENOH_MODULE)), "the allowed module moved?"


# ---------------------------------------------------------------------------------------------------------
# rules: the core is pure (no project module outside the core, no I/O or runtime module, no I/O call)

CORE = "cic_swarm/core/"

CORE_MAY_IMPORT = frozenset(
    {
        # the standard library's pure parts
        "__future__",
        "abc",
        "cmath",
        "collections",
        "dataclasses",
        "enum",
        "functools",
        "itertools",
        "math",
        "numbers",
        "operator",
        "typing",
        "weakref",  # the fast backend's cache of compiled herds, keyed by the model
        # the numerics (cvxpy/clarabel: the reference fusion solver, imported lazily; numba: the compiled
        # kernels of the fast backend, cached on disk by numba itself)
        "numpy",
        "scipy",
        "cvxpy",
        "clarabel",
        "numba",
    }
)
# import_module for the lazy cvxpy (its argument is checked as an import); not importlib.resources (files)
CORE_MAY_IMPORT_EXACTLY = frozenset({"importlib", "importlib.import_module"})
CORE_IO_EXAMPLES = "zenoh, msgpack, typer, rich, matplotlib, socket, subprocess, threading, logging, os, sys, pathlib, time, json, tomllib, io"
CORE_IO_BUILTINS = frozenset({"open", "print", "input", "breakpoint", "exec", "eval"})
NUMPY_IO = frozenset(
    f"numpy.{n}"
    for n in (
        "save",
        "savez",
        "savez_compressed",
        "load",
        "loadtxt",
        "savetxt",
        "genfromtxt",
        "fromfile",
        "memmap",
    )
)


def check_core_project_imports(src: str, rel: str) -> list[Violation]:
    if not rel.startswith(CORE):
        return []
    return [
        Violation(
            rel,
            imp.line,
            "core-imports-only-core",
            f"imports {target!r}: the core imports nothing of the project outside cic_swarm.core "
            "(typed errors: cic_swarm.core.errors)",
        )
        for imp in imports(parse(src), rel)
        for target in project_targets(imp)
        if not under(target, "cic_swarm.core")
    ]


def check_core_modules(src: str, rel: str) -> list[Violation]:
    if not rel.startswith(CORE):
        return []
    out = []
    for imp in imports(parse(src), rel):
        if project_targets(imp):
            continue
        for target in [f"{imp.module}.{n}" for n in imp.names] or [imp.module]:
            if target in CORE_MAY_IMPORT_EXACTLY or any(under(target, m) for m in CORE_MAY_IMPORT):
                continue
            out.append(
                Violation(
                    rel,
                    imp.line,
                    "core-no-io-modules",
                    f"imports {target!r}: the core is pure numpy/scipy, no I/O or runtime module "
                    f"({CORE_IO_EXAMPLES}, ...); it may import {sorted(CORE_MAY_IMPORT | CORE_MAY_IMPORT_EXACTLY)}",
                )
            )
    return out


def check_core_io_calls(src: str, rel: str) -> list[Violation]:
    if not rel.startswith(CORE):
        return []
    tree = parse(src)
    names = aliases(tree)
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        what = None
        if isinstance(f, ast.Name) and f.id in CORE_IO_BUILTINS and f.id not in names:
            what = f"{f.id}()"
        elif qualname(f, names) in NUMPY_IO:
            what = f"{qualname(f, names)}()"
        elif isinstance(f, ast.Attribute) and f.attr == "tofile":
            what = ".tofile()"
        if what:
            out.append(Violation(rel, node.lineno, "core-no-io-calls", f"calls {what}: the core does no I/O"))
    return out


def test_core_imports_only_the_core() -> None:
    found = run(check_core_project_imports)
    assert not found, explain(found, "core-imports-only-core")


def test_core_imports_no_io_or_runtime_module() -> None:
    found = run(check_core_modules)
    assert not found, explain(found, "core-no-io-modules")


def test_core_does_no_io() -> None:
    found = run(check_core_io_calls)
    assert not found, explain(found, "core-no-io-calls")


# ---------------------------------------------------------------------------------------------------------
# rules: the dependency arrows point inward (cli → agent/world → core; agent/world → transport)

_INNER = (
    "cic_swarm.core",
    "cic_swarm.errors",
    "cic_swarm.runtime",
    "cic_swarm.transport",
    "cic_swarm.scenario",
    "cic_swarm.metrics",
)

LAYERS: dict[str, tuple[str, ...]] = {
    # module (and its submodules) → the project modules it may import, as strict as today's code allows
    # the package's __init__ (exactly; not its submodules): the Python API's facade, imported when first used
    # (for type checkers only at import time), so that `import cic_swarm` stays a leaf at run time
    "cic_swarm": ("cic_swarm.scenario", "cic_swarm.sim"),
    "cic_swarm.core": ("cic_swarm.core",),
    "cic_swarm.errors": ("cic_swarm.core.errors",),  # re-exports the core's typed errors
    "cic_swarm.runtime.clock": (),  # a leaf: everything else takes the clock
    "cic_swarm.transport": (
        "cic_swarm.transport",
        "cic_swarm.errors",
        "cic_swarm.core",  # inward: the wire carries the core's types (InfoPair) and reasons
        "cic_swarm.runtime.clock",  # inboxes time out on the process's clock
    ),
    "cic_swarm.runtime": (
        "cic_swarm.runtime",
        "cic_swarm.transport",
        "cic_swarm.errors",
        "cic_swarm.core.errors",
        "cic_swarm.core.faults",  # the endpoint's fault layer applies the core's (pure) fault model
    ),
    "cic_swarm.scenario": ("cic_swarm.core", "cic_swarm.errors"),
    "cic_swarm.scenarios": (),
    "cic_swarm.metrics": ("cic_swarm.core", "cic_swarm.errors", "cic_swarm.scenario"),
    "cic_swarm.agent": (*_INNER, "cic_swarm.agent"),
    "cic_swarm.world": (*_INNER, "cic_swarm.world"),
    "cic_swarm.sim": (
        *_INNER,
        "cic_swarm.agent",
        "cic_swarm.world",
        "cic_swarm.record.recorder",
    ),  # reference run
    "cic_swarm.supervisor": (*_INNER, "cic_swarm.world", "cic_swarm.corecache"),
    "cic_swarm.corecache": ("cic_swarm.core", "cic_swarm.scenario"),  # readies the compiled core for a run
    # recordings: the recorder and derived channels over the transport; the report drives a World
    "cic_swarm.record": (
        *_INNER,
        "cic_swarm.record",
        "cic_swarm.world",
        "cic_swarm.plot",
        "cic_swarm.monitor",
    ),
    "cic_swarm.sweep": (*_INNER, "cic_swarm.sim"),  # Monte-Carlo studies: many sim runs
    "cic_swarm.monitor": ("cic_swarm.errors", "cic_swarm.transport", "cic_swarm.runtime.clock"),
    "cic_swarm.security": (
        "cic_swarm.security",
        "cic_swarm.errors",
        "cic_swarm.transport.keys",
        "cic_swarm.runtime.clock",
    ),
    "cic_swarm.plot": ("cic_swarm.errors",),
    "cic_swarm.report": (),
}
OUTERMOST = ("cic_swarm.bench", "cic_swarm.cli")  # may import any layer (bench drives sim and supervisor)


def layer_of(module: str) -> str | None:
    if module == PKG:
        return PKG
    best = None
    for layer in LAYERS:
        if layer != PKG and under(module, layer) and (best is None or len(layer) > len(best)):
            best = layer
    return best


def check_layers(src: str, rel: str) -> list[Violation]:
    mod, _ = module_name(rel)
    layer = layer_of(mod)
    if layer is None:
        if any(under(mod, o) for o in OUTERMOST):
            return []
        return [Violation(rel, 1, "layers", f"{mod} is in no layer: add it to LAYERS (or OUTERMOST)")]
    allowed = LAYERS[layer]
    return [
        Violation(
            rel,
            imp.line,
            "layers",
            f"{layer} may import only {list(allowed) or 'nothing'} of the project, not {target!r} "
            "(arrows point inward: cli → agent/world → core, agent/world → transport)",
        )
        for imp in imports(parse(src), rel)
        for target in project_targets(imp)
        if not any(under(target, a) for a in allowed)
    ]


def check_agent_world_independent(src: str, rel: str) -> list[Violation]:
    mod, _ = module_name(rel)
    for mine, theirs in (("cic_swarm.agent", "cic_swarm.world"), ("cic_swarm.world", "cic_swarm.agent")):
        if under(mod, mine):
            return [
                Violation(rel, imp.line, "agent-world-independent", f"{mine} imports {target!r}")
                for imp in imports(parse(src), rel)
                for target in project_targets(imp)
                if under(target, theirs)
            ]
    return []


def check_nothing_imports_cli(src: str, rel: str) -> list[Violation]:
    if rel == "cic_swarm/cli.py":
        return []
    return [
        Violation(
            rel,
            imp.line,
            "nothing-imports-cli",
            "imports cic_swarm.cli: the Typer app is the outermost layer",
        )
        for imp in imports(parse(src), rel)
        for target in project_targets(imp)
        if under(target, "cic_swarm.cli")
    ]


def test_dependency_arrows_point_inward() -> None:
    found = run(check_layers)
    assert not found, explain(found, "layers")


def test_agent_and_world_never_import_each_other() -> None:
    found = run(check_agent_world_independent)
    assert not found, explain(found, "agent-world-independent")


def test_nothing_imports_the_cli() -> None:
    found = run(check_nothing_imports_cli)
    assert not found, explain(found, "nothing-imports-cli")


def test_every_layer_names_existing_modules() -> None:
    """The table cannot rot: every layer, and every module a layer may import, exists."""
    modules = {module_name(rel)[0] for rel in package_files()}
    named = set(LAYERS) | {a for allowed in LAYERS.values() for a in allowed} | set(OUTERMOST)
    missing = sorted(n for n in named if not any(under(m, n) for m in modules))
    assert not missing, f"LAYERS names modules that do not exist: {missing}"


# ---------------------------------------------------------------------------------------------------------
# rule: time is injected (a Clock), never read or waited on directly

TIME_ALLOWED: dict[str, str] = {
    "cic_swarm/runtime/clock.py": "the Clock itself (WallClock, VirtualClock, stopwatch)",
    "cic_swarm/bench/": "benchmarks measure real elapsed time and bound their budgets on the wall clock",
}
BANNED_TIME = frozenset(
    {
        "time.time",
        "time.time_ns",
        "time.monotonic",
        "time.monotonic_ns",
        "time.perf_counter",
        "time.perf_counter_ns",
        "time.process_time",
        "time.sleep",
        "datetime.datetime.now",
        "datetime.datetime.utcnow",
        "datetime.datetime.today",
        "datetime.date.today",
        "asyncio.sleep",
    }
)


def check_time_injected(src: str, rel: str) -> list[Violation]:
    if any(rel == a or (a.endswith("/") and rel.startswith(a)) for a in TIME_ALLOWED):
        return []
    return sorted(
        {
            Violation(
                rel,
                line,
                "time-injected",
                f"uses {q}: take a Clock (cic_swarm.runtime.clock: clock.now()/sleep_until()/wall(), "
                "or stopwatch to measure)",
            )
            for line, q in references(parse(src))
            if q in BANNED_TIME
        }
    )


def test_time_is_injected() -> None:
    found = run(check_time_injected)
    assert not found, explain(found, "time-injected")


def test_time_allow_list_is_live() -> None:
    files = package_files()
    stale = [
        a for a in TIME_ALLOWED if not any(f == a or (a.endswith("/") and f.startswith(a)) for f in files)
    ]
    assert not stale, f"TIME_ALLOWED names paths that no longer exist: {stale}"


# ---------------------------------------------------------------------------------------------------------
# rule: randomness is injected (a seeded numpy Generator), never the global state

NUMPY_RANDOM_OK = frozenset(
    {
        "default_rng",
        "Generator",
        "SeedSequence",
        "BitGenerator",
        "PCG64",
        "PCG64DXSM",
        "Philox",
        "SFC64",
        "MT19937",
    }
)
SEEDABLE = frozenset(f"numpy.random.{n}" for n in NUMPY_RANDOM_OK - {"Generator", "BitGenerator"})


def check_randomness_injected(src: str, rel: str) -> list[Violation]:
    tree = parse(src)
    names = aliases(tree)
    out: set[Violation] = set()

    def bad(line: int, what: str) -> None:
        out.add(Violation(rel, line, "randomness-injected", what))

    for imp in imports(tree, rel):
        if under(imp.module, "random"):
            bad(imp.line, "imports the stdlib random (global state): take a numpy.random.Generator")
    for line, q in references(tree):
        parts = q.split(".")
        if parts[:2] == ["numpy", "random"] and len(parts) > 2 and parts[2] not in NUMPY_RANDOM_OK:
            bad(line, f"uses {q} (numpy's global random state): draw from an injected Generator")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        callee = qualname(node.func, names)
        if callee in SEEDABLE:
            first = node.args[0] if node.args else None
            seedless = (first is None and not node.keywords) or (
                isinstance(first, ast.Constant) and first.value is None
            )
            if seedless:
                bad(node.lineno, f"{callee}() without a seed: seed it from the scenario")
        if isinstance(node.func, ast.Attribute) and node.func.attr == "rvs":
            if not any(k.arg == "random_state" for k in node.keywords):
                bad(node.lineno, ".rvs() without random_state= draws from numpy's global state")
    return sorted(out)


def test_randomness_is_injected() -> None:
    found = run(check_randomness_injected)
    assert not found, explain(found, "randomness-injected")


# ---------------------------------------------------------------------------------------------------------
# rule: Zenoh callbacks only enqueue (they run on Zenoh's receive thread: nothing may block or raise there)

BLOCKING_NAMES = frozenset(
    {
        "sleep",
        "wait",
        "join",
        "acquire",
        "recv",
        "get",
        "put",
        "publish",
        "send",
        "reply",
        "reply_err",
        "result",
    }
)


@dataclass
class CallbackReport:
    violations: list[Violation] = field(default_factory=list)
    verified: list[str] = field(default_factory=list)


def check_zenoh_callbacks(src: str, rel: str) -> CallbackReport:
    """In a module that imports zenoh: every Python callable handed to Zenoh — the callback and drop of
    ``zenoh.handlers.Callback(...)``, or a function passed as the handler of a ``declare_*``/``get`` — is one
    of: a nested function whose whole body is ``<sink>.put(<the sample, converted>)``; a sink's own ``put`` or
    ``close``; or such a function wrapped by a guard whose whole body is ``try: fn(arg) except Exception:``
    (count, log, never re-raise). A sink is a local holding an ``Inbox``/``Channel``."""
    tree = parse(src)
    report = CallbackReport()
    names = aliases(tree)
    if not any(under(v, "zenoh") for v in names.values()):
        return report
    module_defs = {fn.name: fn for fn in functions(tree)}

    def bad(line: int, what: str) -> None:
        report.violations.append(Violation(rel, line, "zenoh-callbacks-only-enqueue", what))

    for scope in functions(tree):
        nodes = list(own_nodes(scope))
        local_defs = {n.name: n for n in nodes if isinstance(n, ast.FunctionDef)}
        sinks = _sink_locals(nodes)
        handler_locals = {
            t.id
            for n in nodes
            if isinstance(n, ast.Assign) and isinstance(n.value, ast.Call)
            if qualname(n.value.func, names) == "zenoh.handlers.Callback"
            for t in n.targets
            if isinstance(t, ast.Name)
        }
        for call in (n for n in nodes if isinstance(n, ast.Call)):
            q = qualname(call.func, names)
            handed: list[ast.expr] = []
            if q == "zenoh.handlers.Callback":
                handed = call.args[:2] + [k.value for k in call.keywords if k.arg in ("callback", "drop")]
            elif isinstance(call.func, ast.Attribute) and _is_zenoh_declaration(call.func):
                arg = call.args[1] if len(call.args) > 1 else None
                arg = next((k.value for k in call.keywords if k.arg == "handler"), arg)
                if arg is not None and not (isinstance(arg, ast.Name) and arg.id in handler_locals):
                    if not (
                        isinstance(arg, ast.Call) and (qualname(arg.func, names) or "").startswith("zenoh.")
                    ):
                        handed = [arg]
            for expr in handed:
                _check_handed(expr, local_defs, module_defs, sinks, report, bad)
    return report


def _is_zenoh_declaration(func: ast.Attribute) -> bool:
    """``x.declare_subscriber(key, handler)``, ``session.get(key, handler)``, ``liveliness().get(…)``."""
    if func.attr.startswith("declare_"):
        return True
    receiver = ast.unparse(func.value)
    return func.attr == "get" and ("session" in receiver or "liveliness" in receiver)


def _sink_locals(nodes: list[ast.AST]) -> set[str]:
    out = set()
    for n in nodes:
        if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
            text = ast.unparse(n.annotation) + (ast.unparse(n.value) if n.value else "")
            if "Inbox" in text or "Channel" in text:
                out.add(n.target.id)
        elif isinstance(n, ast.Assign) and (
            "Inbox(" in ast.unparse(n.value) or "Channel(" in ast.unparse(n.value)
        ):
            out.update(t.id for t in n.targets if isinstance(t, ast.Name))
    return out


def _check_handed(
    expr: ast.expr,
    local_defs: Mapping[str, ast.FunctionDef],
    module_defs: Mapping[str, ast.FunctionDef | ast.AsyncFunctionDef],
    sinks: set[str],
    report: CallbackReport,
    bad: Callable[[int, str], None],
) -> None:
    if isinstance(expr, ast.Call) and isinstance(expr.func, ast.Attribute | ast.Name):
        guard_name = expr.func.attr if isinstance(expr.func, ast.Attribute) else expr.func.id
        guard = module_defs.get(guard_name)
        if guard is None or not expr.args:
            bad(expr.lineno, f"cannot verify the callback {ast.unparse(expr)!r}: not a known guard")
            return
        if _check_guard(guard, bad):
            report.verified.append(guard_name)
        _check_handed(expr.args[0], local_defs, module_defs, sinks, report, bad)
    elif isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name) and expr.value.id in sinks:
        if expr.attr in ("put", "close"):
            report.verified.append(ast.unparse(expr))
        else:
            bad(expr.lineno, f"callback {ast.unparse(expr)!r}: a sink may be handed only its put or close")
    elif isinstance(expr, ast.Name) and expr.id in local_defs:
        fn = local_defs[expr.id]
        if _only_enqueues(body_without_docstring(fn.body), sinks, fn, bad):
            report.verified.append(fn.name)
    elif isinstance(expr, ast.Lambda):
        if _is_sink_put(expr.body, sinks):
            report.verified.append("lambda")
        else:
            bad(expr.lineno, f"lambda callback {ast.unparse(expr)!r} does more than put into a sink")
    else:
        bad(expr.lineno, f"cannot verify that the callback {ast.unparse(expr)!r} only enqueues")


def _is_sink_put(node: ast.AST, sinks: set[str]) -> bool:
    if not (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "put"
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id in sinks
    ):
        return False
    for arg in [*node.args, *(k.value for k in node.keywords)]:
        for sub in ast.walk(arg):
            if isinstance(sub, ast.Await | ast.Yield | ast.YieldFrom | ast.Lambda | ast.NamedExpr):
                return False
            if isinstance(sub, ast.Call):
                callee = sub.func.attr if isinstance(sub.func, ast.Attribute) else getattr(sub.func, "id", "")
                if callee in BLOCKING_NAMES:
                    return False
    return True


def _only_enqueues(
    body: list[ast.stmt], sinks: set[str], fn: ast.FunctionDef, bad: Callable[[int, str], None]
) -> bool:
    if len(body) == 1 and isinstance(body[0], ast.Expr) and _is_sink_put(body[0].value, sinks):
        return True
    if len(body) == 1 and isinstance(body[0], ast.Try):  # an unguarded callback may carry its own guard
        t = body[0]
        if (
            len(t.body) == 1
            and isinstance(t.body[0], ast.Expr)
            and _is_sink_put(t.body[0].value, sinks)
            and _guard_handlers_ok(t)
        ):
            return True
    what = "; ".join(f"line {s.lineno}: {ast.unparse(s).splitlines()[0][:70]}" for s in body) or "nothing"
    bad(fn.lineno, f"callback {fn.name!r} must only hand the sample to a sink's put; it does: {what}")
    return False


def _guard_handlers_ok(t: ast.Try) -> bool:
    """The handlers catch everything (``Exception``), log, and never re-raise; no else/finally."""
    return (
        any(_broad(h.type) for h in t.handlers)
        and not t.orelse
        and not t.finalbody
        and all(
            not any(isinstance(n, ast.Raise) for n in ast.walk(h))
            and any(is_logging_call(n) for n in ast.walk(h))
            for h in t.handlers
        )
    )


def _is_adoption(stmt: ast.stmt) -> bool:
    """``if <test>: _adopt_thread()`` — the one statement a guard may run before the callback, inside its
    ``try``: the Zenoh thread keeps its Python thread state (zenoh_bus._adopt_thread: a C call under the GIL,
    no wait); the test may call nothing but ``threading.get_ident``."""
    return (
        isinstance(stmt, ast.If)
        and not stmt.orelse
        and len(stmt.body) == 1
        and ast.unparse(stmt.body[0]) == "_adopt_thread()"
        and all(
            ast.unparse(n.func) == "threading.get_ident"
            for n in ast.walk(stmt.test)
            if isinstance(n, ast.Call)
        )
    )


def _check_guard(guard: ast.FunctionDef | ast.AsyncFunctionDef, bad: Callable[[int, str], None]) -> bool:
    params = {a.arg for a in guard.args.args} - {"self"}
    inner = [n for n in body_without_docstring(guard.body) if isinstance(n, ast.FunctionDef)]
    ok = False
    if len(inner) == 1:
        body = body_without_docstring(inner[0].body)
        if len(body) == 1 and isinstance(body[0], ast.Try):
            t = body[0]
            calls = t.body[1:] if len(t.body) == 2 and _is_adoption(t.body[0]) else t.body
            call = calls[0].value if len(calls) == 1 and isinstance(calls[0], ast.Expr) else None
            ok = (
                isinstance(call, ast.Call)
                and isinstance(call.func, ast.Name)
                and call.func.id in params
                and _guard_handlers_ok(t)
            )
    if not ok:
        bad(
            guard.lineno,
            f"guard {guard.name!r} must be one nested function whose body is `try: fn(arg)` with handlers that "
            "log and never re-raise (nothing may propagate into Zenoh)",
        )
    return ok


def test_zenoh_callbacks_only_enqueue() -> None:
    report = check_zenoh_callbacks(read(ZENOH_MODULE), ZENOH_MODULE)
    others = [
        r
        for rel in package_files()
        if rel != ZENOH_MODULE
        for r in check_zenoh_callbacks(read(rel), rel).violations
    ]
    found = sorted(set(report.violations + others))
    assert not found, explain(found, "zenoh-callbacks-only-enqueue")
    assert report.verified, f"no Zenoh callback found in {ZENOH_MODULE}: the checker no longer sees them"


# ---------------------------------------------------------------------------------------------------------
# rule: config objects are frozen dataclasses


def _is_config_name(name: str) -> bool:
    return name.endswith(("Config", "Spec")) or name == "Scenario"


def check_configs_frozen(src: str, rel: str) -> list[Violation]:
    out = []
    for node in ast.walk(parse(src)):
        if isinstance(node, ast.ClassDef) and _is_config_name(node.name):
            frozen = any(
                isinstance(d, ast.Call)
                and ast.unparse(d.func).split(".")[-1] == "dataclass"
                and any(
                    k.arg == "frozen" and isinstance(k.value, ast.Constant) and k.value.value is True
                    for k in d.keywords
                )
                for d in node.decorator_list
            )
            if not frozen:
                out.append(
                    Violation(
                        rel, node.lineno, "configs-frozen", f"{node.name} must be a @dataclass(frozen=True)"
                    )
                )
    return out


def test_config_objects_are_frozen_dataclasses() -> None:
    found = run(check_configs_frozen)
    assert not found, explain(found, "configs-frozen")
    seen = [
        n.name
        for rel in package_files()
        for n in ast.walk(parse(read(rel)))
        if isinstance(n, ast.ClassDef) and _is_config_name(n.name)
    ]
    assert len(seen) >= 5, seen


# ---------------------------------------------------------------------------------------------------------
# rules: errors (no bare except; no broad except that swallows; package exceptions subclass builtins)

BROAD = frozenset({"Exception", "BaseException"})

BROAD_EXCEPT_ALLOWED: dict[tuple[str, str], str] = {
    # (file, function) → why swallowing a broad exception is right there
    ("cic_swarm/world/main.py", "run_world"): (
        "best effort: tell the run that the world failed while the original exception propagates (re-raised)"
    ),
    ("cic_swarm/core/kernels.py", "_fused_cholesky"): (
        "numba's nopython mode can catch only `Exception` (np.linalg.cholesky raises LinAlgError on a matrix "
        "that is not positive definite); the kernel turns it into its not-PD flag, which the caller acts on"
    ),
    ("cic_swarm/core/kernels.py", "_cholesky"): (
        "as in _fused_cholesky: numba's nopython mode can catch only `Exception`; it becomes the not-PD flag"
    ),
    ("cic_swarm/bench/fusion.py", "_cvxpy_worker"): (
        "a benchmark child reports any failure to its parent over the pipe (the parent decides); the last "
        "send may fail when the parent is gone"
    ),
}


def check_no_bare_except(src: str, rel: str) -> list[Violation]:
    return [
        Violation(
            rel, n.lineno, "no-bare-except", "bare `except:` (catches SystemExit and KeyboardInterrupt)"
        )
        for n in ast.walk(parse(src))
        if isinstance(n, ast.ExceptHandler) and n.type is None
    ]


def _broad(node: ast.expr | None) -> bool:
    if node is None:
        return False
    if isinstance(node, ast.Tuple):
        return any(_broad(e) for e in node.elts)
    return ast.unparse(node).removeprefix("builtins.") in BROAD


def check_no_silent_broad_except(
    src: str, rel: str, allowed: Mapping[tuple[str, str], str] = BROAD_EXCEPT_ALLOWED
) -> list[Violation]:
    tree = parse(src)
    names = aliases(tree)
    where = enclosing_function(tree)
    out = []
    for node in ast.walk(tree):
        if (rel, where.get(id(node), "")) in allowed:
            continue
        if isinstance(node, ast.ExceptHandler) and _broad(node.type):
            acts = any(isinstance(n, ast.Raise) or is_logging_call(n) for n in ast.walk(node))
            if not acts:
                out.append(
                    Violation(
                        rel,
                        node.lineno,
                        "no-silent-broad-except",
                        f"`except {ast.unparse(node.type or node)}` swallows without re-raising or logging: catch the "
                        "specific error, or log/re-raise (or add to BROAD_EXCEPT_ALLOWED with the reason)",
                    )
                )
        elif isinstance(node, ast.Call) and qualname(node.func, names) == "contextlib.suppress":
            if any(_broad(a) for a in node.args):
                out.append(
                    Violation(
                        rel,
                        node.lineno,
                        "no-silent-broad-except",
                        f"{ast.unparse(node)} swallows every error silently: suppress the specific one",
                    )
                )
    return out


def check_exceptions(sources: Mapping[str, str]) -> list[Violation]:
    """Every exception class of the package derives from CicError (defined in core/errors.py) and from the
    builtin a caller would expect (ValueError, RuntimeError, ArithmeticError, ...), as python-control's do;
    none derives from a third-party exception. (A private ``_Name`` exception, control flow inside one module,
    needs neither base.)"""
    builtin_exc = {
        n for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)
    }
    classes: dict[str, tuple[str, int, list[str]]] = {}
    for rel, src in sources.items():
        for node in ast.walk(parse(src)):
            if isinstance(node, ast.ClassDef):
                classes[node.name] = (rel, node.lineno, [ast.unparse(b) for b in node.bases])

    @functools.cache
    def ancestry(name: str) -> frozenset[str]:
        if name not in classes:
            return frozenset({name})
        out: set[str] = {name}
        for base in classes[name][2]:
            out |= ancestry(base)
        return frozenset(out)

    out = []
    errors_module = "cic_swarm/core/errors.py"
    for name, (rel, line, _bases) in sorted(classes.items()):
        anc = ancestry(name) - {name}
        is_exc = bool(anc & builtin_exc) or name.endswith(("Error", "Exception"))

        def bad(what: str, rel: str = rel, line: int = line) -> None:
            out.append(Violation(rel, line, "exceptions-subclass-builtins", what))

        if not is_exc:
            if rel == errors_module:
                bad(f"{name}: {errors_module} defines exception classes only")
            continue
        foreign = sorted(a for a in anc if a not in classes and a not in builtin_exc and a != "object")
        if foreign:
            bad(f"{name} derives from {foreign}: package exceptions derive from CicError and builtins only")
        if name == "CicError":
            if rel != errors_module:
                bad(f"CicError must be defined in {errors_module}")
            continue
        if name.startswith("_"):
            continue  # a module's private control-flow exception: it never reaches a caller
        if "KeyboardInterrupt" in anc:
            continue  # an interrupt carrying a partial result (sim.RunInterrupted) is not an error:
            # deriving from Exception (CicError) would let `except Exception` swallow Ctrl-C
        if "CicError" not in anc:
            bad(f"{name} must derive from CicError (the base of every error cic_swarm raises on purpose)")
        if not (anc & (builtin_exc - BROAD)):
            bad(
                f"{name} must also derive from the builtin a caller would expect (ValueError, RuntimeError, ...)"
            )
    if "CicError" not in classes:
        out.append(Violation(errors_module, 1, "exceptions-subclass-builtins", "CicError is not defined"))
    return out


def test_no_bare_except() -> None:
    found = run(check_no_bare_except)
    assert not found, explain(found, "no-bare-except")


def test_no_broad_except_swallows_silently() -> None:
    found = run(check_no_silent_broad_except)
    assert not found, explain(found, "no-silent-broad-except")


def test_broad_except_allow_list_is_live() -> None:
    """Each allowed (file, function) still exists and still exempts something (the list stays minimal)."""
    stale = []
    for rel, fn in BROAD_EXCEPT_ALLOWED:
        if not (ROOT / rel).is_file():
            stale.append(f"{rel}: no such file")
            continue
        without = check_no_silent_broad_except(read(rel), rel, allowed={})
        with_it = check_no_silent_broad_except(read(rel), rel, allowed={(rel, fn): "?"})
        if without == with_it:
            stale.append(f"{rel}: {fn} swallows nothing broad any more")
    assert not stale, f"stale BROAD_EXCEPT_ALLOWED entries: {stale}"


def test_package_exceptions_subclass_builtins() -> None:
    found = check_exceptions({rel: read(rel) for rel in package_files()})
    assert not found, explain(found, "exceptions-subclass-builtins")


# ---------------------------------------------------------------------------------------------------------
# rules of runtime.md and style.md's process model: one module builds keys; children are spawned; no print;
# argv only in the CLI; public core functions documented

KEYS_MODULE = "cic_swarm/transport/keys.py"


def _docstring_nodes(tree: ast.Module) -> set[int]:
    return {
        id(n.value)
        for n in ast.walk(tree)
        if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)
    }


def check_keys_only_in_keys_module(src: str, rel: str) -> list[Violation]:
    if rel == KEYS_MODULE:
        return []
    tree = parse(src)
    docs = _docstring_nodes(tree)
    out = []
    for n in ast.walk(tree):
        text = None
        if not isinstance(n, ast.Constant | ast.JoinedStr):
            continue
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs:
            text = n.value
        elif isinstance(n, ast.JoinedStr) and n.values and isinstance(n.values[0], ast.Constant):
            text = str(n.values[0].value)
        if text is not None and text.startswith("cic/@"):
            out.append(
                Violation(
                    rel,
                    n.lineno,
                    "keys-only-in-keys-py",
                    f"formats a key string {text[:40]!r}: only {KEYS_MODULE} builds keys (runtime.md §2)",
                )
            )
    return out


def check_children_spawned(src: str, rel: str) -> list[Violation]:
    """Children by spawn or fork+exec (subprocess), never a bare fork of a process that may hold a session."""
    tree = parse(src)
    names = aliases(tree)
    out = []

    def bad(line: int, what: str) -> None:
        out.append(Violation(rel, line, "children-spawned", what))

    for line, q in references(tree):
        if q in ("os.fork", "os.forkpty"):
            bad(line, f"{q}: never fork a process that may hold a Zenoh session (spawn, or subprocess)")
        if q in ("multiprocessing.Process", "multiprocessing.Pool"):
            bad(line, f"{q} uses the default (fork) context: use multiprocessing.get_context('spawn')")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        q = qualname(node.func, names) or ""
        if q.endswith(("get_context", "set_start_method")) and q.startswith("multiprocessing"):
            arg = node.args[0] if node.args else None
            if not (isinstance(arg, ast.Constant) and arg.value == "spawn"):
                bad(node.lineno, f"{q}({ast.unparse(arg) if arg else ''}): children use the 'spawn' context")
        if q == "concurrent.futures.ProcessPoolExecutor" and not any(
            k.arg == "mp_context" for k in node.keywords
        ):
            bad(node.lineno, "ProcessPoolExecutor without mp_context= forks: pass get_context('spawn')")
    return out


def check_no_print(src: str, rel: str) -> list[Violation]:
    tree = parse(src)
    names = aliases(tree)
    return [
        Violation(rel, n.lineno, "no-print", "print(): output goes through the CLI's Rich console or logging")
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Name)
        and n.func.id == "print"
        and "print" not in names
    ]


def check_argv_only_in_cli(src: str, rel: str) -> list[Violation]:
    if rel == "cic_swarm/cli.py":
        return []
    tree = parse(src)
    out = [
        Violation(rel, line, "argv-only-in-cli", "reads sys.argv: mains take a config, the CLI parses argv")
        for line, q in references(tree)
        if q == "sys.argv"
    ]
    out += [
        Violation(
            rel, imp.line, "argv-only-in-cli", f"imports {imp.module!r}: only cic_swarm/cli.py parses argv"
        )
        for imp in imports(tree, rel)
        if any(under(imp.module, m) for m in ("typer", "click", "argparse"))
    ]
    return out


def check_core_public_docstrings(src: str, rel: str) -> list[Violation]:
    if not rel.startswith(CORE):
        return []
    return [
        Violation(
            rel,
            n.lineno,
            "core-public-docstrings",
            f"public {n.name} has no docstring (numpydoc: shapes, units, the paper equation)",
        )
        for n in parse(src).body
        if isinstance(n, ast.FunctionDef | ast.ClassDef)
        and not n.name.startswith("_")
        and not ast.get_docstring(n)
    ]


def test_keys_are_built_only_in_keys_module() -> None:
    found = run(check_keys_only_in_keys_module)
    assert not found, explain(found, "keys-only-in-keys-py")


def test_children_are_spawned_never_forked() -> None:
    found = run(check_children_spawned)
    assert not found, explain(found, "children-spawned")


def test_no_print() -> None:
    found = run(check_no_print)
    assert not found, explain(found, "no-print")


def test_argv_is_parsed_only_by_the_cli() -> None:
    found = run(check_argv_only_in_cli)
    assert not found, explain(found, "argv-only-in-cli")


def test_public_core_functions_are_documented() -> None:
    found = run(check_core_public_docstrings)
    assert not found, explain(found, "core-public-docstrings")


# ---------------------------------------------------------------------------------------------------------
# rules on the repository: tests layout; every scenario loaded by a test; ruff enforces the zenoh boundary

TEST_DIRS = ("unit", "component", "integration", "system")
TESTS_TOP = frozenset({"__init__.py", "conftest.py", "data", *TEST_DIRS})
_SKIP_DIRS = frozenset({"__pycache__", "node_modules", "venv", "build", "dist", "runs"})


def repo_files() -> list[str]:
    out = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [
            d
            for d in dirnames
            if not d.startswith(".") and d not in _SKIP_DIRS and not d.endswith(".egg-info")
        ]
        rel_dir = Path(dirpath).relative_to(ROOT)
        out += [(rel_dir / f).as_posix() for f in filenames]
    return sorted(out)


def check_tests_layout(paths: Iterable[str]) -> list[Violation]:
    out = []
    for rel in paths:
        parts = rel.split("/")
        name = parts[-1]
        if parts[0] == "tests" and len(parts) >= 2 and parts[1] not in TESTS_TOP:
            out.append(
                Violation(rel, 0, "tests-layout", f"tests/ holds only {sorted(TESTS_TOP)}, not {parts[1]!r}")
            )
        is_test = name.endswith(".py") and (name.startswith("test_") or name.endswith("_test.py"))
        in_place = parts[0] == "tests" and len(parts) >= 3 and parts[1] in TEST_DIRS
        if is_test and not in_place:
            out.append(
                Violation(rel, 0, "tests-layout", f"a test module outside tests/{{{','.join(TEST_DIRS)}}}/")
            )
    return out


def test_tests_live_in_the_four_suites() -> None:
    found = check_tests_layout(repo_files())
    assert not found, explain(found, "tests-layout")
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert conf["tool"]["pytest"]["ini_options"]["testpaths"] == ["tests"]


SCENARIO_DIRS = ("cic_swarm/scenarios", "deploy/scenarios")
SCENARIO_LOADERS = frozenset({"load_scenario", "loads_scenario", "scenario_text"})


def scenario_files() -> list[str]:
    return sorted(
        f"{d}/{p.name}" for d in SCENARIO_DIRS if (ROOT / d).is_dir() for p in (ROOT / d).glob("*.toml")
    )


def check_scenarios_loaded(scenarios: Iterable[str], tests: Mapping[str, str]) -> list[Violation]:
    """A scenario is loaded by a test if a test names it (``"paper-5x5-inverse"``, ``…/name.toml``), or if a
    test function loads every file of its directory: calls a loader and ``embedded_scenarios()`` (the
    package's directory) or globs a path built from ``"deploy"`` and ``"scenarios"`` (deploy/scenarios/)."""
    named: set[str] = set()
    covers: set[str] = set()
    for src in tests.values():
        tree = parse(src)
        for n in ast.walk(tree):
            if isinstance(n, ast.Constant) and isinstance(n.value, str):
                named.add(n.value.rsplit("/", 1)[-1].removesuffix(".toml"))
        for fn in functions(tree):
            nodes = list(own_nodes(fn))
            callees = {
                n.func.attr if isinstance(n.func, ast.Attribute) else getattr(n.func, "id", "")
                for n in nodes
                if isinstance(n, ast.Call)
            }
            if not callees & SCENARIO_LOADERS:
                continue
            if "embedded_scenarios" in callees:
                covers.add("cic_swarm/scenarios")
            for n in nodes:
                if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute):
                    if n.func.attr in ("glob", "rglob", "iterdir"):
                        consts = {c.value for c in ast.walk(n.func.value) if isinstance(c, ast.Constant)}
                        if {"deploy", "scenarios"} <= consts:
                            covers.add("deploy/scenarios")
    return [
        Violation(
            p,
            0,
            "scenarios-loaded",
            "no test loads this scenario (style.md: anything a user can run, the suite runs)",
        )
        for p in scenarios
        if p.rsplit("/", 1)[0] not in covers and p.rsplit("/", 1)[-1].removesuffix(".toml") not in named
    ]


def test_every_scenario_is_loaded_by_a_test() -> None:
    scenarios = scenario_files()
    assert any(s.startswith("cic_swarm/scenarios/") for s in scenarios), scenarios
    found = check_scenarios_loaded(scenarios, {rel: read(rel) for rel in suite_files()})
    assert not found, explain(found, "scenarios-loaded")


RUFF_TID251_MAY_BE_IGNORED = {
    ZENOH_MODULE: "the one module that touches Zenoh",
    "cic_swarm/runtime/clock.py": "the Clock: the one place that reads time",
    "cic_swarm/bench/*": "benchmarks measure real elapsed time (see TIME_ALLOWED)",
    "tests/**": "tests run real processes on the wall clock (deadlines, never fixed sleeps)",
    "benchmarks/**": "scripts that measure real elapsed time",
}


def check_ruff_config(pyproject: Mapping[str, Any]) -> list[Violation]:
    """ruff's banned-api (TID251) enforces the zenoh and time boundaries while code is written; every file
    where TID251 is ignored is one the AST rules above allow."""
    lint = pyproject.get("tool", {}).get("ruff", {}).get("lint", {})
    banned = lint.get("flake8-tidy-imports", {}).get("banned-api", {})
    out = []

    def bad(what: str) -> None:
        out.append(Violation("pyproject.toml", 0, "ruff-enforces-boundaries", what))

    if "TID" not in lint.get("select", []) and "TID251" not in lint.get("select", []):
        bad("ruff does not select TID (banned-api)")
    for api in ("zenoh", "time.time", "time.monotonic", "time.sleep", "time.perf_counter"):
        if api not in banned:
            bad(f"banned-api does not ban {api!r}")
    for pattern, codes in lint.get("per-file-ignores", {}).items():
        if (
            any(c in ("TID", "TID2", "TID25", "TID251") for c in codes)
            and pattern not in RUFF_TID251_MAY_BE_IGNORED
        ):
            bad(
                f"per-file-ignores lets {pattern!r} use banned APIs: only {sorted(RUFF_TID251_MAY_BE_IGNORED)}"
            )
    return out


def test_ruff_enforces_the_zenoh_and_time_boundaries() -> None:
    found = check_ruff_config(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8")))
    assert not found, explain(found, "ruff-enforces-boundaries")


# ---------------------------------------------------------------------------------------------------------
# self-tests: every checker reports a synthetic violation, at the marked line (``# <-``), and accepts the
# compliant form — so no rule above can pass vacuously


def _snippet(src: str) -> tuple[str, int]:
    src = textwrap.dedent(src).lstrip("\n") + "\n"
    marked = [i for i, line in enumerate(src.splitlines(), 1) if line.rstrip().endswith("# <-")]
    assert len(marked) == 1, "mark the offending line with `# <-`"
    return src, marked[0]


RULES: dict[Checker, str] = {
    check_zenoh_import: "zenoh-only-in-zenoh_bus",
    check_core_project_imports: "core-imports-only-core",
    check_core_modules: "core-no-io-modules",
    check_core_io_calls: "core-no-io-calls",
    check_layers: "layers",
    check_agent_world_independent: "agent-world-independent",
    check_nothing_imports_cli: "nothing-imports-cli",
    check_time_injected: "time-injected",
    check_randomness_injected: "randomness-injected",
    check_configs_frozen: "configs-frozen",
    check_no_bare_except: "no-bare-except",
    check_no_silent_broad_except: "no-silent-broad-except",
    check_keys_only_in_keys_module: "keys-only-in-keys-py",
    check_children_spawned: "children-spawned",
    check_no_print: "no-print",
    check_argv_only_in_cli: "argv-only-in-cli",
    check_core_public_docstrings: "core-public-docstrings",
}
"""The per-file checkers and the rule each reports (the others have their own self-tests below)."""

# (path, source): each source violates its checker's rule on the line marked ``# <-``
VIOLATING: dict[Checker, list[tuple[str, str]]] = {
    check_zenoh_import: [
        ("cic_swarm/transport/bus.py", "import zenoh  # <-"),
        ("cic_swarm/agent/main.py", "from zenoh import handlers  # <-"),
        ("cic_swarm/cli.py", "def f():\n    import zenoh.ext  # <-"),
        ("cic_swarm/world/main.py", "import importlib\nz = importlib.import_module('zenoh')  # <-"),
    ],
    check_core_project_imports: [
        ("cic_swarm/core/kalman.py", "from cic_swarm.errors import EstimatorError  # <-"),
        ("cic_swarm/core/kalman.py", "from cic_swarm.transport import messages  # <-"),
        ("cic_swarm/core/kalman.py", "from .. import scenario  # <-"),
    ],
    check_core_modules: [
        *[("cic_swarm/core/fusion.py", f"import {m}  # <-") for m in CORE_IO_EXAMPLES.split(", ")],
        ("cic_swarm/core/fusion.py", "from importlib import resources  # <-"),
        ("cic_swarm/core/fusion.py", "import random  # <-"),
    ],
    check_core_io_calls: [
        ("cic_swarm/core/models.py", "def f(p):\n    return open(p).read()  # <-"),
        ("cic_swarm/core/models.py", "def f(x):\n    print(x)  # <-"),
        ("cic_swarm/core/models.py", "def f():\n    return input()  # <-"),
        ("cic_swarm/core/models.py", "import numpy as np\nX = np.load('x.npy')  # <-"),
    ],
    check_layers: [
        ("cic_swarm/transport/messages.py", "from cic_swarm.scenario import Scenario  # <-"),
        ("cic_swarm/transport/bus.py", "from cic_swarm.agent.main import run_agent  # <-"),
        ("cic_swarm/transport/keys.py", "from cic_swarm.runtime.loop import serve  # <-"),
        ("cic_swarm/runtime/clock.py", "from cic_swarm.transport.bus import Inbox  # <-"),
        ("cic_swarm/scenario.py", "from cic_swarm.transport.keys import Keys  # <-"),
        ("cic_swarm/agent/main.py", "from cic_swarm.supervisor import UpConfig  # <-"),
        ("cic_swarm/world/main.py", "from cic_swarm.sim import run_sim  # <-"),
        ("cic_swarm/newthing.py", "x = 1  # <-"),
    ],
    check_agent_world_independent: [
        ("cic_swarm/agent/main.py", "from cic_swarm.world.plant import Plant  # <-"),
        ("cic_swarm/world/main.py", "from cic_swarm import agent  # <-"),
        ("cic_swarm/world/plant.py", "from ..agent import herder  # <-"),
    ],
    check_nothing_imports_cli: [
        ("cic_swarm/supervisor.py", "from cic_swarm.cli import app  # <-"),
        ("cic_swarm/bench/runtime.py", "from cic_swarm import cli  # <-"),
    ],
    check_time_injected: [
        ("cic_swarm/agent/main.py", "import time\nt = time.monotonic()  # <-"),
        ("cic_swarm/world/main.py", "import time as _t\n_t.sleep(dt)  # <-"),
        ("cic_swarm/sim.py", "from time import perf_counter  # <-"),
        ("cic_swarm/cli.py", "import time\ndef f(clock=time.time):  # <-\n    pass"),
        ("cic_swarm/monitor.py", "from datetime import datetime\nnow = datetime.now()  # <-"),
        ("cic_swarm/bench_like.py", "import time\ntime.sleep(dt)  # <-"),  # not under bench/
    ],
    check_randomness_injected: [
        ("cic_swarm/world/plant.py", "import random  # <-"),
        ("cic_swarm/world/plant.py", "import numpy as np\nnp.random.seed(0)  # <-"),
        ("cic_swarm/world/plant.py", "import numpy as np\nx = np.random.normal(size=3)  # <-"),
        ("cic_swarm/scenario.py", "from numpy.random import rand  # <-"),
        ("cic_swarm/scenario.py", "from numpy import random as npr\nx = npr.uniform()  # <-"),
        ("cic_swarm/scenario.py", "import numpy as np\nrng = np.random.default_rng()  # <-"),
        ("cic_swarm/scenario.py", "from numpy.random import default_rng\nrng = default_rng(None)  # <-"),
        ("cic_swarm/bench/dkf.py", "from scipy import stats\nx = stats.norm.rvs(size=3)  # <-"),
    ],
    check_configs_frozen: [
        (
            "cic_swarm/agent/main.py",
            "from dataclasses import dataclass\n@dataclass\nclass AgentConfig:  # <-\n    run: str",
        ),
        (
            "cic_swarm/scenario.py",
            "import dataclasses\n@dataclasses.dataclass(frozen=False)\nclass EvaderSpec:  # <-\n    x: float",
        ),
        ("cic_swarm/scenario.py", "class Scenario:  # <-\n    pass"),
    ],
    check_no_bare_except: [
        ("cic_swarm/monitor.py", "try:\n    pass\nexcept:  # <-\n    pass"),
    ],
    check_no_silent_broad_except: [
        (
            "cic_swarm/supervisor.py",
            "def f(g):\n    try:\n        g()\n    except Exception:  # <-\n        return None",
        ),
        ("cic_swarm/supervisor.py", "try:\n    pass\nexcept (ValueError, BaseException):  # <-\n    pass"),
        (
            "cic_swarm/supervisor.py",
            "import contextlib\nwith contextlib.suppress(Exception):  # <-\n    pass",
        ),
        (
            "cic_swarm/world/main.py",
            "from contextlib import suppress\ndef other():\n    with suppress(Exception):  # <-\n        pass",
        ),
    ],
    check_keys_only_in_keys_module: [
        ("cic_swarm/monitor.py", "ROOT = 'cic/@v1'  # <-"),
        ("cic_swarm/agent/main.py", "def k(run):\n    return f'cic/@v1/{run}/world/tick'  # <-"),
    ],
    check_children_spawned: [
        ("cic_swarm/supervisor.py", "import os\npid = os.fork()  # <-"),
        (
            "cic_swarm/bench/fusion.py",
            "import multiprocessing\nctx = multiprocessing.get_context('fork')  # <-",
        ),
        ("cic_swarm/bench/fusion.py", "from multiprocessing import get_context\nctx = get_context()  # <-"),
        (
            "cic_swarm/bench/fusion.py",
            "import multiprocessing\np = multiprocessing.Process(target=print)  # <-",
        ),
        (
            "cic_swarm/bench/dkf.py",
            "from concurrent.futures import ProcessPoolExecutor\np = ProcessPoolExecutor(4)  # <-",
        ),
    ],
    check_no_print: [
        ("cic_swarm/world/main.py", "def f(e):\n    print(e)  # <-\n    return 1"),
    ],
    check_argv_only_in_cli: [
        ("cic_swarm/agent/main.py", "import sys\nargs = sys.argv[1:]  # <-"),
        ("cic_swarm/world/main.py", "import argparse  # <-"),
    ],
    check_core_public_docstrings: [
        ("cic_swarm/core/models.py", "def evader_velocity(x):  # <-\n    return x"),
    ],
}

# (path, source): compliant forms each checker must accept
COMPLIANT: dict[Checker, list[tuple[str, str]]] = {
    check_zenoh_import: [(ZENOH_MODULE, "import zenoh")],
    check_core_project_imports: [
        (
            "cic_swarm/core/kalman.py",
            "from cic_swarm.core.errors import EstimatorError\nfrom . import fusion",
        ),
    ],
    check_core_modules: [
        (
            "cic_swarm/core/fusion.py",
            "import importlib\nimport numpy as np\nimport scipy.linalg.lapack\nfrom typing import Any\n"
            "from importlib import import_module\ncp = importlib.import_module('cvxpy')",
        ),
    ],
    check_core_io_calls: [
        (
            "cic_swarm/core/models.py",
            "import numpy as np\nx = np.zeros(3)\ny = np.linalg.solve(np.eye(3), x)",
        ),
    ],
    check_layers: [
        (
            "cic_swarm/transport/bus.py",
            "from cic_swarm.errors import RunError\nfrom cic_swarm.runtime.clock import Clock\n"
            "from cic_swarm.core.kalman import InfoPair",
        ),
        (
            "cic_swarm/agent/main.py",
            "from cic_swarm.core.kalman import InfoPair\nfrom cic_swarm.transport.bus import Bus\n"
            "from cic_swarm.runtime.loop import serve",
        ),
        (
            "cic_swarm/cli.py",
            "from cic_swarm.agent.main import run_agent\nfrom cic_swarm.world.main import run_world",
        ),
    ],
    check_agent_world_independent: [
        ("cic_swarm/agent/main.py", "from cic_swarm.agent.herder import HerderCore")
    ],
    check_nothing_imports_cli: [("cic_swarm/cli.py", "from cic_swarm.cli import app")],
    check_time_injected: [
        ("cic_swarm/runtime/clock.py", "import time\nstopwatch = time.perf_counter"),
        ("cic_swarm/bench/ic.py", "import time\nt0 = time.perf_counter()"),
        (
            "cic_swarm/agent/main.py",
            "import time\nfrom cic_swarm.runtime.clock import WallClock\nc = WallClock()\n"
            "c.sleep_until(c.now() + 1)\ns = time.strftime('%Y')",
        ),
    ],
    check_randomness_injected: [
        (
            "cic_swarm/scenario.py",
            "import numpy as np\nrng = np.random.default_rng([0, 1])\nss = np.random.SeedSequence(3)\n"
            "def f(rng: np.random.Generator) -> float:\n    return rng.normal()",
        ),
    ],
    check_configs_frozen: [
        (
            "cic_swarm/agent/main.py",
            "from dataclasses import dataclass\n@dataclass(frozen=True)\nclass AgentConfig:\n    run: str",
        ),
    ],
    check_no_bare_except: [("cic_swarm/monitor.py", "try:\n    pass\nexcept ValueError:\n    pass")],
    check_no_silent_broad_except: [
        (
            "cic_swarm/transport/bus.py",
            "import logging\n_log = logging.getLogger()\ndef f(g):\n    try:\n        g()\n"
            "    except Exception:\n        _log.exception('g failed')\n    try:\n        g()\n"
            "    except BaseException:\n        cleanup = 1\n        raise",
        ),
        (
            "cic_swarm/world/main.py",
            "import contextlib\ndef run_world():\n    with contextlib.suppress(Exception):\n        pass",
        ),
    ],
    check_keys_only_in_keys_module: [
        (KEYS_MODULE, "ROOT = 'cic/@v1'"),
        (
            "cic_swarm/cli.py",
            '"""Subscribe to cic/@v1/RUN/** to see a run."""\nHELP = "e.g. \'cic/@v1/RUN/*/status\'"',
        ),
    ],
    check_children_spawned: [
        (
            "cic_swarm/bench/fusion.py",
            "import multiprocessing\nimport subprocess\nctx = multiprocessing.get_context('spawn')\n"
            "p = ctx.Process(target=print)\nsubprocess.Popen(['true'])",
        ),
    ],
    check_no_print: [("cic_swarm/cli.py", "from rich.console import Console\nConsole().print('hi')")],
    check_argv_only_in_cli: [("cic_swarm/cli.py", "import sys\nimport typer\nargs = sys.argv")],
    check_core_public_docstrings: [
        ("cic_swarm/core/models.py", 'def f(x):\n    """Doc."""\n    return x\ndef _g(x):\n    return x'),
    ],
}


def _cases(table: Mapping[Checker, list[tuple[str, str]]]) -> list[Any]:
    return [
        pytest.param(check, rel, src, id=f"{RULES[check]}-{i}")
        for check, cases in table.items()
        for i, (rel, src) in enumerate(cases)
    ]


def test_every_rule_has_self_tests() -> None:
    assert set(VIOLATING) == set(RULES) == set(COMPLIANT)


@pytest.mark.parametrize(("check", "rel", "src"), _cases(VIOLATING))
def test_rule_reports_a_violation(check: Checker, rel: str, src: str) -> None:
    text, line = _snippet(src)
    found = check(text, rel)
    assert any(v.rule == RULES[check] and v.line == line and v.path == rel for v in found), found
    assert all(str(v).startswith(f"{rel}:{v.line}: [{v.rule}] ") for v in found)


@pytest.mark.parametrize(("check", "rel", "src"), _cases(COMPLIANT))
def test_rule_accepts_compliant_code(check: Checker, rel: str, src: str) -> None:
    assert check(src + "\n", rel) == []


_ZENOH_OK = '''
import logging
import zenoh
from cic_swarm.transport.bus import Inbox

_log = logging.getLogger(__name__)


class Bus:
    def _guard(self, fn):
        def callback(arg):
            try:
                fn(arg)
            except Exception:
                self.errors += 1
                _log.exception("error in a zenoh callback")

        return callback

    def subscribe(self, key):
        inbox: Inbox[bytes] = Inbox(10)

        def on_sample(sample: zenoh.Sample) -> None:
            """Only enqueue."""
            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

        handler = zenoh.handlers.Callback(self._guard(on_sample), inbox.close, indirect=False)
        return self._session.declare_subscriber(key, handler)

    def channel(self, key):
        return self._session.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
'''


def test_zenoh_callback_checker_accepts_an_enqueueing_callback() -> None:
    report = check_zenoh_callbacks(_ZENOH_OK, ZENOH_MODULE)
    assert report.violations == []
    assert sorted(report.verified) == ["_guard", "inbox.close", "on_sample"]


_ADOPTING = "            try:\n                if threading.get_ident() not in _ADOPTED:\n                    _adopt_thread()\n"


def test_zenoh_callback_checker_accepts_the_thread_adoption_and_nothing_else_there() -> None:
    ok = _ZENOH_OK.replace("            try:\n", _ADOPTING, 1)
    assert check_zenoh_callbacks(ok, ZENOH_MODULE).violations == []
    for other in (
        _ADOPTING.replace("_adopt_thread()", "time.sleep(dt)"),
        _ADOPTING.replace("threading.get_ident()", "wait_for_it()"),
        _ADOPTING + "                _adopt_thread()\n",
    ):
        report = check_zenoh_callbacks(_ZENOH_OK.replace("            try:\n", other, 1), ZENOH_MODULE)
        assert [v.rule for v in report.violations] == ["zenoh-callbacks-only-enqueue"], other


@pytest.mark.parametrize(
    ("old", "new"),
    [
        # the callback does more than put: it waits
        (
            "            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))\n",
            "            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))\n            time.sleep(dt)\n",
        ),
        # the callback runs logic (a handler and a reply) on Zenoh's thread
        (
            "            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))\n",
            "            sample.reply(key, handler(str(sample.key_expr)))\n",
        ),
        # a blocking call hidden in the item it enqueues
        ("sample.payload.to_bytes()", "bus.get('x', 1.0)"),
        # the guard re-raises: the exception reaches Zenoh, which prints and swallows it
        ('                _log.exception("error in a zenoh callback")\n', "                raise\n"),
        # the guard swallows without logging
        ('                _log.exception("error in a zenoh callback")\n', "                pass\n"),
        # a lambda that publishes
        ("self._guard(on_sample)", "lambda s: self.publish('k', s.payload.to_bytes())"),
        # a bound method of something that is not a sink
        ("inbox.close", "self._session.close"),
        # a callable the checker cannot see into
        ("self._guard(on_sample)", "some_module.handler"),
        # a function passed as a declaration's handler directly
        (
            "self._session.declare_subscriber(key, handler)",
            "self._session.declare_subscriber(key, self.on_any)",
        ),
    ],
)
def test_zenoh_callback_checker_reports_more_than_enqueueing(old: str, new: str) -> None:
    assert old in _ZENOH_OK
    report = check_zenoh_callbacks(_ZENOH_OK.replace(old, new, 1), ZENOH_MODULE)
    assert report.violations and all(v.rule == "zenoh-callbacks-only-enqueue" for v in report.violations)


def test_broad_except_allow_list_exempts_only_its_function() -> None:
    src, line = _snippet(
        """
        import contextlib
        def run_world():
            with contextlib.suppress(Exception):
                pass
        def serve():
            with contextlib.suppress(Exception):  # <-
                pass
        """
    )
    found = check_no_silent_broad_except(src, "cic_swarm/world/main.py")
    assert [v.line for v in found] == [line]


def test_exception_checker_reports_a_class_without_builtin_or_base() -> None:
    good = "class CicError(Exception):\n    pass\nclass ConfigError(CicError, ValueError):\n    pass\n"
    assert check_exceptions({"cic_swarm/core/errors.py": good}) == []
    cases = {
        "class BadError(CicError):\n    pass\n": "must also derive from the builtin",
        "class LooseError(ValueError):\n    pass\n": "must derive from CicError",
        "class WrapError(CicError, zenoh.ZError):\n    pass\n": "derives from ['zenoh.ZError']",
        "class Helper:\n    pass\n": "defines exception classes only",
    }
    for extra, message in cases.items():
        found = check_exceptions({"cic_swarm/core/errors.py": good + extra})
        assert found and {v.line for v in found} == {5}, (extra, found)
        assert any(message in v.detail for v in found), (extra, found)
    # through a package class: TransportError(RunError) inherits RunError's builtin
    other = {"cic_swarm/transport/bus.py": "class TransportError(RunError):\n    pass\n"}
    base = good + "class RunError(CicError, RuntimeError):\n    pass\n"
    assert check_exceptions({"cic_swarm/core/errors.py": base, **other}) == []
    assert check_exceptions({"cic_swarm/transport/bus.py": "class CicError(Exception):\n    pass\n"})


def test_tests_layout_checker_reports_misplaced_tests() -> None:
    ok = [
        "tests/unit/test_a.py",
        "tests/system/conftest.py",
        "tests/data/wire_v1/generate.py",
        "tests/__init__.py",
    ]
    assert check_tests_layout(ok) == []
    for bad in (
        "tests/test_top.py",
        "tests/perf/test_x.py",
        "cic_swarm/test_inside.py",
        "tests/data/test_d.py",
        "x_test.py",
    ):
        assert check_tests_layout([*ok, bad]), bad


def test_scenario_checker_reports_an_unloaded_scenario() -> None:
    scenarios = ["cic_swarm/scenarios/a.toml", "cic_swarm/scenarios/b.toml", "deploy/scenarios/c.toml"]
    names_a = {"tests/unit/test_s.py": "def test_a():\n    load_scenario('a')\n"}
    assert [v.path for v in check_scenarios_loaded(scenarios, names_a)] == scenarios[1:]
    every_embedded = {
        "tests/unit/t.py": "def test_all():\n    for n in embedded_scenarios():\n        load_scenario(n)\n"
    }
    assert [v.path for v in check_scenarios_loaded(scenarios, every_embedded)] == ["deploy/scenarios/c.toml"]
    every_deployed = {
        "tests/unit/t.py": "def test_d():\n    for p in (REPO / 'deploy' / 'scenarios').glob('*.toml'):\n"
        "        load_scenario(p)\n"
    }
    assert [v.path for v in check_scenarios_loaded(scenarios, every_deployed)] == scenarios[:2]
    listing_only = {"tests/unit/t.py": "def test_list():\n    assert embedded_scenarios()\n"}
    assert len(check_scenarios_loaded(scenarios, listing_only)) == 3


def test_ruff_config_checker_reports_a_loose_config() -> None:
    good = {
        "tool": {
            "ruff": {
                "lint": {
                    "select": ["E", "TID"],
                    "flake8-tidy-imports": {
                        "banned-api": {
                            k: {"msg": "no"}
                            for k in (
                                "zenoh",
                                "time.time",
                                "time.monotonic",
                                "time.sleep",
                                "time.perf_counter",
                            )
                        }
                    },
                    "per-file-ignores": {ZENOH_MODULE: ["TID251"], "tests/**": ["TID251"]},
                }
            }
        }
    }
    assert check_ruff_config(good) == []
    loose = {
        "tool": {
            "ruff": {
                "lint": {
                    **good["tool"]["ruff"]["lint"],
                    "per-file-ignores": {"cic_swarm/transport/*": ["TID251"]},
                }
            }
        }
    }
    assert [v.rule for v in check_ruff_config(loose)] == ["ruff-enforces-boundaries"]
    unbanned = {"tool": {"ruff": {"lint": {"select": ["TID"]}}}}
    assert len(check_ruff_config(unbanned)) == 5


# ---------------------------------------------------------------------------------------------------------
# rule: the reactors and the transport read in small pieces (no function over 60 lines there)

SHORT_FUNCTIONS = (
    "cic_swarm/agent",
    "cic_swarm/world",
    "cic_swarm/transport",
    "cic_swarm/runtime",
    "cic_swarm/sim.py",
)
MAX_FUNCTION_LINES = 60


def test_no_long_function_in_the_runtime() -> None:
    long = []
    for base in SHORT_FUNCTIONS:
        root = ROOT / base
        for path in sorted(root.rglob("*.py")) if root.is_dir() else [root]:
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "functions over 60 lines (split them):\n" + "\n".join(long)
