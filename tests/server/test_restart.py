"""A labeling worker (or identification process) killed for real, with SIGKILL, on a real server
on loopback: the session goes on from its last snapshot, no lossless frame is lost, who asked
is told with a ``restarted`` event, other sessions see nothing, and restarts are bounded."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.client import AsyncClient, LabeledResult
from mocaplabel.errors import ServerError
from mocaplabel.eval.run import models_from_truth
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import Open
from mocaplabel.server.app import Server
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    TIMEOUT,
    TRAIN,
    make_config,
    offline,
    open_msg,
    paused,
    running,
    until,
)

#: Frames between snapshots here: the kill comes some frames after the last one.
INTERVAL = 10


def url(server: Server) -> str:
    return f"ws://127.0.0.1:{server.ws_port}"


def kill(pid: int | None) -> None:
    assert pid is not None
    os.kill(pid, signal.SIGKILL)


async def restarted(server: Server, name: str, times: int) -> None:
    """Wait until session ``name`` has restarted its worker ``times`` times and runs again."""
    session = server.sessions[name]
    await until(
        lambda: session.worker_restarts >= times and not session.restarting,
        f"{name} restarted {times} times",
    )


def assert_as_offline(got: list[LabeledResult], ref: list[tuple[np.ndarray, ...]]) -> None:
    for frame, (index, positions, ids) in zip(got, ref, strict=True):
        np.testing.assert_array_equal(
            np.concatenate([s.point_index for s in frame.subjects]), index
        )
        np.testing.assert_array_equal(
            np.concatenate([s.positions for s in frame.subjects]), positions
        )
        np.testing.assert_array_equal(frame.unlabeled_ids, ids)


async def test_a_killed_lossless_worker_is_restarted_and_every_frame_is_labeled(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Frames sent over UDP pile up while the worker is stopped; it is killed. A new worker
    (the standby) takes over from the snapshot and the frames since; every frame's labeled
    frame arrives, as an uninterrupted run labels it; the subscriber and the UDP sender that
    opened the session get one ``restarted`` naming the frames that waited; the session
    beside it sees nothing; the stats count the restart."""
    monkeypatch.setattr("mocaplabel.server.standby.STANDBY_DELAY_S", 0.0)  # not 5 s later
    n_before, n_queued = 3 * INTERVAL + 7, 40
    total = n_before + n_queued
    config = make_config(standby_worker=True, snapshot_interval=INTERVAL)
    async with running(config) as server:
        sender = await AsyncClient.connect(url(server), udp=("127.0.0.1", server.udp_port))
        watcher = await AsyncClient.connect(url(server))
        other = await AsyncClient.connect(url(server))
        try:
            msg = open_msg(scene, "take")
            await sender.open("take", rate=scene.rate, labels=scene.labels,
                              first_points=scene.first_frame(), mode="lossless",
                              train_frames=TRAIN)  # fmt: skip
            await other.open("beside", rate=scene.rate, labels=scene.labels,
                             first_points=scene.first_frame(), mode="lossless",
                             train_frames=TRAIN)  # fmt: skip
            sub = await watcher.subscribe("take")
            beside = await other.subscribe("beside")
            beside_pid = server.sessions["beside"].worker_pid
            got: list[LabeledResult] = []
            for t in range(1, n_before + 1):
                await sender.send(scene.frame(t), seq=t, session="take")
                got.append(await sub.next(TIMEOUT))  # one at a time: UDP drops nothing
            standby = server._standby
            assert standby is not None
            await until(lambda: standby.pid is not None, "the standby worker is ready")
            spare = standby.pid
            session = server.sessions["take"]
            with paused(server, "take"):
                for t in range(n_before + 1, total + 1):
                    await sender.send(scene.frame(t), seq=t, session="take")
                # one frame is in the (stopped) worker, the others wait in the queue
                await until(lambda: session.queued == n_queued - 1, "the frames are queued")
                kill(session.worker_pid)
            for t in range(1, 31):  # the other session labels on meanwhile
                await other.send(scene.frame(t), seq=t, session="beside")
            while len(got) < total:
                got.append(await sub.next(TIMEOUT))
            assert [f.seq for f in got] == list(range(1, total + 1))
            assert_as_offline(got, offline(scene, range(1, total + 1), msg))

            assert len(sub.restarts) == 1
            event = sub.restarts[0]
            assert (event.first_seq, event.last_seq) == (n_before + 1, total)
            assert (event.relabeled, event.lost, event.restarts) == (n_queued, 0, 1)
            assert event.replayed == n_before % INTERVAL  # the frames since the snapshot
            assert "killed by SIGKILL" in event.reason and "exit code None" not in event.reason
            await until(lambda: len(sender.restarts) == 1, "the opener is told")
            assert sender.restarts[0] == event
            assert session.worker_pid == spare  # the standby took over

            seen = [(await beside.next(TIMEOUT)).seq for _ in range(30)]
            assert seen == list(range(1, 31))
            assert beside.restarts == [] and not other.restarts
            assert server.sessions["beside"].worker_pid == beside_pid
            stats = await watcher.stats("take")
            assert stats["worker_restarts"] == 1 and stats["frames_relabeled"] == n_queued
            assert stats["frames_labeled"] == total and stats["frames_failed"] == 0
            assert (await watcher.stats("beside"))["worker_restarts"] == 0
            assert (await watcher.stats())["worker_restarts"] == 1
        finally:
            for c in (sender, watcher, other):
                await c.close()


