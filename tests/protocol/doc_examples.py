"""The worked examples of docs/protocol.md, generated from the encoder so the doc cannot drift.

A block in the doc is introduced by an HTML comment naming its example, e.g.::

    <!-- example: frame -->
    ```text
    0000  87 a1 76 01 ...
    ```

``hex`` examples are msgpack hex dumps, ``json`` examples the JSON text, ``osc`` examples the
hex dump of each OSC datagram. ``tests/protocol/test_doc.py`` checks every block equals what the
code produces now; ``python -m tests.protocol.doc_examples --write`` rewrites them after a change.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mocaplabel.protocol import (
    Close,
    Closed,
    Error,
    ErrorCode,
    Frame,
    LabeledFrame,
    Message,
    Open,
    Opened,
    Restarted,
    SubjectFrame,
    SubjectInfo,
    Subscribe,
    encode,
    encode_json,
    osc_datagrams,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

NAN = float("nan")

SUBJECTS = (SubjectInfo("alice", ("head", "hand")),)
#: A session token as a server makes them (32 URL-safe characters); not a real one.
SESSION_TOKEN = "q6Vd0xG4Zb1nS8wTfK2mPjR7uL9yHc3A"

EXAMPLES: dict[str, Callable[[], Message]] = {
    "open": lambda: Open(
        "lab1",
        120.0,
        labels=("alice:head", "alice:hand"),
        first_points=np.array([[0.0, 0.0, 1700.0], [250.0, NAN, NAN]]),
    ),
    "opened": lambda: Opened("lab1", SUBJECTS),
    "subscribe": lambda: Subscribe("lab1", "msgpack"),
    "subscribe_events": lambda: Subscribe("lab1", "json", events=True),
    "restarted": lambda: Restarted(
        "lab1",
        "the labeling worker (pid 4242) was killed by SIGKILL (signal 9)",
        first_seq=1200,
        last_seq=1261,
        relabeled=62,
        lost=0,
        replayed=37,
        restarts=1,
    ),
    "frame": lambda: Frame(
        "lab1",
        7,
        np.array([[1.0, 2.0, 3.0], [-0.5, 100.25, 1700.0]]),
        source_frame=1000,
        source_time_us=8_333_333,
        track_ids=np.array([3, 9]),
    ),
    "labeled_frame": lambda: LabeledFrame(
        "lab1",
        7,
        1000,
        8_333_333,
        1_765_752_000_000_000,
        1_765_752_000_001_500,
        (
            SubjectFrame(
                "alice",
                np.array([[1.0, 2.0, 3.0], [NAN, NAN, NAN]]),
                np.array([0x02, 0x01]),
                np.array([0, -1]),
                np.array([0.75, 0.0]),
            ),
        ),
        np.array([[-0.5, 100.25, 1700.0]]),
        np.array([42]),
        np.array([1]),
    ),
    "error": lambda: Error(
        ErrorCode.BAD_POINTS, "points contains NaN or infinite values", 7, "lab1"
    ),
    "close_with_id": lambda: Close("lab1", id=12),
    "closed_with_id": lambda: Closed("lab1", "closed by connection 3", id=12),
    "opened_with_token": lambda: Opened("lab1", SUBJECTS, id=1, token=SESSION_TOKEN),
    "frame_with_token": lambda: Frame(
        "lab1", 8, np.array([[1.0, 2.0, 3.0]]), source_frame=1001, token=SESSION_TOKEN
    ),
    "close_with_token": lambda: Close("lab1", id=13, token=SESSION_TOKEN),
    "error_forbidden": lambda: Error(
        ErrorCode.FORBIDDEN,
        "session 'lab1' belongs to the connection that opened it: a close from another "
        "connection needs the session's token (the 'token' of its opened reply) in its "
        "'token' field",
        session="lab1",
        id=13,
    ),
    "error_unauthorized": lambda: Error(
        ErrorCode.UNAUTHORIZED,
        "no token was given: this server requires its token, as 'Authorization: Bearer "
        "TOKEN' in the WebSocket handshake or ?token=TOKEN in the URL (the Python client and "
        "the mocaplabel commands: --token or MOCAPLABEL_TOKEN)",
    ),
}


def hexdump(data: bytes) -> str:
    """16 bytes a line: offset, hex bytes in two groups of 8, printable ASCII."""
    lines = []
    for offset in range(0, len(data), 16):
        chunk = data[offset : offset + 16]
        left = " ".join(f"{b:02x}" for b in chunk[:8])
        right = " ".join(f"{b:02x}" for b in chunk[8:])
        text = "".join(chr(b) if 32 <= b < 127 else "." for b in chunk)
        lines.append(f"{offset:04x}  {left:<23}  {right:<23}  |{text}|")
    return "\n".join(lines)


def render(kind: str, name: str) -> str:
    """The body of the doc block ``kind: name`` as the code produces it now."""
    if kind == "osc":
        frame = EXAMPLES[name]()
        assert isinstance(frame, LabeledFrame)
        datagrams = osc_datagrams(frame, subjects=SUBJECTS, preset="raw")
        parts = [
            f"datagram {i + 1} of {len(datagrams)}, {len(d)} bytes\n{hexdump(d)}"
            for i, d in enumerate(datagrams)
        ]
        return "\n\n".join(parts)
    msg = EXAMPLES[name]()
    if kind == "hex":
        data = encode(msg)
        return f"{len(data)} bytes\n{hexdump(data)}"
    if kind == "json":
        return encode_json(msg)
    raise ValueError(f"unknown example kind {kind!r}")


BLOCK = re.compile(r"<!-- (hex|json|osc): (\w+) -->\n```(\w*)\n((?:(?!```).)*?)\n?```", re.S)


def blocks(text: str) -> list[tuple[str, str, str]]:
    """(kind, name, body) of every example block of the doc text."""
    return [(m.group(1), m.group(2), m.group(4)) for m in BLOCK.finditer(text)]


def rewrite(text: str) -> str:
    """The doc text with every example block regenerated."""

    def replace(m: re.Match[str]) -> str:
        body = render(m.group(1), m.group(2))
        return f"<!-- {m.group(1)}: {m.group(2)} -->\n```{m.group(3)}\n{body}\n```"

    return BLOCK.sub(replace, text)


def main(argv: list[str]) -> int:
    text = DOC.read_text(encoding="utf-8")
    new = rewrite(text)
    if "--write" in argv:
        DOC.write_text(new, encoding="utf-8")
        return 0
    return 0 if new == text else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
