"""Slots are not held forever: each connection's budgets and sends, and the sweep that closes
idle connections, drops connections that do not read and closes abandoned sessions.

:class:`ConnectionGuard` is one WebSocket connection's account: when it last sent a request,
whether a request of its is being handled, its two budgets (:mod:`mocaplabel.server.budget`:
every message, and messages refused with an ``error``), and its sends. Every message the
server sends it (replies, labeled frames) goes through :meth:`ConnectionGuard.send`, which
notes when a send started waiting: a WebSocket send waits while the connection's write buffer
is full, that is while the peer does not read. The WebSocket library's keepalive cannot see
such a peer (its ping waits behind the frames, and never times out), so the sweep does.

:class:`Watchdog` sweeps every few tenths of a second (a quarter of the shortest timeout, at
most a second, at least :data:`MIN_PERIOD_S`):

- a connection with no request for ``idle_timeout``, no request being handled, no
  subscription and no session it opened still open is closed, code :data:`IDLE_CODE`;
- a connection whose sends have waited ``send_timeout`` without one finishing is dropped (its
  TCP connection closed without a close handshake, which it would not read either): its
  subscriptions end, and the session's other subscribers go on;
- a session whose opening connection is gone, with no subscriber and no frame received for
  ``abandoned_timeout``, is closed (as a ``close`` does: frames accepted are labeled, a
  recording is finished) and its worker stopped. A session fed frames (a capture system over
  UDP needs no connection) or watched by a subscriber is not abandoned, whoever opened it.

It also has the server's :class:`~mocaplabel.server.admission.Admission` read the sessions'
CPU counters once a second.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import weakref
from collections.abc import Awaitable, Callable, Iterable, Mapping
from typing import Protocol

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import Error
from mocaplabel.server.admission import Admission
from mocaplabel.server.budget import TokenBucket
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.fanout import Payload, Subscriber, encode_for
from mocaplabel.server.logs import RateLimitedLog
from mocaplabel.server.session import Session

log = logging.getLogger("mocaplabel.server.watchdog")

#: Close code of an idle connection (normal closure: nothing was wrong, nothing is lost).
IDLE_CODE = 1000
#: Close code of a connection that spent its budget of refused requests (policy violation).
FLOOD_CODE = 1008
#: Close code of a connection refused at once (too many connections: try again later).
REFUSED_CODE = 1013
#: Seconds a close handshake the server starts may take before the connection is dropped.
CLOSE_GRACE_S = 2.0
#: Bounds of the sweep period, seconds.
MIN_PERIOD_S = 0.05
MAX_PERIOD_S = 1.0
#: Seconds between two readings of the sessions' CPU counters.
SAMPLE_PERIOD_S = 1.0
#: The longest close reason a close frame carries, UTF-8 bytes.
MAX_REASON_BYTES = 123
#: Server counters the guards and the watchdog add to (the server's ``stats``).
COUNTERS = (
    "ws_idle_closed",
    "ws_stalled_dropped",
    "ws_flood_closed",
    "ws_throttled",
    "sessions_abandoned",
)


def _reason(text: str) -> str:
    return text.encode()[:MAX_REASON_BYTES].decode(errors="ignore")


async def close_within(ws: ServerConnection, code: int, reason: str, grace: float) -> None:
    """Close ``ws`` (``code``, ``reason``); drop it if the close does not finish in ``grace``
    seconds (a peer that does not read never answers it)."""
    try:
        await asyncio.wait_for(ws.close(code, _reason(reason)), grace)
    except TimeoutError:
        ws.transport.abort()


class ConnectionGuard:
    """One connection's account (module docstring). ``client``: its client
    (:func:`~mocaplabel.server.admission.client_of`); ``counters``: the server's, to add to."""

    def __init__(
        self,
        ws: ServerConnection,
        client: str,
        config: ServerConfig,
        counters: dict[str, int],
        now: float | None = None,
    ) -> None:
        now = time.monotonic() if now is None else now
        self.ws = ws
        self.client = client
        self._config = config
        self._counters = counters
        self.last_request = now
        self.handling = 0
        self.requests = TokenBucket(config.ws_request_rate, config.ws_request_burst, now)
        self.refusals = TokenBucket(config.ws_refused_rate, config.ws_refused_burst, now)
        #: why the server ends this connection (None while it does not)
        self.ending: str | None = None
        self._sending = 0
        self._progress = now  # the last time a send finished, or the first one began waiting

    # ------------------------------------------------------------------ sends ------------------
    async def send(self, payload: Payload) -> None:
        """Send one message, noting how long the sends wait (:meth:`stalled`)."""
        if self._sending == 0:
            self._progress = time.monotonic()
        self._sending += 1
        try:
            await self.ws.send(payload)
        finally:
            self._sending -= 1
            self._progress = time.monotonic()

    def stalled(self, now: float) -> float:
        """Seconds the connection's sends have waited with none finishing (0: none waits)."""
        return now - self._progress if self._sending else 0.0

    # ------------------------------------------------------------------ requests ---------------
    async def begin_request(self) -> bool:
        """Before a message is handled: wait for the request budget (the connection is read no
        further meanwhile). False when the server is ending the connection."""
        if self.ending is not None:
            return False
        delay = self.requests.wait(time.monotonic())
        if delay > 0:
            self._counters["ws_throttled"] += 1
            await asyncio.sleep(delay)
        now = time.monotonic()
        self.requests.take(now)
        self.last_request = now
        self.handling += 1
        return self.ending is None

    def end_request(self) -> None:
        """After a message was handled (the idle time counts from here)."""
        self.handling -= 1
        self.last_request = time.monotonic()

    def refused_over_budget(self) -> bool:
        """Count a message answered with an error; True once the budget of refused messages
        is spent (the connection is then to be closed, :meth:`close_for_flooding`)."""
        return not self.refusals.take(time.monotonic()) and self.ending is None

    async def close_for_flooding(self, as_json: bool, flood_log: RateLimitedLog) -> None:
        """Tell the peer it sent too many refused messages (``OVERLOADED``), and close."""
        cfg = self._config
        why = (
            f"too many refused requests: {self.refusals.spent + self.refusals.refused} "
            f"answered with an error, over the budget of {cfg.ws_refused_rate:g} per second "
            f"and {cfg.ws_refused_burst} at once (ws_refused_rate, ws_refused_burst); "
            "closing the connection"
        )
        self.ending = why
        self._counters["ws_flood_closed"] += 1
        flood_log.warning("connection from %s: %s", self.client, why)
        error = encode_for(Error(ErrorCode.OVERLOADED, why), "json" if as_json else "msgpack")
        with contextlib.suppress(ConnectionClosed, TimeoutError):
            await asyncio.wait_for(self.ws.send(error), CLOSE_GRACE_S)
        await close_within(self.ws, FLOOD_CODE, "too many refused requests", CLOSE_GRACE_S)

    # ------------------------------------------------------------------ ends -------------------
    def drop(self, why: str) -> None:
        """End the connection at once, without a close handshake."""
        self.ending = why
        self.ws.transport.abort()

    async def close(self, code: int, why: str) -> None:
        """Close the connection (``code``, ``why``), dropping it if the close does not finish."""
        self.ending = why
        await close_within(self.ws, code, why, CLOSE_GRACE_S)


