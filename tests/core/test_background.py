"""Identification off the labeling path: following found points, delayed results, failures."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mocaplabel.core.background import FitJob, Fitted, IdentifyJob, LaggedIdentifier, follow_points
from mocaplabel.core.identify import Identification, IdentifyParams
from mocaplabel.core.model import SubjectModel
from mocaplabel.core.online import OnlineLabeler, OnlineParams
from mocaplabel.errors import InputError, MocapLabelError
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.core.test_online_models import scene_models


@pytest.fixture(scope="module")
def scene() -> Scene:
    return synthetic_scene(3, n_frames=300, seed=5)


def frames_of(steps: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(p, np.ones(p.shape[0], dtype=bool)) for p in steps]


def test_follow_points_tracks_moving_points_past_a_distractor() -> None:
    """Two points at constant velocity are followed over four frames; a third point 3 mm from
    where the first was last frame (nearer than its true point, 8 mm on) does not take it once
    its step is known; the answer is the last frame's indices."""
    start = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    vel = np.array([[8.0, 0.0, 0.0], [0.0, -6.0, 0.0]])
    steps = []
    for t in range(1, 5):
        moved = start + t * vel
        ghost = start[0] + (t - 1) * vel[0] + [0.0, 9.0 if t == 1 else 3.0, 0.0]
        steps.append(np.vstack([ghost, moved[1], moved[0]]))  # shuffled order
    got = follow_points(start, frames_of(steps), first_gate_mm=20.0, gate_mm=3.0)
    np.testing.assert_array_equal(got, [2, 1])


def test_follow_points_gates_conflicts_and_coasting() -> None:
    """Nothing within the gate: -1 (and it coasts, so it is found again on its line); two
    followers wanting one point: the nearer takes it; a NaN start is not followed; a point
    that is not free is not taken."""
    start = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    one = np.array([[1.0, 0.0, 0.0]])
    got = follow_points(start, frames_of([one]), first_gate_mm=5.0, gate_mm=5.0)
    np.testing.assert_array_equal(got, [0, -1, -1])
    far = np.array([[50.0, 0.0, 0.0]])
    got = follow_points(start[:1], frames_of([far]), first_gate_mm=5.0, gate_mm=5.0)
    np.testing.assert_array_equal(got, [-1])
    # moving at 10 mm/frame, hidden in frame 3, back on its line in frame 4
    line = [np.array([[10.0 * t, 0.0, 0.0]]) for t in (1, 2)]
    empty = np.zeros((0, 3))
    steps = [*line, empty, np.array([[40.0, 0.0, 0.0]])]
    got = follow_points(start[:1], frames_of(steps), first_gate_mm=15.0, gate_mm=3.0)
    np.testing.assert_array_equal(got, [0])
    taken = [(one, np.zeros(1, dtype=bool))]
    got = follow_points(start[:1], taken, first_gate_mm=5.0, gate_mm=5.0)
    np.testing.assert_array_equal(got, [-1])


def test_lagged_identifier_returns_each_result_lag_polls_later(scene: Scene) -> None:
    """A job's result comes back at the lag-th poll after it was sent, under its tag, and
    equals running the job where it was made; a bad lag is refused."""
    models = tuple(scene_models(scene))
    pts = scene.frame(1)
    job = IdentifyJob(
        tag=7,
        models=models,
        looked=(0, 2),
        points=pts,
        params=None,
        exclude=np.zeros(pts.shape[0], dtype=bool),
        wanted=(np.ones(models[0].n_markers, bool), np.ones(models[2].n_markers, bool)),
        known=(None, None),
    )
    ident = LaggedIdentifier(2)
    ident.submit(job)
    assert ident.poll() is None and ident.poll() is None
    back = ident.poll()
    assert back is not None and back[0] == 7
    ref = job.run()
    assert len(back[1].subjects) == 2
    for a, b in zip(back[1].subjects, ref.subjects, strict=True):
        np.testing.assert_array_equal(a.assign, b.assign)
    assert ident.poll() is None
    with pytest.raises(InputError, match="lag"):
        LaggedIdentifier(-1)


