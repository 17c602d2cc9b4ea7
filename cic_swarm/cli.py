"""The ``cic-swarm`` command line (Typer): parse → config → call a main. No logic lives here.

Exit codes (:data:`EXIT_CODES`): 0 the run met its scenario, 1 it did not (the herding tolerance or another
bar), 2 bad input or a run that cannot complete (the error on one line per problem, no traceback), 3 an
internal error (a bug: one line naming the log file that holds the traceback), 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Final, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from cic_swarm.errors import CicError, ConfigError, RunError
from cic_swarm.runtime.modes import MODES, get_mode
from cic_swarm.scenario import DEFAULT_SCENARIO, embedded_scenarios, load_scenario

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_CODES: Final = {
    EXIT_OK: "the run met its scenario (herding tolerance and every other bar)",
    EXIT_FAILED: "the run missed its herding tolerance or another bar of its scenario",
    EXIT_BAD_INPUT: "bad input, or a run that cannot complete (one line per problem)",
    EXIT_INTERNAL: "internal error, a bug (one line naming the log file with the traceback)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C); sim and up write a partial summary.json",
}

app = typer.Typer(
    name="cic-swarm",
    help="Distributed multi-robot herding: Implicit Control + CO-DKF estimation, one process per robot over Zenoh."
    "\n\nExit codes: " + "; ".join(f"{c} {what}" for c, what in EXIT_CODES.items()) + ".",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
)


class Objective(StrEnum):
    """The fusion objectives of :data:`cic_swarm.scenario.FUSION_OBJECTIVES` (a test keeps them equal)."""

    trace_info = "trace_info"
    trace_cov = "trace_cov"
    logdet = "logdet"


bench_app = typer.Typer(
    help="Benchmarks (ratios against a baseline measured in the same run).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")


def _show_version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("cic-swarm")
        except PackageNotFoundError:  # run from a source tree that is not installed
            from cic_swarm import __version__ as v
        console.print(f"cic-swarm {v}")
        raise typer.Exit()


class LogLevel(StrEnum):
    debug = "debug"
    info = "info"
    warning = "warning"
    error = "error"


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is when a record is emitted (as :data:`logging.lastResort` does)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def _configure_logging(level: str) -> None:
    """Log records of ``level`` and above to stderr, one line each (time, level, logger, message); ``up``
    passes the level to every child, whose stderr is its log file. Other handlers of the root logger stay."""
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _StderrHandler)]:
        root.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level.upper())


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_show_version, is_eager=True, help="Print the version and exit."),
    ] = False,
    verbose: Annotated[
        int,
        typer.Option(
            "--verbose", "-v", count=True, help="More log output: -v info, -vv debug (default warning)."
        ),
    ] = 0,
    log_level: Annotated[
        LogLevel | None,
        typer.Option(
            "--log-level",
            case_sensitive=False,
            help="Log level (overrides -v). `up` passes it to every child process: see DIR/logs/*.log.",
        ),
    ] = None,
) -> None:
    """Distributed multi-robot herding: Implicit Control + CO-DKF estimation, one process per robot over Zenoh.

    Options before the command (`cic-swarm -v up`) apply to every command.
    """
    level = log_level.value if log_level is not None else ("warning", "info", "debug")[min(verbose, 2)]
    _configure_logging(level)


# Wide tables stay readable when the output is a file or a pipe (Rich would otherwise assume 80 columns).
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])


def _complete_scenario(incomplete: str) -> list[str]:
    """Shell completion of a scenario argument: the embedded names (paths are the shell's own)."""
    return [n for n in embedded_scenarios() if n.startswith(incomplete)]


ScenarioArg = Annotated[
    str,
    typer.Argument(
        help="An embedded scenario name (see `cic-swarm scenarios`) or a path to a TOML file.",
        autocompletion=_complete_scenario,
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="KEY=VALUE",
        help="Override a scenario field by its dotted path, VALUE in TOML (repeatable; later ones win): "
        "--set estimation.R=0.05 --set duration_s=10 --set 'evaders[0].position=[1.0, 2.0]'. "
        "Checked like the file: an error names the field.",
    ),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out", "-o", help="Directory for summary.json and timeseries.npz (default: runs/<scenario>-<mode>)."
    ),
]
SeedOpt = Annotated[
    int | None,
    typer.Option("--seed", min=0, help="Override the scenario's seed (an integer ≥ 0; before any --set)."),
]
RecordOpt = Annotated[
    Path | None,
    typer.Option(
        "--record", help="Record every message (and Foxglove's derived channels) to this MCAP file."
    ),
]


def _record_file(path: Path) -> Path:
    """``path`` as a recording to write, checked before the run (exit 2, one line): its folder is created."""
    if path.is_dir():
        raise ConfigError(f"--record: {path} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--record: cannot create {path.parent}: {e.strerror or e}") from None
    return path


def _named(option: str, check: Callable[[str], Any], value: str) -> Any:
    """``check(value)``, its ConfigError reworded to name the command-line option."""
    try:
        return check(value)
    except ConfigError as e:
        raise ConfigError(f"{option}: {e}") from None


