"""Algorithm 1 and Eq. 5: known answers by hand, and the vectorised search against a plain one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaplabel.core.fitting import BodySet, FitParams, cap_candidates, fit_rigid_bodies
from tests.core.reference import reference_fit

TRIANGLE = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 60.0, 0.0]])


def body_stats(
    shape: np.ndarray, bodies: BodySet, sd: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """D (exact distances of ``shape``) and A (constant) for every body's links."""
    mi = np.maximum(bodies.markers[:, bodies.pair_i], 0)
    mj = np.maximum(bodies.markers[:, bodies.pair_j], 0)
    mean = np.linalg.norm(shape[mi] - shape[mj], axis=2)
    return mean, np.full(mean.shape, sd)


def test_eq5_score_by_hand() -> None:
    """The body score is the mean over links of exp(-(D - D')² / 2A²), plus the motion term."""
    bodies = BodySet.from_lists([np.array([0, 1, 2])])
    mean, sd = body_stats(TRIANGLE, bodies, sd=2.0)
    pts = TRIANGLE + np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 0, 0]])  # marker 1 off by 3 mm in x
    cand = np.array([[0], [1], [2]])
    m2 = np.zeros((3, 1))
    params = FitParams(motion_weight=0.0)
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, m2, params)
    d01 = 103.0
    d12 = math.hypot(103.0, 60.0)
    expect = (
        math.exp(-((100 - d01) ** 2) / 8) + 1.0 + math.exp(-((math.hypot(100, 60) - d12) ** 2) / 8)
    ) / 3
    assert fit.body_score[0] == pytest.approx(expect, rel=1e-12)
    assert fit.assign.tolist() == [0, 1, 2]


def test_known_assignment_wins_over_permutations() -> None:
    """With each marker offered all three points, the true correspondence scores best."""
    bodies = BodySet.from_lists([np.array([0, 1, 2])])
    mean, sd = body_stats(TRIANGLE, bodies)
    order = np.array([2, 0, 1])
    pts = TRIANGLE[order] + 500.0  # shuffled and moved
    cand = np.tile(np.arange(3), (3, 1))
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, np.zeros((3, 3)), FitParams())
    assert np.array_equal(pts[fit.assign], TRIANGLE + 500.0)


def test_motion_decides_where_distances_cannot() -> None:
    """One visible link of a near-equilateral triangle fits either label: the motion model picks.

    The case of CMU/HDM05's wrist and finger markers (LWRA, LWRB, LFIN): LWRB is hidden and its
    grown gate reaches LFIN's point. Eq. 5 alone gives that point to LWRB (its link fits 0.2 mm
    better); with ``tie_z`` the marker the motion model is sure of keeps it.
    """
    bodies = BodySet.from_lists([np.array([0, 1, 2])])
    mean = np.array([[133.4, 132.0, 135.9]])  # links 0-1, 0-2, 1-2
    sd = np.array([[1.4, 2.2, 2.2]])
    pts = np.array([[0.0, 0.0, 0.0], [133.2, 0.0, 0.0]])
    cand = np.array([[0], [1], [1]])
    m2 = np.array([[0.5], [16.5], [3.6]])  # LWRB far from its prediction, LFIN on it
    paper = fit_rigid_bodies(bodies, mean, sd, pts, cand, m2, FitParams(tie_z=0.0))
    assert paper.assign.tolist() == [0, 1, -1]
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, m2, FitParams())
    assert fit.assign.tolist() == [0, -1, 1]
    assert reference_fit(bodies, mean, sd, pts, cand, m2, FitParams()).tolist() == [0, -1, 1]
    # a link off by more than tie_z deviations is not a tie: distances still decide
    far = np.array([[133.4, 120.0, 135.9]])
    fit = fit_rigid_bodies(bodies, far, sd, pts, cand, m2, FitParams())
    assert fit.assign.tolist() == [0, 1, -1]


def test_swapped_pair_scores_lower() -> None:
    """A body with two markers swapped scores lower than the right assignment."""
    shape = np.array([[0.0, 0, 0], [100, 0, 0], [0, 60, 0], [30, 30, 80]])
    bodies = BodySet.from_lists([np.arange(4)])
    mean, sd = body_stats(shape, bodies)
    right = fit_rigid_bodies(
        bodies, mean, sd, shape, np.arange(4)[:, None], np.zeros((4, 1)), FitParams()
    )
    swapped = fit_rigid_bodies(
        bodies, mean, sd, shape, np.array([[1], [0], [2], [3]]), np.zeros((4, 1)), FitParams()
    )
    assert right.body_score[0] > swapped.body_score[0]


