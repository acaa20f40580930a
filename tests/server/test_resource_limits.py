"""Slots are given back and requests budgeted (issue 26, resource exhaustion), through a real
server on loopback: idle connections closed, a subscriber that never reads dropped, an
abandoned session closed, per-client limits, realtime admission by the cores, a flood of
malformed requests closing its connection, a connection read no faster than its budget."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from mocaplabel.errors import ConfigError
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Describe,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Open,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
)
from mocaplabel.server.admission import Admission, usable_cores
from mocaplabel.server.app import Server
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.session import Session
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    TIMEOUT,
    Client,
    client,
    frame_msg,
    make_config,
    open_msg,
    running,
    until,
)


async def closed_code(c: Client) -> int | None:
    """Read (and drop) what comes until the server closes the connection; its close code."""
    with contextlib.suppress(ConnectionClosed):
        while True:
            await asyncio.wait_for(c.ws.recv(), TIMEOUT)
    return c.ws.close_code


async def refused(server: Server) -> Error:
    """A new connection that the server refuses: its one error, then close code 1013."""
    async with client(server) as c:
        error = await c.expect(Error)
        assert await closed_code(c) == 1013
    assert error.code == ErrorCode.OVERLOADED
    return error


async def test_idle_connections_are_closed_and_new_clients_admitted(scene: Scene) -> None:
    """Connections without a request, subscription or session are closed after idle_timeout
    (code 1000), so a client refused while they held every slot gets in; the connection that
    opened a session stays, however long it is quiet."""
    config = make_config(max_connections=3, idle_timeout=0.3)
    async with running(config) as server, client(server) as owner:
        await owner.send(open_msg(scene, "kept"))
        await owner.expect(Opened)
        async with client(server) as a, client(server) as b:
            assert "too many connections" in (await refused(server)).message
            assert await closed_code(a) == 1000 and await closed_code(b) == 1000
            assert a.ws.close_reason is not None and "idle" in a.ws.close_reason
        assert owner.ws.state is State.OPEN  # quiet longer than they were, but it owns a session
        async with client(server) as late:
            await late.send(GetStats())
            assert isinstance(await late.recv(), Stats)
        assert server.stats()["ws_idle_closed"] == 2


def _mirrored(scene: Scene, t: int) -> np.ndarray:
    """Frame ``t`` of the scene played forth and back (a continuous motion, as long as asked)."""
    n = scene.n_frames - 1
    i = t % (2 * n)
    return scene.frame(i if i <= n else 2 * n - i).astype(np.float32)


@contextlib.asynccontextmanager
async def never_reading(server: Server) -> AsyncIterator[Client]:
    """A client that reads nothing: a small receive buffer, its library's queue one frame."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.ws_port))
    ws = await connect(f"ws://127.0.0.1:{server.ws_port}", sock=sock, max_queue=1, max_size=None)
    try:
        yield Client(ws, json=True)
    finally:  # it would not see its close answered: it does not read
        ws.transport.abort()


async def test_a_subscriber_that_never_reads_is_dropped_and_the_others_keep_receiving(
    scene: Scene,
) -> None:
    """A subscriber that stops reading is dropped after send_timeout, its slot freed (a new
    subscriber gets in under max_subscribers); the other subscriber receives every frame."""
    config = make_config(send_timeout=0.5, max_subscribers=2)
    name = "watched"
    async with running(config) as server, client(server) as feed, never_reading(server) as stuck:
        await feed.send(open_msg(scene, name, labeler="closest-point"))  # fast: frames pile up
        await feed.expect(Opened)
        await feed.send(Subscribe(name))
        await feed.expect(Subscribed)
        await stuck.send(Subscribe(name, format="json"))
        await until(lambda: len(server.sessions[name].subscribers) == 2, "it subscribed")
        t = 0
        while server.counters["ws_stalled_dropped"] == 0:
            assert t < 50_000, "the subscriber that never reads was never dropped"
            batch = range(t + 1, t + 33)
            for seq in batch:
                await feed.send(Frame(name, seq, _mirrored(scene, seq)))
            for seq in batch:  # lossless, in order: nothing lost for the one that reads
                assert (await feed.expect(LabeledFrame)).seq == seq
            t = batch[-1]
        assert server.stats(name)["subscribers"] == 1
        async with client(server) as newcomer:  # its slot is free
            await newcomer.send(Subscribe(name))
            await newcomer.expect(Subscribed)
        await feed.send(Frame(name, t + 1, _mirrored(scene, t + 1)))
        assert (await feed.expect(LabeledFrame)).seq == t + 1


