"""Rigid neighbourhoods learned from tracking: pair statistics, partners, shapes, new markers."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.labeler import structure as st
from mocaplabel.core.labeler.params import StructureParams
from mocaplabel.core.labeler.state import CANDIDATES, Structure
from mocaplabel.core.types import FloatArray
from tests.core.labeler.bodies import REF, ROT, SHIFT, neighbourhood, rotation, world

RIGID_SD = 10.0
ONE = np.zeros(6, dtype=np.intp)  # one subject


def fresh(first: FloatArray, subject_of: np.ndarray = ONE, k: int = 5) -> Structure:
    s = Structure.empty(first.shape[0], k, RIGID_SD**2)
    st.start_from_frame(s, first, subject_of)
    return s


def slot(s: Structure, m: int, j: int) -> int:
    """Where ``j`` sits among ``m``'s candidates."""
    return int(np.flatnonzero(s.cand[m] == j)[0])


def moving_body(frames: int, swing_mm: float = 60.0) -> FloatArray:
    """``(F, 6, 3)``: markers 0-4 (REF's first five rows) a rigid body turning and moving;
    marker 5 beside it, swinging ``swing_mm`` back and forth (not rigid to it)."""
    out = np.empty((frames, 6, 3))
    for f in range(frames):
        r = rotation([0.2, 0.3, 1.0], 0.03 * f)
        body = REF[:5] @ r.T + [5.0 * f, 0.0, 1000.0]
        loose = body[0] + [0.0, 150.0 + swing_mm * (-1.0) ** f, 0.0]
        out[f] = np.vstack([body, loose])
    return out


def learn(s: Structure, frames: FloatArray, alpha: float = 0.0) -> None:
    """Frames 1.. into the statistics (frame 0 is the one the structure started from)."""
    for pos in frames[1:]:
        st.update_statistics(s, pos, np.all(np.isfinite(pos), axis=1), alpha)


def test_start_from_frame_takes_the_nearest_markers_of_the_same_subject() -> None:
    """Candidates are the subject's other markers, nearest first; none across subjects, none
    for a marker absent from the first frame."""
    first = np.array(
        [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [30.0, 0.0, 0.0], [5.0, 0.0, 0.0], [np.nan] * 3]
    )
    subject_of = np.array([0, 0, 0, 1, 0])
    s = fresh(first, subject_of)
    assert s.cand.shape == (5, CANDIDATES)
    assert s.cand[0, :3].tolist() == [1, 2, -1]
    assert s.cand[2, :2].tolist() == [1, 0]
    assert (s.cand[3] == -1).all()  # alone in its subject
    assert (s.cand[4] == -1).all()  # not seen
    assert not (s.cand[:4] == 4).any()


def test_the_first_frame_is_each_pairs_first_observation_and_makes_bodies() -> None:
    """Started from one frame, each candidate pair has that frame's distance as its mean and
    one observation, and the prior holds the pairs rigid: every marker has a neighbourhood
    before any motion is seen."""
    first = REF[:6] + np.array([0.0, 0.0, 1000.0])
    s = fresh(first)
    k = slot(s, 0, 1)
    assert s.n[0, k] == 1
    assert s.mean[0, k] == pytest.approx(float(np.linalg.norm(first[0] - first[1])))
    st.choose_partners(s, first[None], StructureParams(partners=5))
    assert s.built
    assert s.has_body.all()


def test_update_statistics_converges_to_the_pair_mean_and_variance() -> None:
    """Distances alternating 98/102 mm: the running mean is 100 mm, the variance 4 mm², both
    ways round, with one observation per frame."""
    frames = np.zeros((200, 2, 3))
    frames[:, 1, 0] = 100.0 + 2.0 * (-1.0) ** np.arange(200)
    s = fresh(frames[0], np.zeros(2, dtype=np.intp))
    learn(s, frames)
    for m, j in ((0, 1), (1, 0)):
        k = slot(s, m, j)
        assert s.mean[m, k] == pytest.approx(100.0)
        assert s.var[m, k] == pytest.approx(4.0)
        assert s.n[m, k] == 200


