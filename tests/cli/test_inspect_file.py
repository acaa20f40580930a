"""`mocaplabel inspect FILE`: the per-label table of any C3D or TRC file."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocaplabel.cli import main
from tests.conftest import require_shared


@pytest.mark.parametrize(
    ("name", "head"),
    [
        ("qualisys_ezc3d_sample.c3d", "340 frames (705-1044) at 200 Hz"),
        ("hamner_subject04_run200.trc", "TRC, 237 frames (1-237) at 100 Hz"),
    ],
)
def test_inspect_prints_each_label_and_the_convention(
    capsys: pytest.CaptureFixture[str], name: str, head: str
) -> None:
    assert main(["inspect", str(require_shared() / name)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert head in lines[0]
    header = next(i for i, x in enumerate(lines) if x.startswith("label"))
    assert lines[header].split() == ["label", "measured", "recovered", "missing", "frames"]
    assert any(x.startswith("total") for x in lines)
    assert "0 recovered (interpolated)" in lines[-1]


def test_inspect_of_a_damaged_file_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d")
    assert main(["inspect", str(bad)]) == 2
    assert "bad.c3d" in capsys.readouterr().err
