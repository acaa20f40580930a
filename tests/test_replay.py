"""Replay and record end to end on loopback: a shared recording replayed in lossless mode gives
the offline labels; a session's ingest recording replays exactly; record writes C3D and stream
files of the labeled output; the replay and record commands."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.cli import main
from mocaplabel.client import AsyncClient, LabeledResult
from mocaplabel.client.record import record_session
from mocaplabel.client.replay import (
    AccuracyMeter,
    ReplayPlan,
    load_replay,
    plan_from_scene,
    run_replay,
    session_name,
)
from mocaplabel.core.registry import make_labeler
from mocaplabel.core.tracks import UnlabeledTracker
from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import Recording, read, read_stream, write_c3d
from mocaplabel.protocol.messages import (
    FLAG_MEASURED,
    FLAG_RECOVERED,
    Description,
    LabeledFrame,
    Opened,
    messages_equal,
)
from mocaplabel.sim.scene import Scene
from tests.client.test_client import server_in_thread
from tests.conftest import require_shared
from tests.server.conftest import TRAIN, make_config, running, small_scene

SHARED_FILE = "cmu_02_05_punch_strike.c3d"


def _url(port: int) -> str:
    return f"ws://127.0.0.1:{port}"


def offline_labels(plan: ReplayPlan) -> list[tuple[np.ndarray, ...]]:
    """The online labeler in-process on the plan's frames: (point_index, positions, ids)."""
    msg = plan.open
    assert msg.first_points is not None
    labeler = make_labeler(msg.labeler)
    if msg.train_frames != 50:
        from dataclasses import replace

        from mocaplabel.core.online import OnlineLabeler

        assert isinstance(labeler, OnlineLabeler)
        labeler = OnlineLabeler(replace(labeler.params, train_frames=msg.train_frames))
    labeler.start(msg.labels, np.asarray(msg.first_points, dtype=np.float64), msg.rate)
    tracker = UnlabeledTracker()
    out: list[tuple[np.ndarray, ...]] = []
    for frame in plan.frames:
        pts = frame.points.astype(np.float64)
        r = labeler.label(pts)
        ids = tracker.update(pts[r.unlabeled])
        out.append((r.point_index.astype(np.int32), r.positions.astype(np.float32), ids))
    return out


def assert_same(a: LabeledResult, ref: tuple[np.ndarray, ...]) -> None:
    np.testing.assert_array_equal(a.point_index, ref[0])
    np.testing.assert_array_equal(a.positions, ref[1])
    np.testing.assert_array_equal(a.unlabeled_ids, ref[2])


def assert_results_equal(a: list[LabeledResult], b: list[LabeledResult]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.seq, x.source_frame, x.source_time_us) == (
            y.seq,
            y.source_frame,
            y.source_time_us,
        )
        np.testing.assert_array_equal(x.point_index, y.point_index)
        np.testing.assert_array_equal(x.positions, y.positions)
        np.testing.assert_array_equal(x.flags, y.flags)
        np.testing.assert_array_equal(x.unlabeled_ids, y.unlabeled_ids)
        np.testing.assert_array_equal(x.unlabeled_index, y.unlabeled_index)


async def test_shared_recording_replay_equals_offline_labels() -> None:
    """replay -> server -> subscriber, lossless, on 300 frames of a real recording: exactly the
    labels of the online labeler run in-process on the same (shuffled, float32) frames."""
    path = require_shared() / SHARED_FILE
    plan = load_replay(path, frames=(0, 300), mode="lossless", seed=4)
    assert plan.session == "cmu_02_05_punch_strike" and len(plan.frames) == 299
    first = read(path).frames(0, 1)
    assert set(plan.open.labels) == {
        x for x, k in zip(first.labels, first.labeled, strict=True) if k
    }
    got: list[LabeledResult] = []
    async with running() as server:
        report = await run_replay(plan, _url(server.ws_port), fast=True, check=True, collect=got)
    assert [r.seq for r in got] == list(range(299))
    for res, ref in zip(got, offline_labels(plan), strict=True):
        assert_same(res, ref)
    assert report.frames_sent == report.frames_labeled == report.frames_received == 299
    assert report.frames_skipped == report.frames_dropped == 0
    assert report.accuracy > 0.9 and report.real_points > 299 * 30
    assert "accuracy" in report.format()


