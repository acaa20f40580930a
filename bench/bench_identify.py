"""Cost of automatic identification (:func:`mocaplabel.core.identify.identify`).

Scenes: ``synthetic_scene(5, n_frames=600, seed=0)`` (five 45-marker people at 120 Hz meeting in
a circle, 0.5 mm noise, 3 % occlusion, 1 ghost/frame) and, when the shared recordings are found,
``named_scene("cmu-hdm05")`` (five real 41-marker performers). Models are trained on each
subject's true trajectories (:func:`~mocaplabel.core.model.fit_subject_model`). Three cases,
each timed with :func:`time.perf_counter` over ``FRAMES`` frames spread over the scene:

- ``cold start``: every subject from nothing (all models, the whole frame);
- ``one subject``: one subject lost entirely, the others' points excluded (its model only);
- ``one body``: one rigid body lost, the rest of its subject tracked (``known``), every other
  point excluded — what the online labeler runs in the background per frame.

The table gives median and p99 ms, the share of the 8.33 ms budget of 120 Hz the median takes,
and accuracy (share of the points looked for that got their true label). One untimed call
first fills the per-model caches (body links, handedness groups), as a labeler started from
models would. Run on one thread (BLAS variables set to 1 when run as a script).

From the repository root: ``python -m bench identify`` or ``python bench/bench_identify.py``.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "numpy" not in sys.modules:
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_name] = "1"

import time
from pathlib import Path

import numpy as np

from mocaplabel.core.identify import identify
from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.io.recording import split_label
from mocaplabel.sim.scene import Scene

FRAMES = 40
BUDGET_MS = 1e3 / 120.0
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"


def _models(scene: Scene) -> list[SubjectModel]:
    subj = scene.marker_subject
    out = []
    for k, name in enumerate(scene.subjects):
        idx = np.flatnonzero(subj == k)
        markers = [split_label(scene.labels[i])[1] for i in idx]
        out.append(fit_subject_model(scene.truth[:, idx], markers, name, scene.rate))
    return out


def _stats(times: list[float]) -> tuple[float, float]:
    ms = np.array(times) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 99))


def measure(scene: Scene, name: str) -> list[str]:
    """Rows of the report for one scene."""
    models = _models(scene)
    subj = scene.marker_subject
    offset = [int(np.flatnonzero(subj == k)[0]) for k in range(len(models))]
    frames = np.linspace(60, scene.n_frames - 1, FRAMES).astype(np.intp)
    rng = np.random.default_rng(0)
    cases: dict[str, tuple[list[float], list[int]]] = {
        "cold start": ([], []),
        "one subject": ([], []),
        "one body": ([], []),
    }
    identify(models, scene.frame(int(frames[0])))  # warm the per-model caches (body links)
    for t in frames:
        pts = scene.frame(int(t))
        truth = scene.frame_truth(int(t))
        point_of = np.full(scene.n_markers, -1)
        point_of[truth[truth >= 0]] = np.flatnonzero(truth >= 0)
        # cold start
        t0 = time.perf_counter()
        ident = identify(models, pts)
        cases["cold start"][0].append(time.perf_counter() - t0)
        right = sum(
            int(
                np.sum(
                    s.assign[s.assign >= 0] == point_of[offset[k] + np.flatnonzero(s.assign >= 0)]
                )
            )
            for k, s in enumerate(ident.subjects)
        )
        cases["cold start"][1].extend([right, int(np.sum(truth >= 0))])
        # one subject lost: its points free, all others taken
        k = int(rng.integers(len(models)))
        mine = np.flatnonzero(subj == k)
        exclude = np.ones(pts.shape[0], dtype=bool)
        exclude[point_of[mine][point_of[mine] >= 0]] = False
        exclude[truth < 0] = False  # ghosts stay in play
        t0 = time.perf_counter()
        s = identify([models[k]], pts, exclude=exclude).subjects[0]
        cases["one subject"][0].append(time.perf_counter() - t0)
        cases["one subject"][1].extend(
            [
                int(np.sum((s.assign >= 0) & (s.assign == point_of[mine]))),
                int(np.sum(point_of[mine] >= 0)),
            ]
        )
        # one body lost, the rest of its subject tracked
        body = np.array(models[k].bodies[int(rng.integers(len(models[k].bodies)))])
        wanted = np.zeros(mine.size, dtype=bool)
        wanted[body] = True
        known = scene.truth[int(t), mine].copy()
        known[wanted | (point_of[mine] < 0)] = np.nan
        exclude = np.ones(pts.shape[0], dtype=bool)
        free = point_of[mine[body]]
        exclude[free[free >= 0]] = False
        exclude[truth < 0] = False
        t0 = time.perf_counter()
        s = identify([models[k]], pts, exclude=exclude, wanted=[wanted], known=[known]).subjects[0]
        cases["one body"][0].append(time.perf_counter() - t0)
        got = int(np.sum((s.assign[body] >= 0) & (s.assign[body] == free)))
        cases["one body"][1].extend([got, int(np.sum(free >= 0))])
    rows = []
    for case, (times, counts) in cases.items():
        med, p99 = _stats(times)
        acc = sum(counts[0::2]) / max(sum(counts[1::2]), 1)
        rows.append(
            f"| {name} | {case} | {med:.2f} | {p99:.2f} | {med / BUDGET_MS:.2f} | {acc:.3f} |"
        )
    return rows


def main() -> str:
    from mocaplabel.sim.presets import named_scene, synthetic_scene

    lines = [
        f"identify(): {FRAMES} frames per scene, 5 subjects; ms per call",
        "",
        "| scene | case | median ms | p99 ms | median / 8.33 ms | accuracy |",
        "|---|---|---|---|---|---|",
    ]
    lines += measure(synthetic_scene(5, n_frames=600, seed=0), "synthetic 5x45")
    if DATA.is_dir():
        lines += measure(named_scene("cmu-hdm05", DATA, n_frames=600, seed=0), "cmu-hdm05 5x41")
    else:
        lines.append(f"(cmu-hdm05 skipped: {DATA} not found)")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
