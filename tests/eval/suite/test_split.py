"""The suite's split: every shared recording in one half, takes together, errors that say why."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocaplabel.errors import ConfigError
from mocaplabel.eval.suite.cases import labeled_recordings
from mocaplabel.eval.suite.split import Group, Split, load_split


def test_the_committed_split_covers_the_shared_recordings(shared_mocap: Path) -> None:
    """Every labeled shared recording is in exactly one half; the raw unlabeled take is not."""
    split = load_split()
    found = labeled_recordings(shared_mocap)
    split.check(found, shared_mocap)  # raises if any is missing or unassigned
    assert "clouthier_RAW_UNLABELED_S09_KneeltoRun02.c3d" not in found
    tune, test = set(split.recordings("tune")), set(split.recordings("test"))
    assert tune and test and not tune & test and tune | test == set(found)


def test_takes_stay_in_one_half_and_name_each_other() -> None:
    """A performer's takes are in one group, hence one half; each names the other."""
    split = load_split()
    a, b = "cmu_85_02_jumptwist.c3d", "cmu_85_12_breakdance.c3d"
    assert split.half_of(a) == split.half_of(b)
    assert split.other_take(a) == b and split.other_take(b) == a
    assert split.performer(a) == split.performer(b)
    # recordings of different performers have no other take, whatever group they share
    assert split.other_take("hdm05_mm_01-02_03_120.c3d") is None
    assert split.performer("hdm05_mm_01-02_03_120.c3d") != split.performer(
        "hdm05_bd_05-01_01_120.c3d"
    )


def test_a_recording_in_no_half_is_refused_with_its_name(tmp_path: Path) -> None:
    """A labeled recording the split does not name stops the suite, naming the file to add."""
    split = Split((Group("tune", ("a.c3d",)), Group("test", ("b.c3d",))))
    with pytest.raises(ConfigError, match=r"new\.c3d.*split\.toml"):
        split.check(["a.c3d", "b.c3d", "new.c3d"], tmp_path)
    with pytest.raises(ConfigError, match=r"not found.*b\.c3d"):
        split.check(["a.c3d"], tmp_path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[group]]\nhalf = "middle"\nrecordings = ["a.c3d"]\n', "half 'middle'"),
        ('[[group]]\nhalf = "tune"\nrecordings = ["a.c3d"]\n' * 2, "listed twice"),
        ('[[group]]\nhalf = "tune"\nrecordings = ["a.c3d"]\ntakes = true\n', "alone"),
        ('[[group]]\nhalf = "tune"\nfiles = ["a.c3d"]\n', "unknown keys files"),
        ("half = ", "cannot read"),
    ],
)
def test_a_broken_split_file_says_what_is_wrong(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "split.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_split(path)
