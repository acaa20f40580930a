"""replay takes any labeled file: labels without a Subject: prefix are one subject (the file's
name, the one model's or --subject), and --check with --model compares like with like."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.client.replay import load_replay
from mocaplabel.io import read
from tests.client.test_client import server_in_thread
from tests.conftest import require_shared
from tests.server.conftest import TRAIN

UNPREFIXED = "hamner_subject04_run200.trc"


def test_every_shared_labeled_file_can_be_replayed() -> None:
    folder = require_shared()
    for path in sorted([*folder.glob("*.c3d"), *folder.glob("*.trc")]):
        if not read(path).labeled.any():  # an unlabeled take: nothing to open from
            continue
        plan = load_replay(path, frames=(0, 10))
        assert all(":" in x for x in plan.open.labels), path.name


def test_unprefixed_labels_take_the_file_name_or_the_subject_given() -> None:
    path = require_shared() / UNPREFIXED
    assert load_replay(path, frames=(0, 5)).open.labels[0] == "hamner_subject04_run200:RASI"
    assert load_replay(path, frames=(0, 5), subject="Bob").open.labels[0] == "Bob:RASI"


def test_check_with_a_model_compares_like_with_like(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The model is named after the file (no prefix); the replay's truth takes the model's
    name, so a right labeling scores high (it scored 0.00 %: 'file:RASI' against 'RASI')."""
    path = require_shared() / UNPREFIXED
    model = tmp_path / "Runner.json"
    assert main(["train", str(path), "-o", str(model), "--name", "Runner"]) == 0
    with server_in_thread() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        argv = ["replay", str(path), "--to", url, "--fast", "--check", "--quiet",
                "--model", str(model), "--train-frames", str(TRAIN)]  # fmt: skip
        assert main(argv) == 0
    out = capsys.readouterr().out
    found = re.search(r"accuracy: ([\d.]+) %", out)
    assert found, out
    assert float(found.group(1)) > 80.0


def test_frames_carry_the_files_own_frame_numbers() -> None:
    """The take's frame numbers go out as source_frame (the qualisys take starts at 705; frame
    0 opens the session), so a recording of the replay is numbered as the take; a downsampled
    replay is numbered as a capture at its own rate, one after another."""
    path = require_shared() / "qualisys_ezc3d_sample.c3d"
    plan = load_replay(path, frames=(10, 20))
    assert [f.source_frame for f in plan.frames[:2]] == [716, 717]
    halved = load_replay(path, downsample=2, frames=(0, 20))
    assert [f.source_frame for f in halved.frames[:2]] == [706, 707]
