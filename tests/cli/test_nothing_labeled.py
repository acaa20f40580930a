"""`label --model` with a model of another marker set labels nothing: exit status 1 and a
message naming the mismatch (not a summary that looks like success)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.io import Recording, read_c3d, write_c3d
from mocaplabel.sim.presets import synthetic_scene
from tests.conftest import require_shared


def test_a_model_of_another_marker_set_fails_naming_the_mismatch(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "jumptwist.c3d"
    write_c3d(take, read_c3d(require_shared() / "cmu_85_02_jumptwist.c3d").frames(0, 200))
    scene = synthetic_scene(1, n_frames=240, seed=1)  # 45 markers, not CMU's 41
    labeled = tmp_path / "synthetic.c3d"
    write_c3d(labeled, Recording(scene.labels, scene.truth, scene.rate))
    model = tmp_path / "model.json"
    assert main(["train", str(labeled), "-o", str(model)]) == 0
    out = tmp_path / "out.c3d"
    status = main(["label", str(take), "--model", str(model), "-o", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert status == 1
    assert "labeled nothing: 0 of the" in captured.err
    assert "has 45 markers" in captured.err and "among the input's 41 channel names" in captured.err
    assert "first frame:" not in captured.out  # nothing meaningless in model mode
    assert f"{out} not written" in captured.err and not out.exists()