def _writable_dir(path: Path) -> Path:
    """``path`` as an output directory, checked before any work is done: created if missing; a ConfigError
    (exit 2, one line) if it is a file or cannot be written — not a traceback after the whole run."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out: {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".cic-swarm-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ConfigError(f"--out: cannot write to {path}: {e.strerror or e}") from None
    return path


def _fail(e: CicError) -> None:
    err_console.print("[red]error:[/red] " + escape(str(e)), highlight=False, soft_wrap=True)
    raise typer.Exit(EXIT_BAD_INPUT)


def _say_interrupted(out_dir: Path, duration_s: float, wrote: bool, what: str = "") -> None:
    """After Ctrl-C: where the run stopped and what was written (the partial summary.json, if any)."""
    import json

    path = out_dir / "summary.json"
    summary = json.loads(path.read_text(encoding="utf-8")) if wrote and path.is_file() else None
    if summary is None:
        err_console.print(f"[yellow]interrupted[/yellow] before the run started{what}: nothing written")
    elif summary.get("complete", True):
        err_console.print(f"[yellow]interrupted[/yellow] after the run ended{what}: {path} is whole")
    else:
        err_console.print(
            f"[yellow]interrupted[/yellow] at t = {summary['sim_time_s']:.2f} s of {duration_s:g} s{what}: "
            f'wrote the partial {path} ("complete": false) and {out_dir / "timeseries.npz"}',
            highlight=False,
            soft_wrap=True,
        )


def _crash_log(e: BaseException) -> Path:
    """Write the traceback of an unexpected exception (with the command line and versions) to a new file."""
    import os
    import platform
    import tempfile
    import traceback

    from cic_swarm import __version__

    fd, name = tempfile.mkstemp(prefix="cic-swarm-error-", suffix=".log")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(f"command: {' '.join(sys.argv)}\n")
        f.write(f"cic-swarm {__version__}, Python {platform.python_version()}, {platform.platform()}\n\n")
        f.write("".join(traceback.format_exception(e)))
    return Path(name)


def _guard(fn: Callable[[], int]) -> None:
    """Run a command body: its return value is the exit code; a CicError is bad input (exit 2, its message);
    Ctrl-C is exit 130; anything else is a bug: one line naming the log file with the traceback, exit 3."""
    try:
        code = fn()
    except CicError as e:
        _fail(e)
    except KeyboardInterrupt:
        err_console.print("[yellow]interrupted[/yellow]")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except (typer.Exit, typer.Abort, typer.BadParameter):
        raise
    except Exception as e:
        log = _crash_log(e)
        err_console.print(
            f"[red]internal error:[/red] {escape(type(e).__name__)}: {escape(str(e).splitlines()[0] if str(e) else '')}"
            f" — a bug in cic-swarm; the traceback is in {escape(str(log))} (exit {EXIT_INTERNAL})",
            highlight=False,
            soft_wrap=True,
        )
        raise typer.Exit(EXIT_INTERNAL) from None
    raise typer.Exit(code)


class ModeName(StrEnum):
    """The modes of :data:`cic_swarm.runtime.modes.MODES`, as Typer choices (a test keeps them equal)."""

    lockstep = "lockstep"
    realtime = "realtime"


ModeOpt = Annotated[
    ModeName,
    typer.Option("--mode", help="; ".join(f"{m.name}: {m.help}" for m in MODES.values()) + "."),
]


def _progress(quiet: bool) -> Any:
    """The progress bar of a run (sim, up) on stderr: description, bar, simulated time, time remaining."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[t]}"),
        TimeRemainingColumn(),
        console=err_console,
        disable=quiet,
        transient=True,
    )


def _ints(option: str, text: str) -> tuple[int, ...]:
    """A comma-separated list of integers of a ``bench`` option (``5,10,20``), or a ConfigError naming it."""
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{option}: expected comma-separated integers, got {text!r}") from None


@app.command()
def sim(
    scenario: ScenarioArg = DEFAULT_SCENARIO,
    out: OutOpt = None,
    seed: SeedOpt = None,
    sets: SetOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    protocol: Annotated[
        ModeName,
        typer.Option(
            "--protocol",
            help="The stepping protocol on the virtual clock: lockstep (the reference: = up --mode lockstep) "
            "or realtime (deterministic: network latency is virtual time, computing takes none).",
        ),
    ] = ModeName.lockstep,
    record: RecordOpt = None,
) -> None:
    """Run a scenario in one process (the reference run): progress, a verdict table, summary.json, timeseries.npz."""

    from cic_swarm.corecache import ready
    from cic_swarm.report import exit_code, print_verdict
    from cic_swarm.sim import RunInterrupted, run_sim
    from cic_swarm.supervisor import LOADING_CORE, compile_spawner

    def go() -> int:
        from cic_swarm.record.recorder import SimRecord
        from cic_swarm.scenario import scenario_text

        sc = load_scenario(scenario, seed=seed, overrides=sets or ())
        out_dir = _writable_dir(out or Path("runs") / f"{sc.name}-sim")
        rec = None if record is None else SimRecord(_record_file(record), scenario_text(scenario, sets or ()))
        try:
            with _progress(quiet) as prog:
                task = prog.add_task(f"sim {sc.name}", total=sc.steps, t=LOADING_CORE)
                ready(sc, compile_spawner())
                result = run_sim(
                    sc,
                    progress=lambda k, K: prog.update(task, completed=k, t=f"t = {k * sc.dt_s:6.1f} s"),
                    protocol=protocol.value,
                    record=rec,
                )
        except RunInterrupted as e:
            if e.result is not None:
                e.result.write(out_dir)
            _say_interrupted(out_dir, sc.duration_s, e.result is not None)
            return EXIT_INTERRUPTED
        result.write(out_dir)
        print_verdict(result.summary, console)
        console.print(f"wrote {out_dir / 'summary.json'} and {out_dir / 'timeseries.npz'}")
        if rec is not None:
            console.print(f"recorded {rec.path}")
        return exit_code(result.summary)

    _guard(go)


JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON (one document on stdout) for scripts.")]


@app.command()
def scenarios(as_json: JsonOpt = False) -> None:
    """List the embedded scenarios (also in deploy/scenarios/)."""
    import json

    from rich.table import Table

    def go() -> int:
        rows: list[dict[str, Any]] = []
        for name in embedded_scenarios():
            s = load_scenario(name)
            rows.append(
                {
                    "name": name,
                    "default": name == DEFAULT_SCENARIO,
                    "herders": s.N,
                    "evaders": s.M,
                    "duration_s": s.duration_s,
                    "control": s.herd.control,
                    "fusion": None if s.estimation is None else s.estimation.fusion,
                }
            )
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
            return 0
        t = Table(title="Embedded scenarios")
        for c in ("name", "herders × evaders", "duration", "control", "estimation"):
            t.add_column(c, no_wrap=(c == "name"))
        for r in rows:
            t.add_row(
                r["name"] + (" (default)" if r["default"] else ""),
                f"{r['herders']} × {r['evaders']}",
                f"{r['duration_s']:g} s",
                r["control"],
                "—" if r["fusion"] is None else f"CO-DKF {r['fusion']}",
            )
        console.print(t)
        return 0

    _guard(go)


