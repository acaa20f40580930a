"""Scoring a labeler's per-frame results against a scene's ground truth (docs/design.md §5).

Definitions (frame ``t``, point ``p`` of that frame, marker ``m``):

- a *real observation* is a point whose true marker is ``m >= 0`` (not a ghost);
  it is *correctly labeled* iff the result's ``point_index[m] == p``;
- **labeling accuracy** = correct / real observations (the same number is kept as **recall**);
- **precision** = correct / labels given to points (``point_index >= 0``, ghosts included);
- **ghost false-label rate** = ghost points given a marker label / all ghost points;
- **recovery error** = distance between a marker flagged recovered while it was not emitted
  and its true position, in mm and relative to its rigid body's largest marker-pair distance
  (the paper's Fig. 8), together with the length of the occlusion gap the sample lies in.

A labeler started from subject models cannot know which of several identical people (one
model applied ``--count N`` times, as QTM does) is ``Ada`` and which ``Ada_2``: their names are
arbitrary but must stay consistent. Given such groups of *interchangeable* subjects,
:func:`score` first finds the ONE permutation of names within each group that fits the whole
run best (:func:`match_instances`) and then scores literally; a swap that changes mid-run is
still counted wrong.

Everything is kept per frame (and per recovered sample) so plots and JSON can be made.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import pdist

from mocaplabel.core.types import FLAG_RECOVERED, FloatArray, FrameResult, IntArray, Labeler
from mocaplabel.errors import InputError
from mocaplabel.io.recording import split_label
from mocaplabel.sim.scene import GHOST, Scene

logger = logging.getLogger("mocaplabel.eval")

#: A marker reported recovered this far (mm) from its true place while its own point was there
#: and free is counted in :attr:`Metrics.n_recovered_visible_far`.
RECOVERED_FAR_MM = 50.0
#: ``body_scale_source`` when the labeler gave its rigid bodies' largest pair distances.
SCALE_FROM_LABELER = "labeler rigid bodies"
#: ``body_scale_source`` when the subject's largest pair distance in the first frame was used.
SCALE_FROM_FIRST_FRAME = "subject, first frame"


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den else float("nan")


def _quantile(x: FloatArray, q: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.quantile(x, q)) if x.size else float("nan")


def _mean(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


@dataclass(frozen=True, eq=False)
class Metrics:
    """Scores of one labeler on one scene; totals are derived from the per-frame arrays.

    Per scored frame (``F`` frames, scene frame numbers in :attr:`frames`): ``frame_real``
    real observations, ``frame_correct`` correctly labeled ones, ``frame_labels`` labels given,
    ``frame_ghosts`` ghost points, ``frame_ghost_labeled`` ghosts given a label.
    Per recovered sample (``R``): frame, marker, error in mm and relative to ``body_scale``,
    and the length in frames of the occlusion gap it lies in.

    ``sample_correct`` and ``sample_visible`` ``(F, M)``, scene marker order: marker ``m`` was
    correctly labeled, and was emitted, at scored frame ``f``. ``n_recovered_visible``: samples
    reported recovered while the marker's own point was emitted and taken by no marker (it
    should have been labeled); ``n_recovered_visible_far``: those more than
    :data:`RECOVERED_FAR_MM` from the truth.

    ``instance_permutation`` maps each labeler subject that was scored as an interchangeable
    instance to the scene subject it was matched to over the whole run (``{"Ada": "Ada_2",
    "Ada_2": "Ada"}`` for a swap; identity entries when the names already fit); it is empty
    when the labels were compared literally.
    """

    frames: IntArray
    frame_real: IntArray
    frame_correct: IntArray
    frame_labels: IntArray
    frame_ghosts: IntArray
    frame_ghost_labeled: IntArray
    subjects: tuple[str, ...]
    subject_real: IntArray
    subject_correct: IntArray
    n_hidden: int
    recovery_frame: IntArray
    recovery_marker: IntArray
    recovery_error_mm: FloatArray
    recovery_error_rel: FloatArray
    recovery_gap: IntArray
    body_scale: FloatArray
    body_scale_source: str
    instance_permutation: Mapping[str, str] = field(default_factory=dict)
    sample_correct: npt.NDArray[np.bool_] | None = None
    sample_visible: npt.NDArray[np.bool_] | None = None
    n_recovered_visible: int = 0
    n_recovered_visible_far: int = 0

    @property
    def instances_matched(self) -> bool:
        """True when instances of one performer were matched by name over the run."""
        return bool(self.instance_permutation)

    @property
    def instances_swapped(self) -> dict[str, str]:
        """The non-identity part of :attr:`instance_permutation` (labeler → scene subject)."""
        return {a: b for a, b in self.instance_permutation.items() if a != b}

    # --- totals ----------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.frames.size)

    @property
    def n_real(self) -> int:
        return int(self.frame_real.sum())

    @property
    def n_correct(self) -> int:
        return int(self.frame_correct.sum())

    @property
    def n_labels(self) -> int:
        return int(self.frame_labels.sum())

    @property
    def n_ghosts(self) -> int:
        return int(self.frame_ghosts.sum())

    @property
    def n_ghost_labeled(self) -> int:
        return int(self.frame_ghost_labeled.sum())

    @property
    def n_recovered(self) -> int:
        return int(self.recovery_error_mm.size)

    @property
    def accuracy(self) -> float:
        """Correctly labeled real observations / all real observations."""
        return _ratio(self.n_correct, self.n_real)

    @property
    def recall(self) -> float:
        """Same as :attr:`accuracy`."""
        return self.accuracy

    @property
    def precision(self) -> float:
        """Correct labels / all labels given to points (NaN if no label was given)."""
        return _ratio(self.n_correct, self.n_labels)

    @property
    def ghost_false_label_rate(self) -> float:
        """Ghost points given a marker label / all ghost points (NaN if there were none)."""
        return _ratio(self.n_ghost_labeled, self.n_ghosts)

    @property
    def recovery_coverage(self) -> float:
        """Recovered hidden samples / all hidden samples (markers not emitted, truth known)."""
        return _ratio(self.n_recovered, self.n_hidden)

    @property
    def frame_accuracy(self) -> FloatArray:
        """Accuracy of each scored frame (NaN for a frame without real observations)."""
        real = self.frame_real.astype(np.float64)
        out = np.full(real.shape, np.nan)
        np.divide(self.frame_correct, real, out=out, where=real > 0)
        return out

    @property
    def subject_accuracy(self) -> dict[str, float]:
        return {
            s: _ratio(c, r)
            for s, c, r in zip(self.subjects, self.subject_correct, self.subject_real, strict=True)
        }

    # --- recovery --------------------------------------------------------------------------
    @property
    def recovery_median_mm(self) -> float:
        return _quantile(self.recovery_error_mm, 0.5)

    @property
    def recovery_mean_mm(self) -> float:
        return _mean(self.recovery_error_mm)

    @property
    def recovery_p90_mm(self) -> float:
        return _quantile(self.recovery_error_mm, 0.9)

    @property
    def recovery_median_rel(self) -> float:
        return _quantile(self.recovery_error_rel, 0.5)

    @property
    def recovery_mean_rel(self) -> float:
        return _mean(self.recovery_error_rel)

    @property
    def recovery_p90_rel(self) -> float:
        return _quantile(self.recovery_error_rel, 0.9)

    def recovery_vs_gap(self, max_bins: int = 20) -> dict[str, FloatArray]:
        """Relative recovery error binned by gap length (frames), for the paper's Fig. 8.

        Every distinct gap length is its own bin when there are at most ``max_bins`` of them;
        otherwise the bins are integer ranges with geometrically growing widths. Returns arrays
        ``gap_lo``, ``gap_hi`` (inclusive), ``n``, ``q25``, ``median``, ``q75`` (relative error)
        and ``q25_mm``, ``median_mm``, ``q75_mm`` (millimetres); bins without samples are left
        out.
        """
        keys = ("gap_lo", "gap_hi", "n", "q25", "median", "q75", "q25_mm", "median_mm", "q75_mm")
        ok = np.isfinite(self.recovery_error_rel)
        gap, rel, mm = (
            self.recovery_gap[ok],
            self.recovery_error_rel[ok],
            self.recovery_error_mm[ok],
        )
        if gap.size == 0:
            return {k: np.zeros(0) for k in keys}
        distinct = np.unique(gap)
        if distinct.size <= max_bins:
            lo = hi = distinct
        else:
            edges = np.unique(
                np.round(np.geomspace(distinct[0], distinct[-1] + 1, max_bins + 1)).astype(int)
            )
            edges[-1] = distinct[-1] + 1
            lo, hi = edges[:-1], edges[1:] - 1
        which = np.searchsorted(lo, gap, side="right") - 1
        rows = []
        for b in np.unique(which):  # loop over bins (at most max_bins), not samples
            sel = which == b
            r = rel[sel]
            rows.append(
                (
                    lo[b],
                    hi[b],
                    sel.sum(),
                    np.quantile(r, 0.25),
                    np.quantile(r, 0.5),
                    np.quantile(r, 0.75),
                    *np.quantile(mm[sel], (0.25, 0.5, 0.75)),
                )
            )
        table = np.array(rows, dtype=np.float64)
        return {k: table[:, i] for i, k in enumerate(keys)}


def gap_lengths(visible: npt.NDArray[np.bool_]) -> IntArray:
    """``(T, M)``: length in frames of the occlusion gap each hidden sample lies in (0 if seen).

    A gap is a maximal run of frames in which a marker was not emitted; runs touching the
    start or end of the scene count only their frames inside it.
    """
    hidden = ~np.asarray(visible, dtype=bool)
    n_frames, n_markers = hidden.shape
    padded = np.zeros((n_markers, n_frames + 2), dtype=np.int8)  # False borders split markers
    padded[:, 1:-1] = hidden.T
    step = np.diff(padded.ravel())
    starts = np.flatnonzero(step == 1) + 1
    ends = np.flatnonzero(step == -1) + 1
    lengths = ends - starts
    out = np.zeros(padded.size, dtype=np.intp)
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    out[np.repeat(starts, lengths) + offsets] = np.repeat(lengths, lengths)
    return out.reshape(n_markers, n_frames + 2)[:, 1:-1].T.copy()


def first_frame_body_scale(scene: Scene) -> FloatArray:
    """``(M,)``: largest marker-pair distance among each marker's subject in the first frame.

    Uses the true positions of frame 0 (hidden markers included); NaN for a subject with fewer
    than two known markers there.
    """
    first = scene.truth[0]
    who = scene.marker_subject
    scale_by_subject = np.full(len(scene.subjects), np.nan)
    for s in range(len(scene.subjects)):  # loop over subjects, not markers
        pts = first[(who == s) & np.isfinite(first).all(axis=1)]
        if len(pts) >= 2:
            scale_by_subject[s] = pdist(pts).max()
    return scale_by_subject[who]


def labeler_body_scale(labeler: Labeler, n_markers: int) -> FloatArray | None:
    """The labeler's optional ``body_scale`` (attribute or method, ``(M,)`` mm), if it has one."""
    attr: Any = getattr(labeler, "body_scale", None)
    if attr is None:
        return None
    value = attr() if callable(attr) else attr
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n_markers,):
        raise InputError(f"{labeler.name}: body_scale must have shape ({n_markers},)")
    return arr


