"""score: a labeling against the take's own labels, lined up by frame number and position."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.errors import InputError
from mocaplabel.eval.filescore import format_score, score_files
from mocaplabel.io import Recording, read, write_c3d, write_trc
from tests.conftest import require_shared


def test_strip_label_score_on_a_shared_take(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = require_shared() / "c3dorg_vicon_zerowire.c3d"
    raw, first, out = tmp_path / "raw.c3d", tmp_path / "first.c3d", tmp_path / "out.c3d"
    assert main(["strip", str(take), "-o", str(raw), "--first-frame", str(first)]) == 0
    assert main(["label", str(raw), "--first-frame", str(first), "-o", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["score", str(out), str(take)]) == 0
    text = capsys.readouterr().out
    assert "accuracy:" in text and "never right:    0 of 39 markers" in text
    s = score_files(out, take)
    assert s.frames == 306 and s.first_frame == 306 and s.accuracy > 0.99

    # two markers' labels swapped in the output: their samples are wrong, not right
    rec = read(out)
    labels = list(rec.labels)
    labels[0], labels[1] = labels[1], labels[0]
    swapped = tmp_path / "swapped.c3d"
    write_c3d(swapped, Recording(tuple(labels), rec.positions, rec.rate, rec.residuals,
                                 first_frame=rec.first_frame))  # fmt: skip
    bad = score_files(swapped, take)
    assert bad.wrong >= 2 * 0.9 * s.frames
    assert bad.correct == pytest.approx(s.correct - bad.wrong, abs=2)


def test_labels_are_compared_like_with_like(tmp_path: Path) -> None:
    """A take without prefixes against an output naming its one subject otherwise."""
    take = require_shared() / "hamner_subject04_run200.trc"
    ref = read(take)
    named = ref.with_subject("Runner")
    out = tmp_path / "named.trc"
    write_trc(out, named)
    s = score_files(out, take)
    assert s.by_marker_name and s.accuracy == 1.0 and s.ghosts_labeled == 0
    shifted = tmp_path / "later.trc"
    write_trc(shifted, Recording(ref.labels, ref.positions, ref.rate, first_frame=1000))
    with pytest.raises(InputError, match="no frame in common"):
        score_files(shifted, take)


def test_frames_the_output_does_not_hold_are_not_scored(tmp_path: Path) -> None:
    """A recording with frames the server skipped (every channel missing) scores the labeling
    over the frames it holds, and counts the others apart."""
    take = require_shared() / "hamner_subject04_run200.trc"
    ref = read(take)
    gaps = ref.positions.copy()
    gaps[::3] = float("nan")  # a third of the frames never labeled
    out = tmp_path / "skipped.trc"
    write_trc(out, Recording(ref.labels, gaps, ref.rate, first_frame=ref.first_frame))
    s = score_files(out, take)
    assert s.accuracy == 1.0
    assert s.frames_absent == len(range(0, ref.n_frames, 3))
    assert s.samples < ref.n_frames * ref.n_points
    assert f"{s.frames_absent} of them not in the output (not scored)" in format_score(s)
