"""Evaluation runs: every labeler on the same scene, timed and scored, beside the baseline.

Each labeler is started from the scene's labeled first frame (``scene.first_frame()`` with
``scene.labels`` and ``scene.rate``) and then labels frames ``1 .. T-1``; every ``label()`` call is
timed with :func:`time.perf_counter`. The closest-point baseline always runs in the same
evaluation, so each labeler's cost can be given as a ratio to it (docs/design.md §5).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from mocaplabel.core.model import SubjectModel, fit_subject_model, instance_name
from mocaplabel.core.registry import BASELINE, LABELERS
from mocaplabel.core.structure import pair_distance_stats
from mocaplabel.core.types import FloatArray, FrameResult, Labeler
from mocaplabel.errors import InputError
from mocaplabel.eval.metrics import (
    Metrics,
    labeler_body_scale,
    labeler_interchangeable,
    score,
)
from mocaplabel.io.recording import split_label
from mocaplabel.sim.scene import Scene

logger = logging.getLogger("mocaplabel.eval")

#: Runs shorter than this many frames get no progress bar.
PROGRESS_MIN_FRAMES = 300


@dataclass(frozen=True, eq=False)
class LabelerRun:
    """One labeler on one scene at one frame rate: its scores and per-frame times."""

    labeler: str
    rate: float
    downsample: int
    metrics: Metrics
    times_ms: FloatArray
    cost_ratio: float | None = None  #: median time / baseline median time in the same run

    @property
    def time_median_ms(self) -> float:
        return float(np.median(self.times_ms)) if self.times_ms.size else float("nan")

    @property
    def time_p99_ms(self) -> float:
        return float(np.quantile(self.times_ms, 0.99)) if self.times_ms.size else float("nan")

    @property
    def time_mean_ms(self) -> float:
        return float(self.times_ms.mean()) if self.times_ms.size else float("nan")


@dataclass(frozen=True, eq=False)
class EvalReport:
    """The runs of one evaluation, in order (labelers within each rate), and the scene used."""

    runs: tuple[LabelerRun, ...]
    scene: dict[str, Any] = field(default_factory=dict)

    @property
    def labelers(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.labeler for r in self.runs))

    @property
    def rates(self) -> tuple[float, ...]:
        return tuple(dict.fromkeys(r.rate for r in self.runs))

    def run(self, labeler: str, rate: float | None = None) -> LabelerRun:
        """The run of ``labeler`` (at ``rate``, or the first one found)."""
        for r in self.runs:
            if r.labeler == labeler and (rate is None or r.rate == rate):
                return r
        raise KeyError(f"no run of {labeler!r} at {rate} Hz")

    @staticmethod
    def merge(reports: Iterable[EvalReport]) -> EvalReport:
        reports = list(reports)
        runs = tuple(r for rep in reports for r in rep.runs)
        return EvalReport(runs=runs, scene=dict(reports[0].scene) if reports else {})


def scene_info(scene: Scene) -> dict[str, Any]:
    """What a report says about its scene (its ``params`` plus sizes)."""
    info: dict[str, Any] = dict(scene.params)
    info.update(
        frames=scene.n_frames,
        rate=scene.rate,
        markers=scene.n_markers,
        subjects=list(scene.subjects),
        ghosts=int((scene.point_marker == -1).sum()),
    )
    return info


def _show_progress(progress: bool, n_frames: int) -> bool:
    return progress and n_frames >= PROGRESS_MIN_FRAMES and sys.stderr.isatty()


def run_labeler(
    scene: Scene, labeler: Labeler, *, progress: bool = True, desc: str = ""
) -> tuple[list[FrameResult], FloatArray]:
    """Start ``labeler`` on the scene's first frame, label the rest; results and times (ms)."""
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    n = scene.n_frames - 1
    results: list[FrameResult] = []
    times = np.empty(max(n, 0))
    clock = time.perf_counter
    with tqdm(
        total=n,
        desc=desc or labeler.name,
        unit="fr",
        file=sys.stderr,
        disable=not _show_progress(progress, n),
        leave=False,
    ) as bar:
        for t in range(1, scene.n_frames):
            points = scene.frame(t).copy()
            t0 = clock()
            result = labeler.label(points)
            times[t - 1] = clock() - t0
            results.append(result)
            bar.update(1)
    return results, times * 1e3


