"""The online labeler started from subject models alone: identification, then tracking."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.core.online import ModelStartLabeler, OnlineLabeler, OnlineParams
from mocaplabel.errors import InputError
from mocaplabel.eval.metrics import score
from mocaplabel.io import read
from mocaplabel.io.recording import split_label
from mocaplabel.sim.presets import real_scene, synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.conftest import require_shared


def scene_models(scene: Scene) -> list[SubjectModel]:
    """One model per subject, trained on that subject's ground-truth trajectories."""
    subject = [label.partition(":")[0] for label in scene.labels]
    models = []
    for name in dict.fromkeys(subject):
        idx = [i for i, s in enumerate(subject) if s == name]
        markers = [scene.labels[i].partition(":")[2] for i in idx]
        models.append(fit_subject_model(scene.truth[:, idx], markers, name, scene.rate))
    return models


@pytest.fixture(scope="module")
def scene() -> Scene:
    return synthetic_scene(3, n_frames=420, seed=5)


def test_starts_with_no_labeled_frame_and_labels_like_a_first_frame_start(scene: Scene) -> None:
    """From models alone every subject is found within 10 frames and labeling is accurate."""
    lab = OnlineLabeler()
    lab.start_models(scene_models(scene), scene.rate)
    assert lab.labels == scene.labels
    correct = total = 0
    found_at: dict[int, int] = {}
    subject_of = np.array([label.partition(":")[0] for label in scene.labels])
    for t in range(1, scene.n_frames):
        pts, truth = scene.frame(t), scene.frame_truth(t)
        r = lab.label(pts)
        taken = r.point_index[r.point_index >= 0]
        assert np.unique(taken).size == taken.size  # one point, one marker
        real = np.flatnonzero(truth >= 0)
        ok = r.point_index[truth[real]] == real
        correct += int(ok.sum())
        total += real.size
        for s, name in enumerate(dict.fromkeys(subject_of)):
            mine = subject_of[truth[real]] == name
            if s not in found_at and mine.any() and ok[mine].mean() > 0.9:
                found_at[s] = t
    assert len(found_at) == 3
    assert max(found_at.values()) <= 10
    assert correct / total > 0.97


def test_a_subject_hidden_for_a_second_is_relabeled_when_it_returns(scene: Scene) -> None:
    """All of one subject's points vanish for 120 frames (1 s); back, it is relabeled in 10."""
    lab = OnlineLabeler()
    lab.start_models(scene_models(scene), scene.rate)
    hidden = np.array(
        [label.startswith(scene.labels[0].partition(":")[0] + ":") for label in scene.labels]
    )
    back_ok = []
    stolen = 0
    for t in range(1, 330):
        pts, truth = scene.frame(t), scene.frame_truth(t)
        if 150 <= t < 270:
            keep = ~((truth >= 0) & hidden[np.maximum(truth, 0)])
            pts, truth = pts[keep], truth[keep]
        r = lab.label(pts)
        taken_all = r.point_index[r.point_index >= 0]
        assert np.unique(taken_all).size == taken_all.size
        if 150 <= t < 270:
            # the hidden subject's labels on someone else's real points
            taken = r.point_index[hidden]
            taken = taken[taken >= 0]
            stolen += int(np.count_nonzero(truth[taken] >= 0))
        if t >= 270:
            real = np.flatnonzero((truth >= 0) & hidden[np.maximum(truth, 0)])
            back_ok.append(float(np.mean(r.point_index[truth[real]] == real)))
    assert stolen <= 0.01 * 120 * int(hidden.sum())  # hidden labels on others' points: rare
    assert max(back_ok[:10]) > 0.9  # found again within 10 frames
    assert np.mean(back_ok[10:]) > 0.9  # and kept


