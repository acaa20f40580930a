"""Fan-out: a slow subscriber loses its oldest frames (counted) and never slows a fast one."""

from __future__ import annotations

import asyncio

import numpy as np

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import Closed, LabeledFrame, SubjectFrame
from mocaplabel.server.fanout import Payload, Subscriber, publish


def labeled(seq: int) -> LabeledFrame:
    subject = SubjectFrame(
        "Ada",
        np.full((2, 3), float(seq), np.float32),
        np.array([2, 2], np.uint8),
        np.array([0, 1], np.int32),
        np.ones(2, np.float32),
    )
    return LabeledFrame(
        "s",
        seq,
        seq,
        seq,
        0,
        1,
        (subject,),
        np.empty((0, 3), np.float32),
        np.empty(0, np.int32),
        np.empty(0, np.int32),
    )


async def test_slow_subscriber_drops_oldest_while_fast_gets_everything() -> None:
    fast_got: list[Payload] = []
    slow_got: list[Payload] = []
    gate = asyncio.Event()

    async def fast_send(p: Payload) -> None:
        fast_got.append(p)

    async def slow_send(p: Payload) -> None:
        await gate.wait()  # a client that does not read
        slow_got.append(p)

    fast = Subscriber("sub1", "s", "msgpack", fast_send, queue_size=4)
    slow = Subscriber("sub2", "s", "json", slow_send, queue_size=4)
    fast.start()
    slow.start()
    n = 50
    for seq in range(n):
        publish(labeled(seq), [fast, slow])
        await asyncio.sleep(0)  # the fast sender keeps up
    decoded = [codec.decode(p) for p in fast_got if isinstance(p, bytes)]
    assert [m.seq for m in decoded if isinstance(m, LabeledFrame)] == list(range(n))
    assert fast.dropped == 0
    # The slow one holds one frame in its send, 4 queued; everything older was dropped.
    assert slow.pending == 4
    assert slow.dropped == n - 1 - 4
    publish(Closed("s", "bye"), [fast, slow], final=True)
    gate.set()
    await slow.finish(5.0)
    await fast.finish(5.0)
    got = [codec.decode_json(p) for p in slow_got if isinstance(p, str)]
    assert [m.seq for m in got if isinstance(m, LabeledFrame)] == [0, *range(n - 3, n)]
    assert isinstance(got[-1], Closed) and len(got) == 5
    last = fast_got[-1]
    assert isinstance(last, bytes) and isinstance(codec.decode(last), Closed)
