"""Derived channels: what Foxglove shows of a run, computed from its wire messages alone.

The recorder writes them into the MCAP file beside the wire channels; the live view (``cic-swarm view``)
serves them over Foxglove's WebSocket protocol. Both feed a :class:`Deriver` the decoded messages in the
order they arrive and get back ``(topic, schema, bytes)`` triples:

| topic | schema | what |
|---|---|---|
| ``/scene`` | ``foxglove.SceneUpdate`` | evaders (blue), herders (red), targets (black), reference paths, trails (10 Hz of simulated time) |
| ``/scene/estimates`` | ``foxglove.SceneUpdate`` | each herder's estimate of every entity: its prior mean and 2-σ position ellipse of each round (from its information pair) |
| ``/metrics/error`` | JSON | per-evader distance to its reference ``error[j]`` and ``max`` [m] |
| ``/metrics/estimation`` | JSON | per-herder RMSE of its evader / herder estimates, their means and √R [m], each round |
| ``/metrics/nees`` | JSON | per-herder NEES of ξ, its mean, and the 95 % χ² interval of one herder's NEES |

Everything is keyed to simulated time (``t``); a message is emitted once per step ``k`` it describes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from foxglove.messages import (
    Color,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from scipy.special import gammaincinv

from cic_swarm.core.estimator import stack
from cic_swarm.core.models import Array
from cic_swarm.record.mcapio import DerivedSchema
from cic_swarm.scenario import Scenario
from cic_swarm.transport.messages import HerderStatus, Info, Message, Tick

FRAME: Final = "world"
"""The frame id of every scene entity (the plane z = 0 is the ground)."""
SCENE_EVERY_S: Final = 0.1
"""Scenes at most this often, of simulated time (the truth is published at 10 Hz)."""
TRAIL_S: Final = 10.0
"""How much trajectory each entity trails behind it."""
TRAIL_EVERY: Final = 10
"""Trails are sent with every 10th scene (1 Hz of simulated time): they are the heaviest entities."""
ELLIPSE_SIGMA: Final = 2.0

_scene = SceneUpdate.get_schema()
SCENE_SCHEMA: Final = DerivedSchema(_scene.name, _scene.encoding, bytes(_scene.data), "protobuf")


def _json_schema(title: str, props: dict[str, str], arrays: Iterable[str]) -> DerivedSchema:
    arr = set(arrays)
    properties: dict[str, Any] = {
        k: (
            {"type": "array", "items": {"type": ["number", "null"]}}
            if k in arr
            else {"type": ["number", "null"]}
        )
        | {"description": d}
        for k, d in props.items()
    }
    doc = {"title": title, "type": "object", "properties": properties}
    return DerivedSchema(title, "jsonschema", json.dumps(doc).encode(), "json")


ERROR_SCHEMA: Final = _json_schema(
    "cic_swarm.EvaderError",
    {"t": "simulated time [s]", "error": "per evader: ‖x_j − x*_j‖ [m]", "max": "the largest [m]"},
    ["error"],
)
ESTIMATION_SCHEMA: Final = _json_schema(
    "cic_swarm.EstimationRMSE",
    {
        "t": "simulated time [s]",
        "rmse_evaders": "per herder: RMSE of its evader position estimates [m]",
        "rmse_herders": "per herder: RMSE of its herder position estimates [m]",
        "rmse_evaders_mean": "averaged over herders [m]",
        "rmse_herders_mean": "averaged over herders [m]",
        "noise_std": "sensor noise std √R [m]",
    },
    ["rmse_evaders", "rmse_herders"],
)
NEES_SCHEMA: Final = _json_schema(
    "cic_swarm.NEES",
    {
        "t": "simulated time [s]",
        "nees": "per herder: NEES eᵀP⁻¹e of its whole state estimate",
        "mean": "averaged over herders",
        "lower_95": "2.5 % quantile of χ²(d)",
        "upper_95": "97.5 % quantile of χ²(d)",
        "dof": "d = 2M + 2N",
    },
    ["nees"],
)

Derived = tuple[str, DerivedSchema, bytes]

_EVADER = Color(r=0.12, g=0.35, b=0.85, a=1.0)
_HERDER = Color(r=0.85, g=0.15, b=0.15, a=1.0)
_TARGET = Color(r=0.05, g=0.05, b=0.05, a=1.0)
_PATH = Color(r=0.3, g=0.3, b=0.3, a=0.8)
_UNIT = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _stamp(t: float) -> Timestamp:
    sec = math.floor(t)
    return Timestamp(int(sec), round((t - sec) * 1e9) % 1_000_000_000)


def _palette(n: int) -> list[tuple[float, float, float]]:
    """n distinct colours (an HSV wheel), one per herder's estimate."""
    out = []
    for i in range(n):
        h = (i / max(n, 1)) * 6.0
        c, x = 0.85, 0.85 * (1 - abs(h % 2 - 1))
        r, g, b = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(h) % 6]
        out.append((r + 0.1, g + 0.1, b + 0.1))
    return out


