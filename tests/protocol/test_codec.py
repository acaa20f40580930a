"""The msgpack and JSON codec: round trips, every rejection path, and fuzzing."""

from __future__ import annotations

import json
import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaplabel.errors import MocapLabelError, ProtocolError
from mocaplabel.protocol import (
    MAX_DATAGRAM_BYTES,
    MAX_MESSAGE_BYTES,
    MAX_POINTS_PER_FRAME,
    MESSAGE_TYPES,
    TYPE_NAMES,
    Close,
    Closed,
    Describe,
    Description,
    Error,
    ErrorCode,
    Frame,
    GetStats,
    LabeledFrame,
    ListSessions,
    Open,
    Opened,
    Reset,
    Restarted,
    Sessions,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
    decode,
    decode_datagram,
    decode_json,
    encode,
    encode_json,
    messages_equal,
)
from tests.protocol import doc_examples
from tests.protocol.strategies import messages

SETTINGS = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def frame(**kw: Any) -> Frame:
    args: dict[str, Any] = {"session": "s", "seq": 5, "points": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]}
    args.update(kw)
    return Frame(**args)


def wire(msg: Any, **changes: Any) -> dict[str, Any]:
    """The msgpack map of ``msg`` with ``changes`` applied (a value of ``...`` removes the key)."""
    obj: dict[str, Any] = msgpack.unpackb(encode(msg), raw=False)
    for key, value in changes.items():
        if value is ...:
            del obj[key]
        else:
            obj[key] = value
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def rejects(data: bytes | str, code: ErrorCode, **kw: Any) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        if isinstance(data, str):
            decode_json(data, **kw)
        else:
            decode(data, **kw)
    assert info.value.code is code, info.value
    assert isinstance(info.value, MocapLabelError)
    assert info.value.message
    return info.value


# ----------------------------------------------------------------------------- round trips


def test_every_message_type_has_a_wire_name() -> None:
    assert set(TYPE_NAMES) == set(MESSAGE_TYPES)
    assert TYPE_NAMES[LabeledFrame] == "labeled_frame"
    assert TYPE_NAMES[GetStats] == "get_stats"
    assert len(set(TYPE_NAMES.values())) == len(MESSAGE_TYPES)


@SETTINGS
@given(messages)
def test_round_trip_msgpack(msg: Any) -> None:
    data = encode(msg)
    back = decode(data)
    assert messages_equal(back, msg)
    assert encode(back) == data


@SETTINGS
@given(messages)
def test_round_trip_json(msg: Any) -> None:
    text = encode_json(msg)
    json.loads(text)  # standard JSON: no NaN literals
    back = decode_json(text)
    assert messages_equal(back, msg)
    assert decode_json(text.encode("utf-8")) is not None


ONE_OF_EACH: list[Any] = [
    doc_examples.EXAMPLES["open"](),
    Open("s", 60.0, "lossless", "m", models=('{"subject": "a"}', "{}"), count=2, train_frames=9),
    Open("s", 60.0, models=("{}",), up="y"),
    ListSessions(id=7),
    Sessions(("a", "b"), ("open", "opening")),
    doc_examples.EXAMPLES["frame"](),
    frame(),
    Subscribe("s", "json"),
    Unsubscribe("s"),
    Describe("s"),
    Reset("s"),
    Close("s"),
    GetStats(),
    GetStats("s"),
    doc_examples.EXAMPLES["opened"](),
    Subscribed("s"),
    Description("s", 120.0, "realtime", doc_examples.SUBJECTS),
    Closed("s", "closed by the client"),
    doc_examples.EXAMPLES["labeled_frame"](),
    Stats("s", {"frames_in": 10, "latency_p99_ms": 2.5, "dropped_ws-1": 0}),
    Stats(None, {}),
    doc_examples.EXAMPLES["error"](),
    Error(ErrorCode.INTERNAL, "boom"),
    doc_examples.EXAMPLES["restarted"](),
    Restarted("s", "the labeling worker exited with code 1", restarts=2),
]


def test_one_of_each_covers_every_type() -> None:
    assert {type(m) for m in ONE_OF_EACH} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", ONE_OF_EACH, ids=lambda m: TYPE_NAMES[type(m)])
def test_round_trip_one_of_each(msg: Any) -> None:
    assert messages_equal(decode(encode(msg)), msg)
    assert messages_equal(decode_json(encode_json(msg)), msg)
    assert not messages_equal(decode(encode(msg)), Close("other"))