@app.command()
def plot(run_dir: Annotated[Path, typer.Argument(help="A run directory written by `sim` or `up`.")]) -> None:
    """Draw PNG figures of a finished run (trajectories, errors versus time, estimation RMSE)."""
    from cic_swarm.plot import plot_run

    def go() -> int:
        for p in plot_run(run_dir):
            console.print(f"wrote {p}")
        return 0

    _guard(go)


RunOpt = Annotated[str, typer.Option("--run", help="Run id: several runs can share one network.")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect", "-c", help="Zenoh endpoint to connect to, e.g. tcp/192.0.2.10:7447 (repeatable)."
    ),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option("--listen", "-l", help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0)."),
]
ZenohConfOpt = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="A Zenoh JSON5 file (see deploy/zenoh/); flags override it."),
]
MulticastOpt = Annotated[
    bool, typer.Option("--multicast", help="Enable multicast scouting (one LAN only; off by default).")
]
TlsOpt = Annotated[
    Path | None,
    typer.Option(
        "--tls",
        help="A `cic-swarm certs` folder: mutual TLS with this process's role certificate and the run's "
        "access control (endpoints are tls/HOST:PORT).",
    ),
]


def _bus_config(
    mode: str,
    listen: list[str] | None,
    connect: list[str] | None,
    zenoh_config: Path | None,
    multicast: bool,
    tls: Path | None = None,
    role: str = "",
) -> Any:
    """The session config of a command: its flags, over ``--zenoh-config``, and ``--tls`` (the certificates
    of ``role``, checked first: an expired, foreign or other role's certificate is a one-line error)."""
    from cic_swarm.transport.zenoh_bus import BusConfig

    over: dict[str, Any] = {"mode": mode}
    if tls is not None:
        from cic_swarm.security.acl import zenoh_settings
        from cic_swarm.security.certs import load_identity

        over["settings"] = zenoh_settings(load_identity(tls, role))
        for option, endpoints in (("--listen", listen), ("--connect", connect)):
            plain = [ep for ep in endpoints or () if not ep.startswith("tls/")]
            if plain:
                raise ConfigError(f"{option} {plain[0]}: with --tls every endpoint is tls/HOST:PORT")
        if mode != "client" and not listen:
            over["listen"] = ("tls/127.0.0.1:0",)
    if listen:
        over["listen"] = tuple(listen)
    if connect:
        over["connect"] = tuple(connect)
    if multicast:
        over["multicast"] = True
    if zenoh_config is not None:
        return BusConfig.from_file(zenoh_config, **over)
    return BusConfig(**over)


def _graceful_sigterm() -> None:
    """In a child process: SIGTERM → SystemExit, so `with` blocks close the Zenoh session cleanly (and the
    world writes what it has); a line on stderr marks the process's log."""
    import os
    import signal

    def handler(signum: int, frame: Any) -> None:
        os.write(2, f"cic-swarm: {signal.Signals(signum).name} received, stopping\n".encode())
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


@app.command()
def certs(
    directory: Annotated[Path, typer.Argument(help="Folder for the certificates (created if missing).")],
    herders: Annotated[int, typer.Option("--herders", "-n", min=1, help="N: certificates herder-0 … N-1.")],
    run: Annotated[
        str | None, typer.Option("--run", help="The run id the access control is for (default: any run).")
    ] = None,
    days: Annotated[float, typer.Option("--days", help="How long the certificates are valid \\[d].")] = 30.0,
    force: Annotated[
        bool, typer.Option("--force", help="Replace certificates already in DIRECTORY.")
    ] = False,
) -> None:
    """A run's certificate authority and a key + certificate per role (world, herder-i, operator, monitor,
    router), keys 0600, and a Zenoh config per role in DIRECTORY/zenoh/ (mutual TLS + access control)."""
    from cic_swarm.security.acl import zenoh_json5
    from cic_swarm.security.certs import load_identity, make_run_certs
    from cic_swarm.transport.zenoh_bus import MAX_MESSAGE_BYTES

    def go() -> int:
        made = make_run_certs(directory, herders, run=run, days=days, force=force)
        conf_dir = directory / "zenoh"
        conf_dir.mkdir(exist_ok=True)
        for role in made.roles:
            identity = load_identity(directory, role)
            (conf_dir / f"{role}.json5").write_text(
                zenoh_json5(identity, MAX_MESSAGE_BYTES), encoding="utf-8"
            )
        scope = f"run {run}" if run else "any run id"
        console.print(
            f"wrote the authority and {len(made.roles)} role certificates ({', '.join(made.roles[:3])} …) for "
            f"{scope} to {directory}, valid until {made.not_after:%Y-%m-%d %H:%M} UTC; Zenoh configs in "
            f"{conf_dir}. Give each machine ca.crt and its own role's .crt/.key only (ca.key stays here)."
        )
        return 0

    _guard(go)


