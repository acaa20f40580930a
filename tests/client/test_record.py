"""record against real servers on loopback: a take cut short (server killed, session failed)
is written up to its last frame and says why; unlabeled channels are capped."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.client import AsyncClient, LabeledResult
from mocaplabel.client.labeled_c3d import stream_to_c3d
from mocaplabel.client.record import record_session, spool_path
from mocaplabel.client.replay import plan_from_scene
from mocaplabel.io import read_c3d, read_stream
from mocaplabel.protocol.messages import Description, Frame, LabeledFrame, Opened
from mocaplabel.sim.scene import Scene
from tests.conftest import file_size_limit
from tests.server.conftest import TIMEOUT, TRAIN, make_config, running, start_serve, until

N_FRAMES = 40


async def test_a_killed_server_leaves_the_take_written(tmp_path: Path, scene: Scene) -> None:
    """The server process (and its workers) killed mid-take: both recorders write every frame
    received, a valid C3D and a valid stream file, and say that the connection was lost."""
    plan = plan_from_scene(scene, "take", mode="lossless", train_frames=TRAIN)
    c3d, stream = tmp_path / "take.c3d", tmp_path / "take.stream"
    proc, url = await start_serve()
    try:
        async with await AsyncClient.connect(url) as client:
            await client.open_message(plan.open)
            counts = {c3d: 0, stream: 0}

            def counter(path: Path) -> Callable[[int], None]:
                return lambda n: counts.__setitem__(path, n)

            tasks = [
                asyncio.create_task(record_session(url, "take", p, progress=counter(p)))
                for p in (c3d, stream)
            ]
            while (await client.stats("take"))["subscribers"] < 2:
                await asyncio.sleep(0.02)
            for frame in plan.frames[:N_FRAMES]:
                await client.send_frame(frame)
            await until(lambda: min(counts.values()) == N_FRAMES, "both recorders have the take")
            os.killpg(proc.pid, signal.SIGKILL)
            summaries = await asyncio.wait_for(asyncio.gather(*tasks), TIMEOUT)
    finally:
        if proc.returncode is None:
            os.killpg(proc.pid, signal.SIGKILL)
        await proc.wait()
    for s in summaries:
        assert s.frames == N_FRAMES and "lost" in s.interrupted and "cut short" in s.ended
    rec = read_c3d(c3d)
    assert rec.n_frames == N_FRAMES and rec.labels[: len(plan.open.labels)] == plan.open.labels
    records = read_stream(stream)
    assert isinstance(records[0].message, Opened) and isinstance(records[1].message, Description)
    frames = [r.message for r in records[2:]]
    assert len(frames) == N_FRAMES and all(isinstance(f, LabeledFrame) for f in frames)
    assert [f.seq for f in frames if isinstance(f, LabeledFrame)] == [
        f.seq for f in plan.frames[:N_FRAMES]
    ]
    again = stream_to_c3d(stream, tmp_path / "again.c3d")  # the stream file gives the same C3D
    assert again.frames == N_FRAMES
    np.testing.assert_array_equal(read_c3d(tmp_path / "again.c3d").positions, rec.positions)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.c3d", "take.c3d", "take.stream"]


async def test_record_command_keeps_the_take_when_the_session_fails(
    tmp_path: Path, scene: Scene
) -> None:
    """`mocaplabel record` (a real process) while the session's worker is killed (and not
    replaced: restarts are off): exit status 1, a message saying the session failed, and the
    C3D of every frame labeled before."""
    plan = plan_from_scene(scene, "fails", mode="lossless", train_frames=TRAIN)
    out = tmp_path / "fails.c3d"
    async with (
        running(make_config(worker_restarts=0)) as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
    ):
        await client.open_message(plan.open)
        sub = await client.subscribe("fails")
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mocaplabel", "record", "--session", "fails", "-o", str(out),
            "--server", f"ws://127.0.0.1:{server.ws_port}",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        try:
            while (await client.stats("fails"))["subscribers"] < 2:
                await asyncio.sleep(0.02)
            for frame in plan.frames[:N_FRAMES]:
                await client.send_frame(frame)
            got: list[LabeledResult] = [await sub.next(timeout=TIMEOUT) for _ in range(N_FRAMES)]
            pid = server.sessions["fails"]._worker.pid
            assert pid is not None
            os.kill(pid, signal.SIGKILL)  # frames went out before the failure is told
            stdout, stderr = await asyncio.wait_for(proc.communicate(), TIMEOUT)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert proc.returncode == 1, stderr.decode()
    err = stderr.decode()
    assert "cut short" in err and "failed" in err and str(out) in err, err
    assert f"recorded {N_FRAMES} labeled frames" in stdout.decode()
    rec = read_c3d(out)
    n = len(got[0].labels)
    assert rec.n_frames == N_FRAMES and rec.labels[:n] == got[0].labels
    pos = np.stack([r.positions for r in got]).astype(np.float64)
    seen = np.isfinite(pos).all(axis=2)
    np.testing.assert_array_equal(rec.positions[:, :n][seen], pos[seen])
    assert not spool_path(out).exists() and [p.name for p in tmp_path.iterdir()] == [out.name]


async def test_record_command_keeps_the_take_the_disk_took(tmp_path: Path, scene: Scene) -> None:
    """`mocaplabel record -o FILE.stream` in a process that may write no file beyond 20 kB (the
    kernel refuses the write, as a full disk would): exit status 1, a message saying why and
    how many frames were not written, and a valid stream file of the frames written before."""
    plan = plan_from_scene(scene, "full", mode="lossless", train_frames=TRAIN)
    out = tmp_path / "full.stream"
    limit, n = 20_000, 100
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
    ):
        await client.open_message(plan.open)
        sub = await client.subscribe("full")
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mocaplabel", "record", "--session", "full", "-o", str(out),
            "--server", f"ws://127.0.0.1:{server.ws_port}",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            preexec_fn=file_size_limit(limit),
        )  # fmt: skip
        try:
            while (await client.stats("full"))["subscribers"] < 2:
                await asyncio.sleep(0.02)
            for frame in plan.frames[:n]:
                await client.send_frame(frame)
            got: list[LabeledResult] = [await sub.next(timeout=TIMEOUT) for _ in range(n)]
            stdout, stderr = await asyncio.wait_for(proc.communicate(), TIMEOUT)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    err = stderr.decode()
    assert proc.returncode == 1, err
    records = read_stream(out)  # valid as it is: no truncated record to skip
    assert isinstance(records[0].message, Opened) and isinstance(records[1].message, Description)
    frames = [r.message for r in records[2:]]
    assert 0 < len(frames) < n and out.stat().st_size <= limit
    assert [f.seq for f in frames if isinstance(f, LabeledFrame)] == [
        r.seq for r in got[: len(frames)]
    ]
    assert "cut short" in err and "File too large" in err and str(out) in err, err
    assert f"{out} holds {len(frames)} labeled frames" in err, err
    assert "could not be written" in err and f"recorded {len(frames)} labeled" in stdout.decode()
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


async def test_unlabeled_channels_are_capped(tmp_path: Path, scene: Scene) -> None:
    """Ghosts at new places every frame (a new track each): the C3D has at most
    --max-unlabeled unlabeled channels, and the points beyond are counted, not written."""
    plan = plan_from_scene(scene, "ghosts", mode="lossless", train_frames=TRAIN)
    rng = np.random.default_rng(7)
    out = tmp_path / "ghosts.c3d"
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
    ):
        url = f"ws://127.0.0.1:{server.ws_port}"
        await client.open_message(plan.open)
        sub = await client.subscribe("ghosts")
        task = asyncio.create_task(
            record_session(url, "ghosts", out, frames=N_FRAMES, max_unlabeled=3)
        )
        while (await client.stats("ghosts"))["subscribers"] < 2:
            await asyncio.sleep(0.02)
        for frame in plan.frames[:N_FRAMES]:
            ghosts = rng.uniform(-3000, 3000, (5, 3)).astype(np.float32) + np.float32(5000)
            points = np.concatenate([frame.points, ghosts]).astype(np.float32)
            await client.send_frame(Frame("ghosts", frame.seq, points, source_frame=frame.seq))
        got = [await sub.next(timeout=TIMEOUT) for _ in range(N_FRAMES)]
        summary = await asyncio.wait_for(task, TIMEOUT)
    ids = {int(i) for r in got for i in r.unlabeled_ids}
    assert len(ids) > 3 * N_FRAMES  # about one track per ghost
    rec = read_c3d(out)
    n = len(got[0].labels)
    assert rec.labels[n:] == ("*0", "*1", "*2") and summary.unlabeled_channels == 3
    written = int(np.count_nonzero(rec.residuals[:, n:] > 0))
    total = sum(r.unlabeled.shape[0] for r in got)
    assert summary.unlabeled_dropped == total - written > 0
    assert "beyond --max-unlabeled not written" in summary.format()


def test_record_command_validates_max_unlabeled(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.c3d"
    assert main(["record", "--session", "x", "-o", str(out), "--max-unlabeled", "-1"]) == 2
    assert "--max-unlabeled must be between 0 and 4096" in capsys.readouterr().err
    assert not out.exists()