def test_update_statistics_follows_a_change_exponentially() -> None:
    """With weight alpha, a pair whose distance moves from 100 to 110 mm follows it."""
    frames = np.zeros((300, 2, 3))
    frames[:, 1, 0] = np.where(np.arange(300) < 100, 100.0, 110.0)
    s = fresh(frames[0], np.zeros(2, dtype=np.intp))
    learn(s, frames, alpha=0.1)
    assert s.mean[0, slot(s, 0, 1)] == pytest.approx(110.0, abs=0.01)


def test_update_statistics_clips_a_wrong_label() -> None:
    """One frame with the pair 1 m off after 200 calm ones moves the mean by at most
    CLIP_SD posterior sds times the frame's weight, and leaves unmeasured pairs alone."""
    frames = np.zeros((200, 3, 3))
    frames[:, 1, 0] = 100.0 + 2.0 * (-1.0) ** np.arange(200)
    frames[:, 2, 1] = 50.0
    s = fresh(frames[0], np.zeros(3, dtype=np.intp))
    learn(s, frames)
    k = slot(s, 0, 1)
    before = s.mean[0, k]
    limit = st.CLIP_SD * np.sqrt(s.posterior_var()[0, k])
    n_before = s.n.copy()
    wrong = frames[-1].copy()
    wrong[1, 0] = 1100.0
    measured = np.array([True, True, False])
    st.update_statistics(s, wrong, measured, 0.0)
    assert 0.0 < s.mean[0, k] - before <= limit / 201 + 1e-12
    assert s.n[0, slot(s, 0, 2)] == n_before[0, slot(s, 0, 2)]  # marker 2 unmeasured


def test_choose_partners_picks_rigid_partners_and_not_a_swinging_marker() -> None:
    """Markers 0-4 rigid, 5 swinging: each body marker's neighbourhood is the other four; its
    reference shape is the last frame; the structure is built and old poses forgotten."""
    frames = moving_body(30)
    s = fresh(frames[0])
    learn(s, frames)
    assert not s.built
    s.pose_age[:] = 0.0
    st.choose_partners(s, frames, StructureParams(partners=5, rigid_sd_mm=RIGID_SD))
    assert s.built
    for m in range(5):
        parts = s.partners[m][s.partners[m] >= 0]
        assert sorted(parts.tolist()) == sorted(set(range(5)) - {m})
        assert s.cand[m, s.link[m][s.partners[m] >= 0]].tolist() == parts.tolist()
    assert 5 not in s.partners
    assert (s.partners[5] == -1).all()
    rows = [0, *s.partners[0][:4].tolist()]
    np.testing.assert_allclose(s.ref[0, :5], frames[-1, rows])
    assert s.ref_ok[0, :5].all() and not s.ref_ok[0, 5]
    assert np.isinf(s.pose_age[:5]).all()
    assert s.has_body[:5].all() and not s.has_body[5]


def _jittered(frames: int, markers: list[int]) -> FloatArray:
    """moving_body with ``markers`` jittering by 3 mm (seeded)."""
    out = moving_body(frames)
    rng = np.random.default_rng(1)
    for m in markers:
        out[:, m] += rng.normal(0.0, 3.0, size=(frames, 3))
    return out


def test_choose_partners_takes_the_most_rigid_first() -> None:
    """With room for three partners, the one whose distance jitters by 3 mm loses to the exact
    ones."""
    frames = _jittered(40, [4])
    s = fresh(frames[0], k=3)
    learn(s, frames)
    st.choose_partners(s, frames, StructureParams(partners=3, rigid_sd_mm=RIGID_SD))
    assert sorted(s.partners[0].tolist()) == [1, 2, 3]
    # with room for four it is rigid enough to join
    s4 = fresh(frames[0], k=4)
    learn(s4, frames)
    st.choose_partners(s4, frames, StructureParams(partners=4, rigid_sd_mm=RIGID_SD))
    assert sorted(s4.partners[0].tolist()) == [1, 2, 3, 4]