def test_arrays_travel_as_little_endian_bin() -> None:
    obj = wire(frame(track_ids=[7, -2]))
    assert obj["v"] == 1 and obj["type"] == "frame"
    assert obj["points"] == np.array([[1, 2, 3], [4, 5, 6]], "<f4").tobytes()
    assert obj["track_ids"] == np.array([7, -2], "<i4").tobytes()


def test_none_fields_are_omitted_and_accepted_as_nil() -> None:
    obj = wire(frame())
    assert "track_ids" not in obj
    assert decode(pack({**obj, "track_ids": None})).track_ids is None  # type: ignore[union-attr]
    assert "session" not in wire(GetStats())
    assert decode(pack({"v": 1, "type": "get_stats", "session": None})) == GetStats()


def test_optional_fields_take_their_defaults() -> None:
    msg = decode(pack({"v": 1, "type": "frame", "session": "s", "seq": 1, "points": b""}))
    assert isinstance(msg, Frame)
    assert (msg.source_frame, msg.source_time_us, msg.points.shape) == (-1, -1, (0, 3))
    sub = decode_json('{"v":1,"type":"subscribe","session":"s"}')
    assert sub == Subscribe("s", "msgpack")


def test_json_nan_is_null() -> None:
    msg = doc_examples.EXAMPLES["labeled_frame"]()
    text = encode_json(msg)
    assert "[null,null,null]" in text and "NaN" not in text
    stats = Stats(None, {"latency_p50_ms": float("nan"), "frames_in": 3})
    assert json.loads(encode_json(stats))["values"] == {"latency_p50_ms": None, "frames_in": 3}


def test_decoded_arrays_are_read_only() -> None:
    msg = decode(encode(frame()))
    assert isinstance(msg, Frame)
    assert not msg.points.flags.writeable
    with pytest.raises(ValueError):
        msg.points[0, 0] = 1


# ----------------------------------------------------------------------------- rejections


@pytest.mark.parametrize(
    "data",
    [b"\xc1", b"\xc1\x00\x00", b"not msgpack at all \xff\xfe", b"\x92\x01"],
    ids=["reserved-byte", "reserved-byte-tail", "garbage", "truncated-array"],
)
def test_not_msgpack(data: bytes) -> None:
    rejects(data, ErrorCode.BAD_MESSAGE)


def test_empty_and_non_bytes() -> None:
    rejects(b"", ErrorCode.BAD_MESSAGE)
    with pytest.raises(ProtocolError) as info:
        decode("a string")  # type: ignore[arg-type]
    assert info.value.code is ErrorCode.BAD_MESSAGE


def test_truncated_message() -> None:
    data = encode(frame())
    for cut in (1, 3, len(data) // 2, len(data) - 1):
        rejects(data[:cut], ErrorCode.BAD_MESSAGE)


def test_trailing_bytes() -> None:
    rejects(encode(frame()) + b"\x00", ErrorCode.BAD_MESSAGE)


@pytest.mark.parametrize("obj", [[1, 2], 3, "frame", None, b"bin"])
def test_not_a_map(obj: Any) -> None:
    rejects(pack(obj), ErrorCode.BAD_MESSAGE)


def test_unknown_type() -> None:
    rejects(pack(wire(frame(), type="teleport")), ErrorCode.BAD_MESSAGE)
    rejects('{"v":1,"type":"teleport","session":"s"}', ErrorCode.BAD_MESSAGE)


def test_missing_or_wrong_typed_type_and_version() -> None:
    rejects(pack(wire(frame(), type=...)), ErrorCode.BAD_FIELD)
    rejects(pack(wire(frame(), type=3)), ErrorCode.BAD_FIELD)
    rejects(pack(wire(frame(), v=...)), ErrorCode.BAD_FIELD)
    rejects(pack(wire(frame(), v="1")), ErrorCode.BAD_FIELD)
    rejects(pack(wire(frame(), v=True)), ErrorCode.BAD_FIELD)


@pytest.mark.parametrize("version", [0, 2, 99, -1])
def test_wrong_version(version: int) -> None:
    err = rejects(pack(wire(frame(), v=version)), ErrorCode.UNSUPPORTED_VERSION)
    assert str(version) in err.message
    rejects(encode_json(frame()).replace('"v":1', f'"v":{version}'), ErrorCode.UNSUPPORTED_VERSION)


def test_version_is_checked_before_type() -> None:
    rejects(pack({"v": 2, "type": "future_message"}), ErrorCode.UNSUPPORTED_VERSION)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("session", 3),
        ("session", b"s"),
        ("session", None),
        ("seq", "5"),
        ("seq", 5.0),
        ("seq", True),
        ("seq", -1),
        ("seq", 2**32),
        ("points", [[1.0, 2.0, 3.0]]),
        ("points", "abc"),
        ("points", b"\x00" * 13),
        ("source_frame", 1.5),
        ("source_frame", -2),
        ("source_time_us", "now"),
        ("track_ids", b"\x00" * 4),
        ("track_ids", b"\x00" * 7),
        ("track_ids", [1, 2]),
    ],
)
def test_wrong_field_type_or_value(field: str, value: Any) -> None:
    err = rejects(pack(wire(frame(), **{field: value})), ErrorCode.BAD_FIELD)
    assert field in err.message
    if field != "seq":
        assert err.seq == 5