async def test_ingest_recording_replays_exactly(tmp_path: Path) -> None:
    """A lossless session fed by a client, its ingest recorded by the server (record_dir);
    replaying the stream file sends the same frames and gives the same labeled frames. record
    meanwhile writes the labeled output to C3D and to a stream file."""
    scene = small_scene()
    plan = plan_from_scene(scene, "orig", mode="lossless", train_frames=TRAIN)
    plan = ReplayPlan(plan.source, plan.open, plan.frames[:50], plan.rate, plan.truth_labels,
                      plan.truth[:50] if plan.truth else None)  # fmt: skip
    c3d, labeled_stream = tmp_path / "out.c3d", tmp_path / "out.stream"
    original: list[LabeledResult] = []
    record_dir = tmp_path / "ingest"
    record_dir.mkdir()
    async with running(make_config(record_dir=str(record_dir))) as server:
        url = _url(server.ws_port)
        async with await AsyncClient.connect(url) as client:
            opened = await client.open_message(plan.open)
            sub = await client.subscribe("orig")
            recorders = [
                asyncio.create_task(record_session(url, "orig", out, frames=len(plan.frames)))
                for out in (c3d, labeled_stream)
            ]
            while (await client.stats("orig"))["subscribers"] < 3:
                await asyncio.sleep(0.02)
            for frame in plan.frames:
                await client.send_frame(frame)
            original = [await sub.next(timeout=60) for _ in plan.frames]
            summaries = await asyncio.gather(*recorders)
            await client.close_session("orig")  # the server finishes the recording
        (path,) = record_dir.glob("orig-*.stream")
        replayed = load_replay(path, session="again")
        assert replayed.session == "again" and len(replayed.frames) == len(plan.frames)
        for a, b in zip(replayed.frames, plan.frames, strict=True):
            assert messages_equal(a, b.__class__(**{**b.__dict__, "session": "again"}))
        assert replayed.send_times_us is not None and replayed.send_times_us[0] == 0
        again: list[LabeledResult] = []
        report = await run_replay(replayed, url, fast=True, check=True, collect=again)
    assert_results_equal(original, again)
    assert report.frames_labeled == len(plan.frames) and report.real_points == 0
    # record: C3D with the residual convention, and the labeled stream file
    assert all(s.frames == len(plan.frames) for s in summaries)
    rec = read(c3d)
    n = sum(len(s.markers) for s in opened.subjects)
    assert rec.labels[:n] == original[0].labels and rec.n_frames == len(plan.frames)
    assert all(x.startswith("*") for x in rec.labels[n:])
    flags = np.stack([r.flags for r in original])
    measured = (flags & FLAG_MEASURED) != 0
    recovered = ((flags & FLAG_RECOVERED) != 0) & ~measured
    assert np.all(rec.residuals[:, :n][measured] > 0)
    assert np.all(rec.residuals[:, :n][recovered] == 0)
    assert np.all(rec.residuals[:, :n][~measured & ~recovered] == -1)
    pos = np.stack([r.positions for r in original]).astype(np.float64)
    np.testing.assert_allclose(rec.positions[:, :n][measured], pos[measured], atol=1e-3)
    records = read_stream(labeled_stream)
    assert isinstance(records[0].message, Opened)
    assert isinstance(records[1].message, Description) and records[1].message.rate == scene.rate
    frames = [r.message for r in records[2:]]
    assert all(isinstance(f, LabeledFrame) for f in frames)
    assert all(messages_equal(f, r.message) for f, r in zip(frames, original, strict=True))


def test_replay_and_record_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = small_scene()
    labeled = tmp_path / "take.c3d"
    write_c3d(labeled, Recording(scene.labels, scene.truth[:80], scene.rate))
    with server_in_thread() as server:
        url = _url(server.ws_port)
        argv = ["replay", str(labeled), "--to", url, "--fast", "--check", "--quiet"]
        assert main([*argv, "--train-frames", str(TRAIN), "--ghosts", "1", "--noise", "0.5"]) == 0
        out = capsys.readouterr().out
        assert "sent 79, labeled 79" in out and "accuracy:" in out and "ghosts labeled" in out
        udp = f"udp://127.0.0.1:{server.udp_port}"
        argv = ["replay", str(labeled), "--to", udp, "--ws", url, "--speed", "4", "--quiet"]
        assert main([*argv, "--session", "paced", "--train-frames", str(TRAIN)]) == 0
        assert "session 'paced' (realtime)" in capsys.readouterr().out
        assert main(["record", "--session", "x", "-o", str(tmp_path / "o.trc")]) == 2
        assert "must end in .c3d or .stream" in capsys.readouterr().err
        assert main(["record", "--session", "nobody", "-o", str(tmp_path / "o.c3d"),
                     "--server", url, "--frames", "1"]) == 2  # fmt: skip
        assert "UNKNOWN_SESSION" in capsys.readouterr().err
        assert not (tmp_path / "o.c3d").exists()
    assert main(["replay", str(labeled), "--to", "tcp://x:1"]) == 2
    assert "--to must be udp://HOST:PORT or ws://HOST:PORT" in capsys.readouterr().err


