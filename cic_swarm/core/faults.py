"""The seeded fault model of a run: lossy links, partitions, and process faults (pure; no I/O).

A scenario's ``[network]`` table says how a link treats one message (lost with probability ``drop``, delayed
by ``latency_ms ± jitter_ms``, delivered twice with probability ``duplicate``) for the message families in
``apply_to``; its ``[[faults]]`` say when gossip is partitioned between groups of herders and when a herder
process is killed, restarted or frozen.

The fate of a message is a function of (seed, family, sender, receiver, step) alone — never of the order in
which messages are handled or of the wall clock — so a lockstep run over Zenoh and the in-process ``sim``
lose, delay and duplicate exactly the same messages, and the same seed gives the same run. Each link's draws
come from their own stream of a :class:`numpy.random.SeedSequence`, so links and families are independent.

Participants are numbered as herders are (0 … N-1); the world is :data:`WORLD`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

__all__ = [
    "FAMILIES",
    "FAULT_KINDS",
    "NO_FAULT",
    "WORLD",
    "Fate",
    "FaultSpec",
    "LinkFaults",
    "NetworkSpec",
]

FAMILIES: Final = ("info", "cmd", "meas")
"""Message families a ``[network]`` table may affect: gossiped pairs, herder → world commands, world →
herder measurements."""

FAULT_KINDS: Final = ("partition", "kill", "restart", "freeze")

WORLD: Final = -1
"""The world's participant number (herders are 0 … N-1)."""

FAULT_STREAM: Final = 7
"""Child stream of the scenario seed for the network's draws (the estimator's streams use others)."""

_TWO64: Final = float(2**64)


@dataclass(frozen=True)
class NetworkSpec:
    """How every link treats one message of the families in ``apply_to`` (scenario ``[network]``)."""

    drop: float = 0.0
    """Probability that one message on one link is lost, in [0, 1)."""
    latency_ms: float = 0.0
    """One-way delay, ms."""
    jitter_ms: float = 0.0
    """Uniform ± jitter on the delay, ms (the delay never goes below zero)."""
    duplicate: float = 0.0
    """Probability that a message arrives twice, in [0, 1)."""
    apply_to: tuple[str, ...] = ("info",)
    """The message families affected (:data:`FAMILIES`)."""

    @property
    def lossless(self) -> bool:
        return self.drop == 0 and self.latency_ms == 0 and self.jitter_ms == 0 and self.duplicate == 0


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault (scenario ``[[faults]]``); times are simulated seconds."""

    kind: str
    """``partition`` (gossip cut between groups), ``kill`` (the herder's process dies), ``restart`` (a
    fresh process with the same id joins), ``freeze`` (the process stops, then resumes)."""
    at_s: float
    duration_s: float = 0.0
    """partition and freeze: how long (simulated seconds)."""
    herder: int | None = None
    """kill, restart, freeze: which herder."""
    groups: tuple[tuple[int, ...], ...] = ()
    """partition: who can still hear whom (every herder in exactly one group)."""

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s


@dataclass(frozen=True)
class Fate:
    """What a link does with one message: how many copies arrive (0 = lost), after how long, and why."""

    copies: int
    delay_s: float = 0.0
    cause: str = ""
    """Why it was lost: ``drop`` or ``partition`` (empty when it arrives)."""


NO_FAULT: Final = Fate(1)


class LinkFaults:
    """The fate of every message of a run (see the module docstring).

    Parameters
    ----------
    seed
        The scenario's seed.
    network
        The link model, or ``None`` (lossless, no delay).
    faults
        The scenario's faults (only partitions matter here: they cut the gossip between their groups).
    dt
        The control period, s: a message's step k is at simulated time k·dt.
    """

    def __init__(
        self, seed: int, network: NetworkSpec | None, faults: tuple[FaultSpec, ...], dt: float
    ) -> None:
        self.seed = seed
        self.network = network if network is not None and not network.lossless else None
        self.families = frozenset(self.network.apply_to) if self.network is not None else frozenset()
        self.dt = dt
        self._partitions = [
            (f.at_s, f.end_s, {h: g for g, group in enumerate(f.groups) for h in group})
            for f in faults
            if f.kind == "partition"
        ]

    @property
    def active(self) -> bool:
        """Whether any message can be lost, delayed or duplicated at all."""
        return self.network is not None or bool(self._partitions)

    def partitioned(self, a: int, b: int, step: int) -> bool:
        """Whether herders ``a`` and ``b`` are cut from each other at step ``step`` (gossip only)."""
        t = step * self.dt
        for start, end, group_of in self._partitions:
            if start <= t < end and group_of.get(a) != group_of.get(b):
                return True
        return False

    def uniforms(self, family: str, sender: int, receiver: int, step: int) -> tuple[float, float, float]:
        """Three independent uniforms in [0, 1) of one message on one link (drop, jitter, duplicate)."""
        seq = np.random.SeedSequence(
            [self.seed, FAULT_STREAM, FAMILIES.index(family), sender + 1, receiver + 1, step]
        )
        a, b, c = seq.generate_state(3, np.uint64)
        return float(a) / _TWO64, float(b) / _TWO64, float(c) / _TWO64

    def fate(self, family: str, sender: int, receiver: int, step: int) -> Fate:
        """The fate of the message of ``family`` for step ``step`` on the link ``sender`` → ``receiver``."""
        if family == "info" and self._partitions and self.partitioned(sender, receiver, step):
            return Fate(0, cause="partition")
        net = self.network
        if net is None or family not in self.families:
            return NO_FAULT
        u_drop, u_jitter, u_dup = self.uniforms(family, sender, receiver, step)
        if u_drop < net.drop:
            return Fate(0, cause="drop")
        delay_ms = max(0.0, net.latency_ms + net.jitter_ms * (2.0 * u_jitter - 1.0))
        return Fate(2 if u_dup < net.duplicate else 1, delay_ms * 1e-3)
