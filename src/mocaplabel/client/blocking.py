"""The blocking client: :class:`AsyncClient` driven by its own event loop in a background thread.

Every method runs the asynchronous one on that loop and waits for its result, so scripts and
notebooks (which may already run a loop of their own) use the same code without ``await``.

>>> with Client.connect("ws://127.0.0.1:7601") as client:              # doctest: +SKIP
...     client.open("take1", rate=120.0, labels=labels, first_points=first)
...     frames = client.subscribe("take1")
...     client.send(points)
...     result = frames.next(timeout=5)
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine, Iterator, Sequence
from types import TracebackType
from typing import Any, Literal, TypeVar

import numpy.typing as npt

from mocaplabel.errors import ClientError
from mocaplabel.protocol.messages import Closed, Description, Frame, Open, Opened, Restarted

from .results import LabeledResult
from .session import (
    DEFAULT_QUEUE,
    DEFAULT_TIMEOUT,
    DEFAULT_WS_URL,
    AsyncClient,
    ModelLike,
    PointsLike,
    Subscription,
    Transport,
)

T = TypeVar("T")


class _LoopThread:
    """An event loop running forever in a daemon thread."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self.loop.run_forever, name="mocaplabel-client-loop", daemon=True
        )
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, T], timeout: float | None = None) -> T:
        if threading.current_thread() is self._thread:  # pragma: no cover - misuse
            coro.close()
            raise ClientError("a blocking Client cannot be used from its own event loop")
        future = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return future.result(timeout)
        except BaseException:
            future.cancel()
            raise

    def stop(self) -> None:
        if self.loop.is_closed():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10.0)
        if not self._thread.is_alive():
            self.loop.close()


class BlockingSubscription:
    """A :class:`Subscription` as a plain iterator of :class:`LabeledResult`."""

    def __init__(self, sub: Subscription, runner: _LoopThread) -> None:
        self.subscription = sub
        self._run = runner.run

    @property
    def session(self) -> str:
        return self.subscription.session

    @property
    def dropped(self) -> int:
        return self.subscription.dropped

    @property
    def received(self) -> int:
        return self.subscription.received

    @property
    def closed_reason(self) -> str | None:
        return self.subscription.closed_reason

    @property
    def restarts(self) -> list[Restarted]:
        """The session's ``Restarted`` events so far (:attr:`Subscription.restarts`)."""
        return list(self.subscription.restarts)

    def __iter__(self) -> Iterator[LabeledResult]:
        return self

    def __next__(self) -> LabeledResult:
        try:
            return self._run(self.subscription.__anext__())
        except StopAsyncIteration:
            raise StopIteration from None

    def next(self, timeout: float | None = None) -> LabeledResult:
        """The next frame (:class:`ClientError` after ``timeout`` s or when ended)."""
        return self._run(self.subscription.next(timeout))

    def drain(self) -> list[LabeledResult]:
        """Every frame buffered now, without waiting."""
        return self._run(_call(self.subscription.drain))


async def _call(fn: Any) -> Any:
    return fn()


class Client:
    """Blocking twin of :class:`AsyncClient` (same arguments, same errors, no ``await``)."""

    def __init__(self, inner: AsyncClient, runner: _LoopThread) -> None:
        self.aio = inner
        self._runner = runner

    @classmethod
    def connect(
        cls,
        url: str = DEFAULT_WS_URL,
        *,
        udp: str | tuple[str, int] | None = None,
        transport: Transport | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        open_timeout: float = 10.0,
        token: str | None = None,
    ) -> Client:
        """Connect (see :meth:`AsyncClient.connect`; ``token`` default ``$MOCAPLABEL_TOKEN``)."""
        runner = _LoopThread()
        try:
            inner = runner.run(
                AsyncClient.connect(
                    url,
                    udp=udp,
                    transport=transport,
                    timeout=timeout,
                    open_timeout=open_timeout,
                    token=token,
                )
            )
        except BaseException:
            runner.stop()
            raise
        return cls(inner, runner)

    @property
    def url(self) -> str:
        return self.aio.url

    @property
    def connected(self) -> bool:
        return self.aio.connected

    @property
    def restarts(self) -> list[Restarted]:
        """Every ``Restarted`` event this connection received (:attr:`AsyncClient.restarts`)."""
        return list(self.aio.restarts)

    def open(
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
    ) -> Opened:
        """Open a session (see :meth:`AsyncClient.open`)."""
        return self._runner.run(
            self.aio.open(
                session,
                rate=rate,
                labels=labels,
                first_points=first_points,
                models=models,
                count=count,
                mode=mode,
                units=units,
                labeler=labeler,
                train_frames=train_frames,
                timeout=timeout,
            )
        )

    def open_message(self, msg: Open, *, timeout: float | None = None) -> Opened:
        return self._runner.run(self.aio.open_message(msg, timeout=timeout))

    def session_token(self, session: str | None = None) -> str | None:
        """The session's token (see :meth:`AsyncClient.session_token`)."""
        return self.aio.session_token(session)

    def attach(self, session: str, token: str) -> Description:
        """Act as the owner of a session opened elsewhere (see :meth:`AsyncClient.attach`)."""
        return self._runner.run(self.aio.attach(session, token))

    def send(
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
        """Send one frame (see :meth:`AsyncClient.send`); returns its ``seq``."""
        return self._runner.run(
            self.aio.send(
                points,
                session=session,
                seq=seq,
                source_frame=source_frame,
                source_time_us=source_time_us,
                track_ids=track_ids,
                transport=transport,
            )
        )

    def send_frame(self, frame: Frame, *, transport: Transport | None = None) -> None:
        self._runner.run(self.aio.send_frame(frame, transport=transport))

    def subscribe(
        self,
        session: str | None = None,
        format: Literal["msgpack", "json"] = "msgpack",
        *,
        maxsize: int = DEFAULT_QUEUE,
    ) -> BlockingSubscription:
        """Subscribe (see :meth:`AsyncClient.subscribe`); iterate the result."""
        sub = self._runner.run(self.aio.subscribe(session, format, maxsize=maxsize))
        return BlockingSubscription(sub, self._runner)

    def unsubscribe(self, session: str | None = None) -> None:
        self._runner.run(self.aio.unsubscribe(session))

    def describe(self, session: str | None = None) -> Description:
        return self._runner.run(self.aio.describe(session))

    def reset(self, session: str | None = None) -> None:
        self._runner.run(self.aio.reset(session))

    def close_session(self, session: str | None = None) -> Closed:
        return self._runner.run(self.aio.close_session(session))

    def stats(self, session: str | None = None) -> dict[str, int | float]:
        return self._runner.run(self.aio.stats(session))

    def list_sessions(self) -> dict[str, str]:
        return self._runner.run(self.aio.list_sessions())

    def close(self) -> None:
        """Close the connection and stop the background loop (idempotent)."""
        if not self._runner.loop.is_closed():
            try:
                self._runner.run(self.aio.close(), timeout=15.0)
            finally:
                self._runner.stop()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