def test_partner_that_stops_being_rigid_leaves() -> None:
    """A partner that starts swinging once its neighbourhood was chosen is dropped at the
    next choice."""
    calm = moving_body(30)
    s = fresh(calm[0])
    learn(s, calm)
    p = StructureParams(partners=5, rigid_sd_mm=RIGID_SD)
    st.choose_partners(s, calm, p)
    assert 4 in s.partners[0]
    bent = moving_body(60)[30:]
    bent[:, 4] += np.array([0.0, 0.0, 80.0]) * ((-1.0) ** np.arange(30))[:, None]
    learn(s, bent)
    st.choose_partners(s, bent, p)
    assert 4 not in s.partners[0]
    assert sorted(s.partners[0][s.partners[0] >= 0].tolist()) == [1, 2, 3]


def test_drop_loose_removes_a_partner_the_frame_it_stops_being_rigid() -> None:
    """Once its distance's posterior sd passes ``rigid_sd_mm``, a partner leaves at once with
    its reference row, and drop_loose names the markers that lost one; choosing again gives
    the marker the partners that stayed rigid."""
    calm = moving_body(30)
    s = fresh(calm[0])
    learn(s, calm)
    p = StructureParams(partners=5, rigid_sd_mm=RIGID_SD)
    st.choose_partners(s, calm, p)
    assert st.drop_loose(s, RIGID_SD).size == 0  # all rigid: nothing leaves
    before = s.partners.copy()
    bent = moving_body(90)[30:]
    bent[:, 4] += np.array([0.0, 0.0, 80.0]) * ((-1.0) ** np.arange(60))[:, None]
    frames = 0
    for pos in bent:
        frames += 1
        st.update_statistics(s, pos, np.ones(6, dtype=bool), 0.0)
        sd = np.sqrt(s.posterior_var()[0, slot(s, 0, 4)])
        lost = st.drop_loose(s, RIGID_SD)
        if sd > RIGID_SD:
            break
        assert 0 not in lost  # rigid enough still: it stays
    assert frames > 1 and 0 in lost and 4 not in s.partners[0]
    row = 1 + int(np.flatnonzero(before[0] == 4)[0])
    assert not s.ref_ok[0, row]
    keep = before != 4
    assert (s.partners[:4][keep[:4]] == before[:4][keep[:4]]).all()  # only 4 left the others
    st.choose_partners(s, bent, p)
    assert sorted(s.partners[0][s.partners[0] >= 0].tolist()) == [1, 2, 3]


def test_no_new_neighbourhood_without_a_frame_measuring_it() -> None:
    """Rigid candidates but no history frame with the marker and three partners measured: the
    neighbourhood is not changed (no reference shape can be made). A neighbour measured with
    three of its partners takes the hidden marker in, its reference row unknown."""
    frames = moving_body(30)
    s = fresh(frames[0])
    learn(s, frames)
    blind = frames.copy()
    blind[:, 0] = np.nan
    st.choose_partners(s, blind, StructureParams(partners=5, rigid_sd_mm=RIGID_SD))
    assert (s.partners[0] == -1).all()
    assert not s.ref_ok[0].any()
    assert 0 in s.partners[1]
    row = 1 + int(np.flatnonzero(s.partners[1] == 0)[0])
    assert not s.ref_ok[1, row]
    assert s.ref_ok[1, 0] and s.has_body[1]


