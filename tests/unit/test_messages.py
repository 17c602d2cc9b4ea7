"""Wire schemas: round trips, the golden v1 payloads, SCHEMA.md, and decode() rejecting every defect with
DecodeError and its reason."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import pickle
import re
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cic_swarm.core.errors import REASON_MEANINGS
from cic_swarm.core.kalman import InfoPair
from cic_swarm.errors import ConfigError, DecodeError
from cic_swarm.transport import messages as msgs
from cic_swarm.transport.messages import (
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    REJECT_REASONS,
    Command,
    HerderStatus,
    Info,
    Limits,
    Measurement,
    Message,
    Roster,
    ScenarioDoc,
    Start,
    Stop,
    SubInfo,
    Tick,
    WorldStatus,
    decode,
    schema_markdown,
    to_jsonable,
)

RUN = "test-run"
M, N = 3, 2
D = 2 * (M + N)
LIMITS = Limits(M, N)
SCHEMA_MD = Path(msgs.__file__).with_name("SCHEMA.md")
GOLDEN = Path(__file__).resolve().parents[1] / "data" / "wire_v1"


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


def make_pair(rng: np.random.Generator, d: int) -> InfoPair:
    h = rng.normal(size=(4, d))
    return InfoPair(c=rng.normal(size=d), C=h.T @ h, s=rng.normal(size=d), S=_spd(rng, d))


def make_info(rng: np.random.Generator, m: int = M, n: int = N) -> Info:
    pair = make_pair(rng, 2 * (m + n))
    return Info(RUN, round=2, herder=n - 1, k=20, position=rng.normal(size=2), pair=pair)


def make_subinfo(rng: np.random.Generator) -> SubInfo:
    """A sub-state pair on entities 1 (an evader) and M + 1 (a herder): dimension 4, not D."""
    return SubInfo(
        RUN, round=2, herder=0, to=1, k=20, position=rng.normal(size=2), ids=np.array([1, M + 1]),
        pair=make_pair(rng, 4),
    )  # fmt: skip


def make_status(rng: np.random.Generator, **fields: Any) -> HerderStatus:
    defaults: dict[str, Any] = dict(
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
        host="node-a",
    )
    return HerderStatus(RUN, **(defaults | fields))


def all_messages(rng: np.random.Generator) -> list[Message]:
    return [
        make_tick(rng),
        Measurement(RUN, k=10, herder=1, indices=np.array([0, 2, 4]), z=rng.normal(size=(3, 2)), R=0.07),
        Measurement(RUN, k=10, herder=0, indices=np.zeros(0, dtype=np.int64), z=np.zeros((0, 2)), R=0.07),
        make_info(rng),
        make_subinfo(rng),
        Command(RUN, k=3, herder=0, udot=np.array([0.1, -0.2]), plan=rng.normal(size=(9, 2))),
        Command(RUN, k=3, herder=1, udot=np.array([0.1, -0.2])),
        make_status(rng),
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
        Roster(RUN, k=120, live=[1, 0]),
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
    assert dataclasses.replace(back) == msg  # the constructor accepts what decoding made
    json.dumps(to_jsonable(msg))  # echo-able


def test_every_type_is_covered() -> None:
    covered = {type(m) for m in all_messages(np.random.default_rng(0))}
    assert covered == set(MESSAGE_TYPES.values())
    assert {cls.TYPE for cls in MESSAGE_TYPES.values()} == set(MESSAGE_TYPES)


def test_equality_compares_every_field() -> None:
    rng = np.random.default_rng(1)
    info = make_info(rng)
    assert info == decode(info.encode(), run=RUN)
    assert info != make_info(rng)
    assert info != Info("other-run", info.round, info.herder, info.k, info.position, info.pair)
    assert info != dataclasses.replace(info, k=info.k + 1)
    assert Stop(RUN, "x") != "x" and Stop(RUN, "x") != Stop(RUN, "y")
    assert make_status(rng, nees=None) != make_status(rng, nees=1.0)


# -------------------------------------------------------------------------------------------------
# Info carries a core InfoPair, decoded without validating twice
# -------------------------------------------------------------------------------------------------
def test_info_pair_is_the_core_info_pair() -> None:
    rng = np.random.default_rng(2)
    info = make_info(rng)
    back = decode(info.encode(), run=RUN, expect=Info, limits=LIMITS)
    for msg in (info, back):
        assert type(msg.pair) is InfoPair
        assert msg.d == msg.pair.dim == D
        for a in (msg.position, msg.pair.c, msg.pair.C, msg.pair.s, msg.pair.S):
            assert a.dtype == np.float64 and not a.flags.writeable
        np.testing.assert_array_equal(msg.pair.C, msg.pair.C.T)
        np.testing.assert_array_equal(msg.pair.S, msg.pair.S.T)
    np.testing.assert_array_equal(back.pair.S, info.pair.S)


def test_info_keeps_a_pair_of_frozen_arrays_and_freezes_any_other() -> None:
    pair = make_pair(np.random.default_rng(3), D)  # the core pair keeps the caller's writable arrays
    info = Info(RUN, 0, 0, 0, np.zeros(2), pair)
    assert info.pair is not pair and not info.pair.S.flags.writeable
    np.testing.assert_array_equal(info.pair.S, pair.S)
    again = Info(RUN, 1, 0, 0, np.zeros(2), info.pair)  # already checked, frozen: kept as it is
    assert again.pair is info.pair


def test_info_decoding_does_not_validate_the_pair_twice(monkeypatch: pytest.MonkeyPatch) -> None:
    payload = make_info(np.random.default_rng(4)).encode()

    def refuse(self: InfoPair) -> None:
        raise AssertionError("InfoPair.__post_init__ ran while decoding")

    monkeypatch.setattr(InfoPair, "__post_init__", refuse)
    back = decode(payload, run=RUN, expect=Info, limits=LIMITS)
    assert type(back.pair) is InfoPair


def test_info_pair_trusted_skips_checks() -> None:
    c, S = np.zeros(4), np.eye(4)
    pair = InfoPair.trusted(c, S, c, S)
    assert pair.c is c and pair.S is S and pair.dim == 4
    with pytest.raises(ValueError, match=r"InfoPair\.C must have shape"):
        InfoPair(c, np.eye(3), c, S)  # the checked constructor still checks


def test_to_jsonable_is_flat_and_expands_symmetric_matrices() -> None:
    info = make_info(np.random.default_rng(5))
    j = to_jsonable(info)
    assert list(j) == ["v", "type", "run", "round", "herder", "k", "position", "c", "C", "s", "S"]
    assert j["v"] == 1 and j["type"] == "info" and j["run"] == RUN
    assert np.array_equal(np.array(j["C"]), info.pair.C)
    assert len(j["S"]) == D and len(j["S"][0]) == D
    status = to_jsonable(make_status(np.random.default_rng(5)))
    assert status["neighbours"] == [1, 0] and status["nees"] == 3.7


def test_info_wire_size_upper_triangle() -> None:
    # 50 evaders x 5 herders: d = 110; upper triangles keep the pair near 2 * 110*111/2 * 8 bytes.
    info = make_info(np.random.default_rng(6), m=50, n=5)
    assert info.d == 110
    size = len(info.encode())
    assert 2 * 110 * 111 // 2 * 8 < size < 2 * 110 * 111 // 2 * 8 + 4096


def test_large_symmetric_matrix_is_mirrored_without_the_cached_map() -> None:
    d = 2 * 300  # above the order whose gather map is cached
    info = Info(RUN, 0, 0, 0, np.zeros(2), InfoPair(np.zeros(d), np.eye(d), np.zeros(d), 2 * np.eye(d)))
    back = decode(info.encode(), run=RUN, expect=Info)
    assert back == info and not back.pair.S.flags.writeable


def test_constructor_copies_and_freezes_inputs() -> None:
    x = np.zeros((M, 2))
    tick = Tick(RUN, 0, 0.0, x, np.zeros((N, 2)), np.zeros((M, 2)), np.zeros((M, 2)))
    x[0, 0] = 5.0
    assert tick.x[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        tick.x[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        tick.k = 3  # type: ignore[misc]


# -------------------------------------------------------------------------------------------------
# property tests
# -------------------------------------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
small = st.floats(-1e6, 1e6, allow_nan=False, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(1, 6), n=st.integers(1, 4), data=st.data())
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
        assert getattr(tick, name).tobytes() == getattr(back, name).tobytes()  # bit-exact, including -0.0


@settings(max_examples=40, deadline=None)
@given(m=st.integers(1, 5), n=st.integers(1, 3), data=st.data())
def test_property_info_round_trip(m: int, n: int, data: st.DataObject) -> None:
    d = 2 * (m + n)
    h = data.draw(hnp.arrays(np.float64, (3, d), elements=small))
    a = data.draw(hnp.arrays(np.float64, (d, d), elements=st.floats(-10, 10, width=64)))
    c = data.draw(hnp.arrays(np.float64, (d,), elements=small))
    s = data.draw(hnp.arrays(np.float64, (d,), elements=small))
    pair = InfoPair(c, h.T @ h, s, a @ a.T + np.eye(d))
    info = Info(RUN, data.draw(st.integers(0, 10**6)), n - 1, 0, np.zeros(2), pair)
    back = decode(info.encode(), run=RUN, expect=Info, limits=Limits(m, n))
    assert back == info and back.encode() == info.encode()


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(1, 6), n=st.integers(1, 4), data=st.data())
def test_property_every_sized_message_round_trips(m: int, n: int, data: st.DataObject) -> None:
    def arr(*shape: int) -> np.ndarray[Any, Any]:
        return data.draw(hnp.arrays(np.float64, shape, elements=finite))

    herder = data.draw(st.integers(0, n - 1))
    seen = data.draw(st.lists(st.integers(0, m + n - 1), unique=True, max_size=m + n))
    fused = data.draw(st.lists(st.integers(0, n - 1), unique=True, max_size=n))
    detail = data.draw(
        st.dictionaries(st.text(max_size=64), st.none() | finite | st.text(max_size=50), max_size=8)
    )
    plan = data.draw(st.integers(0, 12))
    sent: list[Message] = [
        Measurement(
            RUN, 1, herder, np.array(seen, dtype=np.int64), arr(len(seen), 2), data.draw(st.floats(1e-9, 1e3))
        ),
        Command(RUN, data.draw(st.integers(0, 2**53 - 1)), herder, arr(2), arr(plan, 2)),
        HerderStatus(
            RUN,
            k=5,
            herder=herder,
            x_hat=arr(m, 2),
            u_hat=arr(n, 2),
            trace_P=0.5,
            lam=arr(len(fused)),
            neighbours=fused,
            gap=-1.0,
            solve_ms=0.1,
            rejected=3,
            nees=data.draw(st.none() | st.floats(0, 1e9)),
            host=data.draw(st.text(max_size=30)),
        ),
        WorldStatus(RUN, 9, 0.09, data.draw(st.sampled_from(msgs.WORLD_STATES)), detail),  # type: ignore[arg-type]
        Start(RUN, data.draw(st.from_regex(msgs.MODE_PATTERN, fullmatch=True)), 0.5, fused or [0]),
    ]
    for msg in sent:
        payload = msg.encode()
        back = decode(payload, run=RUN, expect=type(msg), limits=Limits(m, n))
        assert back == msg and back.encode() == payload
        json.dumps(to_jsonable(back))


# -------------------------------------------------------------------------------------------------
# golden payloads of wire format v1 (written by the encoder before the declarative rewrite)
# -------------------------------------------------------------------------------------------------
def _golden_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("wire_v1_generate", GOLDEN / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GOLDEN_CASES: dict[str, Message] = _golden_module().cases()


def test_golden_files_are_the_cases() -> None:
    assert {p.stem for p in GOLDEN.glob("*.msgpack")} == set(GOLDEN_CASES)
    assert {type(m) for m in GOLDEN_CASES.values()} == set(MESSAGE_TYPES.values())


@pytest.mark.parametrize("name", sorted(GOLDEN_CASES))
def test_golden_v1_payload(name: str) -> None:
    payload = (GOLDEN / f"{name}.msgpack").read_bytes()
    expected = GOLDEN_CASES[name]
    back = decode(payload, run=_golden_module().RUN, expect=type(expected))
    assert back == expected
    assert back.encode() == payload  # re-encodes to the identical bytes
    assert expected.encode() == payload  # and the constructor's message encodes to them too


# -------------------------------------------------------------------------------------------------
# the documented layout, written by hand as a foreign client would, and SCHEMA.md
# -------------------------------------------------------------------------------------------------
def test_hand_written_payload_decodes() -> None:
    n = D
    spd = _spd(np.random.default_rng(7), n)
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
    info = decode(msgpack.packb(body), run=RUN, expect=Info, limits=LIMITS)
    np.testing.assert_array_equal(info.pair.S, np.triu(spd) + np.triu(spd, 1).T)
    np.testing.assert_array_equal(info.pair.c, np.arange(n))
    wire = msgpack.unpackb(info.encode())  # and our encoder writes exactly that layout
    assert list(wire) == list(body) and wire["S"]["sym"] == n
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


def test_schema_md_is_generated_from_the_declarations() -> None:
    text = SCHEMA_MD.read_text(encoding="utf-8")
    assert text == schema_markdown(), "SCHEMA.md is stale: python -m cic_swarm.transport.messages"
    for name, cls in MESSAGE_TYPES.items():
        table = text.split(f"### `{name}` ({cls.__name__})")[1].split("###")[0]
        for leaf in cls.LEAVES:
            assert f"| `{leaf.key}` |" in table
    for reason in REJECT_REASONS:
        assert f"| `{reason}` |" in text
    assert "<!-- generated: limits -->\n| what | rule |" in text and "4 MiB" in text


def test_schema_markdown_rewrites_only_its_blocks() -> None:
    doc = "# prose\n<!-- generated: messages -->\nstale\n<!-- end generated -->\nmore prose\n"
    doc += "<!-- generated: limits -->\n<!-- end generated -->\n<!-- generated: reasons -->\n<!-- end generated -->\n"
    out = schema_markdown(doc)
    assert out.startswith("# prose\n<!-- generated: messages -->\n### `tick` (Tick)") and "stale" not in out
    assert "more prose\n" in out and schema_markdown(out) == out
    with pytest.raises(ValueError, match="each generated block"):
        schema_markdown("# no blocks\n")
    with pytest.raises(ValueError, match="each generated block"):
        schema_markdown(doc + "<!-- generated: nonsense -->\n<!-- end generated -->\n")


def test_write_schema_rewrites_a_stale_file(tmp_path: Path) -> None:
    stale = tmp_path / "SCHEMA.md"
    stale.write_text(SCHEMA_MD.read_text(encoding="utf-8").replace("| `k` | int |", "| `k` | str |"), "utf-8")
    assert msgs.write_schema(stale) is True
    assert stale.read_text(encoding="utf-8") == SCHEMA_MD.read_text(encoding="utf-8")
    assert msgs.write_schema(stale) is False  # up to date: left alone


def test_docstrings_list_the_declared_fields() -> None:
    assert Tick.__doc__ is not None and "Fields\n    ------\n    k\n" in Tick.__doc__
    assert "the information pair" in (Info.__doc__ or "")


def test_a_field_without_a_spec_is_refused() -> None:
    with pytest.raises(TypeError, match=r"fields \['oops'\] have no field spec"):

        class Broken(msgs._Message):
            TYPE: ClassVar[str] = "broken"
            k: int = msgs.uint("a step")
            oops: int = 0


# -------------------------------------------------------------------------------------------------
# malformed inputs: every one a DecodeError with its reason
# -------------------------------------------------------------------------------------------------
def _valid_wire(kind: str) -> dict[str, Any]:
    by_type: dict[str, Message] = {}
    for m in all_messages(np.random.default_rng(8)):
        by_type.setdefault(m.TYPE, m)  # the first (non-empty) example of each type
    out: dict[str, Any] = msgpack.unpackb(by_type[kind].encode())
    return out


def _mutated(kind: str, mutate: Callable[[dict[str, Any]], None]) -> bytes:
    wire = _valid_wire(kind)
    mutate(wire)
    return bytes(msgpack.packb(wire))


def _set(field: str, value: object) -> Callable[[dict[str, Any]], None]:
    return lambda w: w.__setitem__(field, value)


def _set_in(field: str, key: str, value: object) -> Callable[[dict[str, Any]], None]:
    return lambda w: w[field].__setitem__(key, value)


def _delete(field: str) -> Callable[[dict[str, Any]], None]:
    return lambda w: w.__delitem__(field)


def _array(field: str, values: object, dtype: str = "<f8") -> Callable[[dict[str, Any]], None]:
    a = np.asarray(values, dtype=dtype)
    return _set(field, {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()})


def _sym(field: str, a: np.ndarray[Any, Any]) -> Callable[[dict[str, Any]], None]:
    n = a.shape[0]
    return _set(field, {"dtype": "<f8", "sym": n, "data": a[np.triu_indices(n)].astype("<f8").tobytes()})


def _nan_in(field: str, value: float) -> Callable[[dict[str, Any]], None]:
    def f(w: dict[str, Any]) -> None:
        a = np.frombuffer(w[field]["data"], "<f8").copy()
        a[0] = value
        w[field]["data"] = a.tobytes()

    return f


GOOD_CMD = Command(RUN, 1, 0, np.zeros(2)).encode()
MALFORMED: list[tuple[str, bytes, str, str]] = [
    # payload
    ("garbage bytes", b"\xc1\xc1\xc1\xc1", "not valid msgpack", "payload"),
    ("truncated", GOOD_CMD[:-3], "not valid msgpack", "payload"),
    ("trailing bytes", GOOD_CMD + b"\x00", "not valid msgpack", "payload"),
    ("empty", b"", "empty payload", "payload"),
    ("not a map", msgpack.packb([1, 2, 3]), "not a msgpack map", "payload"),
    ("a bare int", msgpack.packb(1), "not a msgpack map", "payload"),
    ("oversize", b"\x00" * (MAX_PAYLOAD_BYTES + 1), "exceeds the limit", "payload"),
    ("non-str map key", b"\x81\x01\x02", "not valid msgpack", "payload"),
    ("duplicate map key", b"\x82\xa1v\x01\xa1v\x01", "duplicate key", "payload"),
    ("invalid utf-8", b"\x81\xa1v\xa2\xff\xfe", "not valid msgpack", "payload"),
    # version, type, run
    ("no version", _mutated("cmd", _delete("v")), "missing or non-integer version", "version"),
    ("wrong version", _mutated("cmd", _set("v", 2)), "unsupported schema version v=2", "version"),
    ("bool version", _mutated("cmd", _set("v", True)), "non-integer version", "version"),
    ("unknown type", _mutated("cmd", _set("type", "teleport")), "unknown message type 'teleport'", "type"),
    ("type not str", _mutated("cmd", _set("type", 7)), "unknown message type 7", "type"),
    ("no type", _mutated("cmd", _delete("type")), "unknown message type None", "type"),
    ("wrong run", _mutated("cmd", _set("run", "other")), "run id mismatch: message is for run 'other'", "run"),
    ("no run", _mutated("cmd", _delete("run")), "run id mismatch", "run"),
    # fields: presence and types
    ("missing field", _mutated("cmd", _delete("udot")), r"cmd\.udot: missing field", "field"),
    ("unknown field", _mutated("cmd", _set("extra", 1)), r"cmd: unknown field\(s\) \['extra'\]", "field"),
    ("unknown str and bin keys", msgpack.packb({"v": 1, "type": "stop", "run": RUN, "reason": "", b"a": 1, "b": 2}), r"""stop: unknown field\(s\) \['b', "b'a'"\]""", "field"),
    ("a bin key for a field", msgpack.packb({"v": 1, "type": "stop", "run": RUN, b"reason": ""}), r"stop\.reason: missing field", "field"),
    ("int field is str", _mutated("cmd", _set("k", "7")), r"cmd\.k: expected an int, got str", "field"),
    ("int field is float", _mutated("cmd", _set("k", 7.0)), r"cmd\.k: expected an int, got float", "field"),
    ("int field is bool", _mutated("cmd", _set("herder", False)), r"cmd\.herder: expected an int, got bool", "field"),
    ("negative k", _mutated("cmd", _set("k", -1)), r"cmd\.k: -1 out of range \[0, 9007199254740992\)", "field"),
    ("huge k", _mutated("cmd", _set("k", 2**60)), r"cmd\.k: .* out of range", "field"),
    ("negative round", _mutated("info", _set("round", -3)), r"info\.round: -3 out of range", "field"),
    ("herder id past any", _mutated("cmd", _set("herder", 10**4)), r"cmd\.herder: 10000 out of range", "field"),
    ("NaN scalar", _mutated("meas", _set("R", math.nan)), r"meas\.R: nan is not finite", "field"),
    ("non-positive R", _mutated("meas", _set("R", 0.0)), r"meas\.R: 0.0 must be > 0", "field"),
    ("str for a float", _mutated("meas", _set("R", "1")), r"meas\.R: expected a float, got str", "field"),
    ("nil for a float", _mutated("meas", _set("R", None)), r"meas\.R: expected a float, got NoneType", "field"),
    ("nees negative", _mutated("herder_status", _set("nees", -1.0)), r"nees: -1.0 must be >= 0", "field"),
    ("nees NaN", _mutated("herder_status", _set("nees", math.nan)), r"herder_status\.nees: nan is not finite", "field"),
    ("missed_rounds negative", _mutated("herder_status", _set("missed_rounds", -1)), "missed_rounds: -1 out of range", "field"),
    ("trace_P negative", _mutated("herder_status", _set("trace_P", -1.0)), r"herder_status\.trace_P: -1.0 must be >= 0", "field"),
    ("ext type", msgpack.packb({"v": 1, "type": "stop", "run": RUN, "reason": msgpack.ExtType(5, b"xx")}), r"stop\.reason: expected a str, got ExtType", "field"),
    ("toml too long", _mutated("scenario", _set("toml", "x" * 1_000_001)), r"scenario\.toml: 1000001 characters, more than 1000000", "field"),
    ("reason too long", _mutated("stop", _set("reason", "x" * 1025)), "more than 1024", "field"),
    ("bad state", _mutated("world_status", _set("state", "exploded")), r"state: 'exploded' is not one of", "field"),
    ("bad mode", _mutated("start", _set("mode", "Turbo!")), r"start\.mode: 'Turbo!' does not match", "field"),
    ("mode too long", _mutated("start", _set("mode", "a" * 33)), "does not match", "field"),
    ("detail value list", _mutated("world_status", _set("detail", {"a": [1]})), r"detail: \['a'\]: expected a float, got list", "field"),
    ("detail not map", _mutated("world_status", _set("detail", [])), r"world_status\.detail: expected a map", "field"),
    ("detail key too long", _mutated("world_status", _set("detail", {"k" * 65: 1.0})), "65 characters, more than 64", "field"),
    ("detail too many", _mutated("world_status", _set("detail", {str(i): i for i in range(65)})), "65 entries", "field"),
    ("neighbours not ints", _mutated("herder_status", _set("neighbours", ["a", 1])), "entry 0 = 'a' is not an id", "field"),
    ("neighbours not a list", _mutated("herder_status", _set("neighbours", 3)), "expected an array of ints, got int", "field"),
    ("start duplicate herders", _mutated("start", _set("herders", [0, 0])), "duplicate entries", "field"),
    ("start no herders", _mutated("start", _set("herders", [])), "has 0 entries, must have 1", "field"),
    # fields: arrays
    ("wrong dtype", _mutated("cmd", _set_in("udot", "dtype", "<f4")), r"cmd\.udot: dtype must be '<f8'", "field"),
    ("big-endian dtype", _mutated("cmd", _set_in("udot", "dtype", ">f8")), r"udot: dtype must be '<f8'", "field"),
    ("int dtype for floats", _mutated("tick", _set_in("x", "dtype", "<i8")), r"tick\.x: dtype must be '<f8'", "field"),
    ("float dtype for indices", _mutated("meas", _set_in("indices", "dtype", "<f8")), "indices: dtype must be '<i8'", "field"),
    ("wrong length", _mutated("cmd", _set_in("udot", "shape", [3])), r"udot: data has 16 bytes, shape \[3\] needs 24", "field"),
    ("wrong shape", _mutated("cmd", _array("udot", [1.0, 2.0, 3.0])), r"udot: must have shape \(2,\), got \(3,\)", "field"),
    ("wrong ndim", _mutated("cmd", _set_in("udot", "shape", [1, 2])), "udot: shape must be a list of 1 ints", "field"),
    ("wrong fixed dim", _mutated("tick", _set_in("x", "shape", [2, 3])), r"tick\.x: must have shape \(M, 2\), got \(2, 3\)", "field"),
    ("negative dim", _mutated("cmd", _set_in("udot", "shape", [-2])), "invalid dimension -2", "field"),
    ("data not bin", _mutated("cmd", _set_in("udot", "data", "abc")), "array data must be msgpack bin, got str", "field"),
    ("array not a map", _mutated("cmd", _set("udot", [0.0, 1.0])), "expected an array map", "field"),
    ("array map extra key", _mutated("cmd", _set_in("udot", "order", "F")), "exactly the keys", "field"),
    ("NaN", _mutated("cmd", _nan_in("udot", math.nan)), r"cmd\.udot: has a non-finite value at flat index 0", "field"),
    ("NaN in a plan", _mutated("cmd", _nan_in("plan", math.nan)), "plan: has a non-finite value", "field"),
    ("inf in a plan", _mutated("cmd", _nan_in("plan", math.inf)), "plan: has a non-finite value", "field"),
    ("inf", _mutated("tick", _nan_in("u", -math.inf)), "u: has a non-finite value", "field"),
    ("plan of 1 dim", _mutated("cmd", _set_in("plan", "shape", [18])), "plan: shape must be a list of 2", "field"),
    ("plan rows of 3", _mutated("cmd", _set_in("plan", "shape", [6, 3])), r"plan: must have shape \(h, 2\), got \(6, 3\)", "field"),
    ("no plan", _mutated("cmd", _delete("plan")), r"cmd\.plan: missing field", "field"),
    ("duplicate entity", _mutated("meas", _array("indices", [0, 1, 1], "<i8")), "indices: has duplicate values", "field"),
    ("negative entity", _mutated("meas", _array("indices", [0, -1, 1], "<i8")), "has a value out of range", "field"),
    ("nested garbage", _mutated("tick", _set("x", {"dtype": {"a": [b"\x00"]}, "shape": [[]], "data": b""})), r"tick\.x: dtype must be", "field"),
    ("nested garbage shape", _mutated("tick", _set_in("x", "shape", [[1], {"a": 1}])), "invalid dimension", "field"),
    # fields: sizes that disagree within one message
    ("x_ref rows", _mutated("tick", _array("x_ref", np.zeros((1, 2)))), r"tick\.x_ref: shape \(M, 2\) has M = 1, but x has M = 3", "field"),
    ("z rows", _mutated("meas", _array("z", np.zeros((2, 2)))), r"meas\.z: shape \(n, 2\) has n = 2, but indices has n = 3", "field"),
    ("lam misaligned", _mutated("herder_status", _set("neighbours", [0])), r"neighbours: shape \(n,\) has n = 1, but lam has n = 2", "field"),
    ("s shorter than c", _mutated("info", _array("s", np.zeros(D - 2))), rf"info\.s: shape \(D,\) has D = {D - 2}, but c has D = {D}", "field"),
    ("C of another order", _mutated("info", _sym("C", np.eye(D + 2))), rf"info\.C: shape \(D, D\) has D = {D + 2}, but c has D = {D}", "field"),
    ("d odd", _mutated("info", _array("c", np.zeros(5))), "D = 2M . 2N must be even and >= 4", "field"),
    ("d too small", _mutated("info", _array("c", np.zeros(2))), "must be even and >= 4", "field"),
    # fields: symmetric matrices
    ("sym data wrong length", _mutated("info", _set_in("C", "data", b"\x00" * 8)), "sym data has 8 bytes", "field"),
    ("sym order mismatch", _mutated("info", _set_in("S", "sym", D - 2)), "sym data has", "field"),
    ("sym order invalid", _mutated("info", _set_in("S", "sym", -1)), "sym must be a matrix order", "field"),
    ("sym as dense", _mutated("info", _set("S", {"dtype": "<f8", "shape": [1], "data": b"\x00" * 8})), "exactly the keys", "field"),
    ("S not positive definite", _mutated("info", _sym("S", -np.eye(D))), r"info\.S: must be positive definite", "field"),
    ("S singular", _mutated("info", _sym("S", np.diag([1.0] * (D - 1) + [0.0]))), "S: must be positive definite", "field"),
    ("C not PSD", _mutated("info", _sym("C", -np.eye(D))), r"info\.C: must be positive semi-definite", "field"),
    ("NaN in S", _mutated("info", _nan_in("S", math.nan)), r"info\.S: has a non-finite value at packed index 0", "field"),
    ("inf in C", _mutated("info", _nan_in("C", math.inf)), r"info\.C: has a non-finite value", "field"),
    # limits: a message that does not fit the scenario
    ("herder id vs N", _mutated("cmd", _set("herder", N)), r"cmd\.herder: 2 out of range \[0, 2\) \(N herders\)", "limits"),
    ("info herder vs N", _mutated("info", _set("herder", N)), r"info\.herder: 2 out of range \[0, 2\)", "limits"),
    ("status herder vs N", _mutated("herder_status", _set("herder", 5)), r"herder_status\.herder: 5 out of range", "limits"),
    ("tick M", make_tick(np.random.default_rng(0), m=M + 1).encode(), rf"tick\.x: shape \(M, 2\) has M = {M + 1}, but the scenario has {M} \(M evaders\)", "limits"),
    ("tick N", make_tick(np.random.default_rng(0), n=N + 1).encode(), rf"tick\.u: shape \(N, 2\) has N = {N + 1}, but the scenario has {N}", "limits"),
    ("status x_hat vs M", _mutated("herder_status", _array("x_hat", np.zeros((1, 2)))), r"x_hat: shape \(M, 2\) has M = 1, but the scenario", "limits"),
    ("d vs limits", make_info(np.random.default_rng(0), m=M + 1).encode(), rf"info\.c: shape \(D,\) has D = {D + 2}, but the scenario has {D}", "limits"),
    ("entity index vs M+N", _mutated("meas", _array("indices", [0, 1, M + N], "<i8")), r"indices: 5 out of range \[0, 5\) \(M \+ N entities\)", "limits"),
    ("neighbour vs N", _mutated("herder_status", _set("neighbours", [0, 9])), r"neighbours: 9 out of range \[0, 2\)", "limits"),
    ("start herder vs N", _mutated("start", _set("herders", [0, 5])), r"start\.herders: 5 out of range", "limits"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("payload", "match", "reason"), [(p, m, r) for _, p, m, r in MALFORMED], ids=[n for n, *_ in MALFORMED]
)
def test_malformed_raises_decode_error(payload: bytes, match: str, reason: str) -> None:
    with pytest.raises(DecodeError, match=match) as info:
        decode(payload, run=RUN, limits=LIMITS)
    assert info.value.reason == reason


def test_every_reason_is_tested_and_documented() -> None:
    # identity and implausible are the receiver's (tests/unit/test_authority.py), not decode's
    assert {r for *_, r in MALFORMED} == set(REJECT_REASONS) - {"identity", "implausible"}
    assert REJECT_REASONS == (
        "payload",
        "version",
        "type",
        "run",
        "field",
        "limits",
        "identity",
        "implausible",
    )
    assert set(REASON_MEANINGS) == set(REJECT_REASONS)


def test_limits_are_checked_only_when_given() -> None:
    for name, payload, _, reason in MALFORMED:
        if reason == "limits":
            decode(payload, run=RUN)  # consistent within itself: accepted without limits
            with pytest.raises(DecodeError) as info:
                decode(payload, run=RUN, limits=LIMITS)
            assert info.value.reason == "limits", name


def test_expect_mismatch() -> None:
    with pytest.raises(DecodeError, match="expected a 'info' message, got 'stop'") as info:
        decode(Stop(RUN, "x").encode(), run=RUN, expect=Info)
    assert info.value.reason == "type"


def test_payload_not_bytes() -> None:
    with pytest.raises(DecodeError, match="payload must be bytes, got str") as info:
        decode("hello", run=RUN)  # type: ignore[call-overload]
    assert info.value.reason == "payload"


def test_bytearray_and_memoryview_accepted() -> None:
    payload = Stop(RUN, "x").encode()
    assert decode(bytearray(payload), run=RUN) == Stop(RUN, "x")
    assert decode(memoryview(payload), run=RUN) == Stop(RUN, "x")


def test_invalid_run_argument_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="run id"):
        decode(Stop(RUN, "x").encode(), run="a/b")


def test_decode_error_reason() -> None:
    assert DecodeError("x").reason == "field"
    err = DecodeError("too big", "limits")
    assert err.reason == "limits" and str(err) == "too big" and isinstance(err, ValueError)
    back = pickle.loads(pickle.dumps(err))
    assert back.reason == "limits" and str(back) == "too big"
    with pytest.raises(ValueError, match="reason must be one of"):
        DecodeError("x", "nonsense")  # type: ignore[arg-type]


# -------------------------------------------------------------------------------------------------
# constructors
# -------------------------------------------------------------------------------------------------
def _with(pair: InfoPair, **arrays: Any) -> InfoPair:
    parts = {"c": pair.c, "C": pair.C, "s": pair.s, "S": pair.S} | arrays
    return InfoPair.trusted(**parts)


GOOD_PAIR = make_pair(np.random.default_rng(9), D)
CONSTRUCTOR_ERRORS: list[tuple[Callable[[], object], type[Exception], str]] = [
    (lambda: Command(RUN, 0, 0, np.array([1.0, 2.0, 3.0])), ValueError, r"cmd\.udot: must have shape \(2,\), got \(3,\)"),
    (lambda: Command(RUN, -1, 0, np.array([1.0, 2.0])), ValueError, r"cmd\.k: -1 out of range"),
    (lambda: Command(RUN, 0, 0, np.zeros(2), plan=np.zeros(4)), ValueError, r"cmd\.plan: must have shape \(h, 2\)"),
    (lambda: Command(RUN, 0, 0, np.zeros(2), plan=np.zeros((40_001, 2))), ValueError, r"plan: shape \(h, 2\) has h = 40001, more than 40000"),
    (lambda: Command(RUN, 0, True, np.array([1.0, 2.0])), TypeError, r"cmd\.herder: expected an int, got bool"),
    (lambda: Command(RUN, 0, 0, np.array(["a", "b"])), TypeError, "expected a real numeric array, got dtype <U1"),
    (lambda: Command(RUN, 0, 0, np.array([1.0, math.nan])), ValueError, "udot: has a non-finite value at flat index 1"),
    (lambda: Command("bad run", 0, 0, np.array([1.0, 2.0])), ConfigError, "run id"),
    (lambda: Measurement(RUN, 0, 0, np.array([0, 1]), np.zeros((3, 2)), 1.0), ValueError, r"meas\.z: shape \(n, 2\) has n = 3, but indices has n = 2"),
    (lambda: Measurement(RUN, 0, 0, np.array([0.5]), np.zeros((1, 2)), 1.0), TypeError, "expected an integer array"),
    (lambda: Measurement(RUN, 0, 0, np.array([[0]]), np.zeros((1, 2)), 1.0), ValueError, r"indices: must have shape \(n,\)"),
    (lambda: Measurement(RUN, 0, 0, np.array([3, 3]), np.zeros((2, 2)), 1.0), ValueError, "duplicate values"),
    (lambda: Measurement(RUN, 0, 0, np.array([0]), np.zeros((1, 2)), -1), ValueError, r"meas\.R: -1.0 must be > 0"),
    (lambda: Stop(RUN, 3), TypeError, r"stop\.reason: expected a str, got int"),  # type: ignore[arg-type]
    (lambda: WorldStatus(RUN, 0, 0.0, "running", {"x": True}), TypeError, r"detail: \['x'\]: expected a float, got bool"),
    (lambda: WorldStatus(RUN, 0, 0.0, "running", {"x": math.inf}), ValueError, "inf is not finite"),
    (lambda: WorldStatus(RUN, 0, 0.0, "running", {3: 1.0}), TypeError, "expected a str, got int"),  # type: ignore[dict-item]
    (lambda: WorldStatus(RUN, 0, 0.0, "sleeping"), ValueError, r"world_status\.state: 'sleeping' is not one of"),  # type: ignore[arg-type]
    (lambda: Tick(RUN, 0, -1.0, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2))), ValueError, r"tick\.t: -1.0 must be >= 0"),
    (lambda: Tick(RUN, 0, 0.0, np.zeros((2, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((2, 2))), ValueError, r"tick\.x_ref: shape \(M, 2\) has M = 1, but x has M = 2"),
    (lambda: Start(RUN, "Lockstep", 0.0, [0]), ValueError, r"start\.mode: 'Lockstep' does not match"),
    (lambda: Start(RUN, "lockstep", 0.0, []), ValueError, r"start\.herders: has 0 entries, must have 1"),
    (lambda: Start(RUN, "lockstep", 0.0, "01"), TypeError, "expected an array of ints, got str"),  # type: ignore[arg-type]
    (lambda: make_status(np.random.default_rng(0), lam=np.zeros(3)), ValueError, r"neighbours: shape \(n,\) has n = 2, but lam has n = 3"),
    (lambda: make_status(np.random.default_rng(0), nees=-0.5), ValueError, r"herder_status\.nees: -0.5 must be >= 0"),
    (lambda: Info(RUN, 0, 0, 0, np.zeros(2), {"c": 1}), TypeError, r"info\.pair: expected InfoPair, got dict"),  # type: ignore[arg-type]
    (lambda: Info(RUN, 0, 0, 0, np.zeros(3), GOOD_PAIR), ValueError, r"info\.position: must have shape \(2,\)"),
    (lambda: Info(RUN, 0, 0, 0, np.zeros(2), _with(GOOD_PAIR, s=np.zeros(D - 2))), ValueError, rf"info\.pair: s shape \(D,\) has D = {D - 2}, but c has D = {D}"),
    (lambda: Info(RUN, 0, 0, 0, np.zeros(2), _with(GOOD_PAIR, C=np.eye(D + 2))), ValueError, r"info\.pair: C shape \(D, D\)"),
    (lambda: Info(RUN, 0, 0, 0, np.zeros(2), _with(GOOD_PAIR, c=np.zeros(5), s=np.zeros(5))), ValueError, "must be even and >= 4"),
    (lambda: Info(RUN, 0, 0, 0, np.zeros(2), _with(GOOD_PAIR, S=np.full((D, D), math.nan))), ValueError, r"info\.pair: S has a non-finite value"),
]  # fmt: skip


@pytest.mark.parametrize(("factory", "exc", "match"), CONSTRUCTOR_ERRORS)
def test_constructor_validation(factory: Callable[[], object], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        factory()


def test_info_rejects_asymmetric_and_indefinite() -> None:
    good = make_info(np.random.default_rng(10))
    asym = np.array(good.pair.C)
    asym[0, 1] += 1.0
    with pytest.raises(ValueError, match=r"info\.pair: C is not symmetric"):
        Info(RUN, 0, 0, 0, good.position, _with(good.pair, C=asym))
    with pytest.raises(ValueError, match="S must be positive definite"):
        Info(RUN, 0, 0, 0, good.position, _with(good.pair, S=-np.eye(D)))
    with pytest.raises(ValueError, match="C must be positive semi-definite"):
        Info(RUN, 0, 0, 0, good.position, _with(good.pair, C=-np.eye(D)))
    # a rounding-level asymmetry is mirrored from the upper triangle, not rejected
    tiny = np.array(good.pair.C)
    tiny[1, 0] += 1e-14
    assert Info(RUN, 0, 0, 0, good.position, _with(good.pair, C=tiny)).pair.C[1, 0] == good.pair.C[0, 1]


def test_start_mode_is_any_short_name() -> None:
    for mode in ("lockstep", "realtime", "a", "fast_forward2", "x" * 32):
        assert decode(Start(RUN, mode, 0.0, [0]).encode(), run=RUN, expect=Start).mode == mode
    for mode in ("", "2fast", "Realtime", "real-time", "x" * 33, "é"):
        with pytest.raises(ValueError, match="does not match"):
            Start(RUN, mode, 0.0, [0])


def test_constructor_accepts_numpy_scalars_and_ints_for_floats() -> None:
    msg = Command(RUN, np.int64(3), np.int32(1), [1, 2])  # type: ignore[arg-type]
    assert type(msg.k) is int and msg.k == 3 and msg.udot.dtype == np.float64
    status = make_status(
        np.random.default_rng(0), trace_P=np.float32(2.5), neighbours=np.array([1, 0]), rejected=np.uint8(4)
    )
    assert type(status.trace_P) is float and status.neighbours == (1, 0) and type(status.rejected) is int


def test_limits_validation() -> None:
    assert Limits(5, 5).d == 20 and Limits(50, 5).d == 110 and Limits(2, 3).entities == 5
    with pytest.raises(ConfigError, match=r"Limits\.evaders"):
        Limits(0, 1)
    with pytest.raises(ConfigError, match=r"Limits\.herders"):
        Limits(1, True)


# -------------------------------------------------------------------------------------------------
# fuzz: nothing but DecodeError ever escapes, always with a known reason
# -------------------------------------------------------------------------------------------------
def _decode_or_reject(payload: bytes) -> bool:
    try:
        decode(payload, run=RUN, limits=LIMITS)
    except DecodeError as exc:
        assert exc.reason in REJECT_REASONS
        return False
    return True


def test_fuzz_random_bytes() -> None:
    rng = np.random.default_rng(11)
    for _ in range(3000):
        _decode_or_reject(rng.integers(0, 256, size=int(rng.integers(0, 200)), dtype=np.uint8).tobytes())
    # random bytes behind a valid map header and a fixstr, to get deeper into the parser
    for _ in range(2000):
        tail = rng.integers(0, 256, size=int(rng.integers(0, 100)), dtype=np.uint8).tobytes()
        _decode_or_reject(b"\x84\xa1v\x01" + tail)


def test_fuzz_mutated_valid_messages() -> None:
    rng = np.random.default_rng(12)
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
        accepted += _decode_or_reject(bytes(buf))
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


def test_error_messages_name_the_type_and_field() -> None:
    payload = _mutated("herder_status", _set("gap", "big"))
    with pytest.raises(DecodeError, match=re.escape("herder_status.gap: expected a float, got str")):
        decode(payload, run=RUN)


def test_command_covers_its_step_and_its_plan() -> None:
    plan = np.arange(18.0).reshape(9, 2)
    c = Command(RUN, k=40, herder=1, udot=np.array([0.1, 0.2]), plan=plan)
    back = decode(c.encode(), run=RUN, expect=Command, limits=Limits(evaders=M, herders=N))
    assert back == c and back.steps == 10
    assert np.array_equal(back.plan, plan) and not back.plan.flags.writeable
    short = Command(RUN, k=0, herder=0, udot=np.zeros(2))
    assert short.steps == 1 and short.plan.shape == (0, 2) and not short.plan.flags.writeable


@pytest.mark.parametrize("index", range(len(all_messages(np.random.default_rng(0)))))
def test_a_trusted_message_equals_the_checked_one_and_encodes_the_same(index: int) -> None:
    """``trusted`` skips the checks (the hot paths of the world and the agents), nothing else."""
    msg = all_messages(np.random.default_rng(0))[index]
    values = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    fast = type(msg).trusted(**values)
    assert fast == msg
    assert fast.encode() == msg.encode()
    assert decode(fast.encode(), run=msg.run) == msg


def test_trusted_fills_defaults_and_rejects_unknown_or_missing_fields() -> None:
    cmd = Command.trusted(run="r", k=3, herder=1, udot=np.zeros(2))
    assert cmd.plan.shape == (0, 2) and cmd.steps == 1
    with pytest.raises(TypeError, match="missing field 'herder'"):
        Command.trusted(run="r", k=3, udot=np.zeros(2))
    with pytest.raises(TypeError, match="unknown fields"):
        Command.trusted(run="r", k=3, herder=1, udot=np.zeros(2), speed=1.0)


# -------------------------------------------------------------------------------------------------
# SubInfo: the sub-state pair of local estimation (its dimension is the shared one, with the ids)
# -------------------------------------------------------------------------------------------------
def test_subinfo_round_trips_with_its_ids_and_a_dimension_below_d() -> None:
    msg = make_subinfo(np.random.default_rng(3))
    back = decode(msg.encode(), run=RUN, expect=SubInfo, limits=LIMITS)
    assert back == msg and back.ids.tolist() == [1, M + 1] and back.pair.dim == 4 < LIMITS.d
    assert back.encode() == msg.encode()
    np.testing.assert_array_equal(back.pair.S, msg.pair.S)


@pytest.mark.parametrize(
    ("ids", "d", "match"),
    [
        ([M + 1, 1], 4, r"subinfo\.ids: must be ascending, got \[4, 1\]"),
        ([1], 4, r"subinfo\.pair: dimension e = 4 must be twice the number of ids n = 1"),
    ],
)
def test_subinfo_rejects_ids_that_do_not_fit_its_pair(ids: list[int], d: int, match: str) -> None:
    rng = np.random.default_rng(4)
    good = make_subinfo(rng)
    with pytest.raises(ValueError, match=match):
        SubInfo(RUN, 2, 0, 1, 20, np.zeros(2), np.array(ids), make_pair(rng, d))
    wire = msgpack.unpackb(good.encode())
    wire["ids"] = msgpack.unpackb(SubInfo.trusted(**{**vars(good), "ids": np.array(ids)}).encode())["ids"]
    wire |= {k: v for k, v in msgpack.unpackb(Info(RUN, 0, 0, 0, np.zeros(2), make_pair(rng, d)).encode()).items()
             if k in ("c", "C", "s", "S")}  # fmt: skip
    with pytest.raises(DecodeError, match=match) as err:
        decode(bytes(msgpack.packb(wire)), run=RUN, expect=SubInfo, limits=LIMITS)
    assert err.value.reason == "field"


def test_subinfo_entity_ids_are_checked_against_the_scenario() -> None:
    msg = make_subinfo(np.random.default_rng(5))
    with pytest.raises(DecodeError, match=r"subinfo\.ids") as err:
        decode(msg.encode(), run=RUN, expect=SubInfo, limits=Limits(evaders=M - 1, herders=N))
    assert err.value.reason == "limits"


# -------------------------------------------------------------------------------------------------
# the compiled fast path of decoding agrees with the generic reader
# -------------------------------------------------------------------------------------------------
HOT = ("tick", "meas", "info", "cmd", "herder_status")
"""The messages of every round: each has a compiled fast path (their decoding is a round's largest cost)."""


def _fast_agrees(wire: dict[str, Any], limits: Limits | None) -> bool:
    """Whether the fast path took ``wire``; it must never take a map the generic reader rejects, and what
    it takes must be exactly what the generic reader makes (values, their types, frozen arrays)."""
    cls = MESSAGE_TYPES[wire["type"]]
    assert cls._FAST is not None
    try:
        generic = cls._from_wire(wire, limits)
    except DecodeError:
        generic = None
    fast = cls._FAST(wire, limits)
    if fast is None:
        return False
    assert generic is not None, f"the fast path took a map the generic reader rejects: {wire!r:.300}"
    assert fast == generic
    for a, b in zip(cls._GET(fast), cls._GET(generic), strict=True):
        assert type(a) is type(b)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and not a.flags.writeable
    return True


def test_the_round_messages_have_a_fast_path_and_subinfo_keeps_its_own_checks() -> None:
    assert all(MESSAGE_TYPES[kind]._FAST is not None for kind in HOT)
    assert SubInfo._FAST is None  # its ids-ascending and e = 2n checks live in its own _from_wire

    class LateTick(Tick):
        pass

    class OtherSubInfo(SubInfo):
        pass

    wire = msgpack.unpackb(make_tick(np.random.default_rng(1)).encode())
    assert type(LateTick._FAST(wire, LIMITS)) is LateTick  # a subclass reads into its own class
    assert OtherSubInfo._FAST is None  # and keeps its base's own checks


FAST_EXAMPLES = [j for j, m in enumerate(all_messages(np.random.default_rng(0))) if type(m)._FAST is not None]


@pytest.mark.parametrize("index", FAST_EXAMPLES)
def test_the_fast_path_takes_every_valid_message(index: int) -> None:
    msg = all_messages(np.random.default_rng(0))[index]
    wire = msgpack.unpackb(msg.encode())
    for limits in (LIMITS, None):
        assert _fast_agrees(wire, limits)
        assert decode(msg.encode(), run=RUN, limits=limits) == msg
    if msg.TYPE in ("tick", "info", "herder_status"):  # sized by the scenario: other limits, both reject
        assert not _fast_agrees(wire, Limits(M + 1, N))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(1, 6), n=st.integers(1, 4), seed=st.integers(0, 2**32 - 1))