def labeler_interchangeable(labeler: Labeler) -> list[list[str]] | None:
    """The labeler's optional ``interchangeable_subjects()`` (groups of subject names), if any."""
    attr: Any = getattr(labeler, "interchangeable_subjects", None)
    if attr is None:
        return None
    value = attr() if callable(attr) else attr
    if value is None:
        return None
    try:
        groups = [[str(name) for name in group] for group in value]
    except TypeError as exc:
        raise InputError(
            f"{labeler.name}: interchangeable_subjects must be groups of subject names"
        ) from exc
    return groups


def _instance_groups(
    scene: Scene, interchangeable: Sequence[Sequence[str]]
) -> list[tuple[list[str], list[dict[str, int]]]]:
    """Validated groups of two or more subjects, each with its markers' scene indices by name."""
    columns: dict[str, dict[str, int]] = {}
    for i, label in enumerate(scene.labels):
        subject, marker = split_label(label)
        columns.setdefault(subject, {})[marker] = i
    seen: set[str] = set()
    out = []
    for group in interchangeable:
        if isinstance(group, str):
            raise InputError(
                f"interchangeable groups must be lists of subject names, got {group!r}"
            )
        names = list(group)
        for name in names:
            if name not in columns:
                raise InputError(
                    f"interchangeable subject {name!r} is not in the scene "
                    f"(subjects: {', '.join(columns)})"
                )
            if name in seen:
                raise InputError(f"subject {name!r} is in more than one interchangeable group")
            seen.add(name)
        if len(names) < 2:
            continue
        markers = set(columns[names[0]])
        for name in names[1:]:
            if set(columns[name]) != markers:
                raise InputError(
                    f"interchangeable subjects {names[0]!r} and {name!r} have different markers"
                )
        out.append((names, [columns[name] for name in names]))
    return out