def _sphere(p: Array, d: float, color: Color, z: float = 0.0) -> SpherePrimitive:
    pose = Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=z), orientation=_UNIT)
    return SpherePrimitive(pose=pose, size=Vector3(x=d, y=d, z=d), color=color)


def _line(points: Array, color: Color, thickness: float = 0.02) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        pose=Pose(position=Vector3(), orientation=_UNIT),
        thickness=thickness,
        points=[Point3(x=float(a), y=float(b), z=0.0) for a, b in points],
        color=color,
    )


def ellipse_axes(cov: Array) -> tuple[Array, Array, Array]:
    """Semi-axes (major, minor) of the 1-σ ellipses of 2-D Gaussians and the major axis's angle from x, for
    covariances ``cov`` (n, 2, 2): the eigenvalues of each block in closed form."""
    a, b, c = cov[:, 0, 0], 0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]
    mid, rad = 0.5 * (a + c), np.sqrt(0.25 * (a - c) ** 2 + b * b)
    major, minor = np.sqrt(np.maximum(mid + rad, 0.0)), np.sqrt(np.maximum(mid - rad, 0.0))
    return major, minor, 0.5 * np.arctan2(2 * b, a - c)


def ellipses(mean: Array, cov: Array, color: Color, sigma: float = ELLIPSE_SIGMA) -> list[SpherePrimitive]:
    """The ``sigma``-σ ellipses of 2-D Gaussians (means (n, 2), covariances (n, 2, 2)) as flat ellipsoids."""
    major, minor, angle = ellipse_axes(cov)
    out = []
    for p, a, b, th in zip(mean, major, minor, angle, strict=True):
        q = Quaternion(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))
        size = Vector3(x=2 * sigma * float(a), y=2 * sigma * float(b), z=0.005)
        pose = Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=0.0), orientation=q)
        out.append(SpherePrimitive(pose=pose, size=size, color=color))
    return out


@dataclass
class _Round:
    t: float
    statuses: dict[int, HerderStatus]


