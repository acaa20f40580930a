"""The online labeler behind a simulated realtime feed: does it keep up when it falls behind?

A realtime server hands the labeler the newest frame whenever it is free (the frames in between
are skipped, and the call says how many with ``elapsed``). Here the feed is simulated: after each
``label()`` call, which took ``τ``, the next frame is the one captured ``slowdown · τ`` later (a
``slowdown`` above 1 stands for a machine busier than this one, or a slower one). Reported per
slowdown: which frames got labeled (every how many-th, mean and median), the share of points
labeled right, the same over the last third of the run, and the median call.

Scene: sim's synthetic five people at 120 Hz (0.5 mm noise, 3 % occlusion, 1 ghost per frame),
started from a labeled first frame. The numbers depend on this machine's speed; the question is
whether the labeler settles at a small step (it labels every frame or every second frame, and
stays right) or spirals down to a large one.

From the repository root: ``python bench/bench_realtime.py``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

SLOWDOWNS = (1.0, 1.5, 2.5)
N_FRAMES = 2400
SUBJECTS = 5


def run(slowdown: float, n_frames: int = N_FRAMES, subjects: int = SUBJECTS) -> dict[str, Any]:
    """One simulated realtime run; plain numbers."""
    import numpy as np

    from mocaplabel.core.online import OnlineLabeler
    from mocaplabel.sim.presets import synthetic_scene

    scene = synthetic_scene(subjects, n_frames=n_frames, rate=120.0, seed=0)
    lab = OnlineLabeler()
    lab.start(scene.labels, scene.first_frame(), scene.rate)
    right, steps, times = [], [], []
    t, elapsed = 1, 1
    while t < scene.n_frames:
        t0 = time.perf_counter()
        result = lab.label(scene.frame(t).copy(), elapsed=elapsed)
        took = time.perf_counter() - t0
        truth = scene.frame_truth(t)
        real = np.flatnonzero(truth >= 0)
        right.append(float(np.mean(result.point_index[truth[real]] == real)))
        elapsed = max(1, math.ceil(took * slowdown * scene.rate))
        steps.append(elapsed)
        times.append(took * 1e3)
        t += elapsed
    ok = np.asarray(right)
    return {
        "slowdown": slowdown,
        "labeled": int(ok.size),
        "mean_step": float(np.mean(steps)),
        "median_step": float(np.median(steps)),
        "right": float(ok.mean()),
        "right_last_third": float(ok[-max(1, ok.size // 3) :].mean()),
        "median_ms": float(np.median(times)),
    }


def report(rows: Sequence[dict[str, Any]], n_frames: int) -> str:
    header = ("slowdown", "labeled", "every n-th (mean)", "median", "right %", "last third %")
    body = [
        (
            f"{r['slowdown']:g}",
            str(r["labeled"]),
            f"{r['mean_step']:.2f}",
            f"{r['median_step']:g}",
            f"{100 * r['right']:.2f}",
            f"{100 * r['right_last_third']:.2f}",
        )
        for r in rows
    ]
    widths = [max(len(x[i]) for x in (header, *body)) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(x, widths, strict=True)) for x in (header, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines += [
        "",
        f"{SUBJECTS} synthetic people, {n_frames} frames at 120 Hz; the next frame is the one "
        "captured slowdown x (the call's time) later;",
        "median call ms: "
        + ", ".join(f"{r['median_ms']:.1f} (slowdown {r['slowdown']:g})" for r in rows),
    ]
    return "\n".join(lines)


def main() -> str:
    logging.getLogger("mocaplabel").setLevel(logging.ERROR)  # training notes of the scene
    return report([run(s) for s in SLOWDOWNS], N_FRAMES)


if __name__ == "__main__":
    print(main())