def match_instances(
    scene: Scene,
    point_index: IntArray,
    frames: IntArray,
    interchangeable: Sequence[Sequence[str]],
) -> tuple[IntArray, dict[str, str]]:
    """The best single renaming of interchangeable instances over the whole run.

    ``point_index`` ``(F, M)`` is the labeler's answer in scene marker order for scene frames
    ``frames``. Within each group, instance ``i`` of the labeler is matched to scene subject
    ``j`` by the Hungarian method, maximising the number of (frame, marker) samples where ``i``'s
    label for a marker took ``j``'s point of the same marker. Returns ``columns`` ``(M,)``: scene
    marker ``m`` is to be scored with the labeler's column ``columns[m]`` (scene order), and the
    permutation (labeler subject → scene subject) of every subject in a group of two or more.
    """
    n_markers = scene.n_markers
    columns: IntArray = np.arange(n_markers, dtype=np.intp)
    permutation: dict[str, str] = {}
    groups = _instance_groups(scene, interchangeable)
    if not groups:
        return columns, permutation
    labeled = point_index >= 0
    truth_of_pick = np.take_along_axis(
        scene.point_marker[frames], np.where(labeled, point_index, 0), axis=1
    )
    truth_of_pick = np.where(labeled, truth_of_pick, GHOST)
    for names, cols in groups:
        markers = sorted(cols[0])
        k = len(names)
        hits = np.zeros((k, k), dtype=np.int64)
        for i in range(k):  # loop over instance pairs (a handful), not samples
            picks = truth_of_pick[:, [cols[i][mk] for mk in markers]]  # (F, n_markers)
            for j in range(k):
                target = np.array([cols[j][mk] for mk in markers], dtype=np.intp)
                hits[i, j] = int((picks == target).sum())
        rows, assigned = linear_sum_assignment(hits, maximize=True)
        for i, j in zip(rows.tolist(), assigned.tolist(), strict=True):
            permutation[names[i]] = names[j]
            for mk in markers:
                columns[cols[j][mk]] = cols[i][mk]
        logger.debug("instances %s matched as %s (hits %s)", names, permutation, hits.tolist())
    return columns, permutation


