"""Instances of one performer are interchangeable by name, over the whole run (QTM --count)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import pytest

from mocaplabel.core.model import SubjectModel
from mocaplabel.core.online import ModelStartLabeler
from mocaplabel.core.types import FrameResult
from mocaplabel.errors import InputError
from mocaplabel.eval.metrics import Metrics, match_instances, score
from mocaplabel.eval.report import MATCHED_MARK, format_table, to_json
from mocaplabel.eval.run import (
    EvalReport,
    LabelerRun,
    evaluate,
    interchangeable_groups,
    models_from_truth,
    performer_name,
    reordered,
    run_labeler,
    same_model,
)
from mocaplabel.eval.toy import scene_from_truth
from mocaplabel.io.recording import Recording
from mocaplabel.sim.compose import mirror_left_right
from mocaplabel.sim.presets import _finish, synthetic_scene
from mocaplabel.sim.scene import Scene
from mocaplabel.sim.synthetic import synthetic_subject

N_FRAMES = 480
TWINS = ["Ada", "Ada_2"]


@pytest.fixture(scope="module")
def twin_scene() -> Scene:
    """``Ada`` twice (the same recording, 1.5 s apart) and ``Ben``, degraded as the presets are."""
    ada = synthetic_subject("Ada", "wave", n_frames=N_FRAMES, seed=3)
    ben = synthetic_subject("Ben", "reach", n_frames=N_FRAMES, height_mm=1600.0, seed=4)
    return _finish(
        [ada, ada, ben],
        ["Ada", "Ada_2", "Ben"],
        [0.0, 1.5, 0.0],
        n_frames=N_FRAMES,
        rate=120.0,
        downsample=1,
        noise_mm=0.5,
        occlusion_fraction=0.03,
        ghost_rate=1.0,
        closest_approach_mm=350.0,
        seed=1,
    )


@pytest.fixture(scope="module")
def twin_models(twin_scene: Scene) -> list[SubjectModel]:
    return models_from_truth(twin_scene)


@pytest.fixture(scope="module")
def model_start_results(twin_scene: Scene, twin_models: list[SubjectModel]) -> list[FrameResult]:
    results, _ = run_labeler(twin_scene, ModelStartLabeler(twin_models), progress=False)
    return results


def oracle(scene: Scene) -> list[FrameResult]:
    """The right answer for frames ``1 .. T-1``: every emitted marker takes its own point."""
    out = []
    for t in range(1, scene.n_frames):
        who = scene.frame_truth(t)
        pidx = np.full(scene.n_markers, -1, dtype=np.intp)
        real = np.flatnonzero(who >= 0)
        pidx[who[real]] = real
        out.append(FrameResult.from_assignment(scene.frame(t), pidx))
    return out


def swap_columns(
    scene: Scene, results: Sequence[FrameResult], a: str, b: str, *, from_frame: int = 0
) -> list[FrameResult]:
    """``results`` with subjects ``a`` and ``b`` renamed into each other from ``from_frame`` on."""
    labels = list(scene.labels)
    perm = np.arange(scene.n_markers)
    for i, label in enumerate(labels):
        subject, _, marker = label.partition(":")
        if subject in (a, b):
            other = b if subject == a else a
            perm[i] = labels.index(f"{other}:{marker}")
    out = []
    for k, r in enumerate(results):
        if k < from_frame:
            out.append(r)
            continue
        out.append(
            FrameResult(
                positions=r.positions[perm],
                flags=r.flags[perm],
                point_index=r.point_index[perm],
                confidence=r.confidence[perm],
                unlabeled=r.unlabeled,
            )
        )
    return out


def assert_same_metrics(a: Metrics, b: Metrics) -> None:
    for f in dataclasses.fields(Metrics):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


# --- models -----------------------------------------------------------------------------------
def test_performer_name_strips_instance_suffixes_only() -> None:
    assert performer_name("Nick01_2") == "Nick01"
    assert performer_name("clouthier62_KneeltoProne01_5") == "clouthier62_KneeltoProne01"
    for name in ("Nick01", "clouthier62_KneeltoProne01", "S_1", "S_02", "_2", "male"):
        assert performer_name(name) == name


def test_one_model_per_performer_pooled_over_its_instances(
    twin_scene: Scene, twin_models: list[SubjectModel]
) -> None:
    """Ada and Ada_2 are one model (shared arrays) trained on both; Ben has his own."""
    assert [m.name for m in twin_models] == ["Ada", "Ada_2", "Ben"]
    ada, ada2, ben = twin_models
    assert ada.mean is ada2.mean and ada.template is ada2.template
    assert ada.frames == (0, 2 * twin_scene.n_frames + 1)  # two instances and a NaN frame apart
    assert ben.frames == (0, twin_scene.n_frames)
    assert not same_model(ada, ben)
    labels = tuple(label for m in twin_models for label in m.labels)
    assert labels == twin_scene.labels


def test_a_mirrored_copy_is_another_body_and_a_reordered_copy_the_same() -> None:
    """As the presets do, copy 2 is mirrored (left/right names swapped in place): on the
    asymmetric marker placement that is another body, so it gets a model of its own; copy 3
    is the same recording with its channels listed in another order: the pooled model,
    reordered to that order."""
    ada = synthetic_subject("Ada", "wave", n_frames=N_FRAMES, seed=3)
    mirrored = mirror_left_right(ada)
    assert mirrored.marker_names != ada.marker_names
    perm = np.random.default_rng(5).permutation(len(ada.labels))
    shuffled = Recording(tuple(ada.labels[i] for i in perm), ada.positions[:, perm], ada.rate)
    names = ["Ada", "Ada_2", "Ada_3"]
    scene = _finish(
        [ada, mirrored, shuffled],
        names,
        [0.0, 1.5, 2.5],
        n_frames=N_FRAMES,
        rate=120.0,
        downsample=1,
        noise_mm=0.5,
        occlusion_fraction=0.03,
        ghost_rate=1.0,
        closest_approach_mm=350.0,
        seed=2,
    )
    models = models_from_truth(scene)
    assert tuple(label for m in models for label in m.labels) == scene.labels
    first, second, third = models
    assert first.markers != third.markers and same_model(first, third)
    assert not same_model(first, second)
    assert first.frames == (0, 2 * scene.n_frames + 1) and second.frames == (0, scene.n_frames)
    back = reordered(third, first.markers)
    assert back.bodies == first.bodies
    np.testing.assert_array_equal(back.mean, first.mean)
    np.testing.assert_array_equal(back.template, first.template)
    for a, b in zip(back.body_shapes, first.body_shapes, strict=True):
        np.testing.assert_array_equal(a, b)
    lab = ModelStartLabeler(models)
    groups = interchangeable_groups(lab)
    assert groups == lab.interchangeable_subjects() == [["Ada", "Ada_3"], ["Ada_2"]]
    results, _ = run_labeler(scene, lab, progress=False)
    matched = score(scene, results, interchangeable=groups)
    assert matched.accuracy > 0.97 and set(matched.instance_permutation) == {"Ada", "Ada_3"}


def test_different_people_under_instance_names_are_not_pooled() -> None:
    """``Ada_2`` named like an instance of ``Ada`` but another body: a model of its own."""
    ada = synthetic_subject("Ada", "wave", n_frames=N_FRAMES, seed=3)
    other = synthetic_subject("Ada", "wave", n_frames=N_FRAMES, height_mm=1600.0, seed=9)
    scene = _finish(
        [ada, other],
        TWINS,
        None,
        n_frames=N_FRAMES,
        rate=120.0,
        downsample=1,
        noise_mm=0.5,
        occlusion_fraction=0.03,
        ghost_rate=1.0,
        closest_approach_mm=350.0,
        seed=3,
    )
    models = models_from_truth(scene)
    assert not same_model(models[0], models[1])
    assert interchangeable_groups(ModelStartLabeler(models)) == [["Ada"], ["Ada_2"]]


def test_reordered_refuses_other_markers(twin_models: list[SubjectModel]) -> None:
    with pytest.raises(InputError, match="not the model's markers"):
        reordered(twin_models[0], ["X", *twin_models[0].markers[1:]])


def test_different_performers_keep_their_own_models() -> None:
    scene = synthetic_scene(2, n_frames=240, seed=7)
    models = models_from_truth(scene)
    assert [m.name for m in models] == ["Ada", "Ben"]
    assert not same_model(models[0], models[1])
    assert interchangeable_groups(ModelStartLabeler(models)) == [["Ada"], ["Ben"]]


def test_groups_of_a_model_start(twin_models: list[SubjectModel]) -> None:
    """Shared or merely equal arrays make instances; a labeler without models has no groups."""
    assert interchangeable_groups(ModelStartLabeler(twin_models)) == [TWINS, ["Ben"]]
    copy = SubjectModel.from_dict(twin_models[2].to_dict()).renamed("Ben_2")
    assert same_model(twin_models[2], copy) and copy.mean is not twin_models[2].mean
    labeler = ModelStartLabeler([*twin_models, copy])
    assert labeler.interchangeable_subjects() == [TWINS, ["Ben", "Ben_2"]]
    assert interchangeable_groups(labeler) == [TWINS, ["Ben", "Ben_2"]]

    class Undeclared:  # models but no interchangeable_subjects(): grouped by eval
        name = "undeclared"
        models = (*twin_models, copy)

    assert interchangeable_groups(Undeclared()) == [TWINS, ["Ben", "Ben_2"]]  # type: ignore[arg-type]

    class Declares:
        name = "declares"
        models = twin_models

        def interchangeable_subjects(self) -> list[list[str]]:
            return [["Ada"], ["Ada_2"], ["Ben"]]

    assert interchangeable_groups(Declares()) == [["Ada"], ["Ada_2"], ["Ben"]]  # type: ignore[arg-type]
    assert interchangeable_groups(object()) is None  # type: ignore[arg-type]


# --- scoring ----------------------------------------------------------------------------------
def test_swapped_instances_score_high_only_when_interchangeable(twin_scene: Scene) -> None:
    """Ada and Ada_2 swapped for the whole run: literally wrong, but one consistent renaming."""
    swapped = swap_columns(twin_scene, oracle(twin_scene), "Ada", "Ada_2")
    literal = score(twin_scene, swapped)
    matched = score(twin_scene, swapped, interchangeable=[TWINS, ["Ben"]])
    assert literal.subject_accuracy["Ada"] == 0.0 and literal.subject_accuracy["Ada_2"] == 0.0
    assert literal.accuracy < 0.4
    assert matched.accuracy == 1.0
    assert dict(matched.instance_permutation) == {"Ada": "Ada_2", "Ada_2": "Ada"}
    assert matched.instances_matched and matched.instances_swapped == {
        "Ada": "Ada_2",
        "Ada_2": "Ada",
    }
    assert not literal.instances_matched and dict(literal.instance_permutation) == {}


def test_model_start_with_swapped_names(
    twin_scene: Scene, model_start_results: list[FrameResult]
) -> None:
    """The model start's own run, its twin names swapped: same score once matched by name."""
    groups = [TWINS, ["Ben"]]
    straight = score(twin_scene, model_start_results, interchangeable=groups)
    swapped_results = swap_columns(twin_scene, model_start_results, "Ada", "Ada_2")
    literal = score(twin_scene, swapped_results)
    matched = score(twin_scene, swapped_results, interchangeable=groups)
    assert straight.accuracy > 0.97
    assert literal.accuracy < 0.5
    assert matched.n_correct == straight.n_correct and matched.accuracy > 0.97
    assert matched.n_recovered == straight.n_recovered
    np.testing.assert_allclose(matched.recovery_error_mm, straight.recovery_error_mm)
    # Labeler "Ada" now holds what "Ada_2" answered, so it is matched where "Ada_2" was.
    assert matched.instance_permutation["Ada"] == straight.instance_permutation["Ada_2"]
    assert matched.instance_permutation["Ada_2"] == straight.instance_permutation["Ada"]


