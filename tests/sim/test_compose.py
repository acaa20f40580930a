"""Scene composition: placement, approach, time extension, resampling, axes and names."""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np
import pytest

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording
from mocaplabel.sim.compose import (
    compose,
    extend,
    mirror_left_right,
    recentre,
    resample,
    to_z_up,
    vertical_axis,
)
from mocaplabel.sim.synthetic import synthetic_subject

MOTIONS = ("walk", "wave", "reach", "crouch", "turn")
HEIGHTS = (1750.0, 1600.0, 1880.0, 1680.0, 1810.0)


@lru_cache(maxsize=1)
def _subjects() -> tuple[Recording, ...]:
    return tuple(
        synthetic_subject(f"P{k}", m, n_frames=1200, height_mm=h, seed=k)
        for k, (m, h) in enumerate(zip(MOTIONS, HEIGHTS, strict=True))
    )


@lru_cache(maxsize=1)
def _scene() -> Recording:
    return compose(_subjects(), seed=1)


def _per_subject(rec: Recording, k: int) -> np.ndarray:
    return rec.positions.reshape(rec.n_frames, k, -1, 3)


def _min_inter_subject(pos: np.ndarray) -> np.ndarray:
    """Smallest distance between markers of different subjects, per frame."""
    out = np.full(pos.shape[0], np.inf)
    for a, b in combinations(range(pos.shape[1]), 2):
        d = np.linalg.norm(pos[:, a, :, None] - pos[:, b, None, :], axis=-1).min(axis=(1, 2))
        out = np.minimum(out, d)
    return out


def _neighbour_centre_distance(pos: np.ndarray) -> np.ndarray:
    """Smallest distance between two subjects' horizontal centres, per frame."""
    centre = pos[..., :2].mean(axis=2)
    d = [np.linalg.norm(centre[:, a] - centre[:, b], axis=1) for a, b in combinations(range(5), 2)]
    return np.min(d, axis=0)


def test_labels_and_shape() -> None:
    """Every subject's markers appear once as ``Name:Marker``; length and rate as the sources."""
    scene = _scene()
    assert scene.n_frames == 1200 and scene.rate == 120.0
    assert scene.subject_names() == ("P0", "P1", "P2", "P3", "P4")
    assert scene.n_points == sum(r.n_points for r in _subjects())


def test_subjects_start_far_apart() -> None:
    """No two subjects' markers come within 500 mm during the first 50 frames (first 1 s)."""
    pos = _per_subject(_scene(), 5)
    assert _min_inter_subject(pos[:120:5]).min() > 500.0
    assert _min_inter_subject(pos[:50]).min() > 500.0


def test_subjects_reach_the_closest_approach_and_overlap() -> None:
    """Neighbouring centres come to ~350 mm apart, where arms of neighbours interpenetrate."""
    pos = _per_subject(_scene(), 5)
    centre_d = _neighbour_centre_distance(pos)
    close = centre_d < 450.0
    assert close.mean() > 0.25  # holds there a while
    assert np.median(centre_d[close]) == pytest.approx(350.0, abs=40.0)
    frames = np.flatnonzero(close)[::10]
    assert _min_inter_subject(pos[frames]).min() < 100.0
    # ...and they part again before the end.
    assert centre_d[-1] > 1500.0


def test_closest_approach_parameter_is_honoured() -> None:
    """A larger closest approach keeps the subjects' centres correspondingly further apart."""
    rec = compose(_subjects(), closest_approach_mm=900.0, approach_time_s=1.0, seed=1)
    centre_d = _neighbour_centre_distance(_per_subject(rec, 5))
    assert centre_d.min() == pytest.approx(900.0, abs=60.0)


def test_mirror_extension_has_no_jumps() -> None:
    """Played forwards then backwards, a short recording gets longer without any jump: the
    largest per-frame marker displacement stays that of the source."""
    src = synthetic_subject("A", "walk", n_frames=150, seed=0)
    long = extend(src, 700, mode="mirror", offset=37)
    assert long.n_frames == 700
    step = np.linalg.norm(np.diff(long.positions, axis=0), axis=2).max()
    src_step = np.linalg.norm(np.diff(src.positions, axis=0), axis=2).max()
    assert step <= src_step + 1e-9
    rec = compose([src], n_frames=700)
    step = np.linalg.norm(np.diff(rec.positions, axis=0), axis=2).max()
    assert step <= 1.1 * src_step


def test_loop_extension_repeats() -> None:
    """Looping repeats the recording with its own period."""
    src = synthetic_subject("A", "reach", n_frames=100, seed=0)
    long = extend(src, 350, mode="loop")
    assert np.array_equal(long.positions[:100], long.positions[200:300])
    with pytest.raises(InputError):
        extend(src, 10, mode="bounce")