def _check_points(scene: Scene, pidx: IntArray, frames: IntArray) -> None:
    n_points = scene.n_points[frames]
    if (pidx >= n_points[:, None]).any():
        f, m = np.argwhere(pidx >= n_points[:, None])[0]
        raise InputError(
            f"result for frame {frames[f]} gives marker {scene.labels[m]} point {pidx[f, m]}, "
            f"but the frame has {n_points[f]} points"
        )


def _recovered_while_free(
    scene: Scene, frames: IntArray, pidx: IntArray, flags: npt.NDArray[np.uint8], pos: FloatArray
) -> tuple[int, int]:
    """Samples flagged recovered while the marker's own point was emitted and free, and those
    of them more than :data:`RECOVERED_FAR_MM` from the truth."""
    n_frames, n_markers = pidx.shape
    if n_frames == 0:
        return 0, 0
    point_marker = scene.point_marker[frames]
    width = point_marker.shape[1]
    own = np.full((n_frames, n_markers), width, dtype=np.intp)  # width: no point emitted
    ff, pp = np.nonzero(point_marker >= 0)
    own[ff, point_marker[ff, pp]] = pp
    taken = np.zeros((n_frames, width + 1), dtype=bool)
    lf, lm = np.nonzero(pidx >= 0)
    taken[lf, pidx[lf, lm]] = True
    free = (own < width) & ~np.take_along_axis(taken, own, axis=1)
    rec = ((flags & FLAG_RECOVERED) != 0) & free & np.isfinite(pos).all(axis=2)
    err = np.linalg.norm(pos - scene.truth[frames], axis=2)
    with np.errstate(invalid="ignore"):
        far = rec & (err > RECOVERED_FAR_MM)
    return int(rec.sum()), int(far.sum())


