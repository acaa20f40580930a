"""The streaming server: UDP and WebSocket ingest, sessions, fan-out to subscribers and OSC.

One :class:`Server` holds everything (no global state: two servers in one process do not
interfere). ``await server.start()`` binds the sockets (port 0 = any free port; the bound ones
are :attr:`Server.udp_port` and :attr:`Server.ws_port`); ``await server.stop()`` shuts down
gracefully: ingest stops, in-flight frames finish and are published, subscribers get a close
reason, workers stop.

WebSocket messages are msgpack (binary frames) or JSON (text frames); replies use the format of the
request, labeled frames the format asked for in ``Subscribe``. Replies: ``Open`` → ``Opened`` once
the labeling worker is ready; ``Subscribe`` → ``Subscribed``; ``Describe`` → ``Description``;
``Close`` → ``Closed``; ``GetStats`` → ``Stats``; ``ListSessions`` → ``Sessions``; ``Frame``,
``Unsubscribe`` and ``Reset`` → nothing unless wrong. Every reply, and every ``Error`` answering a
request, repeats the request's ``id``. ``Reset`` restarts the labeler from the session's labeled
first frame once the frame in the worker is done; frames waiting are discarded. Anything wrong →
``Error`` saying what, naming the session and the frame's ``seq`` when the request had them. UDP
datagrams carry one msgpack ``Frame`` each; bad ones are counted and logged (rate-limited), never
answered.

A session's life (docs/protocol.md §1): while it opens (its worker starts, seconds) it already
exists: a second ``Open`` gets ``SESSION_EXISTS``; frames are accepted and wait (lossless: in
the bounded queue; realtime: the newest); any other request naming it waits until the ``open``
is answered, and the connection reads nothing else meanwhile, so the replies about a session
come in the order of its requests — except ``Close``, which ends it at once (the start of its
worker is cancelled, the ``open`` answered ``BAD_OPEN``, then the ``close`` ``Closed``, and the
worker stopped). Once ``opened`` is sent, the waiting requests are answered,
and only then do frames go to the worker, so a ``subscribe`` sent before ``opened`` misses no
frame. ``Close`` stops taking frames, waits until every frame the session accepted is labeled
and published (up to ``close_timeout``), then answers ``Closed``: it is the last message of the
session on every subscribed connection, and the closing connection gets it once (its reply).
Sessions outlive the connection that opened them (UDP senders need no connection): they end
with ``Close``, when their worker dies and cannot be replaced (subscribers get ``Error``
``INTERNAL`` then ``Closed``) or with the server. A worker that dies is replaced from the last
snapshot of its labeler (:mod:`mocaplabel.server.session`), in the standby worker the server
keeps started once a session is open (:class:`~mocaplabel.server.standby.Standby`); who asked
for the session's ``events`` gets ``Restarted``. Sizes are bounded by
:class:`~mocaplabel.server.config.ServerConfig`: sessions, connections, subscribers per
session, each subscriber's queue, each lossless queue, message and datagram bytes (a WebSocket
message over ``max_message_bytes`` gets ``TOO_LARGE``; one over twice that is refused by the
WebSocket layer, which closes the connection with code 1009). Who may connect, and act on a
session, is decided by :class:`~mocaplabel.server.auth.AccessControl` (the server token, the
session's owner and token, the ``Origin`` allow-list).
WebSocket layer, which closes the connection with code 1009). Slots are given back and
requests budgeted (:mod:`mocaplabel.server.watchdog`, :mod:`mocaplabel.server.admission`):
idle connections are closed, connections that do not read dropped, abandoned sessions closed;
connections and sessions are bounded per client, realtime sessions by the cores; each
connection is read one message ahead at most (what it can make the server hold is bounded by
``max_message_bytes``), no faster than its request budget, and closed once it has spent its
budget of refused messages.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import signal
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from mocaplabel.core.registry import labeler_names
from mocaplabel.errors import MocapLabelError, ProtocolError
from mocaplabel.protocol import codec
from mocaplabel.protocol.codec import TYPE_NAMES
from mocaplabel.protocol.limits import PROTOCOL_REVISION, ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Describe,
    Description,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    ListSessions,
    Message,
    Open,
    Opened,
    Reset,
    Restarted,
    Sessions,
    Stats,
    SubjectInfo,
    Subscribe,
    Subscribed,
    Unsubscribe,
)
from mocaplabel.server.admission import Admission, client_of
from mocaplabel.server.auth import UNAUTHORIZED_CODE, UNAUTHORIZED_REASON, AccessControl
from mocaplabel.server.children import WorkerError
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.fanout import Payload, Subscriber, encode_for, publish
from mocaplabel.server.logs import RateLimitedLog
from mocaplabel.server.osc_out import OscPublisher
from mocaplabel.server.pull import SERVER_BACKOFF, SourcePull, close_all
from mocaplabel.server.recorder import IngestRecorder, ingest_path, recover_unfinished
from mocaplabel.server.session import (
    RestartPolicy,
    Session,
    SessionClosed,
    now_us,
    subject_infos,
)
from mocaplabel.server.standby import Standby
from mocaplabel.server.udp_socket import kernel_drops, set_receive_buffer
from mocaplabel.server.watchdog import (
    CLOSE_GRACE_S,
    COUNTERS,
    REFUSED_CODE,
    ConnectionGuard,
    Watchdog,
    close_within,
)
from mocaplabel.sources import open_source

log = logging.getLogger("mocaplabel.server")

#: Close code and reason sent to WebSocket clients when the server stops.
SHUTDOWN_CODE = 1001
SHUTDOWN_REASON = "server shutting down"
#: Markers of each subject that must be visible in an ``open``'s first frame: a subject is
#: learned from rigid bodies (2 to 8 markers) of the markers tracked from that frame.
MIN_VISIBLE_MARKERS = 2
#: Closed session names remembered, so a request naming one says why it is gone.
CLOSED_NAMES_KEPT = 64
#: Seconds shutdown waits for the handlers of the connections it dropped at its deadline (they
#: return at once: their sockets are gone).
ABORT_GRACE_S = 1.0
#: Messages the WebSocket layer reads ahead of the one being handled (its ``max_queue``): a
#: connection whose request waits is read no further.
READ_AHEAD = 0
#: Session counters the server's stats add up over its sessions, closed ones included.
SUMMED = (
    "frames_in",
    "frames_labeled",
    "frames_skipped",
    "frames_dropped",
    "frames_rejected",
    "frames_failed",
    "frames_missing",
    "frames_late",
    "frames_duplicate",
    "frames_relabeled",
    "frames_replayed",
    "worker_restarts",
    "identify_restarts",
)


class _Connection:
    """One WebSocket client: its socket, its subscriptions (session → subscriber) and its
    account (:class:`~mocaplabel.server.watchdog.ConnectionGuard`: budgets, sends)."""

    def __init__(self, ws: ServerConnection, conn_id: int, guard: ConnectionGuard) -> None:
        self.ws = ws
        self.id = conn_id
        self.guard = guard
        self.subscriptions: dict[str, Subscriber] = {}


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: Server) -> None:
        self._server = server

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._server._on_datagram(data, addr, now_us())

    def error_received(self, exc: Exception) -> None:
        self._server._udp_log.warning("UDP socket error: %s", exc)


def _form(as_json: bool) -> str:
    return "json" if as_json else "msgpack"


class Server:
    """The mocaplabel streaming server (see the module docstring for the message flow)."""

    def __init__(self, config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.sessions: dict[str, Session] = {}
        self._connections: dict[int, _Connection] = {}
        self._conn_ids = itertools.count(1)
        self._sub_ids = itertools.count(1)
        self._access = AccessControl.from_config(self.config)
        self._osc = OscPublisher(
            self.config.osc_targets,
            preset=self.config.osc_preset,
            profile=self.config.osc_profile,
            include_unlabeled=self.config.osc_unlabeled,
            error_log_interval=self.config.error_log_interval,
        )
        self._udp_log = RateLimitedLog(
            logging.getLogger("mocaplabel.server.udp"), self.config.error_log_interval
        )
        self._ws_log = RateLimitedLog(
            logging.getLogger("mocaplabel.server.ws"), self.config.error_log_interval
        )
        self._flood_log = RateLimitedLog(
            logging.getLogger("mocaplabel.server.ws"), self.config.error_log_interval
        )
        self._udp: asyncio.DatagramTransport | None = None
        self._udp_socket: Any = None
        self._udp_buffer = 0  # bytes, as the kernel reports it
        self._udp_drops_at_close: int | None = None
        self._ws: Any = None
        self._tasks: set[asyncio.Task[Any]] = set()
        # The worker start of each session still opening: a close cancels it (_close_opening).
        self._starting: dict[Session, asyncio.Task[tuple[SubjectInfo, ...]]] = {}
        self._pulls: dict[Session, SourcePull] = {}  # sessions opened with a source
        # Subscriptions waiting for a session not open yet (subscribe with wait), by name.
        self._waiting_subs: dict[str, dict[str, Subscriber]] = {}
        # Every ingest recording path given out: a recording is at its name only once closed.
        self._recordings: set[Path] = set()
        self._stats_task: asyncio.Task[None] | None = None
        self._watch_task: asyncio.Task[None] | None = None
        self._started = False
        self._stopping = False
        self._stopped = asyncio.Event()
        self._started_mono = time.monotonic()
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "udp_datagrams",
                "udp_rejected",
                "ws_messages",
                "ws_rejected",
                "ws_connections_total",
                "ws_refused",
                "sessions_opened",
                "sessions_failed",
                *COUNTERS,
            ),
            0,
        )
        self._admission = Admission(self.config)
        self._watchdog = Watchdog(
            self.config, self._admission, self.counters, owners=self._owners_of
        )
        #: one labeling worker started ahead (from the server's start): a session that opens, or
        #: whose worker died, takes it; another is started after each use
        self._standby: Standby | None = (
            Standby() if self.config.standby_worker and self.config.worker_restarts > 0 else None
        )
        # Counters of sessions already closed, so server totals do not go backwards.
        self._closed_totals: dict[str, int] = {}
        # Why each recently closed session is gone (name → "it was closed by ...").
        self._gone: OrderedDict[str, str] = OrderedDict()

    # ------------------------------------------------------------------ life cycle --------------
    @property
    def token(self) -> str | None:
        """The server's token (the configured one, or the one made for ``token = "generate"``);
        None when it has none."""
        return self._access.token

    @property
    def udp_port(self) -> int:
        """The bound UDP port (after :meth:`start`)."""
        if self._udp is None:
            raise RuntimeError("the server is not started")
        return int(self._udp.get_extra_info("sockname")[1])

    @property
    def ws_port(self) -> int:
        """The bound WebSocket port (after :meth:`start`)."""
        if self._ws is None:
            raise RuntimeError("the server is not started")
        return int(next(iter(self._ws.sockets)).getsockname()[1])

    async def start(self) -> None:
        """Finish the recordings a killed server left in ``record_dir``
        (:func:`~mocaplabel.server.recorder.recover_unfinished`), bind the UDP and WebSocket
        sockets, open the OSC output, start the stats log."""
        if self._started:
            raise RuntimeError("the server is already started")
        self._started = True
        cfg = self.config
        loop = asyncio.get_running_loop()
        if cfg.record_dir:  # what a server killed before left unfinished there
            await loop.run_in_executor(None, recover_unfinished, cfg.record_dir)
        await self._osc.start()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpProtocol(self), local_addr=(cfg.host, cfg.udp_port)
        )
        self._udp = transport
        self._udp_socket = transport.get_extra_info("socket")
        self._udp_buffer = set_receive_buffer(self._udp_socket, cfg.udp_receive_buffer)
        if self._udp_buffer < cfg.udp_receive_buffer:
            log.warning(
                "UDP receive buffer: asked for %d bytes, the kernel granted %d (on Linux raise "
                "net.core.rmem_max): a burst beyond it is dropped, counted in udp_kernel_drops",
                cfg.udp_receive_buffer,
                self._udp_buffer,
            )
        self._ws = await serve(
            self._handle,
            cfg.host,
            cfg.ws_port,
            max_size=cfg.max_message_bytes * 2,
            max_queue=READ_AHEAD,
            compression=None,
            process_request=self._access.process_request,
            open_timeout=cfg.handshake_timeout,
            ping_interval=cfg.ping_interval or None,
            ping_timeout=cfg.ping_timeout or None,
        )
        if cfg.stats_interval > 0:
            self._stats_task = loop.create_task(self._log_stats_forever())
        self._watch_task = loop.create_task(
            self._watchdog.run(
                lambda: self._connections.values(), lambda: self.sessions, self._close_abandoned
            )
        )
        if self._standby is not None:
            self._standby.fill()  # the first session opens in it
        log.info("serving on %s: UDP %d, WebSocket %d", cfg.host, self.udp_port, self.ws_port)
        if not self._access.required:
            log.log(
                logging.WARNING if cfg.insecure else logging.INFO,
                "no token: every process that can reach %s may open, feed, reset and close "
                "any session (docs/security.md)",
                cfg.host,
            )

    async def stop(self, reason: str = SHUTDOWN_REASON) -> None:
        """Graceful shutdown within ``shutdown_timeout`` (one deadline for all of it): stop
        ingest, finish in-flight frames, close subscribers with ``reason``, stop the workers,
        close the connections. What is not done at the deadline is cut off: a subscriber that
        does not read, a connection that does not answer the close, has its connection
        dropped. Idempotent."""
        if self._stopping:
            await self._stopped.wait()
            return
        self._stopping = True
        cfg = self.config
        loop = asyncio.get_running_loop()
        deadline = loop.time() + cfg.shutdown_timeout

        def left() -> float:
            return max(deadline - loop.time(), 0.0)

        log.info("shutting down: %s", reason)
        if self._udp is not None:
            if self._udp_socket is not None:
                self._udp_drops_at_close = kernel_drops(self._udp_socket)
            self._udp.close()
        await close_all(self._pulls)  # the sources' ingest stops too
        if self._stats_task is not None:
            self._stats_task.cancel()
        if self._watch_task is not None:
            self._watch_task.cancel()
        for task in list(self._tasks):
            task.cancel()
        starting = list(self._starting.values())
        for task in starting:  # before the workers stop: no start goes on after its stop
            task.cancel()
        if starting:
            await asyncio.wait(starting)
        sessions = list(self.sessions.values())
        for session in sessions:
            session.answered.set()  # requests waiting for an open are refused: shutting down
        await asyncio.gather(*(s.drain(left()) for s in sessions))
        subs = [sub for s in sessions for sub in s.subscribers.values()]
        mine = {
            conn: [sub for sub in subs if conn.subscriptions.get(sub.session) is sub]
            for conn in self._connections.values()
        }
        owned = {id(sub) for conn_subs in mine.values() for sub in conn_subs}
        for session in sessions:
            self._log_session_stats(session)
            self._notify_closed(session, reason)
        # The workers are done (every frame is labeled, or the time is up): they stop while
        # the connections get their last frames and close, each on its own.
        workers = [asyncio.ensure_future(self._drop_session(s, reason, left())) for s in sessions]
        await asyncio.gather(
            *(
                self._close_connection(conn, conn_subs, reason, left)
                for conn, conn_subs in mine.items()
            ),
            *(sub.finish(left()) for sub in subs if id(sub) not in owned),
        )
        await self._close_server(reason, left())
        if self._standby is not None:
            await self._standby.close()
        if workers:
            await asyncio.wait(workers)
        self._osc.close()
        self._stopped.set()
        log.info("stopped")

    async def _close_connection(
        self, conn: _Connection, subs: list[Subscriber], reason: str, left: Callable[[], float]
    ) -> None:
        """At shutdown: send ``subs`` (the connection's subscribers) their last frames, then
        close the connection (code 1001, ``reason``), each within the time ``left()``; a
        connection that does not take them or does not answer the close in time is dropped."""
        timeout = self.config.shutdown_timeout
        sent = await asyncio.gather(*(sub.finish(left()) for sub in subs))
        if all(sent):
            try:
                await asyncio.wait_for(conn.ws.close(SHUTDOWN_CODE, reason), left())
                return
            except TimeoutError:
                why = f"did not answer the close within {timeout:g} s"
        else:
            slow = ", ".join(
                f"{sub.id} of session {sub.session}"
                for sub, ok in zip(subs, sent, strict=True)
                if not ok
            )
            why = f"did not take its last frames within {timeout:g} s (subscriber {slow})"
        log.warning("shutting down: connection %d %s: dropped", conn.id, why)
        conn.ws.transport.abort()

    async def _close_server(self, reason: str, timeout: float) -> None:
        """Stop the WebSocket server: close what connections are left (code 1001, ``reason``),
        wait up to ``timeout`` s for them and their handlers, then drop those still open."""
        ws = self._ws
        if ws is None:
            return
        ws.close(close_connections=True, code=SHUTDOWN_CODE, reason=reason)
        try:
            await asyncio.wait_for(ws.wait_closed(), timeout)
        except TimeoutError:
            stuck = [c for c in ws.all_connections if not c.transport.is_closing()]
            if stuck:
                log.warning(
                    "shutting down: %d WebSocket connections did not close within %g s: dropped",
                    len(stuck),
                    self.config.shutdown_timeout,
                )
            for c in stuck:
                c.transport.abort()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ws.wait_closed(), ABORT_GRACE_S)

    async def serve_forever(
        self, stop_signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
    ) -> None:
        """Start (unless started), serve until a signal of ``stop_signals``, then :meth:`stop`."""
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in stop_signals:
            loop.add_signal_handler(sig, stop.set)
        try:
            if not self._started:
                await self.start()
            await stop.wait()
        finally:
            for sig in stop_signals:
                loop.remove_signal_handler(sig)
            await self.stop()

    # ------------------------------------------------------------------ stats -------------------
    def stats(self, session: str | None = None) -> dict[str, int | float]:
        """Counters of one session, or of the whole server (``session`` None)."""
        if session is not None:
            one = self.sessions[session].stats()
            pull = self._pulls.get(self.sessions[session])
            if pull is not None:
                one.update(pull.stats())
            one["osc_targets"] = len(self.config.osc_targets)
            one.update(self._access.session_stats(self.sessions[session]))
            need = self._admission.need(self.sessions[session])
            one["need_cores"], one["cpu_frame_ms"] = need.cores, need.frame_ms
            return one
        values: dict[str, int | float] = dict(self.counters)
        values["datagrams_rejected"] = self.counters["udp_rejected"]  # its name before revision 1
        values["protocol_revision"] = PROTOCOL_REVISION
        values["udp_receive_buffer"] = self._udp_buffer
        values["realtime_cores"] = self._admission.capacity
        values["realtime_need"] = sum(self._admission.need(s).cores for s in self.sessions.values())
        values["standby_pid"] = 0 if self._standby is None else self._standby.pid or 0
        drops = self._kernel_drops()
        if drops is not None:
            values["udp_kernel_drops"] = drops
        totals = dict.fromkeys(SUMMED, 0)
        for key, value in self._closed_totals.items():
            totals[key] = totals.get(key, 0) + value
        samples: list[float] = []
        for s in self.sessions.values():
            st = s.stats()
            for key in totals:
                totals[key] += int(st[key])
            samples.extend(s.latency_samples())
        values.update(totals)
        values["frames_rejected"] += self.counters["udp_rejected"] + self.counters["ws_rejected"]
        values["sessions"] = len(self.sessions)
        values["connections"] = len(self._connections)
        values["subscribers"] = sum(len(c.subscriptions) for c in self._connections.values())
        values["osc_datagrams"] = self._osc.datagrams_sent
        values["osc_errors"] = self._osc.send_errors + self._osc.frames_failed
        if samples:
            p50, p99 = np.percentile(samples, [50, 99])
            values["latency_p50_ms"], values["latency_p99_ms"] = float(p50), float(p99)
        else:
            values["latency_p50_ms"] = values["latency_p99_ms"] = float("nan")
        values["uptime_s"] = time.monotonic() - self._started_mono
        values.update(self._access.stats())
        return values

    def _kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on the UDP socket (None where the OS does not say)."""
        if self._udp_drops_at_close is not None or self._udp_socket is None:
            return self._udp_drops_at_close
        return kernel_drops(self._udp_socket)

    async def _log_stats_forever(self) -> None:
        while True:
            await asyncio.sleep(self.config.stats_interval)
            for session in list(self.sessions.values()):
                self._log_session_stats(session)
            log.info("server stats: %s", _fmt(self.stats()))

    def _log_session_stats(self, session: Session) -> None:
        logging.getLogger("mocaplabel.server.session").info(
            "session %s stats: %s", session.name, _fmt(session.stats())
        )

    # ------------------------------------------------------------------ publishing --------------
    def _on_labeled(self, session: Session, frame: LabeledFrame) -> None:
        if session.subscribers:
            publish(frame, session.subscribers.values())
        self._osc.publish(
            frame, session.units, session.subjects, self.config.osc_source_up or session.up
        )

    def _on_restarted(self, session: Session, event: Restarted) -> None:
        """Tell who asked for the session's events that its worker was replaced."""
        publish(event, [s for s in session.subscribers.values() if s.events])
        self._tell_owner(session, event)

    def _tell_owner(self, session: Session, msg: Message) -> None:
        """Send ``msg`` to the connection that opened ``session`` when its ``open`` asked for
        the session's events and it does not get them as a subscriber."""
        if not session.owner_events or session.owner is None:
            return
        conn = self._connections.get(session.owner)
        if conn is None:
            return
        sub = conn.subscriptions.get(session.name)
        if sub is not None and sub.events:
            return
        self._spawn(self._reply(conn, msg, session.owner_json))

    def _on_failed(self, session: Session, reason: str) -> None:
        if self.sessions.get(session.name) is not session:  # already closed: its end is told
            return
        self.counters["sessions_failed"] += 1
        error = Error(
            ErrorCode.INTERNAL, f"session {session.name!r} failed: {reason}", session=session.name
        )
        publish(error, session.subscribers.values())
        self._tell_owner(session, error)
        self._notify_closed(session, f"session failed: {reason}")
        self._forget(session, f"it failed: {reason}")
        self._spawn(session.close(self.config.shutdown_timeout))

    def _notify_closed(
        self,
        session: Session,
        reason: str,
        *,
        own: Subscriber | None = None,
        reply: Payload | None = None,
    ) -> None:
        """Send ``Closed`` to the session's subscribers as their last message and detach them.

        ``own``: the subscription of the connection that closed the session, which gets
        ``reply`` (its ``Closed`` reply, with the request's id) instead of the notice, so it
        receives ``closed`` once, after the frames queued for it."""
        others = [sub for sub in session.subscribers.values() if sub is not own]
        publish(Closed(session.name, reason), others, final=True)
        if own is not None and reply is not None:
            own.push_final(reply)
        for sub in list(session.subscribers.values()):
            for conn in self._connections.values():
                if conn.subscriptions.get(session.name) is sub:
                    del conn.subscriptions[session.name]
        session.subscribers.clear()

    def _forget(self, session: Session, why: str) -> None:
        """Take the session off the server (its name is free again) and remember ``why``."""
        pull = self._pulls.pop(session, None)
        if pull is not None:
            self._spawn(pull.stop())
        if self.sessions.get(session.name) is session:
            del self.sessions[session.name]
            self._osc.forget(session.name)
            values = session.stats()
            for key in SUMMED:
                self._closed_totals[key] = self._closed_totals.get(key, 0) + int(values[key])
        self._gone[session.name] = why
        self._gone.move_to_end(session.name)
        while len(self._gone) > CLOSED_NAMES_KEPT:
            self._gone.popitem(last=False)

    async def _close_abandoned(self, session: Session, reason: str) -> None:
        """Close a session nobody uses (the watchdog's verdict ``reason``) as a ``close``
        does: its accepted frames labeled and published, its subscribers told, its worker
        stopped."""
        if self.sessions.get(session.name) is not session or session.state != "open":
            return
        session.state = "closing"
        left = await session.drain(self.config.close_timeout)
        if self.sessions.get(session.name) is not session:  # it failed meanwhile
            return
        if left:
            reason += f"; {left} frames were not labeled within {self.config.close_timeout:g} s"
        self.counters["sessions_abandoned"] += 1
        log.warning("session %s closed: %s", session.name, reason)
        self._log_session_stats(session)
        self._notify_closed(session, reason)
        self._forget(session, f"it was closed ({reason})")
        await session.close(self.config.shutdown_timeout)

    async def _drop_session(self, session: Session, reason: str, timeout: float) -> None:
        self._forget(session, f"it was closed ({reason})")
        await session.close(timeout)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _no_session(self, name: str) -> str:
        """The message of an UNKNOWN_SESSION error about ``name``."""
        why = self._gone.get(name)
        return f"no session {name!r}: {why}" if why else f"no session {name!r}: open it first"

    # ------------------------------------------------------------------ UDP ---------------------
    def _on_datagram(self, data: bytes, addr: tuple[Any, ...], receive_us: int) -> None:
        self.counters["udp_datagrams"] += 1
        if self._stopping:
            return
        try:
            msg = codec.decode(data, max_bytes=self.config.max_datagram_bytes)
            if not isinstance(msg, Frame):
                raise ProtocolError(
                    ErrorCode.NOT_ALLOWED,
                    f"UDP carries only frame messages, got {type(msg).__name__}",
                )
            session = self.sessions.get(msg.session)
            if session is None:
                raise ProtocolError(ErrorCode.UNKNOWN_SESSION, self._no_session(msg.session))
            denied = self._access.check_datagram(session, msg.session, msg.token)
            if denied is not None:
                raise ProtocolError(ErrorCode.UNAUTHORIZED, denied, msg.seq)
            if not session.accepting:
                session.frames_rejected += 1
                raise ProtocolError(ErrorCode.NOT_ALLOWED, _not_accepting(session), msg.seq)
        except ProtocolError as exc:
            self.counters["udp_rejected"] += 1
            self._udp_log.warning("bad UDP datagram from %s:%s: %s", addr[0], addr[1], exc)
            return
        if not session.submit(msg, receive_us):
            self._udp_log.warning(
                "session %s: lossless queue full, UDP frame %d dropped", session.name, msg.seq
            )

    # ------------------------------------------------------------------ WebSocket ---------------
    def _connection_refusal(self, client: str) -> str | None:
        """Why a new connection of ``client`` is refused, or None."""
        if self._stopping:
            return SHUTDOWN_REASON
        if len(self._connections) >= self.config.max_connections:
            return f"too many connections (limit {self.config.max_connections})"
        mine = sum(1 for c in self._connections.values() if c.guard.client == client)
        return self._admission.connection_refusal(client, mine)

    async def _handle(self, ws: ServerConnection) -> None:
        unauthorized = self._access.authenticate(ws)
        if unauthorized is not None:  # nothing this connection sends is read
            with contextlib.suppress(ConnectionClosed, TimeoutError):
                await asyncio.wait_for(ws.send(codec.encode(unauthorized)), CLOSE_GRACE_S)
            await close_within(ws, UNAUTHORIZED_CODE, UNAUTHORIZED_REASON, CLOSE_GRACE_S)
            return
        client = client_of(ws.remote_address)
        refusal = self._connection_refusal(client)
        if refusal is not None:
            self.counters["ws_refused"] += 1
            with contextlib.suppress(ConnectionClosed, TimeoutError):
                error = codec.encode(Error(ErrorCode.OVERLOADED, refusal))
                await asyncio.wait_for(ws.send(error), CLOSE_GRACE_S)
            await close_within(ws, REFUSED_CODE, "overloaded", CLOSE_GRACE_S)
            return
        guard = ConnectionGuard(ws, client, self.config, self.counters)
        conn = _Connection(ws, next(self._conn_ids), guard)
        self._connections[conn.id] = conn
        self.counters["ws_connections_total"] += 1
        try:
            async for data in ws:
                if not await guard.begin_request():
                    break
                try:
                    await self._on_ws_message(conn, data, now_us())
                finally:
                    guard.end_request()
        except ConnectionClosed:
            pass
        finally:
            del self._connections[conn.id]
            for name, sub in conn.subscriptions.items():
                sub.cancel()
                session = self.sessions.get(name)
                if session is not None and session.subscribers.get(sub.id) is sub:
                    del session.subscribers[sub.id]
                self._drop_waiting(name, sub)
            conn.subscriptions.clear()

    async def _reply(self, conn: _Connection, msg: Message, as_json: bool) -> None:
        payload: Payload = encode_for(msg, _form(as_json))
        with contextlib.suppress(ConnectionClosed):
            await conn.guard.send(payload)

    async def _send_error(self, conn: _Connection, as_json: bool, error: Error) -> None:
        """Answer with ``error`` (logged, rate-limited); a connection over its budget of
        refused messages is then closed."""
        self.counters["ws_rejected"] += 1
        self._ws_log.info("connection %d: %s: %s", conn.id, error.code.name, error.message)
        await self._reply(conn, error, as_json)
        if conn.guard.refused_over_budget():
            await conn.guard.close_for_flooding(as_json, self._flood_log)

    async def _refuse(
        self, conn: _Connection, request: Message, as_json: bool, code: ErrorCode, message: str
    ) -> None:
        """Answer ``request`` with an error naming its session, its seq (a frame's) and id."""
        seq = request.seq if isinstance(request, Frame | LabeledFrame) else None
        error = Error(
            code,
            message,
            seq,
            getattr(request, "session", None),
            getattr(request, "id", None),
        )
        await self._send_error(conn, as_json, error)

    async def _on_ws_message(self, conn: _Connection, data: str | bytes, receive_us: int) -> None:
        self.counters["ws_messages"] += 1
        as_json = isinstance(data, str)
        try:
            if isinstance(data, str):
                msg = codec.decode_json(data, max_bytes=self.config.max_message_bytes)
            else:
                msg = codec.decode(data, max_bytes=self.config.max_message_bytes)
        except ProtocolError as exc:
            await self._send_error(conn, as_json, Error.from_exception(exc))
            return
        handler = self._HANDLERS.get(type(msg))
        if handler is None:
            await self._refuse(
                conn,
                msg,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"{type(msg).__name__} messages are sent by the server, not by clients",
            )
            return
        await handler(self, conn, msg, as_json, receive_us)

    async def _session_for(self, conn: _Connection, msg: Any, as_json: bool) -> Session | None:
        """The session ``msg`` names, once its ``open`` is answered; None (and the error sent)
        when there is none. While the session opens this waits, and the connection reads
        nothing else: its requests are answered in order, after ``opened``."""
        name: str = msg.session
        session = self.sessions.get(name)
        if session is not None and session.state == "opening" and not session.answered.is_set():
            await session.wait_answered()
            if self.sessions.get(name) is not session:
                session = None
        if self._stopping:
            await self._refuse(conn, msg, as_json, ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON)
            return None
        if session is None:
            await self._refuse(
                conn, msg, as_json, ErrorCode.UNKNOWN_SESSION, self._no_session(name)
            )
        return session

    def _owners_of(self, session: Session) -> set[int]:
        """The connections that own ``session``: its opener, and those that presented its
        token; a session is abandoned only once all of them are gone."""
        owners = self._access.owners(session)
        if session.owner is not None:
            owners.add(session.owner)
        return owners

    async def _may_act(
        self, conn: _Connection, session: Session, request: Frame | Reset | Close, as_json: bool
    ) -> bool:
        """True if ``conn`` may send ``request`` (a frame, reset or close) about ``session``:
        it owns it, or the request carries the session's token; else it is refused
        ``FORBIDDEN`` (and nothing else changes)."""
        what = TYPE_NAMES[type(request)]
        why = self._access.check_request(session, session.name, conn.id, request.token, what)
        if why is None:
            return True
        await self._refuse(conn, request, as_json, ErrorCode.FORBIDDEN, why)
        return False

    async def _ws_frame(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        frame: Frame = msg
        if self._stopping:
            await self._refuse(conn, frame, as_json, ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON)
            return
        session = self.sessions.get(frame.session)
        if session is None:
            await self._refuse(
                conn, frame, as_json, ErrorCode.UNKNOWN_SESSION, self._no_session(frame.session)
            )
            return
        if not await self._may_act(conn, session, frame, as_json):
            return
        if not session.accepting:
            session.frames_rejected += 1
            await self._refuse(conn, frame, as_json, ErrorCode.NOT_ALLOWED, _not_accepting(session))
            return
        try:
            await session.submit_wait(frame, receive_us)
        except SessionClosed as exc:
            await self._refuse(conn, frame, as_json, ErrorCode.NOT_ALLOWED, str(exc))

    async def _ws_open(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        error = self._check_open(msg, conn.guard.client)
        if error is not None:
            await self._send_error(conn, as_json, error)
            return
        cfg = self.config
        session = Session(
            msg,
            queue_size=cfg.lossless_queue,
            latency_window=cfg.latency_window,
            background_identify=cfg.background_identify,
            publish=self._on_labeled,
            failed=self._on_failed,
            restart=RestartPolicy(
                cfg.worker_restarts,
                cfg.worker_restart_window,
                cfg.snapshot_interval,
                cfg.worker_start_timeout,
                self._standby,
            ),
            restarted=self._on_restarted,
            owner=conn.id,
            owner_json=as_json,
        )
        # Registered at once (state "opening"): a second Open gets SESSION_EXISTS, frames wait,
        # other requests naming it wait for the reply. Opening takes seconds (a worker process
        # starts): it runs apart so this connection keeps reading.
        self.sessions[msg.session] = session
        waited = self._waiting_subs.pop(msg.session, {})
        session.subscribers.update(waited)
        session.waited = set(waited)
        self._access.register(session, conn.id)  # the opener owns it
        self._admission.opened(session, conn.guard.client)
        self._gone.pop(msg.session, None)
        if cfg.record_dir:
            self._start_recording(session, receive_us)
        start = asyncio.ensure_future(session.start(cfg.worker_start_timeout))
        self._starting[session] = start  # at once: a close read next must find it
        self._spawn(self._open_session(conn, session, start, as_json))

    def _check_open(self, msg: Open, client: str) -> Error | None:
        """The error reply for an Open that cannot start (``client`` sent it), or None."""
        name = msg.session

        def refuse(code: ErrorCode, message: str) -> Error:
            return Error(code, message, session=name, id=msg.id)

        if self._stopping:
            return refuse(ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON)
        if name in self.sessions:
            return refuse(
                ErrorCode.SESSION_EXISTS,
                f"session {name!r} is already open; close it first or pick another name",
            )
        if len(self.sessions) >= self.config.max_sessions:
            return refuse(
                ErrorCode.OVERLOADED, f"too many sessions (limit {self.config.max_sessions})"
            )
        if msg.labeler not in labeler_names():
            return refuse(
                ErrorCode.BAD_OPEN,
                f"unknown labeler {msg.labeler!r}; choose from: {', '.join(labeler_names())}",
            )
        if msg.source is not None:
            try:
                open_source(msg.source)  # the URL only: it connects once the session is open
            except MocapLabelError as exc:
                return refuse(ErrorCode.BAD_OPEN, f"cannot pull frames from {msg.source!r}: {exc}")
        refusal = self._admission.open_refusal(msg, client, self.sessions.values())
        if refusal is not None:
            return refuse(ErrorCode.OVERLOADED, f"cannot open session {name!r}: {refusal}")
        first = msg.first_points
        if first is None:
            return None
        visible = np.all(np.isfinite(first), axis=1)
        if not np.any(visible):
            return refuse(
                ErrorCode.BAD_OPEN,
                "first_points has no visible marker (every row is NaN): the labeler needs a "
                "labeled first frame",
            )
        infos, index = subject_infos(msg.labels)
        for info, idx in zip(infos, index, strict=True):
            seen = int(np.count_nonzero(visible[idx]))
            if seen < MIN_VISIBLE_MARKERS:
                return refuse(
                    ErrorCode.BAD_OPEN,
                    f"subject {info.name!r} has {seen} visible marker(s) in first_points; each "
                    f"subject needs at least {MIN_VISIBLE_MARKERS} (a row is visible when its "
                    "x, y and z are all finite)",
                )
        return None

    async def _open_session(
        self,
        conn: _Connection,
        session: Session,
        start: asyncio.Task[tuple[SubjectInfo, ...]],
        as_json: bool,
    ) -> None:
        """Wait for the worker's ``start``, answer the ``open``, let the requests that waited
        for it go, then let the frames go to the worker. A ``close`` while the worker starts
        cancels ``start`` (:meth:`_close_opening`, which then stops the worker): the ``open``
        is answered that the session was closed."""
        cfg = self.config
        name = session.name
        request: Open = session.open_msg
        try:
            try:
                subjects = await start
            except asyncio.CancelledError:
                # By a close (_close_opening), or the server stops (this task is cancelled).
                code, why = ErrorCode.BAD_OPEN, "it was closed while it started"
                if self._stopping:
                    code, why = ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON
                await self._refuse(
                    conn, request, as_json, code, f"cannot start session {name!r}: {why}"
                )
                if self._stopping:
                    raise
                return
            except Exception as exc:  # the worker failed, its labels are no names, no process
                if not isinstance(exc, MocapLabelError):
                    log.error("session %s: the labeling worker could not start", name, exc_info=exc)
                self.counters["sessions_failed"] += 1
                why = f"it could not open: {exc}"
                session.state = "closed"  # frames waiting for room are refused now
                session.frames_rejected += session.discard_waiting()  # they have no session
                self._wait_again(session)
                self._forget(session, why)
                if session.recorder is not None:
                    session.recorder.discard()
                await self._send_error(
                    conn,
                    as_json,
                    Error(
                        ErrorCode.BAD_OPEN,
                        f"cannot start session {name!r}: {exc}",
                        session=name,
                        id=request.id,
                    ),
                )
                session.answered.set()
                await session.close(cfg.shutdown_timeout)
                return
            finally:
                self._starting.pop(session, None)
            if self.sessions.get(name) is not session or session.state != "opening":
                # the worker died as it became ready, the session was closed as it became
                # ready (_close_opening stops the worker), or the server stops
                session.answered.set()
                code = ErrorCode.NOT_ALLOWED if self._stopping else ErrorCode.BAD_OPEN
                why = SHUTDOWN_REASON if self._stopping else self._gone.get(name, "it failed")
                await self._refuse(
                    conn, request, as_json, code, f"cannot start session {name!r}: {why}"
                )
                return
            self.counters["sessions_opened"] += 1
            token = self._access.session_token(session)
            await self._reply(conn, Opened(name, subjects, request.id, token), as_json)
            if session.state == "opening":
                session.state = "open"
            session.answered.set()
            await session.waiters_resumed()
            session.activate()
            if request.source is not None:
                self._pull(session, request.source)
            if self._standby is not None:
                self._standby.fill()
        finally:
            session.answered.set()

    def _pull(self, session: Session, url: str) -> None:
        """Pull ``session``'s frames from the source at ``url`` (``open`` with ``source``)."""
        pull = SourcePull(session, open_source(url, backoff=SERVER_BACKOFF))
        self._pulls[session] = pull
        pull.start()

    def _start_recording(self, session: Session, receive_us: int) -> None:
        """Record the session's ingest; a file that cannot be created is logged, not fatal."""
        path = ingest_path(self.config.record_dir, session.name, receive_us, self._recordings)
        self._recordings.add(path)
        try:
            session.recorder = IngestRecorder.open(path, session.open_msg, receive_us)
        except MocapLabelError as exc:
            log.error("session %s: not recording ingest: %s", session.name, exc)

    async def _ws_subscribe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        sub_msg: Subscribe = msg
        name = sub_msg.session
        waiting = self._waiting_subs.get(name, {})
        ending = name in self.sessions and self.sessions[name].state in ("closing", "closed")
        if sub_msg.wait and (name not in self.sessions or ending) and not self._stopping:
            subscribers = waiting  # the session's subscribers once it opens
        else:
            session = await self._session_for(conn, sub_msg, as_json)
            if session is None:
                return
            subscribers = session.subscribers
        reply = Subscribed(name, sub_msg.id)
        old = conn.subscriptions.get(name)
        if old is not None and old.format == sub_msg.format:
            old.events = bool(sub_msg.events)
            await self._reply(conn, reply, as_json)
            return
        if (
            old is None
            and subscribers is waiting
            and self._waits_of(conn) >= self.config.max_sessions
        ):
            await self._refuse(
                conn,
                sub_msg,
                as_json,
                ErrorCode.OVERLOADED,
                f"this connection already waits for {self.config.max_sessions} sessions not open "
                "yet (the server's max_sessions)",
            )
            return
        if old is None and len(subscribers) >= self.config.max_subscribers:
            await self._refuse(
                conn,
                sub_msg,
                as_json,
                ErrorCode.OVERLOADED,
                f"session {name!r} has too many subscribers (limit {self.config.max_subscribers})",
            )
            return
        if old is not None:
            old.cancel()
            subscribers.pop(old.id, None)
        sub = Subscriber(
            f"sub{next(self._sub_ids)}",
            name,
            sub_msg.format,
            conn.guard.send,
            self.config.subscriber_queue,
            events=bool(sub_msg.events),
        )
        # Registered before any await, so frames published from now on are queued for it; it
        # starts sending them once the reply is out: `subscribed` comes first.
        conn.subscriptions[name] = sub
        subscribers[sub.id] = sub
        if subscribers is waiting:
            self._waiting_subs[name] = waiting
        await self._reply(conn, reply, as_json)
        sub.start()

    async def _ws_unsubscribe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        name = msg.session
        sub = conn.subscriptions.get(name)
        if sub is not None and self._drop_waiting(name, sub):  # it waits for a session
            del conn.subscriptions[name]
            sub.cancel()
            return
        session = await self._session_for(conn, msg, as_json)
        if session is None:
            return
        sub = conn.subscriptions.pop(name, None)
        if sub is None:
            await self._refuse(
                conn,
                msg,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"this connection is not subscribed to {name!r}",
            )
            return
        sub.cancel()
        session.subscribers.pop(sub.id, None)

    def _waits_of(self, conn: _Connection) -> int:
        """How many sessions not open yet ``conn`` waits for (``subscribe`` with ``wait``)."""
        return sum(
            1
            for name, sub in conn.subscriptions.items()
            if sub.id in self._waiting_subs.get(name, {})
        )

    def _wait_again(self, session: Session) -> None:
        """The subscriptions that waited for ``session`` (``subscribe`` with ``wait``) wait
        again for the next session of its name: it never opened, so none of its frames came."""
        back = {i: sub for i, sub in session.subscribers.items() if i in session.waited}
        for i in back:
            del session.subscribers[i]
        if back and not self._stopping:
            self._waiting_subs.setdefault(session.name, {}).update(back)

    def _drop_waiting(self, name: str, sub: Subscriber) -> bool:
        """Forget ``sub`` if it waits for session ``name`` to open; True if it did."""
        waiting = self._waiting_subs.get(name, {})
        found = waiting.pop(sub.id, None) is not None
        if not waiting:
            self._waiting_subs.pop(name, None)
        return found

    def _description(self, session: Session, request_id: int | None) -> Description:
        return Description(session.name, session.rate, session.mode, session.subjects, request_id)

    async def _ws_describe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        session = await self._session_for(conn, msg, as_json)
        if session is not None:
            await self._reply(conn, self._description(session, msg.id), as_json)

    async def _ws_reset(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        session = await self._session_for(conn, msg, as_json)
        if session is None or not await self._may_act(conn, session, msg, as_json):
            return
        if session.state != "open":
            await self._refuse(conn, msg, as_json, ErrorCode.NOT_ALLOWED, _not_accepting(session))
            return
        try:
            await session.reset(self.config.worker_start_timeout)
        except (WorkerError, TimeoutError) as exc:
            await self._refuse(
                conn,
                msg,
                as_json,
                ErrorCode.INTERNAL,
                f"session {session.name!r} could not reset: {exc}",
            )

    async def _ws_close(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        request: Close = msg
        name = request.session
        opening = self.sessions.get(name)
        if opening is not None and not await self._may_act(conn, opening, request, as_json):
            return
        if opening is not None and not self._stopping:
            start = self._starting.get(opening)
            if start is not None and not start.done():  # its worker is still starting
                await self._close_opening(conn, opening, start, request, as_json)
                return
        session = await self._session_for(conn, request, as_json)
        if session is None:
            return
        if session.state != "open":
            await self._refuse(
                conn,
                request,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"session {name!r} is already closing",
            )
            return
        # No more frames; every frame accepted is labeled and published first.
        session.state = "closing"
        left = await session.drain(self.config.close_timeout)
        if self.sessions.get(name) is not session:  # it failed meanwhile: its subscribers know
            await self._refuse(
                conn, request, as_json, ErrorCode.INTERNAL, f"session {name!r} failed while closing"
            )
            return
        reason = f"closed by connection {conn.id}"
        if left:
            reason += f"; {left} frames were not labeled within {self.config.close_timeout:g} s"
        self._log_session_stats(session)
        reply = Closed(name, reason, request.id)
        own = conn.subscriptions.get(name)
        self._notify_closed(session, reason, own=own, reply=encode_for(reply, _form(as_json)))
        self._forget(session, f"it was closed ({reason})")
        # The reply goes after the frames queued for this connection; nothing else is read
        # meanwhile, so later replies cannot overtake it.
        if own is None or not await own.finish(self.config.shutdown_timeout):
            await self._reply(conn, reply, as_json)
        await session.close(self.config.shutdown_timeout)

    async def _close_opening(
        self,
        conn: _Connection,
        session: Session,
        start: asyncio.Task[Any],
        request: Close,
        as_json: bool,
    ) -> None:
        """``close`` of a session whose worker is still starting: at once, without waiting for
        the worker. The start is cancelled, the frames that waited are discarded, the ``open``
        is answered that the session was closed (before this reply: the replies about a
        session keep the order of its requests), then the worker is stopped."""
        name = session.name
        session.state = "closing"  # frames are refused from now on
        discarded = session.discard_waiting()
        session.frames_rejected += discarded
        reason = f"closed by connection {conn.id} before it opened"
        if discarded:
            many = discarded != 1
            reason += (
                f"; {discarded} frame{'s' if many else ''} that waited for it "
                f"{'were' if many else 'was'} discarded"
            )
        self._wait_again(session)
        self._forget(session, f"it was closed ({reason})")
        start.cancel()
        await asyncio.wait([start])  # cancelled (or, at the last moment, started)
        await session.answered.wait()  # _open_session answers the open
        self._log_session_stats(session)
        await self._reply(conn, Closed(name, reason, request.id), as_json)
        await session.close(self.config.shutdown_timeout)

    async def _ws_stats(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        request: GetStats = msg
        if request.session is not None and await self._session_for(conn, request, as_json) is None:
            return
        await self._reply(
            conn, Stats(request.session, self.stats(request.session), request.id), as_json
        )

    async def _ws_list_sessions(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        request: ListSessions = msg
        names = tuple(self.sessions)
        states = tuple(self.sessions[n].state for n in names)
        await self._reply(conn, Sessions(names, states, request.id), as_json)

    _HANDLERS: ClassVar[dict[type, Callable[..., Any]]] = {
        Frame: _ws_frame,
        Open: _ws_open,
        Subscribe: _ws_subscribe,
        Unsubscribe: _ws_unsubscribe,
        Describe: _ws_describe,
        Reset: _ws_reset,
        Close: _ws_close,
        GetStats: _ws_stats,
        ListSessions: _ws_list_sessions,
    }


def _not_accepting(session: Session) -> str:
    """Why ``session`` takes no frames (or resets) now."""
    if session.state == "closing":
        return f"session {session.name!r} is closing: it accepts no more frames"
    return f"session {session.name!r} has stopped (its labeling worker is gone)"


def _fmt(values: dict[str, int | float]) -> str:
    return " ".join(
        f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()
    )
