"""Each label checked against its neighbourhood's pair distances; contradicted labels compete."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mocaplabel.core.labeler.params import VerifyParams
from mocaplabel.core.labeler.state import PRIOR_OBSERVATIONS, Prediction, Structure
from mocaplabel.core.labeler.verify import compete, contradicted, traded
from mocaplabel.core.types import FloatArray, IntArray

#: Markers A (0) and B (1), 80 mm apart, each with the rigid partners 2, 3, 4 (mm).
TRUE = np.array(
    [
        [0.0, 0.0, 1000.0],
        [80.0, 0.0, 1000.0],
        [10.0, 120.0, 1000.0],
        [110.0, 60.0, 1110.0],
        [-60.0, 90.0, 950.0],
    ]
)
P = VerifyParams()
ALL = np.ones(5, dtype=bool)


def structure(true: FloatArray = TRUE) -> Structure:
    """A and B each linked to 2, 3, 4 at their true distances (sd 1 mm, 100 frames)."""
    s = Structure.empty(5, 3, 100.0)
    for m in (0, 1):
        s.cand[m, :3] = [2, 3, 4]
        s.partners[m] = [2, 3, 4]
        s.link[m] = [0, 1, 2]
        s.mean[m, :3] = np.linalg.norm(true[2:] - true[m], axis=1)
        s.var[m, :3] = 1.0
        s.n[m, :3] = 100.0
    s.built = True
    return s


def no_motion() -> tuple[FloatArray, FloatArray, np.ndarray]:
    return np.full((5, 3), np.nan), np.full(5, np.inf), np.zeros(5, dtype=bool)


def positions_of(points: FloatArray, assign: IntArray) -> FloatArray:
    out = np.full((assign.size, 3), np.nan)
    out[assign >= 0] = points[assign[assign >= 0]]
    return out


def test_true_labels_are_not_contradicted() -> None:
    """Every link at its mean distance: nothing is contradicted."""
    assert not contradicted(structure(), TRUE.copy(), ALL, P).any()


def test_swapped_pair_is_contradicted() -> None:
    """A and B on each other's points: both break their links to 2, 3, 4."""
    pos = TRUE[[1, 0, 2, 3, 4]]
    assert contradicted(structure(), pos, ALL, P).tolist() == [True, True, False, False, False]


def test_small_offsets_and_single_broken_links_are_not_contradicted() -> None:
    """A 5 mm off (below link_mm) is kept; a partner on a wrong point breaks only one of A's
    three links (not most) and condemns nothing; a marker with one measured link is never
    contradicted."""
    s = structure()
    pos = TRUE.copy()
    pos[0] += [0.0, 0.0, 5.0]
    assert not contradicted(s, pos, ALL, P).any()
    pos = TRUE.copy()
    pos[2] += [0.0, 0.0, 60.0]
    assert not contradicted(s, pos, ALL, P).any()
    # A on B's point with only one partner measured: one link is not enough to judge
    pos = TRUE[[1, 0, 2, 3, 4]]
    measured = np.array([True, True, True, False, False])
    assert not contradicted(s, pos, measured, P).any()


def test_link_thresholds_come_from_the_params() -> None:
    """A 20 mm offset breaks the links at link_mm 8 but not at link_mm 50."""
    s = structure()
    pos = TRUE.copy()
    pos[0] += [0.0, -20.0, -20.0]
    assert contradicted(s, pos, ALL, P)[0]
    assert not contradicted(s, pos, ALL, VerifyParams(link_mm=50.0))[0]


def test_compete_gives_a_swapped_pair_their_points_back() -> None:
    """A holds B's point and B A's: re-assigned by their links, each gets its own."""
    points = TRUE.copy()
    assign = np.array([1, 0, 2, 3, 4])
    s = structure()
    bad = contradicted(s, positions_of(points, assign), ALL, P)
    out = compete(s, points, assign, bad, cKDTree(points), *no_motion())
    assert out.tolist() == [0, 1, 2, 3, 4]
    assert assign.tolist() == [1, 0, 2, 3, 4]  # the input is not changed


def test_compete_moves_a_marker_from_a_ghost_to_its_free_point() -> None:
    """A holds a ghost 20 mm beside its own point, which nobody holds: A moves to it."""
    ghost = TRUE[0] + [0.0, -20.0, -20.0]
    points = np.vstack([TRUE[1:], ghost, TRUE[0]])  # B, 2, 3, 4, ghost, A's point
    assign = np.array([4, 0, 1, 2, 3])
    s = structure()
    bad = contradicted(s, positions_of(points, assign), ALL, P)
    assert bad.tolist() == [True, False, False, False, False]
    out = compete(s, points, assign, bad, cKDTree(points), *no_motion())
    assert out.tolist() == [5, 0, 1, 2, 3]
    # without a tree the free points are not looked at: A keeps what it holds
    assert compete(s, points, assign, bad, None, *no_motion()).tolist() == assign.tolist()


