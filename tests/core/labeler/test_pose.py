"""Each marker's body prediction: its rigid neighbourhood's pose fitted to the partners' points."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.labeler.pose import (
    MIN_SPREAD_MM,
    TURN_RAD_S,
    Poses,
    body_prediction,
    fit_poses,
    remember,
)
from tests.core.labeler.bodies import LINK_VAR, REF, ROT, SHIFT, neighbourhood, world


def test_rigid_motion_of_the_neighbourhood_is_recovered() -> None:
    """Partners moved by a known rotation and translation: the fitted pose is that motion, the
    hidden marker is placed where the motion puts it, the residual is ~0."""
    s = neighbourhood(REF)
    pos = world()
    measured = np.array([False, True, True, True, True, True])
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    assert poses.ok.tolist() == [True, False, False, False, False, False]
    assert poses.full[0]
    assert poses.used[0].all()
    assert poses.rms[0] < 1e-6
    np.testing.assert_allclose(poses.r[0], ROT, atol=1e-9)
    np.testing.assert_allclose(poses.t[0], SHIFT, atol=1e-6)
    np.testing.assert_allclose(poses.est[0], pos, atol=1e-6)  # every reference row moved


def test_partner_on_a_far_point_is_trimmed_with_four_or_more_partners() -> None:
    """One of five partners on a point 200 mm off: it is left out and the pose refitted on
    the other four, exact again."""
    s = neighbourhood(REF)
    pos = world()
    pos[5] += [0.0, 0.0, 200.0]
    measured = np.array([False, True, True, True, True, True])
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    assert poses.used[0].tolist() == [True, True, True, True, False]
    assert poses.rms[0] < 1e-6
    np.testing.assert_allclose(poses.est[0, 0], world()[0], atol=1e-6)


def test_no_trim_with_only_three_partners() -> None:
    """With three partners the worst is kept (three fix a rotation, none is spare): the fit
    is pulled and leaves a residual."""
    ref = REF[:4]
    s = neighbourhood(ref)
    pos = world(ref)
    pos[3] += [0.0, 0.0, 200.0]
    poses = fit_poses(s, pos, np.array([False, True, True, True]), max_age_s=1.0)
    assert poses.ok[0] and poses.full[0]
    assert poses.used[0].all()
    assert poses.rms[0] > 10.0


def test_two_partners_use_a_young_kept_rotation() -> None:
    """Two partners measured: the last full fit's rotation (younger than max_age_s) with this
    frame's translation places the marker exactly; only the translation was fitted."""
    s = neighbourhood(REF)
    s.pose_r[0] = ROT
    s.pose_age[0] = 0.2
    pos = world()
    measured = np.array([False, True, True, False, False, False])
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    assert poses.ok[0]
    assert not poses.full[0]
    assert poses.used[0].tolist() == [True, True, False, False, False]
    np.testing.assert_allclose(poses.est[0, 0], pos[0], atol=1e-9)
    np.testing.assert_allclose(poses.t[0], SHIFT, atol=1e-9)
    lever = np.linalg.norm(REF[0] - REF[1:3].mean(axis=0))
    assert poses.lever[0] == pytest.approx(lever)


def test_one_partner_with_an_old_rotation_gives_no_pose() -> None:
    """One partner measured and the kept rotation older than max_age_s: no pose at all."""
    s = neighbourhood(REF)
    s.pose_r[0] = ROT
    s.pose_age[0] = 2.0
    measured = np.array([False, True, False, False, False, False])
    poses = fit_poses(s, world(), measured, max_age_s=1.0)
    assert not poses.ok[0]
    assert not poses.used[0].any()
    assert np.isnan(poses.est[0]).all()
    # the same frame with a young rotation does give one
    s.pose_age[0] = 0.5
    again = fit_poses(s, world(), measured, max_age_s=1.0)
    assert again.ok[0]
    np.testing.assert_allclose(again.est[0, 0], world()[0], atol=1e-9)


