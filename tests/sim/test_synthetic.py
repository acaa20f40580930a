"""Synthetic subjects: the skeleton's rigid segments, the marker set and every motion."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.errors import InputError
from mocaplabel.sim.skeleton import MARKER_NAMES, MARKERS, SEGMENTS, euler_matrices
from mocaplabel.sim.synthetic import MOTIONS, synthetic_subject


def _pair_distances(pos: np.ndarray, i: int, j: int) -> np.ndarray:
    return np.linalg.norm(pos[:, i] - pos[:, j], axis=1)


def test_skeleton_has_about_fifteen_segments_and_forty_markers() -> None:
    """The body has ~15 segments and ~40 markers with Plug-in-Gait/CMU names, mostly 3+ each."""
    assert 14 <= len(SEGMENTS) <= 16
    assert 38 <= len(MARKERS) <= 48
    expected = "LFHD RBHD C7 T10 CLAV STRN RBAK LSHO LELB LWRA RFIN LASI RPSI LTHI RKNE LTIB"
    for name in (*expected.split(), "RANK", "LHEE", "RTOE", "LMT5"):
        assert name in MARKER_NAMES
    per_segment = np.bincount([m.segment for m in MARKERS], minlength=len(SEGMENTS))
    assert (per_segment >= 3).sum() >= 11
    assert len(set(MARKER_NAMES)) == len(MARKER_NAMES)


def test_euler_matrices_are_rotations() -> None:
    """Joint rotation matrices are orthonormal with determinant +1."""
    rng = np.random.default_rng(0)
    r = euler_matrices(rng.uniform(-np.pi, np.pi, (50, 3)))
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_markers_on_one_segment_are_rigid_and_joints_move() -> None:
    """Pair distances within a segment are constant (sd < 1e-6 mm); across a joint they vary."""
    pos = np.concatenate(
        [synthetic_subject("A", m, n_frames=400, seed=3).positions for m in MOTIONS]
    )
    segment = np.array([m.segment for m in MARKERS])
    for s in range(len(SEGMENTS)):
        idx = np.flatnonzero(segment == s)
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                assert _pair_distances(pos, idx[a], idx[b]).std() < 1e-6
    names = list(MARKER_NAMES)
    for m1, m2 in (("LUPA", "LWRA"), ("LTHI", "LANK"), ("LASI", "CLAV"), ("RKNE", "RTOE")):
        assert _pair_distances(pos, names.index(m1), names.index(m2)).std() > 5.0


@pytest.mark.parametrize("motion", MOTIONS)
def test_every_motion_runs(motion: str) -> None:
    """Each motion gives finite, labeled trajectories of an upright person on the floor."""
    rec = synthetic_subject("Zoe", motion, n_frames=480, rate=120.0, seed=1)
    assert rec.positions.shape == (480, len(MARKERS), 3)
    assert np.isfinite(rec.positions).all()
    assert rec.labels[0] == "Zoe:LFHD" and rec.subject_names() == ("Zoe",)
    assert rec.rate == 120.0
    z = rec.positions[..., 2]
    assert z.min() > -1.0 and z.min(axis=1).max() < 80.0  # feet on the floor
    assert z.max() < 2300.0


def test_speeds_are_realistic() -> None:
    """Walking moves the body at ~1.2 m/s; waving hands reach ~3 m/s but not much more."""
    walk = synthetic_subject("W", "walk", n_frames=1200, seed=2)
    centre = walk.positions[..., :2].mean(axis=1)
    speed = np.linalg.norm(centre[-1] - centre[0]) / walk.duration
    assert 1000.0 < speed < 1400.0
    wave = synthetic_subject("V", "wave", n_frames=1200, seed=2)
    v = np.linalg.norm(np.diff(wave.positions, axis=0), axis=2) * wave.rate
    assert 2000.0 < v.max() < 4000.0


def test_height_scales_the_body() -> None:
    """A taller subject has its head markers proportionally higher."""
    head = MARKER_NAMES.index("LFHD")
    short = synthetic_subject("S", "reach", n_frames=60, height_mm=1550.0).positions
    tall = synthetic_subject("T", "reach", n_frames=60, height_mm=1950.0).positions
    ratio = tall[:, head, 2].mean() / short[:, head, 2].mean()
    assert ratio == pytest.approx(1950.0 / 1550.0, rel=0.06)
    assert 1500.0 < synthetic_subject("M", "reach", n_frames=10).positions[0, head, 2] < 1750.0


def test_seeded_variation() -> None:
    """The same seed gives the same recording; another seed gives a different body and motion."""
    a = synthetic_subject("A", "walk", n_frames=100, seed=5)
    b = synthetic_subject("A", "walk", n_frames=100, seed=5)
    c = synthetic_subject("A", "walk", n_frames=100, seed=6)
    assert np.array_equal(a.positions, b.positions)
    assert not np.allclose(a.positions, c.positions)


@pytest.mark.parametrize(
    "kwargs",
    [{"motion": "fly"}, {"n_frames": 0}, {"rate": 0.0}, {"height_mm": 100.0}, {"name": "a:b"}],
)
def test_bad_arguments_raise_input_error(kwargs: dict[str, object]) -> None:
    """Unknown motions, empty lengths, bad rates, heights or names are the caller's error."""
    args: dict[str, object] = {"name": "A", **kwargs}
    with pytest.raises(InputError):
        synthetic_subject(**args)  # type: ignore[arg-type]
