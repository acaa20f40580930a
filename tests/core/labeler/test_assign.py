"""The frame's one assignment: mixture components per marker, pair costs, the exact matching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mocaplabel.core.labeler.assign import (
    Component,
    assign_frame,
    components,
    pair_costs,
    solve,
)
from mocaplabel.core.labeler.params import AssignParams
from mocaplabel.core.labeler.state import Prediction
from mocaplabel.core.types import FloatArray

R = 1.0
P = AssignParams()


def motion(mu: FloatArray, var: float = 9.0, wide: bool = False) -> Prediction:
    """A motion prediction at ``mu`` (NaN rows: none), sd 3 mm."""
    ok = np.all(np.isfinite(mu), axis=1)
    v = np.where(ok, var, np.inf)
    return Prediction(mu.copy(), v, ok, np.where(ok, 400.0, np.inf) if wide else None)


def test_components_without_body_are_the_motion_prediction_and_its_jolt() -> None:
    """No body: the motion prediction (weight 1 - ε_m) and, when given, its wide version (ε_m);
    each with the measurement variance added."""
    mu = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    comps = components(motion(mu, wide=True), None, None, R, P)
    assert len(comps) == 2
    wide, narrow = comps
    assert wide.logw == pytest.approx(math.log(P.motion_outlier))
    assert narrow.logw == pytest.approx(math.log(1.0 - P.motion_outlier))
    np.testing.assert_allclose(narrow.var, 9.0 + R)
    np.testing.assert_allclose(wide.var, 400.0 + R)
    assert narrow.ok.all()
    assert len(components(motion(mu), None, None, R, P)) == 1


def test_fused_component_is_the_precision_weighted_product() -> None:
    """Motion and body both predicting: the fused centre is precision-weighted, its variance
    1 / (1/S + 1/σ²); a marker with only one prediction gets that one at full weight."""
    mu = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    body = Prediction(
        np.array([[10.0, 0.0, 0.0], [np.nan, np.nan, np.nan], [200.0, 0.0, 0.0]]),
        np.array([36.0, np.inf, 4.0]),
        np.array([True, False, True]),
    )
    comps = components(motion(mu), body, None, R, P)
    em, eb = P.motion_outlier, P.body_outlier
    fused = next(c for c in comps if c.logw == pytest.approx(math.log((1 - em) * (1 - eb))))
    assert fused.ok.tolist() == [True, False, False]
    # S = 9, σ² = 36: weights 4/5, 1/5
    np.testing.assert_allclose(fused.mu[0], [2.0, 0.0, 0.0])
    assert fused.var[0] == pytest.approx(1.0 / (1 / 9 + 1 / 36) + R)
    only_m = next(c for c in comps if c.ok.tolist() == [False, True, False])
    np.testing.assert_allclose(only_m.mu[1], mu[1])
    assert only_m.logw == pytest.approx(math.log(1 - em))
    only_b = next(c for c in comps if c.ok.tolist() == [False, False, True])
    np.testing.assert_allclose(only_b.mu[2], [200.0, 0.0, 0.0])
    assert only_b.var[2] == pytest.approx(4.0 + R)


def test_found_prediction_is_one_more_component() -> None:
    """A found point enters as a component of weight 1/2 at its place."""
    mu = np.array([[np.nan, np.nan, np.nan]])
    found = Prediction(np.array([[5.0, 5.0, 5.0]]), np.array([9.0]), np.array([True]))
    comps = components(motion(mu), None, found, R, P)
    last = comps[-1]
    assert last.logw == pytest.approx(math.log(0.5))
    np.testing.assert_allclose(last.mu, found.mu)
    assert last.ok.tolist() == [True]


def test_pair_costs_negative_only_near_and_cheaper_when_closer() -> None:
    """A point at a prediction costs less than one 5 mm off; a point 100 mm off is no pair."""
    comps = [Component(np.zeros((1, 3)), np.array([10.0]), 0.0, np.array([True]))]
    points = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    rows, cols, cost = pair_costs(points, comps, P)
    assert rows.tolist() == [0, 0]
    assert sorted(cols.tolist()) == [0, 1]
    assert (cost < 0).all()
    at = dict(zip(cols.tolist(), cost.tolist(), strict=True))
    # the Gaussian's exponent: 5 mm off costs 25 / (2 · 10) more
    assert at[1] - at[0] == pytest.approx(25.0 / 20.0)


def test_solve_takes_the_best_total_not_the_greedy_pair() -> None:
    """m0 prefers p0 (-10 vs -9) but m1 can only take p0 (-9): the optimum gives m0 p1."""
    rows = np.array([0, 0, 1])
    cols = np.array([0, 1, 0])
    cost = np.array([-10.0, -9.0, -9.0])
    assign, taken = solve(2, 2, rows, cols, cost)
    assert assign.tolist() == [1, 0]
    np.testing.assert_allclose(taken, [-9.0, -9.0])


def test_solve_gives_each_point_to_one_marker_only() -> None:
    """Two markers wanting one point: only the cheaper gets it, the other is missing; a
    marker with no pair at all is missing."""
    assign, taken = solve(3, 1, np.array([0, 1]), np.array([0, 0]), np.array([-5.0, -7.0]))
    assert assign.tolist() == [-1, 0, -1]
    assert taken.tolist() == [0.0, -7.0, 0.0]
    empty = np.zeros(0, dtype=np.intp)
    assign, _ = solve(3, 2, empty, empty, np.zeros(0))
    assert assign.tolist() == [-1, -1, -1]


@pytest.mark.parametrize("n", [60, 200])
def test_solve_matches_an_independent_optimum_on_a_larger_frame(n: int) -> None:
    """n markers, n points, three negative-cost pairs each (seeded; small and large enough for
    the dense and the sparse solver): solve's total equals the optimum of the same problem as
    a dense square assignment, each point is taken once and each taken cost is its pair's."""
    rng = np.random.default_rng(n)
    pairs = {(m, int(q)) for m in range(n) for q in rng.choice(n, size=3, replace=False)}
    rows = np.array([m for m, _ in sorted(pairs)], dtype=np.intp)
    cols = np.array([q for _, q in sorted(pairs)], dtype=np.intp)
    cost = -rng.uniform(0.5, 10.0, size=rows.size)
    assign, taken = solve(n, n, rows, cols, cost)
    got = assign[assign >= 0]
    assert np.unique(got).size == got.size
    lookup = {(int(m), int(q)): float(c) for m, q, c in zip(rows, cols, cost, strict=True)}
    for m in np.flatnonzero(assign >= 0):
        assert taken[m] == lookup[(int(m), int(assign[m]))]
    # reference: markers + ghosts against points + missing, absent pairs forbidden
    big = 1e6
    square = np.full((2 * n, 2 * n), big)
    square[rows, cols] = cost
    square[np.arange(n), n + np.arange(n)] = 0.0
    square[n:, :n][np.eye(n, dtype=bool)] = 0.0
    square[n:, n:] = 0.0
    r, c = linear_sum_assignment(square)
    best = float(square[r, c].sum())
    assert float(taken.sum()) == pytest.approx(best)