def test_model_start_errors() -> None:
    """No models, duplicate subject names or a bad rate are refused with InputError."""
    scene = synthetic_scene(1, n_frames=240, seed=1)
    (model,) = scene_models(scene)
    lab = OnlineLabeler()
    with pytest.raises(InputError):
        lab.start_models([], 120.0)
    with pytest.raises(InputError, match="unique"):
        lab.start_models([model, model], 120.0)
    with pytest.raises(InputError, match="rate"):
        lab.start_models([model], 0.0)
    lab.start_models(model.instances(2), 120.0)
    assert len(lab.labels) == 2 * model.n_markers


def test_a_hand_on_the_neighbours_hand_is_dropped_by_its_links(scene: Scene) -> None:
    """A hand labeled on another person's hand is internally right (hands look alike) and, with
    the elbow hidden, no body of its own arm has two measured pairs; but its rigid links to its
    own forearm break: the consistency check drops it after ``suspect_frames`` frames (without
    links it keeps the wrong points)."""
    names = list(dict.fromkeys(label.partition(":")[0] for label in scene.labels))
    hand = ("LWRA", "LWRB", "LFIN")
    mine = np.array([scene.labels.index(f"{names[0]}:{m}") for m in hand])
    theirs = np.array([scene.labels.index(f"{names[1]}:{m}") for m in hand])
    kept = {}
    for link in (15.0, 0.0):
        lab = OnlineLabeler(OnlineParams(link_sd_mm=link))
        lab.start_models(scene_models(scene), scene.rate)
        for t in range(1, 60):
            lab.label(scene.frame(t))
        for t in range(60, 60 + lab.params.suspect_frames):
            pts, truth = scene.frame(t), scene.frame_truth(t)
            own = np.full(scene.n_markers, -1)
            real = np.flatnonzero(truth >= 0)
            own[truth[real]] = real
            assign = own.copy()
            assign[mine] = own[theirs]  # the first subject's hand on the second's
            assign[theirs] = -1
            assign[scene.labels.index(f"{names[0]}:LELB")] = -1  # its forearm body keeps one pair
            lab._check_bodies(pts, assign)
        kept[link] = bool(np.all(assign[mine] == own[theirs]))
    assert kept == {15.0: False, 0.0: True}


def test_a_wrist_pair_swapped_at_a_cold_start_is_given_back() -> None:
    """Started from models at 60 Hz (the synthetic evaluation scene), identification places
    Ben's two wrist markers swapped. Each has only two reference pairs besides its mate
    (forearm, finger) and errs by 7-8 mm on each: the models' thresholds (two pairs, 5 mm) give
    the points back within a few frames, and so does the joint test alone (``unswap_joint``);
    with neither (the first-frame thresholds, three pairs) the swap stays."""
    scene = synthetic_scene(n_frames=1200, downsample=2, seed=0)
    models = scene_models(synthetic_scene(n_frames=1200, seed=0))
    wrist = [scene.labels.index(f"Ben:{m}") for m in ("LWRA", "LWRB")]
    right = {}
    for name, params in (
        ("default", OnlineParams()),
        ("joint only", OnlineParams(unswap_model_min_pairs=3)),
        ("neither", OnlineParams(unswap_model_min_pairs=3, unswap_joint=False)),
    ):
        lab = ModelStartLabeler(models, params)
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        ok = []
        for t in range(1, 120):
            r = lab.label(scene.frame(t))
            truth = scene.frame_truth(t)
            for m in wrist:
                own = np.flatnonzero(truth == m)
                if t >= 60 and own.size:
                    ok.append(r.point_index[lab.labels.index(scene.labels[m])] == own[0])
        right[name] = float(np.mean(ok))
    assert right == {"default": 1.0, "joint only": 1.0, "neither": 0.0}


