"""The seed corpus: small valid inputs of every target, built from the real encoders.

``python -m fuzz.corpus`` (re)writes ``fuzz/corpus/<target>/`` (committed: a few kB). The
fuzzer starts from these and mutates them; the test suite replays them
(``tests/test_fuzz_corpus.py``). Seeds are deterministic: the same code writes the same bytes.
"""

from __future__ import annotations

import struct
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mocaplabel.protocol import (
    Close,
    Description,
    Error,
    ErrorCode,
    Frame,
    GetStats,
    LabeledFrame,
    Message,
    Open,
    Opened,
    Restarted,
    Stats,
    SubjectFrame,
    SubjectInfo,
    Subscribe,
    encode,
    encode_json,
)

from .targets import STREAM_RAW, STREAM_TAIL

CORPUS = Path(__file__).resolve().parent / "corpus"
LABELS = ("Ann:HEAD", "Ann:LSHO", "Ann:RSHO", "Ann:LHIP")


def _points(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 300.0, (n, 3)).astype(np.float32)


def _model_text() -> str:
    from mocaplabel.core.model import fit_subject_model
    from mocaplabel.io.model import model_json

    rng = np.random.default_rng(3)
    base = rng.normal(size=(4, 3)) * 100
    pos = base[None] + rng.normal(size=(30, 4, 3))
    pos[:20, 3] = np.nan
    markers = [label.split(":")[1] for label in LABELS]
    return model_json(fit_subject_model(pos, markers, "Ann", 120.0, source="ann.trc"))


def _frame(seq: int, ids: bool = True) -> Frame:
    pts = _points(5, seq)
    track = np.arange(5, dtype=np.int32) + seq if ids else None
    return Frame("take1", seq, pts, seq * 10, 1_700_000_000_000_000 + seq * 8333, track)


def _labeled(seq: int) -> LabeledFrame:
    pos = _points(4, seq)
    pos[3] = np.nan
    subject = SubjectFrame(
        "Ann",
        pos,
        np.array([2, 2, 2, 1], np.uint8),
        np.array([0, 1, 2, -1], np.int32),
        np.array([1.0, 0.9, 0.8, 0.0], np.float32),
    )
    return LabeledFrame(
        "take1", seq, seq, 1_700_000_000_000_000, 1_700_000_000_001_000, 1_700_000_000_002_000,
        (subject,), _points(2, 100 + seq), np.array([7, 8], np.int32),
        np.array([3, 4], np.int32), 0,
    )  # fmt: skip


def messages() -> dict[str, Message]:
    """One valid message of each kind a peer sends, by seed name."""
    first = _points(len(LABELS), 1)
    infos = (SubjectInfo("Ann", tuple(label.split(":")[1] for label in LABELS)),)
    return {
        "frame": _frame(1),
        "frame_no_ids": _frame(2, ids=False),
        "frame_empty": Frame("take1", 3, np.zeros((0, 3), np.float32)),
        "open_labels": Open("take1", 120.0, "lossless", labels=LABELS, first_points=first, id=1),
        "open_models": Open("take1", 120.0, models=(_model_text(),), count=1, events=True),
        "subscribe": Subscribe("take1", format="json", id=2, events=True),
        "close": Close("take1", id=3),
        "get_stats": GetStats(None, id=4),
        "opened": Opened("take1", infos, id=1),
        "description": Description("take1", 120.0, "realtime", infos),
        "labeled_frame": _labeled(1),
        "restarted": Restarted("take1", "worker killed", 10, 20, 11, 0, 30, 1),
        "stats": Stats("take1", {"frames_in": 100, "latency_p99_ms": 4.5}, id=5),
        "error": Error(ErrorCode.BAD_FIELD, "field 'seq' must be an integer", 7, "take1", 6),
    }


def _recipe(payloads: list[bytes], flags: int = 0, tail: bytes = b"") -> bytes:
    """A ``stream`` target input (fuzz.targets.stream_file) for these record payloads."""
    body = b"".join(struct.pack("<H", len(p)) + p for p in payloads)
    return bytes([flags]) + body + tail


