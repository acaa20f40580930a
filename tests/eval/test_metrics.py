"""Scoring against ground truth: exact numbers on small hand-made cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mocaplabel.core.types import FrameResult
from mocaplabel.errors import InputError
from mocaplabel.eval.metrics import (
    SCALE_FROM_FIRST_FRAME,
    SCALE_FROM_LABELER,
    first_frame_body_scale,
    gap_lengths,
    score,
)
from mocaplabel.eval.toy import scene_from_truth
from mocaplabel.sim.scene import Scene

A, B, C = [0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [1000.0, 0.0, 0.0]
G1, G2 = [500.0, 500.0, 0.0], [600.0, 600.0, 0.0]


def small_scene() -> Scene:
    """S1:a, S1:b, S2:c static; b hidden in frame 2; one ghost in frames 1 and 2; no shuffle.

    Frame 1 points: a, b, c, ghost (indices 0-3). Frame 2 points: a, c, ghost (0-2).
    """
    truth = np.tile(np.array([A, B, C]), (3, 1, 1))
    visible = np.ones((3, 3), dtype=bool)
    visible[2, 1] = False
    ghosts = [np.zeros((0, 3)), np.array([G1]), np.array([G2])]
    return scene_from_truth(
        ["S1:a", "S1:b", "S2:c"], truth, visible=visible, ghosts=ghosts, shuffle=False
    )


def small_results(scene: Scene) -> list[FrameResult]:
    """Frame 1: a right, b takes c's point (wrong), c takes the ghost.
    Frame 2: a right, b recovered 50 mm off (30, 40 in y, z), c unlabeled."""
    r1 = FrameResult.from_assignment(scene.frame(1), np.array([0, 2, 3]))
    recovered = np.full((3, 3), np.nan)
    recovered[1] = [100.0, 30.0, 40.0]
    r2 = FrameResult.from_assignment(scene.frame(2), np.array([0, -1, -1]), recovered)
    return [r1, r2]


def test_known_answer_counts_and_rates() -> None:
    """Accuracy 2/5, precision 2/4, ghost false-label rate 1/2, recall = accuracy."""
    scene = small_scene()
    m = score(scene, small_results(scene))
    assert (m.n_real, m.n_correct, m.n_labels, m.n_ghosts, m.n_ghost_labeled) == (5, 2, 4, 2, 1)
    assert m.accuracy == pytest.approx(0.4)
    assert m.recall == m.accuracy
    assert m.precision == pytest.approx(0.5)
    assert m.ghost_false_label_rate == pytest.approx(0.5)
    assert m.frames.tolist() == [1, 2]
    np.testing.assert_allclose(m.frame_accuracy, [1 / 3, 1 / 2])
    assert m.subject_accuracy == pytest.approx({"S1": 2 / 3, "S2": 0.0})


def test_known_answer_recovery() -> None:
    """One recovered sample 50 mm from truth; S1's largest pair distance is 100 mm → 0.5."""
    scene = small_scene()
    m = score(scene, small_results(scene))
    assert m.n_recovered == 1 and m.n_hidden == 1 and m.recovery_coverage == 1.0
    assert m.recovery_error_mm.tolist() == pytest.approx([50.0])
    assert m.recovery_median_mm == pytest.approx(50.0)
    assert m.recovery_p90_mm == pytest.approx(50.0)
    assert m.recovery_median_rel == pytest.approx(0.5)
    assert m.body_scale_source == SCALE_FROM_FIRST_FRAME
    assert m.recovery_gap.tolist() == [1]
    by_gap = m.recovery_vs_gap()
    assert by_gap["gap_lo"].tolist() == [1] and by_gap["median"].tolist() == pytest.approx([0.5])


def test_body_scale_from_labeler_is_used() -> None:
    """A labeler-given rigid-body scale replaces the first-frame fallback."""
    scene = small_scene()
    m = score(scene, small_results(scene), body_scale=np.array([200.0, 200.0, 10.0]))
    assert m.recovery_median_rel == pytest.approx(0.25)
    assert m.body_scale_source == SCALE_FROM_LABELER


