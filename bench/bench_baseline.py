"""Per-frame time of the closest-point baseline on scenes of 1, 5 and 10 subjects.

Uses sim's synthetic scenes (``mocaplabel.sim.presets.synthetic_scene``: 41-marker subjects,
default noise, occlusion and ghosts, people interacting) when available; otherwise hand-made
random-walk scenes of 41-marker subjects with one ghost per frame (see the ``scene`` column).
"""

from __future__ import annotations

import importlib
import time

import numpy as np

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.eval.metrics import score
from mocaplabel.eval.run import run_labeler
from mocaplabel.eval.toy import random_walk_scene
from mocaplabel.sim.scene import Scene

SUBJECTS = (1, 5, 10)
N_FRAMES = 1200
REPEATS = 3  #: the median time per frame is taken over all frames of all repeats


def make_scene(n_subjects: int) -> tuple[Scene, str]:
    try:
        presets = importlib.import_module("mocaplabel.sim.presets")
    except ImportError:
        return random_walk_scene(n_subjects, 41, n_frames=N_FRAMES, seed=0), "random walk"
    scene: Scene = presets.synthetic_scene(n_subjects, n_frames=N_FRAMES, seed=0)
    return scene, "sim synthetic"


def main() -> str:
    header = ("subjects", "markers", "points/fr", "scene", "median ms", "p99 ms", "accuracy %")
    rows = []
    for n in SUBJECTS:
        t0 = time.perf_counter()
        scene, kind = make_scene(n)
        build = time.perf_counter() - t0
        times = []
        for _ in range(REPEATS):
            results, ms = run_labeler(scene, ClosestPointLabeler(), progress=False)
            times.append(ms)
        all_ms = np.concatenate(times)
        accuracy = score(scene, results).accuracy
        rows.append(
            (
                str(n),
                str(scene.n_markers),
                f"{scene.n_points.mean():.0f}",
                f"{kind} ({build:.1f} s)",
                f"{np.median(all_ms):.3f}",
                f"{np.quantile(all_ms, 0.99):.3f}",
                f"{100 * accuracy:.2f}",
            )
        )
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in (header, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(f"{N_FRAMES} frames at 120 Hz, {REPEATS} repeats, time of each label() call")
    return "\n".join(lines)
