"""Monitoring a live run from any machine: the roster, decoded messages, rates (``list``, ``echo``, ``hz``).

Monitors are read-only Zenoh clients: they subscribe, decode with the same validating decoder as the
processes, and never publish. Every wait is bounded and on the injected clock; a monitor with several
subscriptions reads them as one event stream.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

from rich.table import Table

from cic_swarm.errors import DecodeError
from cic_swarm.runtime.clock import Clock, WallClock
from cic_swarm.transport.bus import Bus, EventInbox
from cic_swarm.transport.keys import any_run, run_of
from cic_swarm.transport.messages import HerderStatus, WorldStatus, decode, to_jsonable


def _heard(
    inbox: EventInbox, until: float, clock: Clock, heard: dict[tuple[str, str], tuple[float, str, str]]
) -> None:
    """File (run, role) → (when, state, host) from the statuses that come into ``inbox`` until ``until``."""
    while (got := inbox.next(until - clock.now())) is not None:
        key, payload = got[1]
        try:
            msg = decode(payload, run=run_of(key) or "")
        except DecodeError:
            continue
        if isinstance(msg, WorldStatus):
            host = msg.detail.get("host")
            heard[(msg.run, "world")] = (
                clock.now(),
                f"{msg.state} t={msg.t:.1f}s",
                host if isinstance(host, str) else "",
            )
        elif isinstance(msg, HerderStatus):
            heard[(msg.run, f"herder/{msg.herder}")] = (
                clock.now(),
                f"k={msg.k} trace(P)={msg.trace_P:.3f}",
                msg.host,
            )


def roster(bus: Bus, listen_s: float = 1.0, clock: Clock | None = None) -> list[dict[str, Any]]:
    """Every live process of every run, one dict each (sorted by run, role, id): ``run``, ``role``
    (world | herder), ``id`` (herder index, None for the world), ``host``, ``state`` (its last status, e.g.
    ``running t=12.3s``; None if not heard) and ``last_heard_s`` (seconds since that status; None)."""
    clock = clock if clock is not None else WallClock()
    heard: dict[tuple[str, str], tuple[float, str, str]] = {}
    inbox = EventInbox(clock)
    until = clock.now() + listen_s
    with (  # statuses come in while the roster is queried: the whole answer takes about listen_s
        bus.subscribe(any_run("world/status"), sink=inbox.channel("world")),
        bus.subscribe(any_run("herder/*/status"), sink=inbox.channel("herder")),
    ):
        alive = bus.roster(any_run("alive/**"), timeout_s=min(0.5, listen_s))
        _heard(inbox, until, clock, heard)
    now = clock.now()
    rows = []
    for key in sorted(alive):
        run = run_of(key) or "?"
        tail = key.split("/alive/", 1)[-1]
        role, _, ident = tail.partition("/")
        seen = heard.get((run, tail))
        rows.append(
            {
                "run": run,
                "role": role,
                "id": int(ident) if ident.isdigit() else None,
                "host": (seen[2] or None) if seen else None,
                "state": seen[1] if seen else None,
                "last_heard_s": round(now - seen[0], 3) if seen else None,
            }
        )
    rows.sort(key=lambda r: (r["run"], r["role"] != "world", r["id"] if r["id"] is not None else -1))
    return rows


def roster_table(rows: list[dict[str, Any]]) -> Table:
    """The rows of :func:`roster` as a table: run, role, id, host, state, last heard."""
    t = Table(title=f"{len(rows)} live processes")
    for c in ("run", "role", "id", "host", "state", "last heard"):
        t.add_column(c)
    for r in rows:
        t.add_row(
            r["run"],
            r["role"],
            "—" if r["id"] is None else str(r["id"]),
            r["host"] or "—",
            r["state"] or "—",
            "—" if r["last_heard_s"] is None else f"{r['last_heard_s']:.1f} s ago",
        )
    return t


def echo_lines(
    bus: Bus, key_expr: str, *, count: int = 0, timeout_s: float = 0.0, clock: Clock | None = None
) -> Iterator[str]:
    """Decoded messages on ``key_expr`` as JSON lines (bad ones as {"key", "error"})."""
    clock = clock if clock is not None else WallClock()
    end = clock.now() + timeout_s if timeout_s > 0 else float("inf")
    n = 0
    with bus.subscribe(key_expr) as sub:
        while clock.now() < end and (count == 0 or n < count):
            got = sub.recv(min(0.2, max(0.0, end - clock.now())))
            if got is None:
                continue
            key, payload = got
            try:
                msg = decode(payload, run=run_of(key) or "")
                yield json.dumps({"key": key, **to_jsonable(msg)}, allow_nan=False)
            except (DecodeError, ValueError) as e:
                yield json.dumps({"key": key, "error": str(e)})
            n += 1


def rate_lines(
    bus: Bus, key_expr: str, *, window_s: float = 1.0, duration_s: float = 0.0, clock: Clock | None = None
) -> Iterator[str]:
    """One line per window: messages per second and mean size on ``key_expr``."""
    clock = clock if clock is not None else WallClock()
    end = clock.now() + duration_s if duration_s > 0 else float("inf")
    with bus.subscribe(key_expr, capacity=1 << 16) as sub:
        while clock.now() < end:
            t0 = clock.now()
            n = size = 0
            while (now := clock.now()) < min(t0 + window_s, end):
                got = sub.recv(min(t0 + window_s, end) - now)
                if got is not None:
                    n += 1
                    size += len(got[1])
            span = max(1e-9, clock.now() - t0)
            yield f"{key_expr}: {n / span:8.1f} msg/s  {size / span / 1024:8.1f} KiB/s  mean {size / max(n, 1):7.0f} B"