def score(
    scene: Scene,
    results: Sequence[FrameResult],
    *,
    start: int = 1,
    body_scale: FloatArray | None = None,
    labels: Sequence[str] | None = None,
    interchangeable: Sequence[Sequence[str]] | None = None,
) -> Metrics:
    """Score ``results[i]``, the labeler's answer for frame ``start + i`` of ``scene``.

    ``body_scale`` ``(M,)`` is the largest pair distance of each marker's rigid body (mm); when
    ``None`` the subject's largest pair distance in the first frame is used instead (see
    :attr:`Metrics.body_scale_source`). ``labels`` is the labeler's marker order when it differs
    from ``scene.labels`` (it must name the same markers).

    ``interchangeable``: groups of subject names that are instances of one model (see
    :func:`labeler_interchangeable`); when given, the one renaming of instances within each
    group that fits the whole run best (:func:`match_instances`) is applied before scoring and
    recorded in :attr:`Metrics.instance_permutation`. ``None`` compares labels literally.
    """
    n_markers = scene.n_markers
    n_frames = len(results)
    if start < 0 or start + n_frames > scene.n_frames:
        raise InputError(
            f"{n_frames} results from frame {start} do not fit a scene of {scene.n_frames} frames"
        )
    order = np.arange(n_markers)
    if labels is not None and tuple(labels) != scene.labels:
        position = {x: i for i, x in enumerate(labels)}
        if len(position) != n_markers or set(position) != set(scene.labels):
            raise InputError("the labeler's labels are not the scene's markers")
        order = np.array([position[x] for x in scene.labels], dtype=np.intp)
    for r in results:
        if r.point_index.shape != (n_markers,):
            raise InputError(
                f"a result has {r.point_index.shape[0]} markers, scene has {n_markers}"
            )

    frames = np.arange(start, start + n_frames, dtype=np.intp)
    permutation: dict[str, str] = {}
    if interchangeable is not None:
        raw = (
            np.stack([r.point_index for r in results])[:, order]
            if n_frames
            else np.zeros((0, n_markers), dtype=np.intp)
        )
        _check_points(scene, raw, frames)
        columns, permutation = match_instances(scene, raw, frames, interchangeable)
        order = order[columns]
    if n_frames:
        pidx = np.stack([r.point_index for r in results])[:, order]  # (F, M)
        flags = np.stack([r.flags for r in results])[:, order]
        pos = np.stack([r.positions for r in results])[:, order]  # (F, M, 3)
    else:
        pidx = np.zeros((0, n_markers), dtype=np.intp)
        flags = np.zeros((0, n_markers), dtype=np.uint8)
        pos = np.zeros((0, n_markers, 3))
    _check_points(scene, pidx, frames)

    point_marker = scene.point_marker[frames]  # (F, Pmax), GHOST / PAD beyond real markers
    labeled = pidx >= 0
    truth_of_pick = np.take_along_axis(point_marker, np.where(labeled, pidx, 0), axis=1)
    correct = labeled & (truth_of_pick == np.arange(n_markers))  # point_index[m] == p of m
    ghost_labeled = labeled & (truth_of_pick == GHOST)
    # A ghost claimed by two markers counts once: count distinct (frame, point) pairs.
    width = point_marker.shape[1] + 1
    gf, gm = np.nonzero(ghost_labeled)
    ghost_keys = np.unique(gf * width + pidx[gf, gm])
    frame_ghost_labeled = np.bincount(ghost_keys // width, minlength=n_frames)

    visible = scene.visible
    vis = visible[frames]  # (F, M)
    who = scene.marker_subject
    n_subjects = len(scene.subjects)

    # Recovery: flagged recovered while not emitted, true position known.
    truth = scene.truth[frames]
    known = np.isfinite(truth).all(axis=2)
    hidden = ~vis & known
    rec = ((flags & FLAG_RECOVERED) != 0) & hidden & np.isfinite(pos).all(axis=2)
    rf, rm = np.nonzero(rec)
    err = np.linalg.norm(pos[rf, rm] - truth[rf, rm], axis=1) if rf.size else np.zeros(0)
    if body_scale is None:
        scale = first_frame_body_scale(scene)
        source = SCALE_FROM_FIRST_FRAME
    else:
        scale = np.asarray(body_scale, dtype=np.float64)[order]
        if scale.shape != (n_markers,):
            raise InputError(f"body_scale must have shape ({n_markers},), got {scale.shape}")
        source = SCALE_FROM_LABELER
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(scale[rm] > 0, err / scale[rm], np.nan)
    gaps = gap_lengths(visible)[frames][rf, rm] if rf.size else np.zeros(0, dtype=np.intp)
    rec_vis, rec_far = _recovered_while_free(scene, frames, pidx, flags, pos)

    metrics = Metrics(
        frames=frames,
        frame_real=vis.sum(axis=1).astype(np.intp),
        frame_correct=correct.sum(axis=1).astype(np.intp),
        frame_labels=labeled.sum(axis=1).astype(np.intp),
        frame_ghosts=(point_marker == GHOST).sum(axis=1).astype(np.intp),
        frame_ghost_labeled=frame_ghost_labeled.astype(np.intp),
        subjects=scene.subjects,
        subject_real=np.bincount(who, weights=vis.sum(axis=0), minlength=n_subjects).astype(
            np.intp
        ),
        subject_correct=np.bincount(who, weights=correct.sum(axis=0), minlength=n_subjects).astype(
            np.intp
        ),
        n_hidden=int(hidden.sum()),
        recovery_frame=frames[rf],
        recovery_marker=rm.astype(np.intp),
        recovery_error_mm=err,
        recovery_error_rel=rel,
        recovery_gap=gaps.astype(np.intp),
        body_scale=scale,
        body_scale_source=source,
        instance_permutation=permutation,
        sample_correct=correct,
        sample_visible=vis,
        n_recovered_visible=rec_vis,
        n_recovered_visible_far=rec_far,
    )
    logger.debug(
        "scored %d frames: accuracy %.4f, %d recovered samples",
        n_frames,
        metrics.accuracy,
        metrics.n_recovered,
    )
    return metrics