@app.command()
def up(
    scenario: ScenarioArg = DEFAULT_SCENARIO,
    out: OutOpt = None,
    mode: ModeOpt = ModeName.lockstep,
    seed: SeedOpt = None,
    sets: SetOpt = None,
    run: Annotated[
        str | None,
        typer.Option("--run", help="Run id (default: run-<random>); monitors use it (list, echo)."),
    ] = None,
    router_listen: Annotated[
        str | None,
        typer.Option(
            "--router-listen",
            help="Endpoint the router child listens on, e.g. tcp/127.0.0.1:7447 (default: a free loopback port).",
        ),
    ] = None,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    secure: Annotated[
        bool,
        typer.Option(
            "--secure", help="Make certificates for this run in OUT/certs (1 day) and use them as --tls."
        ),
    ] = False,
    roster_timeout: Annotated[
        float, typer.Option(min=0.0, help="How long to wait for every process to join \\[s].")
    ] = 60.0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    record: RecordOpt = None,
    view: Annotated[
        bool,
        typer.Option("--view", help="Serve the live Foxglove view (ws://127.0.0.1:PORT) beside the run."),
    ] = False,
    view_port: Annotated[int, typer.Option(min=1, max=65535, help="Port of --view.")] = 8765,
) -> None:
    """A whole distributed run on this machine: a router, the world and one OS process per herder over Zenoh.

    Waits for the roster, starts the run, shows progress, prints the verdict, writes summary.json and
    timeseries.npz, stops every child. Exit codes as `cic-swarm --help` lists them; Ctrl-C stops everything
    and leaves the partial summary.json ("complete": false) of the time reached.
    """
    from cic_swarm.report import exit_code, print_verdict
    from cic_swarm.supervisor import UpConfig, run_up
    from cic_swarm.transport.keys import validate_run
    from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, loopback_endpoint

    def go() -> int:
        # every input is checked before anything is created or started
        mode_name = get_mode(mode.value).name
        sc = load_scenario(scenario, seed=seed, overrides=sets or ())
        run_id = {} if run is None else {"run": _named("--run", validate_run, run)}
        if secure and tls is not None:
            raise ConfigError("give --secure (certificates made for the run) or --tls DIR, not both")
        router = router_listen or loopback_endpoint()
        if (tls is not None or secure) and router_listen is None:
            router = "tls/" + router.split("/", 1)[1]
        _named("--router-listen", lambda ep: BusConfig(mode="router", listen=(ep,)), router)
        out_dir = _writable_dir(out or Path("runs") / f"{sc.name}-{mode_name}")
        cfg = UpConfig(
            scenario_ref=scenario,
            scenario=sc,
            out_dir=out_dir,
            mode=mode_name,
            seed=seed,
            overrides=tuple(sets or ()),
            log_level=logging.getLevelName(logging.getLogger().level).lower(),
            roster_timeout_s=roster_timeout,
            zenoh_config=zenoh_config,
            record=None if record is None else _record_file(record),
            view_port=view_port if view else None,
            **run_id,
        )
        certs = tls
        if secure:
            from cic_swarm.security.certs import make_run_certs

            certs = make_run_certs(out_dir / "certs", sc.N, run=cfg.run, days=1.0, force=True).directory
        if certs is not None:
            from cic_swarm.security.certs import herder_role, load_identity

            cfg = dataclasses.replace(cfg, tls_dir=certs.resolve())
            for role in ("router", "world", "operator", *(herder_role(i) for i in range(sc.N))):
                load_identity(certs, role)  # every child's certificate checked before any child starts
        tls_dir = cfg.tls_dir

        def make_bus(connect: list[str]) -> Any:
            return ZenohBus(_bus_config("client", None, connect, zenoh_config, False, tls_dir, "operator"))

        err_console.print(
            f"[bold]cic-swarm up[/bold] {sc.name}: router + world + {sc.N} herder processes ({mode_name})"
        )
        # one line, never wrapped, for scripts and for the monitoring commands (list/echo/hz --connect)
        err_console.print(f"run {cfg.run} router {router}", soft_wrap=True, highlight=False, markup=False)
        with _progress(quiet) as prog:
            task = prog.add_task(f"up {sc.name}", total=sc.duration_s, t="starting")
            try:
                summary = run_up(
                    cfg,
                    make_bus,
                    router,
                    lambda t, T, state: prog.update(task, completed=t, t=f"t = {t:6.1f} s  {state}"),
                )
            except KeyboardInterrupt:
                # the world, stopped by SIGTERM, wrote what it had (a partial summary.json) before exiting
                _say_interrupted(out_dir, sc.duration_s, True, what=" (every child process was stopped)")
                return EXIT_INTERRUPTED
        print_verdict(summary, console)
        console.print(
            f"wrote {out_dir / 'summary.json'} and {out_dir / 'timeseries.npz'} (process logs in {out_dir / 'logs'})"
        )
        if record is not None:
            console.print(f"recorded {record}")
        return exit_code(summary)

    _guard(go)


@app.command()
def world(
    scenario: ScenarioArg,
    run: RunOpt,
    out: OutOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    multicast: MulticastOpt = False,
    seed: SeedOpt = None,
    sets: SetOpt = None,
    autostart: Annotated[
        bool, typer.Option("--autostart", help="Start by itself once every herder has joined (no `up`).")
    ] = False,
    mode: ModeOpt = ModeName.lockstep,
    start_timeout: Annotated[
        float, typer.Option(min=0.0, help="How long to wait for the start \\[s].")
    ] = 300.0,
    record_to: Annotated[
        Path | None,
        typer.Option(
            "--record",
            metavar="<path>",
            help="Record the world's traffic (all of the run's messages) to this MCAP file.",
        ),
    ] = None,
) -> None:
    """The world process: truth, sensors, the scenario queryable and the verdict (for several machines)."""
    from cic_swarm.report import exit_code, passed
    from cic_swarm.scenario import scenario_text
    from cic_swarm.transport.zenoh_bus import ZenohBus
    from cic_swarm.world.main import WorldConfig, run_world

    def go() -> int:
        _graceful_sigterm()
        sc = load_scenario(scenario, seed=seed, overrides=sets or ())
        cfg = WorldConfig(
            run=run,
            scenario_toml=scenario_text(scenario, sets or ()),  # what the agents fetch: with the overrides
            scenario_source=Path(scenario).name,
            seed=seed,
            out_dir=str(_writable_dir(out or Path("runs") / f"{sc.name}-{run}")),
            autostart=autostart,
            mode=mode.value,
            start_timeout_s=start_timeout,
        )
        recorder = None
        if record_to is not None:
            from cic_swarm.record.recorder import ProcessRecorder
            from cic_swarm.runtime.clock import WallClock

            recorder = ProcessRecorder(_record_file(record_to), run, cfg.scenario_toml, WallClock())
        try:
            with ZenohBus(_bus_config("peer", listen, connect, zenoh_config, multicast, tls, "world")) as bus:
                summary = run_world(cfg, bus, tap=recorder)
        finally:
            if recorder is not None:
                recorder.close()
        console.print(
            f"world {run}: {'SUCCESS' if passed(summary) else 'FAILED'}, max error "
            f"{summary['final_error_max_m']:.3f} m; wrote {cfg.out_dir}/summary.json"
        )
        return exit_code(summary)

    _guard(go)