def test_collinear_partners_do_not_fix_the_rotation() -> None:
    """Three partners spread less than MIN_SPREAD_MM off a line: no full fit; with no kept
    rotation no pose, with a young one a translation-only pose."""
    ref = np.array([[0.0, 50.0, 0.0], [100.0, 0.0, 0.0], [200.0, 0.0, 0.0], [300.0, 0.5, 0.0]])
    s = neighbourhood(ref)
    pos = world(ref)
    measured = np.array([False, True, True, True])
    spread = np.sqrt(np.linalg.eigvalsh(np.cov(pos[1:].T, bias=True))[1])
    assert spread < MIN_SPREAD_MM
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    assert not poses.full[0]
    assert not poses.ok[0]
    s.pose_r[0] = ROT
    s.pose_age[0] = 0.0
    kept = fit_poses(s, pos, measured, max_age_s=1.0)
    assert kept.ok[0] and not kept.full[0]
    np.testing.assert_allclose(kept.est[0, 0], pos[0], atol=1e-9)


def test_unmeasured_partner_is_not_used() -> None:
    """A partner without a point this frame (NaN position) takes no part in the fit."""
    s = neighbourhood(REF)
    pos = world()
    pos[2] = np.nan
    measured = np.array([False, True, False, True, True, True])
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    assert poses.used[0].tolist() == [True, False, True, True, True]
    assert poses.full[0]
    np.testing.assert_allclose(poses.est[0, 0], world()[0], atol=1e-6)


def test_body_prediction_variance_from_the_partners_distances() -> None:
    """A full fit: mu is the fitted place; var = max(3 / Σ A⁻², floor²) (1 + hidden / shape_s)
    + rms²; markers without a pose predict nothing; wide is at least wide_sd²."""
    s = neighbourhood(REF)
    pos = world()
    measured = np.array([False, True, True, True, True, True])
    poses = fit_poses(s, pos, measured, max_age_s=1.0)
    hidden = np.zeros(6)
    body = body_prediction(s, poses, 1.5, hidden, 1.0, 25.0)
    base = 3.0 / (5.0 / LINK_VAR)
    assert body.ok.tolist() == [True, False, False, False, False, False]
    np.testing.assert_allclose(body.mu[0], pos[0], atol=1e-6)
    assert body.var[0] == pytest.approx(base + poses.rms[0] ** 2, abs=1e-9)
    assert np.isinf(body.var[1:]).all()
    assert body.wide is not None
    assert body.wide[0] == pytest.approx(25.0**2)
    # hidden for one shape_s: the variance doubles
    hidden[0] = 1.0
    later = body_prediction(s, poses, 1.5, hidden, 1.0, 25.0)
    assert later.var[0] == pytest.approx(2.0 * base, rel=1e-6)
    # a large floor dominates
    floored = body_prediction(s, poses, 10.0, np.zeros(6), 1.0, 25.0)
    assert floored.var[0] == pytest.approx(100.0, rel=1e-6)


def test_body_prediction_widens_with_a_kept_rotations_age() -> None:
    """A translation-only pose adds (lever · TURN_RAD_S · age)²: the body may have turned."""
    s = neighbourhood(REF)
    s.pose_r[0] = ROT
    s.pose_age[0] = 0.2
    measured = np.array([False, True, True, False, False, False])
    poses = fit_poses(s, world(), measured, max_age_s=1.0)
    body = body_prediction(s, poses, 1.5, np.zeros(6), 1.0, 25.0)
    base = max(3.0 / (2.0 / LINK_VAR), 1.5**2)
    turned = poses.lever[0] * TURN_RAD_S * (0.2 + 1e-3)
    assert body.var[0] == pytest.approx(base + poses.rms[0] ** 2 + turned**2, rel=1e-9)


def test_remember_keeps_full_fits_and_ages_the_rest() -> None:
    """remember(): a full fit's rotation is kept with age 0; other neighbourhoods age by dt."""
    s = neighbourhood(REF)
    s.pose_age[:] = 0.3
    measured = np.array([False, True, True, True, True, True])
    poses = fit_poses(s, world(), measured, max_age_s=1.0)
    remember(s, poses, 0.01)
    np.testing.assert_allclose(s.pose_r[0], ROT, atol=1e-9)
    assert s.pose_age[0] == 0.0
    np.testing.assert_allclose(s.pose_age[1:], 0.31)
    np.testing.assert_array_equal(s.pose_r[1:], np.tile(np.eye(3), (5, 1, 1)))


def test_poses_none_predicts_nothing() -> None:
    """Poses.none: no pose anywhere, identity rotations; its body prediction is empty."""
    s = neighbourhood(REF)
    poses = Poses.none(6, 5)
    assert not poses.ok.any()
    body = body_prediction(s, poses, 1.5, np.zeros(6), 1.0, 25.0)
    assert not body.ok.any()
    assert np.isinf(body.var).all()
