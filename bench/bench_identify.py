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

When the shared recordings are found, a fourth case, ``cross motion``: one performer's model
trained on one recording (CMU 85, jump-twist or breakdance) identifies single frames of the other
(``CROSS_FRAMES`` frames, all points, one subject), both directions.

The table gives median and p99 ms, the share of the 8.33 ms budget of 120 Hz the median takes,
accuracy (share of the points looked for that got their true label) and wrong (share that got
another marker's label). One untimed call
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
CROSS_FRAMES = 60
CROSS = ("cmu_85_02_jumptwist.c3d", "cmu_85_12_breakdance.c3d")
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
    wrong = dict.fromkeys(cases, 0)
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
        wrong["cold start"] += sum(
            int(
                np.sum(
                    s.assign[s.assign >= 0] != point_of[offset[k] + np.flatnonzero(s.assign >= 0)]
                )
            )
            for k, s in enumerate(ident.subjects)
        )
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
        wrong["one subject"] += int(np.sum((s.assign >= 0) & (s.assign != point_of[mine])))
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
        wrong["one body"] += int(np.sum((s.assign[body] >= 0) & (s.assign[body] != free)))
    return [
        _row(name, case, times, sum(counts[0::2]), wrong[case], sum(counts[1::2]))
        for case, (times, counts) in cases.items()
    ]


def _row(name: str, case: str, times: list[float], right: int, wrong: int, total: int) -> str:
    med, p99 = _stats(times)
    acc, bad = right / max(total, 1), wrong / max(total, 1)
    return (
        f"| {name} | {case} | {med:.2f} | {p99:.2f} | {med / BUDGET_MS:.2f} | {acc:.3f} "
        f"| {bad:.3f} |"
    )


def _labeled(path: Path) -> tuple[np.ndarray, list[str], float]:
    """Labeled channels of a recording: positions (NaN where unseen), marker names, rate."""
    from mocaplabel.io import read

    rec = read(path)
    rec = rec.select(np.flatnonzero(rec.labeled))
    pos = rec.positions.copy()
    pos[~(rec.residuals >= 0)] = np.nan
    return pos, [split_label(x)[1] for x in rec.marker_names], rec.rate


def measure_cross(train: Path, test: Path) -> str:
    """Row of the report: the model of ``train`` identifying single frames of ``test``."""
    pos_a, names, rate = _labeled(train)
    pos_b, names_b, _ = _labeled(test)
    pos_b = pos_b[:, [names_b.index(n) for n in names]]
    model = fit_subject_model(pos_a, names, "S", rate)
    frames = np.linspace(0, pos_b.shape[0] - 1, CROSS_FRAMES).astype(np.intp)
    times: list[float] = []
    right = wrong = total = 0
    for k, t in enumerate(frames):
        seen = np.flatnonzero(np.all(np.isfinite(pos_b[t]), axis=1))
        perm = np.random.default_rng(k).permutation(seen.size)
        where = np.argsort(perm)
        t0 = time.perf_counter()
        s = identify([model], pos_b[t, seen][perm]).subjects[0]
        times.append(time.perf_counter() - t0)
        a = s.assign[seen]
        right += int(np.sum(a == where))
        wrong += int(np.sum((a >= 0) & (a != where)))
        total += seen.size
    case = f"cross motion {train.stem[7:]} -> {test.stem[7:]}"
    return _row("cmu 85 1x41", case, times, right, wrong, total)


def main() -> str:
    from mocaplabel.sim.presets import named_scene, synthetic_scene

    lines = [
        f"identify(): {FRAMES} frames per scene, 5 subjects; ms per call",
        "",
        "| scene | case | median ms | p99 ms | median / 8.33 ms | accuracy | wrong |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += measure(synthetic_scene(5, n_frames=600, seed=0), "synthetic 5x45")
    if DATA.is_dir():
        lines += measure(named_scene("cmu-hdm05", DATA, n_frames=600, seed=0), "cmu-hdm05 5x41")
        a, b = (DATA / x for x in CROSS)
        lines += [measure_cross(a, b), measure_cross(b, a)]
    else:
        lines.append(f"(cmu-hdm05 skipped: {DATA} not found)")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