def test_missing_and_extra_fields() -> None:
    err = rejects(pack(wire(frame(), points=...)), ErrorCode.BAD_FIELD)
    assert "points" in err.message and err.seq == 5
    err = rejects(pack(wire(frame(), colour="red")), ErrorCode.BAD_FIELD)
    assert "colour" in err.message
    rejects(pack({**wire(frame()), 7: 1}), ErrorCode.BAD_MESSAGE)  # non-string key
    rejects(pack({**wire(frame()), b"points": b""}), ErrorCode.BAD_FIELD)
    rejects('{"v":1,"type":"close","session":"s","extra":0}', ErrorCode.BAD_FIELD)


def test_duplicate_keys() -> None:
    data = encode(Subscribe("s"))
    # rewrite the map header to one more pair and append "session" again
    assert data[0] == 0x84
    dup = bytes([0x85]) + data[1:] + pack("session") + pack("t")
    rejects(dup, ErrorCode.BAD_FIELD)
    rejects('{"v":1,"type":"close","session":"s","session":"t"}', ErrorCode.BAD_FIELD)


def test_nested_wrong_types() -> None:
    msg = doc_examples.EXAMPLES["labeled_frame"]()
    obj = wire(msg)
    subject = dict(obj["subjects"][0])
    for key, value in [("flags", b"\x00"), ("positions", b"\x00" * 12), ("confidence", "x")]:
        rejects(pack({**obj, "subjects": [{**subject, key: value}]}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "subjects": [{**subject, "colour": 1}]}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "subjects": [subject, subject]}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "subjects": "alice"}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "subjects": [3]}), ErrorCode.BAD_FIELD)
    bad_conf = np.array([1.5, 0], "<f4").tobytes()
    rejects(pack({**obj, "subjects": [{**subject, "confidence": bad_conf}]}), ErrorCode.BAD_FIELD)
    opened = wire(doc_examples.EXAMPLES["opened"]())
    rejects(pack({**opened, "subjects": [{"name": "a", "markers": [1]}]}), ErrorCode.BAD_FIELD)
    rejects(pack({**opened, "subjects": [{"name": "a"}]}), ErrorCode.BAD_FIELD)


def test_error_and_stats_fields() -> None:
    rejects(pack({"v": 1, "type": "error", "code": 99, "message": "m"}), ErrorCode.BAD_FIELD)
    rejects(pack({"v": 1, "type": "error", "code": "BAD", "message": "m"}), ErrorCode.BAD_FIELD)
    rejects(pack({"v": 1, "type": "stats", "values": {"a": "x"}}), ErrorCode.BAD_FIELD)
    rejects(pack({"v": 1, "type": "stats", "values": {"A B": 1}}), ErrorCode.BAD_FIELD)
    rejects(pack({"v": 1, "type": "stats", "values": {"a": None}}), ErrorCode.BAD_FIELD)
    rejects(pack({"v": 1, "type": "stats", "values": [1]}), ErrorCode.BAD_FIELD)


def test_sessions_pairs_each_name_with_a_known_state() -> None:
    """Revision 6: ``sessions`` names every session with its state."""
    assert wire(Sessions(("a",), ("closing",)))["states"] == ["closing"]
    assert "names" in wire(Sessions((), ()))
    with pytest.raises(ProtocolError, match="2 names but 1 states"):
        Sessions(("a", "b"), ("open",))
    with pytest.raises(ProtocolError, match="state must be one of"):
        Sessions(("a",), ("running",))
    rejects(pack(wire(Sessions(("a",), ("open",)), names=["a b"])), ErrorCode.BAD_FIELD)


