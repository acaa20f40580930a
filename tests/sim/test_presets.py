"""Preset scenes: the synthetic default and the issue's real evaluation sets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.errors import InputError
from mocaplabel.sim.degrade import hidden_fraction
from mocaplabel.sim.presets import (
    CLOUTHIER62,
    CMU_HDM05_FIVE,
    VICON53,
    named_scene,
    real_scene,
    scene_names,
    synthetic_scene,
)
from mocaplabel.sim.scene import GHOST, Scene
from tests.conftest import require_shared


def _io_available() -> None:
    try:
        import mocaplabel.io as io
    except ImportError as exc:  # pragma: no cover - only before mocaplabel.io exists
        pytest.skip(f"mocaplabel.io is not importable yet ({exc})")
    if not hasattr(io, "read"):  # pragma: no cover
        pytest.skip("mocaplabel.io has no read() yet")


def _min_inter_subject(scene: Scene, frames: np.ndarray) -> np.ndarray:
    ms = scene.marker_subject
    out = []
    for t in frames:
        x = scene.truth[t]
        d = np.linalg.norm(x[:, None] - x[None], axis=2)
        d[ms[:, None] == ms[None, :]] = np.inf
        out.append(np.nanmin(d))
    return np.array(out)


def test_scene_names() -> None:
    """The named scenes are the synthetic one and the issue's three real sets."""
    assert scene_names() == ("synthetic", "cmu-hdm05", "vicon53", "clouthier62")


def test_synthetic_scene_defaults() -> None:
    """The default synthetic scene: five people of different heights, ~3% occluded, ~1 ghost
    per frame, clean and apart at the start, interpenetrating later."""
    s = synthetic_scene(n_frames=600)
    assert len(s.subjects) == 5 and s.n_frames == 600 and s.rate == 120.0
    assert s.n_markers == 5 * 45
    assert hidden_fraction(s) == pytest.approx(0.03, abs=0.01)
    assert (s.point_marker == GHOST).sum(axis=1).mean() == pytest.approx(1.0, rel=0.3)
    assert s.visible[:50].all() and (s.point_marker[:50] != GHOST).all()
    heights = [np.nanmax(s.truth[0, s.marker_subject == k, 2]) for k in range(5)]
    assert max(heights) - min(heights) > 150.0
    mins = _min_inter_subject(s, np.arange(0, 600, 10))
    assert mins[:6].min() > 500.0
    assert mins.min() < 100.0
    again = synthetic_scene(n_frames=600)
    assert np.array_equal(s.points, again.points, equal_nan=True)


def test_synthetic_scene_downsampled_keeps_a_long_clean_start() -> None:
    """At 30 Hz the subjects still stay apart during the first 50 (clean) output frames."""
    s = synthetic_scene(3, n_frames=1200, downsample=4, seed=2)
    assert s.n_frames == 300 and s.rate == 30.0
    assert _min_inter_subject(s, np.arange(50)).min() > 500.0
    assert s.visible[:50].all()


def test_rates_share_one_motion() -> None:
    """With one seed, the 120 and 30 Hz scenes show the same motion (truth down-sampled)."""
    full = synthetic_scene(3, n_frames=720, seed=4)
    quarter = synthetic_scene(3, n_frames=720, downsample=4, seed=4)
    assert np.array_equal(quarter.truth, full.truth[::4])


def test_named_scene_synthetic_and_errors(tmp_path: Path) -> None:
    """named_scene builds the synthetic scene without data and reports unknown or missing sets."""
    s = named_scene("synthetic", None, n_subjects=2, n_frames=300)
    assert len(s.subjects) == 2
    with pytest.raises(InputError, match="unknown scene"):
        named_scene("nope", tmp_path)
    with pytest.raises(InputError, match="not found"):
        named_scene("vicon53", tmp_path)
    with pytest.raises(InputError, match="too short"):
        synthetic_scene(n_frames=100)


def test_evaluation_sets_name_real_files() -> None:
    """The three evaluation sets name files that exist in the shared recordings."""
    folder = require_shared()
    for name in (*CMU_HDM05_FIVE, *VICON53, *CLOUTHIER62):
        assert (folder / name).is_file(), name
    assert len(CMU_HDM05_FIVE) == 5


def test_real_scene_cmu_hdm05_five() -> None:
    """Five different real performers, upright, meeting like the synthetic ones."""
    folder = require_shared()
    _io_available()
    s = real_scene([folder / f for f in CMU_HDM05_FIVE], n_frames=300)
    assert len(s.subjects) == 5 and len({x.lower() for x in s.subjects}) == 5
    assert s.n_markers == 5 * 41 and s.n_frames == 300
    assert _min_inter_subject(s, np.arange(0, 50, 5)).min() > 500.0
    assert _min_inter_subject(s, np.arange(150, 300, 10)).min() < 100.0


@pytest.mark.parametrize("name", ["vicon53", "clouthier62"])
def test_real_scenes_with_repeated_performers(name: str) -> None:
    """The 53- and 62-marker sets make five subjects from one or two performers, with
    unique names and copies that do not move in lock-step."""
    folder = require_shared()
    _io_available()
    s = named_scene(name, folder, n_frames=300)
    assert len(s.subjects) == 5 and len(set(s.subjects)) == 5
    n_files = len(VICON53 if name == "vicon53" else CLOUTHIER62)
    ms = s.marker_subject
    # The first copy of performer 0 (time-shifted, maybe mirrored) is not the original.
    original, copy = s.truth[:, ms == 0], s.truth[:, ms == n_files]
    assert original.shape == copy.shape
    rel_o = original - np.nanmean(original, axis=1, keepdims=True)
    rel_c = copy - np.nanmean(copy, axis=1, keepdims=True)
    assert np.nanmax(np.abs(rel_o - rel_c)) > 100.0


def test_real_scene_parameter_type() -> None:
    """real_scene takes the same keyword parameters as synthetic_scene."""
    with pytest.raises(InputError):
        real_scene([])