def _stream_seeds() -> Iterator[tuple[str, bytes]]:
    from mocaplabel.io.stream import StreamWriter

    msgs = messages()
    ingest = [encode(msgs["open_labels"])] + [encode(_frame(s)) for s in range(1, 4)]
    labeled = [encode(msgs["opened"]), encode(msgs["description"])]
    labeled += [encode(_labeled(s)) for s in range(1, 4)]
    yield "ingest", _recipe(ingest)
    yield "ingest_cut", _recipe(ingest, STREAM_TAIL, ingest[-1][:9])
    yield "labeled", _recipe(labeled)
    yield "models", _recipe([encode(msgs["open_models"]), encode(_frame(1))])
    with tempfile.TemporaryDirectory() as tmp:  # the real writer's bytes, taken as they are
        path = Path(tmp) / "take.stream"
        with StreamWriter(path) as writer:
            for k, payload in enumerate(ingest[:3]):
                writer.write(codec_decode(payload), 1_700_000_000_000_000 + k)
        yield "raw_file", bytes([STREAM_RAW]) + path.read_bytes()


def codec_decode(payload: bytes) -> Message:
    from mocaplabel.protocol import decode

    return decode(payload)


def _recording_seeds() -> Iterator[tuple[str, bytes]]:
    from mocaplabel.io import Recording, write_c3d, write_trc

    pos = np.stack([_points(len(LABELS), t) for t in range(6)]).astype(np.float64)
    pos[2, 1] = np.nan
    rec = Recording(LABELS, pos, 120.0)
    with tempfile.TemporaryDirectory() as tmp:
        write_c3d(Path(tmp) / "take.c3d", rec)
        write_trc(Path(tmp) / "take.trc", rec)
        yield "take_c3d", (Path(tmp) / "take.c3d").read_bytes()
        yield "take_trc", (Path(tmp) / "take.trc").read_bytes()


def seeds() -> dict[str, dict[str, bytes]]:
    """Every target's seeds: target name → seed name → bytes."""
    msgs = messages()
    frames = {k: v for k, v in msgs.items() if k.startswith("frame")}
    return {
        "msgpack": {k: encode(m) for k, m in msgs.items()},
        "json": {k: encode_json(m).encode("utf-8") for k, m in msgs.items()},
        "datagram": {k: encode(m) for k, m in frames.items()},
        "stream": dict(_stream_seeds()),
        "recording": dict(_recording_seeds()),
        "model": {"ann": _model_text().encode("utf-8")},
    }


def _dict_line(data: bytes) -> str:
    return (
        '"'
        + "".join(chr(b) if 32 <= b < 127 and b not in b'"\\' else f"\\x{b:02x}" for b in data)
        + '"'
    )


def dictionaries() -> dict[str, list[bytes]]:
    """libFuzzer dictionaries (``-dict=``): the protocol's type and field names as the wire
    carries them (msgpack strings, JSON strings), so mutations can splice them in."""
    from mocaplabel.protocol.codec import SPEC_BY_TYPE

    words = {"v", "type", *SPEC_BY_TYPE}
    words |= {f.name for spec in SPEC_BY_TYPE.values() for f in spec.fields}
    words |= {"name", "markers", "positions", "flags", "point_index", "confidence"}
    words |= {"realtime", "lossless", "mm", "cm", "m", "msgpack", "json", "online", "online-v2"}
    ordered = sorted(words)
    return {
        "msgpack": [encode_str(w) for w in ordered],
        "json": [f'"{w}":'.encode() for w in ordered],
    }


def encode_str(word: str) -> bytes:
    import msgpack

    packed: bytes = msgpack.packb(word, use_bin_type=True)
    return packed


DICTS = Path(__file__).resolve().parent / "dicts"


def write(root: Path = CORPUS) -> int:
    """Write the seed corpus under ``root`` (replacing what was there); returns files written."""
    count = 0
    for target, files in seeds().items():
        folder = root / target
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.iterdir():
            old.unlink()
        for name, data in files.items():
            (folder / name).write_bytes(data)
            count += 1
    DICTS.mkdir(exist_ok=True)
    for name, words in dictionaries().items():
        (DICTS / f"{name}.dict").write_text("".join(_dict_line(w) + "\n" for w in words))
    return count


if __name__ == "__main__":
    print(f"wrote {write()} seeds under {CORPUS}")
    sys.exit(0)