def reordered(model: SubjectModel, markers: Sequence[str]) -> SubjectModel:
    """``model`` with its markers in the order ``markers`` (the same names, permuted).

    Pair matrices, per-marker arrays, body indices and body shapes follow the markers; bodies
    keep their order. A mirrored copy of a performer (left and right names swapped in place)
    lists the same markers in another order, and the labeler needs its scene order.
    """
    names = tuple(markers)
    if names == model.markers:
        return model
    if sorted(names) != sorted(model.markers) or len(set(names)) != len(names):
        raise InputError(f"{model.name}: {len(names)} markers are not the model's markers")
    where = {x: i for i, x in enumerate(model.markers)}
    perm = np.array([where[x] for x in names], dtype=np.intp)  # new i <- old perm[i]
    new_of = np.empty_like(perm)
    new_of[perm] = np.arange(perm.size)
    bodies = []
    shapes = []
    for body, shape in zip(model.bodies, model.body_shapes, strict=True):
        new = sorted(int(new_of[i]) for i in body)
        bodies.append(tuple(new))
        shapes.append(shape[[body.index(int(perm[i])) for i in new]])
    square = np.ix_(perm, perm)
    return dataclasses.replace(
        model,
        markers=names,
        bodies=tuple(bodies),
        mean=model.mean[square],
        sd=model.sd[square],
        count=model.count[square],
        dist_min=model.dist_min[square],
        dist_max=model.dist_max[square],
        process_noise=model.process_noise[perm],
        template=model.template[perm],
        body_shapes=tuple(shapes),
    )


def same_model(a: SubjectModel, b: SubjectModel) -> bool:
    """True when ``a`` and ``b`` are one model under two names (shared or equal arrays).

    The marker order may differ (a mirrored instance): ``b`` is compared in ``a``'s order.
    """
    if a is b:
        return True
    if a.markers != b.markers:
        if sorted(a.markers) != sorted(b.markers):
            return False
        b = reordered(b, a.markers)
    if a.bodies != b.bodies or len(a.body_shapes) != len(b.body_shapes):
        return False
    arrays = ("mean", "sd", "count", "dist_min", "dist_max", "process_noise", "template")
    pairs = [(getattr(a, k), getattr(b, k)) for k in arrays]
    pairs += list(zip(a.body_shapes, b.body_shapes, strict=True))
    return all(x is y or np.array_equal(x, y, equal_nan=True) for x, y in pairs)


def interchangeable_groups(labeler: Labeler) -> list[list[str]] | None:
    """Groups of the labeler's subjects that are instances of one model, or ``None``.

    A labeler's own ``interchangeable_subjects()`` is used when it has one; otherwise a labeler
    started from subject models (a ``models`` attribute of
    :class:`~mocaplabel.core.model.SubjectModel`, as
    :class:`~mocaplabel.core.online.ModelStartLabeler` has) is grouped by :func:`same_model`,
    in the order of its models (every subject once; single-model groups included). Any other
    labeler gets ``None``: its labels are compared literally.
    """
    declared = labeler_interchangeable(labeler)
    if declared is not None:
        return declared
    models: Any = getattr(labeler, "models", None)
    if not isinstance(models, Sequence) or not models:
        return None
    if not all(isinstance(m, SubjectModel) for m in models):
        return None
    return model_groups(models)


def model_groups(models: Sequence[SubjectModel]) -> list[list[str]]:
    """The models' subject names grouped by :func:`same_model`, in model order (every subject
    once; single-model groups included)."""
    groups: list[tuple[SubjectModel, list[str]]] = []
    for model in models:
        for first, names in groups:
            if same_model(first, model):
                names.append(model.name)
                break
        else:
            groups.append((model, [model.name]))
    return [names for _, names in groups]


