"""``mocaplabel serve --source qtm://... --session NAME --first-frame FILE``: the server opens the
session at start, at QTM's rate, and pulls its frames from QTM; labeled frames carry QTM's
frame numbers; SIGTERM ends it with status 0. Options that do not go together: status 2."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.client import AsyncClient
from mocaplabel.client.replay import plan_from_scene
from mocaplabel.io import Recording, write
from tests.server.conftest import TRAIN, small_scene
from tests.sources.qtm_rt_server import QtmRtServer, SourceFrames

TIMEOUT = 120.0


def qtm_stream(n: int) -> SourceFrames:
    plan = plan_from_scene(small_scene(), "x", train_frames=TRAIN)
    pts = [f.points for f in plan.frames[:n]]
    return SourceFrames(
        pts,
        [np.arange(len(p), dtype=np.int32) for p in pts],
        [900 + i for i in range(len(pts))],
        [i * 10_000 for i in range(len(pts))],
    )


async def test_serve_pulls_a_session_from_qtm(tmp_path: Path) -> None:
    scene = small_scene()
    first = tmp_path / "first.c3d"
    write(first, Recording(scene.labels, np.stack([scene.first_frame()] * 3), scene.rate))
    async with QtmRtServer(qtm_stream(200), rate=100.0, pace_hz=100.0) as qtm:
        env = dict(os.environ, MOCAPLABEL_UDP_PORT="0", MOCAPLABEL_STATS_INTERVAL="0")
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mocaplabel", "serve", "--ws-port", "0",
            "--source", f"qtm://127.0.0.1:{qtm.port}", "--session", "live",
            "--first-frame", str(first),
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, env=env,
        )  # fmt: skip
        try:
            assert proc.stdout is not None and proc.stderr is not None
            line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode()
            port = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            assert port, line
            line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode()
            assert "session 'live' (100 Hz) pulls its frames from qtm://127.0.0.1" in line
            async with await AsyncClient.connect(f"ws://127.0.0.1:{port.group(1)}") as client:
                sub = await client.subscribe("live")
                got = [await sub.next(timeout=TIMEOUT) for _ in range(20)]
                assert (await client.describe("live")).rate == 100.0
                stats = await client.stats("live")
            numbers = [r.source_frame for r in got]
            assert numbers == sorted(numbers) and all(900 <= k < 1100 for k in numbers)
            assert stats["source_connected"] == 1 and stats["source_frames"] >= 20
            proc.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), TIMEOUT) == 0
            assert "Traceback" not in (await proc.stderr.read()).decode()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--source", "qtm://h"], "--source needs --session NAME"),
        (["--source", "qtm://h", "--session", "s"], "--first-frame FILE or --model FILE"),
        (["--session", "s", "--rate", "100"], "--session, --rate go with --source SOURCE"),
    ],
)
def test_options_that_do_not_go_together(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", *argv]) == 2
    assert message in capsys.readouterr().err
