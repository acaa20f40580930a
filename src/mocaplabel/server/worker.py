"""One labeling worker process per session, so the event loop never waits on labeling.

The worker is started with the ``spawn`` method (explicitly: no inherited sockets, loops or
threads) and talks to the server over a :func:`multiprocessing.Pipe` of small tuples:

server → worker: ``("frame", token, points_f32 (N, 3) in session units, elapsed)``,
``("reset",)``, ``("identifier", handles)`` (the end of a new identification process, when the
one before died), ``("stop",)``; to a standby, ``("adopt", spec, identify, restore)`` first.

worker → server: ``("ready", labels, replayed)`` or ``("start_failed", message)`` once at
start (a standby says ``("standby",)`` before); ``("result", token, positions_f32 (M, 3),
flags_u8 (M,), point_index_i32 (M,), confidence_f32 (M,), unlabeled_index_i32 (U,),
unlabeled_ids_i32 (U,), label_ms)`` or ``("frame_failed", token, message)`` per frame;
``("reset_done",)`` or ``("reset_failed", message)``; every ``snapshot_interval`` frames, after
the frame's reply, ``("snapshot", token, pickled (labeler, tracker), ms)`` or once
``("snapshot_failed", message)``; ``("identify", in_use)`` when the labeler starts or stops
identifying in its identification process.

A worker that dies is replaced from the last snapshot and the frames since (:class:`Restore`,
:mod:`mocaplabel.server.session`), in a :class:`~mocaplabel.server.standby.Standby` process
when one is ready; the identification process beside it is replaced when it dies, and the
worker given its end.

:class:`WorkerHandle` is the server side: :meth:`WorkerHandle.start` spawns the process and
waits (without blocking the loop) for ``ready``; replies arrive through ``loop.add_reader`` on the
pipe and are handed to the ``on_message`` callback; a worker that dies is reported once through
``on_exit``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import MocapLabelError
from mocaplabel.protocol.messages import FLAG_MEASURED, FLAG_RECOVERED
from mocaplabel.server.children import (
    START_METHOD,
    RestartBudget,
    StandbyProcess,
    WorkerError,
    describe_exit,
    reap,
)
from mocaplabel.server.labelers import (
    UNIT_SCALE,
    Deferred,
    WorkerSpec,
    build_labeler,
    online_of,
    warm_up_once,
)

log = logging.getLogger("mocaplabel.server.worker")

#: How long a labeling worker waits for its identification process to start.
IDENTIFY_START_TIMEOUT_S = 60.0


def result_problem(
    point_index: npt.NDArray[np.intp],
    unlabeled: npt.NDArray[np.intp],
    flags: npt.NDArray[np.uint8],
    n_points: int,
) -> str | None:
    """What in a labeler's result breaks the promises of a ``labeled_frame``, or None.

    docs/protocol.md §3 promises: every input point is in exactly one place, the
    ``point_index`` of one marker or ``unlabeled_index``; a marker has a point exactly when it
    is measured, so a recovered (model-filled) marker has ``point_index`` -1.
    """
    taken = point_index[point_index >= 0]
    if np.any(point_index < -1) or np.any(taken >= n_points):
        return "a point_index is outside [-1, number of points)"
    if unlabeled.size and (unlabeled.min() < 0 or unlabeled.max() >= n_points):
        return "an unlabeled index is outside the frame's points"
    count = np.bincount(np.concatenate([taken, unlabeled]), minlength=n_points)
    if count.size != n_points or np.any(count != 1):
        return "not every input point is labeled once or unlabeled once"
    measured = (flags & FLAG_MEASURED) != 0
    if np.any(measured != (point_index >= 0)):
        return "a marker has a point_index but is not measured, or is measured without one"
    if np.any(measured & ((flags & FLAG_RECOVERED) != 0)):
        return "a marker is both measured and recovered"
    return None


@dataclass(frozen=True, eq=False)
class Restore:
    """Where a restarted worker's labeler starts (picklable): ``snapshot``, the pickled
    ``(labeler, unlabeled tracker)`` the previous worker sent (None: built from the spec, as at
    open), then ``replay``, the frames that worker labeled since, in order, each
    ``(points_f32 (N, 3) in session units, elapsed)``: labeled again to rebuild the state, not
    replied."""

    snapshot: bytes | None
    replay: tuple[tuple[npt.NDArray[np.float32], int], ...] = ()


def _lower_priority_while_idle() -> bool:
    """Run this process at idle priority (Linux ``SCHED_IDLE``) if it may return to normal
    later (:func:`_normal_priority`: root, or an ``RLIMIT_NICE`` that allows nice 0), so a
    standby's imports take only a core nobody else wants. Returns whether it did."""
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_IDLE"):
        return False
    try:
        import resource

        restorable = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20
        if restorable:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return restorable
    except (OSError, ValueError, AttributeError):
        return False