def test_the_fast_path_takes_sized_messages_of_every_scenario(m: int, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for msg in (make_tick(rng, m, n), make_info(rng, m, n)):
        wire = msgpack.unpackb(msg.encode())
        assert _fast_agrees(wire, Limits(m, n)) and _fast_agrees(wire, None)


BROKEN_LEAVES: list[object] = [
    *GARBAGE_VALUES, 2**53, 0.0, -0.0, 1e308, math.inf, 7, [0, 0], [0, 10_000], [True], list(range(40)),
    {"dtype": "<f8", "shape": [2], "data": bytes(16)}, {"dtype": "<f8", "shape": [3], "data": bytes(24)},
    {"dtype": "<f8", "shape": [M, 2], "data": bytes(16 * M)}, {"dtype": "<f8", "shape": [D], "data": bytes(8 * D)},
    {"dtype": "<f8", "shape": [D + 2], "data": bytes(8 * D + 16)}, {"dtype": "<i8", "shape": [2], "data": bytes(16)},
    {"dtype": "<f8", "sym": D, "data": bytes(4 * D * (D + 1))}, {"dtype": "<f8", "sym": 2, "data": bytes(24)},
    {"dtype": "<f8", "sym": D, "data": np.eye(D)[np.triu_indices(D)].tobytes()},
    {"dtype": "<f8", "sym": D, "data": (-np.eye(D))[np.triu_indices(D)].tobytes()},
    {"dtype": "<f8", "shape": [2], "data": np.array([1.0, math.nan]).tobytes()},
    {"dtype": "<f8", "shape": [2], "data": bytes(16), "x": 1}, {"dtype": ">f8", "shape": [2], "data": bytes(16)},
    {"dtype": "<f8", "shape": [2.0], "data": bytes(16)}, {"dtype": "<f8", "shape": [-2], "data": b""},
]  # fmt: skip
"""Leaf values that are wrong somewhere — a type, a range, a size or symbol, finiteness, definiteness — and
some that are right somewhere (the identity as S, [0, 0] as a position)."""


LIMIT_CHOICES: list[Limits | None] = [LIMITS, None, Limits(M, N + 1)]


@pytest.mark.parametrize("kind", (*HOT, "roster", "stop"))
def test_the_fast_path_never_takes_a_broken_leaf(kind: str) -> None:
    """Every leaf of the message replaced by every one of :data:`BROKEN_LEAVES`, under each limits."""
    names = sorted(set(_valid_wire(kind)) - {"v", "type", "run"})
    for name in names:
        for value in BROKEN_LEAVES:
            for limits in LIMIT_CHOICES:
                wire = _valid_wire(kind)
                wire[name] = value
                _fast_agrees(wire, limits)


def _dense(a: object, dtype: str = "<f8") -> dict[str, Any]:
    return {"dtype": dtype, "shape": list(np.shape(a)), "data": np.asarray(a, dtype).tobytes()}


def _triangle(a: np.ndarray[Any, Any]) -> dict[str, Any]:
    return {"dtype": "<f8", "sym": a.shape[0], "data": a[np.triu_indices(a.shape[0])].tobytes()}


def _broken_maps() -> list[dict[str, Any]]:
    """Maps each broken in one way the single-leaf replacements cannot reach (the other leaves agree)."""
    indefinite, negative = np.eye(D), np.zeros((D, D))
    indefinite[0, 0], negative[1, 1] = -1.0, -1e-3
    cases: list[tuple[str, dict[str, Any]]] = [
        ("info", {"S": _triangle(indefinite)}),
        ("info", {"S": _triangle(np.zeros((D, D)))}),
        ("info", {"C": _triangle(negative)}),
        ("info", {"c": _dense(np.zeros(D + 2)), "C": _triangle(np.zeros((D + 2, D + 2)))}),  # D ≠ D
        ("info", {"herder": N}),
        ("meas", {"indices": _dense([1, 1], "<i8"), "z": _dense(np.zeros((2, 2)))}),
        ("meas", {"indices": _dense([0, M + N], "<i8"), "z": _dense(np.zeros((2, 2)))}),
        ("meas", {"indices": _dense([-1, 0], "<i8"), "z": _dense(np.zeros((2, 2)))}),
        ("meas", {"indices": _dense([0, 1], "<i8"), "z": _dense(np.zeros((3, 2)))}),
        ("herder_status", {"neighbours": [0, 0], "lam": _dense([0.5, 0.5])}),
        ("herder_status", {"neighbours": [0, N], "lam": _dense([0.5, 0.5])}),
        ("herder_status", {"neighbours": [0, 1], "lam": _dense([1.0])}),
        ("herder_status", {"nees": -1.0}),
        ("tick", {"x": _dense(np.zeros((M + 1, 2))), "x_ref": _dense(np.zeros((M + 1, 2)))}),
        ("tick", {"t": -1.0}),
        ("cmd", {"herder": N}),
        ("roster", {"live": [1, 1]}),
    ]
    out = []
    for kind, leaves in cases:
        wire = _valid_wire(kind)
        wire.update(leaves)
        out.append(wire)
    return out


@pytest.mark.parametrize("index", range(len(_broken_maps())))
def test_the_fast_path_never_takes_a_broken_map(index: int) -> None:
    wire = _broken_maps()[index]
    with pytest.raises(DecodeError):  # broken indeed
        MESSAGE_TYPES[wire["type"]]._from_wire(wire, LIMITS)
    for limits in LIMIT_CHOICES:
        _fast_agrees(wire, limits)
    assert MESSAGE_TYPES[wire["type"]]._FAST(wire, LIMITS) is None


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from((*HOT, "roster", "stop")),
    replace=st.lists(st.tuples(st.integers(0, 20), st.sampled_from(BROKEN_LEAVES)), max_size=2),
    nan_at=st.none() | st.integers(0, 200),
    limits=st.sampled_from(LIMIT_CHOICES),
)
def test_the_fast_path_agrees_on_combined_breakage(
    kind: str, replace: list[tuple[int, object]], nan_at: int | None, limits: Limits | None
) -> None:
    wire = _valid_wire(kind)
    names = sorted(set(wire) - {"v", "type", "run"})
    for which, value in replace:
        wire[names[which % len(names)]] = value
    arrays = [k for k in names if isinstance(wire[k], dict) and wire[k].get("dtype") == "<f8"]
    if nan_at is not None and arrays:  # a non-finite value somewhere in one of the float arrays
        leaf = wire[arrays[nan_at % len(arrays)]]
        if isinstance(leaf.get("data"), bytes) and len(leaf["data"]) >= 8 and len(leaf["data"]) % 8 == 0:
            a = np.frombuffer(leaf["data"], "<f8").copy()
            a[nan_at % a.size] = (math.nan, math.inf, -math.inf)[nan_at % 3]
            leaf["data"] = a.tobytes()
    _fast_agrees(wire, limits)


def test_the_fast_path_leaves_unusual_valid_maps_to_the_generic_reader() -> None:
    wire = msgpack.unpackb(make_status(np.random.default_rng(3), nees=None).encode())
    assert _fast_agrees(wire, LIMITS)  # nil where the rule allows it
    wire["gap"] = 2  # an int for a float: valid, converted by the generic reader only
    assert not _fast_agrees(wire, LIMITS)
    assert decode(msgpack.packb(wire), run=RUN, limits=LIMITS).gap == 2.0
