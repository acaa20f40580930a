"""strip: the inputs of `label` made from a labeled take, with the command."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.errors import InputError
from mocaplabel.io import read
from mocaplabel.io.strip import strip_file

from ..conftest import require_shared


def test_strip_then_label_gives_the_take_back(tmp_path: Path) -> None:
    take = require_shared() / "c3dorg_vicon_zerowire.c3d"
    raw, first, out = tmp_path / "raw.c3d", tmp_path / "first.c3d", tmp_path / "out.c3d"
    assert main(["strip", str(take), "-o", str(raw), "--first-frame", str(first)]) == 0
    source, bare, one = read(take), read(raw), read(first)
    assert not bare.labeled.any() and bare.first_frame == source.first_frame == 306
    np.testing.assert_array_equal(bare.positions, source.positions)
    np.testing.assert_array_equal(bare.residuals, source.residuals)
    assert ezc3d.c3d(str(raw))["data"]["analogs"].shape[1] == 13  # the rest of the take
    assert one.n_frames == 1 and one.first_frame == 306
    assert one.labels == tuple(x for x, k in zip(source.labels, source.labeled, strict=True) if k)
    assert main(["label", str(raw), "--first-frame", str(first), "-o", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    labeled = read(out)
    for label in one.labels[:10]:  # each marker back on its own positions
        i, j = source.labels.index(label), labeled.labels.index(label)
        both = (source.residuals[:, i] > 0) & (labeled.residuals[:, j] > 0)
        assert both.sum() > 0.9 * source.n_frames
        np.testing.assert_array_equal(labeled.positions[both, j], source.positions[both, i])


def test_strip_from_a_frame_number_of_a_trc(tmp_path: Path) -> None:
    take = require_shared() / "hamner_subject04_run200.trc"
    s = strip_file(take, tmp_path / "raw.trc", first_frame_path=tmp_path / "f.trc", start=100)
    assert (s.frames, s.first_frame, s.labeled, s.kept_take) == (138, 100, 42, False)
    assert read(tmp_path / "f.trc").first_frame == 100
    with pytest.raises(InputError, match="outside its frames 1-237"):
        strip_file(take, tmp_path / "raw.trc", start=400)
    with pytest.raises(InputError, match="would be replaced"):
        strip_file(take, tmp_path / "raw.trc", first_frame_path=take)


def test_strip_says_what_from_leaves_behind_and_refuses_one_file_for_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = require_shared() / "c3dorg_vicon_zerowire.c3d"
    raw = tmp_path / "raw.c3d"
    assert main(["strip", str(take), "-o", str(raw), "--from", "400"]) == 0
    assert "analog channels, events and groups are not kept" in capsys.readouterr().out
    assert main(["strip", str(take), "-o", str(raw), "--first-frame", str(raw)]) == 2
    assert "-o and --first-frame name the same file" in capsys.readouterr().err
