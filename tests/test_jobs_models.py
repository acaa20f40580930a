"""`label_file_models` / `mocaplabel label --model`: labeling from model files alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.core.model import fit_subject_model
from mocaplabel.io import read, write_c3d
from mocaplabel.io.model import write_model
from mocaplabel.jobs import check_consistency, label_file_models
from mocaplabel.sim.export import export_scene
from mocaplabel.sim.presets import synthetic_scene


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path], object]:
    folder = tmp_path_factory.mktemp("models")
    scene = synthetic_scene(2, n_frames=300, seed=4)
    export_scene(scene, folder / "take.c3d", folder / "first.c3d")
    subject = [label.partition(":")[0] for label in scene.labels]
    paths = []
    for name in dict.fromkeys(subject):
        idx = [i for i, s in enumerate(subject) if s == name]
        markers = [scene.labels[i].partition(":")[2] for i in idx]
        model = fit_subject_model(scene.truth[:, idx], markers, name, scene.rate)
        write_model(folder / f"{name}.json", model)
        paths.append(folder / f"{name}.json")
    return folder / "take.c3d", paths, scene


def test_label_from_models_alone_is_accurate_and_self_consistent(take, tmp_path: Path) -> None:
    """Models and an unlabeled take give the --first-frame output contract, labels right."""
    path, models, scene = take
    out = tmp_path / "out.c3d"
    summary, report = label_file_models(path, models, out)
    rec = read(out)
    assert summary.first_frame_labeled == 0 and summary.frames == scene.n_frames
    idx = [rec.labels.index(label) for label in scene.labels]
    err = np.linalg.norm(rec.positions[:, idx] - scene.truth, axis=2)
    good = scene.visible & (rec.residuals[:, idx] > 0) & (err <= 5.0)
    assert good.sum() / scene.visible.sum() > 0.97
    assert report.duplicate_labels == 0
    assert report.out_of_range_share < 0.01
    assert 0.9 < report.labeled_share <= 1.0


def test_cli_label_model_with_count(
    take, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--model twice, and --count N naming each instance; --count without --model is refused."""
    path, models, _ = take
    out = tmp_path / "cli.c3d"
    argv = ["label", str(path), "-o", str(out), "--no-progress"]
    assert main([*argv, "--model", str(models[0]), "--model", str(models[1])]) == 0
    text = capsys.readouterr().out
    assert "labeled points:" in text and "labels used twice in a frame: 0" in text
    assert main([*argv, "--model", str(models[0]), "--count", "2"]) == 0
    rec = read(out)
    first = models[0].stem
    assert f"{first}:LFHD" in rec.labels and f"{first}_2:LFHD" in rec.labels
    capsys.readouterr()
    assert main([*argv, "--model", str(models[0]), "--baseline"]) == 2
    assert (
        main(["label", str(path), "-o", str(out), "--first-frame", str(path), "--count", "2"]) == 2
    )


def test_raw_vicon_export_with_a_model_from_another_take(
    tmp_path: Path, shared_mocap: Path
) -> None:
    """The raw unlabeled Vicon export (its first 400 frames), labeled with a model trained on
    another take: no label is used twice in a frame; the labeled share is reported (no ground
    truth exists)."""
    from mocaplabel.jobs import train_models

    (model,) = train_models(shared_mocap / "clouthier62_KneeltoProne01.c3d")
    mpath = tmp_path / "S.json"
    write_model(mpath, model)
    raw = tmp_path / "raw_in.c3d"
    full = read(shared_mocap / "clouthier_RAW_UNLABELED_S09_KneeltoRun02.c3d")
    write_c3d(raw, full.frames(0, 400))
    out = tmp_path / "raw.c3d"
    summary, report = label_file_models(raw, [mpath], out)
    assert summary.frames == 400
    assert report.duplicate_labels == 0
    assert report.labeled_share > 0.3
    assert report == check_consistency([model], read(out))