def test_up_axis_is_optional_y_or_z() -> None:
    """Revision 5: ``up`` of open is ``"y"`` or ``"z"``, absent unless set."""
    assert "up" not in wire(Open("s", 60.0, models=("{}",)))
    assert wire(Open("s", 60.0, models=("{}",), up="y"))["up"] == "y"
    back = decode_json('{"v":1,"type":"open","session":"s","rate":60,"models":["{}"],"up":"z"}')
    assert isinstance(back, Open) and back.up == "z"
    for bad in ("x", "Y", 1, True):
        rejects(pack(wire(Open("s", 60.0, models=("{}",)), up=bad)), ErrorCode.BAD_FIELD)
    with pytest.raises(ProtocolError, match="up must be one of"):
        Open("s", 60.0, models=("{}",), up="-z")


def test_events_opt_in_and_restarted_fields() -> None:
    """Revision 2: ``events`` is an optional boolean of open and subscribe, absent unless set;
    a restarted event names a seq range exactly when frames were affected."""
    assert "events" not in wire(Subscribe("s")) and "events" not in wire(
        Open("s", 60.0, models=("{}",))
    )
    assert wire(Subscribe("s", events=True))["events"] is True
    assert json.loads(encode_json(Subscribe("s", events=False)))["events"] is False
    back = decode_json('{"v":1,"type":"subscribe","session":"s","events":true}')
    assert isinstance(back, Subscribe) and back.events is True
    for bad in (1, 0, "true", [True]):
        rejects(pack(wire(Subscribe("s"), events=bad)), ErrorCode.BAD_FIELD)
        rejects(pack(wire(Open("s", 60.0, models=("{}",)), events=bad)), ErrorCode.BAD_FIELD)
    with pytest.raises(ProtocolError, match="boolean"):
        Subscribe("s", events=1)  # type: ignore[arg-type]
    ok = wire(Restarted("s", "why", 3, 9, relabeled=7))
    assert (ok["first_seq"], ok["last_seq"], ok["relabeled"], ok["lost"]) == (3, 9, 7, 0)
    assert "first_seq" not in wire(Restarted("s", "idle"))
    for changes in (
        {"first_seq": ...},  # a range needs both ends
        {"relabeled": 0},  # a range with no frame affected
        {"relabeled": -1},
        {"restarts": 0},
        {"last_seq": 2**32},
    ):
        rejects(
            pack(wire(Restarted("s", "why", 3, 9, relabeled=7), **changes)), ErrorCode.BAD_FIELD
        )
    rejects(pack(wire(Restarted("s", "idle"), lost=1)), ErrorCode.BAD_FIELD)  # frames, no range


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_nan_and_inf_points(bad: float) -> None:
    pts = np.array([[1, 2, 3], [4, bad, 6]], "<f4").tobytes()
    err = rejects(pack(wire(frame(), points=pts)), ErrorCode.BAD_POINTS)
    assert err.seq == 5
    lf = wire(doc_examples.EXAMPLES["labeled_frame"]())
    rejects(
        pack({**lf, "unlabeled": np.array([[0, bad, 0]], "<f4").tobytes()}), ErrorCode.BAD_POINTS
    )


def test_nan_and_inf_in_json() -> None:
    text = encode_json(frame())
    rejects(text.replace("1.0,2.0,3.0", "1.0,null,3.0"), ErrorCode.BAD_POINTS)
    rejects(text.replace("1.0,2.0,3.0", "1.0,1e400,3.0"), ErrorCode.BAD_POINTS)
    rejects(text.replace("1.0,2.0,3.0", "1.0,NaN,3.0"), ErrorCode.BAD_MESSAGE)
    rejects(text.replace("1.0,2.0,3.0", "1.0,Infinity,3.0"), ErrorCode.BAD_MESSAGE)
    rejects(text.replace("1.0,2.0,3.0", "1.0,1e39,3.0"), ErrorCode.BAD_POINTS)  # float32 overflow


def test_json_integers_beyond_the_float_range() -> None:
    big = "1" + "0" * 400
    text = encode_json(frame())
    rejects(text.replace("1.0,2.0,3.0", f"{big},2.0,3.0"), ErrorCode.BAD_POINTS)
    rejects(text.replace("1.0,2.0,3.0", f"-{big},2.0,3.0"), ErrorCode.BAD_POINTS)
    desc = encode_json(Description("s", 10.0, "realtime", ()))
    rejects(desc.replace('"rate":10.0', f'"rate":{big}'), ErrorCode.BAD_FIELD)
    lf = encode_json(doc_examples.EXAMPLES["labeled_frame"]())
    rejects(
        lf.replace('"confidence":[0.75,0.0]', f'"confidence":[{big},0.0]'), ErrorCode.BAD_POINTS
    )
    stats = encode_json(Stats(None, {"a": 1}))
    rejects(stats.replace('"a":1', f'"a":{big}'), ErrorCode.BAD_FIELD)


