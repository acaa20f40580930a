"""Identification in a worker process of its own, for real: jobs, failures, a labeler using it,
and server sessions that do (realtime) and do not (lossless) start one."""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.core.background import FitJob, Fitted, IdentifyJob
from mocaplabel.core.identify import Identification
from mocaplabel.core.model import SubjectModel
from mocaplabel.core.online import OnlineLabeler
from mocaplabel.eval.run import models_from_truth
from mocaplabel.protocol.messages import (
    LabeledFrame,
    Open,
    Opened,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.children import WorkerError
from mocaplabel.server.identifier import ProcessIdentifier
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.server.conftest import client, frame_msg, make_config, running, until

WAIT_S = 60.0  #: how long a test waits for a result (a deadline, not a timed assertion)


@pytest.fixture(scope="module")
def three() -> Scene:
    return synthetic_scene(3, n_frames=240, seed=5)


def job_for(models: tuple[SubjectModel, ...], pts: np.ndarray, tag: int) -> IdentifyJob:
    return IdentifyJob(
        tag=tag,
        models=models,
        looked=tuple(range(len(models))),
        points=pts,
        params=None,
        exclude=np.zeros(pts.shape[0], dtype=bool),
        wanted=tuple(np.ones(m.n_markers, dtype=bool) for m in models),
        known=tuple(None for _ in models),
    )


def wait_result(ident: ProcessIdentifier) -> tuple[int, Identification]:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        back = ident.poll()
        if back is not None:
            return back
        time.sleep(0.005)
    raise AssertionError("no result within the deadline")


def same_as_in_process(
    ident: ProcessIdentifier, models: tuple[SubjectModel, ...], pts: np.ndarray, tag: int
) -> Identification:
    """Submit a job for ``models`` on ``pts``; assert its result is what it gives here."""
    ident.submit(job_for(models, pts, tag))
    back, got = wait_result(ident)
    assert back == tag
    ref = job_for(models, pts, tag).run()
    for a, b in zip(got.subjects, ref.subjects, strict=True):
        np.testing.assert_array_equal(a.assign, b.assign)
    return got


def test_a_job_in_the_worker_gives_what_it_gives_in_process(three: Scene) -> None:
    """Same assignment as running the job here; new models (another tuple) are used by the
    next job; poll() does not wait."""
    models = tuple(models_from_truth(three))
    pts = three.frame(3)
    with ProcessIdentifier.start() as ident:
        assert ident.poll() is None
        got = same_as_in_process(ident, models, pts, 1)
        assert all(s.n_found > 0.9 * m.n_markers for s, m in zip(got.subjects, models, strict=True))
        flipped = models[::-1]
        ident.submit(job_for(flipped, pts, 2))
        tag, got = wait_result(ident)
        assert tag == 2 and [s.name for s in got.subjects] == [m.name for m in flipped]


def test_models_prepared_before_the_first_job_serve_it(three: Scene) -> None:
    """prepare() sends the models at once (the worker builds their tables); the job that
    follows names the same tuple and gives what it gives in process; so does a tuple with one
    model changed (the others go as indices into the last one); a closed end refuses."""
    models = tuple(models_from_truth(three))
    pts = three.frame(7)
    ident = ProcessIdentifier.start()
    with ident:
        ident.prepare(models, None)
        assert ident.poll() is None  # nothing comes back for the models
        same_as_in_process(ident, models, pts, 3)
        mixed = (models[2], models[0].renamed("Other"), models[1])
        ident.prepare(mixed, None)
        got = same_as_in_process(ident, mixed, pts, 4)
        assert [s.name for s in got.subjects] == [models[2].name, "Other", models[1].name]
    with pytest.raises(WorkerError, match="closed"):
        ident.prepare(models, None)


def test_a_failing_job_is_reported_and_the_worker_goes_on(three: Scene) -> None:
    """A job identify() refuses comes back as WorkerError naming the error; the next job runs."""
    models = tuple(models_from_truth(three))
    pts = three.frame(3)
    with ProcessIdentifier.start() as ident:
        bad = job_for(models, pts, 5)
        bad = IdentifyJob(**{**bad.__dict__, "exclude": np.zeros(2, dtype=bool)})
        ident.submit(bad)
        deadline = time.monotonic() + WAIT_S
        with pytest.raises(WorkerError, match=r"job 5 failed: InputError: exclude must be"):
            while time.monotonic() < deadline:
                ident.poll()
                time.sleep(0.005)
        ident.submit(job_for(models, pts, 6))
        assert wait_result(ident)[0] == 6


def wait_fitted(ident: ProcessIdentifier) -> Fitted:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        back = ident.fitted()
        if back is not None:
            return back
        time.sleep(0.005)
    raise AssertionError("no fit within the deadline")


def test_a_model_fitted_in_the_worker_is_the_one_fitted_here(three: Scene) -> None:
    """A FitJob comes back as the model it gives in process, beside an identification job
    whose result still reaches poll(); a fit that cannot be made comes back with its reason."""
    models = tuple(models_from_truth(three))
    cols = [i for i, x in enumerate(three.labels) if x.startswith(models[0].name + ":")]
    window = three.truth[:120, cols]
    job = FitJob(7, 0, window, tuple(models[0].markers), models[0].name, three.rate)
    with ProcessIdentifier.start() as ident:
        ident.submit(job_for(models, three.frame(3), 8))
        ident.fit(job)
        got = wait_fitted(ident)
        assert wait_result(ident)[0] == 8
        assert (got.tag, got.subject, got.reason) == (7, 0, "")
        assert got.model is not None
        here = job.run().model
        assert here is not None
        np.testing.assert_allclose(got.model.mean, here.mean, rtol=1e-9)
        ident.fit(FitJob(9, 1, window[:2], tuple(models[0].markers), "X", three.rate))
        bad = wait_fitted(ident)
        assert bad.model is None and "at least 3 frames" in bad.reason


def test_a_dead_worker_is_reported_and_a_closed_one_refuses_jobs(three: Scene) -> None:
    models = tuple(models_from_truth(three))
    ident = ProcessIdentifier.start()
    assert ident.pid is not None
    os.kill(ident.pid, 9)
    deadline = time.monotonic() + WAIT_S
    with pytest.raises(WorkerError, match="exited"):
        while time.monotonic() < deadline:
            ident.poll()
            time.sleep(0.01)
    ident.close()
    with pytest.raises(WorkerError, match="closed"):
        ident.submit(job_for(models, three.frame(1), 1))


def test_a_labeler_identifies_in_the_worker_and_falls_back_when_it_dies(three: Scene) -> None:
    """Frames at 120 Hz: every subject is found from nothing by the worker and labeled right;
    the worker killed mid-run, the labeler goes on identifying inside label()."""
    models = models_from_truth(three)
    with ProcessIdentifier.start() as ident:
        lab = OnlineLabeler(identifier=ident)
        lab.start_models(models, three.rate)
        acc = []
        found_at = None
        for t in range(1, three.n_frames):
            if t == 150 and ident.pid is not None:
                assert lab.identifier is ident  # still the worker's, up to here
                os.kill(ident.pid, 9)
            time.sleep(1.0 / three.rate)  # the capture rate, roughly
            pts, truth = three.frame(t), three.frame_truth(t)
            r = lab.label(pts)
            real = np.flatnonzero(truth >= 0)
            acc.append(float(np.mean(r.point_index[truth[real]] == real)))
            if found_at is None and acc[-1] > 0.95:
                found_at = t
            if t == 150 + 60:
                assert lab.identifier is None  # the labeler saw the worker die
        # frame 1 only sent the job: nothing was identified inside label()
        assert acc[0] == 0.0
        assert found_at is not None
        assert np.mean(acc[found_at:]) > 0.98
        assert np.mean(acc[150:]) > 0.98  # after the fall-back too


def running_pid(pid: int | None) -> bool:
    """``pid`` is a process that has not ended (a zombie has ended)."""
    if pid is None:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_gone(pid: int | None) -> bool:
    deadline = time.monotonic() + WAIT_S
    while running_pid(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not running_pid(pid)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to see processes")
async def test_realtime_sessions_identify_in_a_process_of_their_own(three: Scene) -> None:
    """A realtime session from models gets an identification process beside its labeling
    worker and labels right; a lossless one, and any session with background_identify off,
    does not; the process ends with its session, and by itself when its worker dies (the
    worker that replaces it gets one of its own)."""
    texts = tuple(json.dumps(m.to_dict()) for m in models_from_truth(three))
    async with running() as server, client(server) as ctl:
        await ctl.send(Open("rt", three.rate, mode="realtime", models=texts))
        await ctl.send(Open("ll", three.rate, mode="lossless", models=texts))
        await ctl.expect(Opened)
        await ctl.expect(Opened)
        rt, ll = server.sessions["rt"]._worker, server.sessions["ll"]._worker
        assert running_pid(rt.identify_pid) and ll.identify_pid is None
        await ctl.send(Subscribe("rt"))
        await ctl.expect(Subscribed)
        acc = []
        for t in range(1, 121):
            await ctl.send(frame_msg(three, "rt", t))
            frame = await ctl.expect(LabeledFrame)  # one in flight: nothing is skipped
            index = np.concatenate([s.point_index for s in frame.subjects])
            truth = three.frame_truth(t)
            real = np.flatnonzero(truth >= 0)
            acc.append(float(np.mean(index[truth[real]] == real)))
            await asyncio.sleep(1.0 / three.rate)
        assert acc[0] == 0.0  # frame 1 only sent the job to the process
        assert np.mean(acc[-40:]) > 0.98
        assert running_pid(rt.identify_pid)  # the worker still holds its end (it uses it)
        # the labeling worker killed: its identification process sees the link end and stops;
        # the worker that replaces it has a new one
        pid = rt.identify_pid
        assert rt.pid is not None
        os.kill(rt.pid, 9)
        session = server.sessions["rt"]
        await until(lambda: session.worker_restarts == 1 and not session.restarting, "restarted")
        assert wait_gone(pid)
        assert running_pid(session.identify_pid) and session.identify_pid != pid
        await ctl.send(Open("rt2", three.rate, mode="realtime", models=texts))
        await ctl.expect(Opened)
        pid = server.sessions["rt2"]._worker.identify_pid
        assert running_pid(pid)
    assert wait_gone(pid)  # stopped with the server
    async with running(make_config(background_identify=False)) as server, client(server) as ctl:
        await ctl.send(Open("rt", three.rate, mode="realtime", models=texts))
        await ctl.expect(Opened)
        assert server.sessions["rt"]._worker.identify_pid is None
