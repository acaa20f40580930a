"""A labeling worker process started ahead of need, for a session whose worker died.

A new process costs about a second and a half here (its imports); a session restarted into a
:class:`Standby` is labeling again in the time it takes to rebuild its state. The standby starts
:data:`STANDBY_DELAY_S` after it is wanted, at idle priority where it can return to normal
(:func:`~mocaplabel.server.worker.worker_main`), so its imports do not slow a session that is
starting.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import multiprocessing.connection
from typing import Any

from mocaplabel.server.children import START_METHOD, StandbyProcess, reap
from mocaplabel.server.worker import worker_main

log = logging.getLogger("mocaplabel.server.worker")

#: How long a standby worker may take to import what labeling needs.
STANDBY_START_TIMEOUT_S = 120.0
#: Standby workers that may fail to start before the server stops trying.
STANDBY_FAILURES = 3
#: Seconds a standby waits before it starts (after the server started, after a use): its
#: imports (a core for about a second) do not compete with a session that is starting.
STANDBY_DELAY_S = 5.0


def _standby_ready(conn: multiprocessing.connection.Connection, timeout_s: float) -> bool:
    """Wait (blocking) for a standby worker's ``("standby",)``."""
    try:
        return bool(conn.poll(timeout_s)) and conn.recv() == ("standby",)
    except (EOFError, OSError):
        return False


class Standby:
    """One labeling worker process started ahead of need, its imports done (about a second
    here), waiting for a session: a session that opens, or whose worker died, takes it
    (:meth:`take`) and is labeling in the time it takes to build (or rebuild) its labeler, not
    to start a process. Use from
    the event loop thread; :meth:`fill` starts one in the background."""

    def __init__(self) -> None:
        self._ctx: Any = multiprocessing.get_context(START_METHOD)
        self._ready: StandbyProcess | None = None
        self._task: asyncio.Task[None] | None = None
        self._failures = 0
        self._closed = False

    @property
    def pid(self) -> int | None:
        """The standby process ready now, if any."""
        return None if self._ready is None else self._ready[0].pid

    def fill(self) -> None:
        """Start a standby in the background (in :data:`STANDBY_DELAY_S`) unless one is ready
        or starting."""
        if self._closed or self._ready is not None or self._task is not None:
            return
        if self._failures >= STANDBY_FAILURES:
            return
        self._task = asyncio.get_running_loop().create_task(self._spawn())

    async def _spawn(self) -> None:
        try:
            await asyncio.sleep(STANDBY_DELAY_S)
        except asyncio.CancelledError:
            self._task = None
            raise
        loop = asyncio.get_running_loop()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=worker_main, args=(child, None), name="mocaplabel-worker-standby", daemon=True
        )
        try:
            await loop.run_in_executor(None, proc.start)
            child.close()
            ok = await loop.run_in_executor(None, _standby_ready, parent, STANDBY_START_TIMEOUT_S)
        except BaseException:
            _kill(proc, parent)
            raise
        finally:
            self._task = None
        if ok and not self._closed:
            self._ready = (proc, parent)
            return
        _kill(proc, parent)
        if not self._closed:
            self._failures += 1
            log.warning("a standby labeling worker did not start (%d failed)", self._failures)

    def take(self) -> StandbyProcess | None:
        """The standby ready now (the caller owns it), or None."""
        ready, self._ready = self._ready, None
        if ready is not None and not ready[0].is_alive():
            _kill(*ready)
            return None
        return ready

    async def close(self) -> None:
        """Stop the standby (and one starting)."""
        self._closed = True
        task = self._task
        if task is not None:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        ready, self._ready = self._ready, None
        if ready is not None:
            proc, conn = ready
            with contextlib.suppress(OSError, ValueError):
                conn.send(("stop",))
            await asyncio.get_running_loop().run_in_executor(None, reap, proc, 2.0)
            _kill(proc, conn)


def _kill(proc: Any, conn: multiprocessing.connection.Connection) -> None:
    """Close ``conn`` and kill ``proc`` if it still runs (a standby's end)."""
    with contextlib.suppress(OSError):
        conn.close()
    with contextlib.suppress(Exception):
        if proc.pid is not None and proc.exitcode is None:
            proc.kill()
            proc.join(2.0)
