"""Identification in a process of its own: a :class:`~mocaplabel.core.background.Identifier`.

Identification from nothing costs tens of milliseconds per subject. A thread would not help: it
holds the interpreter lock most of that time (measured: five synthetic subjects at 120 Hz,
``label()`` median 12.1 → 28.6 ms with identification looping in a thread beside it). So
:class:`ProcessIdentifier` runs the jobs in a worker process, on another core, started with the
``spawn`` method like the labeling workers.

:class:`IdentifyProcess` owns the process; :class:`ProcessIdentifier` is the labeler's end
(:meth:`ProcessIdentifier.start` makes both, in one process). The server starts the process
beside each realtime session's labeling worker (a daemonic worker may not start processes) and
hands the worker its end (:meth:`IdentifyProcess.handles`).

The labeler sends one job at a time (:class:`~mocaplabel.core.background.IdentifyJob`), and
one subject model fit at a time (:class:`~mocaplabel.core.background.FitJob`); the
subject models go to the worker only when they change (a new tuple), not with every job, and
as soon as the labeler knows them (:meth:`ProcessIdentifier.prepare`), so the worker builds
their tables before the first job comes. The two ends talk over one duplex
:func:`multiprocessing.Pipe`; each end sends from a thread of its own (:class:`_Sender`), so
the labeling thread never waits on the pipe, nor the process on a labeler busy labeling. When
either end is gone the other reads end-of-file: the labeler learns that the process died, and a
process whose labeler died stops.

A pipe's end, unlike a :class:`multiprocessing.Queue`, can be sent to a process already
running (over another pipe: the server sends a labeling worker the end of a new
identification process when the old one died; :mod:`mocaplabel.server.worker`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import queue
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any

from mocaplabel.server.children import START_METHOD, WorkerError

if TYPE_CHECKING:
    from mocaplabel.core.background import FitJob, Fitted, IdentifyJob
    from mocaplabel.core.identify import Identification, IdentifyParams
    from mocaplabel.core.model import SubjectModel

log = logging.getLogger("mocaplabel.server.identifier")


#: How often an idle identification process checks that its labeler is still there.
LINK_CHECK_S = 0.5
#: How long the process waits for a job before it builds the tables it left for later.
IDLE_S = 0.001


class _Sender:
    """Sends messages over a pipe's end from a thread of its own, so that who sends never
    waits for the reader (a full pipe blocks only this thread). A message that cannot be sent
    (the other end is gone) stops it: the reading side learns that from end-of-file."""

    def __init__(self, conn: Any, name: str) -> None:
        self._conn = conn
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, msg: Any) -> None:
        self._queue.put(("msg", msg))

    def _run(self) -> None:
        while True:
            kind, msg = self._queue.get()
            if kind == "end":
                return
            try:
                self._conn.send(msg)
            except (OSError, ValueError):  # the other end is gone, or this one closed
                return

    def close(self, timeout_s: float = 1.0) -> None:
        """Send what is queued (at most ``timeout_s``), then stop the thread."""
        self._queue.put(("end", None))
        self._thread.join(timeout_s)


def _identify_main(conn: Any) -> None:
    """The worker process: ``("models", models, params)`` replaces the models (an int: the
    previous models' one at that index) and builds their identification tables for ``params``
    (:func:`~mocaplabel.core.identify.prepare`; the relaxed pass's once no job is waiting);
    ``("job", job)`` runs one job against them and replies ``("result", tag,
    identification)`` or ``("failed", tag, message)``; ``("fit", job)`` fits a subject model
    (:class:`~mocaplabel.core.background.FitJob`) and replies ``("fitted", fitted)``; ``None``,
    or the end of the pipe (its labeler is gone), ends it."""
    from mocaplabel.core.background import Fitted, run_job
    from mocaplabel.core.identify import prepare  # (imported before ready: ~0.5 s)

    def build(models: tuple[SubjectModel, ...], params: Any, relaxed: bool) -> None:
        try:
            prepare(models, params, relaxed=relaxed)
        except Exception as exc:  # the jobs that use them will fail, and say why
            log.warning("identification tables not built: %s: %s", type(exc).__name__, exc)

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its owner stops it
    models: tuple[SubjectModel, ...] = ()
    later: tuple[tuple[SubjectModel, ...], Any] | None = None  # relaxed tables to build when idle
    results = _Sender(conn, "mocaplabel-identify-results")
    results.put(("ready",))
    try:
        while True:
            if not conn.poll(IDLE_S if later is not None else LINK_CHECK_S):
                if later is not None:
                    build(*later, relaxed=True)
                    later = None
                continue
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the labeler is gone
                return
            if msg is None:
                return
            if msg[0] == "models":
                # the main pass's tables now; the relaxed pass's (a third of the time, needed by
                # a job only for a subject with a body not found) once no job is waiting
                models = tuple(models[m] if isinstance(m, int) else m for m in msg[1])
                build(models, msg[2], relaxed=False)
                later = (models, msg[2])
                continue
            if msg[0] == "fit":
                fit = msg[1]
                try:
                    fitted = fit.run()
                except Exception as exc:  # a bad job must not end the worker
                    fitted = Fitted(fit.tag, fit.subject, None, f"{type(exc).__name__}: {exc}")
                results.put(("fitted", fitted))
                continue
            job = msg[1]
            try:
                ident = run_job(models, job)
            except Exception as exc:  # a bad job must not end the worker
                results.put(("failed", job.tag, f"{type(exc).__name__}: {exc}"))
            else:
                results.put(("result", job.tag, ident))
    finally:
        results.close()


@dataclass(frozen=True)
class IdentifierHandles:
    """The labeler's end of an identification process: picklable to a spawned process (as a
    :class:`multiprocessing.Process` argument) and over a pipe to a running one."""

    conn: Any


class IdentifyProcess:
    """An identification worker process, started at once (its owner's side)."""

    def __init__(self) -> None:
        ctx: Any = multiprocessing.get_context(START_METHOD)
        mine, theirs = ctx.Pipe(duplex=True)
        self._process = ctx.Process(
            target=_identify_main, args=(theirs,), name="mocaplabel-identify", daemon=True
        )
        self._process.start()
        theirs.close()
        self._conn: Any = mine
        self._closed = False

    @property
    def pid(self) -> int | None:
        return self._process.pid

    @property
    def sentinel(self) -> int:
        """A file descriptor that becomes readable when the process ends."""
        fd: int = self._process.sentinel
        return fd

    @property
    def exitcode(self) -> int | None:
        """The process's exit code once it ended (negative: the signal that ended it)."""
        code: int | None = self._process.exitcode
        return code

    def handles(self) -> IdentifierHandles:
        """The labeler's end; after handing it to another process, :meth:`release` it here."""
        if self._conn is None:
            raise WorkerError("the identification process's handles were released")
        return IdentifierHandles(self._conn)

    def release(self) -> None:
        """Close this process's copy of the labeler's end (the labeler's process has its own):
        from now on the process ends when that labeler's end closes."""
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    def identifier(self, start_timeout_s: float = 60.0) -> ProcessIdentifier:
        """A :class:`ProcessIdentifier` in this process, once the worker is ready."""
        ident = ProcessIdentifier(self.handles(), owner=self)
        ident.wait_ready(start_timeout_s)
        return ident

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the process (it finishes the job it is on, if any, within ``timeout_s``; one
        whose labeler's end is elsewhere stops when that end closes)."""
        if self._closed:
            return
        self._closed = True
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(None)
        self._process.join(timeout_s)
        if self._process.is_alive():
            log.warning("identification process %s did not stop; terminating it", self.pid)
            self._process.terminate()
            self._process.join(1.0)
        self.release()


class ProcessIdentifier:
    """The labeler's end of an identification process: an
    :class:`~mocaplabel.core.background.Identifier` (use as a context manager, or
    :meth:`close`). :meth:`poll` raises :class:`~mocaplabel.server.children.WorkerError` when a
    job failed or the process is gone."""

    def __init__(self, handles: IdentifierHandles, *, owner: IdentifyProcess | None = None) -> None:
        self._conn = handles.conn
        self._owner = owner
        self._sender = _Sender(self._conn, "mocaplabel-identify-jobs")
        self._sent: tuple[SubjectModel, ...] | None = None
        self._closed = False
        self._ready = False
        self._ended = False  # end-of-file read: the process is gone
        # results read from the pipe, by kind, until their poll takes them
        self._identified: deque[tuple[Any, ...]] = deque()
        self._fitted: deque[Fitted] = deque()

    @classmethod
    def start(cls, start_timeout_s: float = 60.0) -> ProcessIdentifier:
        """Start an identification process owned by this one and wait until it is ready (it
        imports numpy and scipy: about a second), so the first job is not late."""
        proc = IdentifyProcess()
        try:
            return proc.identifier(start_timeout_s)
        except BaseException:
            proc.close()
            raise

    @property
    def pid(self) -> int | None:
        """The process's id when this end owns it, else ``None``."""
        return None if self._owner is None else self._owner.pid

    def wait_ready(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) for the process to say it started."""
        deadline = time.monotonic() + timeout_s
        while not self.ready_nowait():
            if self._ended:
                raise WorkerError("the identification process exited at start")
            if time.monotonic() > deadline:
                raise WorkerError(
                    f"the identification process did not start within {timeout_s:g} s"
                )
            self._conn.poll(0.1)

    def ready_nowait(self) -> bool:
        """Whether the process has said it started (without waiting); :class:`WorkerError`
        once it is gone."""
        if not self._ready:
            self._read()
            if self._ended and not self._ready:
                raise WorkerError("the identification process exited at start")
        return self._ready

    def prepare(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        if self._closed:
            raise WorkerError("the identification process was closed")
        self._send_models(models, params)

    def submit(self, job: IdentifyJob) -> None:
        if self._closed:
            raise WorkerError("the identification process was closed")
        self._send_models(job.models, job.params)
        self._sender.put(("job", dataclasses.replace(job, models=())))

    def _send_models(self, models: tuple[SubjectModel, ...], params: IdentifyParams | None) -> None:
        """Send ``models`` unless they were the last sent (the worker builds their tables).

        A model that was in the last tuple sent goes as its index there: the worker keeps its
        copy, and the tables built for it (a refit changes one subject's model at a time).
        """
        if models is self._sent:
            return
        last = self._sent or ()
        wire = tuple(next((i for i, old in enumerate(last) if old is m), m) for m in models)
        self._sender.put(("models", wire, params))
        self._sent = models

    def poll(self) -> tuple[int, Identification] | None:
        self._pump()
        if not self._identified:
            return None
        msg = self._identified.popleft()
        if msg[0] == "failed":
            raise WorkerError(f"identification job {msg[1]} failed: {msg[2]}")
        return msg[1], msg[2]

    def fit(self, job: FitJob) -> None:
        if self._closed:
            raise WorkerError("the identification process was closed")
        self._sender.put(("fit", job))

    def fitted(self) -> Fitted | None:
        self._pump()
        return self._fitted.popleft() if self._fitted else None

    def _read(self) -> None:
        """Move every message that came back to its kind's queue (without waiting)."""
        while not self._ended:
            try:
                if not self._conn.poll():
                    return
                msg = self._conn.recv()
            except (EOFError, OSError):
                self._ended = True
                return
            if msg[0] == "ready":
                self._ready = True
            elif msg[0] == "fitted":
                self._fitted.append(msg[1])
            else:
                self._identified.append(msg)

    def _pump(self) -> None:
        """Read what came back; raises :class:`~mocaplabel.server.children.WorkerError` when
        closed, or when the process is gone and nothing it sent is left."""
        if self._closed:
            raise WorkerError("the identification process was closed")
        self._read()
        if self._ended and not (self._identified or self._fitted):
            raise WorkerError("the identification process exited")

    def close(self) -> None:
        """Stop using the process; its owner's end stops it, a labeler's end lets it go (the
        process stops when it reads end-of-file)."""
        if self._closed:
            return
        self._closed = True
        self._sender.close()  # first: one thread at a time writes on the pipe
        if self._owner is not None:
            self._owner.close()
        with contextlib.suppress(OSError):
            self._conn.close()

    def __enter__(self) -> ProcessIdentifier:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
