"""The live demo: a server in-process, a synthetic scene streamed in real time, a summary with
accuracy above a floor; Ctrl-C stops it cleanly."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.demo import DemoConfig
from mocaplabel.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
#: Accuracy the live demo must reach on two synthetic people in 3 s (it runs in realtime mode,
#: so a busy machine skips frames but stays accurate).
ACCURACY_FLOOR = 0.80
FREE_PORTS = ["--ws-port", "0", "--udp-port", "0"]


def _accuracy(text: str) -> float:
    match = re.search(r"accuracy\s+([\d.]+) % of (\d+) real points", text)
    assert match, text
    assert int(match.group(2)) > 0
    return float(match.group(1)) / 100


def test_demo_with_a_duration_ends_with_a_summary(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["demo", "--duration", "3", "--subjects", "2", "--no-osc", "--quiet", *FREE_PORTS]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "ws://127.0.0.1:" in out and "/mocap/demo/<subject>/<marker>" not in out  # no OSC
    assert "mocaplabel demo summary" in out
    assert _accuracy(out) >= ACCURACY_FLOOR
    sent = int(re.search(r"frames sent\s+(\d+)", out).group(1))  # type: ignore[union-attr]
    labeled = int(re.search(r"frames labeled\s+(\d+)", out).group(1))  # type: ignore[union-attr]
    assert sent >= 120 and 0 < labeled <= sent
    # it streams the 3 s it was asked for (the 120 Hz frames of 3 s; the time the server and
    # its worker took to start is not in "streamed")
    streamed = float(re.search(r"streamed\s+([\d.]+) s", out).group(1))  # type: ignore[union-attr]
    assert sent <= 3 * 120 + 1 and streamed <= 3.0


def test_ctrl_c_stops_the_demo_cleanly() -> None:
    """SIGINT while streaming: the demo stops, prints its summary and exits 0."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    cmd = [sys.executable, "-m", "mocaplabel", "demo", "--subjects", "1", "--osc",
           "127.0.0.1:9", "--osc-preset", "unreal", *FREE_PORTS]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO
    )
    assert proc.stdout is not None
    lines = []
    deadline = time.monotonic() + 90
    for line in proc.stdout:
        lines.append(line)
        if "Ctrl-C stops." in line or time.monotonic() > deadline:
            break
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    text = "".join(lines) + out
    assert proc.returncode == 0, err
    assert "Unity" in text and "Unreal" in text and "127.0.0.1:9" in text
    assert "mocaplabel demo summary" in text
    assert _accuracy(text) >= 0.5


def test_bad_options() -> None:
    with pytest.raises(ConfigError, match="--subjects"):
        DemoConfig(subjects=0)
    with pytest.raises(ConfigError, match="--rate"):
        DemoConfig(rate=-1)
    with pytest.raises(ConfigError, match="--duration"):
        DemoConfig(duration=0)
    with pytest.raises(ConfigError, match="--labeler must be one of closest-point, online"):
        DemoConfig(labeler="nope")
    assert main(["demo", "--rate", "0", *FREE_PORTS]) == 2