async def test_a_session_opens_in_the_standby_worker(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The server starts a standby worker at once; the first session takes it (its imports and
    kernels loaded), and another is started for the next."""
    monkeypatch.setattr("mocaplabel.server.standby.STANDBY_DELAY_S", 0.0)
    async with running(make_config(standby_worker=True)) as server:
        standby = server._standby
        assert standby is not None
        await until(lambda: standby.pid is not None, "the standby worker is ready")
        spare = standby.pid
        client = await AsyncClient.connect(url(server))
        try:
            await client.open("quick", rate=scene.rate, labels=scene.labels,
                              first_points=scene.first_frame(), train_frames=TRAIN)  # fmt: skip
            assert server.sessions["quick"].worker_pid == spare
            await until(lambda: standby.pid not in (None, spare), "another standby is ready")
            await client.send(scene.frame(1), seq=1)
            assert (await client.stats("quick"))["frames_in"] == 1
        finally:
            await client.close()


async def test_a_killed_realtime_worker_resumes_with_the_newest_frame(scene: Scene) -> None:
    """Realtime: frames sent while the worker is stopped replace each other; after the kill the
    new worker labels the newest, and every frame is labeled or counted as skipped."""
    async with running(make_config(snapshot_interval=INTERVAL)) as server:
        client = await AsyncClient.connect(url(server))
        try:
            await client.open("live", rate=scene.rate, labels=scene.labels,
                              first_points=scene.first_frame(), train_frames=TRAIN)  # fmt: skip
            sub = await client.subscribe("live")
            for t in range(1, 41):
                await client.send(scene.frame(t), seq=t)
                assert (await sub.next(TIMEOUT)).seq == t
            session = server.sessions["live"]
            with paused(server, "live"):
                for t in range(41, 61):
                    await client.send(scene.frame(t), seq=t)
                await until(lambda: session.stats()["frames_in"] == 60, "the frames arrived")
                kill(session.worker_pid)
            after = await sub.next(TIMEOUT)
            assert after.seq == 60  # the newest frame wins
            event = sub.restarts[0]
            assert (event.first_seq, event.last_seq) == (41, 60)  # in the worker, and waiting
            assert (event.relabeled, event.lost) == (1, 1)
            assert after.skipped == 19  # 42..59 replaced each other, and 41 was given up
            await client.send(scene.frame(61), seq=61)
            assert (await sub.next(TIMEOUT)).seq == 61
            stats = await client.stats("live")
            assert stats["frames_labeled"] + stats["frames_skipped"] == stats["frames_in"] == 61
            assert stats["worker_restarts"] == 1
        finally:
            await client.close()


async def test_a_killed_online_v2_worker_resumes_from_its_snapshot(scene: Scene) -> None:
    """The new labeler, identifying in a process of its own, is snapshotted (its identifier
    left behind) and a new worker resumes from the snapshot, not from the session's start."""
    config = make_config(snapshot_interval=INTERVAL, background_identify=True)
    async with running(config) as server:
        client = await AsyncClient.connect(url(server))
        try:
            await client.open("v2", rate=scene.rate, labels=scene.labels,
                              first_points=scene.first_frame(), train_frames=TRAIN,
                              labeler="online-v2")  # fmt: skip
            sub = await client.subscribe("v2")
            for t in range(1, 3 * INTERVAL + 4):
                await client.send(scene.frame(t), seq=t)
                assert (await sub.next(TIMEOUT)).seq == t
            session = server.sessions["v2"]
            stats = await client.stats("v2")
            assert stats["snapshot_bytes"] > 0 and stats["identify_pid"] > 0
            kill(session.worker_pid)
            await client.send(scene.frame(3 * INTERVAL + 4), seq=3 * INTERVAL + 4)
            assert (await sub.next(TIMEOUT)).seq == 3 * INTERVAL + 4
            event = sub.restarts[0]
            assert event.replayed == 3  # the frames since the last snapshot, not all of them
        finally:
            await client.close()


async def test_a_worker_that_dies_again_and_again_fails_its_session(scene: Scene) -> None:
    """At most ``worker_restarts`` restarts within the window: the next death fails the
    session, and its subscribers and its opener are told why and which frames are lost."""
    async with running(make_config(worker_restarts=2, worker_restart_window=600.0)) as server:
        owner = await AsyncClient.connect(url(server))
        watcher = await AsyncClient.connect(url(server))
        try:
            await owner.open("doomed", rate=scene.rate, labels=scene.labels,
                             first_points=scene.first_frame(), mode="lossless",
                             train_frames=TRAIN)  # fmt: skip
            sub = await watcher.subscribe("doomed")
            for deaths in (1, 2):
                kill(server.sessions["doomed"].worker_pid)
                await restarted(server, "doomed", deaths)
                await owner.send(scene.frame(deaths), seq=deaths)
                assert (await sub.next(TIMEOUT)).seq == deaths
            assert [e.restarts for e in sub.restarts] == [1, 2]
            session = server.sessions["doomed"]
            with paused(server, "doomed"):
                for t in range(3, 8):
                    await owner.send(scene.frame(t), seq=t)
                await until(lambda: session.queued == 4, "the frames are queued")
                kill(session.worker_pid)
            with pytest.raises(ServerError) as failed:
                await sub.next(TIMEOUT)
            message = failed.value.message
            assert failed.value.code == ErrorCode.INTERNAL
            assert "killed by SIGKILL" in message
            assert "restarted 2 times within 600 s already" in message
            assert "5 accepted frames were not labeled (seq 3..7)" in message
            await until(lambda: "doomed" not in server.sessions, "the session is gone")
            with pytest.raises(ServerError, match="restarted 2 times"):  # the opener is told
                for _ in range(int(TIMEOUT / 0.05)):
                    await owner.send(scene.frame(8), seq=8)
                    await asyncio.sleep(0.05)
            stats = await watcher.stats()
            assert stats["sessions_failed"] == 1 and stats["worker_restarts"] == 2
        finally:
            await owner.close()
            await watcher.close()


async def test_a_close_during_a_restart_gets_every_frame_first(scene: Scene) -> None:
    """``close`` sent while the new worker starts waits for it: every frame accepted is labeled
    and published, then ``closed`` answers."""
    async with running() as server:
        client = await AsyncClient.connect(url(server))
        try:
            await client.open("last", rate=scene.rate, labels=scene.labels,
                              first_points=scene.first_frame(), mode="lossless",
                              train_frames=TRAIN)  # fmt: skip
            sub = await client.subscribe("last")
            session = server.sessions["last"]
            with paused(server, "last"):
                for t in range(1, 11):
                    await client.send(scene.frame(t), seq=t)
                await until(lambda: session.queued == 9, "the frames are queued")
                kill(session.worker_pid)
            await until(lambda: session.restarting, "the restart begins")
            closed = await client.close_session("last")
            assert "not labeled" not in closed.reason
            assert [f.seq for f in sub.drain()] == list(range(1, 11))
            assert sub.restarts[0].relabeled == 10
        finally:
            await client.close()


@pytest.fixture(scope="module")
def three() -> Scene:
    return synthetic_scene(3, n_frames=240, seed=5)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to see processes")
async def test_a_killed_identification_process_is_replaced(three: Scene) -> None:
    """The identification process beside a realtime worker, killed, is replaced and the
    labeler identifies in the new one (``identify_in_process``); no frame is lost meanwhile,
    the worker is not restarted, the stats count it."""
    texts = tuple(json.dumps(m.to_dict()) for m in models_from_truth(three))
    async with running() as server:
        client = await AsyncClient.connect(url(server))
        try:
            await client.open_message(Open("rt", three.rate, models=texts, events=True))
            sub = await client.subscribe("rt")
            session = server.sessions["rt"]
            worker, first = session.worker_pid, session.identify_pid
            assert first is not None and session.identify_in_process
            t = 0

            async def label_until(condition: object, what: str) -> None:
                nonlocal t
                for _ in range(int(TIMEOUT * three.rate)):
                    if callable(condition) and condition():
                        return
                    t = t % (three.n_frames - 1) + 1
                    await client.send(three.frame(t))
                    await sub.next(TIMEOUT)  # one in flight: nothing is skipped
                    await asyncio.sleep(1.0 / three.rate)
                raise AssertionError(f"timed out waiting until {what}")

            await label_until(lambda: t >= 30, "30 frames")
            kill(first)
            await label_until(
                lambda: session.identify_restarts == 1 and session.identify_in_process,
                "the labeler identifies in the new process",
            )
            assert session.identify_pid not in (None, first)
            assert session.worker_pid == worker and session.worker_restarts == 0
            stats = await client.stats("rt")
            assert stats["identify_restarts"] == 1 and stats["identify_in_process"] == 1
            assert stats["frames_labeled"] == stats["frames_in"]
            assert sub.restarts == []
        finally:
            await client.close()