@app.command("compile-kernels", hidden=True)
def compile_kernels(
    names: Annotated[list[str], typer.Argument(help="Kernels of cic_swarm.core.kernels to compile.")],
) -> None:
    """Compile kernels into numba's cache and print where their entries are, as JSON (the second compiling
    process of `up` and `sim` on a fresh install: cic_swarm.corecache)."""

    def go() -> int:
        import json

        from cic_swarm.core import kernels
        from cic_swarm.corecache import compile_and_report

        bad = [n for n in names if n not in kernels.SIGNATURES]
        if bad:
            raise ConfigError(
                f"not kernels: {', '.join(bad)} (one of {', '.join(sorted(kernels.SIGNATURES))})"
            )
        typer.echo(json.dumps(compile_and_report(names)))
        return 0

    _guard(go)


@app.command()
def agent(
    run: RunOpt,
    id: Annotated[int, typer.Option("--id", min=0, help="This herder's index i.")],
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    multicast: MulticastOpt = False,
    seed: SeedOpt = None,
    join_timeout: Annotated[
        float, typer.Option(min=0.0, help="How long to wait for the world and the start \\[s].")
    ] = 300.0,
) -> None:
    """One herder process: fetches the scenario from the world, estimates, fuses, runs IC, commands itself."""
    from cic_swarm.agent.main import RECONNECTS, AgentConfig, SessionBroken, run_agent
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        _graceful_sigterm()
        if not connect and not multicast and zenoh_config is None:
            raise ConfigError(
                "agent: give --connect ENDPOINT (the router or the world), --zenoh-config, or --multicast"
            )
        cfg = AgentConfig(run=run, herder=id, join_timeout_s=join_timeout, seed=seed)
        conf = _bus_config("peer", listen, connect, zenoh_config, multicast, tls, f"herder-{id}")
        for attempt in range(1, RECONNECTS + 2):
            try:
                with ZenohBus(conf) as bus:
                    ticks = run_agent(cfg, bus)
                break
            except SessionBroken as e:  # a session Zenoh will not mend: a fresh one, and join again
                if attempt > RECONNECTS:
                    raise RunError(f"{e}, after {RECONNECTS} fresh sessions") from None
                err_console.print(f"{e}: opening a fresh session to join again ({attempt}/{RECONNECTS})")
        console.print(f"herder {id} of run {run}: processed {ticks} ticks")
        return 0

    _guard(go)


@app.command()
def router(
    listen: Annotated[
        list[str], typer.Option("--listen", "-l", help="Endpoint(s) to listen on, e.g. tcp/0.0.0.0:7447.")
    ],
    connect: ConnectOpt = None,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
) -> None:
    """A Zenoh router session: the rendezvous for peers on other machines (runs until SIGINT/SIGTERM)."""
    from cic_swarm.runtime.clock import WallClock
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        _graceful_sigterm()
        clock = WallClock()
        with ZenohBus(_bus_config("router", listen, connect, zenoh_config, False, tls, "router")):
            err_console.print(f"router listening on {', '.join(listen)}")
            try:
                while True:
                    clock.sleep_until(clock.now() + 0.5)
            except KeyboardInterrupt:
                return 0

    _guard(go)


MonitorConnect = Annotated[
    list[str], typer.Option("--connect", "-c", help="Endpoint of a router or peer of the run.")
]


@app.command("list")
def list_cmd(
    connect: MonitorConnect,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    listen_for: Annotated[
        float,
        typer.Option(
            "--for", min=0.0, help="How long to listen for statuses \\[s] (world: 4 Hz, herders: ≥ 10 Hz)."
        ),
    ] = 0.6,
    as_json: JsonOpt = False,
) -> None:
    """The live processes of every run reachable through --connect (a router or a peer of the run): run,
    role, id, host, last state and when it was heard. No arguments; --json for scripts."""
    import json

    from cic_swarm.monitor import roster, roster_table
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        with ZenohBus(_bus_config("client", None, connect, zenoh_config, False, tls, "monitor")) as bus:
            rows = roster(bus, listen_for)
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
        else:
            console.print(roster_table(rows))
        return 0

    _guard(go)


@app.command()
def echo(
    key: Annotated[str, typer.Argument(help="A key expression, e.g. 'cic/@v1/RUN/herder/*/status'.")],
    connect: MonitorConnect,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    count: Annotated[int, typer.Option(min=0, help="Stop after this many messages (0 = no limit).")] = 0,
    timeout: Annotated[float, typer.Option(min=0.0, help="Stop after this long \\[s] (0 = no limit).")] = 0.0,
) -> None:
    """Print every message on KEY as one JSON line (decoded and validated; bad ones are reported)."""
    from cic_swarm.monitor import echo_lines
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        with ZenohBus(_bus_config("client", None, connect, zenoh_config, False, tls, "monitor")) as bus:
            for line in echo_lines(bus, key, count=count, timeout_s=timeout):
                typer.echo(line)
        return 0

    _guard(go)


