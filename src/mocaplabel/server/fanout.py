"""Fan-out of labeled frames to WebSocket subscribers, each behind its own bounded queue.

A :class:`Subscriber` owns a queue of encoded messages and a task that sends them one by one.
When the queue is full the oldest frame is dropped and counted, so a slow subscriber loses
frames but never slows the labeler or another subscriber (docs/design.md §3: drop, not block).
:func:`publish` encodes a frame once per wire format, whatever the number of subscribers.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import deque
from collections.abc import Awaitable, Callable, Iterable

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import Message

log = logging.getLogger("mocaplabel.server.fanout")

#: What a subscriber's connection sends: bytes (msgpack, binary frame) or str (JSON, text frame).
Payload = bytes | str
SendFn = Callable[[Payload], Awaitable[None]]


def encode_for(msg: Message, fmt: str) -> Payload:
    """``msg`` in the wire format ``fmt`` (``"msgpack"`` or ``"json"``)."""
    return codec.encode_json(msg) if fmt == "json" else codec.encode(msg)


class Subscriber:
    """One WebSocket subscription to one session.

    ``queue_size`` bounds the frames waiting to be sent; beyond it the oldest is dropped and
    counted in :attr:`dropped`. :attr:`sent` counts messages handed to the connection.
    ``events``: it also gets the session's events (revision 2), queued with its frames.
    """

    def __init__(
        self,
        sub_id: str,
        session: str,
        fmt: str,
        send: SendFn,
        queue_size: int,
        *,
        events: bool = False,
    ) -> None:
        self.id = sub_id
        self.session = session
        self.format = fmt
        #: the subscriber asked for the session's events (``restarted``) too
        self.events = events
        self.dropped = 0
        self.sent = 0
        self._send = send
        self._queue: deque[Payload] = deque()
        self._size = queue_size
        self._wake = asyncio.Event()
        self._closing = False
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start sending (frames pushed before are kept and sent first)."""
        self._task = asyncio.get_running_loop().create_task(
            self._run(), name=f"mocaplabel-subscriber-{self.id}"
        )

    @property
    def pending(self) -> int:
        return len(self._queue)

    def push(self, payload: Payload) -> None:
        """Queue one frame; drop the oldest if the queue is full."""
        if self._closing:
            return
        if len(self._queue) >= self._size:
            self._queue.popleft()
            self.dropped += 1
        self._queue.append(payload)
        self._wake.set()

    def push_final(self, payload: Payload) -> None:
        """Queue a last message (error, close notice) after everything queued; then stop."""
        self.push(payload)
        self._closing = True

    async def _run(self) -> None:
        try:
            while True:
                while not self._queue:
                    if self._closing:
                        return
                    self._wake.clear()
                    await self._wake.wait()
                payload = self._queue.popleft()
                await self._send(payload)
                self.sent += 1
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the connection went away: nothing more to send
            log.debug("subscriber %s of session %s stopped: %s", self.id, self.session, exc)
            self._queue.clear()
            self._closing = True

    async def finish(self, timeout: float) -> bool:
        """Send what is queued (up to ``timeout`` s), then stop the sender task. Returns False
        when not all of it was sent (the sender never started, or the time ran out)."""
        self._closing = True
        self._wake.set()
        task = self._task
        if task is None:
            return False
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout)
        except TimeoutError:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            return False
        return True

    def cancel(self) -> None:
        """Stop at once, discarding what is queued."""
        self._closing = True
        self._queue.clear()
        if self._task is not None:
            self._task.cancel()


def publish(msg: Message, subscribers: Iterable[Subscriber], *, final: bool = False) -> None:
    """Queue ``msg`` for every subscriber, encoded once per format (``final``: last message)."""
    cache: dict[str, Payload] = {}
    for sub in subscribers:
        payload = cache.get(sub.format)
        if payload is None:
            payload = cache[sub.format] = encode_for(msg, sub.format)
        if final:
            sub.push_final(payload)
        else:
            sub.push(payload)
