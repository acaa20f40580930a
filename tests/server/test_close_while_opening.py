"""A ``close`` (or the server stopping) while a session's worker still starts: answered at once,
the ``open`` told why, no worker process left, no task failing unseen, the server serving on."""

from __future__ import annotations

import asyncio
import gc
import multiprocessing
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Error,
    LabeledFrame,
    Opened,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.app import Server
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, frame_msg, open_msg, running, until


@contextmanager
def loop_errors() -> Iterator[list[dict[str, Any]]]:
    """What reaches the event loop's exception handler inside the block ("Task exception was
    never retrieved" among others): collected, and checked by the caller."""
    loop = asyncio.get_running_loop()
    seen: list[dict[str, Any]] = []
    old = loop.get_exception_handler()
    loop.set_exception_handler(lambda _loop, context: seen.append(context))
    try:
        yield seen
    finally:
        gc.collect()  # a task failing unseen is reported when it is collected
        loop.set_exception_handler(old)


def children() -> set[int]:
    """This process's live child processes (the in-process server's workers), reaped."""
    return {p.pid for p in multiprocessing.active_children() if p.pid is not None}


def worker_pid(server: Server, name: str) -> int | None:
    session = server.sessions.get(name)
    return None if session is None else session._worker.pid


async def close_early(server: Server, scene: Scene, name: str, mode: str, when: Any) -> int | None:
    """Open ``name`` and close it ``when`` seconds later ("training": once its worker process
    runs and builds the labeler); check both replies; return the worker's pid if it had one."""
    async with client(server) as c:
        await c.send(open_msg(scene, name, mode, id=1))
        await c.send(frame_msg(scene, name, 1))  # waits for the open, then is discarded
        pid = None
        if when == "training":
            await until(lambda: worker_pid(server, name) is not None, f"{name}'s worker runs")
            pid = worker_pid(server, name)
            assert not server.sessions[name].answered.is_set()  # still starting
        elif when:
            await asyncio.sleep(when)
        await c.send(Close(name, id=2))
        refused = await c.expect(Error)  # the open's answer comes first
        assert (refused.code, refused.id, refused.session) == (ErrorCode.BAD_OPEN, 1, name)
        assert "closed while it started" in refused.message, refused
        closed = await c.expect(Closed)
        assert (closed.id, closed.session) == (2, name)
        assert "before it opened" in closed.reason, closed
        assert "1 frame that waited for it was discarded" in closed.reason, closed
        await c.send(Close(name, id=3))  # gone at once: the name is free
        again = await c.expect(Error)
        assert again.code == ErrorCode.UNKNOWN_SESSION and "before it opened" in again.message
    return pid


async def test_a_close_while_the_worker_starts_is_answered_at_once(
    tmp_path: Path, scene: Scene
) -> None:
    """Sessions closed 0, 5 and 20 ms after their open and while their worker builds its
    labeler (lossless, and realtime with an identification process beside the worker), all at
    once: each open is answered BAD_OPEN saying it was closed, each close `closed` at once, no
    worker or identification process is left, no task fails unseen; a session opened before
    labels on throughout, and a closed name opens again."""
    async with running() as server, client(server) as c:
        with loop_errors() as errors:
            await c.send(open_msg(scene, "steady"))
            await c.expect(Opened)
            await c.send(Subscribe("steady"))
            await c.expect(Subscribed)
            steady = children()
            plan = [
                ("l0", "lossless", 0.0),
                ("l5", "lossless", 0.005),
                ("l20", "lossless", 0.02),
                ("ltrain", "lossless", "training"),
                ("r5", "realtime", 0.005),
                ("rtrain", "realtime", "training"),
            ]
            feeding = asyncio.create_task(_feed(c, scene, "steady", range(1, 31)))
            pids = await asyncio.gather(
                *(close_early(server, scene, name, mode, when) for name, mode, when in plan)
            )
            await feeding
            got = [await c.expect(LabeledFrame) for _ in range(30)]
            assert [f.seq for f in got] == list(range(1, 31))  # the other session saw nothing
            await until(lambda: children() <= steady, "the closed sessions' processes are gone")
            for pid in pids:
                if pid is not None:
                    assert not Path(f"/proc/{pid}").exists(), pid
            assert set(server.sessions) == {"steady"} and server.stats()["sessions_failed"] == 0
            async with client(server) as again:  # the name is free: it opens and labels
                await again.send(open_msg(scene, "l0", id=7))
                assert (await again.expect(Opened)).id == 7
                await again.send(Close("l0", id=8))
                assert (await again.expect(Closed)).id == 8
            await until(lambda: not server._tasks, "the server's tasks are done")
        assert not errors, errors


async def _feed(c: Any, scene: Scene, name: str, seqs: range) -> None:
    for t in seqs:
        await c.send(frame_msg(scene, name, t))
        await asyncio.sleep(0.01)


async def test_a_server_stopping_while_workers_start_leaves_no_process(scene: Scene) -> None:
    """The server stops right after two opens (one of them while its worker builds the
    labeler): each open is told the server is shutting down, no process is left, nothing fails
    unseen."""
    with loop_errors() as errors:
        before = children()
        async with running() as server, client(server) as c:
            await c.send(open_msg(scene, "now", id=1))
            await c.send(open_msg(scene, "later", id=2))
            await until(lambda: worker_pid(server, "later") is not None, "a worker runs")
            stopping = asyncio.create_task(server.stop())
            answers = [await c.expect(Error) for _ in range(2)]
            assert sorted(a.id for a in answers if a.id is not None) == [1, 2]
            assert all(a.code == ErrorCode.NOT_ALLOWED for a in answers), answers
            assert all("shutting down" in a.message for a in answers), answers
            await stopping
        await until(lambda: children() <= before, "the workers are gone")
    assert not errors, errors
