"""`mocaplabel recover`: the take of a `mocaplabel record` killed with SIGKILL comes back whole,
as a stream file and a C3D; existing files are never replaced silently; bad input is a clear
error."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.client import AsyncClient, LabeledResult
from mocaplabel.client.labeled_c3d import builder_leftovers
from mocaplabel.client.replay import plan_from_scene
from mocaplabel.io import StreamWriter, read_c3d, read_stream
from mocaplabel.io.stream import check_stream
from mocaplabel.protocol.messages import Description, Frame, LabeledFrame, Open, Opened
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TIMEOUT, TRAIN, running, until

N_FRAMES = 40


async def _cli(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), TIMEOUT)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


def _spool_frames(folder: Path) -> int:
    spools = list(folder.glob(".take.c3d.stream.*.partial"))
    return check_stream(spools[0]).types.get("labeled_frame", 0) if spools else 0


async def test_recover_finishes_the_take_of_a_killed_record(tmp_path: Path, scene: Scene) -> None:
    """`mocaplabel record -o take.c3d` killed mid-take leaves a hidden spool and its C3D
    builder's temporary files, and no C3D. `mocaplabel recover FOLDER --c3d` makes the spool
    `take.c3d.stream` (every frame received, valid as it is), writes `take.c3d` from it and
    removes the stale temporary files; again, it refuses to replace the C3D unless --force."""
    plan = plan_from_scene(scene, "take", mode="lossless", train_frames=TRAIN)
    out = tmp_path / "take.c3d"
    async with (
        running() as server,
        await AsyncClient.connect(f"ws://127.0.0.1:{server.ws_port}") as client,
    ):
        await client.open_message(plan.open)
        sub = await client.subscribe("take")
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mocaplabel", "record", "--session", "take", "-o", str(out),
            "--server", f"ws://127.0.0.1:{server.ws_port}",
        )  # fmt: skip
        try:
            while (await client.stats("take"))["subscribers"] < 2:
                await asyncio.sleep(0.02)
            for frame in plan.frames[:N_FRAMES]:
                await client.send_frame(frame)
            got: list[LabeledResult] = [await sub.next(timeout=TIMEOUT) for _ in range(N_FRAMES)]
            await until(lambda: _spool_frames(tmp_path) == N_FRAMES, "the spool has every frame")
            proc.send_signal(signal.SIGKILL)
            await proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert not out.exists() and not (tmp_path / "take.c3d.stream").exists()
    assert len(builder_leftovers(out)) == 2  # the killed recorder's C3D builder

    code, stdout, stderr = await _cli("recover", str(tmp_path), "--c3d")
    assert code == 0, stderr
    spool = tmp_path / "take.c3d.stream"
    assert f"{spool}: recovered labeled recording of session 'take', {N_FRAMES} labeled" in stdout
    assert f"{out}: wrote the C3D of {N_FRAMES} frames" in stdout, stdout
    assert "removed the killed recorder's temporary files" in stdout, stdout
    records = read_stream(spool)  # whole: no allow_truncated
    assert isinstance(records[0].message, Opened) and isinstance(records[1].message, Description)
    frames = [r.message for r in records[2:]]
    assert all(isinstance(f, LabeledFrame) for f in frames)
    assert [f.seq for f in frames if isinstance(f, LabeledFrame)] == [r.seq for r in got]
    rec = read_c3d(out)
    n = len(got[0].labels)
    assert rec.n_frames == N_FRAMES and rec.labels[:n] == got[0].labels
    pos = np.stack([r.positions for r in got]).astype(np.float64)
    seen = np.isfinite(pos).all(axis=2)
    np.testing.assert_array_equal(rec.positions[:, :n][seen], pos[seen])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.c3d", "take.c3d.stream"]

    code, _, stderr = await _cli("recover", str(spool), "--c3d")
    assert code == 2 and f"{out}: exists: not replaced (--force replaces it)" in stderr, stderr
    code, stdout, stderr = await _cli("recover", str(spool), "--c3d", "--force")
    assert code == 0, stderr
    assert "replaced (--force)" in stdout and read_c3d(out).n_frames == N_FRAMES
    code, _, stderr = await _cli("recover", str(tmp_path))
    assert code == 2 and "no file left by a killed writer" in stderr, stderr


def _left_behind(folder: Path, name: str, n: int) -> Path:
    """A writer's temporary file as a killed writer leaves it (copied while the writer held it,
    so it holds no lock), with an ``open`` and ``n`` frames."""
    first = np.zeros((2, 3), dtype=np.float32)
    w = StreamWriter(folder / name)
    w.write(Open("ing", 100.0, labels=("a:x", "a:y"), first_points=first), 1)
    for t in range(n):
        w.write(Frame("ing", t, first + t), 2 + t)
    w.flush()
    copy = folder / f".{name}.abcd1234.partial"
    shutil.copyfile(w.temp_path, copy)
    w.abort()
    return copy


def test_recover_bad_input_and_ingest_recordings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["recover", str(tmp_path / "nothing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    junk = tmp_path / ".junk.stream.abcd1234.partial"
    junk.write_bytes(b"definitely not a stream file")
    assert main(["recover", str(junk)]) == 2
    assert "not a mocaplabel stream file" in capsys.readouterr().err
    assert junk.exists()
    assert main(["recover", str(junk), str(junk), "-o", str(tmp_path / "x.stream")]) == 2
    assert "give one PATH" in capsys.readouterr().err
    junk.unlink()

    partial = _left_behind(tmp_path, "ing.stream", 3)
    assert main(["recover", str(partial), "--c3d"]) == 1  # the stream, yes; a C3D, no
    captured = capsys.readouterr()
    assert "recovered ingest recording of session 'ing', its open and 3 frames" in captured.out
    assert "a C3D needs labeled frames" in captured.err
    assert len(read_stream(tmp_path / "ing.stream")) == 4 and not (tmp_path / "ing.c3d").exists()

    again = _left_behind(tmp_path, "ing.stream", 5)  # its name is taken now
    assert main(["recover", str(again)]) == 2
    assert "ing.stream: exists: not replaced" in capsys.readouterr().err
    assert len(read_stream(tmp_path / "ing.stream")) == 4 and again.exists()
    assert main(["recover", str(again), "-o", str(tmp_path / "other.stream")]) == 0
    assert "other.stream: recovered" in capsys.readouterr().out
    assert len(read_stream(tmp_path / "other.stream")) == 6 and not again.exists()
    assert os.listdir(tmp_path) and not list(tmp_path.glob(".*.partial"))
