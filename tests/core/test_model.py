"""Subject models: training from whole recordings, validation, renaming, dictionary form."""

from __future__ import annotations

import json
from functools import cache
from typing import Any

import numpy as np
import pytest

from mocaplabel.core.model import (
    MODEL_FORMAT,
    MODEL_VERSION,
    ModelParams,
    SubjectModel,
    fit_subject_model,
    instance_name,
)
from mocaplabel.core.structure import (
    ClusterParams,
    pair_distance_stats,
    pair_distances,
    train_bodies,
)
from mocaplabel.errors import InputError, ModelError, TrainingError
from mocaplabel.sim.synthetic import synthetic_subject


@cache
def ada() -> SubjectModel:
    rec = synthetic_subject("Ada", "mix", n_frames=900, seed=1)
    return fit_subject_model(rec.positions, rec.marker_names, "Ada", rec.rate, source="ada.c3d")


def test_fit_matches_the_online_labelers_clustering() -> None:
    """Bodies are train_bodies' (same ClusterParams), D/A are pair_distance_stats'."""
    rec = synthetic_subject("Ada", "mix", n_frames=900, seed=1)
    model = ada()
    bodies, _ = train_bodies(
        rec.positions, np.zeros(45, dtype=np.intp), ClusterParams(), min_frames=10
    )
    assert model.bodies == tuple(tuple(int(i) for i in b) for b in bodies)
    mean, sd, count = pair_distance_stats(rec.positions)
    np.testing.assert_allclose(model.mean, mean, atol=1e-9)
    np.testing.assert_allclose(model.sd, sd, atol=1e-9)
    assert np.array_equal(model.count, count)
    assert model.markers == rec.marker_names
    assert model.labels[0] == f"Ada:{rec.marker_names[0]}"
    assert model.source == "ada.c3d" and model.frames == (0, 900) and model.rate == 120.0


def test_training_from_distances_computed_once_gives_the_same_result() -> None:
    """The bodies from precomputed pair distances are those from the positions (with a marker
    seen too rarely to train, so the distances are taken for a subset of the markers), and the
    model's distance ranges are each pair's smallest and largest distance over the frames (gaps
    left out), computed from the same distances."""
    rec = synthetic_subject("Ada", "mix", n_frames=900, seed=1)
    pos = rec.positions.copy()
    pos[100:300, 3] = np.nan  # a gap
    rare = pos.copy()
    rare[5:, 7] = np.nan  # marker 7 seen in 5 frames only: left out of training
    dist = pair_distances(rare)
    subject = np.zeros(45, dtype=np.intp)
    direct, untracked = train_bodies(rare, subject, ClusterParams(), min_frames=10)
    shared, _ = train_bodies(rare, subject, ClusterParams(), min_frames=10, distances=dist)
    assert untracked.tolist() == [7]
    assert [b.tolist() for b in direct] == [b.tolist() for b in shared]
    model = fit_subject_model(pos, rec.marker_names, "Ada", rec.rate)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=3)
    np.testing.assert_allclose(model.dist_min, np.nan_to_num(np.nanmin(d, axis=0)), atol=1e-9)
    np.testing.assert_allclose(model.dist_max, np.nan_to_num(np.nanmax(d, axis=0)), atol=1e-9)
    assert np.all(np.isfinite(model.dist_min)) and model.dist_min[3, 4] > 0


def test_fit_records_ranges_noise_template_and_shapes() -> None:
    model = ada()
    m = model.n_markers
    assert np.all(model.dist_min <= model.mean + 1e-9)
    assert np.all(model.mean <= model.dist_max + 1e-9)
    assert model.process_noise.shape == (m,) and np.all(model.process_noise >= 2000.0**2)
    assert model.template.shape == (m, 3)
    np.testing.assert_allclose(np.nanmean(model.template, axis=0), 0.0, atol=1e-6)
    for body, shape in zip(model.bodies, model.body_shapes, strict=True):
        assert shape.shape == (len(body), 3)
        # the shape is a real pose of the body: its distances are close to D
        d = np.linalg.norm(shape[:, None] - shape[None], axis=2)
        assert np.nanmax(np.abs(d - model.mean[np.ix_(body, body)])) < 10.0
    assert not model.mean.flags.writeable


def test_gappy_markers_and_subsampling() -> None:
    """A marker seen in too few frames is kept but in no body; long inputs are subsampled."""
    rec = synthetic_subject("Ben", "walk", n_frames=600, seed=2)
    pos = rec.positions.copy()
    pos[5:, 3] = np.nan  # marker 3 seen in 5 frames only
    model = fit_subject_model(pos, rec.marker_names, "Ben", rec.rate, ModelParams(max_frames=200))
    assert 3 in model.untracked
    assert all(3 not in b for b in model.bodies)
    assert model.count[0, 1] == 600  # counts scaled back to the frames given


def test_fit_rejects_bad_input() -> None:
    rec = synthetic_subject("Ben", "walk", n_frames=60, seed=2)
    with pytest.raises(InputError, match="marker names"):
        fit_subject_model(rec.positions, rec.marker_names[:3], "Ben", rec.rate)
    with pytest.raises(InputError, match=r"\(T, M, 3\)"):
        fit_subject_model(rec.positions[0], rec.marker_names, "Ben", rec.rate)
    with pytest.raises(InputError, match="rate"):
        fit_subject_model(rec.positions, rec.marker_names, "Ben", 0.0)
    with pytest.raises(TrainingError, match="seen"):
        fit_subject_model(np.full((20, 45, 3), np.nan), rec.marker_names, "Ben", rec.rate)
    with pytest.raises(ModelError, match="name"):
        fit_subject_model(rec.positions, rec.marker_names, "a:b", rec.rate)