def test_assign_frame_prefers_missing_to_an_implausible_point() -> None:
    """The only point is 30 mm from a marker predicted to 3 mm: the marker is missing and
    the point left unlabeled."""
    comps = components(motion(np.zeros((1, 3))), None, None, R, P)
    assign, cost = assign_frame(np.array([[30.0, 0.0, 0.0]]), comps, P)
    assert assign.tolist() == [-1]
    assert cost.tolist() == [0.0]


def test_assign_frame_labels_near_points_leaves_ghost_and_missing() -> None:
    """Three markers, points near two of them and a ghost 1 m away: each near point to its
    marker, the ghost unlabeled, the marker with no point missing."""
    mu = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 80.0, 0.0]])
    points = np.array([[51.0, 1.0, 0.0], [1000.0, 1000.0, 1000.0], [1.0, -1.0, 0.5]])
    comps = components(motion(mu, wide=True), None, None, R, P)
    assign, cost = assign_frame(points, comps, P)
    assert assign.tolist() == [2, 0, -1]
    assert (cost[:2] < 0).all()
    assert cost[2] == 0.0


def test_assign_frame_picks_the_nearest_consistent_assignment() -> None:
    """Two markers 10 mm apart and two points, each 2 mm from one of them: no swap, and each
    point is taken once."""
    mu = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    points = np.array([[12.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    comps = components(motion(mu), None, None, R, P)
    assign, _ = assign_frame(points, comps, P)
    assert assign.tolist() == [1, 0]
    # one point between them: one marker only
    one, _ = assign_frame(np.array([[4.0, 0.0, 0.0]]), comps, P)
    assert sorted(one.tolist()) == [-1, 0]


def test_assign_frame_forbid_leaves_a_pair_out() -> None:
    """A forbidden (marker, point) pair is never taken: the marker takes the other point or
    stays missing."""
    mu = np.array([[0.0, 0.0, 0.0]])
    points = np.array([[0.5, 0.0, 0.0], [4.0, 0.0, 0.0]])
    comps = components(motion(mu), None, None, R, P)
    free, _ = assign_frame(points, comps, P)
    assert free.tolist() == [0]
    forbid = np.array([[True, False]])
    assign, _ = assign_frame(points, comps, P, forbid=forbid)
    assert assign.tolist() == [1]
    assign, _ = assign_frame(points, comps, P, forbid=np.array([[True, True]]))
    assert assign.tolist() == [-1]


def test_assign_frame_body_overrules_a_motion_prediction_on_the_wrong_point() -> None:
    """Motion predicts marker 0 at point B's place but its body, sure, puts it at point A;
    marker 1's motion and body agree on B: the body's reading wins (0 → A, 1 → B)."""
    a, b = np.array([0.0, 0.0, 0.0]), np.array([8.0, 0.0, 0.0])
    mot = motion(np.array([b, b]))
    body = Prediction(np.array([a, b]), np.array([2.25, 2.25]), np.array([True, True]))
    comps = components(mot, body, None, R, P)
    assign, _ = assign_frame(np.array([a, b]), comps, P)
    assert assign.tolist() == [0, 1]


def test_assign_frame_with_no_points_or_no_predictions() -> None:
    """No points: every marker missing; no marker predicted: nothing taken."""
    mu = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    comps = components(motion(mu), None, None, R, P)
    assign, _ = assign_frame(np.zeros((0, 3)), comps, P)
    assert assign.tolist() == [-1, -1]
    none = components(motion(np.full((2, 3), np.nan)), None, None, R, P)
    assign, _ = assign_frame(np.array([[0.0, 0.0, 0.0]]), none, P)
    assert assign.tolist() == [-1, -1]
