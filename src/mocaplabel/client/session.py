"""The asyncio client: open sessions, send frames (WebSocket or UDP), subscribe, close.

One :class:`AsyncClient` is one WebSocket connection (plus, optionally, a UDP socket for
frames). A background task reads every message the server sends and hands it to whoever waits
for it: a request's reply (``opened``, ``subscribed``, ``description``, ``closed``,
``stats``, or the ``error`` that replaces it) or a :class:`Subscription`'s queue of labeled
frames. Errors, all in :mod:`mocaplabel.errors`: :class:`ConnectionRefused` (nothing listens,
bad URL, failed handshake), :class:`OpenRefused` (the server answered ``open`` with an error;
``code`` and ``message`` say why), :class:`ServerError` (any other error reply; an error about a
frame is raised by the next :meth:`AsyncClient.send`), :class:`ConnectionLost` (the connection
closed while in use), :class:`AccessDenied` (the server wants its token, or the session belongs
to another client) and :class:`ClientError` for a request without reply in time.

A server with a token (docs/security.md) wants it from every client: ``connect(..., token=)``,
by default ``$MOCAPLABEL_TOKEN``; sent in the handshake's ``Authorization`` header. The
session's own token, from its ``opened`` reply, then goes with every frame (UDP frames need it),
reset and close of the session; a program that reconnects, or another one acting for the
owner, uses it again with :meth:`AsyncClient.attach`.

>>> async with await AsyncClient.connect("ws://127.0.0.1:7601") as client:   # doctest: +SKIP
...     await client.open("take1", rate=120.0, labels=labels, first_points=first)
...     sub = await client.subscribe("take1")
...     await client.send(points)
...     result = await sub.next()
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections import deque
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Literal
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from mocaplabel.errors import (
    AccessDenied,
    ClientError,
    ConnectionLost,
    ConnectionRefused,
    FileFormatError,
    InputError,
    OpenRefused,
    ProtocolError,
    ServerError,
)
from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import MAX_DATAGRAM_BYTES, ErrorCode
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

from .results import LabeledResult
from .tokens import resolve_token

log = logging.getLogger("mocaplabel.client")

#: Default server addresses (``mocaplabel serve`` defaults).
DEFAULT_WS_URL = "ws://127.0.0.1:7601"
DEFAULT_UDP_PORT = 7600
#: Seconds to wait for a reply (an ``open`` starts a worker process: allow for a busy machine).
DEFAULT_TIMEOUT = 120.0
#: Labeled frames a subscription buffers before it drops its oldest.
DEFAULT_QUEUE = 4096
UINT32 = 2**32
#: Error codes of an access refusal (raised as :class:`AccessDenied`).
_ACCESS_CODES = (ErrorCode.UNAUTHORIZED, ErrorCode.FORBIDDEN)

Transport = Literal["ws", "udp"]
PointsLike = npt.ArrayLike
ModelLike = str | os.PathLike[str]


def now_us() -> int:
    """This machine's wall clock, microseconds since the Unix epoch."""
    return time.time_ns() // 1000


def parse_udp(target: str | tuple[str, int]) -> tuple[str, int]:
    """``udp://HOST:PORT``, ``HOST:PORT`` or ``(host, port)`` as ``(host, port)``."""
    if isinstance(target, tuple):
        host, port = target
    else:
        text = target[6:] if target.startswith("udp://") else target
        host, sep, port_text = text.rpartition(":")
        if not sep or not port_text.isdigit():
            raise InputError(f"a UDP target is udp://HOST:PORT or HOST:PORT, got {target!r}")
        port = int(port_text)
    if not 0 < int(port) < 65536:
        raise InputError(f"UDP port must be in 1..65535, got {port}")
    return str(host).strip("[]") or "127.0.0.1", int(port)


@dataclass
class _Waiter:
    kind: type
    session: str | None
    future: asyncio.Future[Message]
    request: str