@app.command()
def hz(
    key: Annotated[str, typer.Argument(help="A key expression.")],
    connect: MonitorConnect,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    window: Annotated[float, typer.Option(min=0.01, help="Averaging window \\[s].")] = 1.0,
    duration: Annotated[
        float, typer.Option(min=0.0, help="Stop after this long \\[s] (0 = no limit).")
    ] = 0.0,
) -> None:
    """Message rate and size on KEY, every window."""
    from cic_swarm.monitor import rate_lines
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        with ZenohBus(_bus_config("client", None, connect, zenoh_config, False, tls, "monitor")) as bus:
            for line in rate_lines(bus, key, window_s=window, duration_s=duration):
                typer.echo(line)
        return 0

    _guard(go)


@bench_app.command("ic")
def bench_ic(
    no_sim: Annotated[bool, typer.Option("--no-sim", help="Only time single IC steps.")] = False,
) -> None:
    """One IC step with analytic Jacobians vs central finite differences (5×5, 50×5), and sim real-time factors."""
    from cic_swarm.bench.ic import run_ic_bench

    def go() -> int:
        run_ic_bench(include_sim=not no_sim, console=console)
        return 0

    _guard(go)


@bench_app.command("fusion")
def bench_fusion(
    dims: Annotated[
        str, typer.Option(help="Comma-separated state dimensions d (2 per entity: 2M + 2N).")
    ] = "20,40,110",
    neighbours: Annotated[
        str,
        typer.Option(help="Comma-separated neighbour counts k (priors fused, the herder's own included)."),
    ] = "2,3,4,5,6",
    problems: Annotated[int, typer.Option(min=1, help="Random problems per (d, k) cell.")] = 3,
    objective: Annotated[
        Objective, typer.Option(help="The fusion objective (co-dkf.md §4).")
    ] = Objective.trace_cov,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the random problems (an integer ≥ 0).")] = 0,
    time_budget: Annotated[
        float, typer.Option(min=0.0, help="CVXPY wall-clock budget per cell \\[s].")
    ] = 60.0,
    memory_budget: Annotated[int, typer.Option(min=64, help="CVXPY address-space budget [MiB].")] = 4096,
) -> None:
    """Fast fusion solver vs the CVXPY/Clarabel SDP on the same problems: time, ratio, objective difference, gap."""
    from cic_swarm.bench.fusion import render_fusion_table, run_fusion_bench

    def go() -> int:
        d, k = _ints("--dims", dims), _ints("--neighbours", neighbours)
        rows = run_fusion_bench(
            d, k, problems, seed, time_budget, memory_budget, console, objective=objective.value
        )
        render_fusion_table(rows, console)  # (prints the table to the console)
        return 0

    _guard(go)


