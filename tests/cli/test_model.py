"""``mocaplabel train -o``: subject model files from labeled recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.io import Recording, read_model, write_trc
from mocaplabel.sim.synthetic import synthetic_subject
from tests.conftest import require_shared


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


def test_train_without_output_shows_the_models_window(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--show (or no option) trains on the window -o would: the whole recording by default."""
    src = _two_people(tmp_path / "pair.trc")
    assert main(["train", str(src)]) == 0
    out = capsys.readouterr().out
    assert "frames 0:240" in out and "model:" not in out
    assert main(["train", str(src), "--show", "-o", str(tmp_path / "m.json")]) == 0
    assert "frames 0:240" in capsys.readouterr().out


def test_the_default_window_gives_no_body_across_both_legs(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A take's first 50 frames of a person standing still made LTHI RKNE LKNE one rigid body;
    the default window (the whole take) does not join the legs."""
    take = require_shared() / "cmu_02_05_punch_strike.c3d"
    assert main(["train", str(take)]) == 0
    bodies = [line.split(":")[-1].split() for line in capsys.readouterr().out.splitlines()
              if line.strip().startswith("body")]  # fmt: skip
    assert bodies
    for markers in bodies:
        legs = {m[0] for m in markers if m[1:] in ("THI", "KNE", "SHN", "ANK", "HEE", "TOE")}
        assert len(legs) < 2, f"a body across both legs: {' '.join(markers)}"


def test_train_max_size_help_and_error_agree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--help"]) == 0
    assert "2 to 8" in " ".join(capsys.readouterr().out.split())
    assert main(["train", "x.c3d", "--max-size", "9"]) == 2
    assert "from 2 to 8" in capsys.readouterr().err
