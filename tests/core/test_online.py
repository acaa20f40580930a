"""The online labeler end to end: bootstrap, training, tracking, recovery, and its interface."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import pytest

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.online import OnlineLabeler, OnlineParams
from mocaplabel.core.types import FLAG_MEASURED, FLAG_RECOVERED, Labeler
from mocaplabel.errors import InputError, LabelingError
from mocaplabel.eval.metrics import score
from mocaplabel.eval.run import evaluate
from mocaplabel.sim.presets import named_scene, synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.conftest import require_shared


def run_labeler(scene: Scene, labeler: Labeler) -> float:
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    results = [labeler.label(scene.frame(t)) for t in range(1, scene.n_frames)]
    return float(score(scene, results).accuracy)


@pytest.fixture(scope="module")
def interacting_scene() -> Scene:
    return synthetic_scene(3, n_frames=600, seed=3)


def test_labels_interacting_people_far_better_than_closest_point(interacting_scene: Scene) -> None:
    """Three synthetic people who meet (noise, 3 % occlusion, ghosts): the online labeler stays
    above 99 % while closest point falls well below."""
    online = run_labeler(interacting_scene, OnlineLabeler())
    baseline = run_labeler(interacting_scene, ClosestPointLabeler())
    assert online >= 0.99
    assert online - baseline >= 0.08


def test_recovers_hidden_markers_close_to_truth(interacting_scene: Scene) -> None:
    """Occluded markers are reported as recovered, and the median error is a few millimetres."""
    lab = OnlineLabeler()
    lab.start(interacting_scene.labels, interacting_scene.first_frame(), interacting_scene.rate)
    results = [lab.label(interacting_scene.frame(t)) for t in range(1, interacting_scene.n_frames)]
    metrics = score(interacting_scene, results, body_scale=lab.body_scale())
    assert metrics.n_recovered > 100
    assert metrics.recovery_median_mm < 5.0
    assert metrics.recovery_median_rel < 0.05


def test_result_flags_and_indices_are_consistent(interacting_scene: Scene) -> None:
    """Every marker is measured, recovered or occluded; measured ones sit on their input point;
    no input point is given to two markers; unlabeled lists exactly the points not taken."""
    lab = OnlineLabeler()
    lab.start(interacting_scene.labels, interacting_scene.first_frame(), interacting_scene.rate)
    for t in range(1, 200):
        pts = interacting_scene.frame(t)
        r = lab.label(pts)
        taken = r.point_index[r.point_index >= 0]
        assert np.unique(taken).size == taken.size
        meas = (r.flags & FLAG_MEASURED) != 0
        assert np.array_equal(meas, r.point_index >= 0)
        assert np.array_equal(r.positions[meas], pts[r.point_index[meas]])
        rec = (r.flags & FLAG_RECOVERED) != 0
        assert not (rec & meas).any()
        assert np.isfinite(r.positions[rec]).all()
        assert sorted(np.concatenate([taken, r.unlabeled]).tolist()) == list(range(len(pts)))
        assert ((r.confidence >= 0) & (r.confidence <= 1)).all()


def test_trains_after_the_bootstrap_window() -> None:
    """The models are fitted after train_frames frames; every marker is in a body of 3+."""
    scene = synthetic_scene(1, n_frames=400, seed=1)
    lab = OnlineLabeler(OnlineParams(train_frames=30))
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, 29):
        lab.label(scene.frame(t))
    assert not lab.trained
    lab.label(scene.frame(29))
    assert lab.trained
    assert lab.training_report_ is not None
    covered = np.unique(np.concatenate(lab.bodies_ or []))
    assert covered.size == scene.n_markers
    assert min(len(b) for b in lab.bodies_ or []) >= 3


def test_process_noise_adapts_to_motion_faster_than_training() -> None:
    """Markers moving faster than in training get a larger q (and keep their labels)."""
    rate = 120.0
    t = np.arange(200) / rate
    base = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]])
    # still for 60 frames (training), then the whole body swings 300 mm back and forth at 1.5 Hz
    sway = 150 * (1 - np.cos(2 * np.pi * 1.5 * np.maximum(t - 0.5, 0.0)))
    swing = np.stack([sway, np.zeros_like(t), np.zeros_like(t)], axis=1)
    frames = base[None] + swing[:, None, :]
    labels = ["A:a", "A:b", "A:c", "A:d"]
    qs = {}
    for beta in (0.0, 0.2):
        # (the training's q sits at the floor: a low one leaves room to see it grow)
        params = OnlineParams(train_frames=40, noise_adaptation=beta, accel_floor=2000.0)
        lab = OnlineLabeler(params)
        lab.start(labels, frames[0], rate)
        hits = 0
        for k in range(1, 200):
            r = lab.label(frames[k])
            hits += int((r.point_index == np.arange(4)).all())
        assert lab.kalman_ is not None
        qs[beta] = lab.kalman_.q.copy()
        assert hits == 199  # labels stay right either way on this clean case
    assert np.all(qs[0.2] > 2.0 * qs[0.0])


def test_interface_errors() -> None:
    """label() before start() and malformed frames raise our errors."""
    lab = OnlineLabeler()
    with pytest.raises(LabelingError):
        lab.label(np.zeros((3, 3)))
    with pytest.raises(InputError):
        lab.start(["A:x", "A:y"], np.zeros((3, 3)), 120.0)
    lab.start(["A:x", "A:y", "A:z"], np.eye(3) * 100, 120.0)
    with pytest.raises(InputError):
        lab.label(np.zeros((4, 2)))
    with pytest.raises(InputError):
        lab.label(np.array([[np.nan, 0, 0]]))
    with pytest.raises(InputError, match="recovery"):
        OnlineParams(recovery="magic")
    with pytest.raises(InputError, match="reacquire_s"):
        OnlineParams(reacquire_s=-1.0)
    with pytest.raises(InputError, match="identify_every_s"):
        OnlineParams(identify_every_s=float("nan"))
    with pytest.raises(InputError, match="unswap_joint_every_s"):
        OnlineParams(unswap_joint_every_s=-1.0)
    with pytest.raises(InputError, match="model_accel_floor"):
        OnlineParams(model_accel_floor=0.0)
    with pytest.raises(InputError, match="accel_floor"):
        OnlineParams(accel_floor=float("inf"))
    with pytest.raises(InputError, match="twin_mm"):
        OnlineParams(twin_mm=-1.0)
    with pytest.raises(InputError, match="twin_fit_mm"):
        OnlineParams(twin_fit_mm=float("nan"))
    with pytest.raises(InputError, match="twin_near_sd_mm"):
        OnlineParams(twin_near_sd_mm=-1.0)
    with pytest.raises(InputError, match="rescue_link_mm"):
        OnlineParams(rescue_link_mm=float("nan"))
    with pytest.raises(InputError, match="near_margin"):
        OnlineParams(near_margin=-1.0)
    with pytest.raises(InputError, match="twin_near_max"):
        OnlineParams(twin_near_max=-1)
    with pytest.raises(InputError, match="twin_margin_frac"):
        OnlineParams(twin_margin_frac=1.0)


def test_empty_frames_do_not_break_tracking() -> None:
    """A frame with no points leaves every marker unmeasured, and tracking continues after it."""
    scene = synthetic_scene(1, n_frames=400, seed=2)
    lab = OnlineLabeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, 80):
        lab.label(scene.frame(t))
    empty = lab.label(np.zeros((0, 3)))
    assert (empty.point_index < 0).all()
    results = [lab.label(scene.frame(t)) for t in range(81, 200)]
    later = results[-1]
    assert (later.point_index >= 0).mean() > 0.9


def test_real_recordings_scene() -> None:
    """Five CMU/HDM05 performers interacting: the online labeler beats closest point clearly."""
    data = require_shared()
    scene = named_scene("cmu-hdm05", data, n_frames=600)
    report = evaluate(scene, {"online": OnlineLabeler}, progress=False)
    acc = {run.labeler: run.metrics.accuracy for run in report.runs}
    assert acc["online"] >= 0.93
    assert acc["online"] - acc["closest-point"] >= 0.1


def test_elapsed_frames_keep_tracking_when_frames_are_dropped() -> None:
    """A real-time server drops frames and says how many passed: labels stay right."""
    scene = synthetic_scene(2, n_frames=400, seed=6)
    accs = {}
    for tell in (False, True):
        lab = OnlineLabeler()
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        for t in range(1, 80):
            lab.label(scene.frame(t))
        correct = total = 0
        for t in range(80, 400, 3):  # two frames of three dropped
            r = lab.label(scene.frame(t), elapsed=3 if tell else 1)
            truth = scene.frame_truth(t)
            real = np.flatnonzero(truth >= 0)
            correct += int(np.count_nonzero(r.point_index[truth[real]] == real))
            total += real.size
        accs[tell] = correct / total
    assert accs[True] > 0.97
    assert accs[True] >= accs[False]
    with pytest.raises(InputError, match="elapsed"):
        lab.label(scene.frame(1), elapsed=0)


def test_repair_gives_a_marker_its_own_point_back_from_a_ghost() -> None:
    """Algorithm 1 gave marker 0 a ghost (point 1, far from its prediction) while its own point
    (point 0, right on the prediction) stayed free: the repair gives it back. Marker 1 holds a
    far point too, but the near one is taken: left alone, as is marker 2's plausible choice."""
    from mocaplabel.core.online import _repair

    cand = np.array([[0, 1], [3, 2], [2, -1]])
    cm2 = np.array([[0.2, 8.0], [7.5, 1.0], [0.5, np.inf]])
    assign = np.array([1, 3, 2])
    _repair(assign, cand, cm2, far=6.0, near=3.0)
    assert assign.tolist() == [0, 3, 2]