def test_ghost_next_to_body_stays_unlabeled() -> None:
    """A ghost 15 mm from an occluded marker's place is not taken: the marker stays unassigned."""
    shape = np.array([[0.0, 0, 0], [100, 0, 0], [0, 60, 0], [30, 30, 80]])
    bodies = BodySet.from_lists([np.arange(4)])
    mean, sd = body_stats(shape, bodies)
    pts = np.vstack([shape[:3], shape[3] + [15.0, 0, 0]])  # marker 3 hidden, a ghost nearby
    cand = np.array([[0], [1], [2], [3]])
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, np.zeros((4, 1)), FitParams())
    assert fit.assign.tolist() == [0, 1, 2, -1]


def test_best_body_claims_contested_point_first() -> None:
    """Two bodies want one point; the better-fitting body gets it, the other leaves it."""
    a = TRIANGLE
    b = TRIANGLE + np.array([0.0, 0.0, 50.0])
    shape = np.vstack([a, b])
    bodies = BodySet.from_lists([np.array([0, 1, 2]), np.array([3, 4, 5])])
    mean, sd = body_stats(shape, bodies)
    pts = shape.copy()
    pts[5] = [500.0, 500.0, 500.0]  # body 2's marker 5 hidden; its candidate list offers point 2
    cand = np.array([[0, -1], [1, -1], [2, -1], [3, -1], [4, -1], [2, 5]])
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, np.zeros((6, 2)), FitParams())
    assert fit.assign.tolist() == [0, 1, 2, 3, 4, -1]


def test_shared_marker_is_tied_to_first_fixed_body() -> None:
    """A marker shared by two bodies keeps the point the first fixed body gave it."""
    shape = np.array([[0.0, 0, 0], [100, 0, 0], [0, 60, 0], [80, 90, 10], [20, 130, 40]])
    bodies = BodySet.from_lists([np.array([0, 1, 2]), np.array([2, 3, 4])])
    mean, sd = body_stats(shape, bodies)
    cand = np.tile(np.arange(5), (5, 1))
    fit = fit_rigid_bodies(bodies, mean, sd, shape, cand, np.zeros((5, 5)), FitParams())
    assert fit.assign.tolist() == [0, 1, 2, 3, 4]


def test_cap_keeps_best_candidates() -> None:
    """Capping a crowded body drops the worst candidates first and respects the cap."""
    bodies = BodySet.from_lists([np.arange(6)])
    cand = np.tile(np.arange(5), (6, 1))
    capped = cap_candidates(bodies, cand, 200)
    options = (capped >= 0).sum(axis=1) + 1
    assert np.prod(options) <= 200
    for row in capped:
        kept = row[row >= 0]
        assert np.array_equal(kept, np.arange(kept.size))  # a prefix: best kept


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_bodies=st.integers(1, 5), k=st.integers(1, 3))
def test_vectorised_search_equals_plain_algorithm_1(seed: int, n_bodies: int, k: int) -> None:
    """On random crowded frames the vectorised search labels exactly as the literal algorithm."""
    rng = np.random.default_rng(seed)
    n_markers = 3 * n_bodies + 2
    lists = []
    for _b in range(n_bodies):
        size = int(rng.integers(3, 6))
        lists.append(np.sort(rng.choice(n_markers, size=size, replace=False)).astype(np.intp))
    bodies = BodySet.from_lists(lists)
    shape = rng.normal(size=(n_markers, 3)) * 80.0
    mean, sd = body_stats(shape, bodies, sd=3.0)
    n_points = n_markers + 3
    pts = np.vstack([shape + rng.normal(size=shape.shape) * 2.0, rng.normal(size=(3, 3)) * 80.0])
    perm = rng.permutation(n_points)
    pts = pts[perm]
    inv = np.argsort(perm)
    # candidates: the true point (sometimes missing) plus random others, distinct per marker
    cand = np.full((n_markers, k), -1, dtype=np.intp)
    for m in range(n_markers):
        pool = list(rng.choice(n_points, size=k, replace=False))
        if rng.random() < 0.8 and inv[m] not in pool:
            pool[int(rng.integers(0, k))] = inv[m]
        n = int(rng.integers(1, k + 1))
        cand[m, :n] = pool[:n]
    m2 = np.where(cand >= 0, rng.random(cand.shape) * 9.0, np.inf)
    params = FitParams(unassigned_z=2.5, motion_weight=0.05)
    fit = fit_rigid_bodies(bodies, mean, sd, pts, cand, m2, params)
    ref = reference_fit(bodies, mean, sd, pts, cand, m2, params)
    assert fit.assign.tolist() == ref.tolist()
