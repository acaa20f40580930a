"""The session ``token`` fields of revision 3 (``frame``, ``reset``, ``close``, ``opened``): wire
forms, validation that never quotes the value, no ``repr``, and what still fits a datagram."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.errors import ProtocolError
from mocaplabel.protocol import (
    MAX_DATAGRAM_BYTES,
    MAX_TOKEN_BYTES,
    Close,
    ErrorCode,
    Frame,
    Opened,
    Reset,
    SubjectInfo,
    decode,
    decode_datagram,
    decode_json,
    encode,
    encode_json,
    messages_equal,
)

TOKEN = "q6Vd0xG4Zb1nS8wTfK2mPjR7uL9yHc3A"


def _messages() -> list[object]:
    return [
        Frame("s", 1, np.zeros((2, 3), np.float32), token=TOKEN),
        Reset("s", id=2, token=TOKEN),
        Close("s", id=3, token=TOKEN),
        Opened("s", (SubjectInfo("a", ("m",)),), id=4, token=TOKEN),
    ]


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_token_fields_round_trip_and_stay_out_of_reprs(msg: object) -> None:
    assert messages_equal(decode(encode(msg)), msg)  # type: ignore[arg-type]
    assert messages_equal(decode_json(encode_json(msg)), msg)  # type: ignore[arg-type]
    assert TOKEN not in repr(msg)


def test_without_a_token_the_wire_form_is_that_of_revision_2() -> None:
    assert "token" not in encode_json(Close("s", id=3))
    assert b"token" not in encode(Frame("s", 1, np.zeros((1, 3), np.float32)))


@pytest.mark.parametrize(
    ("token", "words"),
    [
        ("", "1..128 characters"),
        ("x" * (MAX_TOKEN_BYTES + 1), "1..128 characters"),
        ("has space-0123456789", "printable ASCII without spaces"),
        ("é-not-ascii-0123456789", "printable ASCII without spaces"),
        (42, "must be a string"),
    ],
)
def test_a_bad_token_is_bad_field_and_not_quoted(token: object, words: str) -> None:
    with pytest.raises(ProtocolError, match=words) as info:
        Close("s", token=token)  # type: ignore[arg-type]
    assert info.value.code is ErrorCode.BAD_FIELD
    if isinstance(token, str) and token:
        assert token not in str(info.value)


def test_frames_with_a_token_still_fit_a_datagram() -> None:
    """The figures of docs/protocol.md §4: 4,081 points with track ids and a 32-character
    session token, 4,075 with the longest token."""
    for points, token in ((4081, "x" * 32), (4075, "x" * MAX_TOKEN_BYTES)):
        frame = Frame(
            "s" * 64,
            2**32 - 1,
            np.zeros((points, 3), np.float32),
            2**62,
            2**62,
            np.arange(points, dtype=np.int32),
            token=token,
        )
        assert len(encode(frame)) <= MAX_DATAGRAM_BYTES
        assert decode_datagram(encode(frame)).token == token
