"""`label -o`: the output's type follows its suffix, and a bad output is refused before any
work (unknown type, an input's own name, a folder that does not exist); model files are
readable by colleagues."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.io import Recording, read, read_trc, write_c3d
from mocaplabel.sim.export import export_scene
from mocaplabel.sim.presets import synthetic_scene


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("take")
    scene = synthetic_scene(1, n_frames=240, seed=1)
    export_scene(scene, folder / "take.c3d", folder / "first.c3d")
    return folder / "take.c3d", folder / "first.c3d"


def test_trc_output_is_a_trc(tmp_path: Path, take: tuple[Path, Path]) -> None:
    raw, first = take
    out = tmp_path / "labeled.trc"
    assert main(["label", str(raw), "--first-frame", str(first), "-o", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    assert out.read_text().startswith("PathFileType")
    labeled = read_trc(out)
    assert labeled.n_frames == read(raw).n_frames and labeled.labeled.any()


@pytest.mark.parametrize(
    ("output", "message"),
    [
        ("labeled.txt", "cannot write file type '.txt'"),
        ("labeled", "cannot write file type '(no suffix)'"),
        ("no-such-folder/labeled.c3d", "does not exist"),
    ],
)
def test_a_bad_output_is_refused_before_the_input_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], output: str, message: str
) -> None:
    """The input does not even exist: the output's error comes first, so no work is done."""
    missing = tmp_path / "missing.c3d"
    status = main(["label", str(missing), "--first-frame", str(missing),
                   "-o", str(tmp_path / output)])  # fmt: skip
    assert status == 2
    err = capsys.readouterr().err
    assert message in err and "missing.c3d" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize("which", ["input", "first-frame"])
def test_an_output_that_is_an_input_is_refused_and_the_input_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], take: tuple[Path, Path], which: str
) -> None:
    raw, first = (tmp_path / "take.c3d", tmp_path / "first.c3d")
    raw.write_bytes(take[0].read_bytes())
    first.write_bytes(take[1].read_bytes())
    before = raw.read_bytes(), first.read_bytes()
    target = raw if which == "input" else first
    alias = tmp_path / "." / target.name  # the same file under another spelling
    assert main(["label", str(raw), "--first-frame", str(first), "-o", str(alias)]) == 2
    assert "would be replaced" in capsys.readouterr().err
    assert (raw.read_bytes(), first.read_bytes()) == before


def test_model_files_are_readable_by_colleagues(tmp_path: Path) -> None:
    scene = synthetic_scene(1, n_frames=240, seed=1)
    labeled = tmp_path / "labeled.c3d"
    write_c3d(labeled, Recording(scene.labels, scene.truth, scene.rate))
    out = tmp_path / "subject.json"
    umask = os.umask(0o022)  # the usual umask, whatever the runner's
    try:
        assert main(["train", str(labeled), "-o", str(out)]) == 0
    finally:
        os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644  # as the umask lets, not mkstemp's 0600
