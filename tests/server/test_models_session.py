"""A session opened from subject-model files (no labeled frame), over real loopback sockets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocaplabel.eval.run import models_from_truth
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Describe,
    Error,
    LabeledFrame,
    Open,
    Opened,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.labelers import WorkerSpec, build_labeler
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, flatten, frame_msg, running


def model_texts(scene: Scene) -> tuple[str, ...]:
    return tuple(json.dumps(m.to_dict()) for m in models_from_truth(scene))


@pytest.mark.parametrize("name", ["online", "online-v2"])
async def test_session_from_models_labels_like_the_core_offline(scene: Scene, name: str) -> None:
    """Open with models only; every lossless labeled frame equals the core's model start,
    for both online labelers."""
    texts = model_texts(scene)
    msg = Open("from-models", scene.rate, mode="lossless", models=texts, labeler=name)
    frames = range(1, 41)
    async with running() as server, client(server) as ctl:
        await ctl.send(msg)
        await ctl.send(Subscribe("from-models"))  # answered after opened
        opened = await ctl.expect(Opened)
        await ctl.expect(Subscribed)
        assert [s.name for s in opened.subjects] == list(scene.subjects)
        for t in frames:
            await ctl.send(frame_msg(scene, "from-models", t))
        got = [await ctl.expect(LabeledFrame) for _ in frames]
    spec = WorkerSpec("x", name, (), np.zeros((0, 3), np.float32), scene.rate, models=texts)
    labeler = build_labeler(spec)
    correct = total = 0
    for frame, t in zip(got, frames, strict=True):
        index, _ = flatten(frame)
        ref = labeler.label(scene.frame(t).astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(index, ref.point_index)
        truth = scene.frame_truth(t)
        real = np.flatnonzero(truth >= 0)
        correct += int(np.count_nonzero(index[truth[real]] == real))
        total += real.size
    assert correct / total > 0.95  # found by identification from the first frame on


async def test_bad_model_text_is_refused_and_count_names_instances(scene: Scene) -> None:
    """A model that is not a model gets BAD_OPEN naming the problem; count=2 gives Name_2."""
    (text, *_) = model_texts(scene)
    async with running() as server, client(server) as ctl:
        await ctl.send(Open("bad", scene.rate, models=('{"format": "nope"}',)))
        err = await ctl.expect(Error)
        assert err.code == ErrorCode.BAD_OPEN and "format" in err.message
        await ctl.send(Open("two", scene.rate, models=(text,), count=2))
        opened = await ctl.expect(Opened)
        name = json.loads(text)["name"]
        assert [s.name for s in opened.subjects] == [name, f"{name}_2"]


async def test_a_model_whose_names_cannot_travel_is_a_bad_open(scene: Scene) -> None:
    """A model subject named with a character the protocol forbids (a space) opens no session:
    the open is answered BAD_OPEN, and a request that waited gets UNKNOWN_SESSION."""
    texts = model_texts(scene)
    data = json.loads(texts[0])
    data["name"] = "Ada Lovelace"
    msg = Open("bad-names", scene.rate, models=(json.dumps(data), *texts[1:]), id=1)
    async with running() as server, client(server) as ctl:
        await ctl.send(msg)
        await ctl.send(Describe("bad-names", id=2))
        error = await ctl.expect(Error)
        assert (error.code, error.id) == (ErrorCode.BAD_OPEN, 1)
        assert "Ada Lovelace" in error.message
        waited = await ctl.expect(Error)
        assert (waited.code, waited.id) == (ErrorCode.UNKNOWN_SESSION, 2)
        assert "bad-names" not in server.sessions