class WatchedConnection(Protocol):
    """What the watchdog reads of a server's connection."""

    @property
    def id(self) -> int: ...

    @property
    def guard(self) -> ConnectionGuard: ...

    @property
    def subscriptions(self) -> Mapping[str, Subscriber]: ...


CloseSession = Callable[[Session, str], Awaitable[None]]


def sweep_period(config: ServerConfig) -> float:
    """A quarter of the shortest timeout that is on, within the bounds."""
    timeouts = [
        t for t in (config.idle_timeout, config.send_timeout, config.abandoned_timeout) if t > 0
    ]
    return min(max(min(timeouts, default=MAX_PERIOD_S) / 4, MIN_PERIOD_S), MAX_PERIOD_S)


class Watchdog:
    """The sweep of one server (module docstring); ``counters``: the server's, to add to."""

    def __init__(
        self,
        config: ServerConfig,
        admission: Admission,
        counters: dict[str, int],
        owners: Callable[[Session], Iterable[int]] | None = None,
    ) -> None:
        self._config = config
        #: the connections that own a session: its opener, and (on a server with a token)
        #: those that presented its token
        self._owners = owners or (lambda s: () if s.owner is None else (s.owner,))
        self._admission = admission
        self._counters = counters
        self.period = sweep_period(config)
        self._tasks: set[asyncio.Task[None]] = set()
        # Each open session's quiet spell: since when, and its frames_in then.
        self._quiet: weakref.WeakKeyDictionary[Session, tuple[float, int]] = (
            weakref.WeakKeyDictionary()
        )
        self._sampled = -float("inf")

    async def run(
        self,
        connections: Callable[[], Iterable[WatchedConnection]],
        sessions: Callable[[], Mapping[str, Session]],
        close_session: CloseSession,
    ) -> None:
        """Sweep until cancelled; the closes it started are cancelled with it."""
        try:
            while True:
                await asyncio.sleep(self.period)
                self.sweep(time.monotonic(), list(connections()), sessions(), close_session)
        finally:
            for task in list(self._tasks):
                task.cancel()

    def sweep(
        self,
        now: float,
        connections: list[WatchedConnection],
        sessions: Mapping[str, Session],
        close_session: CloseSession,
    ) -> None:
        """One sweep at time ``now`` (monotonic seconds)."""
        cfg = self._config
        owners = {c for s in sessions.values() for c in self._owners(s)}
        for conn in connections:
            guard = conn.guard
            if guard.ending is not None:
                continue
            if cfg.send_timeout > 0 and guard.stalled(now) >= cfg.send_timeout:
                self._drop_stalled(conn)
            elif (
                cfg.idle_timeout > 0
                and guard.handling == 0
                and not conn.subscriptions
                and conn.id not in owners
                and now - guard.last_request >= cfg.idle_timeout
            ):
                self._close_idle(conn)
        if cfg.abandoned_timeout > 0:
            present = {conn.id for conn in connections}
            for session in list(sessions.values()):
                self._watch_session(session, now, present, close_session)
        if now - self._sampled >= SAMPLE_PERIOD_S:
            self._sampled = now
            self._admission.sample(sessions.values(), now)

    def _drop_stalled(self, conn: WatchedConnection) -> None:
        subs = ", ".join(f"{s.id} of session {s.session!r}" for s in conn.subscriptions.values())
        why = (
            f"it left what the server sent unread for {self._config.send_timeout:g} s "
            f"(send_timeout){'; subscriber ' + subs if subs else ''}"
        )
        self._counters["ws_stalled_dropped"] += 1
        log.warning("connection %d from %s dropped: %s", conn.id, conn.guard.client, why)
        conn.guard.drop(why)

    def _close_idle(self, conn: WatchedConnection) -> None:
        why = (
            f"idle for {self._config.idle_timeout:g} s (idle_timeout): no request, "
            "subscription or session"
        )
        self._counters["ws_idle_closed"] += 1
        log.info("connection %d from %s closed: %s", conn.id, conn.guard.client, why)
        self._spawn(conn.guard.close(IDLE_CODE, why))

    def _watch_session(
        self, session: Session, now: float, present: set[int], close_session: CloseSession
    ) -> None:
        if session.state != "open":
            self._quiet.pop(session, None)
            return
        attended = not present.isdisjoint(self._owners(session)) or bool(session.subscribers)
        seen = self._quiet.get(session)
        if attended or seen is None or seen[1] != session.frames_in:
            self._quiet[session] = (now, session.frames_in)
            return
        timeout = self._config.abandoned_timeout
        if now - seen[0] < timeout:
            return
        del self._quiet[session]
        why = (
            f"abandoned: the connection that opened it is gone, and it had no subscriber and "
            f"received no frame for {timeout:g} s (abandoned_timeout)"
        )
        self._spawn(close_session(session, why))

    def _spawn(self, coro: Awaitable[None]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
