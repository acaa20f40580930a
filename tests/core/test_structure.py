"""Structure model: Eq. 1-2 statistics, rigid-body clustering, validation, sliding window."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocaplabel.core.structure import (
    ClusterParams,
    SlidingPairStats,
    cluster_rigid_bodies,
    pair_distance_stats,
    validate_bodies,
)
from mocaplabel.errors import InputError


def two_segment_motion(n_frames: int = 80, seed: int = 0) -> np.ndarray:
    """Markers 0-3 on one rigid segment, 4-7 on another hinged to it and swinging."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(4, 3)) * 50
    b = rng.normal(size=(4, 3)) * 50 + [0, 0, -300]
    out = np.zeros((n_frames, 8, 3))
    for t in range(n_frames):
        spin = Rotation.from_rotvec([0, 0, 0.02 * t]).as_matrix()
        hinge = Rotation.from_rotvec([0.8 * np.sin(t / 8), 0, 0]).as_matrix()
        out[t, :4] = a @ spin.T + [t, 0, 0]
        out[t, 4:] = (b @ hinge.T) @ spin.T + [t, 0, 0]
    return out


def test_pair_stats_match_definition() -> None:
    """D is the mean and A the standard deviation of pair distances, skipping gaps."""
    pos = np.zeros((3, 2, 3))
    pos[:, 1, 0] = [10.0, 20.0, 60.0]
    pos[2, 0] = np.nan  # frame 2: marker 0 missing
    mean, sd, count = pair_distance_stats(pos)
    assert mean[0, 1] == pytest.approx(15.0)
    assert sd[0, 1] == pytest.approx(5.0)
    assert count[0, 1] == 2


def test_clusters_follow_rigid_segments() -> None:
    """Markers of each rigid segment form one body; no body straddles the hinge."""
    _mean, sd, count = pair_distance_stats(two_segment_motion())
    bodies = cluster_rigid_bodies(sd, count, ClusterParams(rigid_sd_mm=2.0))
    assert sorted(b.tolist() for b in bodies) == [[0, 1, 2, 3], [4, 5, 6, 7]]


def test_every_marker_in_a_body_of_at_least_three() -> None:
    """A lone marker borrows the most rigid neighbours so each body has three or more markers."""
    pos = two_segment_motion()
    rng = np.random.default_rng(1)
    loose = pos[:, :1] + rng.normal(size=(pos.shape[0], 1, 3)) * 20  # wobbly marker 8
    pos = np.concatenate([pos, loose], axis=1)
    _mean, sd, count = pair_distance_stats(pos)
    bodies = cluster_rigid_bodies(sd, count, ClusterParams(rigid_sd_mm=2.0))
    covered = np.unique(np.concatenate(bodies))
    assert covered.tolist() == list(range(9))
    assert min(len(b) for b in bodies) >= 3


def test_large_clusters_are_split() -> None:
    """A rigid group larger than max_size is split into bodies within the size limit."""
    _mean, sd, count = pair_distance_stats(two_segment_motion())
    bodies = cluster_rigid_bodies(sd, count, ClusterParams(rigid_sd_mm=1e5, max_size=5))
    assert max(len(b) for b in bodies) <= 5
    assert np.unique(np.concatenate(bodies)).size == 8


def test_bad_cluster_sizes_are_refused() -> None:
    with pytest.raises(InputError, match="max_size"):
        ClusterParams(min_size=3, max_size=9)


def test_validation_flags_a_swapped_first_frame() -> None:
    """A labeled first frame that disagrees with the trained distances is reported."""
    pos = two_segment_motion()
    mean, sd, count = pair_distance_stats(pos)
    bodies = cluster_rigid_bodies(sd, count, ClusterParams(rigid_sd_mm=2.0))
    good = validate_bodies(bodies, mean, sd, pos[0], sd_floor=1.0, max_z=8, rigid_sd_mm=2.0)
    assert all(v.ok for v in good)
    swapped = pos[0].copy()
    swapped[[0, 5]] = swapped[[5, 0]]
    bad = validate_bodies(bodies, mean, sd, swapped, sd_floor=1.0, max_z=8, rigid_sd_mm=2.0)
    assert not all(v.ok for v in bad)


def test_sliding_window_equals_batch_stats() -> None:
    """The running sliding-window statistics equal Eq. 1-2 over the last T frames."""
    pos = two_segment_motion(120)
    i = np.array([0, 0, 4])
    j = np.array([1, 5, 7])
    window = SlidingPairStats(i, j, 30)
    measured = np.ones(8, dtype=bool)
    for t in range(pos.shape[0]):
        window.push(pos[t], measured)
    mean, sd, count = window.stats()
    ref_mean, ref_sd, _ = pair_distance_stats(pos[-30:])
    assert np.allclose(mean, ref_mean[i, j])
    assert np.allclose(sd, ref_sd[i, j], atol=1e-6)
    assert count.tolist() == [30, 30, 30]


def test_sliding_window_forgets_the_pairs_of_given_markers() -> None:
    """After ``forget([5])`` the pairs with marker 5 start afresh (their later frames only);
    the other pairs keep their whole window."""
    pos = two_segment_motion(120)
    i = np.array([0, 0, 4])
    j = np.array([1, 5, 7])
    window = SlidingPairStats(i, j, 30)
    measured = np.ones(8, dtype=bool)
    for t in range(100):
        window.push(pos[t], measured)
    window.forget(np.array([5]))
    _, _, count = window.stats()
    assert count.tolist() == [30, 0, 30]
    for t in range(100, 110):
        window.push(pos[t], measured)
    mean, sd, count = window.stats()
    assert count.tolist() == [30, 10, 30]
    ref_mean, ref_sd, _ = pair_distance_stats(pos[100:110])
    assert np.isclose(mean[1], ref_mean[0, 5])
    assert np.isclose(sd[1], ref_sd[0, 5], atol=1e-6)
    for t in range(110, 120):  # the window rolls over the forgotten frames cleanly
        window.push(pos[t], measured)
    mean, _, count = window.stats()
    assert count.tolist() == [30, 20, 30]
    assert np.isclose(mean[1], pair_distance_stats(pos[100:120])[0][0, 5])
