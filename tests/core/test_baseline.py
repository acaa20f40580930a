"""The closest-point baseline: the paper's comparison method (optimal gated assignment)."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.registry import (
    BASELINE,
    LABELERS,
    best_labeler_name,
    labeler_names,
    make_labeler,
)
from mocaplabel.core.types import FLAG_MEASURED, FLAG_OCCLUDED, FLAG_RECOVERED, Labeler
from mocaplabel.errors import ConfigError, InputError, LabelingError
from mocaplabel.eval.toy import scene_from_truth
from mocaplabel.sim.scene import Scene


def run(labeler: ClosestPointLabeler, scene: Scene) -> float:
    """Fraction of real observations labeled correctly over frames 1..T-1."""
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    correct = total = 0
    for t in range(1, scene.n_frames):
        result = labeler.label(scene.frame(t))
        truth = scene.frame_truth(t)
        has = result.point_index >= 0
        correct += int((truth[result.point_index[has]] == np.flatnonzero(has)).sum())
        total += int((truth >= 0).sum())
    return correct / total


def far_apart_scene(n_frames: int = 60) -> Scene:
    """Six markers 500 mm apart moving slowly (2 mm/frame), points shuffled every frame."""
    rng = np.random.default_rng(1)
    start = np.array([[i * 500.0, (i % 2) * 500.0, 1000.0] for i in range(6)])
    steps = rng.normal(0, 2.0, size=(n_frames, 6, 3))
    truth = start + np.cumsum(steps, axis=0)
    labels = [f"A:M{i}" for i in range(3)] + [f"B:M{i}" for i in range(3)]
    return scene_from_truth(labels, truth, seed=2)


def crossing_scene(n_frames: int = 40) -> Scene:
    """Two subjects' hands pass each other fast and close: closest point swaps their labels.

    Hand A moves +x at 40 mm/frame, hand B moves -x, 15 mm apart in y. At the crossing they
    go from x = -30/+30 to +10/-10, so each hand's last position is 25 mm from the *other*
    hand's new point and 40 mm from its own: the optimal assignment swaps them, and keeps
    them swapped afterwards.
    """
    t = np.arange(n_frames, dtype=np.float64)
    a = np.stack([-790 + 40 * t, np.zeros_like(t), np.full_like(t, 1000.0)], axis=1)
    b = np.stack([790 - 40 * t, np.full_like(t, 15.0), np.full_like(t, 1000.0)], axis=1)
    # two static far-away markers so the scene has more than the crossing pair
    c = np.tile([0.0, 3000.0, 1000.0], (n_frames, 1))
    d = np.tile([0.0, -3000.0, 1000.0], (n_frames, 1))
    truth = np.stack([a, c, b, d], axis=1)
    return scene_from_truth(["A:hand", "A:head", "B:hand", "B:head"], truth, seed=3)


def test_perfect_on_easy_scene() -> None:
    """No interaction, no occlusion, no noise, shuffled points: every label is right."""
    assert run(ClosestPointLabeler(), far_apart_scene()) == 1.0


def test_loses_track_when_markers_cross() -> None:
    """Two subjects' markers crossing fast and close swap labels under closest point."""
    scene = crossing_scene()
    accuracy = run(ClosestPointLabeler(gate_mm=200.0), scene)
    assert accuracy < 0.8
    # the static markers stay right: the failure is the crossing pair's
    lab = ClosestPointLabeler(gate_mm=200.0)
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, scene.n_frames):
        result = lab.label(scene.frame(t))
    truth = scene.frame_truth(scene.n_frames - 1)
    assert truth[result.point_index[1]] == 1 and truth[result.point_index[3]] == 3
    assert truth[result.point_index[0]] == 2  # A's hand now follows B's


def test_gate_leaves_far_points_unlabeled() -> None:
    """A point beyond the gate of every marker gets no label; a marker without one is occluded."""
    lab = ClosestPointLabeler(gate_mm=50.0)
    lab.start(["S:a", "S:b"], np.array([[0.0, 0, 0], [1000.0, 0, 0]]), 120.0)
    result = lab.label(np.array([[5.0, 0, 0], [1300.0, 0, 0]]))
    assert result.point_index.tolist() == [0, -1]
    assert result.unlabeled.tolist() == [1]
    assert result.flags[0] & FLAG_MEASURED and result.flags[1] & FLAG_OCCLUDED
    assert np.isnan(result.positions[1]).all()
    # b kept its last known position: a point coming back near it is taken again
    result = lab.label(np.array([[6.0, 0, 0], [1010.0, 0, 0]]))
    assert result.point_index.tolist() == [0, 1]


def test_assignment_is_one_to_one_and_optimal() -> None:
    """Two markers near one point: the optimal one-to-one assignment, not each one's nearest."""
    lab = ClosestPointLabeler(gate_mm=100.0)
    lab.start(["S:a", "S:b"], np.array([[0.0, 0, 0], [20.0, 0, 0]]), 120.0)
    # both markers are nearest to point 0 (x=12); the optimum gives b the point at x=45
    result = lab.label(np.array([[12.0, 0, 0], [45.0, 0, 0]]))
    assert result.point_index.tolist() == [0, 1]
    assert len(set(result.point_index.tolist())) == 2


