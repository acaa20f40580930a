"""A labeling session: its worker process, its frame scheduling, its subscribers and its stats.

Scheduling (docs/design.md §3, real time means drop, not block): at most one frame is in the
worker at a time. In ``realtime`` mode one more waits in a one-slot "latest" buffer; a newer frame
replaces it and the replaced one is counted in ``frames_skipped`` (the published frame carries
how many were skipped before it). In ``lossless`` mode frames wait in a bounded queue:
WebSocket ingest waits for room (backpressure), UDP ingest counts ``frames_dropped`` when full.
Sequence numbers (:mod:`mocaplabel.server.sequence`): numbers that never arrived count in
``frames_missing``. A realtime session drops a frame older than the newest one it has seen, or
seen before (it would move the tracker back in time), counted in ``frames_late`` /
``frames_duplicate``; a lossless one labels every frame in the order received, reordered and
duplicated ones included (a replay gets exactly what was sent), and counts them the same way.

A worker that dies is replaced (:class:`RestartPolicy`): every ``snapshot_interval`` frames
the worker sends the pickled state of its labeler (after the frame's result, so no frame waits
for it but the next), and the session keeps the latest snapshot and the frames labeled since
(at most ``snapshot_interval``: points and ``elapsed``). A new worker (the standby when one is
ready) starts from that snapshot and labels those frames again, unpublished, to reach the state
of the dead one; then the session publishes a ``Restarted`` event and sends the frames that
were in the worker or waiting when it died, which are so labeled, not lost (realtime: the
newest of them). A frame that was in the worker at three of its deaths is given up (counted
in ``frames_failed``: a frame the labeler dies on every time must not end the session; a frame
merely slow, in the worker when it was killed from outside, is given up that late only); more
than ``limit`` restarts within ``window_s`` fail the session.

Life (``state``): ``opening`` from the ``open`` until the worker is ready and the server has
answered what waited for it, then ``open``; ``closing`` while a ``close`` waits for the frames
already accepted; ``closed``. Frames are accepted while ``opening`` (they wait, scheduled as
above) and sent to the worker only once the server calls :meth:`Session.activate`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocaplabel.errors import MocapLabelError
from mocaplabel.protocol.messages import (
    Frame,
    LabeledFrame,
    Open,
    Restarted,
    SubjectFrame,
    SubjectInfo,
    split_label,
)
from mocaplabel.server.children import RestartBudget, WorkerError
from mocaplabel.server.fanout import Subscriber
from mocaplabel.server.labelers import WorkerSpec
from mocaplabel.server.recorder import IngestRecorder
from mocaplabel.server.sequence import SequenceTracker
from mocaplabel.server.standby import Standby
from mocaplabel.server.worker import Restore, StandbyGone, WorkerHandle

log = logging.getLogger("mocaplabel.server.session")


def now_us() -> int:
    """The server's wall clock in microseconds since the Unix epoch."""
    return time.time_ns() // 1000


class SessionClosed(MocapLabelError):
    """The session stopped while a frame waited for room."""


#: A frame in the worker when it died this many times is given up, not sent again.
POISON_CRASHES = 3


@dataclass(frozen=True)
class RestartPolicy:
    """How a session's dead worker is replaced: at most ``limit`` restarts within
    ``window_s`` seconds (then the session fails), from snapshots of the labeler's state taken
    every ``snapshot_interval`` frames; a new worker may take ``start_timeout`` s to start;
    ``standby``: the server's worker started ahead, used when ready."""

    limit: int
    window_s: float
    snapshot_interval: int
    start_timeout: float
    standby: Standby | None = None


@dataclass
class _Pending:
    token: int
    frame: Frame
    receive_us: int
    skipped: int
    crashes: int = 0  # times the worker died with this frame in it


@dataclass(frozen=True, eq=False)
class _Done:
    """A frame the worker labeled since the last snapshot, as it was sent."""

    token: int
    points: np.ndarray
    elapsed: int


def _seq_range(items: list[_Pending]) -> str:
    if not items:
        return ""
    return f" (seq {items[0].frame.seq}..{items[-1].frame.seq})"


