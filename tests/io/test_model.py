"""Model files: atomic JSON write, read back exactly, and clear errors for bad files."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.errors import FileFormatError
from mocaplabel.io import read_model, write_model
from mocaplabel.io.model import model_json


@cache
def small() -> SubjectModel:
    rng = np.random.default_rng(3)
    base = rng.normal(size=(6, 3)) * 100
    pos = base[None] + rng.normal(size=(40, 6, 3))
    pos[:30, 5] = np.nan  # a marker seen late: NaN pairs become null
    return fit_subject_model(pos, list("ABCDEF"), "Sam", 100.0, source="sam.trc")


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "sam.json"
    write_model(path, small())
    back = read_model(path)
    assert back.name == "Sam" and back.markers == small().markers
    np.testing.assert_array_equal(back.mean, small().mean)
    assert [p.name for p in tmp_path.iterdir()] == ["sam.json"]  # no temporary left behind


def test_file_is_stable_plain_json(tmp_path: Path) -> None:
    path = tmp_path / "sam.json"
    write_model(path, small())
    text = path.read_text()
    assert "NaN" not in text and "null" in text
    data = json.loads(text)
    assert list(data)[:3] == ["format", "version", "name"]
    write_model(path, small())
    assert path.read_text() == text == model_json(small())


def test_overwrite_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "sam.json"
    path.write_text("old")
    write_model(path, small())
    assert read_model(path).name == "Sam"


def test_unwritable_place(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot write"):
        write_model(tmp_path / "missing-dir" / "x.json", small())


def _bad(tmp_path: Path, text: str | bytes) -> Path:
    path = tmp_path / "bad.json"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _valid() -> dict[str, object]:
    return small().to_dict()


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("this is not json", "invalid JSON"),
        (b"\xff\xfe\x00", "UTF-8"),
        ("", "invalid JSON"),
        ("[1, 2, 3]", "JSON object"),
        ('{"format": "mocaplabel-subject-model", "version": 1, "x": NaN}', "invalid JSON"),
    ],
)
def test_bad_files_name_file_and_problem(
    tmp_path: Path, content: str | bytes, problem: str
) -> None:
    path = _bad(tmp_path, content)
    with pytest.raises(FileFormatError, match=problem) as info:
        read_model(path)
    assert info.value.path == str(path)
    assert str(path) in str(info.value)


def test_truncated_file(tmp_path: Path) -> None:
    text = model_json(small())
    path = _bad(tmp_path, text[: len(text) // 2])
    with pytest.raises(FileFormatError, match="invalid JSON"):
        read_model(path)


def test_wrong_version_missing_field_wrong_shape(tmp_path: Path) -> None:
    d = _valid()
    d["version"] = 2
    with pytest.raises(FileFormatError, match="version 2, newer"):
        read_model(_bad(tmp_path, json.dumps(d)))
    d = _valid()
    del d["bodies"]
    with pytest.raises(FileFormatError, match=r"missing field.*bodies"):
        read_model(_bad(tmp_path, json.dumps(d)))
    d = _valid()
    d["template_mm"] = [[0.0, 0.0, 0.0]]
    with pytest.raises(FileFormatError, match=r"template_mm: shape \(1, 3\), expected \(6, 3\)"):
        read_model(_bad(tmp_path, json.dumps(d)))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read"):
        read_model(tmp_path / "nope.json")
