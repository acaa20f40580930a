"""What every capture-system source gives: unlabeled frames, a rate, counters, a reconnect policy.

A source adapter (:mod:`mocaplabel.sources.qtm`, ...) turns a capture system's own stream into
:class:`SourceFrame` values; the ``ingest`` bridge and the server forward them as protocol
``Frame`` messages. Nothing here does I/O.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from mocaplabel.errors import ConfigError


@dataclass(frozen=True, eq=False)
class SourceFrame:
    """One frame as the capture system sent it, labels absent.

    ``points``: (N, 3) float32, finite, millimetres in the capture system's axes.
    ``ids``: (N,) int32, the capture system's own ids of the points (QTM's no-label trajectory
    ids), or None when it sends none: hints only, they may repeat or churn.
    ``source_frame``: the capture system's frame number (-1 unknown).
    ``source_time_us``: its time stamp in microseconds (-1 unknown).
    """

    points: NDArray[np.float32]
    ids: NDArray[np.int32] | None
    source_frame: int
    source_time_us: int


def usable_ids(frame: SourceFrame) -> NDArray[np.int32] | None:
    """``frame.ids`` when they can stand as track ids (non-negative, no two alike), else None:
    a source's ids are hints, never trusted blindly."""
    ids = frame.ids
    if ids is None or ids.shape[0] != frame.points.shape[0]:
        return None
    if ids.size and (int(ids.min()) < 0 or np.unique(ids).size != ids.size):
        return None
    return ids


@dataclass(frozen=True)
class Backoff:
    """How a source reconnects after its capture system went away (e.g. QTM restarted).

    ``first_s``: the first wait, seconds, in (0, 60]. ``factor``: each next wait is this many
    times the last, in [1, 10]. ``max_s``: the longest wait, seconds, >= ``first_s`` and <= 600.
    ``give_up_s``: after this many seconds without the capture system the source ends (its
    frames stop; ``ingest`` exits 0); None = try forever; else in (0, 86400].
    """

    first_s: float = 0.1
    factor: float = 2.0
    max_s: float = 5.0
    give_up_s: float | None = 30.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.first_s) and 0 < self.first_s <= 60):
            raise ConfigError(f"the first reconnect wait must be in (0, 60] s, got {self.first_s}")
        if not (math.isfinite(self.factor) and 1 <= self.factor <= 10):
            raise ConfigError(f"the reconnect backoff factor must be in [1, 10], got {self.factor}")
        if not (math.isfinite(self.max_s) and self.first_s <= self.max_s <= 600):
            raise ConfigError(
                f"the longest reconnect wait must be in [{self.first_s}, 600] s, got {self.max_s}"
            )
        give_up = self.give_up_s
        if give_up is not None and not (math.isfinite(give_up) and 0 < give_up <= 86400):
            raise ConfigError(f"the reconnect window must be in (0, 86400] s, got {give_up}")

    def delays(self) -> Iterator[float]:
        """The waits before each reconnect attempt, seconds (endless)."""
        delay = self.first_s
        while True:
            yield delay
            delay = min(delay * self.factor, self.max_s)


class Source(Protocol):
    """A capture-system source. ``start`` connects (raising
    :class:`~mocaplabel.errors.SourceUnreachable` or
    :class:`~mocaplabel.errors.SourceVersionError`), after which ``rate`` (Hz) is known when the
    capture system says it, and ``connected`` says whether the connection is up; ``frames``
    yields until the source ends (or ``close``); ``counters`` count packets, frames, malformed
    packets, dropped frames and reconnects."""

    url: str
    rate: float | None
    counters: dict[str, int]

    @property
    def connected(self) -> bool: ...

    async def start(self) -> None: ...

    def frames(self) -> AsyncIterator[SourceFrame]: ...

    async def close(self) -> None: ...