def label_run(lab: OnlineLabeler, scene: Scene, frames: range) -> tuple[list[float], list[int]]:
    """Per frame: share of real points labeled right, and how many markers hold a point."""
    acc, held = [], []
    for t in frames:
        pts, truth = scene.frame(t), scene.frame_truth(t)
        r = lab.label(pts)
        taken = r.point_index[r.point_index >= 0]
        assert np.unique(taken).size == taken.size  # one point, one marker
        real = np.flatnonzero(truth >= 0)
        acc.append(float(np.mean(r.point_index[truth[real]] == real)))
        held.append(int(taken.size))
    return acc, held


def test_a_cold_start_identified_in_the_background_is_taken_when_the_result_is_back(
    scene: Scene,
) -> None:
    """With results 6 frames late nothing is labeled before they are back, then every subject
    is labeled from the frame they arrive (the points found 6 frames ago followed to it), and
    labeling is as accurate as identifying inside label()."""
    lag = 6
    lab = OnlineLabeler(identifier=LaggedIdentifier(lag))
    lab.start_models(scene_models(scene), scene.rate)
    acc, held = label_run(lab, scene, range(1, scene.n_frames))
    # sent in frame 1, back at the poll of frame 2 + lag
    assert held[: lag + 1] == [0] * (lag + 1)
    assert acc[lag + 1] > 0.95
    inline = OnlineLabeler()
    inline.start_models(scene_models(scene), scene.rate)
    ref, _ = label_run(inline, scene, range(1, scene.n_frames))
    assert np.mean(acc[lag + 1 :]) > 0.99
    assert np.mean(acc[lag + 1 :]) > np.mean(ref[lag + 1 :]) - 0.005


def test_a_hidden_subject_is_found_again_through_a_lagged_identifier(scene: Scene) -> None:
    """One subject's points vanish for 1 s; back, it is relabeled within 10 frames plus the
    identifier's lag."""
    lag = 4
    lab = OnlineLabeler(identifier=LaggedIdentifier(lag))
    lab.start_models(scene_models(scene), scene.rate)
    name = scene.labels[0].partition(":")[0]
    hidden = np.array([label.startswith(name + ":") for label in scene.labels])
    back_ok = []
    for t in range(1, 290):
        pts, truth = scene.frame(t), scene.frame_truth(t)
        if 100 <= t < 220:
            keep = ~((truth >= 0) & hidden[np.maximum(truth, 0)])
            pts, truth = pts[keep], truth[keep]
        r = lab.label(pts)
        if t >= 220:
            real = np.flatnonzero((truth >= 0) & hidden[np.maximum(truth, 0)])
            back_ok.append(float(np.mean(r.point_index[truth[real]] == real)))
    assert max(back_ok[: 10 + lag]) > 0.9
    assert np.mean(back_ok[10 + lag :]) > 0.95


def test_a_result_older_than_the_lag_limit_is_dropped(scene: Scene) -> None:
    """Results 20 frames late with a 10-frame limit are never taken: nothing is labeled."""
    params = OnlineParams(background_max_lag_s=10 / scene.rate)
    lab = OnlineLabeler(params, identifier=LaggedIdentifier(20))
    lab.start_models(scene_models(scene), scene.rate)
    _, held = label_run(lab, scene, range(1, 80))
    assert max(held) == 0


class FailingIdentifier:
    """An identifier whose jobs fail (what a dead worker process looks like to the labeler)."""

    def __init__(self) -> None:
        self.sent = 0

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        pass

    def submit(self, job: IdentifyJob) -> None:
        self.sent += 1

    def poll(self) -> tuple[int, Identification] | None:
        raise MocapLabelError("worker gone")

    def fit(self, job: FitJob) -> None:
        pass

    def fitted(self) -> Fitted | None:
        raise MocapLabelError("worker gone")


