"""Message dataclasses: validation on construction, array conversion, equality."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from mocaplabel.errors import MocapLabelError, ProtocolError
from mocaplabel.protocol import (
    MAX_MARKERS,
    MAX_NAME_LENGTH,
    MAX_SUBJECTS,
    MAX_TEXT_BYTES,
    Close,
    Error,
    ErrorCode,
    Frame,
    GetStats,
    LabeledFrame,
    Open,
    Opened,
    Stats,
    SubjectFrame,
    SubjectInfo,
    Subscribe,
    check_name,
    messages_equal,
    split_label,
)

NAN = float("nan")


def code_of(factory: Any, *args: Any, **kwargs: Any) -> ErrorCode:
    with pytest.raises(ProtocolError) as info:
        factory(*args, **kwargs)
    assert isinstance(info.value, MocapLabelError)
    assert str(info.value).startswith(info.value.code.name)
    return info.value.code


def subject(name: str = "a", m: int = 2, **kw: Any) -> SubjectFrame:
    args: dict[str, Any] = {
        "positions": np.zeros((m, 3)),
        "flags": np.full(m, 2),
        "point_index": np.arange(m),
        "confidence": np.ones(m),
    }
    args.update(kw)
    return SubjectFrame(name, **args)


def labeled(**kw: Any) -> LabeledFrame:
    args: dict[str, Any] = {
        "session": "s",
        "seq": 1,
        "source_frame": 2,
        "source_time_us": 3,
        "receive_time_us": 4,
        "publish_time_us": 5,
        "subjects": (subject(),),
        "unlabeled": np.zeros((1, 3)),
        "unlabeled_ids": [7],
        "unlabeled_index": [0],
    }
    args.update(kw)
    return LabeledFrame(**args)


def test_protocol_error_attributes() -> None:
    err = ProtocolError(ErrorCode.BAD_POINTS, "points contain NaN", 12)
    assert (err.code, err.message, err.seq) == (ErrorCode.BAD_POINTS, "points contain NaN", 12)
    assert str(err) == "BAD_POINTS: points contain NaN (seq 12)"
    assert [int(c) for c in ErrorCode] == list(range(1, 14))


def test_arrays_are_converted_read_only_and_contiguous() -> None:
    source = np.asfortranarray(np.arange(12, dtype=np.float64).reshape(4, 3))
    frame = Frame("s", 1, source, track_ids=[1, 2, 3, 4])  # type: ignore[arg-type]
    assert frame.points.dtype == np.float32 and frame.track_ids is not None
    assert frame.track_ids.dtype == np.int32
    assert frame.points.flags.c_contiguous and not frame.points.flags.writeable
    source[0, 0] = 99  # the message holds its own copy
    assert frame.points[0, 0] == 0
    empty = Frame("s", 1, [])  # type: ignore[arg-type]
    assert empty.points.shape == (0, 3)
    sf = subject(m=2)
    assert sf.flags.dtype == np.uint8 and sf.point_index.dtype == np.int32
    assert sf.confidence.dtype == np.float32


def test_writeable_input_of_the_right_dtype_is_copied() -> None:
    pts = np.zeros((2, 3), np.float32)
    frame = Frame("s", 1, pts)
    assert not np.shares_memory(frame.points, pts)


def test_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        Close("s").session = "t"  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "code"),
    [
        ({"seq": -1}, ErrorCode.BAD_FIELD),
        ({"seq": 2**32}, ErrorCode.BAD_FIELD),
        ({"seq": 1.0}, ErrorCode.BAD_FIELD),
        ({"seq": True}, ErrorCode.BAD_FIELD),
        ({"points": [[NAN, 0, 0]]}, ErrorCode.BAD_POINTS),
        ({"points": [[np.inf, 0, 0]]}, ErrorCode.BAD_POINTS),
        ({"points": [[1e39, 0, 0]]}, ErrorCode.BAD_POINTS),
        ({"points": np.zeros((4097, 3))}, ErrorCode.TOO_LARGE),
        ({"points": np.zeros((2, 4))}, ErrorCode.BAD_FIELD),
        ({"points": np.zeros(3)}, ErrorCode.BAD_FIELD),
        ({"points": [["a", "b", "c"]]}, ErrorCode.BAD_FIELD),
        ({"points": [[1, 2, 3], [4, 5]]}, ErrorCode.BAD_FIELD),
        ({"points": np.zeros((1, 3), bool)}, ErrorCode.BAD_FIELD),
        ({"points": None}, ErrorCode.BAD_FIELD),
        ({"track_ids": [1, 2]}, ErrorCode.BAD_FIELD),
        ({"track_ids": [1.5]}, ErrorCode.BAD_FIELD),
        ({"track_ids": [2**31]}, ErrorCode.BAD_FIELD),
        ({"source_frame": -2}, ErrorCode.BAD_FIELD),
        ({"source_time_us": 2**63}, ErrorCode.BAD_FIELD),
        ({"session": "a b"}, ErrorCode.BAD_FIELD),
    ],
)
def test_frame_validation(kwargs: dict[str, Any], code: ErrorCode) -> None:
    args: dict[str, Any] = {"session": "s", "seq": 9, "points": [[1.0, 2.0, 3.0]]}
    args.update(kwargs)
    with pytest.raises(ProtocolError) as info:
        Frame(**args)
    assert info.value.code is code
    if "seq" not in kwargs:
        assert info.value.seq == 9


@pytest.mark.parametrize(
    "name",
    ["", " ", "a b", "a\nb", "a/b", "#", "*", "a,b", "?", "[", "]", "{", "}", "\x00", "\ud800"],
)
def test_bad_names(name: str) -> None:
    assert code_of(check_name, name, "name") is ErrorCode.BAD_FIELD


def test_name_length_is_in_utf8_bytes() -> None:
    assert check_name("x" * MAX_NAME_LENGTH, "n") == "x" * MAX_NAME_LENGTH
    assert code_of(check_name, "x" * (MAX_NAME_LENGTH + 1), "n") is ErrorCode.BAD_FIELD
    assert code_of(check_name, "é" * 33, "n") is ErrorCode.BAD_FIELD  # 66 bytes
    assert check_name("é" * 32, "n")
    assert code_of(check_name, 3, "n") is ErrorCode.BAD_FIELD


def test_labels() -> None:
    assert split_label("alice:LFHD") == ("alice", "LFHD")
    for label in ("alice", "a:b:c", ":b", "a:", "a b:c", 7):
        assert code_of(split_label, label) is ErrorCode.BAD_FIELD
    assert code_of(SubjectInfo, "a:b", ("x",)) is ErrorCode.BAD_FIELD
    assert code_of(SubjectInfo, "a", ("x:y",)) is ErrorCode.BAD_FIELD
    assert code_of(SubjectInfo, "a", ("x", "x")) is ErrorCode.BAD_FIELD


def test_open_needs_exactly_one_source() -> None:
    first = np.zeros((2, 3))
    ok = Open("s", 120, labels=["a:x", "b:y"], first_points=first)  # type: ignore[arg-type]
    assert ok.labels == ("a:x", "b:y") and ok.subject_names() == ("a", "b")
    assert ok.first_points is not None and ok.first_points.dtype == np.float32
    assert Open("s", 120, models=["{}"]).models == ("{}",)  # type: ignore[arg-type]
    assert code_of(Open, "s", 120) is ErrorCode.BAD_FIELD
    assert code_of(Open, "s", 120, labels=("a:x",)) is ErrorCode.BAD_FIELD
    assert code_of(Open, "s", 120, first_points=np.zeros((1, 3))) is ErrorCode.BAD_FIELD
    both = {"labels": ("a:x",), "first_points": np.zeros((1, 3)), "models": ("{}",)}
    assert code_of(Open, "s", 120, **both) is ErrorCode.BAD_FIELD
    assert code_of(Open, "s", 120, labels=("a:x",), first_points=first) is ErrorCode.BAD_FIELD


def test_open_fields() -> None:
    base: dict[str, Any] = {"session": "s", "rate": 100.0, "models": ("{}",)}
    for bad in (
        {"rate": 0},
        {"rate": -1.0},
        {"rate": NAN},
        {"rate": float("inf")},
        {"rate": "100"},
        {"mode": "fast"},
        {"units": "in"},
        {"count": 0},
        {"count": MAX_SUBJECTS + 1},
        {"train_frames": 0},
        {"labeler": "on line"},
        {"models": "{}"},
        {"models": (3,)},
    ):
        assert code_of(Open, **{**base, **bad}) is ErrorCode.BAD_FIELD, bad
    assert code_of(Open, **{**base, "models": ("x" * (1024 * 1024 + 1),)}) is ErrorCode.TOO_LARGE
    assert code_of(Open, **{**base, "models": ("{}",) * (MAX_SUBJECTS + 1)}) is ErrorCode.TOO_LARGE
    many = tuple(f"a:m{i}" for i in range(MAX_MARKERS + 1))
    assert code_of(Open, "s", 1.0, labels=many, first_points=np.zeros((len(many), 3))) is (
        ErrorCode.TOO_LARGE
    )
    subjects = tuple(f"s{i}:m" for i in range(MAX_SUBJECTS + 1))
    assert code_of(Open, "s", 1.0, labels=subjects, first_points=np.zeros((len(subjects), 3))) is (
        ErrorCode.TOO_LARGE
    )
    inf = np.array([[np.inf, 0, 0]])
    assert code_of(Open, "s", 1.0, labels=("a:x",), first_points=inf) is ErrorCode.BAD_POINTS
    nan = Open("s", 1.0, labels=("a:x",), first_points=np.array([[NAN, NAN, NAN]]))
    assert nan.first_points is not None and np.isnan(nan.first_points).all()


def test_subject_frame_validation() -> None:
    assert code_of(subject, flags=[2]) is ErrorCode.BAD_FIELD
    assert code_of(subject, flags=[256, 0]) is ErrorCode.BAD_FIELD
    assert code_of(subject, flags=[-1, 0]) is ErrorCode.BAD_FIELD
    assert code_of(subject, point_index=[-2, 0]) is ErrorCode.BAD_FIELD
    assert code_of(subject, confidence=[1.5, 0]) is ErrorCode.BAD_FIELD
    assert code_of(subject, confidence=[-0.1, 0]) is ErrorCode.BAD_FIELD
    assert code_of(subject, confidence=[NAN, 0]) is ErrorCode.BAD_POINTS
    assert code_of(subject, positions=[[np.inf, 0, 0], [0, 0, 0]]) is ErrorCode.BAD_POINTS
    occluded = subject(positions=[[NAN, NAN, NAN], [0, 0, 0]], flags=[1, 2])
    assert np.isnan(occluded.positions[0]).all()


def test_labeled_frame_validation() -> None:
    assert labeled().skipped == 0
    assert code_of(labeled, subjects=(subject("a"), subject("a"))) is ErrorCode.BAD_FIELD
    assert code_of(labeled, subjects=("a",)) is ErrorCode.BAD_FIELD
    assert code_of(labeled, unlabeled=[[NAN, 0, 0]]) is ErrorCode.BAD_POINTS
    assert code_of(labeled, unlabeled_ids=[1, 2]) is ErrorCode.BAD_FIELD
    assert code_of(labeled, unlabeled_index=[-1]) is ErrorCode.BAD_FIELD
    assert code_of(labeled, skipped=-1) is ErrorCode.BAD_FIELD
    assert code_of(labeled, receive_time_us=1.5) is ErrorCode.BAD_FIELD
    many = tuple(subject(f"s{i}", m=1) for i in range(MAX_SUBJECTS + 1))
    assert code_of(labeled, subjects=many) is ErrorCode.TOO_LARGE
    with pytest.raises(ProtocolError) as info:
        labeled(unlabeled=[[NAN, 0, 0]])
    assert info.value.seq == 1


def test_opened_subjects() -> None:
    infos = (SubjectInfo("a", ["x", "y"]), SubjectInfo("b", ()))  # type: ignore[arg-type]
    assert Opened("s", infos).subjects[0].markers == ("x", "y")
    assert code_of(Opened, "s", (infos[0], infos[0])) is ErrorCode.BAD_FIELD
    assert code_of(Opened, "s", ("a",)) is ErrorCode.BAD_FIELD
    big = tuple(SubjectInfo(f"s{i}", tuple(f"m{j}" for j in range(100))) for i in range(41))
    assert code_of(Opened, "s", big) is ErrorCode.TOO_LARGE  # 4,100 markers


def test_stats_values_are_a_frozen_copy() -> None:
    source: dict[str, Any] = {"frames_in": np.int64(3), "latency_p50_ms": np.float32(1.5)}
    stats = Stats("s", source)
    source["frames_in"] = 4
    assert stats.values == {"frames_in": 3, "latency_p50_ms": 1.5}
    assert type(stats.values["frames_in"]) is int
    with pytest.raises(TypeError):
        stats.values["x"] = 1  # type: ignore[index]
    assert Stats(None, {"dropped_ws-3": 0, "latency_p99_ms": NAN}).session is None
    for bad in ({"Frames": 1}, {"a b": 1}, {"": 1}, {"a": "1"}, {"a": True}, {"a": np.inf}, {1: 1}):
        assert code_of(Stats, None, bad) is ErrorCode.BAD_FIELD, bad
    assert code_of(Stats, None, [("a", 1)]) is ErrorCode.BAD_FIELD


def test_error_message_is_truncated_and_code_converted() -> None:
    err = Error(4, "é" * MAX_TEXT_BYTES, 3, "bad session name")  # type: ignore[arg-type]
    assert err.code is ErrorCode.BAD_POINTS
    assert len(err.message.encode()) <= MAX_TEXT_BYTES
    assert code_of(Error, 99, "x") is ErrorCode.BAD_FIELD
    assert code_of(Error, "BAD", "x") is ErrorCode.BAD_FIELD
    assert code_of(Error, ErrorCode.BAD_FIELD, "x", -1) is ErrorCode.BAD_FIELD
    reply = Error.from_exception(ProtocolError(ErrorCode.TOO_LARGE, "big", 7), session="s")
    assert reply == Error(ErrorCode.TOO_LARGE, "big", 7, "s")


def test_small_messages_validate() -> None:
    assert Subscribe("s").format == "msgpack"
    assert code_of(Subscribe, "s", "xml") is ErrorCode.BAD_FIELD
    assert GetStats().session is None
    assert code_of(GetStats, "a/b") is ErrorCode.BAD_FIELD
    assert code_of(Close, None) is ErrorCode.BAD_FIELD


def test_messages_equal() -> None:
    assert messages_equal(labeled(), labeled())
    assert not messages_equal(labeled(), labeled(seq=2))
    assert not messages_equal(labeled(), labeled(unlabeled=[[0, 0, 1]]))
    nan_subject = subject(positions=[[NAN, NAN, NAN], [0, 0, 0]])
    assert messages_equal(labeled(subjects=(nan_subject,)), labeled(subjects=(nan_subject,)))
    assert not messages_equal(labeled(), Close("s"))
    assert not messages_equal(Frame("s", 1, np.zeros((1, 3), np.float32)), Close("s"))
    assert messages_equal(Stats(None, {"a": NAN}), Stats(None, {"a": NAN}))
    assert not messages_equal(Stats(None, {"a": 1}), Stats(None, {"a": 1.0}))
    assert not messages_equal(1, 1)