def test_renamed_and_instances_share_arrays() -> None:
    model = ada()
    twins = model.instances(3)
    assert [t.name for t in twins] == ["Ada", "Ada_2", "Ada_3"]
    assert all(t.mean is model.mean for t in twins)
    assert instance_name("Ada", 1) == "Ada_2"
    assert model.renamed("Zoe").labels[0].startswith("Zoe:")
    with pytest.raises(InputError):
        model.instances(0)


def test_dict_round_trip_is_json_and_exact() -> None:
    model = ada()
    d = model.to_dict()
    assert d["format"] == MODEL_FORMAT and d["version"] == MODEL_VERSION
    text = json.dumps(d, allow_nan=False)  # NaN written as null
    back = SubjectModel.from_dict(json.loads(text))
    assert back.markers == model.markers and back.bodies == model.bodies
    for a, b in [
        (back.mean, model.mean),
        (back.sd, model.sd),
        (back.dist_min, model.dist_min),
        (back.template, model.template),
        (back.process_noise, model.process_noise),
    ]:
        np.testing.assert_array_equal(a, b)
    assert all(
        np.array_equal(a, b, equal_nan=True)
        for a, b in zip(back.body_shapes, model.body_shapes, strict=True)
    )
    assert (back.source, back.frames, back.rate) == (model.source, model.frames, model.rate)


def _small() -> dict[str, Any]:
    rng = np.random.default_rng(0)
    base = rng.normal(size=(4, 3)) * 100
    pos = base[None] + rng.normal(size=(30, 4, 3))
    model = fit_subject_model(pos, ["A", "B", "C", "D"], "S", 100.0)
    return model.to_dict()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="something-else"), "format"),
        (lambda d: d.update(version=MODEL_VERSION + 1), "newer"),
        (lambda d: d.update(version="1"), "version"),
        (lambda d: d.pop("mean_mm"), "missing field.*mean_mm"),
        (lambda d: d.update(markers=["A", "A", "C", "D"]), "duplicate"),
        (lambda d: d.update(markers="ABCD"), "markers"),
        (lambda d: d.update(bodies=[[0, 1, 9]]), "bodies"),
        (lambda d: d.update(bodies=[[0, 1.5]]), "bodies"),
        (lambda d: d.update(mean_mm=[[0.0, 1.0], [1.0, 0.0]]), "mean_mm.*shape"),
        (lambda d: d["sd_mm"][0].__setitem__(1, -3.0), "sd_mm"),
        (lambda d: d["mean_mm"][0].__setitem__(1, 999.0), "mean_mm.*symmetric"),
        (lambda d: d["mean_mm"][0].__setitem__(1, "x"), "mean_mm"),
        (lambda d: d.update(mean_mm=[[0.0, 1.0], [1.0]]), "mean_mm"),
        (lambda d: d.update(process_noise_mm2_s4=[1.0, 1.0, 1.0, -1.0]), "process_noise"),
        (lambda d: d.update(template_mm=[[0.0, 0.0]] * 4), "template_mm"),
        (lambda d: d.update(body_shapes_mm=[]), "body_shapes"),
        (lambda d: d.update(count=[[1.5] * 4] * 4), "count"),
        (lambda d: d["training"].update(frames=[5, 2]), "frames"),
        (lambda d: d.update(training="x"), "training"),
        (lambda d: d.update(name=""), "name"),
    ],
)
def test_from_dict_names_the_bad_field(edit: Any, message: str) -> None:
    d = _small()
    SubjectModel.from_dict(d)  # valid as written
    edit(d)
    with pytest.raises(ModelError, match=message):
        SubjectModel.from_dict(d)


def test_from_dict_rejects_non_objects() -> None:
    with pytest.raises(ModelError, match="JSON object"):
        SubjectModel.from_dict([1, 2])  # type: ignore[arg-type]


def test_model_stack_lays_models_side_by_side() -> None:
    from mocaplabel.core.model import ModelStack

    twins = ada().instances(2)
    stack = ModelStack.of(twins)
    assert stack.labels[:1] == ("Ada:LFHD",) and stack.labels[45] == "Ada_2:LFHD"
    assert np.array_equal(stack.offsets, [0, 45, 90])
    assert np.array_equal(stack.subject_of, np.repeat([0, 1], 45))
    assert len(stack.bodies) == 2 * len(ada().bodies)
    assert np.array_equal(stack.bodies[len(ada().bodies)], np.array(ada().bodies[0]) + 45)
    np.testing.assert_array_equal(stack.mean[45:, 45:], ada().mean)
    assert np.all(np.isnan(stack.mean[:45, 45:]))
    parts = stack.split(stack.process_noise)
    assert [p.shape for p in parts] == [(45,), (45,)]
    with pytest.raises(InputError, match="differ"):
        ModelStack.of([ada(), ada()])
    with pytest.raises(InputError):
        ModelStack.of([])