def _normal_priority() -> None:
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


#: Modules a standby worker imports before it waits for its session (about a second here).
PRELOAD = (
    "scipy.optimize",
    "scipy.spatial",
    "mocaplabel.core.online",
    "mocaplabel.core.labeler",
    "mocaplabel.core.identify",
    "mocaplabel.core.model",
    "mocaplabel.core.tracks",
    "mocaplabel.server.identifier",
)


class StandbyGone(WorkerError):
    """The standby worker given to :meth:`WorkerHandle.start` had died: a new process can be
    started instead."""


def worker_main(
    conn: multiprocessing.connection.Connection,
    spec: WorkerSpec | None,
    identify: Any = None,
    restore: Restore | None = None,
) -> None:
    """Entry point of the worker process: start the labeler, then label frames until told to stop.

    ``identify``: the labeler's end of an identification process
    (:class:`~mocaplabel.server.identifier.IdentifierHandles`) the server started beside this
    one, with ``background_identify``. ``restore``: the state to start from, for a worker that
    replaces one that died. ``spec`` None makes a standby: it imports what labeling needs, says
    ``("standby",)`` and waits for ``("adopt", spec, identify, restore)``. Errors are replied,
    never raised: the process ends only on ``stop`` or when the pipe closes.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops its workers itself
    if spec is None:
        import importlib

        idle = _lower_priority_while_idle()
        for name in PRELOAD:
            importlib.import_module(name)
        warm_up_once()  # while it waits, at idle priority: an adopted standby labels at once
        try:
            conn.send(("standby",))
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] != "adopt":
            return
        if idle:
            _normal_priority()
        _, spec, identify, restore = msg
    assert spec is not None
    root = logging.getLogger("mocaplabel")
    if not root.handlers:  # a spawned process starts with no logging set up
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(f"%(name)s [{spec.session}]: %(message)s"))
        root.addHandler(handler)
        root.setLevel(spec.log_level)

    worker = _Worker(conn, spec)
    try:
        replayed = worker.start(identify, restore)
    except Exception as exc:  # anything the labeler raises is a bad Open for the client
        worker.close()
        conn.send(("start_failed", f"{type(exc).__name__}: {exc}"))
        conn.close()
        return
    try:
        conn.send(("ready", tuple(worker.labeler.labels), replayed))
        worker.serve()
    except (EOFError, OSError):  # BrokenPipeError included: the server closed the pipe
        return
    finally:
        worker.close()


# ------------------------------------------------------------------ the worker process ----------
class _Worker:
    """What lives in the worker process: the labeler, the tracker of unlabeled points, the
    identification process's end, and when the next snapshot of them is due."""

    def __init__(self, conn: multiprocessing.connection.Connection, spec: WorkerSpec) -> None:
        self.conn = conn
        self.spec = spec
        self.scale = UNIT_SCALE[spec.units]
        self.labeler: Any = None
        self.tracker: Any = None
        self.identifier: Any = None  # the identification process's end the labeler uses
        self.pending: Any = None  # a new one, given to the labeler once its process is ready
        self.pending_since = 0.0  # when it came (monotonic s)
        self.since_snapshot = 0  # frames labeled since the state the server holds
        self.snapshots = spec.snapshot_interval > 0
        self.skips_known: tuple[type[Any], ...] = ()

    def start(self, identify: Any, restore: Restore | None) -> int:
        """Build the labeler (from the spec, or from ``restore``) and its identifier; returns
        how many frames were replayed."""
        # imported before the first frame, which must not wait for them (about half a second)
        from mocaplabel.core.labeler import Labeler
        from mocaplabel.core.online import OnlineLabeler
        from mocaplabel.core.tracks import UnlabeledTracker

        self.skips_known = (OnlineLabeler, Labeler)  # labelers told how many frames passed
        # With an identification process, none runs inside label() until it is ready: not
        # while frames identified in the background are replayed, nor its tables built here.
        deferred = Deferred() if identify is not None else None
        if restore is not None and restore.snapshot is not None:
            self.labeler, self.tracker = pickle.loads(restore.snapshot)
            online = online_of(self.labeler)
            if deferred is not None and online is not None:
                online.use_identifier(deferred)
        else:
            self.labeler = build_labeler(self.spec, deferred)
            self.tracker = UnlabeledTracker()
        if isinstance(self.labeler, Labeler):
            warm_up_once(("online-v2",))
        elif online_of(self.labeler) is not None:
            warm_up_once(("online",))
        replay = () if restore is None else restore.replay
        for points, elapsed in replay:
            # a frame that failed the first time fails again, leaving the state as it did
            with contextlib.suppress(Exception):
                self._label(points, elapsed)
        self.since_snapshot = len(replay)
        if identify is not None:
            # Only a session started from models waits for the process (its first frames need
            # identification at once); from a labeled first frame the labeler needs none until
            # a subject is lost, so the session opens without waiting for the process's imports.
            self._attach(identify, wait=restore is None and bool(self.spec.models))
        return len(replay)

    def _attach(self, identify: Any, *, wait: bool) -> None:
        """Use the identification process whose end is ``identify``: at once when ``wait``
        (the first job is then not late), else once it says it is ready (a restart does not
        wait for its imports; the labeler identifies in this process meanwhile). A labeler
        that does not identify lets the process go: it stops when its end closes."""
        from mocaplabel.server.identifier import ProcessIdentifier

        identifier = ProcessIdentifier(identify)
        online = online_of(self.labeler)
        if online is None:
            identifier.close()
            return
        if self.pending is not None:
            self.pending.close()
        self.pending = identifier
        self.pending_since = time.monotonic()
        if not wait and not isinstance(online.identifier, Deferred):
            online.use_identifier(Deferred())  # not inside label() until it is ready
        if wait:
            try:
                identifier.wait_ready(IDENTIFY_START_TIMEOUT_S)
            except BaseException:
                self.pending = None
                identifier.close()
                raise
            self._adopt_identifier()

    def _adopt_identifier(self) -> None:
        """Give the labeler the pending identifier once its process is ready."""
        pending = self.pending
        if pending is None:
            return
        try:
            if not pending.ready_nowait():
                if time.monotonic() - self.pending_since < IDENTIFY_START_TIMEOUT_S:
                    return
                raise WorkerError(f"it did not start within {IDENTIFY_START_TIMEOUT_S:g} s")
        except MocapLabelError as exc:
            log.warning("%s: the new identification process is gone: %s", self.spec.session, exc)
            pending.close()
            self.pending = None
            online = online_of(self.labeler)
            if isinstance(online.identifier, Deferred):
                online.use_identifier(None)  # identify inside label() then
            return
        self.pending = None
        if self.identifier is not None:
            self.identifier.close()
        self.identifier = pending
        online_of(self.labeler).use_identifier(pending)
        log.info("%s: identifying in a process of its own", self.spec.session)
        self.conn.send(("identify", True))

    def _check_identifier(self) -> None:
        """Tell the server once the labeler stopped using its identifier (the process died:
        it identifies inside label() now)."""
        if self.identifier is None:
            return
        online = online_of(self.labeler)
        if online is not None and online.identifier is self.identifier:
            return
        self.identifier.close()
        self.identifier = None
        self.conn.send(("identify", False))

    def close(self) -> None:
        for identifier in (self.identifier, self.pending):
            if identifier is not None:
                identifier.close()
        self.identifier = self.pending = None

    def serve(self) -> None:
        """Label frames from the pipe until ``stop`` or the pipe closes."""
        conn = self.conn
        while True:
            msg = conn.recv()
            kind = msg[0]
            if kind == "stop":
                conn.close()
                return
            if kind == "reset":
                conn.send(self._reset())
                continue
            if kind == "identifier":
                self._attach(msg[1], wait=False)
                continue
            _, token, points, elapsed = msg
            self._adopt_identifier()
            try:
                reply = self._label(points, elapsed, token)
            except Exception as exc:  # a labeler bug must not kill the session
                reply = ("frame_failed", token, f"{type(exc).__name__}: {exc}")
            conn.send(reply)
            self._check_identifier()
            self.since_snapshot += 1
            if self.snapshots and self.since_snapshot >= self.spec.snapshot_interval:
                self._snapshot(token)

    def _reset(self) -> tuple[Any, ...]:
        from mocaplabel.core.tracks import UnlabeledTracker

        # the identifier in use (or the stand-in until a pending one is ready) goes on
        old = online_of(self.labeler)
        try:
            labeler = build_labeler(self.spec, None if old is None else old.identifier)
        except Exception as exc:
            return ("reset_failed", f"{type(exc).__name__}: {exc}")
        self.labeler = labeler
        self.tracker = UnlabeledTracker()
        self.since_snapshot = 0  # the server forgets its snapshot: it restarts from the spec
        return ("reset_done",)

    def _snapshot(self, token: int) -> None:
        """Send the server the state after frame ``token``: ``("snapshot", token, bytes,
        ms)``; a state that cannot be pickled is said once (``("snapshot_failed", message)``)
        and not tried again."""
        self.since_snapshot = 0
        start = time.perf_counter()
        try:
            blob = pickle.dumps((self.labeler, self.tracker), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            self.snapshots = False
            self.conn.send(("snapshot_failed", f"{type(exc).__name__}: {exc}"))
            return
        self.conn.send(("snapshot", token, blob, (time.perf_counter() - start) * 1e3))

    def _label(self, points: Any, elapsed: int, token: int = 0) -> tuple[Any, ...]:
        """Label one frame; the ``result`` reply (raises what the labeler raises, or
        :class:`MocapLabelError` for a result that breaks the protocol)."""
        labeler: Any = self.labeler
        scale = self.scale
        pts = np.asarray(points, dtype=np.float64) * scale
        start = time.perf_counter()
        if elapsed > 1 and isinstance(labeler, self.skips_known):
            result = labeler.label(pts, elapsed=elapsed)  # frames were skipped
        else:
            result = labeler.label(pts)
        label_ms = (time.perf_counter() - start) * 1e3
        unl = np.asarray(result.unlabeled, dtype=np.intp)
        flags = np.asarray(result.flags, dtype=np.uint8)
        point_index = np.asarray(result.point_index, dtype=np.intp)
        problem = result_problem(point_index, unl, flags, pts.shape[0])
        if problem is not None:
            raise MocapLabelError(f"the labeler's result breaks the protocol: {problem}")
        ids = self.tracker.update(pts[unl])
        return (
            "result",
            token,
            (np.asarray(result.positions) / scale).astype(np.float32),
            flags,
            point_index.astype(np.int32),
            np.clip(np.nan_to_num(result.confidence), 0.0, 1.0).astype(np.float32),
            unl.astype(np.int32),
            ids,
            label_ms,
        )


# ------------------------------------------------------------------ the server side -------------
class WorkerHandle:
    """The server's end of one worker process (use from the event loop thread only).

    ``identify_budget`` bounds the restarts of the identification process beside the worker
    (one that dies is replaced, and the worker given the new one's end; ``None``: never);
    ``on_identify_restart(reason)`` is told of each.
    """

    def __init__(
        self,
        spec: WorkerSpec,
        on_message: Callable[[tuple[Any, ...]], None],
        on_exit: Callable[[str], None],
        *,
        identify_budget: RestartBudget | None = None,
        on_identify_restart: Callable[[str], None] | None = None,
    ) -> None:
        self.spec = spec
        self._on_message = on_message
        self._on_exit = on_exit
        self._identify_budget = identify_budget
        self._on_identify_restart = on_identify_restart
        self._ctx: Any = multiprocessing.get_context(START_METHOD)
        self._conn: multiprocessing.connection.Connection | None = None
        self._process: Any = None
        self._ready: asyncio.Future[tuple[Any, ...]] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self._exited = False
        self._identify: Any = None  # the identification process beside it, if any
        self._watched: int | None = None  # the identification process's sentinel, watched
        self._reaping: asyncio.Task[None] | None = None  # learning how the process ended
        self._replacing: asyncio.Task[None] | None = None  # a new identification process
        #: frames the worker labeled again at start to rebuild its state (a restart)
        self.replayed = 0
        # Process starts run in a thread; stop() waits for them (a start cancelled half-way
        # still ends in the thread, and its process must be stopped too).
        self._spawning: asyncio.Future[Any] | None = None

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def identify_pid(self) -> int | None:
        """The identification process started beside the worker (``background_identify``)."""
        return None if self._identify is None else self._identify.pid

    @property
    def alive(self) -> bool:
        return self._conn is not None and not self._exited

    @property
    def exited(self) -> bool:
        """The worker stopped (or was stopped); False before and while it starts."""
        return self._exited

    async def start(
        self,
        timeout: float,
        *,
        restore: Restore | None = None,
        standby: StandbyProcess | None = None,
    ) -> tuple[str, ...]:
        """Start the worker and wait until its labeler started; returns the labeler's labels.

        ``restore``: the state it starts from (a restart; :attr:`replayed` then says how many
        frames it labeled again). ``standby``: a process started ahead
        (:class:`~mocaplabel.server.standby.Standby`) to use instead of starting one.
        :class:`WorkerError` with the worker's message if the labeler cannot start.
        """
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._ready = loop.create_future()
        handles = None
        if self.spec.background_identify:
            from mocaplabel.server.identifier import IdentifyProcess

            # started here: a daemonic worker may not start processes of its own
            self._spawning = loop.run_in_executor(None, IdentifyProcess)
            self._identify = await asyncio.shield(self._spawning)
            handles = self._identify.handles()
        if standby is not None:
            self._process, parent = standby
            self._conn = parent
            # a snapshot may be megabytes: sent off the loop (nothing else uses the pipe yet)
            self._spawning = loop.run_in_executor(
                None, parent.send, ("adopt", self.spec, handles, restore)
            )
        else:
            parent, child = self._ctx.Pipe(duplex=True)
            self._conn = parent
            self._process = self._ctx.Process(
                target=worker_main,
                args=(child, self.spec, handles, restore),
                name=f"mocaplabel-worker-{self.spec.session}",
                daemon=True,
            )
            self._spawning = loop.run_in_executor(None, self._process.start)
        try:
            await asyncio.shield(self._spawning)
        except (OSError, ValueError) as exc:  # the standby died meanwhile
            await self.stop(1.0)
            raise StandbyGone(f"the labeling worker could not be given its session: {exc}") from exc
        if standby is None:
            child.close()
        if self._identify is not None:
            self._identify.release()  # the worker has its end: its exit is the process's too
            self._watch_identify()
        loop.add_reader(parent.fileno(), self._readable)
        try:
            ready = await asyncio.wait_for(asyncio.shield(self._ready), timeout)
        except TimeoutError:
            await self.stop(1.0)
            raise WorkerError(f"the labeling worker did not start within {timeout:g} s") from None
        except WorkerError:
            await self.stop(1.0)
            raise
        labels, self.replayed = ready
        return tuple(labels)

    def send(self, msg: tuple[Any, ...]) -> None:
        """Send one message to the worker (at most one frame is ever in the pipe, so this
        does not wait). :class:`WorkerError` if the worker is gone."""
        if self._conn is None or self._exited:
            raise WorkerError("the labeling worker is not running")
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            self._lost()
            raise WorkerError("the labeling worker is not running") from exc

    def _readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            while conn.poll():
                msg = conn.recv()
                self._dispatch(msg)
                if self._conn is None:
                    return
        except (EOFError, OSError):
            self._lost()

    def _lost(self) -> None:
        """The pipe closed: unless the server stops the worker, learn how the process ended
        (it may not be reaped yet: the exit code is waited for off the loop), then report it."""
        self._detach()
        proc = self._process
        if self._stopping or proc is None or self._loop is None or self._reaping is not None:
            self._gone("the labeling worker stopped")
            return

        async def report() -> None:
            assert self._loop is not None
            code = await self._loop.run_in_executor(None, reap, proc)
            self._gone(f"the labeling worker (pid {proc.pid}) {describe_exit(code)}")

        self._reaping = self._loop.create_task(report())

    def _dispatch(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            if self._ready is not None and not self._ready.done():
                self._ready.set_result((tuple(msg[1]), int(msg[2])))
        elif kind == "start_failed":
            if self._ready is not None and not self._ready.done():
                self._ready.set_exception(WorkerError(str(msg[1])))
        else:
            self._on_message(msg)

    def _gone(self, reason: str) -> None:
        if self._exited:
            return
        self._exited = True
        self._detach()
        ready = self._ready
        if ready is not None and not ready.done():
            ready.set_exception(WorkerError(reason))
            return
        if ready is not None and (ready.cancelled() or ready.exception() is not None):
            return  # it never started: start() has said why
        if not self._stopping:
            log.error("session %s: %s", self.spec.session, reason)
            self._on_exit(reason)

    def _detach(self) -> None:
        conn, self._conn = self._conn, None
        self._unwatch_identify()
        if conn is None:
            return
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(conn.fileno())
        with contextlib.suppress(OSError):
            conn.close()

    # ------------------------------------------------------------------ identification -------
    def _watch_identify(self) -> None:
        if self._loop is None or self._identify is None:
            return
        self._watched = self._identify.sentinel
        self._loop.add_reader(self._watched, self._identify_ended)

    def _unwatch_identify(self) -> None:
        watched, self._watched = self._watched, None
        if watched is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(watched)

    def _identify_ended(self) -> None:
        """The identification process ended: one that stopped by itself (its labeler let it
        go, or is gone) is left; one killed or crashed is replaced, within the budget."""
        self._unwatch_identify()
        ident = self._identify
        if ident is None or self._stopping or not self.alive or self._loop is None:
            return
        code = ident.exitcode
        if code == 0:
            return
        what = f"the identification process (pid {ident.pid})"
        reason = f"{what} {describe_exit(code)}"
        budget = self._identify_budget
        if budget is None or not budget.spend(time.monotonic()):
            refusal = "not restarted" if budget is None else budget.refusal(what)
            log.error(
                "session %s: %s; %s: the labeler identifies in its own process from now on",
                self.spec.session,
                reason,
                refusal,
            )
            return
        log.warning("session %s: %s; starting a new one", self.spec.session, reason)
        self._replacing = self._loop.create_task(self._replace_identify(reason))

    async def _replace_identify(self, reason: str) -> None:
        from mocaplabel.server.identifier import IdentifyProcess

        loop = asyncio.get_running_loop()
        old, self._identify = self._identify, None
        try:
            if old is not None:
                await loop.run_in_executor(None, old.close, 1.0)
            new = await loop.run_in_executor(None, IdentifyProcess)
        finally:
            self._replacing = None
        if self._stopping or not self.alive:
            await loop.run_in_executor(None, new.close, 1.0)
            return
        self._identify = new
        try:
            self.send(("identifier", new.handles()))
        except WorkerError:  # the worker died meanwhile: its own restart starts another
            return
        finally:
            new.release()
        self._watch_identify()
        if self._on_identify_restart is not None:
            self._on_identify_restart(reason)

    async def stop(self, timeout: float) -> None:
        """Ask the worker to stop, wait up to ``timeout`` s, then terminate it if needed."""
        self._stopping = True
        if self._conn is not None and not self._exited:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(("stop",))
        self._exited = True
        self._detach()
        for task in (self._reaping, self._replacing):
            if task is not None:  # it ends soon; what it would report is not wanted now
                with contextlib.suppress(BaseException):
                    await asyncio.wait_for(asyncio.shield(task), timeout)
        self._reaping = self._replacing = None
        spawning, self._spawning = self._spawning, None
        if spawning is not None:
            with contextlib.suppress(Exception):
                started = await spawning
                if self._identify is None and started is not None:
                    self._identify = started  # start cancelled after it
        proc, self._process = self._process, None
        identify, self._identify = self._identify, None
        loop = asyncio.get_running_loop()
        if identify is not None:
            await loop.run_in_executor(None, identify.close, timeout)
        if proc is None or proc.pid is None:  # never started
            return
        await loop.run_in_executor(None, proc.join, timeout)
        if proc.exitcode is None:
            log.warning("session %s: worker did not stop in time; terminating", self.spec.session)
            proc.terminate()
            await loop.run_in_executor(None, proc.join, 2.0)
            if proc.exitcode is None:
                proc.kill()
                await loop.run_in_executor(None, proc.join, 2.0)
        with contextlib.suppress(ValueError):
            proc.close()
