"""The labeler end to end: from a labeled frame and from models, on scenes with ground truth."""

from __future__ import annotations

import pickle
import threading

import numpy as np
import pytest

from mocaplabel.core.background import LaggedIdentifier
from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.labeler import Labeler, LabelerParams
from mocaplabel.core.types import FLAG_MEASURED, FLAG_RECOVERED
from mocaplabel.eval.metrics import score
from mocaplabel.eval.run import models_from_truth
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return synthetic_scene(3, n_frames=600, seed=3)


def _accuracy(scene: Scene, lab: object, models: bool = False) -> float:
    if models:
        lab.start_models(models_from_truth(scene), scene.rate)  # type: ignore[attr-defined]
    else:
        lab.start(scene.labels, scene.first_frame(), scene.rate)  # type: ignore[attr-defined]
    results = [lab.label(scene.frame(t)) for t in range(1, scene.n_frames)]  # type: ignore[attr-defined]
    return float(score(scene, results).accuracy)


def test_labels_interacting_people_far_better_than_closest_point(scene: Scene) -> None:
    """Three synthetic people who meet (noise, occlusion bursts, ghosts): above 99 % from a
    labeled frame, far above closest point."""
    ours = _accuracy(scene, Labeler())
    assert ours >= 0.99
    assert ours - _accuracy(scene, ClosestPointLabeler()) >= 0.05


def test_labels_from_models_alone(scene: Scene) -> None:
    """Started from subject models, with no labeled frame, every subject is found and
    labeled."""
    assert _accuracy(scene, Labeler(), models=True) >= 0.98


def test_every_point_at_most_once_and_flags_consistent(scene: Scene) -> None:
    lab = Labeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, 300):
        pts = scene.frame(t)
        r = lab.label(pts)
        taken = r.point_index[r.point_index >= 0]
        assert np.unique(taken).size == taken.size
        assert sorted([*taken.tolist(), *r.unlabeled.tolist()]) == list(range(pts.shape[0]))
        measured = (r.flags & FLAG_MEASURED) != 0
        assert np.array_equal(measured, r.point_index >= 0)
        assert np.array_equal(r.positions[measured], pts[r.point_index[measured]])
        assert not ((r.flags & FLAG_RECOVERED) != 0)[measured].any()


def test_has_at_most_25_validated_settings() -> None:
    assert LabelerParams().count() <= 25


class _ProcessEnd(LaggedIdentifier):
    """An identifier holding what cannot be pickled, as the end of a pipe to a process does."""

    def __init__(self) -> None:
        super().__init__(lag=8)
        self.pipe = threading.Lock()


def test_a_snapshot_leaves_its_identifier_behind_and_labels_on(scene: Scene) -> None:
    """Pickled while searches and fits are out with its identifier (a worker's snapshot), the
    labeler keeps everything else; unpickled and given a new identifier, it labels on as well
    as before."""
    lab = Labeler()
    lab.use_identifier(_ProcessEnd())
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    results = [lab.label(scene.frame(t)) for t in range(1, 300)]
    copy = pickle.loads(pickle.dumps(lab))
    assert copy.identifier is None
    copy.use_identifier(_ProcessEnd())
    on = list(results)
    for t in range(300, scene.n_frames):
        on.append(lab.label(scene.frame(t)))
        results.append(copy.label(scene.frame(t)))
    assert score(scene, results).accuracy >= min(0.99, score(scene, on).accuracy - 0.002)
