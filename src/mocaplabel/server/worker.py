"""One labeling worker process per session, so the event loop never waits on labeling.

The worker is started with the ``spawn`` method (explicitly: no inherited sockets, loops or
threads) and talks to the server over a :func:`multiprocessing.Pipe` of small tuples:

server → worker: ``("frame", token, points_f32 (N, 3) in session units)``, ``("reset",)``,
``("stop",)``.

worker → server: ``("ready", labels)`` or ``("start_failed", message)`` once at start;
``("result", token, positions_f32 (M, 3), flags_u8 (M,), point_index_i32 (M,),
confidence_f32 (M,), unlabeled_index_i32 (U,), unlabeled_ids_i32 (U,), label_ms)`` or
``("frame_failed", token, message)`` per frame; ``("reset_done",)`` or
``("reset_failed", message)``.

:class:`WorkerHandle` is the server side: :meth:`WorkerHandle.start` spawns the process and
waits (without blocking the loop) for ``ready``; replies arrive through ``loop.add_reader`` on the
pipe and are handed to the ``on_message`` callback; a worker that dies is reported once through
``on_exit``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import multiprocessing
import multiprocessing.connection
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import MocapLabelError
from mocaplabel.protocol.messages import FLAG_MEASURED, FLAG_RECOVERED
from mocaplabel.server.children import START_METHOD, WorkerError, describe_exit, reap

log = logging.getLogger("mocaplabel.server.worker")

#: How long a labeling worker waits for its identification process to start.
IDENTIFY_START_TIMEOUT_S = 60.0
#: Millimetres per session unit.
UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass(frozen=True, eq=False)
class WorkerSpec:
    """What a worker needs to build and start its labeler (picklable).

    ``first_points`` ``(M, 3)`` in ``units`` (NaN = marker absent); ``rate`` in Hz.
    """

    session: str
    labeler: str
    labels: tuple[str, ...]
    first_points: npt.NDArray[np.float32]
    rate: float
    units: str = "mm"
    train_frames: int = 50
    log_level: int = logging.WARNING
    #: subject-model JSON texts (``Open.models``); when given, ``labels``/``first_points`` are
    #: unused and each model is used ``count`` times
    models: tuple[str, ...] = ()
    count: int = 1
    #: an online labeler identifies in a process of its own (:mod:`mocaplabel.server.identifier`)
    background_identify: bool = False


# ------------------------------------------------------------------ the worker process ----------
def build_labeler(spec: WorkerSpec) -> Any:
    """The labeler of ``spec``: a registered name; ``train_frames`` applies to the online ones."""
    from mocaplabel.core.online import OnlineLabeler
    from mocaplabel.core.registry import make_labeler

    labeler = make_labeler(spec.labeler)
    if spec.models:
        return _start_from_models(labeler, spec)
    if isinstance(labeler, OnlineLabeler) and labeler.params.train_frames != spec.train_frames:
        params = dataclasses.replace(labeler.params, train_frames=spec.train_frames)
        labeler = OnlineLabeler(params, name=labeler.name)
    scale = UNIT_SCALE[spec.units]
    first = np.asarray(spec.first_points, dtype=np.float64) * scale
    labeler.start(spec.labels, first, spec.rate)
    return labeler


def _start_from_models(labeler: Any, spec: WorkerSpec) -> Any:
    """Start an online labeler from the session's subject models (no labeled frame)."""
    import json

    from mocaplabel.core.model import SubjectModel
    from mocaplabel.errors import InputError

    if not hasattr(labeler, "start_models"):
        raise InputError(
            f"labeler {spec.labeler!r} cannot start from subject models; use 'online' or "
            "'online-v2'"
        )
    models: list[SubjectModel] = []
    for k, text in enumerate(spec.models):
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise InputError(f"model {k}: not JSON: {exc}") from exc
        models.extend(SubjectModel.from_dict(data).instances(spec.count))
    labeler.start_models(models, spec.rate)
    return labeler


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