def test_resampling_120_to_60_keeps_gaps() -> None:
    """120 -> 60 Hz keeps every other frame; interpolated samples next to a gap stay missing."""
    src = synthetic_subject("A", "wave", n_frames=241, seed=0)
    half = resample(src, 60.0)
    assert half.n_frames == 121 and half.rate == 60.0
    assert np.array_equal(half.positions, src.positions[::2])
    pos = src.positions.copy()
    pos[10:13, 4] = np.nan
    gappy = Recording(src.labels, pos, 120.0)
    r80 = resample(gappy, 80.0)
    src_t = np.arange(r80.n_frames) * 1.5
    touches_gap = (np.floor(src_t) >= 10) & (np.floor(src_t) <= 12) | (np.ceil(src_t) == 10)
    assert np.isnan(r80.positions[touches_gap, 4]).all()
    assert np.isfinite(r80.positions[~touches_gap, 4]).all()
    # Halfway between two frames is the midpoint.
    assert np.allclose(r80.positions[1, 0], 0.5 * (pos[1, 0] + pos[2, 0]))


def test_compose_resamples_to_a_common_rate() -> None:
    """Recordings at different rates are brought to the requested rate."""
    a = synthetic_subject("A", "walk", n_frames=240, rate=240.0)
    b = synthetic_subject("B", "wave", n_frames=120, rate=120.0)
    rec = compose([a, b], rate=120.0)
    assert rec.rate == 120.0 and rec.n_frames == 120


def test_y_up_recordings_are_rotated_to_z_up() -> None:
    """A Y-up recording is detected and turned Z-up (head above feet), distances unchanged."""
    z_up = synthetic_subject("A", "reach", n_frames=50)
    assert vertical_axis(z_up) == (2, 1.0)
    p = z_up.positions
    y_up = Recording(z_up.labels, np.stack([p[..., 1], p[..., 2], p[..., 0]], axis=-1), 120.0)
    assert vertical_axis(y_up) == (1, 1.0)
    fixed = to_z_up(y_up)
    assert np.allclose(fixed.positions[..., 2], p[..., 2])
    head, toe = z_up.marker_names.index("LFHD"), z_up.marker_names.index("LTOE")
    assert (fixed.positions[:, head, 2] > fixed.positions[:, toe, 2] + 1000).all()
    # Unnamed markers: the axis of largest extent, pointing where most markers are.
    anon = Recording(tuple(f"A:M{i}" for i in range(p.shape[1])), y_up.positions, 120.0)
    assert vertical_axis(anon) == (1, 1.0)
    down = Recording(z_up.labels, p * np.array([1.0, -1.0, -1.0]), 120.0)
    assert vertical_axis(down) == (2, -1.0)
    assert np.allclose(to_z_up(down).positions, p)


def test_recentring_removes_drift_across_the_room() -> None:
    """A performer walking across the room stays near the origin; height is kept."""
    walk = synthetic_subject("A", "walk", n_frames=600, seed=0)
    centred = recentre(walk)
    centre = centred.positions[..., :2].mean(axis=1)
    assert np.abs(centre).max() < 60.0
    assert np.array_equal(centred.positions[..., 2], walk.positions[..., 2])


def test_names_are_unique_and_unlabeled_channels_dropped() -> None:
    """Duplicate subject names are de-duplicated; ``*N`` channels are not part of the scene;
    source gaps stay gaps."""
    a = synthetic_subject("Sam", "walk", n_frames=100)
    pos = np.concatenate([a.positions, np.zeros((100, 2, 3))], axis=1)
    pos[20:30, 3] = np.nan
    with_extra = Recording((*a.labels, "*0", "*1"), pos, 120.0)
    rec = compose([with_extra, a, a.with_subject("sam")])
    assert rec.subject_names() == ("Sam", "Sam_2", "sam_3")
    assert not any(label.startswith("*") for label in rec.labels)
    assert np.isnan(rec.positions[20:30, 3]).all() and np.isfinite(rec.positions[:20, 3]).all()
    named = compose([a, a], names=["X", "Y"])
    assert named.subject_names() == ("X", "Y")


def test_mirror_left_right_swaps_sides() -> None:
    """The mirror image reflects positions and swaps L/R names, keeping a valid layout."""
    a = synthetic_subject("A", "wave", n_frames=20, seed=4)
    m = mirror_left_right(a)
    lk, rk = a.labels.index("A:LKNE"), a.labels.index("A:RKNE")
    assert m.labels[lk] == "A:RKNE" and m.labels[rk] == "A:LKNE"
    assert np.allclose(m.positions[:, lk, 1], -a.positions[:, lk, 1])
    assert "A:C7" in m.labels and sorted(m.labels) == sorted(a.labels)
    cluster = Recording(("LBUL", "LBUR", "PVUL", "PVUR", "RBAC", "FHD"), np.zeros((1, 6, 3)), 1.0)
    assert mirror_left_right(cluster).labels == ("LBUR", "LBUL", "PVUR", "PVUL", "RBAC", "FHD")


def test_compose_rejects_bad_input() -> None:
    """Empty input, mismatched names and a multi-subject recording are caller errors."""
    a = synthetic_subject("A", "walk", n_frames=50)
    b = synthetic_subject("B", "walk", n_frames=50)
    two = Recording((*a.labels, *b.labels), np.concatenate([a.positions, b.positions], 1), 120.0)
    with pytest.raises(InputError):
        compose([])
    with pytest.raises(InputError):
        compose([a], names=["X", "Y"])
    with pytest.raises(InputError, match="2 subjects"):
        compose([two])
    with pytest.raises(InputError):
        compose([a, b], closest_approach_mm=5000.0)