def test_update_shapes_blends_measured_rows_and_rejects_far_ones() -> None:
    """A fitted pose (ROT, SHIFT): a row 2 mm off moves half way at beta 0.5, a row 100 mm
    off is not blended, an unknown row is set from this frame, an unfitted marker is left."""
    s = neighbourhood(REF)
    s.ref[0, 3] = np.nan
    s.ref_ok[0, 3] = False
    pos = world()
    off = np.array([0.0, 2.0, 0.0])
    pos[1] += off
    pos[2] += [100.0, 0.0, 0.0]
    r = np.tile(np.eye(3), (6, 1, 1))
    r[0] = ROT
    t = np.zeros((6, 3))
    t[0] = SHIFT
    fitted = np.array([True, False, False, False, False, False])
    before = s.ref.copy()
    st.update_shapes(s, r, t, fitted, pos, np.ones(6, dtype=bool), 0.5)
    np.testing.assert_allclose(s.ref[0, 1], REF[1] + 0.5 * (ROT.T @ off), atol=1e-9)
    np.testing.assert_allclose(s.ref[0, 2], REF[2])
    np.testing.assert_allclose(s.ref[0, 3], REF[3], atol=1e-9)
    assert s.ref_ok[0, :6].all()
    np.testing.assert_allclose(s.ref[0, [0, 4, 5]], REF[[0, 4, 5]], atol=1e-9)
    np.testing.assert_array_equal(s.ref[1:], before[1:])


def test_add_marker_gives_candidates_and_enters_it_among_theirs() -> None:
    """Marker 3, acquired after a window it was followed in: its candidates are its subject's
    markers by mean distance, with the window's statistics; each candidate lists it back;
    the other subject is left alone."""
    first = np.array(
        [
            [0.0, 0.0, 0.0],
            [100.0, 0.0, 0.0],
            [0.0, 200.0, 0.0],
            [np.nan, np.nan, np.nan],
            [30.0, 0.0, 0.0],
            [0.0, 30.0, 0.0],
        ]
    )
    subject_of = np.array([0, 0, 0, 0, 1, 1])
    s = fresh(first, subject_of)
    window = np.repeat(first[None], 4, axis=0)
    gap = np.array([48.0, 52.0, 48.0, 52.0])  # distance from marker 0
    window[:, 3] = np.stack([np.zeros(4), np.zeros(4), gap], axis=1)
    st.add_marker(s, 3, window, subject_of)
    assert s.cand[3, :3].tolist() == [0, 1, 2]  # 50, ~111, ~150 mm
    assert (s.cand[3, 3:] == -1).all()
    assert s.mean[3, 0] == pytest.approx(50.0)
    assert s.var[3, 0] == pytest.approx(4.0)
    assert s.n[3, :3].tolist() == [4, 4, 4]
    d1 = np.linalg.norm(window[:, 3] - window[:, 1], axis=1)
    assert s.mean[3, 1] == pytest.approx(d1.mean())
    for j in (0, 1, 2):
        k = slot(s, j, 3)
        assert s.mean[j, k] == pytest.approx(s.mean[3, slot(s, 3, j)])
    assert not (s.cand[4:] == 3).any()


def test_start_from_models_takes_statistics_and_counts_them_as_many_frames() -> None:
    """Model means and sds become the candidates' statistics (var = sd²), weighted as
    MODEL_OBSERVATIONS frames; the structure is marked built."""
    mean = np.array([[0.0, 100.0, 200.0], [100.0, 0.0, 150.0], [200.0, 150.0, 0.0]])
    sd = np.array([[0.0, 1.0, 2.0], [1.0, 0.0, 3.0], [2.0, 3.0, 0.0]])
    s = Structure.empty(3, 2, RIGID_SD**2)
    st.start_from_models(s, mean, sd, np.zeros((3, 3)), np.zeros(3, dtype=np.intp))
    assert s.built
    assert s.cand[0, :2].tolist() == [1, 2]
    assert s.cand[2, :2].tolist() == [1, 0]
    np.testing.assert_allclose(s.mean[2, :2], [150.0, 200.0])
    np.testing.assert_allclose(s.var[2, :2], [9.0, 4.0])
    assert (s.n[:, :2] == st.MODEL_OBSERVATIONS).all()
    assert (s.n[:, 2:] == 0.0).all()