def _gone(pid: int | None) -> bool:
    return pid is None or not Path(f"/proc/{pid}").exists()


async def test_an_abandoned_session_is_closed_and_its_worker_stopped(scene: Scene) -> None:
    """A session whose opener left, with no subscriber and no frame for abandoned_timeout,
    is closed and its worker stopped; one with a subscriber is kept until that one leaves;
    a request naming the closed one is told it was abandoned."""
    config = make_config(abandoned_timeout=0.3)
    async with running(config) as server, client(server) as watcher:
        async with client(server) as opener:
            await opener.send(open_msg(scene, "watched"))
            await opener.expect(Opened)
        await watcher.send(Subscribe("watched"))
        await watcher.expect(Subscribed)
        async with client(server) as opener:
            await opener.send(open_msg(scene, "left"))
            await opener.expect(Opened)
            for t in range(1, 6):
                await opener.send(frame_msg(scene, "left", t))
        pid = server.sessions["left"].worker_pid
        await until(lambda: "left" not in server.sessions, "the abandoned session is closed")
        assert "watched" in server.sessions  # abandoned longer, but watched
        await until(lambda: _gone(pid), "its worker is gone")
        assert server.stats()["frames_labeled"] == 5  # what it had accepted was labeled
        await watcher.send(Describe("left"))
        error = await watcher.expect(Error)
        assert error.code == ErrorCode.UNKNOWN_SESSION and "abandoned" in error.message
        await watcher.send(Unsubscribe("watched"))
        await until(lambda: "watched" not in server.sessions, "the unwatched one is closed")
        assert server.stats()["sessions_abandoned"] == 2


async def test_connections_and_sessions_are_limited_per_client(scene: Scene) -> None:
    """One client (here every local process: 127.0.0.1) gets max_connections_per_client
    connections and max_sessions_per_client sessions; beyond, OVERLOADED saying why."""
    config = make_config(max_connections_per_client=2, max_sessions_per_client=1)
    async with running(config) as server, client(server) as a, client(server) as b:
        error = await refused(server)
        assert "per client" in error.message and "127.0.0.1" in error.message
        await a.send(open_msg(scene, "first"))
        await a.expect(Opened)
        await b.send(open_msg(scene, "second", id=4))
        error = await b.expect(Error)
        assert error.code == ErrorCode.OVERLOADED and error.id == 4
        assert "max_sessions_per_client" in error.message and "second" in error.message


async def test_a_realtime_session_the_cores_cannot_carry_is_refused(scene: Scene) -> None:
    """With realtime_cores for one session of the scene, a second realtime one is refused
    OVERLOADED with the estimate, the cores and the sessions running; lossless ones are not."""
    config = make_config(realtime_cores=0.5, realtime_subject_ms=1.5)  # 2 subjects at 120 Hz
    async with running(config) as server, client(server) as c:
        await c.send(open_msg(scene, "rt1", mode="realtime"))
        await c.expect(Opened)
        await c.send(open_msg(scene, "rt2", mode="realtime"))
        error = await c.expect(Error)
        assert error.code == ErrorCode.OVERLOADED and error.session == "rt2"
        for part in ("0.36 cores", "120 Hz", "3.00 ms", "0.50 cores", "'rt1' 0.36", "lossless"):
            assert part in error.message, (part, error.message)
        await c.send(open_msg(scene, "replay"))  # lossless: it takes what is left
        await c.expect(Opened)
        assert server.stats()["realtime_cores"] == 0.5


