"""Driving processes: one blocking loop per OS process, or many processes on one virtual clock.

A process (the world, a herder agent) is a :class:`Process`: it reacts to events (:meth:`Process.handle`) and
to its own deadline (:meth:`Process.deadline` / :meth:`Process.on_time`), and says when it is ``done``. It
never waits itself. Two drivers run the same processes:

- :func:`serve` — a real process: ``endpoint.next(until the deadline)`` → handle → repeat, on the process's
  clock (the wall clock in production).
- :class:`VirtualRun` — any number of processes in one thread over an in-memory network, on a
  :class:`~cic_swarm.runtime.clock.VirtualClock`: every ready event is handled (processes in a fixed order),
  then time jumps to the next deadline or delivery. With a :data:`DelayModel` the network delays (or drops)
  every sample by a modelled latency, so the realtime protocol runs deterministically, independent of the
  machine's load. ``cic-swarm sim`` is a virtual run of the world and every agent.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import itertools
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeAlias

from cic_swarm.errors import RunError
from cic_swarm.runtime.clock import Clock, VirtualClock
from cic_swarm.runtime.endpoint import Endpoint, Event
from cic_swarm.transport.bus import Channel, EventInbox, InMemoryNetwork, LivelinessEvent, Sink

__all__ = ["DelayModel", "Process", "VirtualRun", "serve"]

IDLE_WAIT_S = 1.0
"""Longest single wait of a process that has no deadline (it re-checks ``done`` at least this often)."""

DelayModel: TypeAlias = Callable[[str, Any, str, str, float], "float | None"]
"""``delay(key, payload, sender, receiver, now)`` → seconds until the sample is delivered, or ``None`` to
drop it. ``payload`` is the message (object or bytes); ``sender``/``receiver`` are participant names
(``world``, ``herder-<i>``); ``now`` is the virtual time of the publication."""


class Process(Protocol):
    """A reactor: what :func:`serve` and :class:`VirtualRun` drive."""

    @property
    def done(self) -> bool:
        """True once the process has finished (its driver stops)."""
        ...

    def handle(self, event: Event) -> None:
        """React to one event (a validated message, or a roster change)."""
        ...

    def deadline(self) -> float | None:
        """The clock time at which :meth:`on_time` must run, or ``None`` (nothing due)."""
        ...

    def on_time(self, now: float) -> None:
        """The deadline has come; the process must move it (or finish)."""
        ...


def serve(process: Process, endpoint: Endpoint, clock: Clock) -> None:
    """Run ``process`` on its endpoint's event stream until it is done (the loop of a real process)."""
    while not process.done:
        due = process.deadline()
        now = clock.now()
        if due is not None and now >= due:
            process.on_time(now)
            continue
        event = endpoint.next(IDLE_WAIT_S if due is None else min(IDLE_WAIT_S, due - now))
        if event is not None:
            process.handle(event)


_Target: TypeAlias = "tuple[Process, Callable[[Any, Any], Event | None], Callable[[Event], None]]"


@dataclass(order=True)
class _Delivery:
    t: float
    seq: int
    sink: Sink[Any] = field(compare=False)
    item: Any = field(compare=False)


