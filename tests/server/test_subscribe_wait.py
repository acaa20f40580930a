"""subscribe with wait (revision 4): a subscription made before its session exists gets the
session's frames from its first; one given up before the session opens leaves nothing behind."""

from __future__ import annotations

from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Error,
    GetStats,
    LabeledFrame,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
    Unsubscribe,
)

from .conftest import client, frame_msg, open_msg, running, small_scene


async def test_a_waiting_subscription_gets_the_first_frame() -> None:
    scene = small_scene()
    async with running() as server, client(server) as watcher, client(server) as feeder:
        await watcher.send(Subscribe("later"))
        refused = await watcher.expect(Error)
        assert refused.code == ErrorCode.UNKNOWN_SESSION  # without wait: as before
        await watcher.send(Subscribe("later", wait=True, id=7))
        assert (await watcher.expect(Subscribed)).id == 7
        await feeder.send(open_msg(scene, "later"))
        await feeder.expect(Opened)
        for t in range(1, 4):
            await feeder.send(frame_msg(scene, "later", t))
        got = [await watcher.expect(LabeledFrame) for _ in range(3)]
        assert [f.source_frame for f in got] == [1, 2, 3]


async def test_a_waiting_subscription_given_up_leaves_no_subscriber() -> None:
    scene = small_scene()
    async with running() as server, client(server) as feeder:
        async with client(server) as gone:
            await gone.send(Subscribe("s", wait=True))
            await gone.expect(Subscribed)
        async with client(server) as undone:
            await undone.send(Subscribe("s", wait=True))
            await undone.expect(Subscribed)
            await undone.send(Unsubscribe("s"))
            await feeder.send(open_msg(scene, "s"))
            await feeder.expect(Opened)
            await feeder.send(GetStats("s"))
            stats = await feeder.expect(Stats)
            assert stats.values["subscribers"] == 0
            await feeder.send(GetStats(None))
            assert (await feeder.expect(Stats)).values["protocol_revision"] >= 4
