"""``mocaplabel ingest``: exits 0 when the source ends, having forwarded every frame (over the
WebSocket or UDP); exits 2 with one line naming what could not be reached otherwise."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.client import AsyncClient
from tests.server.conftest import open_msg, running, small_scene
from tests.sources.qtm_rt_server import QtmRtServer, SourceFrames

N = 30


def scene_frames() -> SourceFrames:
    scene = small_scene()
    pts = [scene.frame(t).astype(np.float32) for t in range(1, N + 1)]
    return SourceFrames(
        pts, [np.arange(len(p), dtype=np.int32) for p in pts], list(range(1, N + 1)), [0] * N
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("over", ["ws", "udp"])
async def test_ingest_forwards_every_frame_and_exits_0(
    over: str, capsys: pytest.CaptureFixture[str]
) -> None:
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as owner,
    ):
        await owner.open_message(open_msg(small_scene(), "cli"))
        url = f"ws://127.0.0.1:{server.ws_port}"
        argv = ["ingest", "--session", "cli", "--ws", url, "--reconnect-for", "0.3"]
        if over == "udp":
            argv += ["--udp", f"127.0.0.1:{server.udp_port}"]
        async with QtmRtServer(scene_frames(), pace_hz=300.0, hang_up=True) as qtm:
            status = await asyncio.to_thread(main, [*argv, f"qtm://127.0.0.1:{qtm.port}"])
        for _ in range(200):
            stats = await owner.stats("cli")
            if stats["frames_labeled"] == N:
                break
            await asyncio.sleep(0.05)
    out = capsys.readouterr().out
    assert status == 0
    assert f"ingest qtm://127.0.0.1:{qtm.port} (120 Hz) -> session 'cli'" in out
    assert "the source ended after" in out and f"{N} frames sent" in out
    assert stats["frames_in"] == N


async def test_what_cannot_be_reached_is_one_line_and_status_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    dead = _free_port()

    def run(*argv: str) -> tuple[int, str]:
        status = main(["ingest", *argv])
        err = capsys.readouterr().err.strip()
        return status, err

    status, err = await asyncio.to_thread(
        run, "qtm://127.0.0.1", "--session", "x", "--ws", f"ws://127.0.0.1:{dead}"
    )
    assert status == 2 and "cannot connect to the mocaplabel server" in err and "\n" not in err
    async with running() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        status, err = await asyncio.to_thread(
            run, f"qtm://127.0.0.1:{dead}", "--session", "x", "--ws", url
        )
        assert status == 2 and "session 'x' is not open" in err and "\n" not in err
        async with await AsyncClient.connect(url) as owner:
            await owner.open_message(open_msg(small_scene(), "x"))
            status, err = await asyncio.to_thread(
                run, f"qtm://127.0.0.1:{dead}", "--session", "x", "--ws", url
            )
    assert status == 2 and f"cannot connect to QTM at 127.0.0.1:{dead}" in err and "\n" not in err
    status, err = await asyncio.to_thread(run, "tcp://host", "--session", "x")
    assert status == 2 and "qtm://HOST" in err
