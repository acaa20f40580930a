"""Hidden markers' estimates: their neighbourhood's pose, displacement vectors, or coasting."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.labeler.params import RecoverParams
from mocaplabel.core.labeler.pose import Poses, fit_poses
from mocaplabel.core.labeler.recover import MOTION_CONFIDENCE, POSE_CONFIDENCE, recover
from mocaplabel.core.labeler.state import Prediction
from tests.core.labeler.bodies import REF, SHIFT, neighbourhood, world

HIDDEN = np.array([False, True, True, True, True, True])  # marker 0 hidden


def test_hidden_marker_recovered_from_its_body_pose() -> None:
    """Marker 0 hidden, its partners rotated and moved: placed where the rigid fit puts it,
    with POSE_CONFIDENCE; measured markers get no estimate."""
    s = neighbourhood(REF)
    pos = world()
    pos[0] = np.nan
    poses = fit_poses(s, pos, HIDDEN, max_age_s=1.0)
    unseen = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    est, conf = recover(s, poses, Prediction.none(6), pos, HIDDEN, unseen, RecoverParams())
    np.testing.assert_allclose(est[0], world()[0], atol=1e-6)
    assert conf[0] == POSE_CONFIDENCE
    assert np.isnan(est[1:]).all()
    assert (conf[1:] == 0.0).all()


def test_displacement_vectors_recover_a_translated_body_exactly() -> None:
    """The paper's displacement vectors: exact for a body only translated, off for a rotated
    one (which the rigid method recovers)."""
    s = neighbourhood(REF)
    p = RecoverParams(method="displacement")
    moved = REF + SHIFT
    moved[0] = np.nan
    none = Poses.none(6, 5)
    est, conf = recover(s, none, Prediction.none(6), moved, HIDDEN, np.zeros(6), p)
    np.testing.assert_allclose(est[0], REF[0] + SHIFT, atol=1e-9)
    assert conf[0] == POSE_CONFIDENCE
    turned = world()
    turned[0] = np.nan
    est, _ = recover(s, none, Prediction.none(6), turned, HIDDEN, np.zeros(6), p)
    assert np.linalg.norm(est[0] - world()[0]) > 10.0


def test_hidden_marker_without_pose_coasts_on_its_motion_briefly() -> None:
    """No pose: a marker unseen no longer than predict_s is reported at its motion prediction
    (MOTION_CONFIDENCE); once longer, it has no estimate."""
    s = neighbourhood(REF)
    pos = np.full((6, 3), np.nan)
    measured = np.zeros(6, dtype=bool)
    motion = Prediction(
        np.tile([1.0, 2.0, 3.0], (6, 1)), np.full(6, 9.0), np.array([True] * 3 + [False] * 3)
    )
    poses = Poses.none(6, 5)
    unseen = np.array([0.01, 0.05, 0.2, 0.01, 0.01, 0.01])
    est, conf = recover(s, poses, motion, pos, measured, unseen, RecoverParams(predict_s=0.05))
    np.testing.assert_allclose(est[:2], [[1.0, 2.0, 3.0]] * 2)
    assert conf[:2].tolist() == pytest.approx([MOTION_CONFIDENCE] * 2)
    assert np.isnan(est[2:]).all()  # unseen too long, or no motion prediction
    assert (conf[2:] == 0.0).all()


def test_pose_estimate_beats_coasting() -> None:
    """A hidden marker with both a pose and a motion prediction is placed by its pose."""
    s = neighbourhood(REF)
    pos = world()
    pos[0] = np.nan
    poses = fit_poses(s, pos, HIDDEN, max_age_s=1.0)
    motion = Prediction(np.zeros((6, 3)), np.full(6, 9.0), np.ones(6, dtype=bool))
    est, conf = recover(s, poses, motion, pos, HIDDEN, np.zeros(6), RecoverParams())
    np.testing.assert_allclose(est[0], world()[0], atol=1e-6)
    assert conf[0] == POSE_CONFIDENCE
