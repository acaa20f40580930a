"""What a client may rely on in a labeled frame (docs/protocol.md §3): every input point once,
model-filled markers without a point, the sender's track ids; and what an ``open`` needs."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    FLAG_MEASURED,
    FLAG_OCCLUDED,
    FLAG_RECOVERED,
    Error,
    Frame,
    LabeledFrame,
    Open,
    Opened,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.worker import result_problem
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, open_msg, running


async def test_every_point_appears_once_and_recovered_markers_have_no_point(scene: Scene) -> None:
    """Over a scene with occlusions and ghosts, sent with track ids: each input point is in
    exactly one point_index or unlabeled_index, a marker has a point exactly when measured,
    recovered markers have point_index -1 and a position, and unlabeled_ids are the sender's
    track_ids of the unlabeled points."""
    frames = range(1, 121)
    rng = np.random.default_rng(7)
    async with running() as server, client(server) as c:
        await c.send(open_msg(scene, "facts"))
        await c.expect(Opened)
        await c.send(Subscribe("facts"))
        await c.expect(Subscribed)
        sent: dict[int, Frame] = {}
        for t in frames:
            points = scene.frame(t).astype(np.float32)
            ids = rng.permutation(10_000)[: len(points)].astype(np.int32) + 500
            sent[t] = Frame("facts", t, points, source_frame=t, track_ids=ids)
            await c.send(sent[t])
        got = [await c.expect(LabeledFrame) for _ in frames]
        assert server.stats("facts")["frames_failed"] == 0
    recovered_seen = 0
    for frame in got:
        points, track_ids = sent[frame.seq].points, sent[frame.seq].track_ids
        assert track_ids is not None
        index = np.concatenate([s.point_index for s in frame.subjects])
        flags = np.concatenate([s.flags for s in frame.subjects])
        positions = np.concatenate([s.positions for s in frame.subjects])
        every = np.concatenate([index[index >= 0], frame.unlabeled_index])
        assert sorted(every.tolist()) == list(range(len(points)))
        measured = (flags & FLAG_MEASURED) != 0
        recovered = (flags & FLAG_RECOVERED) != 0
        np.testing.assert_array_equal(measured, index >= 0)
        np.testing.assert_array_equal(positions[measured], points[index[measured]])
        assert np.all(index[recovered] == -1)
        assert np.all(np.isfinite(positions[recovered]))
        hidden = (flags & FLAG_OCCLUDED) != 0
        assert np.all(np.isnan(positions[hidden])) and np.all(index[hidden] == -1)
        np.testing.assert_array_equal(frame.unlabeled_ids, track_ids[frame.unlabeled_index])
        np.testing.assert_array_equal(frame.unlabeled, points[frame.unlabeled_index])
        recovered_seen += int(np.count_nonzero(recovered))
    assert recovered_seen > 0  # the scene hides markers: the check above had work to do


@pytest.mark.parametrize(
    ("index", "unlabeled", "flags", "words"),
    [
        ([0, 0], [1], [2, 2], "once"),  # one point, two markers
        ([0, -1], [], [2, 1], "once"),  # point 1 lost
        ([0, -1], [1, 1], [2, 1], "once"),  # point 1 unlabeled twice
        ([0, 5], [1], [2, 2], "outside"),
        ([0, -1], [1], [2, 2], "measured without"),
        ([0, 1], [], [2, 4], "not measured"),  # a recovered marker with a point
        ([0, 1], [], [2, 6], "both measured and recovered"),
    ],
)
def test_a_labeler_result_that_breaks_the_promises_is_named(
    index: list[int], unlabeled: list[int], flags: list[int], words: str
) -> None:
    """The worker's check of each result (a broken one is counted as a failed frame)."""
    problem = result_problem(
        np.array(index, np.intp), np.array(unlabeled, np.intp), np.array(flags, np.uint8), 2
    )
    assert problem is not None and words in problem
    good = result_problem(
        np.array([1, -1]), np.array([0]), np.array([2, FLAG_RECOVERED], np.uint8), 2
    )
    assert good is None


async def test_each_subject_needs_two_visible_markers_in_the_first_frame(scene: Scene) -> None:
    """An open whose subject has one visible marker is BAD_OPEN naming it; with two visible
    markers (the rest absent) it opens."""
    base = open_msg(scene, "x")
    assert base.first_points is not None
    ben = np.array([label.startswith("Ben:") for label in base.labels])
    rows = np.flatnonzero(ben)

    def with_visible(name: str, k: int) -> Open:
        first = base.first_points.copy()  # type: ignore[union-attr]
        first[rows[k:]] = np.nan
        first[rows[k:][:1], 0] = 1.0  # a partly NaN row is absent too
        return Open(name, scene.rate, labels=base.labels, first_points=first, train_frames=12)

    async with running() as server, client(server) as c:
        await c.send(with_visible("one", 1))
        error = await c.expect(Error)
        assert error.code == ErrorCode.BAD_OPEN and error.session == "one"
        assert "'Ben' has 1 visible marker" in error.message and "at least 2" in error.message
        assert "one" not in server.sessions
        await c.send(with_visible("two", 2))
        opened = await c.expect(Opened)
        assert [s.name for s in opened.subjects] == ["Ada", "Ben"]