def evaluate(
    scene: Scene,
    labelers: Mapping[str, Callable[[], Labeler]],
    *,
    progress: bool = True,
    downsample: int = 1,
    scene_name: str | None = None,
) -> EvalReport:
    """Run and score every labeler on ``scene``; the baseline is added if it is not among them.

    ``downsample`` only records how the scene was made (its frame rate is ``scene.rate``);
    ``scene_name`` is recorded in the report's scene description. A labeler whose subjects
    include instances of one model (:func:`interchangeable_groups`) is scored with those
    instances matched by name over the whole run (:func:`~mocaplabel.eval.metrics.score`).
    """
    if scene.n_frames < 2:
        raise InputError("a scene needs at least two frames to evaluate (one to start from)")
    factories = dict(labelers)
    if BASELINE not in factories:
        factories = {BASELINE: LABELERS[BASELINE], **factories}
    runs: list[LabelerRun] = []
    for name, factory in factories.items():
        labeler = factory()
        desc = f"{name} @ {scene.rate:g} Hz"
        results, times = run_labeler(scene, labeler, progress=progress, desc=desc)
        metrics = score(
            scene,
            results,
            start=1,
            body_scale=labeler_body_scale(labeler, scene.n_markers),
            labels=labeler.labels,
            interchangeable=interchangeable_groups(labeler),
        )
        runs.append(LabelerRun(name, scene.rate, downsample, metrics, times))
        logger.info(
            "%s: accuracy %.2f%%, %.3f ms/frame (median) over %d frames",
            desc,
            100 * metrics.accuracy,
            runs[-1].time_median_ms,
            metrics.n_frames,
        )
    base = next(r for r in runs if r.labeler == BASELINE).time_median_ms
    runs = [
        LabelerRun(
            r.labeler,
            r.rate,
            r.downsample,
            r.metrics,
            r.times_ms,
            cost_ratio=r.time_median_ms / base if base > 0 else None,
        )
        for r in runs
    ]
    info = scene_info(scene)
    if scene_name is not None:
        info["name"] = scene_name
    return EvalReport(runs=tuple(runs), scene=info)


def evaluate_rates(
    make_scene: Callable[[int], Scene],
    downsample_factors: Sequence[int] = (1, 2, 4),
    labelers: Mapping[str, Callable[[], Labeler]] | None = None,
    *,
    progress: bool = True,
    scene_name: str | None = None,
) -> EvalReport:
    """Accuracy against frame rate (the paper's Fig. 6): :func:`evaluate` at each down-sampling.

    ``make_scene(k)`` builds the scene down-sampled by ``k`` (``k = 1``: the source rate).
    ``labelers`` defaults to every registered labeler; ``scene_name`` is recorded in the
    report's scene description.
    """
    if not downsample_factors:
        raise InputError("give at least one down-sampling factor")
    chosen = dict(LABELERS) if labelers is None else labelers
    reports = []
    first_info: dict[str, Any] = {}
    for k in downsample_factors:
        if int(k) != k or k < 1:
            raise InputError(f"down-sampling factors must be positive integers, got {k!r}")
        scene = make_scene(int(k))
        rep = evaluate(scene, chosen, progress=progress, downsample=int(k))
        first_info = first_info or rep.scene
        reports.append(rep)
    merged = EvalReport.merge(reports)
    info = dict(first_info)
    info["rates"] = list(merged.rates)
    if scene_name is not None:
        info["name"] = scene_name
    return EvalReport(runs=merged.runs, scene=info)


def performer_name(subject: str) -> str:
    """The performer a scene subject is an instance of: ``Ada_2`` → ``Ada``, ``Ada`` → ``Ada``.

    The inverse of :func:`~mocaplabel.core.model.instance_name` for instances ``k >= 1``
    (suffixes ``_2``, ``_3``, ...); other names are their own performer.
    """
    base, sep, suffix = subject.rpartition("_")
    if sep and base and suffix.isdigit() and not suffix.startswith("0"):
        k = int(suffix) - 1
        if k >= 1 and instance_name(base, k) == subject:
            return base
    return subject


#: Pairs whose distance varies less than this (standard deviation, mm) in both instances are
#: the rigid pairs :func:`models_from_truth` compares before pooling two instances.
RIGID_PAIR_SD_MM = 5.0
#: Instances are pooled when the median difference of their rigid pairs' mean distances is at
#: most this (mm): the same recording placed twice differs by < 0.5 mm, a mirrored copy
#: (left/right names swapped on an asymmetric marker placement) by 7-9 mm, as two people do.
POOL_TOLERANCE_MM = 2.0
#: Fewest rigid pairs two instances must share to be compared (else they are not pooled).
POOL_MIN_PAIRS = 3
#: At most this many evenly spaced frames per instance for that comparison.
POOL_SAMPLE_FRAMES = 300