def test_compete_breaks_a_tie_of_links_by_the_motion_prediction() -> None:
    """A's point and its mirror image through the plane of its partners fit every link alike:
    the one its motion prediction expects is taken."""
    a, b, c = TRUE[2], TRUE[3], TRUE[4]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    mirror = TRUE[0] - 2.0 * ((TRUE[0] - a) @ n) * n
    assert np.linalg.norm(mirror - TRUE[0]) < 60.0  # near enough to compete
    points = np.vstack([TRUE[1:], mirror, TRUE[0]])  # B, 2, 3, 4, mirror, A's point
    assign = np.array([4, 0, 1, 2, 3])  # A on the mirror
    s = structure()
    bad = np.array([True, False, False, False, False])
    tree = cKDTree(points)
    mu, var, ok = no_motion()
    mu[0], var[0], ok[0] = TRUE[0], 9.0, True
    assert compete(s, points, assign, bad, tree, mu, var, ok)[0] == 5
    mu[0] = mirror
    assert compete(s, points, assign, bad, tree, mu, var, ok)[0] == 4


def test_compete_keeps_the_point_of_a_marker_nobody_vouches_for() -> None:
    """A's partners are all contradicted themselves: A keeps what it holds."""
    ghost = TRUE[0] + [0.0, -20.0, -20.0]
    points = np.vstack([TRUE[1:], ghost, TRUE[0]])
    assign = np.array([4, 0, 1, 2, 3])
    bad = np.array([True, False, True, True, True])
    out = compete(structure(), points, assign, bad, cKDTree(points), *no_motion())
    assert out.tolist() == assign.tolist()


def test_compete_with_nothing_contradicted_returns_the_assignment() -> None:
    """No contradicted marker: the assignment comes back unchanged."""
    assign = np.array([0, 1, 2, 3, 4])
    out = compete(structure(), TRUE.copy(), assign, np.zeros(5, dtype=bool), None, *no_motion())
    assert out.tolist() == assign.tolist()


def _mirror_pair() -> tuple[Structure, FloatArray, FloatArray]:
    """A (0) and B (1) mirror images of each other through the plane of 2, 3, 4 (z = 1000):
    swapped, every distance holds. Their bodies put them at their true places, sd 3 mm."""
    pts = np.array(
        [
            [30.0, 40.0, 1060.0],
            [30.0, 40.0, 940.0],
            [0.0, 0.0, 1000.0],
            [120.0, 10.0, 1000.0],
            [20.0, 130.0, 1000.0],
        ]
    )
    s = structure(pts)
    return s, pts, pts[[1, 0, 2, 3, 4]]


def _body_at(where: FloatArray) -> Prediction:
    ok = np.array([True, True, False, False, False])
    return Prediction(mu=where.copy(), var=np.where(ok, 9.0, np.inf), ok=ok)


def test_a_mirror_swap_keeps_every_distance_but_not_its_pose() -> None:
    """Two markers swapped through their partners' plane keep every link (distances cannot
    tell), but each is far from where its body's pose puts it: contradicted."""
    s, true, swapped = _mirror_pair()
    assert not contradicted(s, swapped, ALL, P).any()
    assert contradicted(s, swapped, ALL, P, _body_at(true)).tolist() == [
        True,
        True,
        False,
        False,
        False,
    ]
    assert not contradicted(s, true, ALL, P, _body_at(true)).any()


def test_a_pose_seen_in_a_few_frames_only_does_not_overrule_a_label() -> None:
    """The same swap, the neighbourhoods seen in 5 frames (fewer than the prior counts as):
    they are not yet known to be rigid, so their poses condemn nothing; from 20 frames on they
    do."""
    s, true, swapped = _mirror_pair()
    s.n[:2, :3] = 5.0
    s.statistics_changed()
    assert not contradicted(s, swapped, ALL, P, _body_at(true)).any()
    s.n[:2, :3] = PRIOR_OBSERVATIONS
    s.statistics_changed()
    assert contradicted(s, swapped, ALL, P, _body_at(true))[:2].all()