def test_more_points_than_markers() -> None:
    """Extra points (ghosts) stay unlabeled; every marker takes its own point."""
    lab = ClosestPointLabeler()
    first = np.array([[0.0, 0, 0], [500.0, 0, 0], [0.0, 500, 0]])
    lab.start(["S:a", "S:b", "S:c"], first, 120.0)
    points = np.array([[250.0, 250, 0], [1.0, 500, 0], [499.0, 1, 0], [2.0, 0, 0], [0, 0, 900.0]])
    result = lab.label(points)
    assert result.point_index.tolist() == [3, 2, 1]
    assert sorted(result.unlabeled.tolist()) == [0, 4]


def test_fewer_points_than_markers_and_none() -> None:
    """Missing points leave markers unassigned; an empty frame labels nothing."""
    lab = ClosestPointLabeler()
    first = np.array([[0.0, 0, 0], [500.0, 0, 0], [0.0, 500, 0]])
    lab.start(["S:a", "S:b", "S:c"], first, 120.0)
    result = lab.label(np.array([[498.0, 0, 0]]))
    assert result.point_index.tolist() == [-1, 0, -1]
    empty = lab.label(np.zeros((0, 3)))
    assert empty.point_index.tolist() == [-1, -1, -1]
    assert empty.unlabeled.size == 0
    assert (empty.flags & FLAG_OCCLUDED).all()


def test_marker_absent_from_first_frame_stays_unassigned() -> None:
    """A marker with no first-frame position has nothing to track from."""
    lab = ClosestPointLabeler()
    lab.start(["S:a", "S:b"], np.array([[0.0, 0, 0], [np.nan, np.nan, np.nan]]), 120.0)
    result = lab.label(np.array([[1.0, 0, 0], [3.0, 0, 0]]))
    assert result.point_index.tolist() == [0, -1]


def test_report_last_flags_recovered_at_last_position() -> None:
    """With report_last, an unassigned marker is reported recovered at its last position."""
    lab = ClosestPointLabeler(report_last=True)
    lab.start(["S:a", "S:b"], np.array([[0.0, 0, 0], [500.0, 0, 0]]), 120.0)
    lab.label(np.array([[2.0, 0, 0], [510.0, 0, 0]]))
    result = lab.label(np.array([[3.0, 0, 0]]))
    assert result.flags[1] & FLAG_RECOVERED
    np.testing.assert_allclose(result.positions[1], [510.0, 0, 0])


def test_label_before_start_raises() -> None:
    """Labeling before start() is a LabelingError, not a crash; labels are empty until then."""
    with pytest.raises(LabelingError):
        ClosestPointLabeler().label(np.zeros((2, 3)))
    assert ClosestPointLabeler().labels == ()


@pytest.mark.parametrize(
    "bad", [np.zeros((3, 2)), np.zeros(3), np.array([[np.nan, 0.0, 0.0]]), [["a", "b", "c"]]]
)
def test_bad_points_raise_input_error(bad: object) -> None:
    """Points of the wrong shape or non-finite values are the caller's error (InputError)."""
    lab = ClosestPointLabeler()
    lab.start(["S:a"], np.zeros((1, 3)), 120.0)
    with pytest.raises(InputError):
        lab.label(bad)  # type: ignore[arg-type]


def test_bad_start_and_gate_raise_input_error() -> None:
    """A first frame not matching the labels, a bad rate or gate are InputErrors."""
    with pytest.raises(InputError):
        ClosestPointLabeler(gate_mm=0.0)
    lab = ClosestPointLabeler()
    with pytest.raises(InputError):
        lab.start(["S:a", "S:b"], np.zeros((1, 3)), 120.0)
    with pytest.raises(InputError):
        lab.start(["S:a"], np.zeros((1, 3)), 0.0)


def test_implements_labeler_protocol_and_registry() -> None:
    """The baseline is a Labeler, registered by name; unknown names list the valid ones."""
    lab = make_labeler(BASELINE)
    assert isinstance(lab, Labeler) and lab.name == "closest-point"
    assert BASELINE in labeler_names() and BASELINE in LABELERS
    assert best_labeler_name() in LABELERS
    with pytest.raises(ConfigError, match="closest-point"):
        make_labeler("no-such-labeler")


def test_best_labeler_is_online_once_registered(monkeypatch: pytest.MonkeyPatch) -> None:
    """best_labeler_name prefers 'online' when registered; lazy factories import on call."""
    from mocaplabel.core import registry

    factory = registry.lazy("mocaplabel.core.baseline", "ClosestPointLabeler")
    assert isinstance(factory(), ClosestPointLabeler)
    assert registry.best_labeler_name() == (
        "online" if "online" in registry.LABELERS else "closest-point"
    )
    monkeypatch.setitem(registry.LABELERS, "online", factory)
    assert registry.best_labeler_name() == "online"
    assert isinstance(make_labeler("online"), ClosestPointLabeler)
