"""UnlabeledTracker: stable ids for unlabeled points across frames."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.tracks import MAX_ID, TrackParams, UnlabeledTracker
from mocaplabel.errors import InputError


def test_ids_follow_moving_points_in_any_order() -> None:
    rng = np.random.default_rng(1)
    start = rng.uniform(-1000, 1000, size=(6, 3))
    step = rng.normal(0, 5, size=(6, 3))
    tracker = UnlabeledTracker()
    first = tracker.update(start)
    assert first.dtype == np.int32
    assert len(set(first.tolist())) == 6
    for t in range(1, 30):
        order = rng.permutation(6)
        ids = tracker.update((start + t * step)[order])
        np.testing.assert_array_equal(ids, first[order])


def test_new_points_get_fresh_ids_and_old_ids_are_not_reused() -> None:
    tracker = UnlabeledTracker(TrackParams(gate_mm=20.0, max_missed=0))
    a = tracker.update(np.array([[0.0, 0, 0], [500, 0, 0]]))
    b = tracker.update(np.array([[0.0, 0, 1], [900, 0, 0]]))  # second point jumped: new track
    assert b[0] == a[0]
    assert b[1] not in a
    c = tracker.update(np.array([[500.0, 0, 0]]))  # back where a[1] was, but that track ended
    assert c[0] not in np.concatenate([a, b])


def test_coasting_track_keeps_its_id_through_a_short_gap() -> None:
    tracker = UnlabeledTracker(TrackParams(gate_mm=20.0, max_missed=2))
    pts = np.array([[0.0, 0, 0], [300, 0, 0]])
    ids = tracker.update(pts)
    tracker.update(pts[:1])
    again = tracker.update(pts)
    np.testing.assert_array_equal(again, ids)


def test_empty_frames_and_reset() -> None:
    tracker = UnlabeledTracker()
    assert tracker.update(np.empty((0, 3))).shape == (0,)
    a = tracker.update(np.array([[0.0, 0, 0], [100, 0, 0]]))
    tracker.reset()
    b = tracker.update(np.array([[0.0, 0, 0], [100, 0, 0]]))
    assert not set(a.tolist()) & set(b.tolist())


def test_id_counter_wraps_without_overflow() -> None:
    tracker = UnlabeledTracker(first_id=MAX_ID - 1)
    ids = tracker.update(np.arange(9.0).reshape(3, 3) * 1000)
    assert ids.tolist() == [MAX_ID - 1, MAX_ID, 0]


def test_track_count_is_bounded() -> None:
    tracker = UnlabeledTracker(TrackParams(max_tracks=4, max_missed=5))
    rng = np.random.default_rng(2)
    for _ in range(5):
        tracker.update(rng.uniform(-1e4, 1e4, size=(3, 3)))
    assert tracker.ids_.shape[0] <= 4


@pytest.mark.parametrize("bad", [np.zeros((2, 2)), np.array([[np.nan, 0, 0]])])
def test_bad_points_are_refused(bad: np.ndarray) -> None:
    with pytest.raises(InputError):
        UnlabeledTracker().update(bad)
