"""Sequence numbers through a real server over UDP: a realtime session drops late and
duplicate frames and counts them; a lossless one labels every frame in the order received and
counts them the same way; wrapping past 2**32 - 1 is not a gap, a sender starting again from 0
is a restart, not a flood of late frames."""

from __future__ import annotations

import functools
import socket

import pytest

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    Frame,
    GetStats,
    LabeledFrame,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.app import Server
from mocaplabel.sim.scene import Scene
from tests.server.conftest import Client, client, open_msg, running, until

#: The order of issue 26 item 11: reordered (10 before 5 and 4) and duplicated (11) datagrams.
ARRIVALS = [1, 2, 3, 10, 5, 4, 11, 11, 12]


def _frame(scene: Scene, name: str, seq: int, t: int) -> Frame:
    return Frame(name, seq, scene.frame(t).astype("float32"), source_frame=t)


async def _send_one_by_one(
    server: Server, c: Client, name: str, scene: Scene, seqs: list[int], labeled: set[int]
) -> list[int]:
    """Send frames over UDP one at a time, each after the previous one was handled (labeled if
    its index is in ``labeled``, else only received), so the realtime session never skips one
    for being busy; the seqs of the labeled frames, in order."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got: list[int] = []
    try:
        for i, seq in enumerate(seqs):
            sock.sendto(
                codec.encode(_frame(scene, name, seq, i + 1)), ("127.0.0.1", server.udp_port)
            )
            if i in labeled:
                got.append((await c.expect(LabeledFrame)).seq)
            else:
                await until(functools.partial(_received, server, name, i + 1), "it came")
    finally:
        sock.close()
    return got


def _received(server: Server, name: str, n: int) -> bool:
    return server.stats(name)["frames_in"] == n


async def _stats(c: Client, name: str) -> dict[str, int | float]:
    await c.send(GetStats(name, id=7))
    stats = await c.expect(Stats)
    assert stats.id == 7
    return stats.values


async def _open(c: Client, scene: Scene, name: str, mode: str) -> None:
    await c.send(open_msg(scene, name, mode=mode))
    await c.expect(Opened)
    await c.send(Subscribe(name))
    await c.expect(Subscribed)


async def test_realtime_drops_late_and_duplicate_frames_and_counts_them(scene: Scene) -> None:
    """1, 2, 3, 10, 5, 4, 11, 11, 12: the tracker gets 1, 2, 3, 10, 11, 12; 5 and 4 are late,
    the second 11 a duplicate; 6 to 9 never came."""
    async with running() as server, client(server) as c:
        await _open(c, scene, "rt", "realtime")
        new = {0, 1, 2, 3, 6, 8}  # the arrivals of 1, 2, 3, 10, 11 and 12
        got = await _send_one_by_one(server, c, "rt", scene, ARRIVALS, new)
        values = await _stats(c, "rt")
    assert got == [1, 2, 3, 10, 11, 12]
    assert (values["frames_late"], values["frames_duplicate"]) == (2, 1)
    assert values["frames_missing"] == 4  # 6, 7, 8, 9
    assert values["frames_in"] == len(ARRIVALS) and values["frames_labeled"] == 6
    assert values["frames_skipped"] == 0
    total = server.stats()
    assert (total["frames_late"], total["frames_duplicate"], total["frames_missing"]) == (2, 1, 4)


async def test_lossless_labels_every_frame_in_the_order_received(scene: Scene) -> None:
    """The same arrivals in a lossless session: all nine labeled, as they came (the second 11
    too); counted late, duplicate and missing the same way."""
    async with running() as server, client(server) as c:
        await _open(c, scene, "ll", "lossless")
        got = await _send_one_by_one(server, c, "ll", scene, ARRIVALS, set(range(len(ARRIVALS))))
        values = await _stats(c, "ll")
    assert got == ARRIVALS
    assert (values["frames_late"], values["frames_duplicate"], values["frames_missing"]) == (
        2,
        1,
        4,
    )
    assert values["frames_labeled"] == len(ARRIVALS)


@pytest.mark.parametrize(
    ("seqs", "labeled", "counts"),
    [
        # wrapping past 2**32 - 1 is the next number, not a gap nor a late frame
        ([2**32 - 2, 2**32 - 1, 0, 1, 2**32 - 1], [2**32 - 2, 2**32 - 1, 0, 1], (0, 1, 0, 0)),
        # the sender starts again from 0: the first frame of the new sequence is taken as late,
        # the second confirms the restart, and it is followed from there
        ([5000, 5001, 0, 1, 2], [5000, 5001, 1, 2], (1, 0, 0, 1)),
    ],
)
async def test_wrapping_and_a_restarted_sender(
    scene: Scene, seqs: list[int], labeled: list[int], counts: tuple[int, ...]
) -> None:
    async with running() as server, client(server) as c:
        await _open(c, scene, "wrap", "realtime")
        got = await _send_one_by_one(
            server, c, "wrap", scene, seqs, {seqs.index(s) for s in labeled}
        )
        values = await _stats(c, "wrap")
    assert got == labeled
    keys = ("frames_late", "frames_duplicate", "frames_missing", "seq_restarts")
    assert tuple(values[k] for k in keys) == counts