@bench_app.command("dkf")
def bench_dkf(
    runs: Annotated[int, typer.Option(min=1, help="Monte Carlo runs per experiment (paper: 100).")] = 100,
    steps: Annotated[
        int | None, typer.Option(min=2, help="Time steps of T = 0.1 s per run (default 150).")
    ] = None,
    burn_in: Annotated[
        int | None, typer.Option(min=0, help="Initial steps left out of the statistics (default 50).")
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the Monte Carlo runs (an integer ≥ 0).")] = 0,
    experiments: Annotated[
        str, typer.Option(help="Which of the paper's IV-B experiments: 1, 2 or 1,2 (comma-separated).")
    ] = "1,2",
    workers: Annotated[
        int | None, typer.Option(min=0, help="Worker processes (default: all cores; 0 = this process).")
    ] = None,
) -> None:
    """The paper's section IV-B: CO-DKF against other distributed Kalman filters (MSE, NEES, messages)."""
    from cic_swarm.bench.dkf import render_dkf_table, run_dkf_bench

    def go() -> int:
        try:
            ex = tuple(int(v) for v in experiments.split(","))
        except ValueError:
            raise ConfigError(f"--experiments: expected 1, 2 or 1,2, got {experiments!r}") from None
        if burn_in is not None and steps is not None and burn_in >= steps:
            raise ConfigError(f"--burn-in ({burn_in}) must be smaller than --steps ({steps})")
        rows = run_dkf_bench(runs, steps, burn_in, seed, ex, True, console, workers=workers)
        console.print(render_dkf_table(rows))
        return 0

    _guard(go)


@bench_app.command("runtime")
def bench_runtime(
    herders: Annotated[str, typer.Option(help="Comma-separated herder counts.")] = "3,5,10",
    duration: Annotated[float, typer.Option(min=0.5, help="Simulated time per run \\[s].")] = 10.0,
    repeat: Annotated[
        int, typer.Option(min=1, help="Timed runs per mode and herder count; the median run is reported.")
    ] = 1,
    secure: Annotated[
        bool, typer.Option("--secure", help="Each run also over mutual TLS + access control, right after it.")
    ] = False,
    evaders: Annotated[
        int | None, typer.Option(min=1, help="Evaders of the ring (default: as many as herders).")
    ] = None,
    core: Annotated[
        str,
        typer.Option(
            help="Comma-separated \\[core] backends, one row each: fast, reference. With several, their runs "
            "alternate (ABBA) and each later row gets its lockstep real-time factor over the first's, run by run, "
            "with the ratio of their CPU and its ceiling on this machine were the later core free "
            "(e.g. --core reference,fast)."
        ),
    ] = "fast",
) -> None:
    """sim vs lockstep `up` (wall time, ratio, messages and bytes per second) and realtime lateness, 3/5/10 herders."""
    from cic_swarm.bench.runtime import run_runtime_bench
    from cic_swarm.core.backend import BACKENDS

    def go() -> int:
        counts = _ints("--herders", herders)
        cores = tuple(c.strip() for c in core.split(","))
        bad = [c for c in cores if c not in BACKENDS]
        if bad:
            raise ConfigError(f"--core: unknown backend {bad[0]!r}; one of {', '.join(BACKENDS)}")
        if len(set(cores)) < len(cores):
            raise ConfigError(f"--core: a backend is named twice in {core!r}")
        run_runtime_bench(counts, duration, console, repeat, secure, evaders=evaders, cores=cores)
        return 0

    _guard(go)


@bench_app.command("record")
def bench_record(
    scenario: ScenarioArg = DEFAULT_SCENARIO,
    pairs: Annotated[
        int, typer.Option(min=1, help="Alternated pairs of runs, without and with --record.")
    ] = 3,
) -> None:
    """What `up --record` costs a lockstep run: up without and with a recorder, alternated (same load)."""
    from cic_swarm.bench.record import run_record_bench

    def go() -> int:
        run_record_bench(scenario, pairs, console)
        return 0

    _guard(go)


# ---------------------------------------------------------------------------------------------------------
# Recordings (MCAP), replay, the live Foxglove view, sweeps
# ---------------------------------------------------------------------------------------------------------
@app.command()
def record(
    connect: MonitorConnect,
    run: RunOpt,
    output: Annotated[Path, typer.Option("--output", "-o", help="The MCAP file to write.")],
    duration: Annotated[
        float, typer.Option(min=0.0, help="How long to record \\[s] (0: to the run's end, or Ctrl-C).")
    ] = 0.0,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
    no_derived: Annotated[
        bool, typer.Option("--no-derived", help="Only the wire channels (no Foxglove scene and plots).")
    ] = False,
) -> None:
    """Record run RUN to an MCAP file: every message on cic/@v1/RUN/** as sent, and Foxglove's derived channels."""
    from cic_swarm.record.recorder import RecordConfig, record_run
    from cic_swarm.transport.keys import validate_run
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        _graceful_sigterm()
        cfg = RecordConfig(
            run=_named("--run", validate_run, run),
            path=_record_file(output),
            duration_s=duration,
            derived=not no_derived,
        )
        with ZenohBus(_bus_config("client", None, connect, zenoh_config, False, tls, "monitor")) as bus:
            try:
                stats = record_run(bus, cfg)
            except KeyboardInterrupt:
                err_console.print(f"interrupted: {output} closed")
                return 130
        console.print(
            f"recorded {stats.messages} messages to {output}"
            + (
                f" (it fell behind {stats.overflows} time(s): older messages may be lost)"
                if stats.overflows
                else ""
            )
        )
        return 0

    _guard(go)


@app.command()
def report(
    recording: Annotated[
        Path, typer.Argument(help="An MCAP file written by record, sim --record or up --record.")
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for summary.json, timeseries.npz, figures.")
    ],
) -> None:
    """Recompute summary.json, timeseries.npz and the figures of a run from its recording alone."""
    from cic_swarm.record.report import report_recording
    from cic_swarm.report import print_verdict

    def go() -> int:
        out_dir = _writable_dir(out)
        summary, figures = report_recording(recording, out_dir)
        print_verdict(summary, console)
        console.print(
            f"wrote {out_dir / 'summary.json'}, {out_dir / 'timeseries.npz'} and {len(figures)} figures"
        )
        return 0 if summary["success"] else 1

    _guard(go)


@app.command()
def view(
    connect: MonitorConnect,
    run: RunOpt,
    port: Annotated[int, typer.Option(min=0, max=65535, help="WebSocket port (0: any free one).")] = 8765,
    host: Annotated[
        str, typer.Option(help="Address to serve on (0.0.0.0: reachable from other machines).")
    ] = "127.0.0.1",
    duration: Annotated[
        float, typer.Option(min=0.0, help="How long to serve \\[s] (0: until Ctrl-C).")
    ] = 0.0,
    zenoh_config: ZenohConfOpt = None,
    tls: TlsOpt = None,
) -> None:
    """Serve the live run RUN to Foxglove (WebSocket): the 3-D scene, each herder's estimate, error/RMSE/NEES plots."""
    from cic_swarm.record.view import View, ViewConfig, serve_view
    from cic_swarm.transport.keys import validate_run
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        _graceful_sigterm()
        cfg = ViewConfig(run=_named("--run", validate_run, run), host=host, port=port, duration_s=duration)
        conf = _bus_config("client", None, connect, zenoh_config, False, tls, "monitor")
        with ZenohBus(conf) as bus, View(cfg) as v:
            err_console.print(
                f"view of run {cfg.run}: open {v.url} in Foxglove", soft_wrap=True, highlight=False
            )
            try:
                serve_view(bus, v)
            except KeyboardInterrupt:
                pass
        return 0

    _guard(go)


@app.command()
def replay(
    recording: Annotated[
        Path, typer.Argument(help="An MCAP file written by record, sim --record or up --record.")
    ],
    connect: Annotated[
        list[str] | None,
        typer.Option("--connect", "-c", help="Endpoint of a router or peer (default tcp/127.0.0.1:7447)."),
    ] = None,
    speed: Annotated[
        float, typer.Option(help="Playback speed [×] of the recorded clock (2 = twice as fast; > 0).")
    ] = 1.0,
    run: Annotated[
        str | None, typer.Option("--run", help="Republish as this run id (default: the recorded one).")
    ] = None,
    zenoh_config: ZenohConfOpt = None,
) -> None:
    """Republish a recording's wire channels over Zenoh on their recorded clock (monitors see a live run)."""
    from cic_swarm.record.replay import ReplayConfig
    from cic_swarm.record.replay import replay as play
    from cic_swarm.transport.keys import validate_run
    from cic_swarm.transport.zenoh_bus import ZenohBus

    def go() -> int:
        _graceful_sigterm()
        cfg = ReplayConfig(
            recording, speed=speed, run=None if run is None else _named("--run", validate_run, run)
        )
        endpoints = connect or ["tcp/127.0.0.1:7447"]
        with ZenohBus(_bus_config("client", None, endpoints, zenoh_config, False)) as bus:
            stats = play(bus, cfg)
        console.print(f"replayed {stats.published} messages in {stats.duration_s:.2f} s")
        return 0

    _guard(go)


@app.command()
def sweep(
    scenario: ScenarioArg,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for runs.parquet, sweep.json, sweep.png.")
    ],
    seeds: Annotated[str, typer.Option("--seeds", help="Seeds: 0-99, or 0,3,5-7.")] = "0-99",
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="KEY=V1,V2,… a scenario field by dotted path and its values (repeatable)."
        ),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="Local worker processes (default: one per core).")
    ] = None,
    scheduler: Annotated[
        str | None, typer.Option(help="A dask.distributed scheduler, e.g. tcp://192.0.2.10:8786.")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Every --set combination × seed with `sim`, on a local pool or a Dask cluster; resumable (finished runs are kept)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    from cic_swarm.sweep import SweepConfig, parse_seeds, parse_set, run_sweep

    def go() -> int:
        cfg = SweepConfig(
            scenario, parse_seeds(seeds), parse_set(set_ or []), _writable_dir(out), workers, scheduler
        )
        with Progress(
            TextColumn("[bold]sweep"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=err_console,
            disable=quiet,
            transient=True,
        ) as prog:
            task = prog.add_task("sweep", total=None)
            result = run_sweep(cfg, progress=lambda n, total: prog.update(task, completed=n, total=total))
        t = Table(
            title=f"{Path(scenario).stem}: {len(cfg.seeds)} seeds each ({result.ran} run, {result.skipped} kept)"
        )
        for col in (
            "parameters",
            "runs",
            "success \\[Wilson 95 %]",
            "final max error: median \\[q25, q75]",
            "RMSE",
            "ANEES",
        ):
            t.add_column(col)
        for c in result.summary:
            lo, hi = c["success_rate_wilson95"]
            e = c["final_error_max_m"]
            t.add_row(
                ", ".join(f"{k}={v}" for k, v in c["params"].items()) or "—",
                f"{c['runs']}" + (f" ({c['errors']} failed)" if c["errors"] else ""),
                "—" if c["success_rate"] is None else f"{c['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]",
                "—" if e["median"] is None else f"{e['median']:.3f} [{e['q25']:.3f}, {e['q75']:.3f}] m",
                "—" if c["rmse_evaders_m_mean"] is None else f"{c['rmse_evaders_m_mean']:.3f} m",
                "—" if c["anees_mean"] is None else f"{c['anees_mean']:.1f}",
            )
        console.print(t)
        console.print(f"wrote {cfg.out_dir / 'runs.parquet'}, runs.csv, sweep.json and sweep.png")
        return 0

    _guard(go)


def _rings(text: str) -> tuple[tuple[int, int], ...]:
    """``20x10,40x20`` → ((20, 10), (40, 20)): rings of N herders and M evaders, or a ConfigError."""
    try:
        rings = tuple((int(n), int(m)) for n, m in (part.lower().split("x") for part in text.split(",")))
    except ValueError:
        raise ConfigError(
            f"--rings: expected comma-separated NxM (herders x evaders), got {text!r}"
        ) from None
    if any(n < 1 or m < 1 for n, m in rings):
        raise ConfigError(f"--rings: counts must be >= 1, got {text!r}")
    return rings


LOCAL_HELP = (
    "Full-state vs local (sub-state) estimation on the ring scenario, same seeds (docs/scaling.md §4)."
    "\n\nLocal: each herder estimates only the evaders within its sensing radius and the herders within its "
    "communication radius (plus the scenario's reach margin), sends each neighbour the marginal of its prior "
    "on the entities they share (a SubInfo message), fuses by covariance intersection on those, and evaluates "
    "IC with the entities it knows (the others absent). Full: every herder estimates everything, as sim does."
    "\n\nAn in-process driver (the world's plant and sensors, the core functions), not sim. Columns: the "
    "sub-state dimension, the evader RMSE after rounds 1/2/4 and over the second half of the run, ANEES and "
    "its 95 % chi-square bound, the max evader error at the end, CPU per herder per round, pair bytes "
    "delivered per round. Progress is shown per run; the first run after install compiles the core (≈ 1 min)."
)


@bench_app.command("local", help=LOCAL_HELP)
def bench_local(
    rings: Annotated[
        str, typer.Option(help="Comma-separated rings NxM: N herders, M evaders (cic_ring_scenario).")
    ] = "20x10",
    duration: Annotated[float, typer.Option(min=0.2, help="Simulated time per run \\[s].")] = 30.0,
    seeds: Annotated[str, typer.Option(help="Comma-separated scenario seeds; both scopes run each.")] = "0",
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the rows (JSON) here.")] = None,
) -> None:
    from cic_swarm.bench.local import run_local_bench

    def go() -> int:
        run_local_bench(_rings(rings), duration, _ints("--seeds", seeds), console, json_out)
        return 0

    _guard(go)


@bench_app.command("scale")
def bench_scale(
    herders: Annotated[str, typer.Option(help="Comma-separated herder counts N.")] = "3,5,10,20",
    evaders: Annotated[str, typer.Option(help="Comma-separated evader counts M.")] = "5,20,50",
    duration: Annotated[float, typer.Option(min=0.2, help="Simulated time per cell \\[s].")] = 2.0,
    lockstep_up_to: Annotated[
        int, typer.Option(min=0, help="Also run lockstep `up` for cells with N ≤ this (0: none).")
    ] = 0,
    figure: Annotated[Path | None, typer.Option(help="Write the figure (PNG) here.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results (JSON) here.")] = None,
) -> None:
    """How the cost grows with N herders and M evaders: CPU per herder per round, bytes, messages, exponents."""
    from cic_swarm.bench.scale import run_scale_bench

    def go() -> int:
        ns, ms = _ints("--herders", herders), _ints("--evaders", evaders)
        if min(ns) < 1 or min(ms) < 1:
            raise ConfigError("--herders/--evaders: counts must be >= 1")
        run_scale_bench(
            ns,
            ms,
            duration,
            lockstep_up_to=lockstep_up_to,
            console=console,
            figure=figure,
            json_path=json_out,
        )
        return 0

    _guard(go)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except ConfigError as e:  # pragma: no cover - commands already map these
        err_console.print(f"[red]error:[/red] {e}")
        sys.exit(2)


if __name__ == "__main__":
    main()
