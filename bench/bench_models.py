"""The online labeler started from subject models (issue 4's labeler-level targets).

Three measurements, on the real recordings (skipped with a message when ``../shared/data/mocap``
is absent), models trained by :func:`mocaplabel.eval.run.models_from_truth` or, across takes, by
:func:`~mocaplabel.core.model.fit_subject_model` on another recording:

- ``cold start``: the ``cmu-hdm05`` scene at 120, 60 and 30 Hz; the labeler is started from the
  models at ``STARTS`` frames spread over the scene, and for each subject we count the frames
  until at least 90 % of its visible markers carry their true label (``> LOOK`` frames = not
  found). Reported: share found in the first frame and within 10 frames, worst case, and the
  distribution (how many subject runs took each number of frames).
- ``hidden 1 s``: at 120 Hz, every subject in turn loses all its points for 120 frames (at
  frames 300 and 700); frames after its return until 90 % of its visible markers are right again.
- ``cross motion``: CMU subject 85, a model trained on one take (jump-twist or breakdance)
  labels a 1200- or 800-frame scene of the other (``real_scene``, the evaluation's degradation).

From the repository root: ``python -m bench models``.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "numpy" not in sys.modules:
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_name] = "1"

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.core.online import ModelStartLabeler, OnlineLabeler
from mocaplabel.sim.scene import Scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"
STARTS = 20
LOOK = 30
GOOD = 0.9
CROSS = (("cmu_85_02_jumptwist.c3d", "cmu_85_12_breakdance.c3d", 1200),
         ("cmu_85_12_breakdance.c3d", "cmu_85_02_jumptwist.c3d", 800))  # fmt: skip


def _subject_ok(
    result_index: np.ndarray, truth: np.ndarray, subject_of: np.ndarray, k: int
) -> bool | None:
    """Whether >= 90 % of subject ``k``'s visible markers got their true point (None: unseen)."""
    real = np.flatnonzero(truth >= 0)
    mine = real[subject_of[truth[real]] == k]
    if mine.size == 0:
        return None
    return bool(np.mean(result_index[truth[mine]] == mine) >= GOOD)


def cold_start(scene: Scene, models: Sequence[SubjectModel]) -> list[int]:
    """Frames to identify each subject from a cold start, over ``STARTS`` start frames."""
    subject_of = scene.marker_subject
    frames = []
    for s0 in np.linspace(1, scene.n_frames - LOOK - 1, STARTS).astype(int):
        lab = OnlineLabeler()
        lab.start_models(models, scene.rate)
        first: dict[int, int] = {}
        for step in range(LOOK):
            t = int(s0) + step
            r = lab.label(scene.frame(t))
            for k in range(len(models)):
                if k not in first and _subject_ok(
                    r.point_index, scene.frame_truth(t), subject_of, k
                ):
                    first[k] = step + 1
        frames += [first.get(k, LOOK + 1) for k in range(len(models))]
    return frames


def hidden(scene: Scene, models: Sequence[SubjectModel]) -> list[int]:
    """Frames to relabel each subject after it was hidden for one second (at 300 and 700)."""
    subject_of = scene.marker_subject
    out = []
    span = round(scene.rate)
    for k in range(len(models)):
        for h0 in (300, 700):
            lab = OnlineLabeler()
            lab.start_models(models, scene.rate)
            back = LOOK + 1
            for t in range(1, h0 + span + LOOK):
                pts, truth = scene.frame(t), scene.frame_truth(t)
                if h0 <= t < h0 + span:
                    keep = ~((truth >= 0) & (subject_of[np.maximum(truth, 0)] == k))
                    pts, truth = pts[keep], truth[keep]
                r = lab.label(pts)
                if (
                    t >= h0 + span
                    and back > LOOK
                    and _subject_ok(r.point_index, truth, subject_of, k)
                ):
                    back = t - (h0 + span) + 1
            out.append(back)
    return out


def cross_motion(train: Path, test: Path, n_frames: int) -> float:
    """Accuracy of a model trained on ``train`` labeling a scene of ``test`` (one performer)."""
    from mocaplabel.eval.run import evaluate
    from mocaplabel.io import read
    from mocaplabel.io.recording import split_label
    from mocaplabel.sim.presets import real_scene

    rec = read(train)
    scene = real_scene([test], n_frames=n_frames)
    names = [split_label(x)[1] for x in scene.labels]
    own = [split_label(x)[1] for x in rec.labels]
    positions = rec.positions[:, [own.index(n) for n in names]].copy()
    positions[~(rec.residuals[:, [own.index(n) for n in names]] >= 0)] = np.nan
    model = fit_subject_model(positions, names, scene.subjects[0], rec.rate)
    report = evaluate(scene, {"models": lambda: ModelStartLabeler([model])}, progress=False)
    return next(r.metrics.accuracy for r in report.runs if r.labeler == "models")


def _summary(frames: Sequence[int]) -> str:
    f = np.asarray(frames)
    worst = "not found" if f.max() > LOOK else f"{int(f.max())} frames"
    value, count = np.unique(f, return_counts=True)
    spread = ", ".join(
        f"{'never' if v > LOOK else int(v)}: {int(c)}" for v, c in zip(value, count, strict=True)
    )
    return (
        f"{f.size} | {100 * np.mean(f == 1):.0f} % | {100 * np.mean(f <= 10):.0f} % | {worst}"
        f" | {spread}"
    )


def main() -> str:
    logging.disable(logging.WARNING)
    if not DATA.is_dir():
        return f"(skipped: the real recordings are not at {DATA})"
    from mocaplabel.eval.run import models_from_truth
    from mocaplabel.sim.presets import named_scene

    lines = [
        "subject models, no labeled frame (cmu-hdm05 scene, models trained on its truth)",
        "",
        "| case | subject runs | right in frame 1 | within 10 frames | worst "
        "| frames until right: runs |",
        "|---|---|---|---|---|---|",
    ]
    scene120 = named_scene("cmu-hdm05", DATA)
    models = models_from_truth(scene120)
    for k, hz in ((1, 120), (2, 60), (4, 30)):
        scene = scene120 if k == 1 else named_scene("cmu-hdm05", DATA, downsample=k)
        lines.append(f"| cold start {hz} Hz | " + _summary(cold_start(scene, models)) + " |")
    lines.append("| hidden 1 s, 120 Hz | " + _summary(hidden(scene120, models)) + " |")
    lines += ["", "| cross motion (CMU 85) | frames | accuracy |", "|---|---|---|"]
    for a, b, n in CROSS:
        acc = cross_motion(DATA / a, DATA / b, n)
        lines.append(f"| {a[:-4]} model on {b[:-4]} | {n} | {100 * acc:.2f} % |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
