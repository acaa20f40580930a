"""Evaluating the model start beside the first-frame start (`mocaplabel eval --with-models`)."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.core.online import ModelStartLabeler, OnlineLabeler
from mocaplabel.errors import InputError
from mocaplabel.eval.run import evaluate, models_from_truth
from mocaplabel.sim.presets import synthetic_scene


def test_model_start_runs_beside_the_first_frame_start() -> None:
    """Models from the scene's truth label it from no labeled frame at least as well."""
    scene = synthetic_scene(2, n_frames=300, seed=7)
    models = models_from_truth(scene)
    assert [m.name for m in models] == ["Ada", "Ben"]
    report = evaluate(
        scene,
        {"online": OnlineLabeler, "online-models": lambda: ModelStartLabeler(models)},
        progress=False,
    )
    acc = {run.labeler: run.metrics.accuracy for run in report.runs}
    assert acc["online-models"] > 0.97
    assert acc["online-models"] > acc["closest-point"] + 0.1
    rec = next(r for r in report.runs if r.labeler == "online-models").metrics
    assert np.isfinite(rec.recovery_median_mm)


def test_model_start_refuses_labels_in_another_order() -> None:
    scene = synthetic_scene(2, n_frames=240, seed=7)
    models = models_from_truth(scene)
    lab = ModelStartLabeler(models[::-1])
    with pytest.raises(InputError, match="same order"):
        lab.start(scene.labels, scene.first_frame(), scene.rate)


def test_eval_with_models_prints_the_model_start(
    capsys: pytest.CaptureFixture[str], tmp_path
) -> None:
    argv = ["eval", "--scene", "synthetic", "--subjects", "2", "--frames", "300", "--rates", "120"]
    assert main([*argv, "--with-models", "--no-progress", "--plots", str(tmp_path)]) == 0
    assert "online-models" in capsys.readouterr().out
