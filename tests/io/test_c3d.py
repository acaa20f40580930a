"""C3D reading and writing: round trips, the >255-point and >65,535-frame conventions, labels,
subjects, units and damaged files."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import ezc3d
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import Recording, read, read_c3d, write_c3d
from mocaplabel.io.c3d import C3DWriter

from ._make import make_recording, same_to_float32


def _ezc3d_file(path: Path, labels: list[str], units: str = "mm", **groups: Any) -> Path:
    """A small float C3D written straight with ezc3d (for parameters our writer never makes)."""
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    pts = np.ones((4, len(labels), 5))
    pts[:3] = np.arange(1, 1 + 3 * len(labels) * 5).reshape(3, len(labels), 5) / 1000.0
    c["data"]["points"] = pts
    for name, params in groups.items():
        c["parameters"][name] = {"__METADATA__": {"DESCRIPTION": "", "IS_LOCKED": False}}
        for key, (ptype, value) in params.items():
            c["parameters"][name][key] = {
                "type": ptype, "description": "", "is_locked": False, "value": value
            }  # fmt: skip
    c.write(str(path))
    return path


def test_round_trip_small(tmp_path: Path) -> None:
    """write_c3d then read_c3d gives the same labels, rate, positions, NaN gaps and residuals
    (measured > 0, recovered 0, missing -1) exactly to float32."""
    rec = make_recording()
    write_c3d(tmp_path / "a.c3d", rec)
    back = read_c3d(tmp_path / "a.c3d")
    same_to_float32(rec, back)
    assert {-1.0, 0.0} <= set(np.unique(back.residuals)) and (back.residuals > 0).any()
    assert back.subjects == ("S1",) * 6


def test_more_than_255_points_round_trip(tmp_path: Path) -> None:
    """300 points: ezc3d puts labels 256-300 in POINT:LABELS2 (and DESCRIPTIONS2); our reader
    merges them back in order."""
    rec = make_recording(n_frames=8, n_points=300)
    path = tmp_path / "many.c3d"
    write_c3d(path, rec)
    params = ezc3d.c3d(str(path))["parameters"]["POINT"]
    assert len(params["LABELS"]["value"]) == 255 and len(params["LABELS2"]["value"]) == 45
    assert "DESCRIPTIONS2" in params
    back = read_c3d(path)
    assert back.n_points == 300
    same_to_float32(rec, back)


def test_labels2_from_another_writer_are_merged(tmp_path: Path) -> None:
    """A file whose 260 labels were split into LABELS and LABELS2 by ezc3d reads as 260 labels."""
    labels = [f"P{i}" for i in range(260)]
    back = read_c3d(_ezc3d_file(tmp_path / "l2.c3d", labels))
    assert list(back.labels) == labels


def test_more_than_65535_frames_round_trip(tmp_path: Path) -> None:
    """70,000 frames: the header's 16-bit count saturates; our writer sets
    TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD and POINT:LONG_FRAMES and our reader uses them."""
    rec = make_recording(n_frames=70_000, n_points=2, seed=3)
    path = tmp_path / "long.c3d"
    write_c3d(path, rec)
    trial = ezc3d.c3d(str(path))["parameters"]["TRIAL"]
    assert list(trial["ACTUAL_END_FIELD"]["value"]) == [70_000 & 0xFFFF, 1]
    back = read_c3d(path)
    assert back.n_frames == 70_000
    same_to_float32(rec, back)


def test_writer_appends_blocks_in_bounded_memory(tmp_path: Path) -> None:
    """C3DWriter: frames given in blocks of any size read back as the whole recording, past
    65,535 frames too; the frame counts are set in the header and parameters."""
    rec = make_recording(n_frames=66_000, n_points=3, seed=5)
    path = tmp_path / "blocks.c3d"
    with C3DWriter(path, rec.labels, rec.rate, rec.n_frames, residual_scale=0.25) as w:
        for a, b in ((0, 1), (1, 40_000), (40_000, 65_535), (65_535, 66_000)):
            w.write(rec.positions[a:b], rec.residuals[a:b])
    back = read_c3d(path)
    assert back.n_frames == 66_000
    same_to_float32(rec, back)
    short = make_recording(n_frames=30, n_points=4, seed=6)
    with C3DWriter(tmp_path / "s.c3d", short.labels, short.rate, 30, residual_scale=0.25) as w:
        for t in range(30):
            w.write(short.positions[t : t + 1], short.residuals[t : t + 1])
    assert ezc3d.c3d(str(tmp_path / "s.c3d"))["header"]["points"]["last_frame"] == 29
    same_to_float32(short, read_c3d(tmp_path / "s.c3d"))


def test_writer_never_leaves_a_partial_file(tmp_path: Path) -> None:
    """A C3DWriter given too few or too many frames, or bad data, says what was wrong; the file
    already at the target stays as it was and no temporary file is left."""
    rec = make_recording(n_frames=10, n_points=2)
    target = tmp_path / "keep.c3d"
    target.write_bytes(b"old content")
    w = C3DWriter(target, rec.labels, rec.rate, 10)
    w.write(rec.positions[:4], rec.residuals[:4])
    with pytest.raises(InputError, match="11 frames would exceed the 10 declared"):
        w.write(rec.positions[:7], rec.residuals[:7])
    with pytest.raises(InputError, match="shape"):
        w.write(rec.positions[:1, :1], rec.residuals[:1, :1])
    bad = rec.positions[:1].copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(InputError, match="infinities"):
        w.write(bad, rec.residuals[:1])
    with pytest.raises(InputError, match="4 frames written of the 10 declared"):
        w.close()
    with pytest.raises(ValueError, match="boom"), C3DWriter(target, rec.labels, rec.rate, 10):
        raise ValueError("boom")
    with pytest.raises(InputError, match="at least 1"):
        C3DWriter(target, rec.labels, rec.rate, 0)
    assert target.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.c3d"]


def test_long_file_without_parameters_uses_file_size(tmp_path: Path) -> None:
    """Vicon style: header last frame 65535 and no extended parameters; the frames run to the
    end of the data, so the file size gives the count."""
    rec = make_recording(n_frames=66_000, n_points=1, seed=4)
    path = tmp_path / "vicon_long.c3d"
    write_c3d(path, rec)
    raw = bytearray(path.read_bytes())
    for name in (b"ACTUAL_START_FIELD", b"ACTUAL_END_FIELD", b"LONG_FRAMES"):
        i = raw.index(name)
        raw[i : i + len(name)] = b"X" * len(name)  # rename them out of the way
    path.write_bytes(bytes(raw))
    assert read_c3d(path).n_frames == 66_000


def test_empty_and_duplicate_labels(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """An empty label becomes *N (its channel index); duplicates become LFHD, LFHD_2, LFHD_3
    (skipping a name already taken) and each rename is logged on mocaplabel.io."""
    path = _ezc3d_file(tmp_path / "dup.c3d", ["LFHD", "", "LFHD", "LFHD_2", "LFHD"])
    with caplog.at_level(logging.WARNING, logger="mocaplabel.io"):
        rec = read_c3d(path)
    assert rec.labels == ("LFHD", "*1", "LFHD_3", "LFHD_2", "LFHD_4")
    assert {r.name for r in caplog.records} == {"mocaplabel.io"}
    assert sum("renamed" in r.getMessage() for r in caplog.records) == 2


def test_subject_prefix_in_labels(tmp_path: Path) -> None:
    """Labels carrying Subject:Marker give each channel its subject."""
    rec = read_c3d(_ezc3d_file(tmp_path / "p.c3d", ["Ann:LFHD", "Ann:RFHD", "Bob:LFHD", "*3"]))
    assert rec.subjects == ("Ann", "Ann", "Bob", "")
    assert rec.subject_names() == ("Ann", "Bob")


def test_vicon_label_prefixes_applied(tmp_path: Path) -> None:
    """SUBJECTS:USES_PREFIXES = 1 with one LABEL_PREFIXES entry but unprefixed labels: the
    prefix is applied to the named markers, not to unlabeled *N channels."""
    subjects = {"USES_PREFIXES": (2, np.array([1])), "LABEL_PREFIXES": (-1, ["Nick01:"])}
    path = _ezc3d_file(tmp_path / "v.c3d", ["LFHD", "RFHD", "*2"], SUBJECTS=subjects)
    assert read_c3d(path).labels == ("Nick01:LFHD", "Nick01:RFHD", "*2")


def test_uses_prefixes_zero_leaves_labels(tmp_path: Path) -> None:
    """SUBJECTS:USES_PREFIXES = 0 (Plug-in Gait files) means the labels stay unprefixed."""
    subjects = {"USES_PREFIXES": (2, np.array([0])), "NAMES": (-1, ["football"])}
    path = _ezc3d_file(tmp_path / "v0.c3d", ["LFHD", "RFHD"], SUBJECTS=subjects)
    assert read_c3d(path).labels == ("LFHD", "RFHD")


@pytest.mark.parametrize(("units", "factor"), [("m", 1000.0), ("cm", 10.0), ("mm", 1.0), ("", 1.0)])
def test_point_units(tmp_path: Path, units: str, factor: float) -> None:
    """POINT:UNITS m and cm are converted to millimetres; mm and empty units are left alone."""
    rec = read_c3d(_ezc3d_file(tmp_path / "u.c3d", ["A", "B"], units=units))
    stored = np.asarray(np.arange(1, 31).reshape(3, 2, 5) / 1000.0, dtype=np.float32)
    expected = stored.astype(np.float64).transpose(2, 1, 0)
    np.testing.assert_allclose(rec.positions, expected * factor, rtol=1e-6)


def test_unknown_units_rejected(tmp_path: Path) -> None:
    """POINT:UNITS 'furlong' is a FileFormatError naming the units."""
    with pytest.raises(FileFormatError, match="furlong"):
        read_c3d(_ezc3d_file(tmp_path / "f.c3d", ["A"], units="furlong"))


def test_all_zero_point_is_a_gap(tmp_path: Path) -> None:
    """A point stored as exactly (0, 0, 0) with a valid residual reads as missing."""
    pos = np.ones((3, 2, 3))
    pos[1, 0] = 0.0
    write_c3d(tmp_path / "z.c3d", Recording(("A", "B"), pos, 50.0))
    rec = read_c3d(tmp_path / "z.c3d")
    assert np.isnan(rec.positions[1, 0]).all() and rec.residuals[1, 0] == -1.0
    assert np.isfinite(rec.positions[1, 1]).all()


def test_arbitrary_residuals_keep_their_class(tmp_path: Path) -> None:
    """Residuals off any 8-bit grid are quantised (C3D stores one byte) but a measured point
    stays measured (> 0), a recovered one 0 and a missing one -1."""
    res = np.array([[0.001, 3.14159, 0.0, -1.0, 250.7]])
    rec = Recording(tuple("ABCDE"), np.ones((1, 5, 3)), 100.0, res)
    write_c3d(tmp_path / "q.c3d", rec)
    back = read_c3d(tmp_path / "q.c3d").residuals[0]
    assert back[0] > 0 and back[1] == pytest.approx(3.14159, abs=0.5) and back[4] > 250
    assert back[2] == 0.0 and back[3] == -1.0


def test_write_rejects_unwritable_labels(tmp_path: Path) -> None:
    """Labels that could not come back unchanged (duplicate, empty, non-ASCII) are refused with
    InputError, and nothing is written."""
    pos = np.ones((2, 2, 3))
    for labels in [("A", "A"), ("A", ""), ("A", "é")]:
        with pytest.raises(InputError):
            write_c3d(tmp_path / "bad.c3d", Recording(labels, pos, 100.0))
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_target_untouched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """If writing fails half-way the old file stays as it was and no temporary file is left."""
    target = tmp_path / "keep.c3d"
    target.write_bytes(b"old content")

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(ezc3d.c3d, "write", boom)
    with pytest.raises(FileFormatError, match=r"keep\.c3d"):
        write_c3d(target, make_recording())
    assert target.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.c3d"]


def test_write_to_missing_folder(tmp_path: Path) -> None:
    """Writing into a folder that does not exist is a FileFormatError naming the file."""
    with pytest.raises(FileFormatError, match="nowhere"):
        write_c3d(tmp_path / "nowhere" / "x.c3d", make_recording())


# --- damaged files ---------------------------------------------------------------------------


@pytest.fixture
def good_c3d(tmp_path: Path) -> bytes:
    path = tmp_path / "good.c3d"
    write_c3d(path, make_recording(n_frames=40, n_points=5))
    return path.read_bytes()


@pytest.mark.parametrize("keep", [0, 1, 100, 511, 512, 515, 1500, 2048, -1000, -600])
def test_truncated_file(tmp_path: Path, good_c3d: bytes, keep: int) -> None:
    """A C3D cut anywhere in its header, parameters or data (a negative ``keep`` counts from the
    end; the last 512-byte block is at most padding) raises FileFormatError naming the file."""
    path = tmp_path / "cut.c3d"
    path.write_bytes(good_c3d[:keep])
    with pytest.raises(FileFormatError, match=r"cut\.c3d"):
        read(path)


def test_garbage_bytes(tmp_path: Path) -> None:
    """Random bytes named .c3d are not a C3D file."""
    path = tmp_path / "noise.c3d"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(FileFormatError, match=r"noise\.c3d"):
        read(path)


def test_text_file_named_c3d(tmp_path: Path) -> None:
    """A text file with a .c3d suffix is rejected with a message naming it."""
    path = tmp_path / "notes.c3d"
    path.write_text("these are not markers\n" * 100)
    with pytest.raises(FileFormatError, match=r"notes\.c3d.*not a C3D"):
        read(path)


def test_missing_file(tmp_path: Path) -> None:
    """A missing file is a FileFormatError (not an OSError) naming it."""
    with pytest.raises(FileFormatError, match=r"absent\.c3d") as info:
        read(tmp_path / "absent.c3d")
    assert isinstance(info.value.__cause__, OSError)


def _patch_param_type(raw: bytes, name: bytes, new_type: int) -> bytes:
    """Change the stored type code of the first parameter called ``name``."""
    i = raw.index(name)
    type_at = i + len(name) + 2  # after the name comes the 2-byte offset, then the type
    out = bytearray(raw)
    out[type_at] = new_type & 0xFF
    return bytes(out)


def test_wrong_parameter_type(tmp_path: Path, good_c3d: bytes) -> None:
    """POINT:LABELS stored as a byte array instead of text is rejected, naming the parameter."""
    path = tmp_path / "types.c3d"
    path.write_bytes(_patch_param_type(good_c3d, b"LABELS", 1))
    with pytest.raises(FileFormatError, match="POINT:LABELS"):
        read(path)


def test_unknown_parameter_type_code(tmp_path: Path, good_c3d: bytes) -> None:
    """A parameter type code that is not -1, 1, 2 or 4 is rejected before ezc3d sees it."""
    path = tmp_path / "code.c3d"
    path.write_bytes(_patch_param_type(good_c3d, b"RATE", 3))
    with pytest.raises(FileFormatError, match="type code 3"):
        read(path)


def test_overlapping_parameter_records(tmp_path: Path, good_c3d: bytes) -> None:
    """A description length that runs into the next record (ezc3d would loop forever on it) is
    a FileFormatError."""
    raw = bytearray(good_c3d)
    i = raw.index(b"RATE")  # the byte before a record is the previous description length
    raw[i - 3] = 250
    path = tmp_path / "overlap.c3d"
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match=r"overlap\.c3d"):
        read(path)


def test_unsupported_suffix(tmp_path: Path) -> None:
    """read() dispatches on the suffix; anything but .c3d/.trc is a FileFormatError."""
    with pytest.raises(FileFormatError, match="unsupported file type"):
        read(tmp_path / "x.bvh")


# --- property ------------------------------------------------------------------------------


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    n_frames=st.integers(1, 40),
    n_points=st.integers(1, 12),
    seed=st.integers(0, 2**32 - 1),
    rate=st.sampled_from([30.0, 60.0, 100.0, 119.88, 120.0, 240.0]),
    subject=st.sampled_from(["", "S", "Ann_2"]),
)
def test_round_trip_property(
    tmp_path: Path, n_frames: int, n_points: int, seed: int, rate: float, subject: str
) -> None:
    """Any small recording with float32 positions, gaps and grid residuals round-trips exactly."""
    rec = make_recording(n_frames, n_points, seed, subject, rate)
    write_c3d(tmp_path / "h.c3d", rec)
    same_to_float32(rec, read_c3d(tmp_path / "h.c3d"))