class _UdpSender(asyncio.DatagramProtocol):
    def error_received(self, exc: Exception) -> None:
        log.debug("UDP send error: %s", exc)


@dataclass
class Subscription:
    """Labeled frames of one session, as an async iterator of :class:`LabeledResult`.

    Iteration ends when the session closes (:attr:`closed_reason` says why) or after
    :meth:`AsyncClient.unsubscribe`; it raises :class:`ConnectionLost` if the connection drops
    and :class:`ServerError` if the session fails on the server. Up to ``maxsize`` frames are
    buffered; beyond, the oldest is dropped and counted in :attr:`dropped`. :attr:`restarts`
    lists the ``Restarted`` events of the session (its labeling worker died and was replaced),
    in the order received: the labeled frames they announce follow them.
    """

    session: str
    format: str
    subjects: tuple[SubjectInfo, ...] = ()
    maxsize: int = DEFAULT_QUEUE
    received: int = 0
    dropped: int = 0
    closed_reason: str | None = None
    restarts: list[Restarted] = field(default_factory=list)
    _items: deque[LabeledResult] = field(default_factory=deque)
    _end: BaseException | None = None
    _done: bool = False
    _wake: asyncio.Event = field(default_factory=asyncio.Event)

    def _push(self, frame: LabeledFrame) -> None:
        if self._done:
            return
        self.received += 1
        if len(self._items) >= self.maxsize:
            self._items.popleft()
            self.dropped += 1
        self._items.append(LabeledResult.from_message(frame, self.subjects, now_us()))
        self._wake.set()

    def _finish(self, end: BaseException | None = None, reason: str | None = None) -> None:
        if self._done:
            return
        self._done = True
        self._end = end
        self.closed_reason = reason
        self._wake.set()

    @property
    def pending(self) -> int:
        """Frames received and not yet taken."""
        return len(self._items)

    def __aiter__(self) -> AsyncIterator[LabeledResult]:
        return self

    async def __anext__(self) -> LabeledResult:
        while not self._items:
            if self._done:
                if self._end is not None:
                    raise self._end
                raise StopAsyncIteration
            self._wake.clear()
            await self._wake.wait()
        return self._items.popleft()

    async def next(self, timeout: float | None = None) -> LabeledResult:
        """The next labeled frame; :class:`ClientError` after ``timeout`` seconds without one,
        or when the subscription has ended."""
        try:
            return await asyncio.wait_for(self.__anext__(), timeout)
        except TimeoutError:
            raise ClientError(
                f"no labeled frame of session {self.session!r} within {timeout:g} s"
            ) from None
        except StopAsyncIteration:
            raise ClientError(
                f"the subscription to {self.session!r} has ended ({self.closed_reason})"
            ) from None

    def drain(self) -> list[LabeledResult]:
        """Every frame buffered now, without waiting."""
        out = list(self._items)
        self._items.clear()
        return out


