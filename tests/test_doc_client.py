"""The whole-script examples of docs/client.md (those that start with ``# example:``) run as they
are, against a real server on loopback."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocaplabel.client import Client
from tests.client.test_client import server_in_thread
from tests.server.conftest import TIMEOUT, TRAIN, small_scene

DOC = Path(__file__).resolve().parents[1] / "docs" / "client.md"


def examples() -> dict[str, str]:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    out = {}
    for block in blocks:
        first = block.splitlines()[0]
        if first.startswith("# example: "):
            out[first.split()[2]] = block
    return out


def _run(script: str, tmp_path: Path, url: str, **env: str) -> subprocess.Popen[str]:
    path = tmp_path / "example.py"
    path.write_text(script)
    return subprocess.Popen(
        [sys.executable, str(path)],
        env=dict(os.environ, MOCAPLABEL_URL=url, **env),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_the_doc_has_its_three_scripts() -> None:
    assert set(examples()) == {"label_take.py", "label_async.py", "watch_demo.py"}


@pytest.mark.parametrize(("name", "lines"), [("label_take.py", 119), ("label_async.py", 59)])
def test_a_labeling_example_runs(tmp_path: Path, name: str, lines: int) -> None:
    with server_in_thread() as server:
        proc = _run(examples()[name], tmp_path, f"ws://127.0.0.1:{server.ws_port}")
        out, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, err
    assert len(re.findall(r"^\d+ \(", out, flags=re.M)) == lines  # one line per labeled frame


def test_the_watching_example_runs_beside_a_session(tmp_path: Path) -> None:
    scene = small_scene()
    with server_in_thread() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        with Client.connect(url) as feeder:
            feeder.open("demo", rate=scene.rate, labels=scene.labels,
                        first_points=scene.first_frame(), mode="lossless",
                        train_frames=TRAIN)  # fmt: skip
            proc = _run(examples()["watch_demo.py"], tmp_path, url, WATCH_FRAMES="5")
            deadline = time.monotonic() + TIMEOUT
            while feeder.stats("demo")["subscribers"] < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            for t in range(1, 40):
                feeder.send(scene.frame(t))
            out, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, err
    assert len(out.splitlines()) == 5 and " ms " in out
