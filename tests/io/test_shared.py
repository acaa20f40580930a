"""Every real recording in ../shared/data/mocap reads as its manifest says, and round-trips."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mocaplabel.io import read, write_c3d, write_trc

from ..conftest import SHARED_MOCAP, require_shared
from ._make import same_to_float32


def _names() -> list[str]:
    path = SHARED_MOCAP / "manifest.json"
    if not path.is_file():
        return ["(shared data absent)"]
    return sorted(json.loads(path.read_text()))


@pytest.mark.parametrize("name", _names())
def test_reads_as_manifest_says(name: str, manifest: dict[str, Any]) -> None:
    """Frame count, rate, number of point channels, every label (in order) and the gap fraction
    of labeled markers match manifest.json."""
    folder = require_shared()
    entry = manifest[name]
    rec = read(folder / name)
    assert rec.n_frames == entry["frames"]
    assert rec.rate == float(entry["rate"])
    assert rec.n_points == entry["n_points"]
    if "all_point_labels" in entry:
        assert list(rec.labels) == entry["all_point_labels"]
    assert rec.positions.shape == (entry["frames"], entry["n_points"], 3)
    expected_gap = entry.get("gap_fraction_labeled", entry.get("gap_fraction"))
    labeled = rec.labeled
    if labeled.any():
        gap = float(np.isnan(rec.positions[:, labeled, 0]).mean())
        assert gap == pytest.approx(expected_gap, abs=1e-3)
    # NaN marks exactly the samples flagged missing.
    np.testing.assert_array_equal(np.isnan(rec.positions).any(axis=2), rec.residuals < 0)


def test_gappy_vicon_file_has_nan_gaps(shared_mocap: Path) -> None:
    """vicon53_nick_freeform_001 has real occlusion gaps and one marker missing throughout."""
    rec = read(shared_mocap / "vicon53_nick_freeform_001.c3d")
    missing = np.isnan(rec.positions).all(axis=2)
    assert 0.06 < missing.mean() < 0.07
    assert missing.all(axis=0).sum() == 1
    assert rec.subject_names() == ("Nick01",)


def test_trc_in_metres_is_converted(shared_mocap: Path) -> None:
    """opencap DJ1.trc is in metres: positions come back in millimetres (a body is ~1-2 m)."""
    rec = read(shared_mocap / "opencap_subject4_DJ1.trc")
    height = np.nanmax(rec.positions[..., 1]) - np.nanmin(rec.positions[..., 1])
    assert 1000 < height < 2500


@pytest.mark.parametrize("name", _names())
def test_round_trip_c3d_and_trc(name: str, tmp_path: Path) -> None:
    """Writing then reading gives back labels, rate, positions and (C3D) residuals exactly to
    float32; TRC keeps labels, rate, positions and the NaN pattern."""
    folder = require_shared()
    rec = read(folder / name)
    write_c3d(tmp_path / "copy.c3d", rec)
    same_to_float32(rec, read(tmp_path / "copy.c3d"))
    write_trc(tmp_path / "copy.trc", rec)
    back = read(tmp_path / "copy.trc")
    assert back.labels == rec.labels and back.rate == rec.rate
    np.testing.assert_array_equal(np.float32(back.positions), np.float32(rec.positions))
