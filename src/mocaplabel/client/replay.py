"""Replay a recording to a server as if it came from a capture system; optionally check it.

A :class:`ReplayPlan` is what will be sent: the session's ``open`` message and its frames, plus
(when the source has labels) the truth of every sent point. It comes from

- a C3D or TRC file (:func:`load_replay`): the labels are stripped (each frame's points are
  shuffled, as :mod:`mocaplabel.sim` does, with its degradations on request: noise, occlusion
  bursts, ghosts, down-sampling), the session opens from the file's own labeled first frame
  (or from subject model files) and frames 1.. follow;
- a stream file (:func:`load_replay`): its recorded ``open`` and exactly its recorded frames
  (same points, order and ``seq``), so a lossless session replayed from its ingest recording
  labels exactly as the original did;
- a :class:`~mocaplabel.sim.scene.Scene` (:func:`plan_from_scene`, used by the demo).

:func:`run_replay` opens the session, streams the frames paced at the recording's rate times
``speed`` (or as fast as the server takes them in lossless mode), loops on request, subscribes
when asked to check, and returns a :class:`ReplayReport`: frames sent, labeled, skipped and
dropped, accuracy against the truth (correctly labeled real points / real points), ghosts
given a label, and the receive → client latency percentiles.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import ClientError, FileFormatError, InputError
from mocaplabel.io.recording import Recording, is_unlabeled, split_label
from mocaplabel.protocol.limits import MAX_NAME_LENGTH
from mocaplabel.protocol.messages import Frame, Open
from mocaplabel.sim.scene import Scene

from .results import LabeledResult
from .session import AsyncClient, Subscription, Transport

log = logging.getLogger("mocaplabel.client.replay")

IntArray = npt.NDArray[np.intp]
Mode = Literal["realtime", "lossless"]
#: Output frames at the start kept clean of occlusion and ghosts (the labeler trains there).
CLEAN_START_FRAMES = 50
#: At most this many frames wait in the server in ``fast`` mode (its lossless queue holds 256;
#: a few keep the labeler busy, more only add latency).
FAST_WINDOW = 16
#: After the last frame, how long a checking replay waits for the rest of the labeled frames.
SETTLE_SECONDS = 5.0
#: How often (s) the final stats are asked for while a lossless queue is still being labeled.
STATS_POLL_SECONDS = 0.05


def session_name(text: str, prefix: str = "") -> str:
    """A valid session name made from ``text`` (e.g. a file stem): forbidden characters become
    ``_``, at most 64 UTF-8 bytes."""
    name = re.sub(r"[\s/#*,?\[\]{}:]+", "_", prefix + text).strip("_") or "replay"
    name = "".join(ch if ch.isprintable() else "_" for ch in name)
    while len(name.encode("utf-8")) > MAX_NAME_LENGTH:
        name = name[:-1]
    return name


@dataclass(frozen=True, eq=False)
class ReplayPlan:
    """What a replay sends. ``open`` is the session's ``open`` message; ``frames`` the frames
    in order. ``truth[i]`` (when known) gives, for every point of ``frames[i]``, the index into
    ``truth_labels`` of the marker it is, or -1 for a ghost. ``rate`` (Hz) paces the frames;
    ``send_times_us`` (when known, e.g. from a stream file) are the original relative arrival
    times in microseconds and pace them instead."""

    source: str
    open: Open
    frames: tuple[Frame, ...]
    rate: float
    truth_labels: tuple[str, ...] = ()
    truth: tuple[IntArray, ...] | None = None
    send_times_us: npt.NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        if self.truth is not None and len(self.truth) != len(self.frames):
            raise InputError(f"{len(self.truth)} truth rows for {len(self.frames)} frames")
        if not self.rate > 0:
            raise InputError(f"the replay rate must be positive, got {self.rate}")

    @property
    def session(self) -> str:
        return self.open.session

    def renamed(self, session: str) -> ReplayPlan:
        """The same plan for a session called ``session``."""
        return replace(
            self,
            open=replace(self.open, session=session),
            frames=tuple(replace(f, session=session) for f in self.frames),
        )


def plan_from_scene(
    scene: Scene,
    session: str,
    *,
    mode: Mode = "realtime",
    train_frames: int = 50,
    labeler: str = "online",
    source: str = "scene",
    models: Sequence[str] = (),
    count: int = 1,
    first_frame: int = 0,
    frame_step: int = 1,
    up: str | None = None,
) -> ReplayPlan:
    """Send ``scene``: open from its labeled first frame (frames 1.. follow) or, with
    ``models`` (JSON texts), from models (every frame follows). ``source_frame`` numbers scene
    frame ``t`` as the take did, ``first_frame + t * frame_step`` (a file's own frame numbers;
    by default the scene's index), ``source_time_us`` is its time at ``scene.rate``; ``up`` is
    the capture's up axis the session is told (``"y"``, ``"z"``; None: not said)."""
    if scene.n_frames < 2:
        raise InputError(f"{source}: a replay needs at least two frames, got {scene.n_frames}")
    if models:
        msg = Open(
            session,
            scene.rate,
            mode=mode,
            models=tuple(models),
            count=count,
            labeler=labeler,
            train_frames=train_frames,
            up=up,
        )
        start = 0
    else:
        first = scene.first_frame().astype(np.float32)
        if not np.any(np.all(np.isfinite(first), axis=1)):
            raise InputError(f"{source}: no labeled marker is visible in the first frame")
        msg = Open(
            session,
            scene.rate,
            mode=mode,
            labels=scene.labels,
            first_points=first,
            labeler=labeler,
            train_frames=train_frames,
            up=up,
        )
        start = 1
    frames = []
    truth = []
    for seq, t in enumerate(range(start, scene.n_frames)):
        frames.append(
            Frame(
                session,
                seq,
                scene.frame(t).astype(np.float32),
                source_frame=first_frame + t * frame_step,
                source_time_us=round(t * 1e6 / scene.rate),
            )
        )
        truth.append(np.asarray(scene.frame_truth(t), dtype=np.intp))
    return ReplayPlan(source, msg, tuple(frames), scene.rate, scene.labels, tuple(truth))


def load_replay(
    path: str | os.PathLike[str],
    *,
    session: str | None = None,
    mode: Mode | None = None,
    models: Sequence[str | os.PathLike[str]] = (),
    count: int = 1,
    noise_mm: float = 0.0,
    occlusion: float = 0.0,
    ghost_rate: float = 0.0,
    downsample: int = 1,
    seed: int = 0,
    frames: tuple[int | None, int | None] = (None, None),
    train_frames: int = 50,
    labeler: str = "online",
    subject: str | None = None,
    up: str | None = None,
) -> ReplayPlan:
    """The plan for a C3D, TRC or stream file (see the module docstring).

    ``session`` names the session (default: from the file name; a stream file keeps its own).
    ``mode`` is the session's (default: ``realtime``; a stream file keeps its recorded one).
    ``models`` (model file paths) open the session from models instead of the first frame,
    ``count`` people per model. The degradations (``noise_mm`` sd per axis, ``occlusion``
    fraction of samples hidden in bursts, ``ghost_rate`` ghosts per frame, ``downsample``
    factor, ``seed``) and ``frames`` (a ``start, stop`` slice of the recording's frames) apply to
    C3D and TRC files; a stream file is sent as recorded and refuses them.

    Labels without a ``Subject:`` prefix are one subject, named ``subject``, else the one model
    (``models``, one and ``count`` 1: its name, so that ``--check`` compares like with like),
    else the file's stem (:func:`prefixed`).

    ``up`` is the capture's up axis (``"y"`` or ``"z"``) the session is told, for the OSC
    presets; None: the file's, from its markers (:func:`capture_up`).
    """
    from mocaplabel.io.stream import is_stream_file

    p = Path(path)
    if is_stream_file(p):
        degraded = noise_mm or occlusion or ghost_rate or downsample != 1 or models
        if degraded or frames != (None, None):
            raise InputError(
                f"{p}: a stream file is replayed exactly as recorded; --noise, --occlude, "
                "--ghosts, --downsample, --frames and --model apply to C3D/TRC files"
            )
        plan = _stream_plan(p, session, mode)
        return plan if up is None else replace(plan, open=replace(plan.open, up=up))
    from mocaplabel.client.session import _model_text
    from mocaplabel.io import read
    from mocaplabel.sim.degrade import degrade, occlusion_rate_for

    rec = read(p)
    start, stop = frames
    if start is not None or stop is not None:
        rec = rec.frames(start or 0, stop)
    if rec.n_frames < 2:
        raise InputError(f"{p}: a replay needs at least two frames, got {rec.n_frames}")
    if not rec.labeled.any():
        raise InputError(
            f"{p}: no labeled (Subject:Marker) channels: replay needs a labeled recording "
            "(its first frame opens the session and its labels check the result)"
        )
    if subject is None and len(models) == 1 and count == 1:
        from mocaplabel.io.model import read_model

        subject = read_model(models[0]).name
    rec = prefixed(rec, subject or p.stem)
    if up is None:
        up = capture_up(rec)
    k = int(downsample)
    n_out = -(-rec.n_frames // k)
    eligible = max(n_out - CLEAN_START_FRAMES, 1) / n_out
    rate = occlusion_rate_for(min(occlusion / eligible, 0.95)) if occlusion > 0 else 0.0
    scene = degrade(
        rec,
        noise_mm=noise_mm,
        occlusion_rate=rate,
        ghost_rate=ghost_rate,
        downsample=k,
        seed=seed,
        clean_start_frames=CLEAN_START_FRAMES,
    )
    texts = [_model_text(m) for m in models]
    name = session or session_name(p.stem)
    return plan_from_scene(
        scene,
        name,
        mode=mode or "realtime",
        train_frames=train_frames,
        labeler=labeler,
        source=str(p),
        models=texts,
        count=count,
        first_frame=rec.first_frame,
        frame_step=1,  # downsampled: a capture at rate / k, numbered as one (no gaps)
        up=up,
    )


def capture_up(rec: Recording) -> str:
    """The recording's up axis, ``"y"`` or ``"z"``: head above feet where those markers are
    named, else the axis of largest extent (:func:`mocaplabel.sim.compose.vertical_axis`); a
    take with another up axis (X, or pointing down) is taken as Z up, and the log says so."""
    from mocaplabel.sim.compose import vertical_axis

    axis, sign = vertical_axis(rec)
    if sign > 0 and axis in (1, 2):
        return "y" if axis == 1 else "z"
    log.warning(
        "%s: its up axis looks like %s%s, which the OSC presets do not take; taken as Z up",
        rec.source,
        "-" if sign < 0 else "+",
        "XYZ"[axis],
    )
    return "z"


def prefixed(rec: Recording, subject: str) -> Recording:
    """``rec`` with its labeled channels that have no ``Subject:`` prefix named
    ``subject:Marker`` (``subject`` made a valid name as :func:`session_name` does)."""
    bare = [not is_unlabeled(x) and not split_label(x)[0] for x in rec.labels]
    if not any(bare):
        return rec
    name = session_name(subject, "") or "Subject"
    labels = tuple(f"{name}:{x}" if b else x for x, b in zip(rec.labels, bare, strict=True))
    log.info("%s: unprefixed labels are subject %r", rec.source, name)
    return Recording(labels, rec.positions, rec.rate, rec.residuals, rec.source, rec.first_frame)


def _stream_plan(path: Path, session: str | None, mode: Mode | None) -> ReplayPlan:
    from mocaplabel.io.stream import iter_stream

    opened: Open | None = None
    frames: list[Frame] = []
    times: list[int] = []
    for rec in iter_stream(path):
        msg = rec.message
        if isinstance(msg, Open) and opened is None:
            opened = msg
        elif isinstance(msg, Frame) and opened is not None and msg.session == opened.session:
            frames.append(msg)
            times.append(rec.receive_time_us)
    if opened is None:
        raise FileFormatError(
            path,
            "no open message: not an ingest recording (a labeled recording made by "
            "'mocaplabel record' cannot be replayed)",
        )
    if not frames:
        raise FileFormatError(path, f"no frame of session {opened.session!r} was recorded")
    if mode is not None and mode != opened.mode:
        opened = replace(opened, mode=mode)
    plan = ReplayPlan(
        str(path),
        opened,
        tuple(frames),
        opened.rate,
        send_times_us=_relative_times(times),
    )
    if session is not None and session != opened.session:
        plan = plan.renamed(session)
    return plan


def _relative_times(times: list[int]) -> npt.NDArray[np.int64] | None:
    t = np.asarray(times, dtype=np.int64)
    if t.size == 0 or np.any(t < 0) or np.any(np.diff(t) < 0):
        return None
    return t - t[0]


# ------------------------------------------------------------------ checking ---------------------
@dataclass
class AccuracyMeter:
    """Accuracy of labeled frames against a plan's truth, frame by frame.

    ``real`` real observations seen, ``correct`` of them given their true label, ``ghosts``
    ghost points, ``ghost_labeled`` of them given a label. Latencies (ms, server receive →
    arrival here) of every frame are kept for the percentiles.
    """

    truth_labels: tuple[str, ...]
    real: int = 0
    correct: int = 0
    ghosts: int = 0
    ghost_labeled: int = 0
    frames: int = 0
    skipped: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    _order: IntArray | None = None
    _order_for: tuple[str, ...] = ()

    def _map(self, labels: tuple[str, ...]) -> IntArray:
        if self._order is None or labels != self._order_for:
            index = {x: i for i, x in enumerate(self.truth_labels)}
            self._order = np.array([index.get(x, -2) for x in labels], dtype=np.intp)
            self._order_for = labels
        return self._order

    def update(self, result: LabeledResult, truth: IntArray | None) -> None:
        """Score one labeled frame; ``truth`` is its input points' marker indices (-1 ghost)."""
        self.frames += 1
        self.skipped += result.skipped
        lat = result.latency_ms
        if math.isfinite(lat):
            self.latencies_ms.append(lat)
        if truth is None or not self.truth_labels:
            return
        order = self._map(result.labels)
        pi = result.point_index.astype(np.intp)
        given = pi >= 0
        ok = given & (pi < truth.size)
        hit = np.zeros(pi.shape, dtype=bool)
        hit[ok] = truth[pi[ok]] == order[ok]
        self.real += int(np.count_nonzero(truth >= 0))
        self.correct += int(np.count_nonzero(hit))
        self.ghosts += int(np.count_nonzero(truth == -1))
        self.ghost_labeled += int(np.count_nonzero(truth[pi[ok]] == -1))

    @property
    def accuracy(self) -> float:
        """Correctly labeled real observations / real observations (NaN without truth)."""
        return self.correct / self.real if self.real else float("nan")

    @property
    def ghost_rate(self) -> float:
        """Ghost points given a label / ghost points (NaN without ghosts)."""
        return self.ghost_labeled / self.ghosts if self.ghosts else float("nan")

    def latency(self, q: float) -> float:
        """The ``q`` quantile (0..1) of the latencies, ms (NaN before any frame)."""
        if not self.latencies_ms:
            return float("nan")
        return float(np.quantile(self.latencies_ms, q))


@dataclass(frozen=True)
class ReplayReport:
    """What a replay did. Frame counts are the server's for the session (``frames_labeled``
    etc.) when it could be asked, else the client's; ``accuracy``/``ghost_labeled_rate`` are
    NaN when not checked or without truth; latencies in ms (server receive → this client);
    ``wall_seconds`` the whole replay (connecting, opening, draining), ``stream_seconds`` from
    its first frame sent to its last."""

    source: str
    session: str
    mode: str
    frames_sent: int
    frames_received: int
    frames_labeled: int
    frames_skipped: int
    frames_dropped: int
    loops: int
    accuracy: float
    real_points: int
    ghost_labeled_rate: float
    latency_p50_ms: float
    latency_p99_ms: float
    wall_seconds: float
    send_fps: float
    checked: bool
    stopped: bool = False
    stream_seconds: float = 0.0

    def format(self) -> str:
        """The final report, a few aligned lines."""
        lines = [
            f"replay {self.source} -> session {self.session!r} ({self.mode})",
            f"  frames: sent {self.frames_sent}, labeled {self.frames_labeled}, "
            f"skipped {self.frames_skipped}, dropped {self.frames_dropped}, "
            f"received {self.frames_received}"
            + (f", {self.loops} loops" if self.loops > 1 else ""),
            f"  time: {self.wall_seconds:.1f} s, {self.send_fps:.1f} frames/s sent",
        ]
        if self.checked:
            acc = (
                f"{100 * self.accuracy:.2f} % of {self.real_points} real points"
                if math.isfinite(self.accuracy)
                else "n/a (no labels to check against)"
            )
            lines.append(f"  accuracy: {acc}")
            if math.isfinite(self.ghost_labeled_rate):
                lines.append(f"  ghosts labeled: {100 * self.ghost_labeled_rate:.2f} %")
            lines.append(
                f"  latency (server receive -> client): p50 {self.latency_p50_ms:.2f} ms, "
                f"p99 {self.latency_p99_ms:.2f} ms"
            )
        if self.stopped:
            lines.append("  (stopped before the end)")
        return "\n".join(lines)


@dataclass(frozen=True)
class Progress:
    """A live snapshot for a status line: frames sent and received so far, the meter."""

    elapsed_s: float
    frames_sent: int
    frames_received: int
    meter: AccuracyMeter
    dropped: int

    @property
    def fps(self) -> float:
        return self.frames_received / self.elapsed_s if self.elapsed_s > 0 else 0.0


def format_status(p: Progress) -> str:
    """One status line: fps, accuracy, latency p50, skipped and dropped frames."""
    acc = p.meter.accuracy
    acc_text = f"{100 * acc:6.2f} %" if math.isfinite(acc) else "   n/a "
    lat = p.meter.latency(0.5)
    lat_text = f"{lat:6.2f} ms" if math.isfinite(lat) else "    n/a  "
    return (
        f"{p.elapsed_s:6.1f} s  {p.fps:6.1f} fps  accuracy {acc_text}  latency p50 {lat_text}  "
        f"sent {p.frames_sent}  labeled {p.frames_received}  skipped {p.meter.skipped}  "
        f"dropped {p.dropped}"
    )


# ------------------------------------------------------------------ running ----------------------
async def run_replay(
    plan: ReplayPlan,
    url: str,
    *,
    udp: str | tuple[str, int] | None = None,
    speed: float = 1.0,
    fast: bool = False,
    loop: bool = False,
    loops: int | None = None,
    check: bool = False,
    close: bool = True,
    stop: asyncio.Event | None = None,
    status: Callable[[Progress], None] | None = None,
    status_interval: float = 1.0,
    collect: list[LabeledResult] | None = None,
    on_open: Callable[[AsyncClient], None] | None = None,
    token: str | None = None,
) -> ReplayReport:
    """Replay ``plan`` to the server at ``url`` (WebSocket; frames over ``udp`` when given).

    ``speed`` scales the recording's rate; ``fast`` sends in lossless mode as fast as the server
    labels (at most :data:`FAST_WINDOW` frames in flight). ``loop`` repeats forever (``loops``:
    that many times), resetting the session's tracking at each restart. ``check`` subscribes
    and scores every labeled frame against the truth; ``collect`` (a list) receives every
    labeled frame. ``stop`` ends the replay early (e.g. on Ctrl-C). ``status`` is called every
    ``status_interval`` s with a :class:`Progress`. ``close`` closes the session at the end.
    ``on_open`` is called with the client once the session is open. ``token``: the server's
    token (default ``$MOCAPLABEL_TOKEN``).
    """
    if not speed > 0 or not math.isfinite(speed):
        raise InputError(f"--speed must be a positive number, got {speed}")
    if loops is not None and loops < 1:
        raise InputError(f"loops must be at least 1, got {loops}")
    if fast and plan.open.mode != "lossless":
        plan = replace(plan, open=replace(plan.open, mode="lossless"))
    n_loops = None if loop and loops is None else (loops or 1)
    transport: Transport = "udp" if udp is not None else "ws"
    stop = stop or asyncio.Event()
    meter = AccuracyMeter(plan.truth_labels)
    subscribe = check or fast or collect is not None
    truth_of: dict[int, IntArray | None] = {}
    sent = 0
    wall0 = time.perf_counter()
    async with await AsyncClient.connect(url, udp=udp, transport=transport, token=token) as client:
        await client.open_message(plan.open)
        if on_open is not None:
            on_open(client)
        sub: Subscription | None = None
        if subscribe:
            sub = await client.subscribe(plan.session)
        received = 0

        def take(result: LabeledResult) -> None:
            nonlocal received
            received += 1
            meter.update(result, truth_of.pop(result.seq, None))
            if collect is not None:
                collect.append(result)

        async def consume() -> None:
            if sub is None:
                return
            async for result in sub:
                take(result)

        consumer = asyncio.create_task(consume())
        last_status = time.perf_counter()

        def report_status(force: bool = False) -> None:
            nonlocal last_status
            now = time.perf_counter()
            if status is not None and (force or now - last_status >= status_interval):
                last_status = now
                dropped = sub.dropped if sub is not None else 0
                status(Progress(now - wall0, sent, received, meter, dropped))

        seq = 0
        done_loops = 0
        first_sent: float | None = None
        last_sent = 0.0
        try:
            while (n_loops is None or done_loops < n_loops) and not stop.is_set():
                if done_loops > 0:
                    if sub is not None and plan.open.mode == "lossless":
                        # a reset discards the frames still waiting: let them be labeled first
                        await _settle(lambda: received + meter.skipped, sent, consumer, stop)
                    await client.reset(plan.session)
                t0 = time.perf_counter()
                for i, frame in enumerate(plan.frames):
                    if stop.is_set():
                        break
                    if sub is not None and consumer.done():
                        consumer.result()  # a lost connection or a failed session
                        raise ClientError("the subscription ended before the replay")
                    if fast:
                        while sent - received >= FAST_WINDOW and not consumer.done():
                            await asyncio.sleep(0.001)
                    else:
                        due = t0 + _offset_s(plan, i) / speed
                        delay = due - time.perf_counter()
                        if delay > 0:
                            await _sleep_or_stop(delay, stop)
                    msg = frame if done_loops == 0 else replace(frame, seq=seq % 2**32)
                    if plan.truth is not None:
                        truth_of[msg.seq] = plan.truth[i]
                    elif subscribe:
                        truth_of[msg.seq] = None
                    if len(truth_of) > 8192:  # realtime mode: skipped frames never come back
                        truth_of.pop(next(iter(truth_of)))
                    await client.send_frame(msg)
                    sent += 1
                    last_sent = time.perf_counter()
                    if first_sent is None:
                        first_sent = last_sent
                    seq = msg.seq + 1
                    report_status()
                    if i % 64 == 63:
                        await asyncio.sleep(0)
                done_loops += 1
            if sub is not None:
                await _settle(lambda: received + meter.skipped, sent, consumer, stop)
        finally:
            consumer.cancel()
            await asyncio.gather(consumer, return_exceptions=True)
        report_status(force=True)
        try:
            stats = await _drained_stats(client, plan.session, stop)
        except ClientError as exc:
            log.info("no stats for %s: %s", plan.session, exc)
            stats = {}
        if close:
            try:
                await client.close_session(plan.session)
            except ClientError as exc:
                log.info("closing %s: %s", plan.session, exc)
    wall = time.perf_counter() - wall0
    dropped = int(stats.get("frames_dropped", 0)) + (sub.dropped if sub is not None else 0)
    return ReplayReport(
        source=plan.source,
        session=plan.session,
        mode=plan.open.mode,
        frames_sent=sent,
        frames_received=received,
        frames_labeled=int(stats.get("frames_labeled", received)),
        frames_skipped=int(stats.get("frames_skipped", meter.skipped)),
        frames_dropped=dropped,
        loops=done_loops,
        accuracy=meter.accuracy if check else float("nan"),
        real_points=meter.real,
        ghost_labeled_rate=meter.ghost_rate if check else float("nan"),
        latency_p50_ms=meter.latency(0.5),
        latency_p99_ms=meter.latency(0.99),
        wall_seconds=wall,
        stream_seconds=0.0 if first_sent is None else last_sent - first_sent,
        send_fps=sent / wall if wall > 0 else 0.0,
        checked=check,
        stopped=stop.is_set(),
    )


def _offset_s(plan: ReplayPlan, i: int) -> float:
    """Seconds from the start of a pass at which frame ``i`` is due."""
    if plan.send_times_us is not None:
        return float(plan.send_times_us[i]) / 1e6
    return i / plan.rate


async def _sleep_or_stop(delay: float, stop: asyncio.Event) -> None:
    if delay < 0.05:
        await asyncio.sleep(delay)
        return
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), delay)