class VirtualRun:
    """Processes on one virtual clock over one in-memory network (see the module docstring).

    Parameters
    ----------
    clock
        The virtual clock every process of the run was given.
    network
        The in-memory network their endpoints publish on.
    delay
        Network latency model; ``None``: every sample is delivered at once (in publication order).
    """

    def __init__(
        self, clock: VirtualClock, network: InMemoryNetwork, delay: DelayModel | None = None
    ) -> None:
        self.clock = clock
        self.network = network
        self.delay = delay
        self.dropped = 0
        self._procs: list[tuple[Process, Endpoint]] = []
        self._heap: list[_Delivery] = []
        self._seq = itertools.count()
        self._ready: collections.deque[tuple[tuple[Sink[Any], ...], Any]] = collections.deque()
        self._targets: dict[EventInbox, tuple[Process, Endpoint]] = {}
        self._by_sink: dict[Sink[Any], _Target | None] = {}  # (None: not a driven process's)
        self._frozen: set[int] = set()  # id() of processes that handle nothing until thawed
        self.interrupted = False
        """Set (by :meth:`interrupt_on_sigint`'s handler): the run raises ``KeyboardInterrupt`` before its next
        event."""
        if delay is None:
            network.ready = self._ready  # every sample to the run's one FIFO, in publication order
        else:
            network.deliver = self._deliver

    def add(self, process: Process, endpoint: Endpoint) -> None:
        """Drive ``process``, whose events arrive on ``endpoint`` (processes run in the order added)."""
        self._procs.append((process, endpoint))
        self._targets[endpoint.inbox] = (process, endpoint)
        self._by_sink.clear()

    def freeze(self, process: Process) -> None:
        """Stop ``process`` as SIGSTOP would: its samples queue in its endpoint's channels (each channel's
        capacity and drop policy apply), its deadlines wait, until :meth:`thaw`."""
        self._frozen.add(id(process))

    def thaw(self, process: Process) -> None:
        self._frozen.discard(id(process))

    def _deliver(self, sink: Sink[Any], item: Any, sender: str, receiver: str) -> None:
        """Every sample of the network: to the run's one FIFO now, or (delayed) to the heap of the future."""
        if self.delay is None or isinstance(item, LivelinessEvent):  # roster changes are not delayed
            self._ready.append(((sink,), item))
            return
        d = self.delay(item[0], item[1], sender, receiver, self.clock.now())
        if d is None:
            self.dropped += 1
            return
        heapq.heappush(self._heap, _Delivery(self.clock.now() + max(0.0, d), next(self._seq), sink, item))

    def _dispatch_ready(self) -> bool:
        """Hand every delivered sample to its process, in delivery order (one FIFO for the whole run: no
        per-process inbox, lock or wake-up on this path); a sink the run does not drive gets it as usual."""
        ready, by_sink, frozen = self._ready, self._by_sink, self._frozen
        progressed = bool(ready)
        while ready:
            sinks, item = ready.popleft()  # a sample, to each subscription it reaches in turn
            for sink in sinks:
                if self.interrupted:
                    raise KeyboardInterrupt
                try:
                    target = by_sink[sink]
                except KeyError:
                    target = by_sink[sink] = self._target(sink)
                if target is None:
                    sink.put(item)
                    continue
                process, accept, handle = target
                if process.done or sink.closed:  # type: ignore[attr-defined]
                    continue
                if frozen and id(process) in frozen:
                    sink.put(item)
                    continue
                sink.received += 1  # type: ignore[attr-defined]
                event = accept(sink, item)
                if event is not None:
                    handle(event)
        return progressed

    def _target(self, sink: Sink[Any]) -> _Target | None:
        """The process whose event stream ``sink`` is a channel of (if the run drives it), with its endpoint's
        ``accept`` and its ``handle``."""
        target = self._targets.get(sink.inbox) if isinstance(sink, Channel) else None
        if target is None:
            return None
        process, endpoint = target
        return process, endpoint.accept, process.handle

    def _step_ready(self) -> bool:
        """Handle every event ready now and every deadline that has come; whether anything happened."""
        progressed = self._dispatch_ready()
        for process, endpoint in self._procs:
            if self._frozen and id(process) in self._frozen:
                continue
            while (
                (endpoint.inbox or endpoint.held_until() is not None)
                and not process.done
                and (event := endpoint.try_next()) is not None
            ):
                process.handle(event)
                progressed = True
            due = None if process.done else process.deadline()
            if due is not None and due <= self.clock.now():
                process.on_time(self.clock.now())
                progressed = True
        return progressed

    @contextlib.contextmanager
    def interrupt_on_sigint(self) -> Iterator[None]:
        """While in this block, Ctrl-C (SIGINT) stops the run between two events — ``KeyboardInterrupt`` from
        :meth:`run`, with every process in a consistent state — instead of wherever the signal lands (inside
        a compiled kernel's call back into Python it reached numba as a ``SystemError``). A second Ctrl-C
        interrupts at once. Outside the main thread, or where SIGINT has another handler (or is ignored, as
        in a job started with ``&`` by a non-interactive shell), nothing changes."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = signal.getsignal(signal.SIGINT)
        if previous is not signal.default_int_handler:
            yield
            return

        def on_sigint(signum: int, frame: object) -> None:
            self.interrupted = True
            signal.signal(signal.SIGINT, previous)

        signal.signal(signal.SIGINT, on_sigint)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)

    def run(self, until_s: float | None = None) -> None:
        """Run until every process is done (or virtual time reaches ``until_s``).

        Raises
        ------
        RunError
            If no process is done and none has anything left to do (a protocol deadlock).
        """
        while not all(p.done for p, _ in self._procs):
            if self.interrupted:
                raise KeyboardInterrupt
            if self._step_ready():
                continue
            times = [
                d
                for p, ep in self._procs
                if not p.done and id(p) not in self._frozen
                for d in (p.deadline(), ep.held_until())
                if d is not None
            ]
            if self._heap:
                times.append(self._heap[0].t)
            if not times:
                waiting = [type(p).__name__ for p, _ in self._procs if not p.done]
                raise RunError(
                    f"virtual run deadlocked: {waiting} wait with no deadline and nothing in flight"
                )
            t_next = min(times)
            if until_s is not None and t_next > until_s:
                self.clock.advance_to(until_s)
                return
            self.clock.advance_to(t_next)
            while self._heap and self._heap[0].t <= self.clock.now():
                due = heapq.heappop(self._heap)
                self._ready.append(((due.sink,), due.item))
