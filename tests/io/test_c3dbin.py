"""The numpy point-block decoder agrees with ezc3d and follows the C3D residual layout."""

from __future__ import annotations

import json
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from mocaplabel.io import _c3dbin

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
