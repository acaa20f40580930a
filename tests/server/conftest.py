"""Shared pieces of the server tests: a small synthetic scene, a real server on ephemeral
loopback ports, a WebSocket client speaking the protocol, and the offline reference run."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import re
import signal
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect

from mocaplabel.core.tracks import UnlabeledTracker
from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import Frame, LabeledFrame, Message, Open
from mocaplabel.server.app import Server
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.labelers import WorkerSpec, build_labeler
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene

#: Frames the online labeler trains on in these tests (keeps the scenes short).
TRAIN = 12
TIMEOUT = 60.0


@functools.cache
def small_scene(n_subjects: int = 2) -> Scene:
    return synthetic_scene(n_subjects, n_frames=240, seed=3)


def open_msg(scene: Scene, name: str, mode: str = "lossless", **kw: Any) -> Open:
    kw.setdefault("train_frames", TRAIN)
    return Open(
        name,
        scene.rate,
        mode=mode,  # type: ignore[arg-type]
        labels=scene.labels,
        first_points=scene.first_frame().astype(np.float32),
        **kw,
    )


def frame_msg(scene: Scene, name: str, t: int) -> Frame:
    return Frame(name, t, scene.frame(t).astype(np.float32), source_frame=t, source_time_us=t)


def make_config(**kw: Any) -> ServerConfig:
    values: dict[str, Any] = {"udp_port": 0, "ws_port": 0, "stats_interval": 0.0}
    values.setdefault("standby_worker", False)  # a process each test would start for nothing
    # Tests open small realtime sessions side by side on a machine other tests keep busy: the
    # cores' measure would refuse some. Admission has its own tests (test_resource_limits).
    values.setdefault("realtime_cores", 1000.0)
    values.update(kw)
    return ServerConfig(**values)


@contextlib.asynccontextmanager
async def running(config: ServerConfig | None = None) -> AsyncIterator[Server]:
    server = Server(config or make_config())
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


class Client:
    """A WebSocket client sending protocol messages (msgpack, or JSON with ``json=True``)."""

    def __init__(self, ws: ClientConnection, json: bool = False) -> None:
        self.ws = ws
        self.json = json

    async def send(self, msg: Message) -> None:
        await self.ws.send(codec.encode_json(msg) if self.json else codec.encode(msg))

    async def recv(self, timeout: float = TIMEOUT) -> Message:
        data = await asyncio.wait_for(self.ws.recv(), timeout)
        return codec.decode_json(data) if isinstance(data, str) else codec.decode(data)

    async def expect(self, kind: type, timeout: float = TIMEOUT) -> Any:
        """The next message, which must be a ``kind`` (labeled frames in between are an error)."""
        msg = await self.recv(timeout)
        assert isinstance(msg, kind), f"expected {kind.__name__}, got {msg!r}"
        return msg


@contextlib.asynccontextmanager
async def client(server: Server, json: bool = False, **kw: Any) -> AsyncIterator[Client]:
    async with connect(f"ws://127.0.0.1:{server.ws_port}", max_size=None, **kw) as ws:
        yield Client(ws, json)


async def start_serve(
    *args: str,
    stderr: int = asyncio.subprocess.DEVNULL,
    preexec_fn: Callable[[], None] | None = None,
) -> tuple[asyncio.subprocess.Process, str]:
    """``mocaplabel serve ARGS`` (any free ports, no standby worker) in a process group of its
    own, so its workers die with it; returns the process and its WebSocket URL.
    ``preexec_fn`` runs in the child before it starts (e.g. resource limits)."""
    env = dict(os.environ, MOCAPLABEL_UDP_PORT="0", MOCAPLABEL_STANDBY_WORKER="false")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", "serve", "--ws-port", "0", *args,
        stdout=asyncio.subprocess.PIPE, stderr=stderr, env=env, start_new_session=True,
        preexec_fn=preexec_fn,
    )  # fmt: skip
    assert proc.stdout is not None
    line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode()
    found = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
    assert found, line
    return proc, f"ws://127.0.0.1:{found.group(1)}"


@contextlib.contextmanager
def paused(server: Server, name: str) -> Iterator[None]:
    """The session's labeling worker stopped (SIGSTOP) inside the block: frames pile up."""
    pid = server.sessions[name]._worker.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(pid, signal.SIGCONT)


async def until(condition: Callable[[], bool], what: str) -> None:
    """Wait (bounded) until ``condition()`` is true."""
    for _ in range(int(TIMEOUT / 0.01)):
        if condition():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting until {what}")


def offline(scene: Scene, frames: range, msg: Open) -> list[tuple[np.ndarray, ...]]:
    """What the core gives in-process on the same frames: per frame, (point_index of all
    markers, positions float32, unlabeled ids)."""
    assert msg.first_points is not None
    labeler = build_labeler(
        WorkerSpec(
            msg.session,
            msg.labeler,
            msg.labels,
            msg.first_points,
            msg.rate,
            msg.units,
            msg.train_frames,
        )
    )
    tracker = UnlabeledTracker()
    out: list[tuple[np.ndarray, ...]] = []
    for t in frames:
        pts = scene.frame(t).astype(np.float32).astype(np.float64)
        result = labeler.label(pts)
        ids = tracker.update(pts[result.unlabeled])
        out.append((result.point_index.astype(np.int32), result.positions.astype(np.float32), ids))
    return out


def flatten(frame: LabeledFrame) -> tuple[np.ndarray, np.ndarray]:
    """All markers' point_index and positions of a labeled frame, in label order."""
    return (
        np.concatenate([s.point_index for s in frame.subjects]),
        np.concatenate([s.positions for s in frame.subjects]),
    )


def assert_matches_offline(frame: LabeledFrame, ref: tuple[np.ndarray, ...]) -> None:
    index, positions = flatten(frame)
    np.testing.assert_array_equal(index, ref[0])
    np.testing.assert_array_equal(positions, ref[1])
    np.testing.assert_array_equal(frame.unlabeled_ids, ref[2])


@pytest.fixture
def scene() -> Scene:
    return small_scene()