def test_a_failing_identifier_is_dropped_and_identification_runs_inside_label(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    """The failure is logged once, with its reason; the labeler identifies in label() from
    then on and labels as well as one that always did."""
    bad = FailingIdentifier()
    lab = OnlineLabeler(identifier=bad)
    lab.start_models(scene_models(scene), scene.rate)
    with caplog.at_level(logging.ERROR, logger="mocaplabel.core.online"):
        acc, _ = label_run(lab, scene, range(1, 60))
    assert bad.sent == 1 and lab.identifier is None
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "worker gone" in errors[0].getMessage()
    assert np.mean(acc[5:]) > 0.99


def test_use_identifier_switches_where_jobs_go(scene: Scene) -> None:
    """use_identifier(None) brings identification back inside label(): found in frame 1."""
    lagged = LaggedIdentifier(3)
    lab = OnlineLabeler(identifier=lagged)
    assert lab.identifier is lagged
    lab.use_identifier(None)
    lab.start_models(scene_models(scene), scene.rate)
    acc, _ = label_run(lab, scene, range(1, 4))
    assert acc[0] > 0.95 and lagged.jobs == 0


class PreparedIdentifier(LaggedIdentifier):
    """A lagged identifier that records what it is asked to prepare and the jobs' models."""

    def __init__(self, lag: int) -> None:
        super().__init__(lag)
        self.prepared: list[tuple[tuple[SubjectModel, ...], IdentifyParams | None]] = []
        self.job_models: list[tuple[SubjectModel, ...]] = []

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        self.prepared.append((models, params))
        super().prepare(models, params)

    def submit(self, job: IdentifyJob) -> None:
        self.job_models.append(job.models)
        super().submit(job)


def test_an_identifier_prepares_the_models_before_their_first_job(scene: Scene) -> None:
    """start_models() hands the identifier the models (the very tuple its jobs will carry)
    and the jobs' parameters before any frame; use_identifier() hands them to a new one."""
    params = OnlineParams(identify=IdentifyParams(tol_mm=7.0))
    first = PreparedIdentifier(2)
    lab = OnlineLabeler(params, identifier=first)
    lab.start_models(scene_models(scene), scene.rate)
    assert len(first.prepared) == 1 and first.jobs == 0
    models, id_params = first.prepared[0]
    assert id_params is params.identify
    label_run(lab, scene, range(1, 5))
    assert first.job_models and all(m is models for m in first.job_models)
    second = PreparedIdentifier(0)
    lab.use_identifier(second)
    assert len(second.prepared) == 1 and second.prepared[0][0] is models
    acc, _ = label_run(lab, scene, range(5, 30))
    assert np.mean(acc[5:]) > 0.99


def test_window_models_go_to_the_identifier_when_trained_and_refitted() -> None:
    """From a labeled first frame: the models fitted to the training window, and each model
    refit after, are handed to the identifier at once; every job names the latest tuple."""
    scene = synthetic_scene(2, n_frames=420, seed=3)
    params = OnlineParams(refit_seconds=1.0)
    ident = PreparedIdentifier(1)
    lab = OnlineLabeler(params, identifier=ident)
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    label_run(lab, scene, range(1, params.train_frames + 1))
    assert lab.trained and len(ident.prepared) == 1
    label_run(lab, scene, range(params.train_frames + 1, scene.n_frames))
    tuples = [m for m, _ in ident.prepared]
    assert len(tuples) >= 2  # at least one refit
    assert ident.job_models and all(any(j is t for t in tuples) for j in ident.job_models)
    assert ident.prepared[-1][0] is lab._models


class ClosedIdentifier(FailingIdentifier):
    """An identifier that refuses the models too (a closed process's end)."""

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        raise MocapLabelError("the identification process was closed")


def test_an_identifier_that_refuses_the_models_is_dropped_at_start(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    """start_models() logs the refusal once and identifies inside label(): found in frame 1."""
    closed = ClosedIdentifier()
    lab = OnlineLabeler(identifier=closed)
    with caplog.at_level(logging.ERROR, logger="mocaplabel.core.online"):
        lab.start_models(scene_models(scene), scene.rate)
    assert lab.identifier is None
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "was closed" in errors[0].getMessage()
    acc, _ = label_run(lab, scene, range(1, 4))
    assert acc[0] > 0.95 and closed.sent == 0


def test_background_parameters_are_checked() -> None:
    with pytest.raises(InputError, match="background_max_lag_s"):
        OnlineParams(background_max_lag_s=0.0)
    for name in ("background_speed_mm_s", "background_gate_mm", "background_accel_mm_s2"):
        with pytest.raises(InputError, match=name):
            OnlineParams(**{name: float("nan")})  # type: ignore[arg-type]