class AsyncClient:
    """A connection to a mocaplabel server (see the module docstring). Create it with
    :meth:`connect`; use it as ``async with``; :meth:`close` ends the connection (the server
    keeps sessions open until :meth:`close_session`)."""

    def __init__(
        self,
        ws: ClientConnection,
        url: str,
        *,
        udp: tuple[str, int] | None,
        transport: Transport,
        timeout: float,
    ) -> None:
        self.url = url
        self.udp_target = udp
        self.transport: Transport = transport
        self.timeout = timeout
        self.sessions: dict[str, tuple[SubjectInfo, ...]] = {}
        self.frames_sent = 0
        #: every ``Restarted`` event received on this connection (as a subscriber, or as the
        #: opener of the session), oldest first, at most the last 1,024
        self.restarts: deque[Restarted] = deque(maxlen=1024)
        self._ws = ws
        self._udp: asyncio.DatagramTransport | None = None
        self._waiters: list[_Waiter] = []
        self._subs: dict[str, Subscription] = {}
        self._seq: dict[str, int] = {}
        self._frame_errors: deque[ServerError] = deque(maxlen=64)
        self._tokens: dict[str, str] = {}  # session → its token (from opened, or attach)
        self._lost: ConnectionLost | None = None
        self._denied: AccessDenied | None = None  # the server refused this connection
        self._default_session: str | None = None
        self._reader = asyncio.get_running_loop().create_task(
            self._read_forever(), name="mocaplabel-client-reader"
        )

    # ------------------------------------------------------------------ connection ------------
    @classmethod
    async def connect(
        cls,
        url: str = DEFAULT_WS_URL,
        *,
        udp: str | tuple[str, int] | None = None,
        transport: Transport | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        open_timeout: float = 10.0,
        token: str | None = None,
    ) -> AsyncClient:
        """Connect to the server's WebSocket ``url`` (``ws://HOST:PORT``).

        ``udp`` (``udp://HOST:PORT``, ``HOST:PORT`` or a tuple) also opens a UDP socket to the
        server's UDP ingest; frames then go over UDP unless ``transport="ws"`` (frames over UDP
        get no error reply: the server counts bad ones). ``timeout``: seconds to wait for a
        reply. ``token``: the server's token (default ``$MOCAPLABEL_TOKEN``; ``""``: none). Raises
        :class:`ConnectionRefused` when nothing answers at ``url``; a server that wants another
        token refuses the connection, which the first request raises as :class:`AccessDenied`.
        """
        if transport not in (None, "ws", "udp"):
            raise InputError(f"transport must be 'ws' or 'udp', got {transport!r}")
        if transport == "udp" and udp is None:
            udp = (urlsplit(url).hostname or "127.0.0.1", DEFAULT_UDP_PORT)
        target = parse_udp(udp) if udp is not None else None
        secret = resolve_token(token)
        headers = {"Authorization": f"Bearer {secret}"} if secret is not None else None
        try:
            ws = await connect(
                url,
                max_size=None,
                open_timeout=open_timeout,
                compression=None,
                max_queue=None,
                additional_headers=headers,
            )
        except InvalidURI as exc:
            raise ConnectionRefused(f"{url!r} is not a WebSocket URL (ws://HOST:PORT)") from exc
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise ConnectionRefused(
                f"cannot connect to the mocaplabel server at {url}: {why or type(exc).__name__} "
                "(is 'mocaplabel serve' running there?)"
            ) from exc
        client = cls(
            ws,
            url,
            udp=target,
            transport=transport or ("udp" if target else "ws"),
            timeout=timeout,
        )
        if target is not None:
            try:
                client._udp, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                    _UdpSender, remote_addr=target
                )
            except OSError as exc:
                await client.close()
                raise ConnectionRefused(
                    f"cannot open UDP to {target[0]}:{target[1]}: {exc.strerror or exc}"
                ) from exc
        log.info("connected to %s", url)
        return client

    @property
    def connected(self) -> bool:
        """False once the connection closed (by either side)."""
        return self._lost is None and not self._reader.done()

    async def close(self) -> None:
        """Close the connection (idempotent). Subscriptions end; sessions stay open."""
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        with contextlib.suppress(Exception):
            await self._ws.close()
        if not self._reader.done():
            self._reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await self._reader
        self._fail_all(ConnectionLost("the client closed the connection"))

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    # ------------------------------------------------------------------ reading ---------------
    async def _read_forever(self) -> None:
        reason = "the server closed the connection"
        try:
            async for data in self._ws:
                try:
                    msg = codec.decode_json(data) if isinstance(data, str) else codec.decode(data)
                except ProtocolError as exc:
                    log.warning("undecodable message from the server: %s", exc)
                    continue
                self._dispatch(msg)
        except ConnectionClosed as exc:
            reason = f"the connection to {self.url} was lost ({exc})"
        except asyncio.CancelledError:
            reason = "the client closed the connection"
            raise
        finally:
            rcvd = self._ws.close_reason if self._ws.close_code is not None else None
            if rcvd:
                reason = f"{reason}: {rcvd}"
            self._fail_all(ConnectionLost(reason))

    def _fail_all(self, exc: ConnectionLost) -> None:
        if self._lost is None:
            self._lost = exc
        for w in self._waiters:
            if not w.future.done():
                w.future.set_exception(self._denied or ConnectionLost(f"{w.request}: {exc}"))
        self._waiters.clear()
        for sub in self._subs.values():
            sub._finish(self._denied or ConnectionLost(str(exc)))
        self._subs.clear()

    def _take(self, kind: type, session: str | None) -> _Waiter | None:
        for i, w in enumerate(self._waiters):
            if w.kind is kind and w.session == session and not w.future.done():
                return self._waiters.pop(i)
        return None

    def _dispatch(self, msg: Message) -> None:
        if isinstance(msg, LabeledFrame):
            sub = self._subs.get(msg.session)
            if sub is not None:
                sub._push(msg)
            return
        if isinstance(msg, Error):
            self._on_error(msg)
            return
        if isinstance(msg, Restarted):
            log.warning(
                "session %s: its labeling worker was restarted (%s): %d frames relabeled, %d lost",
                msg.session,
                msg.reason,
                msg.relabeled,
                msg.lost,
            )
            self.restarts.append(msg)
            sub = self._subs.get(msg.session)
            if sub is not None:
                sub.restarts.append(msg)
            return
        session = getattr(msg, "session", None)
        if isinstance(msg, Closed):
            sub = self._subs.pop(msg.session, None)
            if sub is not None:
                sub._finish(reason=msg.reason or "closed")
            self.sessions.pop(msg.session, None)
            self._tokens.pop(msg.session, None)
        waiter = self._take(type(msg), session)
        if waiter is not None:
            waiter.future.set_result(msg)
        elif not isinstance(msg, Closed):
            log.debug("unexpected %s from the server ignored", type(msg).__name__)

    def _on_error(self, err: Error) -> None:
        exc_type: type[ServerError] = AccessDenied if err.code in _ACCESS_CODES else ServerError
        if err.code == ErrorCode.UNAUTHORIZED and err.session is None:
            # The whole connection is refused (the server closes it): every request fails so.
            self._denied = AccessDenied(err.code, err.message)
            for w in self._waiters:
                if not w.future.done():
                    w.future.set_exception(self._denied)
            self._waiters.clear()
            return
        waiter: _Waiter | None = None
        if err.seq is None:
            for i, w in enumerate(self._waiters):
                if err.session is None or w.session == err.session:
                    waiter = self._waiters.pop(i)
                    break
        if waiter is not None:
            if waiter.kind is Opened and exc_type is ServerError:
                exc_type = OpenRefused
            waiter.future.set_exception(
                exc_type(err.code, err.message, session=err.session, seq=err.seq)
            )
            return
        exc = exc_type(err.code, err.message, session=err.session, seq=err.seq)
        sub = self._subs.get(err.session) if err.session is not None else None
        if err.seq is None and sub is not None and err.code == ErrorCode.INTERNAL:
            self._subs.pop(sub.session, None)
            sub._finish(exc)
            return
        log.warning("%s", exc)
        self._frame_errors.append(exc)

    async def _request(
        self, msg: Message, reply: type, session: str | None, timeout: float | None = None
    ) -> Any:
        self._check_alive()
        future: asyncio.Future[Message] = asyncio.get_running_loop().create_future()
        name = type(msg).__name__.lower()
        what = f"{name} {session!r}" if session is not None else name
        waiter = _Waiter(reply, session, future, what)
        self._waiters.append(waiter)
        try:
            await self._ws.send(codec.encode(msg))
        except ConnectionClosed as exc:
            self._discard(waiter)
            await self._closed(exc)
            raise ConnectionLost(f"{what}: the connection to {self.url} was lost") from exc
        wait = self.timeout if timeout is None else timeout
        try:
            return await asyncio.wait_for(asyncio.shield(future), wait)
        except TimeoutError:
            self._discard(waiter)
            raise ClientError(f"no reply to {what} from {self.url} within {wait:g} s") from None

    async def _closed(self, exc: ConnectionClosed) -> None:
        """The connection closed under a send: once what the server sent before is read,
        raise why it refused the connection, if it did."""
        await asyncio.wait([self._reader])
        if self._denied is not None:
            raise self._denied from exc

    def _discard(self, waiter: _Waiter) -> None:
        with contextlib.suppress(ValueError):
            self._waiters.remove(waiter)

    def _check_alive(self) -> None:
        if self._denied is not None:
            raise self._denied
        if self._lost is not None:
            raise ConnectionLost(str(self._lost))

    # ------------------------------------------------------------------ sessions --------------
    async def open(
        self,
        session: str,
        *,
        rate: float,
        labels: Sequence[str] | None = None,
        first_points: PointsLike | None = None,
        models: Sequence[ModelLike] = (),
        count: int = 1,
        mode: Literal["realtime", "lossless"] = "realtime",
        units: Literal["mm", "cm", "m"] = "mm",
        labeler: str = "online",
        train_frames: int = 50,
        timeout: float | None = None,
        events: bool = True,
        source: str | None = None,
    ) -> Opened:
        """Open a labeling session and wait until the server is ready for its frames.

        Either from a labeled first frame, ``labels`` (``Subject:Marker``) with
        ``first_points`` (L, 3) in ``units`` (NaN = absent), or from subject ``models``: model
        file paths or their JSON texts (``docs/model-format.md``), each standing for ``count``
        people. ``rate`` in Hz. ``events``: this connection gets the session's events
        (:attr:`restarts`) and, should the session fail, the error (raised by the next
        :meth:`send`), subscribed or not. ``source`` (a capture system's URL, e.g.
        ``qtm://HOST``): the server pulls the session's frames from it itself (protocol revision
        5). Returns the server's ``Opened`` (the subjects and
        their markers, the order of every labeled frame). Raises :class:`OpenRefused` when the
        server refuses.
        """
        texts = tuple(_model_text(m) for m in models)
        first = None if first_points is None else np.asarray(first_points, dtype=np.float32)
        msg = Open(
            session,
            float(rate),
            mode=mode,
            units=units,
            labels=tuple(labels or ()),
            first_points=first,
            models=texts,
            count=count,
            labeler=labeler,
            train_frames=train_frames,
            events=True if events else None,
            source=source,
        )
        opened: Opened = await self._request(msg, Opened, session, timeout)
        self._opened(opened)
        sub = self._subs.get(session)
        if sub is not None and not sub.subjects:
            sub.subjects = opened.subjects
        return opened

    async def open_message(self, msg: Open, *, timeout: float | None = None) -> Opened:
        """Open a session from a ready ``Open`` message (e.g. one read from a stream file)."""
        opened: Opened = await self._request(msg, Opened, msg.session, timeout)
        self._opened(opened)
        return opened

    def _opened(self, opened: Opened) -> None:
        """Remember a session this client opened: its subjects, and its token if it has one."""
        name = opened.session
        self.sessions[name] = opened.subjects
        self._default_session = name
        self._seq.setdefault(name, 0)
        if opened.token is not None:
            self._tokens[name] = opened.token
        else:
            self._tokens.pop(name, None)

    def session_token(self, session: str | None = None) -> str | None:
        """The token of a session (default: the last one opened), from its ``opened`` reply or
        :meth:`attach`; None when the server has no token. Keep it to act on the session from
        another connection (:meth:`attach`); it is a secret, like the server's token."""
        return self._tokens.get(self._session(session))

    async def attach(self, session: str, token: str) -> Description:
        """Act as the owner of ``session``, opened by another connection (this program before
        it reconnected, or another one), with the session's ``token`` (its ``opened`` carried
        it): this client's frames, resets and closes of it carry the token, which makes this
        connection an owner on the server. Returns the session's description (its subjects),
        and makes it the default session. A wrong token is refused at the first frame, reset or
        close (:class:`AccessDenied`)."""
        self._tokens[session] = token
        try:
            desc = await self.describe(session)
        except BaseException:
            self._tokens.pop(session, None)
            raise
        self._default_session = session
        self._seq.setdefault(session, 0)
        return desc

    def _session(self, session: str | None) -> str:
        name = session or self._default_session
        if name is None:
            raise InputError("no session: open one first or pass session=")
        return name

    async def send(
        self,
        points: PointsLike,
        *,
        session: str | None = None,
        seq: int | None = None,
        source_frame: int = -1,
        source_time_us: int = -1,
        track_ids: npt.ArrayLike | None = None,
        transport: Transport | None = None,
    ) -> int:
        """Send one frame of unlabeled points (N, 3) in session units; returns its ``seq``.

        ``session`` defaults to the last one opened; ``seq`` to one more than the previous
        frame sent to it (wrapping at 2³²). ``transport`` (``"ws"`` or ``"udp"``) overrides the
        client's. Over WebSocket this waits while the server applies backpressure (lossless
        mode). Raises :class:`ServerError` for an error the server reported about an earlier
        frame, :class:`ConnectionLost` when the connection is gone.
        """
        if self._frame_errors:
            raise self._frame_errors.popleft()
        self._check_alive()
        name = self._session(session)
        if seq is None:
            seq = self._seq.get(name, 0)
        self._seq[name] = (int(seq) + 1) % UINT32
        ids = None if track_ids is None else np.asarray(track_ids, dtype=np.int32)
        frame = Frame(
            name,
            int(seq),
            np.asarray(points, dtype=np.float32).reshape(-1, 3),
            source_frame=int(source_frame),
            source_time_us=int(source_time_us),
            track_ids=ids,
            token=self._tokens.get(name),
        )
        await self.send_frame(frame, transport=transport)
        return frame.seq

    async def send_frame(self, frame: Frame, *, transport: Transport | None = None) -> None:
        """Send a ready ``Frame`` message (see :meth:`send`); it goes with the session's token
        when this client knows it (a frame read from a file is given it)."""
        way = transport or self.transport
        token = self._tokens.get(frame.session)
        if token is not None and frame.token != token:
            frame = replace(frame, token=token)
        data = codec.encode(frame)
        if way == "udp":
            if self._udp is None:
                raise InputError("this client has no UDP target: connect(..., udp='HOST:PORT')")
            if len(data) > MAX_DATAGRAM_BYTES:
                raise InputError(
                    f"a frame of {frame.points.shape[0]} points is {len(data)} bytes, over the "
                    f"UDP limit of {MAX_DATAGRAM_BYTES}: send it over WebSocket"
                )
            self._udp.sendto(data)
        elif way == "ws":
            try:
                await self._ws.send(data)
            except ConnectionClosed as exc:
                await self._closed(exc)
                raise ConnectionLost(f"the connection to {self.url} was lost") from exc
        else:
            raise InputError(f"transport must be 'ws' or 'udp', got {way!r}")
        self.frames_sent += 1

    def frame_errors(self) -> list[ServerError]:
        """Errors the server reported about frames and not yet raised (and forget them)."""
        out = list(self._frame_errors)
        self._frame_errors.clear()
        return out

    async def subscribe(
        self,
        session: str | None = None,
        format: Literal["msgpack", "json"] = "msgpack",
        *,
        maxsize: int = DEFAULT_QUEUE,
        events: bool = True,
        wait: bool = False,
    ) -> Subscription:
        """Subscribe to a session's labeled frames (default: the last one opened), and with
        ``events`` to its events (:attr:`Subscription.restarts`). With ``wait`` a session not
        open yet is waited for (protocol revision 4): its frames come from its first, and
        :attr:`Subscription.subjects` stay empty until :meth:`describe` can answer."""
        name = self._session(session)
        sub = Subscription(name, format, self.sessions.get(name, ()), maxsize=maxsize)
        old = self._subs.get(name)
        self._subs[name] = sub
        try:
            await self._request(
                Subscribe(
                    name, format, events=True if events else None, wait=True if wait else None
                ),
                Subscribed,
                name,
            )
        except BaseException as exc:
            if self._subs.get(name) is sub:
                if old is not None:
                    self._subs[name] = old
                else:
                    del self._subs[name]
            if wait and isinstance(exc, ServerError) and "'wait'" in exc.message:
                raise ClientError(
                    f"the server at {self.url} cannot wait for a session not open yet (it "
                    "speaks protocol revision 3 or earlier; subscribe with wait needs 4): open "
                    f"{name!r} first, or update the server"
                ) from exc
            raise
        if old is not None:
            old._finish(reason="subscribed again")
        if not sub.subjects:
            try:
                sub.subjects = (await self.describe(name)).subjects
            except ServerError as exc:  # not open yet (wait), or closed meanwhile
                log.info("no description of %s yet: %s", name, exc)
        return sub

    async def unsubscribe(self, session: str | None = None) -> None:
        """Stop a subscription (its iteration ends after what is buffered)."""
        name = self._session(session)
        sub = self._subs.pop(name, None)
        if sub is None:
            raise InputError(f"not subscribed to {name!r}")
        sub._finish(reason="unsubscribed")
        self._check_alive()
        try:
            await self._ws.send(codec.encode(Unsubscribe(name)))
        except ConnectionClosed as exc:
            raise ConnectionLost(f"the connection to {self.url} was lost") from exc

    async def describe(self, session: str | None = None) -> Description:
        """The session's rate, mode and subjects."""
        name = self._session(session)
        desc: Description = await self._request(Describe(name), Description, name)
        self.sessions[name] = desc.subjects
        return desc

    async def reset(self, session: str | None = None) -> None:
        """Forget the session's tracking state (subjects are identified again)."""
        name = self._session(session)
        self._check_alive()
        try:
            await self._ws.send(codec.encode(Reset(name, token=self._tokens.get(name))))
        except ConnectionClosed as exc:
            await self._closed(exc)
            raise ConnectionLost(f"the connection to {self.url} was lost") from exc

    async def close_session(self, session: str | None = None) -> Closed:
        """Close a session on the server (its subscribers get ``closed``)."""
        name = self._session(session)
        closed: Closed = await self._request(
            Close(name, token=self._tokens.get(name)), Closed, name
        )
        self.sessions.pop(name, None)
        self._tokens.pop(name, None)
        if self._default_session == name:
            self._default_session = None
        return closed

    async def stats(self, session: str | None = None) -> dict[str, int | float]:
        """The server's counters for ``session``, or for the whole server when None."""
        reply: Stats = await self._request(GetStats(session), Stats, session)
        return dict(reply.values)

    async def list_sessions(self) -> dict[str, str]:
        """Every session the server holds, name -> state (``opening``, ``open``, ``closing``),
        in the order they were opened (protocol revision 6)."""
        reply: Sessions = await self._request(ListSessions(), Sessions, None)
        return dict(zip(reply.names, reply.states, strict=True))


def _model_text(model: ModelLike) -> str:
    """A model's JSON text: a path to a model file (read and checked), or the text itself."""
    if isinstance(model, str) and model.lstrip().startswith("{"):
        return model
    from mocaplabel.io.model import read_model

    path = Path(model)
    read_model(path)  # a clear FileFormatError for a missing or bad model file
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:  # pragma: no cover - read_model read it a moment ago
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