def test_a_mirror_swap_is_undone_by_the_bodies_against_the_motion() -> None:
    """Each marker's motion followed the wrong point for a while (its prediction is there):
    the bodies' poses still give both their own points back; motion only breaks ties."""
    s, true, swapped = _mirror_pair()
    points = true
    assign = np.array([1, 0, 2, 3, 4])  # A holds B's point, B holds A's
    bad = np.array([True, True, False, False, False])
    motion_mu = swapped  # the motion of each marker predicts the point it holds
    motion_var = np.full(5, 4.0)
    out = compete(
        s, points, assign, bad, cKDTree(points), motion_mu, motion_var, ALL, _body_at(true)
    )
    assert out.tolist() == [0, 1, 2, 3, 4]


#: A (0) and B (1), 30 mm apart and partners of each other, alike towards partners 2 and 3
#: (equidistant) and told apart only by partner 4: a toe and a metatarsal towards heel and ankle.
ALIKE = np.array(
    [
        [0.0, 0.0, 1000.0],
        [30.0, 0.0, 1000.0],
        [15.0, 200.0, 1000.0],
        [15.0, -150.0, 1050.0],
        [-40.0, 20.0, 1000.0],
    ]
)


def alike_structure() -> Structure:
    """A linked to B, 2, 3, 4 and B to A, 2, 3, 4 at their true distances (sd 1 mm)."""
    s = Structure.empty(5, 4, 100.0)
    for m, others in ((0, [1, 2, 3, 4]), (1, [0, 2, 3, 4])):
        s.cand[m, :4] = others
        s.partners[m] = others
        s.link[m] = [0, 1, 2, 3]
        s.mean[m, :4] = np.linalg.norm(ALIKE[others] - ALIKE[m], axis=1)
        s.var[m, :4] = 1.0
        s.n[m, :4] = 100.0
    s.built = True
    return s


def test_a_trade_between_alike_neighbours_is_seen_where_a_vote_of_links_is_not() -> None:
    """A and B on each other's points break one link each of four: no vote condemns them,
    but each fits all its links better on the other's point, so both are marked."""
    s = alike_structure()
    pos = ALIKE[[1, 0, 2, 3, 4]]
    assert not contradicted(s, pos, ALL, P).any()
    bad = traded(s, pos, ALL, P)
    assert bad.tolist() == [True, True, False, False, False]
    assign = np.array([1, 0, 2, 3, 4])  # the competition gives them their points back
    out = compete(s, ALIKE.copy(), assign, bad, cKDTree(ALIKE), *no_motion())
    assert out.tolist() == [0, 1, 2, 3, 4]


def test_true_labels_and_small_offsets_are_not_trades() -> None:
    """On their own points, or A 5 mm off, or B hidden: nothing is marked."""
    s = alike_structure()
    assert not traded(s, ALIKE.copy(), ALL, P).any()
    pos = ALIKE.copy()
    pos[0] += [0.0, 0.0, 5.0]
    assert not traded(s, pos, ALL, P).any()
    pos = ALIKE[[1, 0, 2, 3, 4]]
    measured = np.array([True, False, True, True, True])
    assert not traded(s, pos, measured, P).any()


def plate_and_pelvis() -> tuple[Structure, FloatArray]:
    """A plate of three markers (0, 1, 2) and a pelvis of three (3, 4, 5) 200 mm below: each
    plate marker's partners are its two plate mates and the three pelvis markers, and every
    pair of the six is a candidate of each, at its distance (sd 1 mm, 100 frames)."""
    true = np.array(
        [
            [0.0, 0.0, 1000.0],
            [90.0, 0.0, 1000.0],
            [40.0, 70.0, 1000.0],
            [0.0, 0.0, 800.0],
            [120.0, 20.0, 800.0],
            [60.0, 90.0, 780.0],
        ]
    )
    s = Structure.empty(6, 5, 100.0)
    for m in range(6):
        others = [j for j in range(6) if j != m]
        s.cand[m, :5] = others
        s.mean[m, :5] = np.linalg.norm(true[others] - true[m], axis=1)
        s.var[m, :5] = 1.0
        s.n[m, :5] = 100.0
        if m < 3:
            s.partners[m] = others
            s.link[m] = np.arange(5)
    s.built = True
    return s, true


def test_links_a_bent_joint_breaks_do_not_contradict_a_plate() -> None:
    """The spine bends: the pelvis drops 40 mm. Each plate marker breaks three of its five
    links, but the pelvis markers break with its plate mates too: a bent joint, not a wrong
    label. A plate marker on a wrong point breaks with its mates as well and is contradicted."""
    s, true = plate_and_pelvis()
    bent = true.copy()
    bent[3:] += [0.0, 0.0, -40.0]
    measured = np.ones(6, dtype=bool)
    assert not contradicted(s, bent, measured, P)[:3].any()
    wrong = bent.copy()
    wrong[0] += [0.0, -60.0, 0.0]
    assert contradicted(s, wrong, measured, P)[0]
