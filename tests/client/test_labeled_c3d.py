"""Labeled frames to C3D in bounded memory: unlabeled points in a capped set of reusable
channels (dropped and counted beyond it), the cap validated, nothing half-written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.client.labeled_c3d import (
    BLOCK_FRAMES,
    MAX_UNLABELED_LIMIT,
    LabeledC3DBuilder,
    UnlabeledChannels,
    check_max_unlabeled,
)
from mocaplabel.errors import ConfigError, InputError
from mocaplabel.io import read_c3d
from mocaplabel.protocol.messages import FLAG_MEASURED, FLAG_OCCLUDED, FLAG_RECOVERED

LABELS = ("A:m0", "A:m1", "B:m0")


def test_channels_follow_tracks_and_are_reused_after_a_gap() -> None:
    ch = UnlabeledChannels(2)
    assert ch.assign([10, 11]).tolist() == [0, 1]
    assert ch.assign([11, 10]).tolist() == [1, 0]  # a track keeps its channel
    assert ch.assign([11, 12]).tolist() == [1, -1]  # 10 just left: its channel waits a frame
    assert ch.assign([11, 13]).tolist() == [1, 0]  # then goes to a new track
    assert ch.assign([10]).tolist() == [-1]  # 10 lost its channel; none is free
    assert ch.assign([14, 14]).tolist() == [0, -1]  # an id twice in one frame: once
    assert ch.used == 2 and ch.dropped == 3
    assert UnlabeledChannels(0).assign([1, 2]).tolist() == [-1, -1]


@pytest.mark.parametrize("value", [-1, MAX_UNLABELED_LIMIT + 1, 1.5, True, "8"])
def test_max_unlabeled_is_validated(value: object) -> None:
    with pytest.raises(ConfigError, match="--max-unlabeled must be"):
        check_max_unlabeled(value)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        UnlabeledChannels(value)  # type: ignore[arg-type]


def test_a_long_take_of_churning_ghosts_has_capped_channels(tmp_path: Path) -> None:
    """2.5 blocks of frames, a new ghost track every frame living 3 frames: thousands of
    track ids, at most ``max_unlabeled`` channels; every point written is one of its frame's
    points, and written + dropped = all points."""
    rng = np.random.default_rng(0)
    n = 2 * BLOCK_FRAMES + BLOCK_FRAMES // 2
    pos = rng.normal(0, 500, (n, 3, 3)).astype(np.float32)
    flags = rng.choice([FLAG_MEASURED, FLAG_RECOVERED, FLAG_OCCLUDED], (n, 3)).astype(np.uint8)
    pos[flags == FLAG_OCCLUDED] = np.nan
    path = tmp_path / "take.c3d"
    builder = LabeledC3DBuilder(path, 120.0, max_unlabeled=3)
    frames_points = []
    for t in range(n):
        ids = np.arange(max(0, t - 2), t + 1, dtype=np.int32)  # tracks t-2, t-1, t
        ids = ids[rng.random(ids.size) < 0.9]  # and a few missing samples
        pts = rng.normal(0, 500, (ids.size, 3)).astype(np.float32)
        frames_points.append(pts)
        builder.add_arrays(LABELS, pos[t], flags[t], pts, ids)
    summary = builder.finish()
    rec = read_c3d(path)
    assert rec.n_frames == n and rec.labels[:3] == LABELS
    assert rec.labels[3:] == ("*0", "*1", "*2") and summary.unlabeled_channels == 3
    res = rec.residuals[:, :3]
    assert np.all(res[flags == FLAG_MEASURED] > 0) and np.all(res[flags == FLAG_RECOVERED] == 0)
    assert np.all(res[flags == FLAG_OCCLUDED] == -1)
    np.testing.assert_array_equal(rec.positions[:, :3], pos.astype(np.float64))
    written = 0
    for t, pts in enumerate(frames_points):
        got = rec.positions[t, 3:][rec.residuals[t, 3:] > 0]
        written += got.shape[0]
        assert all(np.any(np.all(pts == g.astype(np.float32), axis=1)) for g in got)
    total = sum(p.shape[0] for p in frames_points)
    assert summary.unlabeled_dropped > 0 and written + summary.unlabeled_dropped == total
    assert [p.name for p in tmp_path.iterdir()] == ["take.c3d"]  # temporary files gone


def test_builder_errors_leave_the_target_alone(tmp_path: Path) -> None:
    target = tmp_path / "keep.c3d"
    target.write_bytes(b"old content")
    builder = LabeledC3DBuilder(target, 60.0)
    with pytest.raises(InputError, match="no labeled frame"):
        builder.finish()
    builder = LabeledC3DBuilder(target, 60.0)
    one = np.zeros((3, 3), dtype=np.float32)
    builder.add_arrays(LABELS, one, np.full(3, FLAG_MEASURED), np.zeros((0, 3)), [])
    with pytest.raises(InputError, match="frame 1 has other markers"):
        builder.add_arrays(LABELS[:2], one[:2], np.full(2, FLAG_MEASURED), np.zeros((0, 3)), [])
    builder.discard()
    assert target.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.c3d"]