async def _drained_stats(client: AsyncClient, session: str, stop: asyncio.Event) -> dict[str, Any]:
    """The session's stats once every frame it took in is accounted for (labeled, skipped,
    dropped or failed: a lossless queue is labeled to its end), or once none more was for
    :data:`SETTLE_SECONDS`."""
    last, idle = -1, 0.0
    while True:
        stats = await client.stats(session)
        done = sum(
            int(stats.get(f"frames_{k}", 0)) for k in ("labeled", "skipped", "dropped", "failed")
        )
        if done >= int(stats.get("frames_in", 0)) or stop.is_set():
            return stats
        if done == last:
            idle += STATS_POLL_SECONDS
            if idle >= SETTLE_SECONDS:
                log.warning(
                    "%d frames taken in by %s were never labeled",
                    int(stats["frames_in"]) - done,
                    session,
                )
                return stats
        else:
            last, idle = done, 0.0
        await asyncio.sleep(STATS_POLL_SECONDS)


async def _settle(
    accounted: Callable[[], int],
    sent: int,
    consumer: asyncio.Task[None],
    stop: asyncio.Event,
) -> None:
    """Wait until every frame sent is accounted for (labeled, or skipped by the server in
    realtime mode), or none came for :data:`SETTLE_SECONDS` (e.g. UDP datagrams lost)."""
    last, idle = accounted(), 0.0
    while accounted() < sent and not consumer.done() and not stop.is_set():
        await asyncio.sleep(0.02)
        if accounted() == last:
            idle += 0.02
            if idle >= SETTLE_SECONDS:
                log.warning("%d frames sent were neither labeled nor skipped", sent - last)
                return
        else:
            last, idle = accounted(), 0.0
