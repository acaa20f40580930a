"""A C3D written from a take keeps the rest of it: every group and parameter, the analog
samples, the header events and the first-frame number (``write_c3d(..., take=...)``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import ezc3d
import numpy as np
import pytest

from mocaplabel.errors import InputError
from mocaplabel.io import Recording, read, read_c3d, write_c3d, write_trc

from ..conftest import require_shared
from ._make import make_recording

#: (file, analog channels, ezc3d's 0-based first frame) of the takes the issue names.
TAKES = [
    ("qualisys_ezc3d_sample.c3d", 69, 704),
    ("c3dorg_vicon_zerowire.c3d", 13, 305),
    ("cmu_dribble_shoot_basketball.c3d", 0, 186),  # DEC processor, integer data
    ("pig_kick.c3d", 48, 0),
]


def _values(c: Any) -> dict[tuple[str, str], Any]:
    """Every parameter value ezc3d reads, but POINT's (the channels are the output's own)."""
    out = {}
    for group, params in c["parameters"].items():
        if group == "POINT":
            continue
        for name, p in params.items():
            if name != "__METADATA__":
                out[group, name] = p["value"]
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return bool(a == b)


@pytest.mark.parametrize(("name", "channels", "ez_first"), TAKES)
def test_written_from_a_take_keeps_every_group_analog_and_first_frame(
    tmp_path: Path, name: str, channels: int, ez_first: int
) -> None:
    source = require_shared() / name
    rec = read_c3d(source)
    out = tmp_path / "out.c3d"
    write_c3d(out, rec.select(range(rec.n_points)[::-1]), take=source)

    before, after = ezc3d.c3d(str(source)), ezc3d.c3d(str(out))
    assert after["header"]["points"]["first_frame"] == ez_first
    assert read_c3d(out).first_frame == rec.first_frame == ez_first + 1
    assert after["data"]["analogs"].shape == before["data"]["analogs"].shape
    assert after["data"]["analogs"].shape[1] == channels
    np.testing.assert_array_equal(after["data"]["analogs"], before["data"]["analogs"])
    kept, had = _values(after), _values(before)
    assert set(had) <= set(kept)
    changed = [key for key in had if not _same(had[key], kept[key])]
    assert changed == []
    back = read_c3d(out)
    assert back.labels == rec.labels[::-1]
    np.testing.assert_array_equal(back.residuals, rec.residuals[:, ::-1])


def test_events_and_emg_of_the_zerowire_take_survive(tmp_path: Path) -> None:
    source = require_shared() / "c3dorg_vicon_zerowire.c3d"
    out = tmp_path / "out.c3d"
    write_c3d(out, read_c3d(source), take=source)
    params = ezc3d.c3d(str(out))["parameters"]
    assert {"EVENT", "EMG", "MANUFACTURER", "PROCESSING"} <= set(params)
    labels = [x.strip() for x in params["EVENT"]["LABELS"]["value"]]
    assert {"Foot Strike", "Foot Off"} <= set(labels)
    assert params["ANALOG"]["USED"]["value"][0] == 13


def test_a_take_of_other_length_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    source = require_shared() / "qualisys_ezc3d_sample.c3d"
    rec = read_c3d(source).frames(0, 100)
    out = tmp_path / "out.c3d"
    with pytest.raises(InputError, match="340 frames"):
        write_c3d(out, rec, take=source)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".c3d", ".trc"])
def test_first_frame_number_round_trips(tmp_path: Path, suffix: str) -> None:
    base = make_recording()
    rec = Recording(base.labels, base.positions, base.rate, base.residuals, first_frame=704)
    path = tmp_path / f"a{suffix}"
    (write_c3d if suffix == ".c3d" else write_trc)(path, rec)
    back = read(path)
    assert back.first_frame == 704
    assert back.frames(3).first_frame == 707


def test_first_frame_past_the_16_bit_header(tmp_path: Path) -> None:
    """A range ending past frame 65,535 goes to TRIAL:ACTUAL_START_FIELD / END_FIELD."""
    base = make_recording(n_frames=10)
    rec = Recording(base.labels, base.positions, base.rate, base.residuals, first_frame=70_000)
    write_c3d(tmp_path / "a.c3d", rec)
    back = read_c3d(tmp_path / "a.c3d")
    assert (back.first_frame, back.n_frames) == (70_000, 10)
