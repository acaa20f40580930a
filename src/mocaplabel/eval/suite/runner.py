"""Running the suite: each labeler on each case, from a first frame and from models, scored.

A task is one case with one labeler (and the steps it runs without). It builds the case's
scenes, runs the closest-point baseline and the labeler on them in the same process (so their
times per frame are measured side by side), and scores every run (:func:`score_run`). Tasks
are independent and run in worker processes (``jobs``); every number is computed inside the
task, so the order and the number of processes change no score.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mocaplabel.core.model import SubjectModel
from mocaplabel.core.registry import BASELINE, make_labeler
from mocaplabel.core.types import FloatArray, FrameResult, Labeler
from mocaplabel.eval.metrics import labeler_body_scale, score
from mocaplabel.eval.run import model_groups
from mocaplabel.eval.suite.audit import Audit
from mocaplabel.eval.suite.cases import Built, Case, build
from mocaplabel.eval.suite.split import Split
from mocaplabel.sim.scene import Scene

logger = logging.getLogger("mocaplabel.eval.suite")

FIRST_FRAME, MODELS = "first-frame", "models"
MODES = (FIRST_FRAME, MODELS)
#: Share of a scene's scored frames in its first and in its last "tenth" (decay).
TENTH = 0.1
#: Recovery is also reported over gaps of at most this many frames.
SHORT_GAP_FRAMES = 20


@dataclass(frozen=True)
class Scores:
    """What one labeler did on one scene from one start (see the suite's docs for each)."""

    frames: int
    accuracy: float
    n_real: int
    n_correct: int
    ghosts: int
    ghosts_labeled: int
    markers: int
    never_labeled: tuple[str, ...]
    acquire_median: float
    acquire_max: float
    late_markers: int
    late_acquire_max: float
    first_tenth: float
    last_tenth: float
    n_recovered: int
    recovery_median_mm: float
    recovery_median_rel: float
    recovery_short_median_mm: float
    recovery_short_median_rel: float
    recovered_visible: int
    recovered_visible_far: int
    n_errors: int
    errors_flagged: int
    time_median_ms: float
    time_p99_ms: float
    time_max_ms: float

    @property
    def ghost_rate(self) -> float:
        return self.ghosts_labeled / self.ghosts if self.ghosts else float("nan")

    @property
    def decay(self) -> float:
        """Last tenth's accuracy minus the first tenth's (negative: errors accumulate)."""
        return self.last_tenth - self.first_tenth


@dataclass(frozen=True)
class Row:
    """One run: the case, the labeler and its start, its scores, the baseline's times beside."""

    case: str
    kind: str
    half: str
    rate: float
    labeler: str
    mode: str
    scores: Scores
    without: tuple[str, ...] = ()
    baseline_time_ms: tuple[float, float, float] | None = None  #: median, p99, max
    audit_share: float = float("nan")
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Task:
    """One case for one labeler, as sent to a worker process."""

    case: Case
    labeler: str
    split: Split
    folder: str
    without: tuple[str, ...] = ()
    model_start: bool = True


# --- one run ---------------------------------------------------------------------------------
def label_scene(
    scene: Scene, labeler: Labeler, start: Callable[[], None] | None = None
) -> tuple[list[FrameResult], FloatArray]:
    """Start ``labeler`` (on the scene's first frame, or by ``start``), label frames 1..T-1;
    the results and each ``label()`` call's time (ms)."""
    if start is None:
        labeler.start(scene.labels, scene.first_frame(), scene.rate)
    else:
        start()
    results: list[FrameResult] = []
    times = np.empty(max(scene.n_frames - 1, 0))
    clock = time.perf_counter
    for t in range(1, scene.n_frames):
        points = scene.frame(t).copy()
        t0 = clock()
        results.append(labeler.label(points))
        times[t - 1] = clock() - t0
    return results, times * 1e3


def _share(correct: np.ndarray, visible: np.ndarray) -> float:
    n = int(visible.sum())
    return float(correct.sum()) / n if n else float("nan")


def _median(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def score_run(
    scene: Scene,
    results: Sequence[FrameResult],
    times_ms: FloatArray,
    *,
    labels: Sequence[str] | None = None,
    interchangeable: Sequence[Sequence[str]] | None = None,
    body_scale: FloatArray | None = None,
    audit: Audit | None = None,
) -> Scores:
    """The suite's scores of ``results`` (frames 1.. of ``scene``) and ``times_ms``."""
    m = score(
        scene,
        results,
        start=1,
        body_scale=body_scale,
        labels=labels,
        interchangeable=interchangeable,
    )
    assert m.sample_correct is not None and m.sample_visible is not None
    correct, visible = m.sample_correct, m.sample_visible
    n_frames = correct.shape[0]
    # acquisition: frames from a marker's first scored appearance to its first correct label
    seen = visible.any(axis=0)
    first_seen = np.argmax(visible, axis=0)
    ever = correct.any(axis=0)
    first_right = np.argmax(correct, axis=0)
    acquired = seen & ever
    delay = (first_right - first_seen)[acquired].astype(np.float64)
    delay = np.maximum(delay, 0.0)
    never = [scene.labels[i] for i in np.flatnonzero(seen & ~ever)]
    late = scene.visible[1:].any(axis=0) & ~scene.visible[0]  # absent from the first frame
    late_delay = np.where(late & acquired, first_right - first_seen, -1)
    late_max = float(late_delay.max()) if (late & acquired).any() else float("nan")
    if (late & seen & ~ever).any():
        late_max = float("inf")
    tenth = max(1, round(TENTH * n_frames))
    short = m.recovery_gap <= SHORT_GAP_FRAMES
    errors = visible & ~correct
    flagged = 0
    if audit is not None:
        flagged = int((errors & audit.flagged[1 : 1 + n_frames]).sum())
    times = np.asarray(times_ms, dtype=np.float64)
    return Scores(
        frames=n_frames,
        accuracy=m.accuracy,
        n_real=m.n_real,
        n_correct=m.n_correct,
        ghosts=m.n_ghosts,
        ghosts_labeled=m.n_ghost_labeled,
        markers=int(seen.sum()),
        never_labeled=tuple(never),
        acquire_median=_median(delay),
        acquire_max=float(delay.max()) if delay.size else float("nan"),
        late_markers=int((late & seen).sum()),
        late_acquire_max=late_max,
        first_tenth=_share(correct[:tenth], visible[:tenth]),
        last_tenth=_share(correct[-tenth:], visible[-tenth:]),
        n_recovered=m.n_recovered,
        recovery_median_mm=m.recovery_median_mm,
        recovery_median_rel=m.recovery_median_rel,
        recovery_short_median_mm=_median(m.recovery_error_mm[short]),
        recovery_short_median_rel=_median(m.recovery_error_rel[short]),
        recovered_visible=m.n_recovered_visible,
        recovered_visible_far=m.n_recovered_visible_far,
        n_errors=int(errors.sum()),
        errors_flagged=flagged,
        time_median_ms=float(np.median(times)) if times.size else float("nan"),
        time_p99_ms=float(np.quantile(times, 0.99)) if times.size else float("nan"),
        time_max_ms=float(times.max()) if times.size else float("nan"),
    )


def _time_triple(s: Scores) -> tuple[float, float, float]:
    return (s.time_median_ms, s.time_p99_ms, s.time_max_ms)


def _row(task: Task, built: Built, labeler: str, mode: str, s: Scores, **kw: Any) -> Row:
    audit = built.audit if mode == FIRST_FRAME else built.model_audit
    return Row(
        case=built.case.name,
        kind=built.case.kind,
        half=built.case.half,
        rate=built.case.rate,
        labeler=labeler,
        mode=mode,
        scores=s,
        without=task.without if labeler != BASELINE else (),
        audit_share=audit.share if audit is not None else float("nan"),
        settings=dict(built.case.settings),
        **kw,
    )


def _first_frame_run(scene: Scene, labeler: Labeler, audit: Audit | None) -> Scores:
    results, times = label_scene(scene, labeler)
    return score_run(
        scene,
        results,
        times,
        labels=labeler.labels,
        body_scale=labeler_body_scale(labeler, scene.n_markers),
        audit=audit,
    )


def _model_run(
    scene: Scene, labeler: Labeler, models: Sequence[SubjectModel], audit: Audit | None
) -> Scores:
    start_models: Any = getattr(labeler, "start_models")  # noqa: B009 (checked by the caller)
    results, times = label_scene(scene, labeler, lambda: start_models(models, scene.rate))
    return score_run(
        scene,
        results,
        times,
        labels=labeler.labels,
        interchangeable=model_groups(models),
        body_scale=labeler_body_scale(labeler, scene.n_markers),
        audit=audit,
    )


def run_task(task: Task) -> list[Row]:
    """The rows of one task: the baseline's, then the labeler's from each start it has."""
    built = build(task.case, task.split, Path(task.folder))
    base = _first_frame_run(built.scene, make_labeler(BASELINE), built.audit)
    rows = [_row(task, built, BASELINE, FIRST_FRAME, base, baseline_time_ms=_time_triple(base))]
    if task.labeler == BASELINE:
        return rows
    lab = make_labeler(task.labeler, without=task.without)
    s = _first_frame_run(built.scene, lab, built.audit)
    rows.append(
        _row(task, built, task.labeler, FIRST_FRAME, s, baseline_time_ms=_time_triple(base))
    )
    lab = make_labeler(task.labeler, without=task.without)
    if task.model_start and built.models and hasattr(lab, "start_models"):
        scene = built.model_scene if built.model_scene is not None else built.scene
        beside = base
        if scene is not built.scene:  # the baseline's times on the scene this run labels
            beside = _first_frame_run(scene, make_labeler(BASELINE), built.model_audit)
        s = _model_run(scene, lab, built.models, built.model_audit)
        rows.append(
            _row(task, built, task.labeler, MODELS, s, baseline_time_ms=_time_triple(beside))
        )
    return rows


# --- many ------------------------------------------------------------------------------------
def _cost(case: Case) -> float:
    """A rough size of a case, to start the largest first."""
    s = case.settings
    if "people" in s:
        return float(s["duration_s"]) * float(s["rate"]) * len(s["people"])
    return float(s.get("limit") or 5000)


def run_tasks(tasks: Iterable[Task], *, jobs: int = 1, progress: bool = True) -> list[Row]:
    """Every task's rows, in the order of ``tasks`` whatever order they finish in."""
    todo = list(tasks)
    order = sorted(range(len(todo)), key=lambda i: -_cost(todo[i].case))
    out: list[list[Row] | None] = [None] * len(todo)
    bar = tqdm(
        total=len(todo),
        desc="suite",
        unit="run",
        file=sys.stderr,
        disable=not (progress and sys.stderr.isatty()),
    )
    with bar:
        if jobs <= 1:
            for i in order:
                out[i] = run_task(todo[i])
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {pool.submit(run_task, todo[i]): i for i in order}
                for fut in as_completed(futures):
                    out[futures[fut]] = fut.result()
                    bar.update(1)
    return [row for rows in out if rows is not None for row in rows]


def default_jobs() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on every platform
        return max(1, os.cpu_count() or 1)