def test_a_swap_mid_run_is_not_forgiven(twin_scene: Scene) -> None:
    """Only one renaming per run: names that change half-way lose one half."""
    truth = oracle(twin_scene)
    half = len(truth) // 2
    late = swap_columns(twin_scene, truth, "Ada", "Ada_2", from_frame=half)
    early = swap_columns(twin_scene, late, "Ada", "Ada_2")  # swapped in the first half only
    matched = score(twin_scene, late, interchangeable=[TWINS])
    best = max(score(twin_scene, late).n_correct, score(twin_scene, early).n_correct)
    assert matched.n_correct == best
    assert matched.accuracy < 0.8
    # The per-frame view shows the half that lost.
    acc = matched.frame_accuracy
    assert np.nanmin(acc[:half]) == 1.0 or np.nanmin(acc[half:]) == 1.0
    assert np.nanmax(acc[:half]) < 0.5 or np.nanmax(acc[half:]) < 0.5


def test_without_groups_nothing_changes(
    twin_scene: Scene, model_start_results: list[FrameResult]
) -> None:
    """No groups, or only single-subject groups: the literal score, no permutation recorded."""
    plain = score(twin_scene, model_start_results)
    assert_same_metrics(plain, score(twin_scene, model_start_results, interchangeable=None))
    singles = score(twin_scene, model_start_results, interchangeable=[["Ada"], ["Ada_2"], ["Ben"]])
    assert_same_metrics(plain, singles)
    assert_same_metrics(plain, score(twin_scene, model_start_results, interchangeable=[]))
    assert dict(plain.instance_permutation) == {} and not plain.instances_matched


