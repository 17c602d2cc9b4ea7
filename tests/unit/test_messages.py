"""Wire schemas: round trips, the documented layout, and decode() rejecting every defect with DecodeError."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.transport import messages as msgs
from cic_swarm.transport.messages import (
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    Command,
    HerderStatus,
    InfoPair,
    Limits,
    Measurement,
    Message,
    ScenarioDoc,
    Start,
    Stop,
    Tick,
    WorldStatus,
    decode,
    to_jsonable,
)

RUN = "test-run"
M, N = 3, 2
D = 2 * (M + N)
LIMITS = Limits(M, N)
SCHEMA_MD = Path(msgs.__file__).with_name("SCHEMA.md")


def _spd(rng: np.random.Generator, d: int) -> np.ndarray[Any, Any]:
    a = rng.normal(size=(d, d))
    return a @ a.T + d * np.eye(d)


def make_tick(rng: np.random.Generator, m: int = M, n: int = N) -> Tick:
    return Tick(
        RUN,
        k=7,
        t=0.07,
        x=rng.normal(size=(m, 2)),
        u=rng.normal(size=(n, 2)),
        x_ref=rng.normal(size=(m, 2)),
        xdot_ref=rng.normal(size=(m, 2)),
    )


def make_info(rng: np.random.Generator, m: int = M, n: int = N) -> InfoPair:
    d = 2 * (m + n)
    h = rng.normal(size=(4, d))
    return InfoPair(
        RUN,
        round=2,
        herder=n - 1,
        k=20,
        position=rng.normal(size=2),
        c=rng.normal(size=d),
        C=h.T @ h,
        s=rng.normal(size=d),
        S=_spd(rng, d),
    )


def all_messages(rng: np.random.Generator) -> list[Message]:
    return [
        make_tick(rng),
        Measurement(RUN, k=10, herder=1, indices=np.array([0, 2, 4]), z=rng.normal(size=(3, 2)), R=0.07),
        Measurement(RUN, k=10, herder=0, indices=np.zeros(0, dtype=np.int64), z=np.zeros((0, 2)), R=0.07),
        make_info(rng),
        Command(RUN, k=3, herder=0, udot=np.array([0.1, -0.2]), plan=rng.normal(size=(9, 2))),
        Command(RUN, k=3, herder=1, udot=np.array([0.1, -0.2])),
        HerderStatus(
            RUN,
            k=30,
            herder=1,
            x_hat=rng.normal(size=(M, 2)),
            u_hat=rng.normal(size=(N, 2)),
            trace_P=1.5,
            lam=np.array([0.25, 0.75]),
            neighbours=[1, 0],
            gap=1e-9,
            solve_ms=0.8,
            rejected=2,
            nees=3.7,
            missed_rounds=1,
            gossip_age_ms=12.5,
        ),
        HerderStatus(
            RUN,
            k=0,
            herder=0,
            x_hat=np.zeros((M, 2)),
            u_hat=np.zeros((N, 2)),
            trace_P=0.0,
            lam=np.zeros(0),
            neighbours=[],
            gap=0.0,
            solve_ms=0.0,
            rejected=0,
        ),
        WorldStatus(
            RUN, k=100, t=1.0, state="running", detail={"error_max_m": 0.3, "note": "ok", "settle": None}
        ),
        WorldStatus(RUN, k=0, t=0.0, state="waiting"),
        Start(RUN, mode="lockstep", t0=1_700_000_000.5, herders=[0, 1]),
        Stop(RUN, reason="done: success"),
        ScenarioDoc(RUN, toml='name = "x"\nseed = 0\n'),
    ]


# -------------------------------------------------------------------------------------------------
# round trips
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("index", range(len(all_messages(np.random.default_rng(0)))))
def test_round_trip(index: int) -> None:
    msg = all_messages(np.random.default_rng(index))[index]
    payload = msg.encode()
    assert isinstance(payload, bytes)
    back = decode(payload, run=RUN, expect=type(msg), limits=LIMITS)
    assert type(back) is type(msg)
    assert back == msg
    assert decode(payload, run=RUN) == msg  # no expect, no limits
    assert back.encode() == payload  # canonical: re-encoding is byte-identical
    json.dumps(to_jsonable(msg))  # echo-able


def test_every_type_is_covered() -> None:
    covered = {type(m) for m in all_messages(np.random.default_rng(0))}
    assert covered == set(MESSAGE_TYPES.values())


def test_decoded_arrays_are_read_only_float64() -> None:
    msg = decode(make_info(np.random.default_rng(1)).encode(), run=RUN, expect=InfoPair, limits=LIMITS)
    for a in (msg.position, msg.c, msg.C, msg.s, msg.S):
        assert a.dtype == np.float64
        assert not a.flags.writeable
    np.testing.assert_array_equal(msg.C, msg.C.T)
    np.testing.assert_array_equal(msg.S, msg.S.T)


def test_constructor_copies_and_freezes_inputs() -> None:
    x = np.zeros((M, 2))
    tick = Tick(RUN, 0, 0.0, x, np.zeros((N, 2)), np.zeros((M, 2)), np.zeros((M, 2)))
    x[0, 0] = 5.0
    assert tick.x[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        tick.x[0, 0] = 1.0


def test_to_jsonable_expands_symmetric_matrices() -> None:
    info = make_info(np.random.default_rng(2))
    j = to_jsonable(info)
    assert j["v"] == 1 and j["type"] == "info" and j["run"] == RUN
    assert np.array_equal(np.array(j["C"]), info.C)
    assert len(j["S"]) == D and len(j["S"][0]) == D


def test_info_pair_wire_size_upper_triangle() -> None:
    # 50 evaders x 5 herders: d = 110; upper triangles keep the pair near 2 * 110*111/2 * 8 bytes.
    info = make_info(np.random.default_rng(3), m=50, n=5)
    assert info.d == 110
    size = len(info.encode())
    assert 2 * 110 * 111 // 2 * 8 < size < 2 * 110 * 111 // 2 * 8 + 4096
    assert size < 110 * 110 * 8 * 2


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m=st.integers(1, 6),
    n=st.integers(1, 4),
    data=st.data(),
)
def test_property_tick_round_trip_is_bit_exact(m: int, n: int, data: st.DataObject) -> None:
    def arr(rows: int) -> np.ndarray[Any, Any]:
        return data.draw(hnp.arrays(np.float64, (rows, 2), elements=finite))

    tick = Tick(
        RUN,
        data.draw(st.integers(0, 2**53 - 1)),
        data.draw(st.floats(0, 1e9)),
        arr(m),
        arr(n),
        arr(m),
        arr(m),
    )
    back = decode(tick.encode(), run=RUN, expect=Tick, limits=Limits(m, n))
    for name in ("x", "u", "x_ref", "xdot_ref"):
        a, b = getattr(tick, name), getattr(back, name)
        assert a.tobytes() == b.tobytes()  # bit-exact, including -0.0


@settings(max_examples=40, deadline=None)
@given(
    m=st.integers(1, 5),
    n=st.integers(1, 3),
    data=st.data(),
)
def test_property_info_pair_round_trip(m: int, n: int, data: st.DataObject) -> None:
    d = 2 * (m + n)
    elems = st.floats(-1e6, 1e6, allow_nan=False, width=64)
    h = data.draw(hnp.arrays(np.float64, (3, d), elements=elems))
    a = data.draw(hnp.arrays(np.float64, (d, d), elements=st.floats(-10, 10, width=64)))
    c = data.draw(hnp.arrays(np.float64, (d,), elements=elems))
    s = data.draw(hnp.arrays(np.float64, (d,), elements=elems))
    info = InfoPair(
        RUN, data.draw(st.integers(0, 10**6)), n - 1, 0, np.zeros(2), c, h.T @ h, s, a @ a.T + np.eye(d)
    )
    back = decode(info.encode(), run=RUN, expect=InfoPair, limits=Limits(m, n))
    assert back == info


# -------------------------------------------------------------------------------------------------
# the documented layout, written by hand as a foreign client would
# -------------------------------------------------------------------------------------------------
def test_hand_written_payload_decodes() -> None:
    n = D
    rng = np.random.default_rng(4)
    spd = _spd(rng, n)
    upper = [spd[i, j] for i in range(n) for j in range(i, n)]  # row by row, from the diagonal
    body = {
        "v": 1,
        "type": "info",
        "run": RUN,
        "round": 0,
        "herder": 1,
        "k": 0,
        "position": {"dtype": "<f8", "shape": [2], "data": np.array([1.0, 2.0], "<f8").tobytes()},
        "c": {"dtype": "<f8", "shape": [n], "data": np.arange(n, dtype="<f8").tobytes()},
        "C": {"dtype": "<f8", "sym": n, "data": np.zeros(n * (n + 1) // 2, "<f8").tobytes()},
        "s": {"dtype": "<f8", "shape": [n], "data": np.ones(n, dtype="<f8").tobytes()},
        "S": {"dtype": "<f8", "sym": n, "data": np.array(upper, dtype="<f8").tobytes()},
    }
    info = decode(msgpack.packb(body), run=RUN, expect=InfoPair, limits=LIMITS)
    np.testing.assert_array_equal(
        info.S, spd if np.array_equal(spd, spd.T) else np.triu(spd) + np.triu(spd, 1).T
    )
    np.testing.assert_array_equal(info.c, np.arange(n))
    # and our encoder writes exactly that layout
    wire = msgpack.unpackb(info.encode())
    assert wire["S"]["sym"] == n
    np.testing.assert_array_equal(np.frombuffer(wire["S"]["data"], "<f8"), np.array(upper))
    meas = {
        "v": 1,
        "type": "meas",
        "run": RUN,
        "k": 1,
        "herder": 0,
        "indices": {"dtype": "<i8", "shape": [2], "data": np.array([1, 4], "<i8").tobytes()},
        "z": {"dtype": "<f8", "shape": [2, 2], "data": np.array([[1, 2], [3, 4]], "<f8").tobytes()},
        "R": 1,  # an integer is accepted where a float is expected
    }
    got = decode(msgpack.packb(meas), run=RUN, expect=Measurement, limits=LIMITS)
    assert got.indices.tolist() == [1, 4] and got.z.tolist() == [[1, 2], [3, 4]] and got.R == 1.0


def test_schema_doc_lists_every_type_and_field() -> None:
    text = SCHEMA_MD.read_text(encoding="utf-8")
    for name, cls in MESSAGE_TYPES.items():
        rows = [line for line in text.splitlines() if line.startswith(f"| `{name}` |")]
        assert len(rows) == 1, f"SCHEMA.md has no single row for type {name!r}"
        for field in dataclasses.fields(cls):
            if field.name != "run":
                assert f"`{field.name}`" in rows[0], f"SCHEMA.md row of {name!r} misses field {field.name!r}"


# -------------------------------------------------------------------------------------------------
# malformed inputs
# -------------------------------------------------------------------------------------------------
def _valid_wire(kind: str) -> dict[str, Any]:
    by_type: dict[str, Message] = {}
    for m in all_messages(np.random.default_rng(5)):
        by_type.setdefault(m.TYPE, m)  # the first (non-empty) example of each type
    out: dict[str, Any] = msgpack.unpackb(by_type[kind].encode())
    return out


def _mutated(kind: str, mutate: Callable[[dict[str, Any]], None]) -> bytes:
    wire = _valid_wire(kind)
    mutate(wire)
    return bytes(msgpack.packb(wire))


def _set(field: str, value: object) -> Callable[[dict[str, Any]], None]:
    def f(w: dict[str, Any]) -> None:
        w[field] = value

    return f


def _set_in(field: str, key: str, value: object) -> Callable[[dict[str, Any]], None]:
    def f(w: dict[str, Any]) -> None:
        w[field][key] = value

    return f


def _delete(field: str) -> Callable[[dict[str, Any]], None]:
    def f(w: dict[str, Any]) -> None:
        del w[field]

    return f


def _nan_in(field: str, value: float) -> Callable[[dict[str, Any]], None]:
    def f(w: dict[str, Any]) -> None:
        a = np.frombuffer(w[field]["data"], "<f8").copy()
        a[0] = value
        w[field]["data"] = a.tobytes()

    return f


def _asym(w: dict[str, Any]) -> None:  # an S whose upper triangle is not positive definite
    n = w["S"]["sym"]
    w["S"]["data"] = (-np.ones(n * (n + 1) // 2)).tobytes()


MALFORMED: list[tuple[str, bytes, str]] = [
    ("garbage bytes", b"\xc1\xc1\xc1\xc1", "not valid msgpack"),
    ("truncated", Command(RUN, 1, 0, np.zeros(2)).encode()[:-3], "not valid msgpack"),
    ("trailing bytes", Command(RUN, 1, 0, np.zeros(2)).encode() + b"\x00", "not valid msgpack"),
    ("empty", b"", "empty payload"),
    ("not a map", msgpack.packb([1, 2, 3]), "not a msgpack map"),
    ("a bare int", msgpack.packb(1), "not a msgpack map"),
    ("no version", _mutated("cmd", _delete("v")), "version"),
    ("wrong version", _mutated("cmd", _set("v", 2)), "unsupported schema version v=2"),
    ("bool version", _mutated("cmd", _set("v", True)), "non-integer version"),
    ("wrong run", _mutated("cmd", _set("run", "other")), "run id mismatch"),
    ("unknown type", _mutated("cmd", _set("type", "teleport")), "unknown message type 'teleport'"),
    ("type not str", _mutated("cmd", _set("type", 7)), "unknown message type 7"),
    ("missing field", _mutated("cmd", _delete("udot")), "missing field 'udot'"),
    ("unknown field", _mutated("cmd", _set("extra", 1)), r"unknown field\(s\) \['extra'\]"),
    ("int field is str", _mutated("cmd", _set("k", "7")), r"cmd\.k: expected an integer, got str"),
    ("int field is float", _mutated("cmd", _set("k", 7.0)), r"cmd\.k: expected an integer, got float"),
    (
        "int field is bool",
        _mutated("cmd", _set("herder", False)),
        r"cmd\.herder: expected an integer, got bool",
    ),
    ("negative k", _mutated("cmd", _set("k", -1)), r"cmd\.k: -1 out of range"),
    ("huge k", _mutated("cmd", _set("k", 2**60)), r"cmd\.k: .* out of range"),
    ("negative round", _mutated("info", _set("round", -3)), r"info\.round: -3 out of range"),
    ("herder id out of range", _mutated("cmd", _set("herder", N)), r"cmd\.herder: 2 out of range \[0, 2\)"),
    ("wrong dtype", _mutated("cmd", _set_in("udot", "dtype", "<f4")), r"udot: dtype must be '<f8'"),
    ("big-endian dtype", _mutated("cmd", _set_in("udot", "dtype", ">f8")), r"udot: dtype must be '<f8'"),
    ("int dtype for floats", _mutated("tick", _set_in("x", "dtype", "<i8")), r"tick\.x: dtype must be '<f8'"),
    (
        "float dtype for indices",
        _mutated("meas", _set_in("indices", "dtype", "<f8")),
        "indices: dtype must be '<i8'",
    ),
    (
        "wrong shape",
        _mutated("cmd", _set_in("udot", "shape", [3])),
        r"udot: data has 16 bytes, shape \[3\] needs 24",
    ),
    (
        "wrong ndim",
        _mutated("cmd", _set_in("udot", "shape", [1, 2])),
        "udot: shape must be a list of 1 integers",
    ),
    ("shape vs limits", _mutated("tick", _set_in("x", "shape", [2, 3])), r"x must have shape \(n, 2\)"),
    ("negative dim", _mutated("cmd", _set_in("udot", "shape", [-2])), "invalid dimension -2"),
    ("data not bin", _mutated("cmd", _set_in("udot", "data", "abc")), "array data must be msgpack bin"),
    ("array not a map", _mutated("cmd", _set("udot", [0.0, 1.0])), "expected an array map"),
    ("array map extra key", _mutated("cmd", _set_in("udot", "order", "F")), "exactly the keys"),
    ("NaN", _mutated("cmd", _nan_in("udot", math.nan)), "udot has a non-finite value"),
    ("NaN in a plan", _mutated("cmd", _nan_in("plan", math.nan)), "plan has a non-finite value"),
    ("inf in a plan", _mutated("cmd", _nan_in("plan", math.inf)), "plan has a non-finite value"),
    ("plan of 1 dim", _mutated("cmd", _set_in("plan", "shape", [18])), "plan: shape must be a list of 2"),
    (
        "plan rows of 3",
        _mutated("cmd", _set_in("plan", "shape", [6, 3])),
        r"plan must have shape \(n, 2\), got \(6, 3\)",
    ),
    ("no plan", _mutated("cmd", _delete("plan")), "missing field 'plan'"),
    ("inf", _mutated("tick", _nan_in("u", math.inf)), "u has a non-finite value"),
    ("NaN scalar", _mutated("meas", _set("R", math.nan)), r"meas\.R: nan is not finite"),
    ("non-positive R", _mutated("meas", _set("R", 0.0)), "R=0.0 must be > 0"),
    ("oversize", b"\x00" * (MAX_PAYLOAD_BYTES + 1), "exceeds the limit"),
    ("sym data wrong length", _mutated("info", _set_in("C", "data", b"\x00" * 8)), "sym data has 8 bytes"),
    ("sym order mismatch", _mutated("info", _set_in("S", "sym", D - 2)), "sym data has"),
    (
        "sym as dense",
        _mutated("info", _set("S", {"dtype": "<f8", "shape": [1], "data": b"\x00" * 8})),
        "exactly",
    ),
    ("S not positive definite", _mutated("info", _asym), "S must be positive definite"),
    ("d odd", _mutated("info", _set("c", {"dtype": "<f8", "shape": [5], "data": bytes(40)})), "must be even"),
    (
        "d vs limits",
        make_info(np.random.default_rng(0), m=M + 1).encode(),
        "state dimension 12, the scenario",
    ),
    (
        "entity index out of range",
        _mutated(
            "meas",
            _set("indices", {"dtype": "<i8", "shape": [3], "data": np.array([0, 1, M + N], "<i8").tobytes()}),
        ),
        r"entity index 5 out of range \[0, 5\)",
    ),
    (
        "duplicate entity",
        _mutated(
            "meas",
            _set("indices", {"dtype": "<i8", "shape": [3], "data": np.array([0, 1, 1], "<i8").tobytes()}),
        ),
        "duplicate entity indices",
    ),
    (
        "negative entity",
        _mutated(
            "meas",
            _set("indices", {"dtype": "<i8", "shape": [3], "data": np.array([0, -1, 1], "<i8").tobytes()}),
        ),
        "entity index out of range",
    ),
    ("bad state", _mutated("world_status", _set("state", "exploded")), "state='exploded' is not one of"),
    ("detail value list", _mutated("world_status", _set("detail", {"a": [1]})), "must be a float, got list"),
    ("detail not map", _mutated("world_status", _set("detail", [])), "detail: expected a map"),
    ("bad mode", _mutated("start", _set("mode", "turbo")), "mode='turbo' is not one of"),
    (
        "start herder out of range",
        _mutated("start", _set("herders", [0, 5])),
        r"start\.herders: 5 out of range",
    ),
    ("start duplicate herders", _mutated("start", _set("herders", [0, 0])), "duplicate entries"),
    ("start no herders", _mutated("start", _set("herders", [])), "at least one"),
    ("nees negative", _mutated("herder_status", _set("nees", -1.0)), "nees=-1.0 must be >= 0"),
    (
        "nees NaN",
        _mutated("herder_status", _set("nees", math.nan)),
        r"herder_status\.nees: nan is not finite",
    ),
    (
        "missed_rounds negative",
        _mutated("herder_status", _set("missed_rounds", -1)),
        "missed_rounds: -1 out of range",
    ),
    ("neighbours not ints", _mutated("herder_status", _set("neighbours", ["a", 1])), "entry 0 is str"),
    ("lam misaligned", _mutated("herder_status", _set("neighbours", [0])), "must be aligned"),
    (
        "neighbour out of range",
        _mutated("herder_status", _set("neighbours", [0, 9])),
        "neighbours: 9 out of range",
    ),
    (
        "nested garbage",
        _mutated("tick", _set("x", {"dtype": {"a": [b"\x00"]}, "shape": [[]], "data": b""})),
        r"tick\.x: dtype must be",
    ),
    ("nested garbage shape", _mutated("tick", _set_in("x", "shape", [[1], {"a": 1}])), "invalid dimension"),
    (
        "ext type",
        msgpack.packb({"v": 1, "type": "stop", "run": RUN, "reason": msgpack.ExtType(5, b"xx")}),
        r"stop\.reason: expected a string, got ExtType",
    ),
    ("non-str map key", b"\x81\x01\x02", "not valid msgpack"),
    ("duplicate map key", b"\x82\xa1v\x01\xa1v\x01", "duplicate key"),
    ("invalid utf-8", b"\x81\xa1v\xa2\xff\xfe", "not valid msgpack"),
    ("toml too long", _mutated("scenario", _set("toml", "x" * 1_000_001)), "more than 1000000"),
]


@pytest.mark.parametrize(
    ("payload", "match"), [(p, m) for _, p, m in MALFORMED], ids=[n for n, _, _ in MALFORMED]
)
def test_malformed_raises_decode_error(payload: bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        decode(payload, run=RUN, limits=LIMITS)


def test_malformed_table_is_large() -> None:
    assert len(MALFORMED) >= 15


def test_expect_mismatch() -> None:
    payload = Stop(RUN, "x").encode()
    with pytest.raises(DecodeError, match="expected a 'info' message, got 'stop'"):
        decode(payload, run=RUN, expect=InfoPair)


def test_payload_not_bytes() -> None:
    with pytest.raises(DecodeError, match="payload must be bytes, got str"):
        decode("hello", run=RUN)  # type: ignore[call-overload]


def test_bytearray_and_memoryview_accepted() -> None:
    payload = Stop(RUN, "x").encode()
    assert decode(bytearray(payload), run=RUN) == Stop(RUN, "x")
    assert decode(memoryview(payload), run=RUN) == Stop(RUN, "x")


def test_invalid_run_argument_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="run id"):
        decode(Stop(RUN, "x").encode(), run="a/b")


@pytest.mark.parametrize(
    ("factory", "exc", "match"),
    [
        (lambda: Command(RUN, 0, 0, np.array([1.0, 2.0, 3.0])), ValueError, r"udot must have shape \(2,\)"),
        (lambda: Command(RUN, -1, 0, np.array([1.0, 2.0])), ValueError, "k=-1 out of range"),
        (
            lambda: Command(RUN, 0, 0, np.zeros(2), plan=np.zeros(4)),
            ValueError,
            r"plan must have shape \(n, 2\)",
        ),
        (
            lambda: Command(RUN, 0, 0, np.zeros(2), plan=np.zeros((40_001, 2))),
            ValueError,
            "plan shape .* is too large",
        ),
        (lambda: Command(RUN, 0, True, np.array([1.0, 2.0])), TypeError, "herder must be an int"),
        (lambda: Command(RUN, 0, 0, np.array(["a", "b"])), TypeError, "real numeric"),
        (lambda: Command("bad run", 0, 0, np.array([1.0, 2.0])), ConfigError, "run id"),
        (
            lambda: Measurement(RUN, 0, 0, np.array([0, 1]), np.zeros((3, 2)), 1.0),
            ValueError,
            r"z must have shape \(2, 2\)",
        ),
        (lambda: Measurement(RUN, 0, 0, np.array([0.5]), np.zeros((1, 2)), 1.0), TypeError, "integer array"),
        (lambda: Stop(RUN, 3), TypeError, "reason must be a str"),  # type: ignore[arg-type]
        (lambda: WorldStatus(RUN, 0, 0.0, "running", {"x": True}), TypeError, "must be a float, got bool"),
        (lambda: WorldStatus(RUN, 0, 0.0, "running", {"x": math.inf}), ValueError, "not finite"),
        (
            lambda: Tick(
                RUN, 0, -1.0, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2))
            ),
            ValueError,
            "t=-1.0 must be >= 0",
        ),
        (
            lambda: Tick(RUN, 0, 0.0, np.zeros((2, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((2, 2))),
            ValueError,
            r"x_ref must have shape \(2, 2\)",
        ),
    ],
)
def test_constructor_validation(factory: Callable[[], object], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        factory()


def test_info_pair_rejects_asymmetric_and_indefinite() -> None:
    rng = np.random.default_rng(6)
    good = make_info(rng)
    asym = np.array(good.C)
    asym[0, 1] += 1.0
    with pytest.raises(ValueError, match="C is not symmetric"):
        InfoPair(RUN, 0, 0, 0, good.position, good.c, asym, good.s, good.S)
    with pytest.raises(ValueError, match="S must be positive definite"):
        InfoPair(RUN, 0, 0, 0, good.position, good.c, good.C, good.s, -np.eye(D))
    with pytest.raises(ValueError, match="semi-definite"):
        InfoPair(RUN, 0, 0, 0, good.position, good.c, -np.eye(D), good.s, good.S)
    # a rounding-level asymmetry is mirrored from the upper triangle, not rejected
    tiny = np.array(good.C)
    tiny[1, 0] += 1e-14
    assert InfoPair(RUN, 0, 0, 0, good.position, good.c, tiny, good.s, good.S).C[1, 0] == good.C[0, 1]


def test_limits_validation() -> None:
    assert Limits(5, 5).d == 20 and Limits(50, 5).d == 110 and Limits(2, 3).entities == 5
    with pytest.raises(ConfigError, match=r"Limits\.evaders"):
        Limits(0, 1)
    with pytest.raises(ConfigError, match=r"Limits\.herders"):
        Limits(1, True)


# -------------------------------------------------------------------------------------------------
# fuzz: nothing but DecodeError ever escapes
# -------------------------------------------------------------------------------------------------
def _decode_or_reject(payload: bytes) -> None:
    try:
        decode(payload, run=RUN, limits=LIMITS)
    except DecodeError:
        pass


def test_fuzz_random_bytes() -> None:
    rng = np.random.default_rng(7)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        _decode_or_reject(rng.integers(0, 256, size=n, dtype=np.uint8).tobytes())
    # random bytes behind a valid map header and a fixstr, to get deeper into the parser
    for _ in range(2000):
        n = int(rng.integers(0, 100))
        _decode_or_reject(b"\x84\xa1v\x01" + rng.integers(0, 256, size=n, dtype=np.uint8).tobytes())


def test_fuzz_mutated_valid_messages() -> None:
    rng = np.random.default_rng(8)
    valid = [m.encode() for m in all_messages(rng)]
    accepted = 0
    for trial in range(6000):
        buf = bytearray(valid[trial % len(valid)])
        op = trial % 4
        if op == 0:  # flip bits
            for _ in range(int(rng.integers(1, 4))):
                buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
        elif op == 1:  # truncate
            del buf[int(rng.integers(len(buf))) :]
        elif op == 2:  # insert random bytes
            at = int(rng.integers(len(buf)))
            buf[at:at] = rng.integers(0, 256, size=int(rng.integers(1, 8)), dtype=np.uint8).tobytes()
        else:  # overwrite a byte
            buf[int(rng.integers(len(buf)))] = int(rng.integers(256))
        try:
            decode(bytes(buf), run=RUN, limits=LIMITS)
            accepted += 1
        except DecodeError:
            pass
    assert accepted < 6000  # the mutations did reach the validator


GARBAGE_VALUES: list[object] = [
    None, True, -1, 0, 2**63, 1.5, math.nan, -math.inf, "", "x" * 2000, b"\x00", [], [1, "a"], {},
    {"a": {"b": []}},
    {"dtype": "<f8", "shape": [2], "data": b""}, {"dtype": "<f8", "sym": -1, "data": b""},
    {"dtype": "<i8", "shape": [2, 2], "data": bytes(32)}, msgpack.ExtType(1, b"z"),
]  # fmt: skip


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(sorted(MESSAGE_TYPES)),
    replace=st.lists(st.tuples(st.integers(0, 20), st.sampled_from(GARBAGE_VALUES)), min_size=1, max_size=3),
    drop=st.booleans(),
)
def test_fuzz_structural_mutations(kind: str, replace: list[tuple[int, object]], drop: bool) -> None:
    wire = _valid_wire(kind)
    names = sorted(wire)
    for which, value in replace:
        name = names[which % len(names)]
        if drop:
            wire.pop(name, None)
        else:
            wire[name] = value
    _decode_or_reject(bytes(msgpack.packb(wire)))


def test_error_messages_name_the_field() -> None:
    payload = _mutated("herder_status", _set("trace_P", -1.0))
    with pytest.raises(DecodeError, match=re.escape("herder_status: trace_P=-1.0 must be >= 0")):
        decode(payload, run=RUN)


def test_command_covers_its_step_and_its_plan() -> None:
    plan = np.arange(18.0).reshape(9, 2)
    c = Command(RUN, k=40, herder=1, udot=np.array([0.1, 0.2]), plan=plan)
    back = decode(c.encode(), run=RUN, expect=Command, limits=Limits(evaders=M, herders=N))
    assert back == c and back.steps == 10
    assert np.array_equal(back.plan, plan) and not back.plan.flags.writeable
    assert Command(RUN, k=0, herder=0, udot=np.zeros(2)).steps == 1
