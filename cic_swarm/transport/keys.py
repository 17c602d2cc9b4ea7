"""The one builder of Zenoh key expressions for a run (runtime.md §2).

Every key of a run lives under ``cic/@v1/<run>/``. The ``@v1`` chunk is a Zenoh *verbatim* chunk: wildcards
never match it, so a subscriber on ``cic/**`` does not see version-1 traffic by accident, and a future ``@v2``
can share the network. Nobody outside this module formats key strings.

Keys of a run ``R`` (``i`` is a herder index)::

    cic/@v1/R/world/tick           world -> all          Tick: the lockstep clock + true positions
    cic/@v1/R/world/truth          world -> monitors     Tick (same schema; every 0.1 s simulated)
    cic/@v1/R/world/status         world -> monitors     WorldStatus
    cic/@v1/R/world/roster         world -> all          Roster: the herders the world steps with
    cic/@v1/R/world/scenario       queryable (world)     ScenarioDoc (reply)
    cic/@v1/R/herder/i/meas        world -> i            Measurement
    cic/@v1/R/herder/i/info        i -> all              Info (a core InfoPair and the sender's position)
    cic/@v1/R/herder/i/cmd         i -> world            Command
    cic/@v1/R/herder/i/status      i -> monitors         HerderStatus
    cic/@v1/R/ctl/start            CLI -> all            Start   (congestion control BLOCK)
    cic/@v1/R/ctl/stop             CLI -> all            Stop    (congestion control BLOCK)
    cic/@v1/R/alive/world          liveliness token of the world
    cic/@v1/R/alive/herder/i       liveliness token of herder i
"""

from __future__ import annotations

import re
from typing import Final, Literal, cast, get_args

from cic_swarm.errors import ConfigError, DecodeError

PREFIX: Final = "cic/@v1"
"""Root of every key of protocol version 1."""

MAX_HERDERS: Final = 100_000
"""Upper bound (exclusive) on a herder index in a key; far above any scenario, it only rejects garbage."""

HerderKind = Literal["meas", "info", "cmd", "status"]
HERDER_KINDS: Final[tuple[HerderKind, ...]] = get_args(HerderKind)

Family = Literal[
    "world/tick",
    "world/truth",
    "world/status",
    "world/roster",
    "world/scenario",
    "herder/meas",
    "herder/info",
    "herder/cmd",
    "herder/status",
    "ctl/start",
    "ctl/stop",
]
"""A key family: the key of a run without its herder index (who publishes it is :data:`PUBLISHERS`)."""
FAMILIES: Final[tuple[Family, ...]] = get_args(Family)

Role = Literal["world", "herder", "operator"]
PUBLISHERS: Final[dict[Family, tuple[Role, ...]]] = {
    "world/tick": ("world",),
    "world/truth": ("world",),
    "world/status": ("world",),
    "world/roster": ("world",),
    "world/scenario": ("world",),  # the queryable's replies
    "herder/meas": ("world",),
    "herder/info": ("herder",),  # herder i on its own key only
    "herder/cmd": ("herder",),
    "herder/status": ("herder",),
    "ctl/start": ("operator", "world"),  # the CLI, or the world's --autostart
    "ctl/stop": ("operator", "world"),  # the CLI, or the world's own stop at the end ("done")
}
"""Who may publish each key family (runtime.md §5a): the code checks a message against its key's family,
and the access control of a secure run (:mod:`cic_swarm.security`) is generated from this table."""

_RUN_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")


def validate_run(run: object) -> str:
    """Return ``run`` if it is a valid run id, else raise :class:`ConfigError`.

    A run id is 1-64 characters of ``[A-Za-z0-9_-]``: it is one key chunk, so it must not contain ``/``,
    wildcards (``*``, ``$``) or the forbidden ``#``/``?``, and must not start with ``@`` (verbatim chunk).
    """
    if not isinstance(run, str):
        raise ConfigError(f"run id must be a str, got {type(run).__name__}")
    if not _RUN_RE.fullmatch(run):
        raise ConfigError(f"run id {run!r} is invalid: use 1-64 characters of [A-Za-z0-9_-]")
    return run


def any_run(tail: str) -> str:
    """``cic/@v1/*/<tail>``: a key expression over every run (monitors), e.g. ``any_run("alive/**")``."""
    return f"{PREFIX}/*/{tail}"


def run_of(key: str) -> str | None:
    """The run id of a key under ``cic/@v1/``, or None for any other key."""
    parts = key.split("/")
    return parts[2] if len(parts) > 2 and f"{parts[0]}/{parts[1]}" == PREFIX else None