def subject_infos(labels: tuple[str, ...]) -> tuple[tuple[SubjectInfo, ...], list[np.ndarray]]:
    """Subjects of ``Subject:Marker`` labels in first-appearance order, and each one's marker
    indices into ``labels``."""
    order: dict[str, list[int]] = {}
    markers: dict[str, list[str]] = {}
    for i, label in enumerate(labels):
        subject, marker = split_label(label)
        order.setdefault(subject, []).append(i)
        markers.setdefault(subject, []).append(marker)
    infos = tuple(SubjectInfo(name, tuple(markers[name])) for name in order)
    return infos, [np.asarray(idx, dtype=np.intp) for idx in order.values()]


class Session:
    """One open session. Created by the server, started with :meth:`start`.

    ``publish(session, frame)`` is called with every labeled frame; ``failed(session, reason)``
    once if the worker dies and cannot be replaced (``restart``: how it is; None: never);
    ``restarted(session, event)`` when it was, before the frames relabeled are published.
    ``owner``: the id of the connection that opened it (``owner_json``: in JSON). ``state`` is
    ``opening``, ``open``, ``closing`` or ``closed`` (module docstring).
    """

    def __init__(
        self,
        open_msg: Open,
        *,
        queue_size: int,
        latency_window: int,
        publish: Callable[[Session, LabeledFrame], None],
        failed: Callable[[Session, str], None],
        background_identify: bool = False,
        restart: RestartPolicy | None = None,
        restarted: Callable[[Session, Restarted], None] | None = None,
        owner: int | None = None,
        owner_json: bool = False,
    ) -> None:
        self.open_msg = open_msg
        self.name = open_msg.session
        self.mode = open_msg.mode
        self.rate = open_msg.rate
        self.units = open_msg.units
        self.up = open_msg.up or "z"
        self.state = "opening"
        self.subjects: tuple[SubjectInfo, ...] = ()
        self.subscribers: dict[str, Subscriber] = {}
        #: the subscribers that waited for the session to open (``subscribe`` with ``wait``)
        self.waited: set[str] = set()
        self._subject_index: list[np.ndarray] = []
        self._publish = publish
        self._failed = failed
        self._queue_size = queue_size
        self._log = logging.LoggerAdapter(log, {"session": self.name})
        first = open_msg.first_points
        if first is None:  # a session from subject models
            first = np.zeros((0, 3), dtype=np.float32)
        #: the id of the connection that opened the session (told of its events when the
        #: ``open`` asked for them: :attr:`owner_events`)
        self.owner = owner
        self.owner_events = bool(open_msg.events)
        self.owner_json = owner_json  # the opener spoke JSON: its notices go as JSON
        self._restart = restart if restart is not None and restart.limit > 0 else None
        self._restarted = restarted
        self._spec = WorkerSpec(
            session=self.name,
            labeler=open_msg.labeler,
            labels=open_msg.labels,
            first_points=np.asarray(first),
            rate=open_msg.rate,
            units=open_msg.units,
            train_frames=open_msg.train_frames,
            log_level=log.getEffectiveLevel(),
            models=open_msg.models,
            count=open_msg.count,
            background_identify=background_identify and open_msg.mode == "realtime",
            snapshot_interval=0 if self._restart is None else self._restart.snapshot_interval,
        )
        policy = self._restart
        self._budget = RestartBudget(
            0 if policy is None else policy.limit, 0.0 if policy is None else policy.window_s
        )
        self._identify_budget = RestartBudget(self._budget.limit, self._budget.window_s)
        self._worker = self._new_worker()
        # The state a new worker starts from: the last snapshot (None: the spec's start) and
        # the frames labeled since; ``_history_lost`` when they cannot rebuild it.
        self._snapshot: bytes | None = None
        self._history: deque[_Done] = deque()
        self._history_lost = False
        self._restarting: asyncio.Task[None] | None = None
        self._retired: set[asyncio.Task[None]] = set()  # dead workers' handles being stopped
        self.worker_restarts = 0
        self.identify_restarts = 0
        #: the labeler identifies in its identification process now (not in its own)
        self.identify_in_process = False
        self.frames_relabeled = 0
        self.frames_replayed = 0
        self.snapshot_bytes = 0
        self.snapshot_ms = float("nan")
        self._active = False  # frames go to the worker (after activate())
        #: Set once the server answered the ``open`` (``opened`` or an error): requests naming
        #: the session wait for it (:meth:`wait_answered`).
        self.answered = asyncio.Event()
        self._waiting = 0
        self._none_waiting = asyncio.Event()
        self._none_waiting.set()
        self._inflight: _Pending | None = None
        self._latest: _Pending | None = None
        self._queue: deque[_Pending] = deque()
        self._space = asyncio.Event()
        self._space.set()
        self._idle = asyncio.Event()
        self._idle.set()
        self._token = 0
        self._skipped_since_publish = 0
        self._resetting: asyncio.Future[None] | None = None
        self._latency_ms: deque[float] = deque(maxlen=latency_window)
        self._label_ms: deque[float] = deque(maxlen=latency_window)
        self.frames_in = 0
        self.frames_labeled = 0
        self.frames_skipped = 0
        self.frames_dropped = 0
        self.frames_rejected = 0
        self.frames_failed = 0
        #: The frames' sequence numbers: gaps, late and duplicate frames (counted in both
        #: modes; realtime sessions drop late and duplicate frames).
        self.sequence = SequenceTracker()
        self.started_us = now_us()
        #: Writes the accepted frames to a stream file when the server records ingest.
        self.recorder: IngestRecorder | None = None

    # ------------------------------------------------------------------ life cycle --------------
    async def start(self, timeout: float) -> tuple[SubjectInfo, ...]:
        """Start the worker; returns the subjects. :class:`WorkerError` if it cannot start.

        Frames accepted meanwhile keep waiting until :meth:`activate`. The server's standby
        worker, when one is ready, is taken (its imports and compiled kernels are loaded: the
        session opens in the time its labeler takes to start)."""
        pool = self._restart.standby if self._restart is not None else None
        standby = pool.take() if pool is not None else None
        try:
            labels = await self._worker.start(timeout, standby=standby)
        except StandbyGone:
            self._log.warning("session %s: the standby worker had died; starting one", self.name)
            self._worker = self._new_worker()
            labels = await self._worker.start(timeout)
        self.subjects, self._subject_index = subject_infos(labels)
        self._log.info(
            "session %s ready: %d subjects, %s mode", self.name, len(self.subjects), self.mode
        )
        return self.subjects

    def _new_worker(self) -> WorkerHandle:
        return WorkerHandle(
            self._spec,
            self._on_worker,
            self._on_worker_exit,
            identify_budget=self._identify_budget if self._restart is not None else None,
            on_identify_restart=self._on_identify_restart,
        )

    def _on_identify_restart(self, reason: str) -> None:
        self.identify_restarts += 1

    @property
    def worker_pid(self) -> int | None:
        """The labeling worker's process id (a restart changes it)."""
        return self._worker.pid

    @property
    def identify_pid(self) -> int | None:
        """The identification process's id, when the session has one."""
        return self._worker.identify_pid

    @property
    def restarting(self) -> bool:
        """A new worker is starting in place of one that died."""
        return self._restarting is not None

    async def wait_answered(self) -> None:
        """Wait until the ``open`` is answered (counted, see :meth:`waiters_resumed`)."""
        self._waiting += 1
        self._none_waiting.clear()
        try:
            await self.answered.wait()
        finally:
            self._waiting -= 1
            if self._waiting == 0:
                self._none_waiting.set()

    async def waiters_resumed(self) -> None:
        """Wait until every request that waited in :meth:`wait_answered` has resumed (each one
        acts on the session, e.g. registers a subscriber, before its first await)."""
        await self._none_waiting.wait()

    def activate(self) -> None:
        """Let the frames go to the worker (the server answered ``open`` and what waited)."""
        if not self._active:
            self._active = True
            self._dispatch()

    async def drain(self, timeout: float) -> int:
        """Wait (up to ``timeout`` s) until every accepted frame is labeled and published;
        returns how many were still waiting or in the worker when the time ran out (a
        session still opening is not waited for: all its frames count)."""
        if self.state == "opening":
            return self.queued
        if self._worker.alive or self._restarting is not None:
            self.activate()
            try:
                await asyncio.wait_for(self._idle.wait(), timeout)
            except TimeoutError:
                left = self.queued + (self._inflight is not None)
                self._log.warning(
                    "session %s: %d frames not labeled within %g s", self.name, left, timeout
                )
                return left
        return 0

    @property
    def queued(self) -> int:
        """Frames accepted and waiting for the worker."""
        return len(self._queue) + (self._latest is not None)

    def discard_waiting(self) -> int:
        """Forget the frames waiting for the worker (a ``reset``, an open that failed); returns
        how many."""
        n = self.queued
        self._queue.clear()
        self._latest = None
        self._space.set()
        if self._inflight is None:
            self._idle.set()
        return n

    async def close(self, timeout: float) -> None:
        """Stop the worker (no more frames are accepted)."""
        self.state = "closed"
        self._queue.clear()
        self._latest = None
        self._space.set()
        self._idle.set()
        if self.recorder is not None:
            self.recorder.close()
        restarting, self._restarting = self._restarting, None
        if restarting is not None and restarting is not asyncio.current_task():
            restarting.cancel()
            with contextlib.suppress(BaseException):
                await restarting
        self._history.clear()
        self._snapshot = None
        await self._worker.stop(timeout)
        if self._retired:
            await asyncio.gather(*self._retired, return_exceptions=True)

    async def reset(self, timeout: float) -> None:
        """Restart the labeler from the session's labeled first frame (frames waiting are
        discarded). :class:`WorkerError` if the worker cannot restart."""
        if self._resetting is not None:
            await asyncio.wait_for(asyncio.shield(self._resetting), timeout)
            return
        if self._restarting is not None:  # the new worker resets once it is up
            await asyncio.wait_for(asyncio.shield(self._restarting), timeout)
        self.discard_waiting()
        self._resetting = asyncio.get_running_loop().create_future()
        try:
            self._worker.send(("reset",))
            await asyncio.wait_for(asyncio.shield(self._resetting), timeout)
        finally:
            self._resetting = None
            self._dispatch()

    # ------------------------------------------------------------------ frames ------------------
    @property
    def accepting(self) -> bool:
        """Whether frames are taken: while opening and open (not closing, not failed)."""
        return self.state in ("opening", "open") and not self._worker.exited

    def submit(self, frame: Frame, receive_us: int) -> bool:
        """Accept a frame without waiting. Returns False if a lossless queue is full (counted in
        ``frames_dropped``). A realtime session drops a frame older than the newest one it has
        seen (late) or seen already (duplicate), counted in ``frames_late`` and
        ``frames_duplicate``; a lossless one takes every frame in the order received."""
        self.frames_in += 1
        verdict = self.sequence.observe(frame.seq)
        if verdict != "new" and self.mode == "realtime":
            self._log.debug("session %s: %s frame %d dropped", self.name, verdict, frame.seq)
            return True
        if self.mode == "lossless":
            if len(self._queue) >= self._queue_size:
                self.frames_dropped += 1
                return False
            self._enqueue(frame, receive_us)
            return True
        if self.recorder is not None:
            self.recorder.frame(frame, receive_us)
        if self._latest is not None:  # the newest wins
            self.frames_skipped += 1
            self._skipped_since_publish += 1
        self._latest = self._new_pending(frame, receive_us)
        self._idle.clear()
        self._dispatch()
        return True

    async def submit_wait(self, frame: Frame, receive_us: int) -> None:
        """Accept a frame, waiting for room in a lossless queue (WebSocket backpressure)."""
        if self.mode != "lossless":
            self.submit(frame, receive_us)
            return
        while len(self._queue) >= self._queue_size:
            self._space.clear()
            await self._space.wait()
            if not self.accepting:
                raise SessionClosed(f"session {self.name!r} closed while the frame waited")
        self.frames_in += 1
        self.sequence.observe(frame.seq)
        self._enqueue(frame, receive_us)

    def _new_pending(self, frame: Frame, receive_us: int) -> _Pending:
        self._token += 1
        return _Pending(self._token, frame, receive_us, 0)

    def _enqueue(self, frame: Frame, receive_us: int) -> None:
        if self.recorder is not None:
            self.recorder.frame(frame, receive_us)
        self._queue.append(self._new_pending(frame, receive_us))
        self._idle.clear()
        self._dispatch()

    def _dispatch(self) -> None:
        if (
            not self._active
            or self._inflight is not None
            or self._resetting is not None
            or self._restarting is not None
            or not self._worker.alive
        ):
            return
        item: _Pending | None = None
        if self._queue:
            item = self._queue.popleft()
            if len(self._queue) < self._queue_size:
                self._space.set()
        elif self._latest is not None:
            item, self._latest = self._latest, None
        if item is None:
            self._idle.set()
            return
        self._send(item)

    def _send(self, item: _Pending) -> None:
        item.skipped = self._skipped_since_publish
        self._skipped_since_publish = 0
        self._inflight = item
        self._idle.clear()
        try:
            # frames since the one labeled before (those skipped in between, plus this one)
            self._worker.send(("frame", item.token, item.frame.points, item.skipped + 1))
        except WorkerError:  # it died: the frame waits for the next worker (or the end)
            self._inflight = None
            self._requeue(item)

    def _requeue(self, item: _Pending) -> bool:
        """Put back a frame that was in the worker, to be sent again: first in a lossless
        queue; in realtime the waiting frame unless a newer one waits (then it is skipped).
        Returns False when it is not sent again."""
        if self.mode == "lossless":
            self._queue.appendleft(item)
            return True
        if self._latest is None:
            self._skipped_since_publish += item.skipped
            self._latest = item
            return True
        self.frames_skipped += 1
        self._skipped_since_publish += item.skipped + 1
        return False

    # ------------------------------------------------------------------ worker replies ----------
    def _on_worker(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "result":
            self._on_result(msg)
        elif kind == "snapshot":
            self._on_snapshot(int(msg[1]), msg[2], float(msg[3]))
        elif kind == "identify":
            self.identify_in_process = bool(msg[1])
        elif kind == "snapshot_failed":
            self._log.warning(
                "session %s: the labeler's state cannot be saved (%s): a restarted worker "
                "starts again from the session's start",
                self.name,
                msg[1],
            )
            self._lose_history()
        elif kind == "frame_failed":
            item, self._inflight = self._inflight, None
            if item is not None:
                self._remember(item)
            self.frames_failed += 1
            seq = item.frame.seq if item is not None else None
            self._log.warning("session %s: labeling failed on frame %s: %s", self.name, seq, msg[2])
            self._dispatch()
        elif kind in ("reset_done", "reset_failed"):
            if kind == "reset_done":  # a new worker would start where this one starts again
                self._snapshot = None
                self._history.clear()
                self._history_lost = False
            fut = self._resetting
            if fut is not None and not fut.done():
                if kind == "reset_done":
                    fut.set_result(None)
                else:
                    fut.set_exception(WorkerError(str(msg[1])))

    def _on_result(self, msg: tuple[Any, ...]) -> None:
        _, token, positions, flags, point_index, confidence, unl_index, unl_ids, label_ms = msg
        self._label_ms.append(float(label_ms))
        item, self._inflight = self._inflight, None
        if item is None or item.token != token:
            self._log.error("session %s: unexpected result %s from the worker", self.name, token)
            self._dispatch()
            return
        self._remember(item)
        frame = item.frame
        try:
            subjects = tuple(
                SubjectFrame(
                    info.name, positions[idx], flags[idx], point_index[idx], confidence[idx]
                )
                for info, idx in zip(self.subjects, self._subject_index, strict=True)
            )
            ids = unl_ids if frame.track_ids is None else frame.track_ids[unl_index]
            publish_us = now_us()
            labeled = LabeledFrame(
                session=self.name,
                seq=frame.seq,
                source_frame=frame.source_frame,
                source_time_us=frame.source_time_us,
                receive_time_us=item.receive_us,
                publish_time_us=publish_us,
                subjects=subjects,
                unlabeled=frame.points[unl_index],
                unlabeled_ids=ids,
                unlabeled_index=unl_index,
                skipped=item.skipped,
            )
        except MocapLabelError as exc:
            self.frames_failed += 1
            self._log.error("session %s: bad result for frame %d: %s", self.name, frame.seq, exc)
            self._dispatch()
            return
        self.frames_labeled += 1
        self._latency_ms.append((publish_us - item.receive_us) / 1000.0)
        self._dispatch()
        self._publish(self, labeled)

    # ------------------------------------------------------------------ restarts --------------
    def _remember(self, item: _Pending) -> None:
        """Keep a frame the worker labeled, until a snapshot covers it."""
        if self._restart is None or self._history_lost:
            return
        if len(self._history) >= self._restart.snapshot_interval:  # no snapshot came
            self._lose_history()
            return
        self._history.append(_Done(item.token, item.frame.points, item.skipped + 1))

    def _lose_history(self) -> None:
        self._history.clear()
        self._snapshot = None
        self._history_lost = True

    def _on_snapshot(self, token: int, blob: bytes, ms: float) -> None:
        self._snapshot = blob
        self.snapshot_bytes = len(blob)
        self.snapshot_ms = ms
        self._history_lost = False
        while self._history and self._history[0].token <= token:
            self._history.popleft()

    def _restore(self) -> Restore:
        if self._history_lost:
            return Restore(None)
        return Restore(self._snapshot, tuple((h.points, h.elapsed) for h in self._history))

    def _on_worker_exit(self, reason: str) -> None:
        if self.state not in ("opening", "open", "closing"):
            return
        if self._restart is None or not self._budget.spend(time.monotonic()):
            refusal = self._budget.refusal("the labeling worker")
            self._fail(f"{reason}; {refusal}")
            return
        self.worker_restarts += 1
        # the frames accepted and not published: the one in the worker, then those waiting
        item, self._inflight = self._inflight, None
        affected = [item] if item is not None else []
        affected.extend(self._queue)
        if self._latest is not None:
            affected.append(self._latest)
        if item is not None:
            item.crashes += 1
            if item.crashes >= POISON_CRASHES:
                self.frames_failed += 1
                self._log.error(
                    "session %s: frame %d was in the labeling worker at %d of its deaths: given up",
                    self.name,
                    item.frame.seq,
                    item.crashes,
                )
            else:
                self._requeue(item)
        self._restarting = asyncio.get_running_loop().create_task(
            self._restart_worker(reason, affected)
        )

    async def _restart_worker(self, reason: str, affected: list[_Pending]) -> None:
        """Start a new worker from the last good state, tell the subscribers, go on."""
        policy = self._restart
        assert policy is not None
        started = time.monotonic()
        why = reason
        while True:
            restore = self._restore()
            standby = policy.standby.take() if policy.standby is not None else None
            self._retire(self._worker)
            self._worker = self._new_worker()
            self.identify_in_process = False
            try:
                await self._worker.start(policy.start_timeout, restore=restore, standby=standby)
                break
            except WorkerError as exc:
                why = f"{reason}; its replacement failed too: {exc}"
                if not self._budget.spend(time.monotonic()):
                    self._restarting = None
                    self._fail(f"{why}; {self._budget.refusal('the labeling worker')}")
                    return
                self.worker_restarts += 1
                self._log.error("session %s: %s; trying again", self.name, why)
            finally:
                if policy.standby is not None:
                    policy.standby.fill()
        self._restarting = None
        replayed = self._worker.replayed
        self.frames_replayed += replayed
        waiting = {p.token for p in self._queue}
        if self._latest is not None:
            waiting.add(self._latest.token)
        relabeled = sum(p.token in waiting for p in affected)
        lost = len(affected) - relabeled
        self.frames_relabeled += relabeled
        ms = (time.monotonic() - started) * 1e3
        frames = (
            f"{relabeled} frames relabeled, {lost} lost{_seq_range(affected)}"
            if affected
            else "no frame was waiting"
        )
        self._log.warning(
            "session %s: %s; restarted in %.0f ms (restart %d), %s; %s",
            self.name,
            why,
            ms,
            self.worker_restarts,
            f"from the last snapshot and the {replayed} frames since"
            if restore.snapshot is not None
            else f"from the session's start and the {replayed} frames since"
            if replayed or not self._history_lost
            else "from the session's start: the labeler's state was lost, subjects are found again",
            frames,
        )
        event = Restarted(
            self.name,
            why,
            affected[0].frame.seq if affected else None,
            affected[-1].frame.seq if affected else None,
            relabeled,
            lost,
            replayed,
            self.worker_restarts,
        )
        if self._restarted is not None:
            self._restarted(self, event)
        self._dispatch()

    def _retire(self, worker: WorkerHandle) -> None:
        """Let a dead worker's handle go: its process and identification process are
        reaped in the background."""
        task = asyncio.get_running_loop().create_task(worker.stop(5.0))
        self._retired.add(task)
        task.add_done_callback(self._retired.discard)

    def _fail(self, reason: str) -> None:
        """The session cannot go on: say which accepted frames are not labeled, and end it."""
        self._restarting = None
        pending = ([self._inflight] if self._inflight is not None else []) + list(self._queue)
        if self._latest is not None:
            pending.append(self._latest)
        if pending:
            reason += f"; {len(pending)} accepted frames were not labeled{_seq_range(pending)}"
        self._inflight = None
        self._queue.clear()
        self._latest = None
        self._history.clear()
        self._snapshot = None
        self._space.set()
        self._idle.set()
        if self.state in ("opening", "open", "closing"):
            self.state = "closed"
            self._failed(self, reason)

    # ------------------------------------------------------------------ stats -------------------
    def latency_percentiles(self) -> tuple[float, float]:
        """(p50, p99) of receive → publish time, ms, over the recent frames (NaN if none)."""
        return _percentiles(self._latency_ms)

    def latency_samples(self) -> list[float]:
        return list(self._latency_ms)

    def stats(self) -> dict[str, int | float]:
        """This session's counters (docs/protocol.md lists the keys; ``labeling_*_ms`` are the
        worker's time in the labeler alone, ``latency_*_ms`` the server's receive → publish)."""
        p50, p99 = self.latency_percentiles()
        label_p50, label_p99 = _percentiles(self._label_ms)
        values: dict[str, int | float] = {
            "frames_in": self.frames_in,
            "frames_labeled": self.frames_labeled,
            "frames_skipped": self.frames_skipped,
            "frames_dropped": self.frames_dropped,
            "frames_rejected": self.frames_rejected,
            "frames_failed": self.frames_failed,
            "frames_missing": self.sequence.missing,
            "frames_late": self.sequence.late,
            "frames_duplicate": self.sequence.duplicate,
            "seq_restarts": self.sequence.restarts,
            "worker_restarts": self.worker_restarts,
            "identify_restarts": self.identify_restarts,
            "identify_in_process": int(self.identify_in_process),
            "frames_relabeled": self.frames_relabeled,
            "frames_replayed": self.frames_replayed,
            "snapshot_bytes": self.snapshot_bytes,
            "snapshot_ms": self.snapshot_ms,
            "frames_since_snapshot": len(self._history),
            "worker_pid": self._worker.pid or 0,
            "identify_pid": self._worker.identify_pid or 0,
            "queued": self.queued,
            "subscribers": len(self.subscribers),
            "latency_p50_ms": p50,
            "latency_p99_ms": p99,
            "latency_max_ms": max(self._latency_ms, default=float("nan")),
            "labeling_p50_ms": label_p50,
            "labeling_p99_ms": label_p99,
            "labeling_max_ms": max(self._label_ms, default=float("nan")),
            "uptime_s": (now_us() - self.started_us) / 1e6,
        }
        for sub in self.subscribers.values():
            values[f"dropped_{sub.id}"] = sub.dropped
        return values


def _percentiles(samples: deque[float]) -> tuple[float, float]:
    if not samples:
        return float("nan"), float("nan")
    p50, p99 = np.percentile(np.fromiter(samples, dtype=np.float64), [50, 99])
    return float(p50), float(p99)