def worker_main(
    conn: multiprocessing.connection.Connection, spec: WorkerSpec, identify: Any = None
) -> None:
    """Entry point of the worker process: start the labeler, then label frames until told to stop.

    ``identify``: the labeler's end of an identification process
    (:class:`~mocaplabel.server.identifier.IdentifierHandles`) the server started beside this
    one, with ``background_identify``. Errors are replied, never raised: the process ends only
    on ``stop`` or when the pipe closes.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops its workers itself
    root = logging.getLogger("mocaplabel")
    if not root.handlers:  # a spawned process starts with no logging set up
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(f"%(name)s [{spec.session}]: %(message)s"))
        root.addHandler(handler)
        root.setLevel(spec.log_level)

    identifier = None
    try:
        labeler = build_labeler(spec)
        identifier = _identifier_for(labeler, identify)
    except Exception as exc:  # anything the labeler raises is a bad Open for the client
        conn.send(("start_failed", f"{type(exc).__name__}: {exc}"))
        conn.close()
        return
    try:
        _serve(conn, spec, labeler, identifier)
    except (EOFError, OSError):  # BrokenPipeError included: the server closed the pipe
        return
    finally:
        if identifier is not None:
            identifier.close()


def _identifier_for(labeler: Any, identify: Any) -> Any:
    """The labeler's end of its identification process (``identify``: its handles, or None),
    ready and given to an online ``labeler``; ``None`` without one (a labeler that does not
    identify lets the process go: it stops when its end closes)."""
    from mocaplabel.server.identifier import ProcessIdentifier

    if identify is None:
        return None
    identifier = ProcessIdentifier(identify)
    online = _online_of(labeler)
    if online is None:
        identifier.close()
        return None
    try:
        identifier.wait_ready(IDENTIFY_START_TIMEOUT_S)
    except BaseException:
        identifier.close()
        raise
    online.use_identifier(identifier)
    return identifier


def _online_of(labeler: Any) -> Any:
    """The online labeler inside ``labeler`` (itself, or a model-start wrapper's): one that
    identifies subjects and can do it in another process (``use_identifier``); else None."""
    from mocaplabel.core.online import ModelStartLabeler

    if isinstance(labeler, ModelStartLabeler):
        return labeler.online
    return labeler if hasattr(labeler, "use_identifier") else None


def _serve(
    conn: multiprocessing.connection.Connection,
    spec: WorkerSpec,
    labeler: Any,
    identifier: Any = None,
) -> None:
    """Label frames from the pipe until ``stop`` or the pipe closes (``identifier``: the
    labeler's identification process, given to the labeler built again on ``reset``)."""
    from mocaplabel.core.labeler import Labeler
    from mocaplabel.core.online import OnlineLabeler
    from mocaplabel.core.tracks import UnlabeledTracker

    tracker = UnlabeledTracker()
    scale = UNIT_SCALE[spec.units]
    conn.send(("ready", tuple(labeler.labels)))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "stop":
            conn.close()
            return
        if kind == "reset":
            try:
                labeler = build_labeler(spec)
                online = _online_of(labeler)
                if identifier is not None and online is not None:
                    online.use_identifier(identifier)
                tracker.reset()
            except Exception as exc:
                conn.send(("reset_failed", f"{type(exc).__name__}: {exc}"))
            else:
                conn.send(("reset_done",))
            continue
        _, token, points, elapsed = msg
        try:
            pts = np.asarray(points, dtype=np.float64) * scale
            start = time.perf_counter()
            if elapsed > 1 and isinstance(labeler, (OnlineLabeler, Labeler)):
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
            ids = tracker.update(pts[unl])
            reply = (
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
        except Exception as exc:  # a labeler bug must not kill the session
            conn.send(("frame_failed", token, f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(reply)


# ------------------------------------------------------------------ the server side -------------
class WorkerHandle:
    """The server's end of one worker process (use from the event loop thread only)."""

    def __init__(
        self,
        spec: WorkerSpec,
        on_message: Callable[[tuple[Any, ...]], None],
        on_exit: Callable[[str], None],
    ) -> None:
        self.spec = spec
        self._on_message = on_message
        self._on_exit = on_exit
        self._ctx: Any = multiprocessing.get_context(START_METHOD)
        self._conn: multiprocessing.connection.Connection | None = None
        self._process: Any = None
        self._ready: asyncio.Future[tuple[str, ...]] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self._exited = False
        self._identify: Any = None  # the identification process beside it, if any
        self._reaping: asyncio.Task[None] | None = None  # learning how the process ended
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

    async def start(self, timeout: float) -> tuple[str, ...]:
        """Spawn the worker and wait until its labeler started; returns the labeler's labels.

        :class:`WorkerError` with the worker's message if the labeler cannot start.
        """
        loop = asyncio.get_running_loop()
        self._loop = loop
        parent, child = self._ctx.Pipe(duplex=True)
        self._conn = parent
        self._ready = loop.create_future()
        handles = None
        if self.spec.background_identify:
            from mocaplabel.server.identifier import IdentifyProcess

            # started here: a daemonic worker may not start processes of its own
            self._spawning = loop.run_in_executor(None, IdentifyProcess)
            self._identify = await asyncio.shield(self._spawning)
            handles = self._identify.handles()
        self._process = self._ctx.Process(
            target=worker_main,
            args=(child, self.spec, handles),
            name=f"mocaplabel-worker-{self.spec.session}",
            daemon=True,
        )
        self._spawning = loop.run_in_executor(None, self._process.start)
        await asyncio.shield(self._spawning)
        child.close()
        if self._identify is not None:
            self._identify.release()  # the worker has its end: its exit is the process's too
        loop.add_reader(parent.fileno(), self._readable)
        try:
            return await asyncio.wait_for(asyncio.shield(self._ready), timeout)
        except TimeoutError:
            await self.stop(1.0)
            raise WorkerError(f"the labeling worker did not start within {timeout:g} s") from None
        except WorkerError:
            await self.stop(1.0)
            raise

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
                self._ready.set_result(tuple(msg[1]))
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
        if conn is None:
            return
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(conn.fileno())
        with contextlib.suppress(OSError):
            conn.close()

    async def stop(self, timeout: float) -> None:
        """Ask the worker to stop, wait up to ``timeout`` s, then terminate it if needed."""
        self._stopping = True
        if self._conn is not None and not self._exited:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(("stop",))
        self._exited = True
        self._detach()
        reaping, self._reaping = self._reaping, None
        if reaping is not None:  # it ends within REAP_TIMEOUT_S; its report is not wanted now
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(reaping), timeout)
        spawning, self._spawning = self._spawning, None
        if spawning is not None:
            with contextlib.suppress(Exception):
                started = await spawning
                if self._identify is None and started is not None:  # start cancelled after it
                    self._identify = started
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
