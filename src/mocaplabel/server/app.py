"""The streaming server: UDP and WebSocket ingest, sessions, fan-out to subscribers and OSC.

One :class:`Server` holds everything (no global state: two servers in one process do not
interfere). ``await server.start()`` binds the sockets (port 0 = any free port; the bound ones
are :attr:`Server.udp_port` and :attr:`Server.ws_port`); ``await server.stop()`` shuts down
gracefully: ingest stops, in-flight frames finish and are published, subscribers get a close
reason, workers stop.

WebSocket messages are msgpack (binary frames) or JSON (text frames); replies use the format of
the request, labeled frames the format asked for in ``Subscribe``. Replies: ``Open`` →
``Opened`` once the labeling worker is ready; ``Subscribe`` → ``Subscribed``; ``Describe`` →
``Description``; ``Close`` → ``Closed`` (also sent to the session's subscribers); ``GetStats``
→ ``Stats``; ``Frame``, ``Unsubscribe`` and ``Reset`` → nothing unless wrong. ``Reset``
restarts the labeler from the session's labeled first frame once the frame in the worker is
done; frames waiting are discarded. Anything wrong → ``Error`` saying what. UDP datagrams carry
one msgpack ``Frame`` each; bad ones are counted and logged (rate-limited), never answered.

While a session starts (its worker loads, ~1 s) it already exists: a second ``Open`` gets
``SESSION_EXISTS``, ``Subscribe`` is accepted, frames get ``NOT_ALLOWED``. Sessions outlive the
connection that opened them (UDP senders need no connection): they end with ``Close``, when
their worker dies (subscribers get ``Error`` ``INTERNAL`` then ``Closed``) or with the server.
Sizes are bounded by :class:`~mocaplabel.server.config.ServerConfig`: sessions, connections,
subscribers per session, each subscriber's queue, each lossless queue, message and datagram
bytes (a WebSocket message over ``max_message_bytes`` gets ``TOO_LARGE``; one over twice that is
refused by the WebSocket layer, which closes the connection with code 1009).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import signal
import socket
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from mocaplabel.core.registry import labeler_names
from mocaplabel.errors import MocapLabelError, ProtocolError
from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Describe,
    Description,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Message,
    Open,
    Opened,
    Reset,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
)
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.fanout import Payload, Subscriber, encode_for, publish
from mocaplabel.server.logs import RateLimitedLog
from mocaplabel.server.osc_out import OscPublisher
from mocaplabel.server.recorder import IngestRecorder, ingest_path
from mocaplabel.server.session import Session, SessionClosed, now_us
from mocaplabel.server.worker import WorkerError

log = logging.getLogger("mocaplabel.server")

#: Close code and reason sent to WebSocket clients when the server stops.
SHUTDOWN_CODE = 1001
SHUTDOWN_REASON = "server shutting down"
#: Receive buffer asked for the UDP socket (the kernel may cap it at net.core.rmem_max).
UDP_RECEIVE_BUFFER = 4 * 1024 * 1024


class _Connection:
    """One WebSocket client: its socket and its subscriptions (session → subscriber)."""

    def __init__(self, ws: ServerConnection, conn_id: int) -> None:
        self.ws = ws
        self.id = conn_id
        self.subscriptions: dict[str, Subscriber] = {}


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: Server) -> None:
        self._server = server

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._server._on_datagram(data, addr, now_us())

    def error_received(self, exc: Exception) -> None:
        self._server._udp_log.warning("UDP socket error: %s", exc)


class Server:
    """The mocaplabel streaming server (see the module docstring for the message flow)."""

    def __init__(self, config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.sessions: dict[str, Session] = {}
        self._connections: dict[int, _Connection] = {}
        self._conn_ids = itertools.count(1)
        self._sub_ids = itertools.count(1)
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
        self._udp: asyncio.DatagramTransport | None = None
        self._ws: Any = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stats_task: asyncio.Task[None] | None = None
        self._started = False
        self._stopping = False
        self._stopped = asyncio.Event()
        self._started_mono = time.monotonic()
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "udp_datagrams",
                "datagrams_rejected",
                "ws_messages",
                "ws_rejected",
                "ws_connections_total",
                "ws_refused",
                "sessions_opened",
                "sessions_failed",
            ),
            0,
        )
        # Counters of sessions already closed, so server totals do not go backwards.
        self._closed_totals: dict[str, int] = {}

    # ------------------------------------------------------------------ life cycle --------------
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
        """Bind the UDP and WebSocket sockets, open the OSC output, start the stats log."""
        if self._started:
            raise RuntimeError("the server is already started")
        self._started = True
        cfg = self.config
        loop = asyncio.get_running_loop()
        await self._osc.start()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpProtocol(self), local_addr=(cfg.host, cfg.udp_port)
        )
        self._udp = transport
        with contextlib.suppress(OSError, AttributeError):  # best effort: absorb bursts
            transport.get_extra_info("socket").setsockopt(
                socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER
            )
        self._ws = await serve(
            self._handle,
            cfg.host,
            cfg.ws_port,
            max_size=cfg.max_message_bytes * 2,
            max_queue=64,
            compression=None,
        )
        if cfg.stats_interval > 0:
            self._stats_task = loop.create_task(self._log_stats_forever())
        log.info("serving on %s: UDP %d, WebSocket %d", cfg.host, self.udp_port, self.ws_port)

    async def stop(self, reason: str = SHUTDOWN_REASON) -> None:
        """Graceful shutdown: stop ingest, finish in-flight frames, close subscribers with
        ``reason``, stop the workers. Idempotent."""
        if self._stopping:
            await self._stopped.wait()
            return
        self._stopping = True
        cfg = self.config
        log.info("shutting down: %s", reason)
        if self._udp is not None:
            self._udp.close()
        if self._stats_task is not None:
            self._stats_task.cancel()
        for task in list(self._tasks):
            task.cancel()
        sessions = list(self.sessions.values())
        await asyncio.gather(*(s.drain(cfg.shutdown_timeout) for s in sessions))
        subs = [sub for s in sessions for sub in s.subscribers.values()]
        for session in sessions:
            self._log_session_stats(session)
            self._notify_closed(session, reason)
        await asyncio.gather(*(sub.finish(cfg.shutdown_timeout) for sub in subs))
        if self._ws is not None:
            self._ws.close(close_connections=True, code=SHUTDOWN_CODE, reason=reason)
        await asyncio.gather(*(self._drop_session(s.name) for s in sessions))
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._ws.wait_closed(), cfg.shutdown_timeout)
        self._osc.close()
        self._stopped.set()
        log.info("stopped")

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
            one["osc_targets"] = len(self.config.osc_targets)
            return one
        values: dict[str, int | float] = dict(self.counters)
        totals = dict.fromkeys(
            (
                "frames_in",
                "frames_labeled",
                "frames_skipped",
                "frames_dropped",
                "frames_rejected",
                "frames_failed",
            ),
            0,
        )
        for key, value in self._closed_totals.items():
            totals[key] = totals.get(key, 0) + value
        samples: list[float] = []
        for s in self.sessions.values():
            st = s.stats()
            for key in totals:
                totals[key] += int(st[key])
            samples.extend(s.latency_samples())
        values.update(totals)
        values["frames_rejected"] += (
            self.counters["datagrams_rejected"] + self.counters["ws_rejected"]
        )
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
        return values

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
        self._osc.publish(frame, session.units, session.subjects)

    def _on_failed(self, session: Session, reason: str) -> None:
        self.counters["sessions_failed"] += 1
        error = Error(
            ErrorCode.INTERNAL, f"session {session.name!r} failed: {reason}", session=session.name
        )
        publish(error, session.subscribers.values())
        self._notify_closed(session, f"session failed: {reason}")
        self._spawn(self._drop_session(session.name))

    def _notify_closed(self, session: Session, reason: str) -> None:
        """Send ``Closed`` to the session's subscribers as their last message and detach them."""
        publish(Closed(session.name, reason), session.subscribers.values(), final=True)
        for sub in list(session.subscribers.values()):
            for conn in self._connections.values():
                if conn.subscriptions.get(session.name) is sub:
                    del conn.subscriptions[session.name]
        session.subscribers.clear()

    async def _drop_session(self, name: str) -> None:
        session = self.sessions.pop(name, None)
        if session is None:
            return
        self._osc.forget(name)
        for key, value in session.stats().items():
            if key.startswith("frames_") and isinstance(value, int):
                self._closed_totals[key] = self._closed_totals.get(key, 0) + value
        await session.close(self.config.shutdown_timeout)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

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
                raise ProtocolError(
                    ErrorCode.UNKNOWN_SESSION, f"no session {msg.session!r}", msg.seq
                )
            if not session.accepting:
                session.frames_rejected += 1
                raise ProtocolError(
                    ErrorCode.NOT_ALLOWED,
                    f"session {msg.session!r} is not open yet (or closing)",
                    msg.seq,
                )
        except ProtocolError as exc:
            self.counters["datagrams_rejected"] += 1
            self._udp_log.warning("bad UDP datagram from %s:%s: %s", addr[0], addr[1], exc)
            return
        if not session.submit(msg, receive_us):
            self._udp_log.warning(
                "session %s: lossless queue full, UDP frame %d dropped", session.name, msg.seq
            )

    # ------------------------------------------------------------------ WebSocket ---------------
    async def _handle(self, ws: ServerConnection) -> None:
        if self._stopping or len(self._connections) >= self.config.max_connections:
            self.counters["ws_refused"] += 1
            with contextlib.suppress(ConnectionClosed):
                await ws.send(
                    codec.encode(
                        Error(
                            ErrorCode.OVERLOADED,
                            f"too many connections (limit {self.config.max_connections})"
                            if not self._stopping
                            else SHUTDOWN_REASON,
                        )
                    )
                )
                await ws.close(1013, "overloaded")
            return
        conn = _Connection(ws, next(self._conn_ids))
        self._connections[conn.id] = conn
        self.counters["ws_connections_total"] += 1
        try:
            async for data in ws:
                await self._on_ws_message(conn, data, now_us())
        except ConnectionClosed:
            pass
        finally:
            del self._connections[conn.id]
            for name, sub in conn.subscriptions.items():
                sub.cancel()
                session = self.sessions.get(name)
                if session is not None and session.subscribers.get(sub.id) is sub:
                    del session.subscribers[sub.id]
            conn.subscriptions.clear()

    async def _reply(self, conn: _Connection, msg: Message, as_json: bool) -> None:
        payload: Payload = encode_for(msg, "json" if as_json else "msgpack")
        with contextlib.suppress(ConnectionClosed):
            await conn.ws.send(payload)

    async def _error(
        self,
        conn: _Connection,
        as_json: bool,
        code: ErrorCode,
        message: str,
        seq: int | None = None,
        session: str | None = None,
    ) -> None:
        self.counters["ws_rejected"] += 1
        log.info("connection %d: %s: %s", conn.id, code.name, message)
        await self._reply(conn, Error(code, message, seq, session), as_json)

    async def _on_ws_message(self, conn: _Connection, data: str | bytes, receive_us: int) -> None:
        self.counters["ws_messages"] += 1
        as_json = isinstance(data, str)
        try:
            if isinstance(data, str):
                msg = codec.decode_json(data, max_bytes=self.config.max_message_bytes)
            else:
                msg = codec.decode(data, max_bytes=self.config.max_message_bytes)
        except ProtocolError as exc:
            await self._error(conn, as_json, exc.code, exc.message, exc.seq)
            return
        handler = self._HANDLERS.get(type(msg))
        if handler is None:
            await self._error(
                conn,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"{type(msg).__name__} messages are sent by the server, not by clients",
            )
            return
        await handler(self, conn, msg, as_json, receive_us)

    def _session_or_none(self, name: str) -> Session | None:
        return self.sessions.get(name)

    async def _ws_frame(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        frame: Frame = msg
        session = self.sessions.get(frame.session)
        if self._stopping:
            await self._error(
                conn, as_json, ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON, frame.seq, frame.session
            )
            return
        if session is None:
            await self._error(
                conn,
                as_json,
                ErrorCode.UNKNOWN_SESSION,
                f"no session {frame.session!r}: open it first",
                frame.seq,
                frame.session,
            )
            return
        if not session.accepting:
            session.frames_rejected += 1
            await self._error(
                conn,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"session {frame.session!r} is not open yet: wait for its opened reply",
                frame.seq,
                frame.session,
            )
            return
        try:
            await session.submit_wait(frame, receive_us)
        except SessionClosed as exc:
            await self._error(
                conn, as_json, ErrorCode.NOT_ALLOWED, str(exc), frame.seq, frame.session
            )

    async def _ws_open(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        error = self._check_open(msg)
        if error is not None:
            self.counters["ws_rejected"] += 1
            log.info("connection %d: %s: %s", conn.id, error.code.name, error.message)
            await self._reply(conn, error, as_json)
            return
        cfg = self.config
        session = Session(
            msg,
            queue_size=cfg.lossless_queue,
            latency_window=cfg.latency_window,
            background_identify=cfg.background_identify,
            publish=self._on_labeled,
            failed=self._on_failed,
        )
        # Registered at once (state "starting"): a second Open gets SESSION_EXISTS, Subscribe
        # is accepted, frames get NOT_ALLOWED until the worker is ready. Starting takes ~1 s:
        # it runs apart so this connection keeps reading.
        self.sessions[msg.session] = session
        self._spawn(self._start_session(conn, session, as_json, receive_us))

    def _check_open(self, msg: Open) -> Error | None:
        """The error reply for an Open that cannot start, or None."""
        name = msg.session
        if self._stopping:
            return Error(ErrorCode.NOT_ALLOWED, SHUTDOWN_REASON, session=name)
        if name in self.sessions:
            return Error(
                ErrorCode.SESSION_EXISTS,
                f"session {name!r} is already open; close it first or pick another name",
                session=name,
            )
        if len(self.sessions) >= self.config.max_sessions:
            return Error(
                ErrorCode.OVERLOADED,
                f"too many sessions (limit {self.config.max_sessions})",
                session=name,
            )
        first = msg.first_points
        if first is not None and not np.any(np.all(np.isfinite(first), axis=1)):
            return Error(
                ErrorCode.BAD_OPEN,
                "first_points has no visible marker (every row is NaN): the labeler needs a "
                "labeled first frame",
                session=name,
            )
        if msg.labeler not in labeler_names():
            return Error(
                ErrorCode.BAD_OPEN,
                f"unknown labeler {msg.labeler!r}; choose from: {', '.join(labeler_names())}",
                session=name,
            )
        return None

    async def _start_session(
        self, conn: _Connection, session: Session, as_json: bool, receive_us: int
    ) -> None:
        cfg = self.config
        name = session.name
        try:
            subjects = await session.start(cfg.worker_start_timeout)
        except WorkerError as exc:
            if self.sessions.get(name) is session:
                del self.sessions[name]
            self.counters["sessions_failed"] += 1
            self._notify_closed(session, f"session could not start: {exc}")
            await session.close(cfg.shutdown_timeout)
            await self._error(
                conn,
                as_json,
                ErrorCode.BAD_OPEN,
                f"cannot start session {name!r}: {exc}",
                session=name,
            )
            return
        if self.sessions.get(name) is not session or session.state != "open":
            await self._error(
                conn,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"session {name!r} was closed while it started",
                session=name,
            )
            return
        self.counters["sessions_opened"] += 1
        if cfg.record_dir:
            self._start_recording(session, receive_us)
        await self._reply(conn, Opened(name, subjects), as_json)

    def _start_recording(self, session: Session, receive_us: int) -> None:
        """Record the session's ingest; a file that cannot be created is logged, not fatal."""
        path = ingest_path(self.config.record_dir, session.name, receive_us)
        try:
            session.recorder = IngestRecorder.open(path, session.open_msg, receive_us)
        except MocapLabelError as exc:
            log.error("session %s: not recording ingest: %s", session.name, exc)

    async def _ws_subscribe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        sub_msg: Subscribe = msg
        name = sub_msg.session
        session = self.sessions.get(name)
        if session is None:
            await self._error(
                conn, as_json, ErrorCode.UNKNOWN_SESSION, f"no session {name!r}", session=name
            )
            return
        old = conn.subscriptions.get(name)
        if old is not None and old.format == sub_msg.format:
            await self._reply(conn, Subscribed(name), as_json)
            return
        if old is None and len(session.subscribers) >= self.config.max_subscribers:
            await self._error(
                conn,
                as_json,
                ErrorCode.OVERLOADED,
                f"session {name!r} has too many subscribers (limit {self.config.max_subscribers})",
                session=name,
            )
            return
        await self._reply(conn, Subscribed(name), as_json)
        if old is not None:
            old.cancel()
            session.subscribers.pop(old.id, None)
        sub = Subscriber(
            f"sub{next(self._sub_ids)}",
            name,
            sub_msg.format,
            conn.ws.send,
            self.config.subscriber_queue,
        )
        sub.start()
        conn.subscriptions[name] = sub
        session.subscribers[sub.id] = sub

    async def _ws_unsubscribe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        name = msg.session
        sub = conn.subscriptions.pop(name, None)
        if sub is None:
            await self._error(
                conn,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"this connection is not subscribed to {name!r}",
                session=name,
            )
            return
        sub.cancel()
        session = self.sessions.get(name)
        if session is not None:
            session.subscribers.pop(sub.id, None)

    async def _known(self, conn: _Connection, name: str, as_json: bool) -> Session | None:
        session = self.sessions.get(name)
        if session is None:
            await self._error(
                conn, as_json, ErrorCode.UNKNOWN_SESSION, f"no session {name!r}", session=name
            )
        elif session.state != "open":
            await self._error(
                conn,
                as_json,
                ErrorCode.NOT_ALLOWED,
                f"session {name!r} is not open yet",
                session=name,
            )
            return None
        return session

    def _description(self, session: Session) -> Description:
        return Description(session.name, session.rate, session.mode, session.subjects)

    async def _ws_describe(
        self, conn: _Connection, msg: Any, as_json: bool, receive_us: int
    ) -> None:
        session = await self._known(conn, msg.session, as_json)
        if session is not None:
            await self._reply(conn, self._description(session), as_json)

    async def _ws_reset(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        session = await self._known(conn, msg.session, as_json)
        if session is None:
            return
        try:
            await session.reset(self.config.worker_start_timeout)
        except (WorkerError, TimeoutError) as exc:
            await self._error(
                conn,
                as_json,
                ErrorCode.INTERNAL,
                f"session {session.name!r} could not reset: {exc}",
                session=session.name,
            )
            return

    async def _ws_close(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        name = msg.session
        session = self.sessions.get(name)
        if session is None:
            await self._error(
                conn, as_json, ErrorCode.UNKNOWN_SESSION, f"no session {name!r}", session=name
            )
            return
        reason = f"closed by connection {conn.id}"
        self._log_session_stats(session)
        self._notify_closed(session, reason)
        await self._drop_session(name)
        await self._reply(conn, Closed(name, reason), as_json)

    async def _ws_stats(self, conn: _Connection, msg: Any, as_json: bool, receive_us: int) -> None:
        name = msg.session
        if name is not None and name not in self.sessions:
            await self._error(
                conn, as_json, ErrorCode.UNKNOWN_SESSION, f"no session {name!r}", session=name
            )
            return
        await self._reply(conn, Stats(name, self.stats(name)), as_json)

    _HANDLERS: ClassVar[dict[type, Callable[..., Any]]] = {
        Frame: _ws_frame,
        Open: _ws_open,
        Subscribe: _ws_subscribe,
        Unsubscribe: _ws_unsubscribe,
        Describe: _ws_describe,
        Reset: _ws_reset,
        Close: _ws_close,
        GetStats: _ws_stats,
    }


def _fmt(values: dict[str, int | float]) -> str:
    return " ".join(
        f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()
    )