def _alike_instances(
    scene: Scene, members: Sequence[str], columns: Mapping[str, Mapping[str, int]]
) -> list[list[str]]:
    """``members`` (instances of one performer, same markers) split into sets of one body.

    Greedy, in order: an instance joins the first set whose first instance's rigid-pair mean
    distances agree with its own (:data:`POOL_TOLERANCE_MM`), else starts a new set.
    """
    if len(members) < 2:
        return [list(members)]
    markers = sorted(columns[members[0]])
    step = max(1, -(-scene.n_frames // POOL_SAMPLE_FRAMES))
    stats = {}
    for s in members:
        mean, sd, _ = pair_distance_stats(scene.truth[::step, [columns[s][x] for x in markers]])
        stats[s] = (mean, sd)
    off = ~np.eye(len(markers), dtype=bool)
    sets: list[list[str]] = []
    for s in members:
        mean, sd = stats[s]
        for group in sets:
            ref_mean, ref_sd = stats[group[0]]
            rigid = off & (sd < RIGID_PAIR_SD_MM) & (ref_sd < RIGID_PAIR_SD_MM)
            rigid &= np.isfinite(mean) & np.isfinite(ref_mean)
            if rigid.sum() >= 2 * POOL_MIN_PAIRS:
                diff = float(np.median(np.abs(mean - ref_mean)[rigid]))
                if diff <= POOL_TOLERANCE_MM:
                    group.append(s)
                    break
                logger.info(
                    "%s is not pooled with %s: rigid pair distances differ by %.1f mm (median)",
                    s,
                    group[0],
                    diff,
                )
        else:
            sets.append([s])
    return sets


def models_from_truth(scene: Scene) -> list[SubjectModel]:
    """One subject model per performer of ``scene``, as one copy per scene subject, in order.

    Subjects that are instances of one performer (``Nick01``, ``Nick01_2``, ... see
    :func:`performer_name`; the same recording placed several times) share ONE model trained
    on the pooled ground truth of all of them (their ``(T, M, 3)`` mm trajectories concatenated
    along time by marker name, a NaN frame between instances so no velocity spans two of
    them), and get :meth:`~mocaplabel.core.model.SubjectModel.renamed` copies of it named
    after the scene's subjects, so the labeler's labels equal the scene's and instances are
    truly identical models (as QTM applies one AIM model ``--count N`` times): the same arrays,
    or, for an instance that lists its markers in another order (a mirrored copy), the same
    model :func:`reordered` to that order. Instances whose marker sets differ are not pooled:
    each gets its own model.

    The models see the same take they will label (a calibration take of the same motion):
    what a model start costs or gains against a labeled first frame, not cross-motion transfer.
    """
    columns: dict[str, dict[str, int]] = {}  # subject -> marker -> scene column, scene order
    for i, label in enumerate(scene.labels):
        subject, marker = split_label(label)
        columns.setdefault(subject, {})[marker] = i

    pools: dict[str, list[str]] = {}
    for s in columns:
        pools.setdefault(performer_name(s), []).append(s)
    groups: list[list[str]] = []
    for base, members in pools.items():
        if all(set(columns[m]) == set(columns[members[0]]) for m in members):
            groups.append(members)
        else:
            logger.warning(
                "subjects %s look like instances of %r but have different markers: one model each",
                ", ".join(members),
                base,
            )
            groups += [[m] for m in members]

    trained: dict[str, SubjectModel] = {}
    for members in groups:
        for alike in _alike_instances(scene, members, columns):
            markers = list(columns[alike[0]])
            blocks = []
            for k, s in enumerate(alike):
                if k:
                    blocks.append(np.full((1, len(markers), 3), np.nan))
                blocks.append(scene.truth[:, [columns[s][x] for x in markers]])
            pooled = np.concatenate(blocks, axis=0)
            base = performer_name(alike[0]) if len(alike) > 1 else alike[0]
            model = fit_subject_model(pooled, markers, base, scene.rate)
            if len(alike) > 1:
                logger.info(
                    "one model for %s, trained on %d pooled frames", ", ".join(alike), len(pooled)
                )
            for s in alike:
                trained[s] = model
    return [reordered(trained[s], list(columns[s])).renamed(s) for s in columns]
