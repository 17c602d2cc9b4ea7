"""Clocks: the one place where cic_swarm reads or waits on time (style.md: time is injected, as in trio).

Every process gets a :class:`Clock` at its entry point and never calls :mod:`time` itself:

- :class:`WallClock` for real runs: ``now()`` is :func:`time.monotonic`, ``wall()`` Unix time (only to meet a
  start time shared between machines), waits block the thread.
- :class:`VirtualClock` for tests and in-process runs: time moves only when the owner of the simulation moves
  it (:meth:`VirtualClock.advance_to`) or when a single-threaded caller waits for nothing
  (:meth:`VirtualClock.sleep_until` jumps straight to the deadline, as trio's autojump clock does). No test
  on a virtual clock depends on how busy the machine is.

A blocking wait on a condition variable goes through :meth:`Clock.wait`, so the inbox of a process
(:class:`cic_swarm.transport.bus.Inbox`) times out on the process's clock.

:func:`stopwatch` is the high-resolution timer for *measuring* durations (fusion solve times, a run's wall
time): measurements are always of real elapsed time, whatever clock schedules the run.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Final, Protocol

__all__ = ["Clock", "Stopwatch", "VirtualClock", "WallClock", "stopwatch"]

Stopwatch = Callable[[], float]
"""A function returning seconds from an arbitrary origin, for measuring durations."""

stopwatch: Final[Stopwatch] = time.perf_counter
"""Real elapsed time, high resolution (for measurements, never for scheduling)."""

_EPOCH_S: Final = 1_700_000_000.0
"""Unix time at virtual t = 0 (any fixed value: virtual runs must not depend on the date)."""


class Clock(Protocol):
    """What a process needs of time."""

    def now(self) -> float:
        """Monotonic seconds (arbitrary origin): every deadline and timeout of a process is on this scale."""
        ...

    def wall(self) -> float:
        """Unix time in seconds: only to convert a start time that several machines share (``Start.t0``)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t`` (at once if ``t`` has passed)."""
        ...

    def wait(self, cond: threading.Condition, timeout_s: float) -> None:
        """Wait on ``cond`` (held by the caller) for at most ``timeout_s`` of this clock's time, or until it
        is notified. Like :meth:`threading.Condition.wait`, it may return early: callers re-check."""
        ...


class WallClock:
    """The real clock: :func:`time.monotonic` and blocking waits."""

    def now(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining > 0.0:
            time.sleep(remaining)

    def wait(self, cond: threading.Condition, timeout_s: float) -> None:
        if timeout_s > 0.0:
            cond.wait(timeout_s)

    def __repr__(self) -> str:
        return "WallClock()"


class VirtualClock:
    """Simulated time, starting at ``start`` (s); it advances only when told to or when waited on.

    Single-threaded use (a discrete-event simulation, or a test driving one process): a wait that nothing
    can end — no other thread exists to deliver anything — jumps time to its deadline and returns.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._t

    def wall(self) -> float:
        return _EPOCH_S + self._t

    def advance_to(self, t: float) -> None:
        """Move time forward to ``t`` (never backwards: an earlier ``t`` is ignored)."""
        with self._lock:
            if t > self._t:
                self._t = float(t)

    def advance(self, dt: float) -> None:
        """Move time forward by ``dt`` >= 0 seconds."""
        if dt < 0.0:
            raise ValueError(f"a clock cannot go back: dt = {dt}")
        self.advance_to(self._t + dt)

    def sleep_until(self, t: float) -> None:
        self.advance_to(t)

    def wait(self, cond: threading.Condition, timeout_s: float) -> None:
        self.advance_to(self._t + max(0.0, timeout_s))

    def __repr__(self) -> str:
        return f"VirtualClock(t={self._t:.6f})"
