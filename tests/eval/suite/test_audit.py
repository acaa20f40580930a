"""The truth audit flags implausible labels (spikes, rigid breaks, swaps, duplicates) only."""

from __future__ import annotations

import numpy as np

from mocaplabel.eval.suite.audit import audit_truth


def _walker(n: int = 200) -> np.ndarray:
    """Four markers of one rigid body translating and turning smoothly (mm, 120 Hz)."""
    t = np.arange(n) / 120.0
    shape = np.array([[0, 0, 0], [100, 0, 0], [0, 80, 0], [0, 0, 60]], dtype=np.float64)
    angle = 0.8 * t
    c, s = np.cos(angle), np.sin(angle)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    centre = np.stack([900.0 * t, 200.0 * np.sin(2 * t), 1000.0 + 0 * t], axis=1)
    return np.einsum("tij,mj->tmi", rot, shape) + centre[:, None, :]


SUBJECT = np.zeros(4, dtype=np.intp)


def test_clean_motion_flags_nothing() -> None:
    a = audit_truth(_walker(), SUBJECT)
    assert a.flagged.sum() == 0 and a.share == 0.0 and a.n_samples == 800


def test_an_out_and_back_jump_is_flagged_as_a_spike() -> None:
    pos = _walker()
    pos[100, 1] += [0.0, 0.0, 40.0]  # one sample 40 mm off, its neighbours in place
    pos[150:152, 2] += [30.0, 0.0, 0.0]  # two samples off
    a = audit_truth(pos, SUBJECT)
    assert a.flagged[100, 1] and a.flagged[150:152, 2].all()
    assert a.by_reason["spike"] == 3


def test_a_jump_of_a_rigid_marker_to_a_new_place_breaks_its_neighbours() -> None:
    """A marker that moves 25 mm on its body at once (it stays there) is flagged where the
    distances to its rigid neighbours jump, not afterwards."""
    pos = _walker()
    pos[120:, 3] += [0.0, 25.0, 0.0]
    a = audit_truth(pos, SUBJECT)
    assert a.flagged[120, 3] and a.by_reason["rigid"] >= 1
    assert not a.flagged[125:, 3].any()


def test_two_markers_that_trade_places_are_a_swap() -> None:
    pos = _walker()
    pos[80:, [1, 2]] = pos[80:, [2, 1]]  # from frame 80 on, each channel holds the other
    a = audit_truth(pos, SUBJECT)
    assert a.flagged[80, 1] and a.flagged[80, 2] and a.by_reason["swap"] == 2


def test_one_point_labeled_twice_is_a_duplicate() -> None:
    pos = _walker()
    pos[60, 0] = pos[60, 1]
    a = audit_truth(pos, SUBJECT)
    assert a.flagged[60, 0] and a.flagged[60, 1] and a.by_reason["duplicate"] == 2


def test_subjects_are_audited_apart_and_gaps_are_not_flagged() -> None:
    """Markers of two subjects never pair (a swap across people is the labeler's business),
    and a gap is no sample."""
    one = _walker()
    two = one.copy()
    two[:, :, 0] += 3000.0
    pos = np.concatenate([one, two], axis=1)
    pos[40:50, 5] = np.nan
    a = audit_truth(pos, np.array([0, 0, 0, 0, 1, 1, 1, 1]))
    assert a.flagged.sum() == 0 and a.n_samples == 1600 - 10
