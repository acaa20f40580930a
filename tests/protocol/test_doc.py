"""docs/protocol.md's worked examples are exactly what the encoder produces now."""

from __future__ import annotations

import re
import struct

import msgpack
import numpy as np
import pytest

from mocaplabel.protocol import ErrorCode, decode, decode_json, messages_equal
from tests.protocol import doc_examples

TEXT = doc_examples.DOC.read_text(encoding="utf-8")
BLOCKS = doc_examples.blocks(TEXT)


def test_the_doc_has_every_kind_of_example() -> None:
    kinds = {(kind, name) for kind, name, _ in BLOCKS}
    assert {("hex", "frame"), ("hex", "labeled_frame"), ("json", "labeled_frame")} <= kinds
    assert ("osc", "labeled_frame") in kinds
    assert len(BLOCKS) >= 8


@pytest.mark.parametrize(("kind", "name", "body"), BLOCKS, ids=[f"{k}-{n}" for k, n, _ in BLOCKS])
def test_doc_block_equals_the_encoder_output(kind: str, name: str, body: str) -> None:
    assert body == doc_examples.render(kind, name), (
        "docs/protocol.md is out of date: run `python -m tests.protocol.doc_examples --write`"
    )


def _bytes_of_hexdump(body: str) -> bytes:
    out = bytearray()
    for line in body.splitlines():
        m = re.match(r"[0-9a-f]{4}  (.{48}) ", line + " " * 50)
        if m:
            out += bytes.fromhex(m.group(1).replace("  ", " "))
    return bytes(out)


@pytest.mark.parametrize("name", [n for k, n, _ in BLOCKS if k == "hex"])
def test_doc_hexdumps_decode_to_the_example_message(name: str) -> None:
    body = next(b for k, n, b in BLOCKS if k == "hex" and n == name)
    data = _bytes_of_hexdump(body)
    assert body.startswith(f"{len(data)} bytes\n")
    assert messages_equal(decode(data), doc_examples.EXAMPLES[name]())


@pytest.mark.parametrize("name", [n for k, n, _ in BLOCKS if k == "json"])
def test_doc_json_decodes_to_the_example_message(name: str) -> None:
    body = next(b for k, n, b in BLOCKS if k == "json" and n == name)
    assert messages_equal(decode_json(body), doc_examples.EXAMPLES[name]())


def test_doc_lists_every_error_code() -> None:
    for code in ErrorCode:
        assert f"| {code.value} | `{code.name}` |" in TEXT


def test_another_encoders_bytes_decode_to_the_same_example() -> None:
    """§8: key order, integer widths, NaN bit patterns and written-out defaults are free."""
    example = doc_examples.EXAMPLES["open"]()
    first = np.array([[0.0, 0.0, 1700.0], [250.0, np.nan, np.nan]], "<f4").tobytes()
    other_nan = first.replace(b"\x00\x00\xc0\x7f", b"\xff\xff\xff\xff")  # a negative NaN
    packer = msgpack.Packer(use_bin_type=True)
    pairs = [
        ("first_points", other_nan),
        ("labels", ["alice:head", "alice:hand"]),
        ("session", "lab1"),
        ("rate", 120.0),
        ("type", "open"),
        ("v", 1),
    ]
    body = b"".join(packer.pack(k) + packer.pack(v) for k, v in pairs)
    count = b"\xce" + struct.pack(">I", 1)  # uint 32 for the integer 1
    data = b"\x87" + body + packer.pack("count") + count
    assert messages_equal(decode(data), example)