def test_the_default_admits_the_demo_on_two_cores_and_not_two_of_them() -> None:
    """On two cores (one offered to realtime labeling) the demo's session (five people at
    120 Hz) is admitted and a second one beside it is not."""
    assert [usable_cores(0, n) for n in (1, 2, 4)] == [0.5, 1.0, 3.0]
    assert usable_cores(2.5, 64) == 2.5
    admission = Admission(ServerConfig(), cores=2)
    demo = synthetic_scene(5, n_frames=240, seed=0)

    def session(name: str) -> Session:
        msg = Open(
            name, 120.0, labels=demo.labels, first_points=demo.first_frame().astype(np.float32)
        )
        made = Session(msg, queue_size=1, latency_window=1, publish=print, failed=print)
        admission.opened(made, "127.0.0.1")
        return made

    first = session("demo")
    assert admission.open_refusal(first.open_msg, "127.0.0.1", []) is None
    refusal = admission.open_refusal(session("again").open_msg, "127.0.0.1", [first])
    assert refusal is not None and "'demo'" in refusal and "2 cores" in refusal


async def test_a_flood_of_malformed_requests_closes_that_connection_only(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    """A client flooding malformed messages gets OVERLOADED and is closed (code 1008) once
    it has spent its budget of refused messages; a session fed meanwhile labels every frame;
    the log has a few lines about it, not one per message."""
    caplog.set_level(logging.INFO, "mocaplabel")
    config = make_config()
    async with running(config) as server, client(server) as healthy, client(server) as bad:
        await healthy.send(open_msg(scene, "healthy"))
        await healthy.expect(Opened)
        await healthy.send(Subscribe("healthy"))
        await healthy.expect(Subscribed)

        async def flood() -> int:
            sent = 0
            with contextlib.suppress(ConnectionClosed):
                for _ in range(20 * config.ws_refused_burst):
                    await bad.ws.send(b"\xc1 not msgpack")
                    sent += 1
            return sent

        async def feed() -> list[int]:
            seqs = []
            for t in range(1, 61):
                await healthy.send(frame_msg(scene, "healthy", t))
                seqs.append((await healthy.expect(LabeledFrame)).seq)
            return seqs

        sent, seqs = await asyncio.gather(flood(), feed())
        errors = []
        with contextlib.suppress(ConnectionClosed):
            while True:
                errors.append(await bad.expect(Error))
        assert bad.ws.close_code == 1008
        assert errors[-1].code == ErrorCode.OVERLOADED
        assert "too many refused requests" in errors[-1].message
        assert len(errors) <= config.ws_refused_burst + 2 < sent
        assert seqs == list(range(1, 61))
        assert server.stats()["ws_flood_closed"] == 1
    about_requests = [r for r in caplog.records if r.name == "mocaplabel.server.ws"]
    assert 1 <= len(about_requests) <= 3, [r.getMessage() for r in about_requests]


async def test_a_connection_over_its_request_rate_is_read_slower_and_loses_nothing(
    scene: Scene,
) -> None:
    """Beyond ws_request_rate the server reads a connection no faster (its requests wait),
    answers every one and closes nothing."""
    config = make_config(ws_request_rate=50.0, ws_request_burst=5)
    async with running(config) as server, client(server) as c:
        for i in range(20):
            await c.send(GetStats(id=i))
        ids = [(await c.expect(Stats)).id for _ in range(20)]
        assert ids == list(range(20))
        assert server.counters["ws_throttled"] > 0 and c.ws.state is State.OPEN


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("idle_timeout", -1.0),
        ("send_timeout", 1e9),
        ("handshake_timeout", 0.0),
        ("max_sessions_per_client", 0),
        ("ws_request_rate", 0.0),
        ("ws_refused_burst", 0),
        ("realtime_cores", -0.5),
        ("realtime_subject_ms", 0.0),
    ],
)
def test_limit_settings_are_validated(name: str, value: float) -> None:
    with pytest.raises(ConfigError, match=name):
        values: dict[str, Any] = {name: value}
        ServerConfig(**values)
