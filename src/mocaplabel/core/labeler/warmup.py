"""Every compiled kernel of the labeler ready before the first frame that counts.

The per-frame steps are compiled (numba, ``cache=True``): the first call of each kernel in a
process compiles it, or loads it from numba's cache (milliseconds each, seconds when nothing is
cached), and a kernel first needed in frame 500 (the first swap, the first marker lost) would
make frame 500 late. :func:`warm_up` labels a small generated scene with a throwaway
:class:`~.pipeline.Labeler` so that every step, and every kernel in it, runs once: two bodies of
ten markers moving and turning, one marker absent from the first frame (acquired), one hidden
for most of a second (lost, then found by its distances), one knocked off its body for a few
frames (contradicted: a competition), a ghost beside a body, at 30 Hz so that partners are
chosen again and each subject's model is fitted within the scene; then a background search's
points are followed to the current frame once. The same scene goes once through the first
labeler (:class:`~mocaplabel.core.online.OnlineLabeler`, which shares the motion model, the
rigid fit and the tracker of unlabeled points) and through :class:`~mocaplabel.core.tracks.
UnlabeledTracker`. It takes a few tenths of a second once the
cache holds the kernels; calling it again costs a tenth (its labeler is new), so call it once
per process, before the frames that count.
"""

from __future__ import annotations

import logging
from collections.abc import Collection

import numpy as np

from mocaplabel.core.background import follow_points
from mocaplabel.core.labeler.pipeline import Labeler
from mocaplabel.core.online import OnlineLabeler
from mocaplabel.core.tracks import UnlabeledTracker
from mocaplabel.core.types import FloatArray
from mocaplabel.errors import ConfigError

#: The generated scene: frames, rate (Hz), markers per body, bodies.
FRAMES = 80
RATE = 30.0
MARKERS = 10
BODIES = 2
#: How far (mm) one marker is knocked off its body for a few frames.
JOLT_MM = 30.0


def _scene() -> tuple[list[str], FloatArray]:
    """The labels and the frames ``(T, M, 3)`` of the generated scene (NaN: hidden)."""
    rng = np.random.default_rng(0)
    labels = [f"s{b}:m{k}" for b in range(BODIES) for k in range(MARKERS)]
    shape = rng.uniform(-150.0, 150.0, (BODIES, MARKERS, 3))
    t = np.arange(FRAMES) / RATE
    frames = np.empty((FRAMES, BODIES * MARKERS, 3))
    for b in range(BODIES):
        angle = 1.0 * t + b  # turning at 1 rad/s about the vertical
        c, s = np.cos(angle), np.sin(angle)
        rot = np.zeros((FRAMES, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
        rot[:, 2, 2] = 1.0
        centre = np.stack([2000.0 * b + 400.0 * t, 300.0 * np.sin(t), 1000.0 + 0 * t], axis=1)
        frames[:, b * MARKERS : (b + 1) * MARKERS] = (
            np.einsum("tij,kj->tki", rot, shape[b]) + centre[:, None, :]
        )
    frames += rng.normal(0.0, 0.3, frames.shape)
    frames[0, 0] = np.nan  # absent from the labeled frame: acquired
    frames[10:35, MARKERS + 3] = np.nan  # hidden: lost, then found by its distances
    frames[40:43, MARKERS + 5, 0] += JOLT_MM  # knocked off its body: contradicted, competes
    return labels, frames


#: The labelers :func:`warm_up` can run, by registered name (the second, then the first).
LABELERS = ("online-v2", "online")


def warm_up(labelers: Collection[str] = LABELERS) -> None:
    """Run every step of ``labelers`` (names of :data:`LABELERS`), and so every compiled kernel
    they call, once (see the module)."""
    unknown = sorted(set(labelers) - set(LABELERS))
    if unknown:
        raise ConfigError(f"no warm-up for {unknown[0]!r}; it knows {', '.join(LABELERS)}")
    labels, frames = _scene()
    quiet = logging.getLogger("mocaplabel.core")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the throwaway labeler's notes on its scene
    try:
        made = {"online-v2": Labeler, "online": OnlineLabeler}
        for name in (n for n in LABELERS if n in labelers):
            labeler = made[name]()
            labeler.start(labels, frames[0], RATE)
            tracker = UnlabeledTracker()
            for t in range(1, FRAMES):
                points = frames[t][np.all(np.isfinite(frames[t]), axis=1)]
                ghost_at = frames[t, 1] + [60.0, 0.0, 0.0]
                points = np.concatenate([points[::-1], ghost_at[None, :]])
                result = labeler.label(points)
                tracker.update(points[np.asarray(result.unlabeled, dtype=np.intp)])
        # an identification result coming back from a background process is followed to the
        # current frame (no identifier here: followed once by hand); both labelers do this
        follow_points(frames[0, 1:3], [(frames[1], np.ones(BODIES * MARKERS, bool))], 40.0, 20.0)
    finally:
        quiet.setLevel(level)


if __name__ == "__main__":  # fills numba's cache once after an install (the Makefile does)
    warm_up()