def _check_herder(i: object) -> int:
    if isinstance(i, bool) or not isinstance(i, int):
        raise ConfigError(f"herder index must be an int, got {type(i).__name__}")
    if not 0 <= i < MAX_HERDERS:
        raise ConfigError(f"herder index {i} out of range [0, {MAX_HERDERS})")
    return i


class Keys:
    """Key expressions of one run.

    Parameters
    ----------
    run
        The run id (see :func:`validate_run`); several runs can share one Zenoh network.

    Examples
    --------
    >>> k = Keys("demo")
    >>> k.herder_info(3)
    'cic/@v1/demo/herder/3/info'
    >>> k.parse_herder_key("cic/@v1/demo/herder/3/info")
    ('info', 3)
    """

    __slots__ = ("_root", "_run")

    def __init__(self, run: str) -> None:
        self._run = validate_run(run)
        self._root = f"{PREFIX}/{run}"

    @classmethod
    def every_run(cls) -> Keys:
        """Key *patterns* over every run (``cic/@v1/*/…``): for access-control rules that hold for any run
        id. Its builders give wildcard expressions; its parsers match nothing."""
        keys = object.__new__(cls)
        keys._run, keys._root = "*", f"{PREFIX}/*"
        return keys

    def __repr__(self) -> str:
        return f"Keys({self._run!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Keys) and other._run == self._run

    def __hash__(self) -> int:
        return hash(self._run)

    @property
    def run(self) -> str:
        """The run id."""
        return self._run

    @property
    def root(self) -> str:
        """``cic/@v1/<run>`` (no trailing slash)."""
        return self._root

    @property
    def all(self) -> str:
        """``cic/@v1/<run>/**``: every data key of the run (monitors)."""
        return f"{self._root}/**"

    # -- world -------------------------------------------------------------------------------------------
    @property
    def world_truth(self) -> str:
        """``…/world/truth``: ground truth for monitors."""
        return f"{self._root}/world/truth"

    @property
    def world_tick(self) -> str:
        """``…/world/tick``: the lockstep clock, one :class:`Tick` per control step."""
        return f"{self._root}/world/tick"

    @property
    def world_status(self) -> str:
        """``…/world/status``: the world's state for monitors and the CLI."""
        return f"{self._root}/world/status"

    @property
    def world_roster(self) -> str:
        """``…/world/roster``: the herders the world steps with (sent when it changes)."""
        return f"{self._root}/world/roster"

    @property
    def world_scenario(self) -> str:
        """``…/world/scenario``: the queryable that answers the scenario TOML."""
        return f"{self._root}/world/scenario"

    @property
    def world_all(self) -> str:
        """``…/world/**``: every key the world publishes under ``world/``."""
        return f"{self._root}/world/**"

    # -- herders -----------------------------------------------------------------------------------------
    def herder_own(self, i: int) -> str:
        """``…/herder/<i>/**``: every key of herder i (what it alone may publish, but ``meas``)."""
        return f"{self._root}/herder/{_check_herder(i)}/**"

    def herder(self, kind: HerderKind, i: int) -> str:
        """``…/herder/<i>/<kind>`` for one herder."""
        if kind not in HERDER_KINDS:
            raise ConfigError(f"herder key kind {kind!r} is not one of {HERDER_KINDS}")
        return f"{self._root}/herder/{_check_herder(i)}/{kind}"

    def herder_meas(self, i: int) -> str:
        """``…/herder/<i>/meas``: world -> herder i measurements."""
        return self.herder("meas", i)

    def herder_info(self, i: int) -> str:
        """``…/herder/<i>/info``: herder i's information pair for everybody."""
        return self.herder("info", i)

    def herder_cmd(self, i: int) -> str:
        """``…/herder/<i>/cmd``: herder i's velocity command for the world."""
        return self.herder("cmd", i)

    def herder_status(self, i: int) -> str:
        """``…/herder/<i>/status``: herder i's estimate summary for monitors."""
        return self.herder("status", i)

    def herders(self, kind: HerderKind) -> str:
        """``…/herder/*/<kind>``: one kind of key of every herder (a wildcard expression)."""
        if kind not in HERDER_KINDS:
            raise ConfigError(f"herder key kind {kind!r} is not one of {HERDER_KINDS}")
        return f"{self._root}/herder/*/{kind}"

    @property
    def herder_all(self) -> str:
        """``…/herder/**``: every herder key."""
        return f"{self._root}/herder/**"

    # -- control -----------------------------------------------------------------------------------------
    @property
    def ctl_start(self) -> str:
        """``…/ctl/start``: CLI -> all, publish with congestion control BLOCK."""
        return f"{self._root}/ctl/start"

    @property
    def ctl_stop(self) -> str:
        """``…/ctl/stop``: CLI -> all, publish with congestion control BLOCK."""
        return f"{self._root}/ctl/stop"

    @property
    def ctl_all(self) -> str:
        """``…/ctl/*``: both control keys."""
        return f"{self._root}/ctl/*"

    # -- liveliness --------------------------------------------------------------------------------------
    @property
    def alive_world(self) -> str:
        """Liveliness token key of the world process."""
        return f"{self._root}/alive/world"

    def alive_herder(self, i: int) -> str:
        """Liveliness token key of herder ``i``."""
        return f"{self._root}/alive/herder/{_check_herder(i)}"

    @property
    def alive_herders(self) -> str:
        """``…/alive/herder/*``: liveliness of every herder."""
        return f"{self._root}/alive/herder/*"

    @property
    def alive_all(self) -> str:
        """``…/alive/**``: liveliness of every process of the run."""
        return f"{self._root}/alive/**"

    def monitor_token(self, name: str) -> str:
        """``…/monitor/<name>``: liveliness token of a monitor that must be ready before the run starts (a
        recorder, a viewer) — outside ``alive/**``, which lists the run's own processes."""
        if not name or "/" in name or "*" in name or name.startswith("@"):
            raise ConfigError(f"monitor name must be one plain key chunk, got {name!r}")
        return f"{self._root}/monitor/{name}"

    @property
    def monitor_all(self) -> str:
        """``…/monitor/*``: the liveliness tokens of every monitor (:meth:`monitor_token`)."""
        return f"{self._root}/monitor/*"

    def roster_keys(self, herders: range | list[int] | tuple[int, ...], *, world: bool = True) -> set[str]:
        """The liveliness keys a complete run must show: the world (if ``world``) and each herder."""
        keys = {self.alive_herder(i) for i in herders}
        if world:
            keys.add(self.alive_world)
        return keys

    # -- parsers -----------------------------------------------------------------------------------------
    def _tail(self, key: str, what: str) -> list[str]:
        if not isinstance(key, str):
            raise DecodeError(f"{what}: key must be a str, got {type(key).__name__}")
        head = self._root + "/"
        if not key.startswith(head):
            raise DecodeError(f"{what}: key {key!r} is not under {head!r}")
        return key[len(head) :].split("/")

    @staticmethod
    def _parse_index(text: str, key: str) -> int:
        # Canonical decimal only: "07" or "+7" would make two keys for one herder.
        if not text.isdecimal() or not text.isascii() or (len(text) > 1 and text[0] == "0"):
            raise DecodeError(f"herder index {text!r} in key {key!r} is not a canonical decimal")
        i = int(text)
        if i >= MAX_HERDERS:
            raise DecodeError(f"herder index {i} in key {key!r} out of range [0, {MAX_HERDERS})")
        return i

    def parse_herder_key(self, key: str) -> tuple[HerderKind, int]:
        """Split ``…/herder/<i>/<kind>`` into ``(kind, i)``.

        Raises
        ------
        DecodeError
            If the key is not a herder key of this run (it arrived from the network, so it is treated like a
            malformed message).
        """
        parts = self._tail(key, "parse_herder_key")
        if len(parts) != 3 or parts[0] != "herder":
            raise DecodeError(f"key {key!r} is not of the form {self._root}/herder/<i>/<kind>")
        kind = parts[2]
        if kind not in HERDER_KINDS:
            raise DecodeError(f"key {key!r} has unknown herder kind {kind!r}; expected one of {HERDER_KINDS}")
        return kind, self._parse_index(parts[1], key)

    def family(self, key: str) -> tuple[Family, int | None] | None:
        """The family of a data key of this run and its herder index (None for the world's and the control
        keys); ``None`` for any other key (another run's, a liveliness key, garbage).

        >>> Keys("demo").family("cic/@v1/demo/herder/3/cmd")
        ('herder/cmd', 3)
        """
        head = self._root + "/"
        if not isinstance(key, str) or not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) == 2 and f"{parts[0]}/{parts[1]}" in FAMILIES and parts[0] != "herder":
            return cast(Family, f"{parts[0]}/{parts[1]}"), None
        try:
            kind, i = self.parse_herder_key(key)
        except DecodeError:
            return None
        return cast(Family, f"herder/{kind}"), i

    def parse_alive_key(self, key: str) -> int | None:
        """Parse a liveliness key: ``None`` for the world, ``i`` for herder ``i``, else DecodeError."""
        parts = self._tail(key, "parse_alive_key")
        if parts == ["alive", "world"]:
            return None
        if len(parts) == 3 and parts[:2] == ["alive", "herder"]:
            return self._parse_index(parts[2], key)
        raise DecodeError(f"key {key!r} is not a liveliness key of run {self._run!r}")
