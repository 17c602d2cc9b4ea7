"""``cic-swarm up``: start a router, the world and N herder agents as child processes on this machine, wait
for the roster, start the run, show progress, print the verdict, stop every child (config → server →
supervisor, as uvicorn does).

Children are started with fork+exec (``subprocess``) in their own session, so a terminal Ctrl-C reaches only
the supervisor, which then stops them: first gracefully (``ctl/stop``, SIGTERM), then by force (SIGKILL) — all
within 3 s, and only the PIDs it started.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import site
import subprocess
import sys
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Final, cast

from cic_swarm import corecache
from cic_swarm.corecache import Spawn
from cic_swarm.errors import DecodeError, RunError
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.runtime.modes import get_mode
from cic_swarm.scenario import Scenario
from cic_swarm.transport.bus import Bus
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.messages import Start, Stop, WorldStatus, decode

Progress = Callable[[float, float, str], None]

LOADING_CORE = "loading the core (first run after install: compiling, ≈ 30–60 s)"
"""What progress says while the core's kernels load (or, once after installing, compile)."""

_log = logging.getLogger("cic_swarm.supervisor")

_EXIT_POLL_S = 0.02
"""How often a wait for a child's exit polls it (``Popen.wait`` itself polls at up to 50 ms)."""
RECORDING_WAIT_S = 30.0
"""After the run, how long the world may take to finish its recording (plus the run's simulated duration)."""


PACKAGE_ROOT: Final = Path(__file__).resolve().parents[1]
"""The directory that holds the ``cic_swarm`` package this process runs (a checkout, or site-packages)."""


def child_command(python: str, args: Sequence[str]) -> list[str]:
    """The command line of a child: ``python -P -m cic_swarm.cli ARGS``.

    ``-P`` (Python 3.11): do not put the working directory first on ``sys.path``, so a ``cic_swarm/`` folder
    where ``up`` was started (a clone, or anything of that name) is never imported instead of the package the
    supervisor runs; :func:`child_env` says where that package is. The working directory itself is kept:
    relative scenario and output paths mean what they meant to the user.
    """
    return [python, "-P", "-m", "cic_swarm.cli", *args]


def compile_spawner(python: str = sys.executable) -> Spawn:
    """How :func:`cic_swarm.corecache.ready` starts its second compiling process: ``cic-swarm
    compile-kernels NAMES`` as a child (:func:`child_command`, :func:`child_env`), its output piped."""

    def spawn(names: Sequence[str], env: Mapping[str, str]) -> subprocess.Popen[str]:
        return subprocess.Popen(
            child_command(python, ["compile-kernels", *names]),
            env=child_env(env),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
        )

    return spawn


def child_env(base: Mapping[str, str]) -> dict[str, str]:
    """The environment of a child: ``base``, unbuffered output, and — unless this package is in a site
    directory the child finds anyway — its root first on ``PYTHONPATH``, so the child imports the very code
    of the parent, even when the parent runs from a checkout that is not installed.

    Site directories are not prepended: ahead of the standard library they could shadow it (an old backport
    such as ``dataclasses.py``). The user's own ``PYTHONPATH`` entries stay, after ours. (``-I`` would ignore
    them, and the user site, altogether: too strong for a tool that runs in a user's environment.)
    """
    env = {**base, "PYTHONUNBUFFERED": "1"}
    if not _in_site_dir(PACKAGE_ROOT):
        theirs = [p for p in base.get("PYTHONPATH", "").split(os.pathsep) if p]
        env["PYTHONPATH"] = os.pathsep.join(
            [str(PACKAGE_ROOT), *(p for p in theirs if p != str(PACKAGE_ROOT))]
        )
    return env


def _in_site_dir(root: Path) -> bool:
    sites = [*site.getsitepackages(), site.getusersitepackages()]
    return any(root == Path(s).resolve() for s in sites)