def test_bad_groups_are_refused(twin_scene: Scene) -> None:
    results = oracle(twin_scene)
    with pytest.raises(InputError, match="'Cleo' is not in the scene"):
        score(twin_scene, results, interchangeable=[["Ada", "Cleo"]])
    with pytest.raises(InputError, match="more than one interchangeable group"):
        score(twin_scene, results, interchangeable=[TWINS, ["Ada", "Ben"]])
    with pytest.raises(InputError, match="lists of subject names"):
        score(twin_scene, results, interchangeable=["Ada"])
    truth = np.tile(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [900.0, 0.0, 0.0]]), (3, 1, 1))
    toy = scene_from_truth(["S1:a", "S1:b", "S2:c"], truth)
    with pytest.raises(InputError, match="different markers"):
        score(toy, oracle(toy), interchangeable=[["S1", "S2"]])


def test_match_instances_gives_columns_and_permutation(twin_scene: Scene) -> None:
    swapped = swap_columns(twin_scene, oracle(twin_scene), "Ada", "Ada_2")
    pidx = np.stack([r.point_index for r in swapped])
    frames = np.arange(1, twin_scene.n_frames)
    columns, perm = match_instances(twin_scene, pidx, frames, [TWINS])
    assert perm == {"Ada": "Ada_2", "Ada_2": "Ada"}
    i, j = twin_scene.labels.index("Ada:LFHD"), twin_scene.labels.index("Ada_2:LFHD")
    assert columns[i] == j and columns[j] == i
    ben = [k for k, x in enumerate(twin_scene.labels) if x.startswith("Ben:")]
    assert columns[ben].tolist() == ben