@pytest.mark.parametrize(
    "text",
    [
        '{"v":1,"type":"close","session":"a\\ud800"}',
        '{"v":1,"type":"stats","values":{"a\\ud800":1}}',
        '{"v":1,"type":"open","session":"s","rate":1,"models":["\\ud800"]}',
    ],
)
def test_json_lone_surrogates_are_bad_fields(text: str) -> None:
    rejects(text, ErrorCode.BAD_FIELD)


def test_free_text_with_lone_surrogates_is_replaced() -> None:
    err = decode_json('{"v":1,"type":"error","code":1,"message":"a\\ud800","session":"\\udfff"}')
    assert err == Error(ErrorCode.BAD_MESSAGE, "a?", None, "?")
    closed = Closed("s", "bye \udfff")
    assert closed.reason == "bye ?" and messages_equal(decode(encode(closed)), closed)


def test_json_wrong_types() -> None:
    text = encode_json(frame())
    rejects(text.replace('"seq":5', '"seq":5.0'), ErrorCode.BAD_FIELD)
    rejects(text.replace('"seq":5', '"seq":true'), ErrorCode.BAD_FIELD)
    rejects(text.replace('"seq":5', '"seq":"5"'), ErrorCode.BAD_FIELD)
    rejects(text.replace("[1.0,2.0,3.0]", "[1.0,2.0]"), ErrorCode.BAD_FIELD)
    rejects(text.replace("[1.0,2.0,3.0]", '["1",2.0,3.0]'), ErrorCode.BAD_FIELD)
    rejects(text.replace("[1.0,2.0,3.0]", "[true,2.0,3.0]"), ErrorCode.BAD_FIELD)
    rejects(text.replace("[1.0,2.0,3.0]", "7"), ErrorCode.BAD_FIELD)
    ids = encode_json(frame(track_ids=[1, 2]))
    rejects(ids.replace("[1,2]", "[1.5,2]"), ErrorCode.BAD_FIELD)
    rejects(ids.replace("[1,2]", "[1,4294967296]"), ErrorCode.BAD_FIELD)
    rejects(ids.replace("[1,2]", "[1,null]"), ErrorCode.BAD_FIELD)


@pytest.mark.parametrize(
    "text",
    ["", "{", "[1,2]", "null", '"frame"', "{'v': 1}", "{}x", "\ud800", "9" * 5000],
    ids=[
        "empty",
        "open-brace",
        "array",
        "null",
        "string",
        "single-quotes",
        "trailing",
        "lone-surrogate",
        "huge-int",
    ],
)
def test_not_json(text: str) -> None:
    rejects(text, ErrorCode.BAD_MESSAGE)


def test_json_nesting_bomb() -> None:
    rejects("[" * 100_000 + "]" * 100_000, ErrorCode.BAD_MESSAGE)
    with pytest.raises(ProtocolError) as info:
        decode_json(b"\xff\xfe{}")  # not UTF-8
    assert info.value.code is ErrorCode.BAD_MESSAGE


def test_msgpack_nesting_bomb() -> None:
    rejects(b"\x91" * 100_000 + b"\x01", ErrorCode.BAD_MESSAGE)


def test_msgpack_ext_types_are_rejected() -> None:
    rejects(b"\xd4\x01\x02", ErrorCode.BAD_MESSAGE)
    rejects(msgpack.packb({"v": msgpack.ExtType(1, b"x")}), ErrorCode.BAD_MESSAGE)


@pytest.mark.parametrize(
    "name",
    ["", "a b", "a/b", "a#", "x*", "a,b", "q?", "[a]", "{a}", "a\tb", "a\x00b", "é" * 33, "x" * 65],
)
def test_bad_names(name: str) -> None:
    rejects(pack(wire(frame(), session=name)), ErrorCode.BAD_FIELD)
    rejects(json.dumps({"v": 1, "type": "close", "session": name}), ErrorCode.BAD_FIELD)


def test_bad_labels() -> None:
    obj = wire(doc_examples.EXAMPLES["open"]())
    for labels in (
        ["alice"],
        ["alice:head:x", "alice:hand"],
        ["alice:head", "alice:head"],
        [":a", "b:"],
    ):
        rejects(pack({**obj, "labels": labels}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "labels": ["alice:head"]}), ErrorCode.BAD_FIELD)  # rows != labels
    rejects(pack({**obj, "models": ["{}"]}), ErrorCode.BAD_FIELD)  # both
    rejects(pack({k: v for k, v in obj.items() if k != "first_points"}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "mode": "fast"}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "units": "in"}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "rate": 0.0}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "rate": float("nan")}), ErrorCode.BAD_FIELD)
    rejects(pack({**obj, "count": 0}), ErrorCode.BAD_FIELD)
    inf_points = np.array([[0, 0, 0], [np.inf, 0, 0]], "<f4").tobytes()
    rejects(pack({**obj, "first_points": inf_points}), ErrorCode.BAD_POINTS)