async def test_loops_reset_tracking_and_label_every_pass() -> None:
    """Two lossless passes: the second, after a reset, labels exactly like the first."""
    scene = small_scene()
    plan = plan_from_scene(scene, "loop", mode="lossless", train_frames=TRAIN)
    plan = ReplayPlan(plan.source, plan.open, plan.frames[:30], plan.rate, plan.truth_labels,
                      plan.truth[:30] if plan.truth else None)  # fmt: skip
    got: list[LabeledResult] = []
    async with running() as server:
        report = await run_replay(
            plan, _url(server.ws_port), fast=True, loops=2, check=True, collect=got
        )
    assert report.loops == 2 and report.frames_sent == report.frames_labeled == 60
    assert [r.seq for r in got] == list(range(60))
    for a, b in zip(got[:30], got[30:], strict=True):
        np.testing.assert_array_equal(a.point_index, b.point_index)
        np.testing.assert_array_equal(a.positions, b.positions)
    assert report.accuracy > 0.9


async def test_replay_opens_from_model_files(tmp_path: Path) -> None:
    """--model: the session starts from subject model files (no labeled frame); every frame
    of the recording is sent and scored against its labels."""
    from mocaplabel.eval.run import models_from_truth
    from mocaplabel.io import write_model

    scene = small_scene()
    paths = []
    for model in models_from_truth(scene):
        paths.append(tmp_path / f"{model.name}.json")
        write_model(paths[-1], model)
    take = tmp_path / "take.c3d"
    write_c3d(take, Recording(scene.labels, scene.truth[:60], scene.rate))
    plan = load_replay(take, models=paths, mode="lossless")
    assert plan.open.models and not plan.open.labels and len(plan.frames) == 60
    async with running() as server:
        report = await run_replay(plan, _url(server.ws_port), fast=True, check=True)
    assert report.frames_labeled == 60 and report.accuracy > 0.8
    with pytest.raises(FileFormatError):
        load_replay(take, models=[tmp_path / "missing.json"])


def test_replay_input_errors(tmp_path: Path) -> None:
    scene = small_scene()
    unlabeled = tmp_path / "u.c3d"
    write_c3d(unlabeled, Recording(("*0", "*1"), scene.truth[:5, :2], scene.rate))
    with pytest.raises(InputError, match="no labeled"):
        load_replay(unlabeled)
    labeled_out = tmp_path / "labeled.stream"
    from mocaplabel.io import StreamWriter

    with StreamWriter(labeled_out) as w:
        w.write(Opened("s", ()))
    with pytest.raises(FileFormatError, match="not an ingest recording"):
        load_replay(labeled_out)
    with pytest.raises(InputError, match="exactly as recorded"):
        load_replay(labeled_out, noise_mm=1.0)
    with pytest.raises(FileFormatError, match="unsupported file type"):
        load_replay(tmp_path / "x.txt")
    assert session_name("my take #3: [final]") == "my_take_3_final"
    assert len(session_name("x" * 100).encode()) == 64


def test_accuracy_meter_counts_real_points_and_ghosts() -> None:
    scene: Scene = small_scene()
    plan = plan_from_scene(scene, "m")
    assert plan.truth is not None
    frame, truth = plan.frames[0], plan.truth[0]
    # A perfect answer: each marker takes its own point.
    point_index = np.full(scene.n_markers, -1, dtype=np.int32)
    real = np.flatnonzero(truth >= 0)
    point_index[truth[real]] = real
    from mocaplabel.protocol.messages import SubjectFrame

    m = scene.n_markers
    lf = LabeledFrame(
        "m", 0, 1, 0, 10, 20,
        (SubjectFrame("all", np.zeros((m, 3), np.float32), np.full(m, 2, np.uint8),
                      point_index, np.ones(m, np.float32)),),
        np.zeros((0, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32),
    )  # fmt: skip
    res = LabeledResult.from_message(lf, arrival_time_us=30)
    meter = AccuracyMeter(scene.labels)
    # The result names markers by index ("all:0"...): map them to the scene's order.
    meter._order, meter._order_for = np.arange(m), res.labels
    meter.update(res, truth)
    assert meter.correct == meter.real == real.size and meter.accuracy == 1.0
    assert meter.latency(0.5) == pytest.approx(0.02)
    assert frame.points.shape[0] == truth.size


async def test_a_lossless_replay_that_does_not_subscribe_counts_every_frame_labeled() -> None:
    """Without a subscription the replay cannot see the labeled frames: its report reads the
    session's stats once the lossless queue has been labeled to its end, so frames sent
    faster than they are labeled are all counted."""
    scene = small_scene()
    plan = plan_from_scene(scene, "nosub", mode="lossless", train_frames=TRAIN)
    async with running() as server:
        report = await run_replay(plan, _url(server.ws_port), speed=100.0)
    assert report.frames_sent == len(plan.frames)
    assert report.frames_labeled == report.frames_sent