@dataclass(frozen=True)
class UpConfig:
    scenario_ref: str  # embedded name or path, passed to the world child
    scenario: Scenario
    out_dir: Path
    mode: str = "lockstep"
    seed: int | None = None
    overrides: tuple[str, ...] = ()  # ``--set KEY=VALUE``: the world applies them and serves the result
    log_level: str | None = None  # every child's ``--log-level`` (their logs are DIR/logs/*.log)
    run: str = field(default_factory=lambda: "run-" + uuid.uuid4().hex[:8])
    roster_timeout_s: float = 60.0
    run_timeout_s: float | None = None  # default: generous multiple of the scenario duration
    kill_herder_at_s: tuple[int, float] | None = None  # testing liveness: SIGKILL herder i at sim time t
    # (the scenario's [[faults]] kills, restarts and freezes are done to the processes too: ProcessFaults)
    count_traffic: bool = False  # benchmarks: subscribe to the whole run and count messages and bytes
    skip_herders: tuple[int, ...] = ()  # testing the roster deadline: herders not to start here
    zenoh_config: Path | None = None  # a Zenoh JSON5 file for every child (their flags override it)
    record: Path | None = None  # the world records the run to this MCAP file (world --record)
    view_port: int | None = None  # a `view` child serves the live Foxglove WebSocket on this port
    tls_dir: Path | None = None  # a `cic-swarm certs` folder: every child runs mutual TLS with its role's
    python: str = sys.executable


@dataclass
class Child:
    role: str
    proc: subprocess.Popen[bytes]
    log: Path