def _tracked_until(t: int) -> tuple[Scene, OnlineLabeler, np.ndarray, np.ndarray]:
    """One synthetic subject at 30 Hz, no ghosts or gaps, labeled up to frame ``t`` - 1; frame
    ``t``'s points and, per marker, the index of its true point."""
    scene = synthetic_scene(1, n_frames=480, downsample=4, seed=2, ghost_rate=0.0,
                            occlusion_fraction=0.0)  # fmt: skip
    lab = OnlineLabeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for k in range(1, t):
        lab.label(scene.frame(k))
    truth = scene.frame_truth(t)
    right = np.full(len(scene.labels), -1)
    right[truth[truth >= 0]] = np.flatnonzero(truth >= 0)
    return scene, lab, scene.frame(t), right


def _predicted_m2(lab: OnlineLabeler, pts: np.ndarray, rate: float) -> np.ndarray:
    """The step-1 ``m²`` of ``label()`` for the next frame, without moving the labeler's filters."""
    kal = copy.deepcopy(lab.kalman_)
    assert kal is not None
    kal.predict(1.0 / rate)
    return kal.mahalanobis_sq(pts, min_var=lab.params.min_innovation_sd_mm**2)


def test_a_marker_on_a_ghost_next_to_its_own_free_point_takes_its_point() -> None:
    """One synthetic subject tracked for 2 s at 30 Hz, then a ghost 7 mm from one marker. Holding
    the ghost while its own point is free, a marker with three or more body-mates measured in
    both frames takes its point back (their last-frame shape fitted to this frame says where it
    is: within 1-4 mm here); holding its own point, it keeps it. LSHO is only in 3-marker bodies:
    two mates cannot place it, and without the filter's ``m²`` it is left alone. With it, its
    filter prefers its own point and its near-rigid neighbours (the body-mates and the markers
    of low training ``A`` to it) place it closer to its own point: it takes it back too."""
    scene, lab, pts, right = _tracked_until(70)
    for name in ("LHEE", "RWRA", "T10", "LSHO"):
        m = scene.labels.index(f"{scene.subjects[0]}:{name}")
        own = int(right[m])
        with_ghost = np.vstack([pts, pts[own] + np.array([4.0, -4.0, 4.0])])  # 6.9 mm away
        ghost = with_ghost.shape[0] - 1
        m2 = _predicted_m2(lab, with_ghost, scene.rate)
        assert m2[m, own] < m2[m, ghost], name  # (the filter alone would get it right here)
        wrong = right.copy()
        wrong[m] = ghost
        lab._twins(with_ghost, wrong, None)
        if name == "LSHO":
            assert wrong[m] == ghost and np.array_equal(np.delete(wrong, m), np.delete(right, m))
        else:
            assert np.array_equal(wrong, right), name
        wrong = right.copy()
        wrong[m] = ghost
        lab._twins(with_ghost, wrong, m2)
        assert np.array_equal(wrong, right), name
        for with_m2 in (None, m2):
            kept = right.copy()
            lab._twins(with_ghost, kept, with_m2)
            assert np.array_equal(kept, right), name


