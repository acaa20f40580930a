"""The numpy point-block decoder agrees with ezc3d and follows the C3D residual layout."""

from __future__ import annotations

import json
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from mocaplabel.errors import FileFormatError
from mocaplabel.io import _c3dbin, read_c3d

from ..conftest import SHARED_MOCAP, require_shared


def _c3d_names() -> list[str]:
    path = SHARED_MOCAP / "manifest.json"
    if not path.is_file():
        return ["(shared data absent)"]
    return sorted(x for x in json.loads(path.read_text()) if x.endswith(".c3d"))


@pytest.mark.parametrize("name", _c3d_names())
def test_positions_match_ezc3d(name: str) -> None:
    """Our decoder gives exactly ezc3d's coordinates and invalid pattern (Intel and DEC, float
    and integer files), so the two readers see the same points."""
    path = require_shared() / name
    layout = _c3dbin.inspect(path)
    ours, _ = _c3dbin.read_points(path, layout, layout.n_frames())
    theirs = np.transpose(ezc3d.c3d(str(path))["data"]["points"][:3], (2, 1, 0))
    np.testing.assert_array_equal(ours, theirs)


def test_residual_is_low_byte_camera_mask_high_byte(tmp_path: Path) -> None:
    """A float-format fourth word 0x0305 (cameras 0b11, residual byte 5) decodes to
    5 x |POINT:SCALE|, and -1 to a missing point, as the C3D standard lays the word out."""
    from mocaplabel.io import Recording, write_c3d

    rec = Recording(("A", "B"), np.ones((2, 2, 3)), 100.0, np.array([[0.5, 1.0], [0.5, 1.0]]))
    path = tmp_path / "r.c3d"
    write_c3d(path, rec, residual_scale=0.1)
    layout = _c3dbin.inspect(path)
    raw = bytearray(path.read_bytes())
    word = np.array([0x0305, -1], dtype="<f4").tobytes()
    start = layout.data_offset + 12
    raw[start : start + 4] = word[:4]
    raw[start + 16 : start + 20] = word[4:]
    path.write_bytes(bytes(raw))
    pos, res = _c3dbin.read_points(path, layout, 2)
    assert res[0, 0] == pytest.approx(0.5, rel=1e-6)
    assert res[0, 1] == -1.0 and np.isnan(pos[0, 1]).all()


def test_dec_float_conversion() -> None:
    """VAX F-floats (DEC processor) decode to the IEEE value: 1.0 is stored as 0x4080 0x0000."""
    raw = np.array([0x4080, 0x0000, 0xC0C0, 0x0000, 0, 0], dtype="<u2").tobytes()
    np.testing.assert_array_equal(_c3dbin.decode_floats(raw, _c3dbin.DEC), [1.0, -1.5, 0.0])


# Found by the fuzzer (fuzz/crashes/recording): damaged parameter sections that ezc3d 1.7 cannot
# survive are refused by our own walk first, so ezc3d never sees them.
def _written_c3d(tmp_path: Path) -> bytearray:
    from mocaplabel.io import Recording, write_c3d

    path = tmp_path / "r.c3d"
    write_c3d(path, Recording(("A:X", "A:Y"), np.ones((3, 2, 3)), 100.0))
    return bytearray(path.read_bytes())


def _record(raw: bytearray, name: bytes) -> int:
    """Where the body (after the name and the offset) of the named record starts."""
    at = raw.find(name, _c3dbin.BLOCK)
    assert at > 0
    return at + len(name) + 2


def test_text_parameter_without_dimensions_is_refused(tmp_path: Path) -> None:
    """A text parameter with no dimensions made ezc3d die of a segfault (the whole process)."""
    raw = _written_c3d(tmp_path)
    body = _record(raw, b"CONTACT")
    raw[body + 1 : body + 4] = b"\x00p\x00"  # no dimensions, one character, no description
    path = tmp_path / "bad.c3d"
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="CONTACT is text with no dimensions"):
        _c3dbin.inspect(path)
    with pytest.raises(FileFormatError, match=r"bad\.c3d"):
        read_c3d(path)


@pytest.mark.parametrize("key", [("POINT", "USED"), ("POINT", "RATE"), ("ANALOG", "USED")])
def test_parameter_without_value_is_refused(tmp_path: Path, key: tuple[str, str]) -> None:
    """POINT:USED (and the other parameters ezc3d reads a value of) with no value, a dimension
    of 0, made ezc3d die of a segfault."""
    raw = _written_c3d(tmp_path)
    param = _c3dbin.inspect(tmp_path / "r.c3d").parameters[key]
    assert param.dims == ()
    at, size = param.offset - 2, len(param.data)  # type, no dimensions, the value
    raw[at + 1 : at + 4] = bytes([1, 0, size - 1])  # one dimension of 0, a description instead
    path = tmp_path / "bad.c3d"
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match=f"parameter {key[0]}:{key[1]} has no value"):
        _c3dbin.inspect(path)


@pytest.mark.parametrize("record", [b"POINT", b"CONTACT"])
def test_description_longer_than_127_is_refused(tmp_path: Path, record: bytes) -> None:
    """ezc3d reads a description's length as a signed byte: 252 made it allocate and fill
    12 GB for a 1.6 kB file. A group's or a parameter's description is at most 127 long."""
    raw = _written_c3d(tmp_path)
    body = _record(raw, record)
    if record == b"CONTACT":  # text of one dimension: type, 1, length, text, description
        assert raw[body : body + 2] == b"\xff\x01"
        body += 3 + raw[body + 2]
    raw[body] = 200
    path = tmp_path / "bad.c3d"
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="is 200 characters long"):
        _c3dbin.inspect(path)


def test_damaged_floats_read_without_warning(tmp_path: Path) -> None:
    """A float file's fourth word of +inf and a coordinate that is a signalling NaN (damage)
    cast without a RuntimeWarning (the test suite turns those into errors): the first point
    stays, the second is missing."""
    from mocaplabel.io import Recording, write_c3d

    path = tmp_path / "r.c3d"
    write_c3d(path, Recording(("A", "B"), np.ones((2, 2, 3)), 100.0))
    layout = _c3dbin.inspect(path)
    raw = bytearray(path.read_bytes())
    start = layout.data_offset + 12
    raw[start : start + 4] = np.array([np.inf], "<f4").tobytes()
    raw[start + 4 : start + 8] = np.array([0x7FBC3F80], "<u4").tobytes()  # a signalling NaN
    path.write_bytes(bytes(raw))
    pos, res = _c3dbin.read_points(path, layout, 2)
    assert np.isfinite(pos[0, 0]).all() and res[0, 0] >= 0
    assert np.isnan(pos[0, 1, 0])