def test_first_frame_body_scale() -> None:
    """Each marker gets its subject's largest pair distance; a lone marker gets NaN."""
    scale = first_frame_body_scale(small_scene())
    assert scale[:2].tolist() == [100.0, 100.0] and np.isnan(scale[2])


def test_recovery_of_visible_marker_is_not_counted() -> None:
    """A marker flagged recovered while it was in fact emitted is no recovery sample."""
    scene = small_scene()
    recovered = np.full((3, 3), np.nan)
    recovered[2] = [1000.0, 5.0, 0.0]  # c was visible in frame 2
    r2 = FrameResult.from_assignment(scene.frame(2), np.array([0, -1, -1]), recovered)
    m = score(scene, [r2], start=2)
    assert m.n_recovered == 0 and np.isnan(m.recovery_median_mm)


def test_ghost_claimed_twice_counts_once() -> None:
    """Two markers on the same ghost: two wrong labels, but one falsely labeled ghost."""
    scene = small_scene()
    r = FrameResult.from_assignment(scene.frame(1), np.array([3, 3, 2]))
    m = score(scene, [r])
    assert m.n_labels == 3 and m.n_ghost_labeled == 1 and m.n_correct == 1


def test_labeler_marker_order_is_mapped() -> None:
    """Results in the labeler's own marker order are scored against the right markers."""
    scene = small_scene()
    # labeler order c, a, b; perfect labels for frame 1
    r = FrameResult.from_assignment(scene.frame(1), np.array([2, 0, 1]))
    m = score(scene, [r], labels=["S2:c", "S1:a", "S1:b"])
    assert m.accuracy == 1.0 and m.precision == 1.0
    with pytest.raises(InputError):
        score(scene, [r], labels=["S2:c", "S1:a", "S1:x"])


def test_bad_results_raise_input_error() -> None:
    """Too many results, wrong marker count, or a point index beyond the frame."""
    scene = small_scene()
    with pytest.raises(InputError):
        score(scene, small_results(scene) * 2)
    with pytest.raises(InputError):
        score(scene, [FrameResult.from_assignment(scene.frame(1), np.array([0, 1]))])
    with pytest.raises(InputError, match="has 3 points"):
        bad = FrameResult.from_assignment(scene.frame(1), np.array([0, 1, 3]))
        score(scene, [bad], start=2)


def test_gap_lengths() -> None:
    """Each hidden sample gets the length of its run of hidden frames, per marker."""
    visible = np.array(
        [[1, 0], [0, 0], [0, 1], [1, 0], [0, 0]],
        dtype=bool,
    )
    assert gap_lengths(visible).tolist() == [[0, 2], [2, 2], [2, 0], [0, 2], [1, 2]]
    assert gap_lengths(np.ones((4, 3), dtype=bool)).sum() == 0


def test_empty_results() -> None:
    """No frames scored: counts are zero and rates are NaN, without warnings."""
    m = score(small_scene(), [])
    assert m.n_real == 0 and np.isnan(m.accuracy) and m.n_recovered == 0


def test_recovery_vs_gap_bins() -> None:
    """Few distinct gap lengths: one bin each; many: contiguous integer bins covering them."""
    scene = small_scene()
    m = score(scene, small_results(scene))

    many = dataclasses.replace(
        m,
        recovery_gap=np.arange(1, 101),
        recovery_error_mm=np.linspace(1, 100, 100),
        recovery_error_rel=np.linspace(0.01, 1, 100),
    )
    table = many.recovery_vs_gap(max_bins=10)
    assert table["gap_lo"][0] == 1 and table["gap_hi"][-1] == 100
    np.testing.assert_array_equal(table["gap_lo"][1:], table["gap_hi"][:-1] + 1)
    assert table["n"].sum() == 100 and len(table["n"]) <= 10
    few = dataclasses.replace(many, recovery_gap=np.repeat([3, 8], 50))
    table = few.recovery_vs_gap()
    assert table["gap_lo"].tolist() == [3, 8] and table["gap_hi"].tolist() == [3, 8]
