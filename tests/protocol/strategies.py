"""Hypothesis strategies for every protocol message (valid by construction)."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mocaplabel.protocol import (
    Close,
    Closed,
    Describe,
    Description,
    Error,
    ErrorCode,
    Frame,
    GetStats,
    LabeledFrame,
    Message,
    Open,
    Opened,
    Reset,
    Restarted,
    Stats,
    SubjectFrame,
    SubjectInfo,
    Subscribe,
    Subscribed,
    Unsubscribe,
)

NAME_CHARS = st.sampled_from(list("abcdefghijklmnopqrstuvwxyzABCXYZ0123456789_-.éß中"))
names = st.text(NAME_CHARS, min_size=1, max_size=16)
sessions = st.one_of(names, st.text(NAME_CHARS, min_size=1, max_size=8).map(lambda s: s + ":x"))
uint32 = st.integers(0, 2**32 - 1)
times = st.integers(-1, 2**63 - 1)
request_ids = st.one_of(st.none(), uint32)
finite32 = st.floats(-1e6, 1e6, width=32, allow_nan=False, allow_infinity=False)
maybe_nan32 = st.one_of(finite32, st.just(float("nan")))


def points(n: int, *, nan: bool = False) -> st.SearchStrategy[Any]:
    return hnp.arrays(np.float32, (n, 3), elements=maybe_nan32 if nan else finite32)


def int32s(n: int, low: int = -(2**31), high: int = 2**31 - 1) -> st.SearchStrategy[Any]:
    return hnp.arrays(np.int32, (n,), elements=st.integers(low, high))


@st.composite
def frames(draw: st.DrawFn) -> Frame:
    n = draw(st.integers(0, 40))
    ids = draw(st.one_of(st.none(), int32s(n)))
    return Frame(draw(sessions), draw(uint32), draw(points(n)), draw(times), draw(times), ids)


@st.composite
def opens(draw: st.DrawFn) -> Open:
    common: dict[str, Any] = {
        "session": draw(sessions),
        "rate": draw(st.floats(0.5, 10000.0)),
        "mode": draw(st.sampled_from(["realtime", "lossless"])),
        "units": draw(st.sampled_from(["mm", "cm", "m"])),
        "count": draw(st.integers(1, 64)),
        "labeler": draw(names),
        "train_frames": draw(st.integers(1, 1000)),
        "id": draw(request_ids),
        "events": draw(st.one_of(st.none(), st.booleans())),
    }
    if draw(st.booleans()):
        subjects = draw(st.lists(names, min_size=1, max_size=3, unique=True))
        markers = draw(st.lists(names, min_size=1, max_size=5, unique=True))
        labels = tuple(f"{s}:{m}" for s in subjects for m in markers)
        return Open(**common, labels=labels, first_points=draw(points(len(labels), nan=True)))
    models = tuple(draw(st.lists(st.text(max_size=50), min_size=1, max_size=3)))
    return Open(**common, models=models)


subject_infos = st.builds(SubjectInfo, names, st.lists(names, max_size=6, unique=True).map(tuple))
subject_info_tuples = st.lists(subject_infos, max_size=4, unique_by=lambda s: s.name).map(tuple)


@st.composite
def subject_frames(draw: st.DrawFn, name: str) -> SubjectFrame:
    m = draw(st.integers(0, 12))
    return SubjectFrame(
        name,
        draw(points(m, nan=True)),
        draw(hnp.arrays(np.uint8, (m,))),
        draw(int32s(m, low=-1)),
        draw(hnp.arrays(np.float32, (m,), elements=st.floats(0, 1, width=32))),
    )


@st.composite
def labeled_frames(draw: st.DrawFn) -> LabeledFrame:
    subject_names = draw(st.lists(names, max_size=4, unique=True))
    u = draw(st.integers(0, 20))
    return LabeledFrame(
        draw(sessions),
        draw(uint32),
        draw(times),
        draw(times),
        draw(times),
        draw(times),
        tuple(draw(subject_frames(n)) for n in subject_names),
        draw(points(u)),
        draw(int32s(u)),
        draw(int32s(u, low=0)),
        draw(st.integers(0, 2**63 - 1)),
    )


@st.composite
def restarteds(draw: st.DrawFn) -> Restarted:
    relabeled = draw(st.integers(0, 300))
    lost = draw(st.integers(0, 3))
    first = draw(uint32) if relabeled + lost else None
    last = draw(uint32) if first is not None else None
    return Restarted(
        draw(sessions),
        draw(st.text(max_size=40)),
        first,
        last,
        relabeled,
        lost,
        draw(st.integers(0, 10_000)),
        draw(st.integers(1, 100)),
    )


stat_keys = st.from_regex(r"[a-z][a-z0-9_]{0,20}(-[0-9]{1,3})?", fullmatch=True)
stat_values = st.one_of(
    st.integers(-(2**63), 2**63 - 1), st.floats(allow_infinity=False, allow_nan=True)
)

messages: st.SearchStrategy[Message] = st.one_of(
    opens(),
    frames(),
    st.builds(
        Subscribe,
        sessions,
        st.sampled_from(["msgpack", "json"]),
        request_ids,
        st.one_of(st.none(), st.booleans()),
    ),
    st.builds(Unsubscribe, sessions, request_ids),
    st.builds(Describe, sessions, request_ids),
    st.builds(Reset, sessions, request_ids),
    st.builds(Close, sessions, request_ids),
    st.builds(GetStats, st.one_of(st.none(), sessions), request_ids),
    st.builds(Opened, sessions, subject_info_tuples, request_ids),
    st.builds(Subscribed, sessions, request_ids),
    st.builds(
        Description,
        sessions,
        st.floats(0.5, 1000.0),
        st.sampled_from(["realtime", "lossless"]),
        subject_info_tuples,
        request_ids,
    ),
    st.builds(Closed, sessions, st.text(max_size=30), request_ids),
    labeled_frames(),
    restarteds(),
    st.builds(
        Stats,
        st.one_of(st.none(), sessions),
        st.dictionaries(stat_keys, stat_values, max_size=8),
        request_ids,
    ),
    st.builds(
        Error,
        st.sampled_from(list(ErrorCode)),
        st.text(max_size=40),
        st.one_of(st.none(), uint32),
        st.one_of(st.none(), st.text(max_size=20)),
        request_ids,
    ),
)