# ----------------------------------------------------------------------------- sizes


def test_oversize_is_rejected_before_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("unpackb must not be called for an oversized message")

    monkeypatch.setattr(msgpack, "unpackb", boom)
    rejects(b"\x00" * 101, ErrorCode.TOO_LARGE, max_bytes=100)
    rejects(b"\x00" * (MAX_MESSAGE_BYTES + 1), ErrorCode.TOO_LARGE)
    with pytest.raises(ProtocolError) as info:
        decode_datagram(b"\x00" * (MAX_DATAGRAM_BYTES + 1))
    assert info.value.code is ErrorCode.TOO_LARGE

    def boom_json(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("json.loads must not be called for an oversized message")

    monkeypatch.setattr(json, "loads", boom_json)
    rejects(" " * 101, ErrorCode.TOO_LARGE, max_bytes=100)
    rejects("é" * 60, ErrorCode.TOO_LARGE, max_bytes=100)  # 120 UTF-8 bytes


@pytest.mark.parametrize(
    "header",
    [
        b"\xc6" + (100_000_000).to_bytes(4, "big"),  # bin 32 of 100 MB
        b"\xdb" + (100_000_000).to_bytes(4, "big"),  # str 32 of 100 MB
        b"\xdd" + (100_000_000).to_bytes(4, "big"),  # array 32 of 100 M items
        b"\xdf" + (100_000_000).to_bytes(4, "big"),  # map 32 of 100 M pairs
        b"\x81\xa1p\xc6" + (0xFFFFFFFF).to_bytes(4, "big"),  # a field declaring a 4 GB bin
    ],
    ids=["bin", "str", "array", "map", "field-bin"],
)
def test_declared_huge_length_does_not_allocate(header: bytes) -> None:
    data = header + b"\x00" * 16
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError) as info:
            decode(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert info.value.code is ErrorCode.TOO_LARGE  # docs/protocol.md §4 and §6
    assert peak < 1_000_000


def test_declared_lengths_over_the_limits_are_too_large() -> None:
    rejects(b"\xdd" + (100_000).to_bytes(4, "big") + b"\x00" * 100_000, ErrorCode.TOO_LARGE)
    rejects(pack({"v": 1, "x": b"\x00" * 49_153}), ErrorCode.TOO_LARGE)


def test_a_bin32_declaring_100_mb_in_a_short_frame_is_too_large_not_truncated() -> None:
    """The integrator's case: a frame whose points header claims 100 MB in a 51-byte message."""
    head = pack({"v": 1, "type": "frame", "session": "lab1", "seq": 7, "points": b""})[:-2]
    data = head + b"\xc6" + (100_000_000).to_bytes(4, "big") + b"\x00" * 4
    with pytest.raises(ProtocolError) as info:
        decode(data)
    assert info.value.code is ErrorCode.TOO_LARGE and "100000000" in info.value.message
    # A declared length within the limit but past the end of the message is truncation.
    short = head + b"\xc4\x0c" + b"\x00" * 4
    with pytest.raises(ProtocolError) as info:
        decode(short)
    assert info.value.code is ErrorCode.BAD_MESSAGE and "truncated" in info.value.message


def test_request_id_travels_on_every_request_but_frame_and_on_every_reply() -> None:
    """`id` is optional, an unsigned 32-bit integer, absent from the wire when None."""
    with_id: list[Any] = [
        Open("s", 60.0, models=("{}",), id=1),
        Subscribe("s", "json", 2),
        Unsubscribe("s", 3),
        Describe("s", 4),
        Reset("s", 5),
        Close("s", 6),
        GetStats(None, 7),
        Opened("s", (), 8),
        Subscribed("s", 9),
        Description("s", 120.0, "lossless", (), 10),
        Closed("s", "bye", 11),
        Stats("s", {}, 12),
        Error(ErrorCode.UNKNOWN_SESSION, "no", None, "s", 2**32 - 1),
    ]
    for msg in with_id:
        assert wire(msg)["id"] == msg.id
        assert messages_equal(decode(encode(msg)), msg)
        assert json.loads(encode_json(msg))["id"] == msg.id
        assert "id" not in wire(type(msg)(**{**vars(msg), "id": None}))
    for bad in (-1, 2**32, True, "7", 1.5):
        rejects(pack(wire(Describe("s"), id=bad)), ErrorCode.BAD_FIELD)
    assert messages_equal(decode(pack(wire(Describe("s"), id=None))), Describe("s"))
    rejects(pack(wire(frame(), id=1)), ErrorCode.BAD_FIELD)  # a frame's seq names it


def test_a_rejected_message_says_whose_it_was() -> None:
    """Validation errors carry the session, seq and id of the message when it had them."""
    with pytest.raises(ProtocolError) as info:
        decode(pack(wire(Describe("lab1", 42), format="json")))  # an unknown field
    exc = info.value
    assert (exc.code, exc.session, exc.request_id, exc.seq) == (
        ErrorCode.BAD_FIELD,
        "lab1",
        42,
        None,
    )
    reply = Error.from_exception(exc)
    assert (reply.session, reply.id) == ("lab1", 42)
    nan_points = np.array([[np.nan, 0, 0]], "<f4").tobytes()
    with pytest.raises(ProtocolError) as info:
        decode(pack(wire(frame(session="lab1", seq=7), points=nan_points)))
    exc = info.value
    assert (exc.code, exc.session, exc.seq) == (ErrorCode.BAD_POINTS, "lab1", 7)
    with pytest.raises(ProtocolError) as info:  # an invalid name is still quoted
        decode_json('{"v":1,"type":"close","session":"a/b","id":3}')
    assert (info.value.code, info.value.session, info.value.request_id) == (
        ErrorCode.BAD_FIELD,
        "a/b",
        3,
    )
    with pytest.raises(ProtocolError) as info:
        decode(pack(wire(Describe("lab1", 1), v=2)))
    assert info.value.code is ErrorCode.UNSUPPORTED_VERSION and info.value.session == "lab1"
    with pytest.raises(ProtocolError) as info:  # not even a map: nothing to repeat
        decode(b"\xc1")
    assert info.value.session is None and info.value.request_id is None


@pytest.mark.parametrize(
    ("tail", "code"),
    [
        (b"\xa6points\xc5\xc0\x0c", ErrorCode.TOO_LARGE),  # a bin of 49,164 bytes, one over
        (b"\xa6points\xc6\x05\xf5\xe1\x00\x00", ErrorCode.TOO_LARGE),  # 100 MB declared
        (b"\xa6points\xc4\x0c\x00\x00", ErrorCode.BAD_MESSAGE),  # truncated
        (b"\xa3seq\x08", ErrorCode.BAD_FIELD),  # seq given twice
    ],
    ids=["bin-over-limit", "bin-declared-100mb", "truncated", "duplicate-key"],
)
def test_a_message_msgpack_refuses_still_says_whose_it_was(tail: bytes, code: ErrorCode) -> None:
    """The session, seq and id read before the point where the message went wrong are
    repeated, even when msgpack could not build the map."""
    head = b"\x86\xa1v\x01\xa4type\xa5frame\xa7session\xa4lab1\xa3seq\x08\xa2id\x05"
    with pytest.raises(ProtocolError) as info:
        decode(head + tail + b"\x00" * 8 * (code is ErrorCode.TOO_LARGE))
    exc = info.value
    assert (exc.code, exc.session, exc.seq, exc.request_id) == (code, "lab1", 8, 5)
    big = pack({"v": 1, "type": "describe", "session": "lab1", "pad": b"\x00" * 200})
    with pytest.raises(ProtocolError) as info:
        decode(big, max_bytes=100)
    assert (info.value.code, info.value.session) == (ErrorCode.TOO_LARGE, "lab1")


def test_too_many_points() -> None:
    pts = np.zeros((MAX_POINTS_PER_FRAME + 1, 3), "<f4").tobytes()
    rejects(pack(wire(frame(), points=pts)), ErrorCode.TOO_LARGE)  # by msgpack's max_bin_len
    rows = ",".join(["[0,0,0]"] * (MAX_POINTS_PER_FRAME + 1))
    text = encode_json(frame()).replace("[[1.0,2.0,3.0],[4.0,5.0,6.0]]", f"[{rows}]")
    rejects(text, ErrorCode.TOO_LARGE)
    with pytest.raises(ProtocolError) as info:
        Frame("s", 1, np.zeros((MAX_POINTS_PER_FRAME + 1, 3), np.float32))
    assert info.value.code is ErrorCode.TOO_LARGE


def test_largest_frames_fit_a_datagram() -> None:
    big = Frame(
        "s" * 64, 2**32 - 1, np.full((MAX_POINTS_PER_FRAME, 3), 1e9, np.float32), 2**62, 2**62
    )
    assert len(encode(big)) <= MAX_DATAGRAM_BYTES
    assert messages_equal(decode_datagram(encode(big)), big)
    ids = Frame(
        "s" * 64,
        2**32 - 1,
        np.zeros((4083, 3), np.float32),
        2**62,
        2**62,
        np.arange(4083, dtype=np.int32),
    )
    assert len(encode(ids)) <= MAX_DATAGRAM_BYTES  # the figure docs/protocol.md gives


def test_decode_datagram_accepts_only_frames() -> None:
    with pytest.raises(ProtocolError) as info:
        decode_datagram(encode(Subscribe("s")))
    assert info.value.code is ErrorCode.NOT_ALLOWED


def test_encode_rejects_non_messages_and_oversize() -> None:
    with pytest.raises(ProtocolError) as info:
        encode("frame")  # type: ignore[arg-type]
    assert info.value.code is ErrorCode.BAD_MESSAGE
    huge = Open("s", 100.0, models=("x" * 1_000_000,) * 5)
    with pytest.raises(ProtocolError) as info:
        encode(huge)
    assert info.value.code is ErrorCode.TOO_LARGE
    with pytest.raises(ProtocolError):
        encode_json(huge)


# ----------------------------------------------------------------------------- fuzzing


def _check_only_protocol_errors(data: bytes) -> None:
    try:
        decode(data)
    except ProtocolError as exc:
        assert isinstance(exc.code, ErrorCode)
    try:
        decode_json(data.decode("utf-8", "replace"))
    except ProtocolError as exc:
        assert isinstance(exc.code, ErrorCode)


def test_fuzz_random_bytes() -> None:
    rng = np.random.default_rng(1234)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        _check_only_protocol_errors(rng.integers(0, 256, n, dtype=np.uint8).tobytes())


def _valid_encodings() -> list[bytes]:
    msgs = [factory() for factory in doc_examples.EXAMPLES.values()]
    rng = np.random.default_rng(7)
    msgs.append(
        Frame(
            "s", 1, rng.normal(size=(50, 3)).astype(np.float32), 3, 4, np.arange(50, dtype=np.int32)
        )
    )
    return [encode(m) for m in msgs]


def test_fuzz_mutated_valid_messages() -> None:
    rng = np.random.default_rng(99)
    for data in _valid_encodings():
        for _ in range(500):
            buf = bytearray(data)
            op = int(rng.integers(0, 4))
            pos = int(rng.integers(0, len(buf)))
            if op == 0:  # flip bytes
                for _ in range(int(rng.integers(1, 4))):
                    buf[int(rng.integers(0, len(buf)))] = int(rng.integers(0, 256))
            elif op == 1:  # truncate
                del buf[pos:]
            elif op == 2:  # insert
                buf[pos:pos] = rng.integers(
                    0, 256, int(rng.integers(1, 8)), dtype=np.uint8
                ).tobytes()
            else:  # delete a run
                del buf[pos : pos + int(rng.integers(1, 8))]
            _check_only_protocol_errors(bytes(buf))


_ANY_VALUE = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**64), 2**64),
        st.floats(),
        st.text(max_size=10),
        st.binary(max_size=30),
    ),
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=10,
)


@SETTINGS
@given(messages, st.data())
def test_fuzz_mutated_fields(msg: Any, data: st.DataObject) -> None:
    """Replace, add or remove one field (at the top or one level down) with any value."""
    obj = msgpack.unpackb(encode(msg), raw=False)
    key = data.draw(st.sampled_from([*obj.keys(), "extra"]))
    if data.draw(st.booleans()) or key == "extra":
        obj[key] = data.draw(_ANY_VALUE)
    else:
        del obj[key]
    if (
        isinstance(obj.get("subjects"), list)
        and obj["subjects"]
        and isinstance(obj["subjects"][0], dict)
    ):
        inner = obj["subjects"][0]
        inner_key = data.draw(st.sampled_from([*inner.keys(), "extra"]))
        inner[inner_key] = data.draw(_ANY_VALUE)
    try:
        packed = msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return  # not representable in msgpack
    try:
        decode(packed)
    except ProtocolError as exc:
        assert isinstance(exc.code, ErrorCode)
    text = json.dumps(obj, default=lambda b: list(b))
    try:
        decode_json(text)
    except ProtocolError as exc:
        assert isinstance(exc.code, ErrorCode)