# --- evaluation and report --------------------------------------------------------------------
def test_evaluate_matches_the_model_start_and_the_report_says_so(
    twin_scene: Scene, twin_models: list[SubjectModel]
) -> None:
    report = evaluate(
        twin_scene, {"online-models": lambda: ModelStartLabeler(twin_models)}, progress=False
    )
    base = report.run("closest-point").metrics
    run = report.run("online-models")
    assert not base.instances_matched
    assert set(run.metrics.instance_permutation) == set(TWINS)
    assert run.metrics.accuracy > 0.97
    table = format_table(report)
    assert f"online-models{MATCHED_MARK}" in table and f"closest-point{MATCHED_MARK}" not in table
    assert (
        f"{MATCHED_MARK} online-models: instances of one performer matched by name over the "
        "whole run (QTM --count semantics)" in table
    )
    doc = to_json(report)
    assert doc["runs"][0]["instance_permutation"] == {}
    assert set(doc["runs"][1]["instance_permutation"]) == set(TWINS)


def test_report_lists_swapped_instances(twin_scene: Scene) -> None:
    swapped = swap_columns(twin_scene, oracle(twin_scene), "Ada", "Ada_2")
    metrics = score(twin_scene, swapped, interchangeable=[TWINS])
    times = np.ones(len(swapped))
    report = EvalReport(runs=(LabelerRun("twins", 120.0, 1, metrics, times, 1.0),))
    table = format_table(report)
    assert "twins*" in table
    assert "120 Hz: scored Ada as Ada_2, Ada_2 as Ada" in table
