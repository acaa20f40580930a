"""`label` keeps the rest of the take: analog channels, events and every other group, the
first-frame number, and the input's residuals on the samples it measured."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.io import read_c3d
from tests.conftest import require_shared


def _label(tmp_path: Path, name: str) -> tuple[Path, Path]:
    """Label a shared take from its own first frame with the command, as a user would."""
    source = require_shared() / name
    out = tmp_path / "labeled.c3d"
    status = main(["label", str(source), "--first-frame", str(source), "-o", str(out),
                   "--no-progress"])  # fmt: skip
    assert status == 0
    return source, out


@pytest.mark.parametrize(
    ("name", "channels", "ez_first"),
    [("qualisys_ezc3d_sample.c3d", 69, 704), ("c3dorg_vicon_zerowire.c3d", 13, 305)],
)
def test_labeled_file_keeps_analog_groups_and_first_frame(
    tmp_path: Path, name: str, channels: int, ez_first: int
) -> None:
    source, out = _label(tmp_path, name)
    before, after = ezc3d.c3d(str(source)), ezc3d.c3d(str(out))
    assert after["header"]["points"]["first_frame"] == ez_first
    assert after["data"]["analogs"].shape[1] == channels
    np.testing.assert_array_equal(after["data"]["analogs"], before["data"]["analogs"])
    assert set(before["parameters"]) <= set(after["parameters"])
    for group in ("EVENT", "SEG", "MANUFACTURER", "PROCESSING"):
        if group in before["parameters"]:
            assert after["parameters"][group].keys() == before["parameters"][group].keys()


def test_samples_keep_the_inputs_residuals(tmp_path: Path) -> None:
    """Where an output channel holds an input point, its residual is that point's: measured
    ones keep theirs, and the ones the capture software filled in (residual 0: R_SCAP's 340 of
    the qualisys take) stay recovered."""
    source, out = _label(tmp_path, "qualisys_ezc3d_sample.c3d")
    raw, labeled = read_c3d(source), read_c3d(out)
    column = {label: i for i, label in enumerate(raw.labels)}
    compared = filled = 0
    for j, label in enumerate(labeled.labels):
        if label not in column:
            continue
        i = column[label]
        same = (labeled.positions[:, j] == raw.positions[:, i]).all(axis=1)
        same &= raw.residuals[:, i] >= 0
        np.testing.assert_allclose(labeled.residuals[same, j], raw.residuals[same, i], rtol=1e-6)
        compared += int(same.sum())
        filled += int((same & (raw.residuals[:, i] == 0)).sum())
    assert compared > 0.9 * (raw.residuals >= 0).sum()
    assert filled >= 340
    assert len(np.unique(labeled.residuals[labeled.residuals > 0])) > 10