def process_cpu_s(pid: int) -> float | None:
    """The CPU time (user + system) process ``pid`` has used so far, s, from ``/proc/<pid>/stat``; None where
    there is no such file (not Linux, or the process is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # (the command name, in parentheses, may hold spaces)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Supervisor:
    """Starts, follows and stops the children of one run. Every wait and deadline is on ``clock``
    (default :class:`~cic_swarm.runtime.clock.WallClock`); waits inside the bus are the bus's own."""

    def __init__(
        self,
        cfg: UpConfig,
        make_bus: Callable[[list[str]], Bus],
        router_endpoint: str,
        clock: Clock | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock: Clock = clock if clock is not None else WallClock()
        self.make_bus = make_bus
        self.router = router_endpoint
        self.children: list[Child] = []
        self.keys = Keys(cfg.run)
        self.interrupted = False
        self.started = False
        self.events: list[dict[str, Any]] = []
        self.frozen: set[int] = set()  # PIDs stopped by a freeze (continued before any stop)
        self.cpu_at_done: dict[int, float] | None = None
        self.run_cpu_s: float | None = None
        """The CPU of all the children from the start to the world's "done", s (None if not measured, or
        if a child ended or started in between: a fault's kill or restart)."""
        faults = [(f.at_s, f.kind, f.herder) for f in cfg.scenario.faults if f.kind != "partition"]
        faults += [(f.end_s, "thaw", f.herder) for f in cfg.scenario.faults if f.kind == "freeze"]
        if cfg.kill_herder_at_s is not None:
            faults.append((cfg.kill_herder_at_s[1], "kill", cfg.kill_herder_at_s[0]))
        self.faults = sorted(faults, key=lambda f: f[0])
        """Process faults still to do: (simulated time, kill | restart | freeze | thaw, herder)."""

    # -- children ---------------------------------------------------------------------------------------
    def _spawn(self, role: str, args: list[str]) -> Child:
        logs = self.cfg.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log = logs / f"{role}.log"
        fh = open(log, "wb")
        level = [] if self.cfg.log_level is None else ["--log-level", self.cfg.log_level]
        proc = subprocess.Popen(
            child_command(self.cfg.python, [*level, *args]),
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=child_env(os.environ),
        )
        fh.close()
        _log.info("started %s (pid %d), log %s", role, proc.pid, log)
        child = Child(role, proc, log)
        self.children.append(child)
        return child

    def _zenoh_file(self) -> list[str]:
        """The Zenoh options every child gets: ``--zenoh-config`` and ``--tls`` (if given)."""
        c = self.cfg
        conf = [] if c.zenoh_config is None else ["--zenoh-config", str(c.zenoh_config.resolve())]
        return conf + ([] if c.tls_dir is None else ["--tls", str(c.tls_dir)])

    def start_router(self) -> None:
        self._spawn("router", ["router", "--listen", self.router, *self._zenoh_file()])

    def open_bus(self, timeout_s: float = 20.0) -> Bus:
        """Our own session on the router, retried until the router child listens (bounded)."""
        clock = self.clock
        deadline = clock.now() + timeout_s
        while True:
            try:
                return self.make_bus([self.router])
            except RunError:
                self._check_children()
                if clock.now() >= deadline:
                    raise RunError(
                        f"the router did not come up on {self.router} within {timeout_s:g} s"
                    ) from None
                clock.sleep_until(clock.now() + 0.1)

    def start_monitors(self) -> set[str]:
        """The ``view`` child (before the run's processes: it must hear all of it); the liveliness keys that
        say it is subscribed. (``--record`` is the world's: ``world --record``.)"""
        c, keys = self.cfg, set()
        common = ["--connect", self.router, "--run", c.run, *self._zenoh_file()]
        if c.view_port is not None:
            self._spawn("view", ["view", *common, "--port", str(c.view_port)])
            keys.add(self.keys.monitor_token("view"))
        return keys

    def wait_recording(self) -> None:
        """After the run: let the world finish its recording (it decodes and derives after the run's stop,
        ≈ 1 s of its time per minute of a 5 × 5 run) before the children are stopped — bounded."""
        if self.cfg.record is None:
            return
        world = next(ch for ch in self.children if ch.role == "world")
        limit = RECORDING_WAIT_S + self.cfg.scenario.duration_s
        if not self._wait_exit(world.proc, self.clock.now() + limit):
            _log.warning("the world did not finish the recording within %.0f s: stopping it", limit)

    def _common_args(self) -> list[str]:
        c = self.cfg
        return [
            "--run",
            c.run,
            "--connect",
            self.router,
            "--listen",
            "tcp/127.0.0.1:0" if c.tls_dir is None else "tls/127.0.0.1:0",
            *self._zenoh_file(),
            *([] if c.seed is None else ["--seed", str(c.seed)]),
        ]

    def _spawn_herder(self, i: int, role: str) -> Child:
        return self._spawn(role, ["agent", *self._common_args(), "--id", str(i)])

    def start_children(self, progress: Progress | None = None) -> None:
        c = self.cfg
        # Load the scenario's core here first: on a fresh install the compiled kernels are built once, here and
        # in one helper process, and written to numba's cache, so that the children load them.
        if progress:
            progress(0.0, c.scenario.duration_s, LOADING_CORE)
        corecache.ready(c.scenario, compile_spawner(c.python))
        # the world applies the overrides and serves the scenario it runs: the agents fetch that one
        sets = [a for o in c.overrides for a in ("--set", o)]
        record = (
            [] if c.record is None else ["--record", str(c.record.resolve())]
        )  # the world records the run
        self._spawn(
            "world", ["world", c.scenario_ref, *self._common_args(), "--out", str(c.out_dir), *sets, *record]
        )
        for i in range(c.scenario.N):
            if i not in c.skip_herders:
                self._spawn_herder(i, f"herder-{i}")

    def _check_children(self) -> None:
        """A child that failed is an error — except a herder after the start (a lost robot: the run goes on)."""
        for ch in self.children:
            code = ch.proc.poll()
            if code is not None and code != 0 and not (self.started and ch.role.startswith("herder")):
                tail = ch.log.read_text(errors="replace").strip().splitlines()[-3:]
                raise RunError(f"the {ch.role} process exited with code {code}: {' | '.join(tail)}")

    def _wait_exit(self, proc: subprocess.Popen[bytes], deadline: float) -> bool:
        """Wait on the clock until ``proc`` has exited (and is reaped) or ``deadline``; whether it exited."""
        clock = self.clock
        while proc.poll() is None:
            now = clock.now()
            if now >= deadline:
                return False
            clock.sleep_until(min(deadline, now + _EXIT_POLL_S))
        return True

    def stop_children(self, grace_s: float = 2.0) -> None:
        alive = [ch for ch in self.children if ch.proc.poll() is None]
        for ch in alive:
            with contextlib.suppress(ProcessLookupError):
                if ch.proc.pid in self.frozen:
                    ch.proc.send_signal(signal.SIGCONT)  # a stopped process cannot act on SIGTERM
                ch.proc.send_signal(signal.SIGTERM)
        deadline = self.clock.now() + grace_s
        for ch in alive:
            self._wait_exit(ch.proc, deadline)
        for ch in alive:
            if ch.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    ch.proc.kill()
                if not self._wait_exit(ch.proc, self.clock.now() + 1.0):
                    raise subprocess.TimeoutExpired(ch.proc.args, 1.0)

    # -- the run ----------------------------------------------------------------------------------------
    def run(self, progress: Progress | None = None) -> dict[str, Any]:
        c = self.cfg
        # a summary.json in DIR is this run's (a partial one after Ctrl-C), never a previous run's
        (c.out_dir / "summary.json").unlink(missing_ok=True)
        self.start_router()
        with self.open_bus() as bus:
            monitors = self.start_monitors()
            self.start_children(progress)
            expected = {self.keys.alive_world} | {self.keys.alive_herder(i) for i in range(c.scenario.N)}
            expected |= monitors
            clock = self.clock
            deadline = clock.now() + c.roster_timeout_s
            missing = expected
            while clock.now() < deadline and missing:
                missing = bus.wait_roster(expected, timeout_s=min(0.5, max(0.0, deadline - clock.now())))
                self._check_children()
                if progress:
                    progress(
                        0.0, c.scenario.duration_s, f"waiting for {len(missing)} of {len(expected)} processes"
                    )
            if missing:
                names = sorted(k.rsplit("/alive/", 1)[-1] for k in missing)
                raise RunError(
                    f"processes missing from the roster after {c.roster_timeout_s:g} s: {', '.join(names)}"
                    f" (logs in {c.out_dir / 'logs'})"
                )
            with contextlib.ExitStack() as stack:
                status_sub = stack.enter_context(bus.subscribe(self.keys.world_status))
                stop_sub = stack.enter_context(bus.subscribe(self.keys.ctl_stop))
                self.traffic_sub = (
                    stack.enter_context(bus.subscribe(self.keys.all, capacity=1 << 20))
                    if c.count_traffic
                    else None
                )
                self.traffic = {"messages": 0, "bytes": 0}
                lead = get_mode(c.mode).start_lead_s
                start = Start(
                    run=c.run,
                    mode=c.mode,
                    t0=self.clock.wall() + lead,
                    herders=list(range(c.scenario.N)),
                )
                cpu0 = self.children_cpu_s()
                bus.publish(self.keys.ctl_start, start.encode(), block=True)
                self.started = True
                summary = self._follow(bus, status_sub, stop_sub, progress)
                self._run_cpu(summary, cpu0)
                self.wait_recording()
                if self.traffic_sub is not None:
                    self._count_traffic()
                    summary["traffic"] = dict(self.traffic)
                if self.events:  # the process faults done, beside the world's events (and in summary.json)
                    summary["events"] = sorted(summary["events"] + self.events, key=lambda e: e["t"])
                if self.events or self.run_cpu_s is not None:
                    path = c.out_dir / "summary.json"
                    path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
                return summary

    def _run_cpu(self, summary: dict[str, Any], cpu0: dict[int, float] | None) -> None:
        """``runtime.processes_cpu_s``: the CPU of all the children from the start to the world's "done" — if
        the same processes ran throughout (a fault's kill or restart leaves it out, and so does a world that
        had already exited when its "done" was read: a best-effort figure, for benchmarks)."""
        done = self.cpu_at_done
        if cpu0 is not None and done is not None and cpu0.keys() == done.keys():
            self.run_cpu_s = sum(done.values()) - sum(cpu0.values())
            if isinstance(summary.get("runtime"), dict):
                summary["runtime"]["processes_cpu_s"] = self.run_cpu_s

    def children_cpu_s(self) -> dict[int, float] | None:
        """The CPU time each running child has used so far, s, by PID (None if one cannot be read). Taken at
        the start and at the world's "done": the run's own CPU, without start-up and shutdown."""
        times = {ch.proc.pid: process_cpu_s(ch.proc.pid) for ch in self.children if ch.proc.poll() is None}
        return None if any(t is None for t in times.values()) else cast(dict[int, float], times)

    def _count_traffic(self) -> None:
        if self.traffic_sub is not None:
            for _key, payload in self.traffic_sub.drain():
                self.traffic["messages"] += 1
                self.traffic["bytes"] += len(payload)

    def _follow(self, bus: Bus, status_sub: Any, stop_sub: Any, progress: Progress | None) -> dict[str, Any]:
        c = self.cfg
        clock = self.clock
        limit = c.run_timeout_s or max(120.0, 20.0 * c.scenario.duration_s)
        deadline = clock.now() + limit
        last_seen = clock.now()
        while clock.now() < deadline:
            got = status_sub.recv(0.2)
            self._check_children()
            self._count_traffic()
            if got is not None:
                last_seen = clock.now()
                try:
                    st = decode(got[1], run=c.run, expect=WorldStatus)
                except DecodeError:  # malformed, or not of this run: skipped
                    continue
                if progress:
                    progress(st.t, c.scenario.duration_s, st.state)
                self.do_faults(st.t)
                if st.state == "done":
                    self.cpu_at_done = self.children_cpu_s()
                    break
                if st.state == "failed":
                    raise RunError(f"the world reports a failure: {dict(st.detail)}")
            for _key, payload in stop_sub.drain():
                with contextlib.suppress(DecodeError):
                    if decode(payload, run=c.run, expect=Stop).reason == "done":
                        deadline = min(deadline, clock.now() + 5.0)
            world = next(ch for ch in self.children if ch.role == "world")
            if world.proc.poll() == 0:
                break
            if clock.now() - last_seen > 30.0:
                raise RunError("the world has been silent for 30 s")
        else:
            raise RunError(f"the run did not finish within {limit:g} s")
        summary_path = c.out_dir / "summary.json"
        world = next(ch for ch in self.children if ch.role == "world")
        self._wait_exit(world.proc, clock.now() + 10.0)
        if not summary_path.is_file():
            raise RunError(f"the world finished without writing {summary_path}")
        summary: dict[str, Any] = json.loads(summary_path.read_text(encoding="utf-8"))
        return summary

    def do_faults(self, t: float) -> None:
        """The process faults due by simulated time ``t`` (the world's status): SIGKILL (a robot that dies), a
        fresh ``agent`` process with the same id (it rejoins), SIGSTOP and SIGCONT (a frozen robot)."""
        while self.faults and self.faults[0][0] <= t + 1e-9:
            _at, kind, i = self.faults.pop(0)
            assert i is not None
            herder = self._herder(i)
            if kind == "restart":
                self._spawn_herder(
                    i, f"herder-{i}-restart{sum(1 for e in self.events if e['event'] == kind)}"
                )
            elif herder is not None and herder.proc.poll() is None:
                if kind == "kill":
                    herder.proc.kill()
                elif kind == "freeze":
                    herder.proc.send_signal(signal.SIGSTOP)
                    self.frozen.add(herder.proc.pid)
                else:
                    herder.proc.send_signal(signal.SIGCONT)
                    self.frozen.discard(herder.proc.pid)
            self.events.append({"t": float(t), "event": kind, "herder": i})

    def _herder(self, i: int) -> Child | None:
        """The newest process of herder i."""
        mine = [ch for ch in self.children if ch.role == f"herder-{i}" or ch.role.startswith(f"herder-{i}-")]
        return mine[-1] if mine else None


def run_up(
    cfg: UpConfig,
    make_bus: Callable[[list[str]], Bus],
    router_endpoint: str,
    progress: Progress | None = None,
    clock: Clock | None = None,
) -> dict[str, Any]:
    """Run ``cfg`` end to end; always stops every child. SIGINT/SIGTERM → graceful stop, then force.

    Every wait and deadline of the supervisor is on ``clock`` (default :class:`WallClock`)."""
    sup = Supervisor(cfg, make_bus, router_endpoint, clock)
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    count = {"n": 0}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        count["n"] += 1
        sup.interrupted = True
        if count["n"] >= 2:
            for ch in sup.children:
                with contextlib.suppress(ProcessLookupError):
                    ch.proc.kill()
        raise KeyboardInterrupt

    for s in previous:
        signal.signal(s, on_signal)
    try:
        return sup.run(progress)
    finally:
        sup.stop_children()
        for s, h in previous.items():
            signal.signal(s, h)