def test_the_filter_alone_does_not_move_a_marker_to_a_free_point() -> None:
    """The second twins test needs both the filter and the neighbours: a marker holding its own
    point keeps it when only its filter prefers a free point 7 mm away (``m²`` made up here),
    and takes the free point when the neighbours agree."""
    scene, lab, pts, right = _tracked_until(70)
    m = scene.labels.index(f"{scene.subjects[0]}:LSHO")
    own = int(right[m])
    with_ghost = np.vstack([pts, pts[own] + np.array([4.0, -4.0, 4.0])])
    ghost = with_ghost.shape[0] - 1
    m2 = _predicted_m2(lab, with_ghost, scene.rate)
    m2[m, ghost] = 0.5 * m2[m, own]  # the filter prefers the ghost
    kept = right.copy()
    lab._twins(with_ghost, kept, m2)
    assert np.array_equal(kept, right)
    # the neighbours prefer the free point when the marker holds the ghost instead
    wrong = right.copy()
    wrong[m] = ghost
    m2[m, ghost], m2[m, own] = m2[m, own], m2[m, ghost]
    lab._twins(with_ghost, wrong, m2)
    assert np.array_equal(wrong, right)


def test_body_mates_that_miss_both_points_need_a_margin_in_proportion() -> None:
    """The first twins test moves a marker to a free point its body-mates put closer than its
    own by ``twin_margin_mm`` and by ``twin_margin_frac`` of its own point's error: here they put
    its own point 13 mm away and a free one 10 mm away. A 3 mm gain clears the 2 mm margin, but
    not a quarter of 13 mm: the marker keeps its point (with ``twin_margin_frac`` = 0 it moves)."""
    from mocaplabel.core.recovery import kabsch

    scene, lab, pts, right = _tracked_until(70)
    m = scene.labels.index(f"{scene.subjects[0]}:RWRA")
    prev = lab._prev_pos
    assert prev is not None
    mates = lab._mates[m][lab._mates[m] >= 0]
    assert mates.size >= 3
    rot, shift = kabsch(prev[mates][None], pts[right[mates]][None], np.ones((1, mates.size)))
    est = rot[0] @ prev[m] + shift[0]  # where the body-mates put the marker
    moved = np.vstack([pts, est + np.array([0.0, 10.0, 0.0])])  # a free point 10 mm away
    moved[right[m]] = est + np.array([13.0, 0.0, 0.0])  # its own point, 13 mm away
    ghost = moved.shape[0] - 1
    for frac, expect in ((0.25, right[m]), (0.0, ghost)):
        lab.params = dataclasses.replace(lab.params, twin_margin_frac=frac)
        held = right.copy()
        lab._twins(moved, held, None)
        assert held[m] == expect
        assert np.array_equal(np.delete(held, m), np.delete(right, m))


def _step_calls(
    monkeypatch: pytest.MonkeyPatch, step: str, settings: dict[str, OnlineParams]
) -> dict[str, tuple[int, int]]:
    """Per labeler settings: calls of the method ``step`` and frames tracked, in the first 59
    frames of one synthetic subject at 30 Hz."""
    calls: list[int] = []
    real = getattr(OnlineLabeler, step)

    def counting(self: OnlineLabeler, *args: Any) -> None:
        calls.append(1)
        real(self, *args)

    monkeypatch.setattr(OnlineLabeler, step, counting)
    scene = synthetic_scene(1, n_frames=480, downsample=4, seed=2)
    seen = {}
    for key, params in settings.items():
        calls.clear()
        lab = OnlineLabeler(params)
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        tracked = 0
        for k in range(1, 60):
            tracked += lab.trained  # (frames after the bootstrap are tracked)
            lab.label(scene.frame(k))
        seen[key] = (len(calls), tracked)
    return seen