@pytest.mark.parametrize(
    ("train", "test", "n_frames", "off"),
    [
        ("cmu_85_02_jumptwist.c3d", "cmu_85_12_breakdance.c3d", 1200, 0.98),
        ("cmu_85_12_breakdance.c3d", "cmu_85_02_jumptwist.c3d", 800, 0.985),
    ],
)
def test_a_model_of_another_take_labels_a_new_motion(
    train: str, test: str, n_frames: int, off: float
) -> None:
    """Cross-motion (issue 4): a model of one CMU 85 take labels the other, degraded as in the
    evaluation, above 99 % in both directions. Without the claim rule (``claim_mm`` 0) a hidden
    foot marker takes its neighbour's point on coming back and the two stay swapped for the
    rest of the take (97.8 % and 98.2 %)."""
    data = require_shared()
    scene = real_scene([data / test], n_frames=n_frames)
    rec = read(data / train)
    names = [split_label(x)[1] for x in scene.labels]
    own = [split_label(x)[1] for x in rec.labels]
    cols = [own.index(x) for x in names]
    pos = rec.positions[:, cols].copy()
    pos[~(rec.residuals[:, cols] >= 0)] = np.nan
    model = fit_subject_model(pos, names, scene.subjects[0], rec.rate)
    accuracy = {}
    for claim_mm in (15.0, 0.0):
        lab = ModelStartLabeler([model], OnlineParams(claim_mm=claim_mm))
        lab.start(scene.labels, scene.first_frame(), scene.rate)
        results = [lab.label(scene.frame(t)) for t in range(1, scene.n_frames)]
        accuracy[claim_mm] = float(score(scene, results).accuracy)
    assert accuracy[15.0] >= 0.99
    assert accuracy[0.0] < off  # the swap the rule prevents


def test_filters_from_models_keep_their_own_acceleration_floor(scene: Scene) -> None:
    """Filters trained on a window have at least ``accel_floor`` (6000 mm/s²); filters started
    from models, whose noise comes from whole takes, have at least ``model_accel_floor``
    (2000 mm/s²) and are untouched by ``accel_floor``."""
    models = scene_models(scene)
    inflation = OnlineParams().accel_inflation
    learned = np.concatenate([m.process_noise for m in models]) * inflation
    assert learned.min() < 6000.0**2  # (some marker of the synthetic people moves calmly)
    qs = {}
    for floor in (6000.0, 12000.0):
        lab = OnlineLabeler(OnlineParams(accel_floor=floor))
        lab.start_models(models, scene.rate)
        assert lab.kalman_ is not None
        qs[floor] = lab.kalman_.q.copy()
    assert np.array_equal(qs[6000.0], qs[12000.0])
    assert np.allclose(qs[6000.0], np.maximum(learned, 2000.0**2))
    window = OnlineLabeler()
    window.start(scene.labels, scene.first_frame(), scene.rate)
    for t in range(1, 60):
        window.label(scene.frame(t))
    assert window.kalman_ is not None and window.trained
    assert window.kalman_.q.min() >= 6000.0**2 * (1 - 1e-9)


def test_hubless_bodies_are_used_with_subject_models_and_not_with_window_models(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Identification against subject models runs with ``IdentifyParams.hubless_bodies`` as
    given (on by default); against the labeler's own window models only with
    ``window_hubless`` (off by default: a calm second makes every ``A`` small)."""
    import mocaplabel.core.identify as ident

    real_identify = ident.identify
    used: list[bool] = []

    def spy(*args: object, **kwargs: object) -> ident.Identification:
        par = kwargs.get("params") or ident.IdentifyParams()
        assert isinstance(par, ident.IdentifyParams)
        used.append(par.hubless_bodies)
        return real_identify(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ident, "identify", spy)
    seen = {}
    for mode, params in (
        ("models", OnlineParams()),
        ("window", OnlineParams()),
        ("window+", OnlineParams(window_hubless=True)),
    ):
        used.clear()
        lab = OnlineLabeler(params)
        if mode == "models":
            lab.start_models(scene_models(scene), scene.rate)
        else:
            lab.start(scene.labels, scene.first_frame(), scene.rate)
        hidden = scene.labels.index(f"{scene.subjects[0]}:LFIN")
        for t in range(1, 200):
            pts, truth = scene.frame(t), scene.frame_truth(t)
            lab.label(pts[truth != hidden] if t >= 150 else pts)
        assert used, mode
        seen[mode] = set(used)
    assert seen == {"models": {True}, "window": {False}, "window+": {True}}
