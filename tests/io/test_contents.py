"""file_contents: per label, measured / recovered / missing samples and the frames it spans."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mocaplabel.io import Recording, write_c3d, write_trc
from mocaplabel.io.contents import file_contents

from ..conftest import require_shared
from ._make import make_recording


def test_counts_follow_the_residual_convention_and_the_frame_numbers(tmp_path: Path) -> None:
    base = make_recording(n_frames=30, n_points=3)
    res = base.residuals.copy()
    pos = base.positions.copy()
    res[:, 0], pos[:, 0] = 2.0, 1.0  # channel 0: all measured
    res[:, 1] = 0.0  # channel 1: recovered where present, missing at the NaN gaps
    pos[:, 1] = np.where(np.isnan(pos[:, 1]), np.nan, 1.0)
    pos[:4, 2], res[:4, 2] = np.nan, -1.0  # channel 2: nothing before frame 4
    rec = Recording(base.labels, pos, base.rate, res, first_frame=100)
    write_c3d(tmp_path / "a.c3d", rec)
    c = file_contents(tmp_path / "a.c3d")
    assert (c.kind, c.frames, c.first_frame, c.last_frame) == ("C3D", 30, 100, 129)
    a, b, z = c.labels
    assert (a.measured, a.recovered, a.missing, a.first, a.last) == (30, 0, 0, 100, 129)
    gaps = int(np.isnan(pos[:, 1, 0]).sum())
    assert (b.measured, b.recovered, b.missing) == (0, 30 - gaps, gaps)
    assert z.first >= 104 and z.missing >= 4
    for x in c.labels:
        assert x.measured + x.recovered + x.missing == 30
    write_trc(tmp_path / "a.trc", rec)  # no residuals: present samples are measured
    t = file_contents(tmp_path / "a.trc")
    assert t.kind == "TRC" and t.first_frame == 100
    assert [x.measured + x.missing for x in t.labels] == [30, 30, 30]
    assert sum(x.recovered for x in t.labels) == 0


def test_a_shared_take_shows_its_analog_channels_and_groups() -> None:
    c = file_contents(require_shared() / "qualisys_ezc3d_sample.c3d")
    assert c.analog_channels == 69 and c.first_frame == 705
    assert {"EVENT", "SEG", "MANUFACTURER", "PROCESSING"} <= set(c.groups)
    assert sum(x.measured for x in c.labels) > 0