def test_the_twins_step_runs_in_every_frame_unless_turned_off(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``label()`` runs the twins step once per tracked frame; ``twin_mm=0`` turns it off."""
    settings = {"on": OnlineParams(twin_mm=20.0), "off": OnlineParams(twin_mm=0.0)}
    seen = _step_calls(monkeypatch, "_twins", settings)
    assert seen["on"][0] == seen["on"][1] > 30
    assert seen["off"][0] == 0


def _link_fit(lab: OnlineLabeler, pts: np.ndarray, assign: np.ndarray, m: int, x: int) -> float:
    """Sum of ``z²`` of marker ``m``'s links to its measured body-mates, were it at point ``x``."""
    mean, sd = lab._link_stats()
    _, z, ok = lab._link_errors(pts, assign, np.array([m]), np.array([x]), mean, sd)
    return float((z[ok] ** 2).sum())


def test_a_marker_on_a_ghost_that_fits_its_links_worse_takes_its_free_point_back() -> None:
    """One synthetic subject tracked for 2 s at 30 Hz; a ghost 8 mm from a heel marker's point,
    moved towards one body-mate and away from the rest. Holding the ghost while its own point is
    free, the marker takes its point back: the links fit it far better (``z²`` summed over
    the measured body-mates). Holding its own point, it keeps it. A point inside the gate of
    another marker measured in the last frame is not taken (it is likely that marker's)."""
    scene, lab, pts, right = _tracked_until(70)
    m = scene.labels.index(f"{scene.subjects[0]}:LHEE")
    own = int(right[m])
    mates = lab._mates[m][lab._mates[m] >= 0]
    toward = pts[right[mates[0]]] - pts[own]
    ghost_at = pts[own] + 8.0 * toward / np.linalg.norm(toward)
    with_ghost = np.vstack([pts, ghost_at])
    ghost = with_ghost.shape[0] - 1
    m2 = _predicted_m2(lab, with_ghost, scene.rate)
    mean, sd = lab._link_stats()
    wrong = right.copy()
    wrong[m] = ghost
    fit_ghost, fit_own = (_link_fit(lab, with_ghost, wrong, m, x) for x in (ghost, own))
    assert fit_ghost > fit_own + lab.params.near_margin + 10.0  # (the setup: a clear case)
    moved = wrong.copy()
    lab._near_points(with_ghost, moved, m2, mean, sd)
    assert np.array_equal(moved, right)
    kept = right.copy()
    lab._near_points(with_ghost, kept, m2, mean, sd)
    assert np.array_equal(kept, right)
    # a free point inside the gate of another marker measured last frame is left to it
    other = int(np.flatnonzero(lab._unseen == 0)[0])
    assert other != m
    claimed = m2.copy()
    claimed[other, own] = 1.0
    held = wrong.copy()
    lab._near_points(with_ghost, held, claimed, mean, sd)
    assert np.array_equal(held, wrong)


def test_the_near_point_step_runs_in_every_tracked_frame_unless_turned_off(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``label()`` runs the near-point step once per tracked frame; ``near_margin=0`` turns it
    off."""
    settings = {"on": OnlineParams(near_margin=6.0), "off": OnlineParams(near_margin=0.0)}
    seen = _step_calls(monkeypatch, "_near_points", settings)
    assert seen["on"][0] == seen["on"][1] > 30
    assert seen["off"][0] == 0


def test_a_free_point_that_fits_no_better_is_left_alone() -> None:
    """A ghost 7 mm from a marker's own point, across its links, is not taken by a marker
    holding its own point, nor is its own point taken back by a marker holding the ghost: the
    links cannot tell them apart by ``near_margin``. LSHO has two body-mates (T10, LUPA); the
    ghost lies square to both lines, so both distances barely change."""
    scene, lab, pts, right = _tracked_until(70)
    m = scene.labels.index(f"{scene.subjects[0]}:LSHO")
    own = int(right[m])
    mates = lab._mates[m][lab._mates[m] >= 0]
    assert mates.size == 2
    a, b = (pts[right[k]] - pts[own] for k in mates)
    across = np.cross(a, b)
    with_ghost = np.vstack([pts, pts[own] + 7.0 * across / np.linalg.norm(across)])
    ghost = with_ghost.shape[0] - 1
    m2 = _predicted_m2(lab, with_ghost, scene.rate)
    m2[m, ghost] = m2[m, own]  # the motion model cannot tell either
    mean, sd = lab._link_stats()
    for held in (own, ghost):
        assign = right.copy()
        assign[m] = held
        before = assign.copy()
        lab._near_points(with_ghost, assign, m2, mean, sd)
        assert np.array_equal(assign, before), held


def test_a_rescue_onto_a_point_every_body_mate_contradicts_is_taken_back() -> None:
    """A marker rescued (by a wide gate) onto a ghost 15 mm from one of its body-mates, which
    the model puts far from it, loses the ghost: every measured link is off by more than
    ``rescue_link_mm`` and ``rescue_link_z`` deviations. Rescued onto its own point, which fits
    its links, it keeps it; a marker that was not rescued is not judged. A point that persists
    (contradicted again in the next frame, where the last one was moved on by the filter's
    velocity) is kept: a marker that slipped on the suit, not a ghost."""
    scene, lab, pts, right = _tracked_until(70)
    m = scene.labels.index(f"{scene.subjects[0]}:LANK")
    own = int(right[m])
    mate = int(lab._mates[m][0])
    mean, sd = lab._link_stats()
    dt = 1.0 / scene.rate
    err, _, ok = lab._link_errors(pts, right, np.array([m]), np.array([own]), mean, sd)
    assert ok.sum() >= 2 and np.abs(err[ok]).max() < 5.0  # its own point fits its links
    with_ghost = np.vstack([pts, pts[right[mate]] + np.array([15.0, 0.0, 0.0])])
    ghost = with_ghost.shape[0] - 1
    rescued = np.zeros(right.size, dtype=bool)
    rescued[m] = True
    on_own = right.copy()
    lab._drop_contradicted(with_ghost, on_own, rescued, mean, sd, dt)
    assert np.array_equal(on_own, right)
    not_rescued = right.copy()
    not_rescued[m] = ghost
    lab._drop_contradicted(with_ghost, not_rescued, ~rescued, mean, sd, dt)
    assert not_rescued[m] == ghost
    on_ghost = right.copy()
    on_ghost[m] = ghost
    lab._drop_contradicted(with_ghost, on_ghost, rescued, mean, sd, dt)
    assert on_ghost[m] == -1 and np.array_equal(np.delete(on_ghost, m), np.delete(right, m))
    assert lab.kalman_ is not None
    again = with_ghost.copy()
    again[ghost] += lab.kalman_.vel[m] * dt + np.array([0.0, 3.0, 0.0])  # where it went on to
    kept = right.copy()
    kept[m] = ghost
    lab._drop_contradicted(again, kept, rescued, mean, sd, dt)
    assert kept[m] == ghost
    # a ghost by another body-mate, far from the last one, is dropped again
    other = int(lab._mates[m][1])
    elsewhere = with_ghost.copy()
    elsewhere[ghost] = pts[right[other]] + np.array([15.0, 0.0, 0.0])
    assert np.linalg.norm(elsewhere[ghost] - again[ghost]) > 2 * lab.params.rescue_link_mm
    dropped = right.copy()
    dropped[m] = ghost
    lab._drop_contradicted(elsewhere, dropped, rescued, mean, sd, dt)
    assert dropped[m] == -1


def test_link_tables_name_each_markers_body_links() -> None:
    """Each marker's link table holds, per body-mate, a body holding both and the pair's slot."""
    _, lab, _, _ = _tracked_until(40)
    bs = lab._bodyset
    for m in range(lab._mates.shape[0]):
        for w in np.flatnonzero(lab._mates[m] >= 0):
            b, k = lab._link_body[m, w], lab._link_pair[m, w]
            assert {int(bs.markers[b, bs.pair_i[k]]), int(bs.markers[b, bs.pair_j[k]])} == {
                m,
                int(lab._mates[m, w]),
            }


def test_take_near_gives_free_points_near_the_rigid_estimate() -> None:
    """Free points within the radius of an estimate are taken one-to-one; taken or far ones not."""
    from mocaplabel.core.online import _take_near

    pts = np.array([[0.0, 0, 0], [100.0, 0, 0], [3.0, 0, 0], [50.0, 0, 0]])
    assign = np.array([0, -1, -1, -1])  # marker 0 holds point 0
    est = np.array([[1.0, 0, 0], [2.0, 0, 0], [80.0, 0, 0]])  # markers 1, 2, 3
    got = _take_near(pts, assign, np.array([1, 2, 3]), est, radius=10.0)
    assert sorted(got.tolist()) == [1] or sorted(got.tolist()) == [2]
    assert sorted(assign[1:3].tolist()) == [-1, 2]  # point 2 once; point 0 was taken
    assert assign[3] == -1  # nothing within 10 mm of 80


def _without(scene: Scene, hide: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``t`` of ``scene`` with the points of the markers ``hide`` (a mask) removed."""
    pts, truth = scene.frame(t), scene.frame_truth(t)
    keep = ~((truth >= 0) & hide[np.maximum(truth, 0)])
    return pts[keep], truth[keep]


def _hits(truth: np.ndarray, point_index: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """Per marker of ``markers``: it holds its own point (False where it has none)."""
    own = np.full(point_index.shape[0], -2)
    real = np.flatnonzero(truth >= 0)
    own[truth[real]] = real
    return np.asarray(point_index[markers] == own[markers])


def test_marker_absent_from_first_frame_and_training_is_acquired_from_a_sibling() -> None:
    """A knee marker hidden in the labeled first frame and the whole training window has no
    structure of its own; another subject with the same marker set says where it should be,
    and the point that stays there rigidly is labeled (and is never labeled with this off)."""
    scene = synthetic_scene(3, n_frames=400, seed=3)
    knee = scene.labels.index("Ada:LKNE")
    hide = np.zeros(scene.n_markers, dtype=bool)
    hide[knee] = True
    first = scene.first_frame()
    first[knee] = np.nan
    shown = np.flatnonzero(scene.visible[200:, knee]) + 200
    for frames, want in ((5, 0.95), (0, 0.0)):
        lab = OnlineLabeler(OnlineParams(orphan_frames=frames))
        lab.start(scene.labels, first, scene.rate)
        held = []
        for t in range(1, scene.n_frames):
            pts, truth = (
                _without(scene, hide, t) if t < 150 else (scene.frame(t), scene.frame_truth(t))
            )
            r = lab.label(pts)
            if t in shown:
                held.append(bool(_hits(truth, r.point_index, np.array([knee]))[0]))
        if want:
            assert np.mean(held) >= want
        else:
            assert not any(held)


def test_subject_that_outruns_its_filters_is_identified_again_at_once() -> None:
    """A subject jumps 200 mm in one frame (as in a fast move at a low rate): its markers take no
    point, or a few wrong ones, so none stays unseen long; it is identified afresh that frame
    because most of its markers have no point, or none of its bodies has (counting only the
    markers unseen for ``reacquire_s``, it is not)."""
    scene = synthetic_scene(2, n_frames=400, seed=1)
    name = scene.labels[-1].split(":")[0]
    second = np.array([i for i, x in enumerate(scene.labels) if x.startswith(name + ":")])
    jump = 250
    shares = {}
    for free in (True, False):
        lab = OnlineLabeler(OnlineParams(reidentify_free=free, reacquire_bodies=free))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        share = []
        for t in range(1, jump + 6):
            pts, truth = scene.frame(t).copy(), scene.frame_truth(t)
            if t >= jump:
                pts[(truth >= 0) & np.isin(truth, second), 2] += 200.0
            r = lab.label(pts)
            if t >= jump:
                visible = np.isin(second, truth)
                share.append(float(_hits(truth, r.point_index, second)[visible].mean()))
        shares[free] = share
    assert min(shares[True]) >= 0.8
    assert max(shares[False]) < 0.5


def test_refit_keeps_the_structure_of_a_subject_away_during_its_window() -> None:
    """A subject out of the volume for the whole refit window keeps the bodies it was trained
    with (a refit from no data would leave it without any), and is labeled when it returns."""
    scene = synthetic_scene(2, n_frames=700, seed=2)
    name = scene.labels[-1].split(":")[0]
    away = np.array([x.startswith(name + ":") for x in scene.labels])
    lab = OnlineLabeler(OnlineParams(refit_times=1))
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    before: list[list[int]] | None = None
    share = []
    for t in range(1, scene.n_frames):
        if t == 60:
            before = sorted(b.tolist() for b in lab.bodies_ or [] if away[b].all())
        pts, truth = (
            _without(scene, away, t) if 60 <= t < 560 else (scene.frame(t), scene.frame_truth(t))
        )
        r = lab.label(pts)
        if t >= 600:
            idx = np.flatnonzero(away)
            share.append(_hits(truth, r.point_index, idx)[np.isin(idx, truth)].mean())
    assert lab._refits == 1
    after = sorted(b.tolist() for b in lab.bodies_ or [] if away[b].all())
    assert before and after == before
    assert np.mean(share) >= 0.8  # most of it (its right arm is often placed wrong on return)


def test_a_body_that_outran_its_filters_is_looked_for_at_once() -> None:
    """A hand jumps 60 mm while its forearm is hidden: none of its markers has a point, so it is
    identified again the next frame instead of after ``reacquire_s`` (off: still lost in
    the two frames after the jump; the growing gates find it later)."""
    scene = synthetic_scene(2, n_frames=400, seed=1)
    hand = np.array([scene.labels.index(f"Ada:{m}") for m in ("LWRA", "LWRB", "LFIN")])
    arm = np.array([scene.labels.index(f"Ada:{m}") for m in ("LUPA", "LELB", "LFRM")])
    found = {}
    for on in (True, False):
        lab = OnlineLabeler(OnlineParams(reacquire_bodies=on))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        held = []
        for t in range(1, 262):
            pts, truth = scene.frame(t).copy(), scene.frame_truth(t)
            if t >= 250:
                pts[np.isin(truth, hand), 0] += 60.0
                keep = ~np.isin(truth, arm)
                pts, truth = pts[keep], truth[keep]
            r = lab.label(pts)
            if t > 250:
                visible = np.isin(hand, truth)
                held.append(float(_hits(truth, r.point_index, hand)[visible].mean()))
        assert lab.bodies_ is not None and any(set(hand) <= set(b.tolist()) for b in lab.bodies_)
        found[on] = held
    assert min(found[True]) >= 0.6
    assert max(found[False][:2]) < 0.5


def test_reidentification_does_not_take_a_look_alikes_points() -> None:
    """Two instances of one person (same body, same motion, 600 mm apart) both lose 40 % of their
    markers for 10 frames and are identified afresh: a finding far from where a subject's
    markers were a moment ago is refused, so no label moves to the twin (without it, some do)."""
    scene = synthetic_scene(1, n_frames=400, seed=4, ghost_rate=0.0, occlusion_fraction=0.0)
    m = scene.n_markers
    labels = list(scene.labels) + [x.replace("Ada:", "Twin:") for x in scene.labels]
    off = np.array([600.0, 0.0, 0.0])
    hidden = np.random.default_rng(0).choice(m, size=int(0.4 * m), replace=False)
    swapped = {}
    for near in (300.0, 0.0):
        # (both twins identified together, as without the one-subject-per-frame limit)
        lab = OnlineLabeler(OnlineParams(reidentify_near_mm=near, reidentify_per_frame=0))
        lab.start(labels, np.concatenate([scene.first_frame(), scene.first_frame() + off]), 120.0)
        swapped[near] = 0
        for t in range(1, scene.n_frames):
            p, tr = scene.frame(t), scene.frame_truth(t)
            pts = np.concatenate([p, p + off])
            truth = np.concatenate([tr, np.where(tr >= 0, tr + m, tr)])
            if 200 <= t < 210:
                keep = ~np.isin(truth % m, hidden)
                pts, truth = pts[keep], truth[keep]
            r = lab.label(pts)
            own = np.full(2 * m, -2)
            real = np.flatnonzero(truth >= 0)
            own[truth[real]] = real
            twin = np.concatenate([own[m:], own[:m]])  # each marker's twin's point
            swapped[near] += int(np.sum((r.point_index >= 0) & (r.point_index == twin)))
    assert swapped[300.0] == 0
    assert swapped[0.0] > 0


def test_bootstrap_lasts_at_most_train_max_seconds() -> None:
    """At 30 Hz closest point errs sooner: the 50-frame bootstrap is capped at 0.84 s (25 frames);
    at 120 Hz it keeps the paper's 50, and a cap of 0 restores 50 at any rate."""
    scene = synthetic_scene(1, n_frames=800, downsample=4, seed=1)
    assert scene.rate == 30.0
    for params, frames in ((OnlineParams(), 25), (OnlineParams(train_max_seconds=0.0), 50)):
        lab = OnlineLabeler(params)
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        for t in range(1, frames - 1):
            lab.label(scene.frame(t))
        assert not lab.trained
        lab.label(scene.frame(frames - 1))
        assert lab.trained


def test_at_most_one_subject_is_identified_afresh_per_frame(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Two subjects hidden for a second come back together: identification from nothing (tens
    of ms each) runs for one subject per frame, the one that waited longest first; both are
    labeled again within a few frames (started from models)."""
    import mocaplabel.core.identify as ident
    from mocaplabel.eval.run import models_from_truth

    scene = synthetic_scene(2, n_frames=500, seed=2)
    models = models_from_truth(scene)
    calls: list[int] = []
    real_identify = ident.identify

    def counting(*args: object, **kwargs: object) -> ident.Identification:
        known = kwargs.get("known")
        assert isinstance(known, list)
        calls[-1] += sum(k is None for k in known)
        return real_identify(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ident, "identify", counting)
    most = {}
    for cap in (1, 0):
        lab = OnlineLabeler(OnlineParams(reidentify_per_frame=cap))
        lab.start_models(models, scene.rate)
        share = []
        calls.clear()
        for t in range(1, 420):
            calls.append(0)
            pts, truth = scene.frame(t), scene.frame_truth(t)
            if 280 <= t < 400:
                pts, truth = pts[truth < 0], truth[truth < 0]  # only ghosts
            r = lab.label(pts)
            if t >= 400:
                real = np.flatnonzero(truth >= 0)
                share.append(float(np.mean(r.point_index[truth[real]] == real)))
        most[cap] = max(calls)
        assert min(share[5:]) >= 0.85  # (a few arm markers are often placed late on return)
    assert most == {1: 1, 0: 2}


def test_identification_keeps_its_schedule_in_seconds_at_any_frame_rate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A marker hidden for a second is looked for after the same time (``reacquire_s``, 1/12 s)
    and as often per second of capture (``identify_every_s``, 1/60 s) at 120 and at 60 Hz: 10
    frames then every second frame at 120 Hz, 5 frames then every frame at 60 Hz."""
    import mocaplabel.core.identify as ident

    real_identify = ident.identify
    calls: list[int] = []

    def counting(*args: object, **kwargs: object) -> ident.Identification:
        calls.append(frame[0])
        return real_identify(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ident, "identify", counting)
    frame = [0]
    seen = {}
    for down in (1, 2):
        scene = synthetic_scene(1, n_frames=960, downsample=down, seed=3, ghost_rate=0.0,
                                occlusion_fraction=0.0)  # fmt: skip
        hidden = scene.labels.index("Ada:LFIN")
        start, stop = round(3 * scene.rate), round(4 * scene.rate)  # after the refits
        lab = OnlineLabeler()
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        calls.clear()
        for t in range(1, stop):
            frame[0] = t
            pts, truth = scene.frame(t), scene.frame_truth(t)
            lab.label(pts[truth != hidden] if t >= start else pts)
        looked = [t for t in calls if t >= start]
        first = (looked[0] - start + 1) / scene.rate  # seconds unseen when first looked for
        per_second = len(looked) / ((stop - looked[0]) / scene.rate)
        seen[scene.rate] = (first, per_second)
    for first, per_second in seen.values():
        assert first == pytest.approx(1 / 12, abs=1 / 120)  # (within one frame)
        assert per_second == pytest.approx(60, rel=0.05)
    assert set(seen) == {120.0, 60.0}


def test_a_wrist_pair_that_traded_points_is_judged_on_both_markers() -> None:
    """One synthetic subject from a labeled first frame: at frame 464 its two wrist markers, a
    near-symmetric pair, trade points. Each one's median error over its few reference pairs
    stays under ``unswap_bad_mm``, but together their squared deviations are far off and fit
    once traded back: given back within 10 frames (``unswap_joint``), whether the test runs every
    frame or every 1/30 s (the default: every fourth frame); without it they stay swapped to the
    end of the take."""
    scene = synthetic_scene(1, n_frames=600, seed=0)
    wrist = [scene.labels.index(f"Ada:{m}") for m in ("LWRA", "LWRB")]
    wrong: dict[str, list[int]] = {}
    for name, params in (
        ("every frame", OnlineParams(unswap_joint_every_s=0.0)),
        ("default", OnlineParams()),
        ("off", OnlineParams(unswap_joint=False)),
    ):
        lab = OnlineLabeler(params)
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        frames = []
        for t in range(1, scene.n_frames):
            r = lab.label(scene.frame(t))
            truth = scene.frame_truth(t)
            own = [np.flatnonzero(truth == m) for m in wrist]
            if any(r.point_index[m] != o[0] for m, o in zip(wrist, own, strict=True) if o.size):
                frames.append(t)
        wrong[name] = frames
    for name in ("every frame", "default"):
        assert wrong[name] and wrong[name][-1] - wrong[name][0] < 10, name
    assert wrong["off"][-1] == scene.n_frames - 1 and len(wrong["off"]) > 100


class _CountingJoint(OnlineLabeler):
    """The online labeler, counting the runs of its joint traded-points test."""

    joint_runs = 0

    def _unswap_joint(self, pts: np.ndarray, assign: np.ndarray) -> None:
        self.joint_runs += 1
        super()._unswap_joint(pts, assign)


def test_the_joint_test_runs_every_thirtieth_of_a_second_at_any_rate() -> None:
    """``unswap_joint_every_s`` = 1/30 s: the joint test runs in every fourth tracked frame at
    120 Hz and in every frame at 30 Hz; 0 runs it every frame."""
    runs: dict[tuple[int, float], int] = {}
    for k in (1, 4):
        scene = synthetic_scene(1, n_frames=480, seed=0, downsample=k)
        for every in (1 / 30, 0.0):
            lab = _CountingJoint(OnlineParams(unswap_joint_every_s=every))
            lab.start(scene.labels, scene.first_frame(), scene.rate)
            for t in range(1, scene.n_frames):
                lab.label(scene.frame(t))
            runs[(k, every)] = lab.joint_runs
    assert runs[(1, 0.0)] > 300
    assert abs(runs[(1, 1 / 30)] - runs[(1, 0.0)] / 4) <= 1
    assert runs[(4, 1 / 30)] == runs[(4, 0.0)] > 50


def test_a_marker_that_slipped_on_the_suit_keeps_its_label() -> None:
    """After the refit a finger marker slips 25 mm along the hand (its true point moves): the
    hand's pairs disagree with the trained ``D`` for good, so the consistency check keeps
    dropping its labels; identification places them nowhere else, so they are kept
    (``suspect_keep``). Without that the hand is unlabeled every third frame."""
    scene = synthetic_scene(2, n_frames=900, seed=1, ghost_rate=0.0, occlusion_fraction=0.0)
    hand = [scene.labels.index(f"Ada:{m}") for m in ("LFIN", "LWRA", "LWRB")]
    slip = 700  # (the refit is at about frame 530)
    for t in range(slip, scene.n_frames):
        tr = scene.truth[t]
        away = tr[hand[0]] - 0.5 * (tr[hand[1]] + tr[hand[2]])
        scene.points[t, scene.point_marker[t] == hand[0]] += 25.0 * away / np.linalg.norm(away)
    right = {}
    for keep in (True, False):
        lab = OnlineLabeler(OnlineParams(suspect_keep=keep))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        ok = []
        for t in range(1, scene.n_frames):
            r = lab.label(scene.frame(t))
            if t >= slip + 20:
                truth = scene.frame_truth(t)
                own = [int(np.flatnonzero(truth == m)[0]) for m in hand]
                ok.append(float(np.mean(r.point_index[hand] == own)))
        right[keep] = float(np.mean(ok))
    assert right[True] == 1.0
    assert right[False] < 0.95


def test_two_markers_that_traded_points_get_them_back() -> None:
    """The tracks of two far-apart markers of one subject are exchanged (as after a swap the
    motion model then follows): judged on the pairs rigid in the first structure, the two
    labels trade back within a frame, and stay right. With ``unswap`` off, the rescues that
    gave each the other's point are taken back (every body-mate contradicts them), and the two
    are found again within 10 frames; with that test off too, they stay swapped."""
    scene = synthetic_scene(2, n_frames=300, seed=5, ghost_rate=0.0, occlusion_fraction=0.0)
    a, b = scene.labels.index("Ada:LWRA"), scene.labels.index("Ada:RWRA")
    right = {}
    for on, link_mm in ((True, 15.0), (False, 15.0), (False, 0.0)):
        lab = OnlineLabeler(OnlineParams(unswap=on, rescue_link_mm=link_mm))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        held = []
        for t in range(1, scene.n_frames):
            if t == 200:
                assert lab.kalman_ is not None
                lab.kalman_.swap(a, b)  # both filters now predict the other's point
            r = lab.label(scene.frame(t))
            if t >= 200:
                hits = _hits(scene.frame_truth(t), r.point_index, np.array([a, b]))
                held.append(bool(hits.all()))
        right[on, link_mm] = held
    assert all(right[True, 15.0])
    assert all(right[False, 15.0][10:])
    assert not any(right[False, 0.0][5:])


def test_second_pass_finds_a_marker_just_outside_its_gate() -> None:
    """A wrist marker jolts 25 mm in one frame while its body-mates stay put: outside the
    motion gate, so Algorithm 1 leaves it without a point; the second pass over the free points
    near its prediction, with Eq. 5 against its measured mates, labels it that frame."""
    scene = synthetic_scene(1, n_frames=300, seed=6, ghost_rate=0.0, occlusion_fraction=0.0)
    wrist = scene.labels.index("Ada:LWRA")
    got = {}
    for gate in (100.0, 0.0):
        lab = OnlineLabeler(OnlineParams(second_gate_chi2=gate))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        for t in range(1, 200):
            lab.label(scene.frame(t))
        assert lab.kalman_ is not None
        lab.kalman_.pos[wrist] += np.array([25.0, 0.0, 0.0])  # the prediction is off by 25 mm
        r = lab.label(scene.frame(200))
        got[gate] = bool(_hits(scene.frame_truth(200), r.point_index, np.array([wrist]))[0])
    assert got == {100.0: True, 0.0: False}


def test_row_median_equals_nanmedian() -> None:
    """The sort-based row median of the traded-points check equals ``np.nanmedian`` (NaN rows
    give NaN)."""
    from mocaplabel.core.online import _row_median

    rng = np.random.default_rng(0)
    values = rng.normal(size=(50, 9))
    values[rng.random(values.shape) < 0.4] = np.nan
    values[0] = np.nan
    got = _row_median(values)
    assert np.isnan(got[0])
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        want = np.nanmedian(values, axis=1)
    assert np.allclose(got, want, equal_nan=True)


def test_a_marker_back_from_hiding_takes_no_point_a_tracked_marker_predicts() -> None:
    """Claimed points (``claim_chi2`` = 6, ``claim_mm`` = 15): a point that a marker measured last
    frame predicts within m² ≤ 6 is no candidate of a marker unseen last frame whose prediction
    is over 15 mm away, however small that marker's grown m²; a claimed point nearer its
    prediction, a far point no tracked marker is sure of, and a marker measured last frame keep
    their candidates. Where the marker has an estimate from its rigid bodies (last frame's, moved
    on by its filter's velocity), that estimate, not the coasting filter, says where it is."""
    scene = synthetic_scene(1, n_frames=200, seed=2)
    lab = OnlineLabeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, 60):
        lab.label(scene.frame(t))
    kal = lab.kalman_
    assert kal is not None and kal.alive[:2].all()
    tracked, back = 0, 1
    assert np.linalg.norm(kal.pos[tracked] - kal.pos[back]) > 15.0
    pts = np.stack(
        [
            kal.pos[tracked],  # claimed, far from the returning marker's prediction
            kal.pos[back] + [10.0, 0.0, 0.0],  # claimed too, but 10 mm from it
            kal.pos[back] + [0.0, 30.0, 0.0],  # 30 mm away, claimed by nobody
        ]
    )
    assert np.linalg.norm(pts[1] - pts[0]) > 15.0
    n = len(lab.labels)

    def candidates_after(
        tracked_m2: float, unseen: int, body_estimate: np.ndarray | None = None
    ) -> list[int]:
        lab._unseen[:] = 0
        lab._unseen[back] = unseen
        lab._model_est[:] = np.nan
        if body_estimate is not None:
            lab._model_est[back] = body_estimate - kal.vel[back] / scene.rate
        m2 = np.full((n, 3), np.inf)
        m2[tracked, :2] = tracked_m2
        m2[back] = [1.8, 2.0, 2.5]  # a grown covariance: every point looks near
        cand = np.full((n, 3), -1, dtype=np.intp)
        cand[back] = [0, 1, 2]
        cm2 = np.where(cand >= 0, m2, np.inf)
        lab._drop_claimed(pts, m2, cand, cm2, 1.0 / scene.rate)
        assert np.all(np.isinf(cm2[cand < 0])) and np.all(np.isfinite(cm2[cand >= 0]))
        # the candidates left come first, best first: Algorithm 1 reads a row's first few
        row = cm2[back]
        n_left = int(np.isfinite(row).sum())
        assert np.isfinite(row[:n_left]).all() and np.all(np.diff(row[:n_left]) >= 0)
        return cand[back].tolist()

    assert candidates_after(0.5, unseen=5) == [1, 2, -1]
    assert candidates_after(7.0, unseen=5) == [0, 1, 2]  # the tracked marker is not sure
    assert candidates_after(0.5, unseen=0) == [0, 1, 2]  # tracked too: Algorithm 1 decides
    # its body puts it on point 0: point 0 stays, claimed point 1 (10 mm from the filter) goes
    assert candidates_after(0.5, unseen=5, body_estimate=pts[0]) == [0, 2, -1]


def test_a_hidden_marker_is_expected_where_its_body_puts_it() -> None:
    """The claimed-points rule judges a hidden marker at its rigid-body estimate: each frame the
    labeler keeps that estimate for every hidden marker a body sees (near its true position),
    and none for markers measured this frame."""
    scene = synthetic_scene(1, n_frames=200, seed=2)
    lab = OnlineLabeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    hidden = np.zeros(len(scene.labels), dtype=bool)
    hidden[scene.labels.index(f"{scene.subjects[0]}:LFIN")] = True
    for t in range(1, 90):
        pts = _without(scene, hidden, t)[0] if t >= 80 else scene.frame(t)
        r = lab.label(pts)
    est = lab._model_est
    m = int(np.flatnonzero(hidden)[0])
    assert np.linalg.norm(est[m] - scene.truth[89, m]) < 10.0
    measured = r.point_index >= 0
    assert measured.sum() > 30 and np.isnan(est[measured]).all()


def test_a_subject_back_in_a_pose_its_training_window_never_saw_is_found_whole() -> None:
    """One synthetic subject, hidden for half a second, returns at frame 340 (2.8 s, before the
    first refit): its identification models come from the bootstrap's 50 frames. With
    ``window_chain_ranges`` (the chain of rigid links bounds the cross-body distances) every
    marker is found at once; with the window's own ranges some stay unfound."""
    scene = synthetic_scene(1, n_frames=480, seed=0, ghost_rate=0.0, occlusion_fraction=0.0)
    back = 340
    share = {}
    for on in (True, False):
        lab = OnlineLabeler(OnlineParams(window_chain_ranges=on))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        got = []
        for t in range(1, back + 4):
            pts, truth = scene.frame(t), scene.frame_truth(t)
            r = lab.label(pts[:0] if back - 60 <= t < back else pts)
            if t >= back:
                real = np.flatnonzero(truth >= 0)
                got.append(float(np.mean(r.point_index[truth[real]] == real)))
        share[on] = got
    assert min(share[True]) == 1.0
    assert max(share[False]) < 0.99


def labeled_every(params: OnlineParams, step: int) -> tuple[float, int]:
    """Share right and largest candidate count of a labeler fed every ``step``-th frame after
    training (as a realtime server that fell behind feeds it), 4 synthetic subjects."""
    scene = synthetic_scene(4, n_frames=900, seed=2)
    lab = OnlineLabeler(params)
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    ok = []
    t = 1
    while t < scene.n_frames:
        elapsed = 1 if t <= 60 else step
        r = lab.label(scene.frame(t), elapsed=elapsed)
        if t > 60:
            truth = scene.frame_truth(t)
            real = np.flatnonzero(truth >= 0)
            ok.append(float(np.mean(r.point_index[truth[real]] == real)))
        t += elapsed
    return float(np.mean(ok)), len(ok)


def test_a_labeler_fed_every_eighth_frame_keeps_fewer_candidates_and_its_labels() -> None:
    """Fed every eighth frame (wide gates), two candidates per marker keep it accurate; with
    the four of an ordinary frame it labels fewer right (the search grows as 5^n per body, and
    wrong points win it). Taking back rescues that every body-mate contradicts saves part of
    the four-candidate run (0.78 → 0.89 here; two candidates: 0.91 → 0.92)."""
    fewer, n = labeled_every(OnlineParams(), 8)
    assert n > 80
    assert fewer > 0.9
    four, _ = labeled_every(OnlineParams(candidates_skipped=4), 8)
    assert four < fewer - 0.02
    with pytest.raises(InputError, match="candidates_skipped"):
        OnlineParams(candidates_skipped=0)
    with pytest.raises(InputError, match="skipped_from"):
        OnlineParams(skipped_from=1)
