"""Record a session's labeled output: a C3D file (residual convention) or a stream file.

C3D: one channel per labeled marker (``Subject:Marker``, residual ``> 0`` measured, ``0``
recovered, ``-1`` missing, as ``mocaplabel label`` writes) followed by ``*<id>`` channels, one
per stable unlabeled track id in order of first appearance; one C3D frame per labeled frame
received (frames the server skipped are not there), at the session's rate, positions in the
session's units. Stream file: the session's ``opened`` message (its subjects and markers) then
every ``labeled_frame`` with its arrival time here, written as they come.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocaplabel.errors import ConfigError, InputError
from mocaplabel.io.recording import Recording
from mocaplabel.protocol.messages import FLAG_MEASURED, FLAG_RECOVERED, Opened

from .results import LabeledResult
from .session import AsyncClient

log = logging.getLogger("mocaplabel.client.record")

#: Residual written for measured markers (``mocaplabel.jobs`` uses the same).
MEASURED_RESIDUAL = 1.0


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record_session` wrote: ``frames`` labeled frames of ``session`` to ``path``,
    with ``markers`` labeled channels and ``unlabeled_channels`` ``*<id>`` channels (C3D)."""

    session: str
    path: str
    frames: int
    markers: int
    unlabeled_channels: int
    seconds: float
    ended: str

    def format(self) -> str:
        extra = f" + {self.unlabeled_channels} unlabeled" if self.unlabeled_channels else ""
        return (
            f"recorded {self.frames} labeled frames of session {self.session!r} to {self.path} "
            f"({self.markers} markers{extra}) in {self.seconds:.1f} s; {self.ended}"
        )


def output_kind(path: str | os.PathLike[str]) -> str:
    """``"c3d"`` or ``"stream"`` from the output's suffix (ConfigError otherwise)."""
    suffix = Path(path).suffix.lower()
    if suffix in (".c3d", ".stream"):
        return suffix[1:]
    raise ConfigError(f"-o must end in .c3d or .stream, got {str(path)!r}")


def results_to_recording(results: list[LabeledResult], rate: float, source: str = "") -> Recording:
    """The labeled frames as a :class:`~mocaplabel.io.Recording` (see the module docstring)."""
    if not results:
        raise InputError("no labeled frame was received: nothing to write")
    labels = results[0].labels
    n, m = len(results), len(labels)
    pos = np.full((n, m, 3), np.nan)
    res = np.full((n, m), -1.0)
    channel: dict[int, int] = {}
    for r in results:
        for i in r.unlabeled_ids.tolist():
            channel.setdefault(int(i), len(channel))
    upos = np.full((n, len(channel), 3), np.nan)
    for t, r in enumerate(results):
        if r.labels != labels:
            raise InputError(f"frame {t} has other markers than the first one")
        p = r.positions.astype(np.float64)
        finite = np.all(np.isfinite(p), axis=1)
        measured = ((r.flags & FLAG_MEASURED) != 0) & finite
        recovered = ((r.flags & FLAG_RECOVERED) != 0) & finite & ~measured
        keep = measured | recovered
        pos[t, keep] = p[keep]
        res[t, measured] = MEASURED_RESIDUAL
        res[t, recovered] = 0.0
        if r.unlabeled_ids.size:
            cols = np.array([channel[int(i)] for i in r.unlabeled_ids.tolist()], dtype=np.intp)
            upos[t, cols] = r.unlabeled.astype(np.float64)
    ures = np.where(np.all(np.isfinite(upos), axis=2), MEASURED_RESIDUAL, -1.0)
    extra = tuple(f"*{i}" for i in channel)
    return Recording(
        labels=labels + extra,
        positions=np.concatenate([pos, upos], axis=1),
        rate=rate,
        residuals=np.concatenate([res, ures], axis=1),
        source=source,
    )


async def record_session(
    url: str,
    session: str,
    output: str | os.PathLike[str],
    *,
    frames: int | None = None,
    duration: float | None = None,
    stop: asyncio.Event | None = None,
    progress: Callable[[int], None] | None = None,
) -> RecordSummary:
    """Subscribe to ``session`` on the server at ``url`` and write its labeled frames to
    ``output`` (``.c3d`` or ``.stream``) until ``frames`` were received, ``duration`` seconds
    passed, the session closed, or ``stop`` was set."""
    from mocaplabel.io import write_c3d
    from mocaplabel.io.stream import StreamWriter

    kind = output_kind(output)
    if frames is not None and frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    if duration is not None and not duration > 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration}")
    stop = stop or asyncio.Event()
    t0 = time.perf_counter()
    deadline = None if duration is None else t0 + duration
    kept: list[LabeledResult] = []
    count = 0
    ended = "stopped"
    writer = StreamWriter(output) if kind == "stream" else None
    try:
        async with await AsyncClient.connect(url) as client:
            desc = await client.describe(session)
            sub = await client.subscribe(session)
            if writer is not None:
                writer.write(Opened(session, desc.subjects))
            while not stop.is_set():
                if frames is not None and count >= frames:
                    ended = f"{frames} frames"
                    break
                wait = 0.25
                if deadline is not None:
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        ended = f"{duration:g} s"
                        break
                    wait = min(wait, left)
                try:
                    result = await asyncio.wait_for(sub.__anext__(), wait)
                except TimeoutError:
                    continue
                except StopAsyncIteration:
                    ended = f"session closed ({sub.closed_reason})"
                    break
                count += 1
                if writer is not None:
                    writer.write(result.message, result.arrival_time_us)
                else:
                    kept.append(result)
                if progress is not None:
                    progress(count)
        if writer is not None:
            writer.close()
            markers = sum(len(s.markers) for s in desc.subjects)
            return RecordSummary(
                session, str(output), count, markers, 0, time.perf_counter() - t0, ended
            )
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    rec = results_to_recording(kept, desc.rate, str(output))
    write_c3d(output, rec)
    markers = len(kept[0].labels)
    n_unlabeled = len(rec.labels) - markers
    return RecordSummary(
        session, str(output), count, markers, n_unlabeled, time.perf_counter() - t0, ended
    )