class Deriver:
    """Turns the wire messages of one run into the derived channels (see the module docstring)."""

    def __init__(self, scenario: Scenario) -> None:
        self.sc = scenario
        self.M, self.N, self.dt = scenario.M, scenario.N, scenario.dt_s
        self.d = 2 * (self.M + self.N)
        est = scenario.estimation
        self.noise_std = None if est is None else math.sqrt(est.R)
        self.nees_lo = float(2.0 * gammaincinv(self.d / 2.0, 0.025))
        self.nees_hi = float(2.0 * gammaincinv(self.d / 2.0, 0.975))
        self.colors = _palette(self.N)
        self._truth: dict[int, tuple[Array, Array]] = {}
        self._last_scene_k = -(10**9)
        self._scene_every = max(1, round(SCENE_EVERY_S / self.dt))
        n_trail = max(2, round(TRAIL_S / SCENE_EVERY_S))
        self._trail_x: list[Array] = []
        self._trail_u: list[Array] = []
        self._n_trail = n_trail
        self._rounds: dict[int, _Round] = {}
        self._sent_static = False

    # -- feeding ----------------------------------------------------------------------------------------
    def feed(self, msg: Message) -> list[Derived]:
        """The derived messages that ``msg`` (decoded, of this run) gives rise to, maybe none."""
        if isinstance(msg, Tick):
            return self._on_truth(msg)
        if isinstance(msg, HerderStatus):
            return self._on_status(msg)
        if isinstance(msg, Info):
            return self._on_info(msg)
        return []

    def finish(self) -> list[Derived]:
        """What is still pending at the end of the run (statuses whose truth never came are dropped)."""
        return self._flush_rounds(None)

    # -- truth: the scene and the errors ----------------------------------------------------------------
    def _on_truth(self, tick: Tick) -> list[Derived]:
        k = tick.k
        if k in self._truth:
            return []  # the tick and world/truth of one step carry the same truth
        self._truth[k] = (np.asarray(tick.x), np.asarray(tick.u))
        for old in [j for j in self._truth if j < k - 1000]:
            del self._truth[old]
        out: list[Derived] = []
        if not self._sent_static:
            self._sent_static = True
            out.append(("/scene", SCENE_SCHEMA, self._static_scene()))
        if k - self._last_scene_k >= self._scene_every or k == self.sc.steps:
            self._last_scene_k = k
            out.append(("/scene", SCENE_SCHEMA, self._scene(tick)))
            err = np.linalg.norm(np.asarray(tick.x) - np.asarray(tick.x_ref), axis=1)
            doc = {"t": tick.t, "error": err.tolist(), "max": float(err.max())}
            out.append(("/metrics/error", ERROR_SCHEMA, json.dumps(doc).encode()))
        out.extend(self._flush_rounds(k))
        return out

    def _static_scene(self) -> bytes:
        """The reference paths of moving references (sampled over the run), sent once for the whole run."""
        goal = self.sc.make_goal()
        if goal.kind != "individual":
            return SceneUpdate(entities=[]).encode()
        ts = np.arange(0.0, self.sc.duration_s + 1e-9, SCENE_EVERY_S)
        x0 = self.sc.x0()
        refs = np.stack([goal.outputs(x0, float(t))[1] for t in ts])  # (T, M, 2)
        lines = [
            _line(refs[:, j], _PATH, 0.01) for j in range(self.M) if np.ptp(refs[:, j], axis=0).max() > 1e-9
        ]
        entity = SceneEntity(timestamp=_stamp(0.0), frame_id=FRAME, id="reference-paths", lines=lines)
        return SceneUpdate(entities=[entity]).encode()

    def _scene(self, tick: Tick) -> bytes:
        x, u, ref = np.asarray(tick.x), np.asarray(tick.u), np.asarray(tick.x_ref)
        self._trail_x.append(x)
        self._trail_u.append(u)
        del self._trail_x[: -self._n_trail], self._trail_u[: -self._n_trail]
        ts = _stamp(tick.t)
        size = 0.12 if self.M <= 10 else 0.06
        ents = [
            SceneEntity(
                timestamp=ts, frame_id=FRAME, id="evaders", spheres=[_sphere(p, size, _EVADER) for p in x]
            ),
            SceneEntity(
                timestamp=ts, frame_id=FRAME, id="herders", spheres=[_sphere(p, 0.15, _HERDER) for p in u]
            ),
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME,
                id="targets",
                spheres=[_sphere(p, 0.08, _TARGET) for p in np.unique(np.round(ref, 9), axis=0)],
            ),
        ]
        if len(self._trail_x) >= 2 and (len(self._trail_x) % TRAIL_EVERY == 1 or tick.k == self.sc.steps):
            tx, tu = np.stack(self._trail_x), np.stack(self._trail_u)
            lines = [_line(tx[:, j], _EVADER, 0.01) for j in range(self.M)]
            lines += [_line(tu[:, i], _HERDER, 0.015) for i in range(self.N)]
            ents.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="trails", lines=lines))
        return SceneUpdate(entities=ents).encode()

    # -- estimates: ellipses, RMSE, NEES -----------------------------------------------------------------
    def _on_info(self, info: Info) -> list[Derived]:
        """Herder i's prior of its round: mean ξ̄ = S⁻¹ s and covariance S⁻¹, one ellipse per entity."""
        S, s = np.asarray(info.pair.S, dtype=np.float64), np.asarray(info.pair.s, dtype=np.float64)
        try:
            P = np.asarray(np.linalg.inv(S), dtype=np.float64)
        except np.linalg.LinAlgError:
            return []
        xi = P @ s
        r, g, b = self.colors[info.herder % len(self.colors)]
        solid, faded = Color(r=r, g=g, b=b, a=1.0), Color(r=r, g=g, b=b, a=0.25)
        n = self.M + self.N
        means = xi.reshape(n, 2)
        idx = np.arange(n)
        blocks = P.reshape(n, 2, n, 2)[idx, :, idx, :]  # (n, 2, 2): the diagonal blocks
        spheres = ellipses(means, blocks, faded) + [_sphere(m, 0.05, solid, z=0.01) for m in means]
        entity = SceneEntity(
            timestamp=_stamp(info.k * self.dt),
            frame_id=FRAME,
            id=f"estimate/herder-{info.herder}",
            spheres=spheres,
        )
        return [("/scene/estimates", SCENE_SCHEMA, SceneUpdate(entities=[entity]).encode())]

    def _on_status(self, st: HerderStatus) -> list[Derived]:
        rnd = self._rounds.setdefault(st.k, _Round(st.k * self.dt, {}))
        rnd.statuses[st.herder] = st
        if len(rnd.statuses) == self.N and st.k in self._truth:
            return self._flush_rounds(st.k + 1)
        return []

    def _flush_rounds(self, before: int | None) -> list[Derived]:
        """Emit the estimation metrics of every pending step below ``before`` (all: None) whose truth is in."""
        out: list[Derived] = []
        for k in sorted(self._rounds):
            if before is not None and k >= before:
                break
            rnd = self._rounds.pop(k)
            truth = self._truth.get(k)
            if truth is not None:
                out.extend(self._metrics(rnd, truth))
        return out

    def _metrics(self, rnd: _Round, truth: tuple[Array, Array]) -> list[Derived]:
        xi_true = stack(*truth)
        M2 = 2 * self.M
        rx: list[float | None] = []
        ru: list[float | None] = []
        nees: list[float | None] = []
        for i in range(self.N):
            st = rnd.statuses.get(i)
            if st is None:
                rx.append(None)
                ru.append(None)
                nees.append(None)
                continue
            e = stack(st.x_hat, st.u_hat) - xi_true
            rx.append(float(np.sqrt(e[:M2] @ e[:M2] / self.M)))
            ru.append(float(np.sqrt(e[M2:] @ e[M2:] / self.N)))
            nees.append(st.nees)
        out: list[Derived] = []
        if self.noise_std is not None:
            doc = {
                "t": rnd.t,
                "rmse_evaders": rx,
                "rmse_herders": ru,
                "rmse_evaders_mean": _mean(rx),
                "rmse_herders_mean": _mean(ru),
                "noise_std": self.noise_std,
            }
            out.append(("/metrics/estimation", ESTIMATION_SCHEMA, json.dumps(doc).encode()))
        if any(v is not None for v in nees):
            doc = {
                "t": rnd.t,
                "nees": nees,
                "mean": _mean(nees),
                "lower_95": self.nees_lo,
                "upper_95": self.nees_hi,
                "dof": self.d,
            }
            out.append(("/metrics/nees", NEES_SCHEMA, json.dumps(doc).encode()))
        return out


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None
