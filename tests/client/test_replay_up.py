"""replay tells the session the capture's up axis: the file's (from its markers) or --source-up."""

from __future__ import annotations

from dataclasses import replace

import pytest

from mocaplabel.client.replay import capture_up, load_replay
from mocaplabel.io import read
from tests.conftest import require_shared


def test_a_y_up_take_is_said_to_be_y_up_and_a_z_up_take_z_up() -> None:
    shared = require_shared()
    nick = shared / "vicon53_nick_freeform_001.c3d"  # Vicon set up Y up
    assert capture_up(read(nick)) == "y"
    assert load_replay(nick, frames=(0, 5)).open.up == "y"
    punch = shared / "cmu_02_05_punch_strike.c3d"
    assert capture_up(read(punch)) == "z"
    assert load_replay(punch, frames=(0, 5)).open.up == "z"


def test_source_up_overrides_the_file() -> None:
    nick = require_shared() / "vicon53_nick_freeform_001.c3d"
    assert load_replay(nick, frames=(0, 5), up="z").open.up == "z"


def test_a_take_upside_down_is_taken_as_z_up_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    rec = read(require_shared() / "cmu_02_05_punch_strike.c3d").frames(0, 20)
    flipped = replace(rec, positions=-rec.positions)
    assert capture_up(flipped) == "z"
    assert "taken as Z up" in caplog.text
