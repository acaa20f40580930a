"""``mocaplabel train -o``: subject model files from labeled recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.io import Recording, read_model, write_trc
from mocaplabel.sim.synthetic import synthetic_subject


def _two_people(path: Path) -> Path:
    a = synthetic_subject("Ada", "wave", n_frames=240, seed=1)
    b = synthetic_subject("Ben", "walk", n_frames=240, seed=2)
    rec = Recording(
        labels=a.labels + b.labels,
        positions=np.concatenate([a.positions, b.positions + np.array([2000.0, 0.0, 0.0])], axis=1),
        rate=a.rate,
    )
    write_trc(path, rec)
    return path


def test_train_writes_one_model_per_subject(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _two_people(tmp_path / "pair.trc")
    assert main(["train", str(src), "-o", str(tmp_path / "crew.json")]) == 0
    out = capsys.readouterr().out
    ada = read_model(tmp_path / "crew_Ada.json")
    ben = read_model(tmp_path / "crew_Ben.json")
    assert (ada.name, ben.name) == ("Ada", "Ben")
    assert ada.n_markers == 45 and ada.frames == (0, 240) and ada.source == "pair.trc"
    assert "crew_Ada.json" in out and "rigid bodies" in out
    assert not (tmp_path / "crew.json").exists()


def test_train_one_subject_frames_and_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _two_people(tmp_path / "pair.trc")
    dest = tmp_path / "ben.json"
    argv = ["train", str(src), "--subject", "Ben", "--frames", "20:200", "--name", "Bob"]
    assert main([*argv, "-o", str(dest), "--show"]) == 0
    out = capsys.readouterr().out
    model = read_model(dest)
    assert model.name == "Bob" and model.frames == (20, 200)
    assert "subject Ben" in out  # --show still prints the structure


def test_train_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _two_people(tmp_path / "pair.trc")
    assert main(["train", str(src), "--name", "X", "-o", str(tmp_path / "m.json")]) == 2
    assert "needs one subject" in capsys.readouterr().err
    assert main(["train", str(src), "--subject", "Ada", "--name", "X"]) == 2
    assert "--name" in capsys.readouterr().err
    assert main(["train", str(src), "--subject", "Zed", "-o", str(tmp_path / "m.json")]) == 2
    assert "no subject 'Zed'" in capsys.readouterr().err
    assert main(["train", str(src), "-o", str(tmp_path / "no" / "m.json")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_train_without_output_is_unchanged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _two_people(tmp_path / "pair.trc")
    assert main(["train", str(src)]) == 0
    out = capsys.readouterr().out
    assert "frames 0:50" in out and "model:" not in out


def test_train_max_size_help_and_error_agree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--help"]) == 0
    assert "2 to 8" in " ".join(capsys.readouterr().out.split())
    assert main(["train", "x.c3d", "--max-size", "9"]) == 2
    assert "from 2 to 8" in capsys.readouterr().err
