"""Offline jobs the ``mocaplabel`` command runs: label a recording file, train structure models.

These sit at the command-line level (they read and write files and may show a progress bar);
the labeling itself is :mod:`mocaplabel.core`. Every function raises only mocaplabel's errors:
:class:`~mocaplabel.errors.FileFormatError` naming a damaged or missing file, or
:class:`~mocaplabel.errors.InputError` when the files given do not fit together.

>>> from mocaplabel.core.registry import make_labeler
>>> summary = label_file("take.c3d", "take-first.c3d", "take-labeled.c3d",
...                      labeler=make_labeler("online"))          # doctest: +SKIP
>>> print(format_label_summary(summary))                           # doctest: +SKIP
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from mocaplabel.core.model import ModelParams, SubjectModel, fit_subject_model
from mocaplabel.core.online import OnlineLabeler, OnlineParams
from mocaplabel.core.registry import make_labeler
from mocaplabel.core.structure import ClusterParams, pair_distance_stats, train_bodies
from mocaplabel.core.types import FLAG_MEASURED, FLAG_RECOVERED, Labeler
from mocaplabel.errors import ConfigError, FileFormatError, InputError
from mocaplabel.io import Recording, check_output, read, write_c3d, write_trc
from mocaplabel.io.recording import UNLABELED_PREFIX, split_label

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
PathLike = str | os.PathLike[str]

log = logging.getLogger("mocaplabel.jobs")

#: Default tolerance (mm) for matching the labeled first frame to the input's first frame.
MATCH_TOL_MM = 5.0
#: Unlabeled points within this distance (mm) of a ``*k`` track's last position continue it.
TRACK_GATE_MM = 50.0
#: Residual of a measured sample whose input gives none (a TRC, or a C3D with no residuals at
#: all): C3D's convention is > 0 measured, 0 recovered, -1 missing.
MEASURED_RESIDUAL = 1.0
#: Default training window of ``mocaplabel train``: the first 50 frames, as in the paper.
TRAIN_FRAMES = 50
#: Labelers that take ``OnlineParams`` (``--train-frames``), with their recovery method.
ONLINE_RECOVERY = {"online": "rigid", "online-displacement": "displacement"}


# ================================================================ labeling ==================
@dataclass(frozen=True)
class LabelSummary:
    """What :func:`label_file` did: counts over every frame and labeled marker of the output."""

    input_path: str
    output_path: str
    labeler: str
    rate: float
    frames: int
    markers: int
    #: labeled markers with a position in the first-frame file / matched to an input point
    first_frame_labeled: int
    first_frame_matched: int
    measured: int
    recovered: int
    missing: int
    unlabeled: int
    #: number of ``*k`` channels written (most unlabeled points in one frame)
    unlabeled_channels: int
    label_seconds: float
    wall_seconds: float

    @property
    def samples(self) -> int:
        return self.frames * self.markers

    @property
    def measured_fraction(self) -> float:
        return self.measured / self.samples if self.samples else 0.0

    @property
    def unlabeled_per_frame(self) -> float:
        return self.unlabeled / self.frames if self.frames else 0.0

    @property
    def label_fps(self) -> float:
        """Frames per second of labeling alone (the labeler's ``label`` calls)."""
        return (self.frames - 1) / self.label_seconds if self.label_seconds > 0 else float("inf")

    @property
    def wall_fps(self) -> float:
        """Frames per second of the whole job (reading, labeling, writing)."""
        return self.frames / self.wall_seconds if self.wall_seconds > 0 else float("inf")


def make_job_labeler(name: str | None = None, *, train_frames: int | None = None) -> Labeler:
    """The labeler for a job: a registered name (default ``online``), with ``train_frames``
    for the online labelers (``OnlineParams(train_frames=...)``)."""
    name = name or "online"
    if train_frames is None:
        return make_labeler(name)
    if name not in ONLINE_RECOVERY:
        raise ConfigError(
            f"--train-frames applies only to the online labelers "
            f"({', '.join(ONLINE_RECOVERY)}), not {name!r}"
        )
    params = OnlineParams(train_frames=train_frames, recovery=ONLINE_RECOVERY[name])
    return OnlineLabeler(params, name=name)


def frame_points(recording: Recording) -> list[FloatArray]:
    """Each frame's unlabeled point cloud: the channels with a finite position and residual >= 0
    (channel identity is ignored)."""
    present = _present(recording)
    return [recording.positions[t, present[t]] for t in range(recording.n_frames)]


def _present(recording: Recording) -> npt.NDArray[np.bool_]:
    return np.isfinite(recording.positions).all(axis=2) & (recording.residuals >= 0)


@dataclass(frozen=True, eq=False)
class _Input:
    """The recording being labeled: its path, each frame's points and their residuals as the
    output writes them (:func:`_kept_residuals`)."""

    path: PathLike
    recording: Recording
    clouds: list[FloatArray]
    residuals: list[FloatArray]

    @property
    def take(self) -> PathLike | None:
        """The C3D file whose rest the output keeps (``None`` for other formats)."""
        return self.path if Path(self.path).suffix.lower() == ".c3d" else None


def _read_input(path: PathLike) -> _Input:
    rec = read(path)
    if rec.n_frames == 0:
        raise InputError(f"{path}: the recording has no frames")
    present = _present(rec)
    real = _kept_residuals(rec.residuals)
    return _Input(
        path,
        rec,
        [rec.positions[t, present[t]] for t in range(rec.n_frames)],
        [real[t, present[t]] for t in range(rec.n_frames)],
    )


def _kept_residuals(residuals: FloatArray) -> FloatArray:
    """The residuals written for the input's points: their own. A take whose writer stores
    residuals (some > 0) says with 0 that a point was filled in (recovered), which the output
    keeps; a take whose writer stores 0 (or nothing) for every point has its points written
    measured, with :data:`MEASURED_RESIDUAL`."""
    if (residuals > 0).any():
        return residuals
    return np.where(residuals >= 0, MEASURED_RESIDUAL, residuals)


def match_first_frame(
    labeled: FloatArray, points: FloatArray, tol_mm: float = MATCH_TOL_MM
) -> IntArray:
    """For each labeled marker ``(M, 3)`` (NaN = absent), the index of its point in ``points``
    ``(P, 3)`` or ``-1``: a one-to-one assignment minimising total distance (Hungarian), keeping
    only pairs within ``tol_mm``."""
    out = np.full(labeled.shape[0], -1, dtype=np.intp)
    rows = np.flatnonzero(np.isfinite(labeled).all(axis=1))
    if rows.size == 0 or points.shape[0] == 0:
        return out
    dist = np.linalg.norm(labeled[rows, None, :] - points[None, :, :], axis=2)
    r, c = linear_sum_assignment(dist)
    ok = dist[r, c] <= tol_mm
    out[rows[r[ok]]] = c[ok]
    return out


class _UnlabeledTracks:
    """``*k`` channels for unlabeled points with stable ids: a point within ``gate_mm`` of a
    channel's position in the previous frame continues it (one-to-one, Hungarian on distance);
    other points take the lowest free channel. Needs as many channels as the most unlabeled
    points in one frame."""

    def __init__(self, n_frames: int, gate_mm: float = TRACK_GATE_MM) -> None:
        self.gate = gate_mm
        self.positions = np.full((n_frames, 0, 3), np.nan)
        self.residuals = np.full((n_frames, 0), -1.0)
        self._prev = np.zeros((0, 3))

    def push(self, t: int, pts: FloatArray, residuals: FloatArray) -> None:
        """Frame ``t``'s unlabeled points ``(K, 3)`` and their residuals ``(K,)``."""
        k = pts.shape[0]
        if k > self.positions.shape[1]:
            grow = np.full((self.positions.shape[0], k - self.positions.shape[1], 3), np.nan)
            self.positions = np.concatenate([self.positions, grow], axis=1)
            more = np.full((self.residuals.shape[0], grow.shape[1]), -1.0)
            self.residuals = np.concatenate([self.residuals, more], axis=1)
            self._prev = np.concatenate([self._prev, np.full((grow.shape[1], 3), np.nan)])
        channel = np.full(k, -1, dtype=np.intp)
        live = np.flatnonzero(np.isfinite(self._prev).all(axis=1))
        if k and live.size:
            dist = np.linalg.norm(pts[:, None, :] - self._prev[None, live, :], axis=2)
            cost = np.where(dist <= self.gate, dist, 1.0e9)
            r, c = linear_sum_assignment(cost)
            ok = cost[r, c] < 1.0e9
            channel[r[ok]] = live[c[ok]]
        used = np.zeros(self.positions.shape[1], dtype=bool)
        used[channel[channel >= 0]] = True
        new = np.flatnonzero(channel < 0)
        channel[new] = np.flatnonzero(~used)[: new.size]
        self._prev = np.full_like(self._prev, np.nan)
        self._prev[channel] = pts
        self.positions[t, channel] = pts
        self.residuals[t, channel] = residuals


def label_file(
    input_path: PathLike,
    first_frame_path: PathLike,
    output_path: PathLike,
    *,
    labeler: Labeler,
    match_tol_mm: float = MATCH_TOL_MM,
    progress: bool = False,
) -> LabelSummary:
    """Label ``input_path`` (an unlabeled point cloud per frame) starting from the labeled first
    frame in ``first_frame_path``, and write ``output_path`` (C3D or TRC, by its suffix; checked
    before any work: :func:`mocaplabel.io.check_output`).

    The first-frame file's ``Subject:Marker`` channels (its first frame only) are matched to the
    input's first-frame points by position within ``match_tol_mm``; unmatched markers start
    absent. Fewer than half matched means the files do not belong together (:class:`InputError`).
    The output has one channel per labeled marker (residual ``> 0`` measured, ``0`` recovered,
    ``-1`` missing) then ``*0..*K-1`` for the points left unlabeled, with stable track ids.
    ``progress`` shows a tqdm bar on stderr when it is a terminal.
    """
    wall0 = time.perf_counter()
    if not match_tol_mm > 0:
        raise ConfigError(
            f"the match tolerance must be a positive number of mm, got {match_tol_mm}"
        )
    check_output(output_path, inputs=(input_path, first_frame_path))
    source = _read_input(input_path)
    rec = source.recording
    first_rec = read(first_frame_path)
    labeled = first_rec.labeled
    if not labeled.any() or first_rec.n_frames == 0:
        raise InputError(
            f"{first_frame_path}: no labeled (Subject:Marker) channels in its first frame"
        )
    if abs(first_rec.rate - rec.rate) > 1e-6 * rec.rate:
        log.warning(
            "%s is %g Hz but %s is %g Hz; labeling at the input's rate",
            first_frame_path, first_rec.rate, input_path, rec.rate,
        )  # fmt: skip
    labels = tuple(x for x, keep in zip(first_rec.labels, labeled, strict=True) if keep)
    first_labeled = first_rec.positions[0, labeled]
    first_labeled[~(first_rec.residuals[0, labeled] >= 0)] = np.nan
    clouds = source.clouds
    match = match_first_frame(first_labeled, clouds[0], match_tol_mm)
    n_labeled = int(np.isfinite(first_labeled).all(axis=1).sum())
    n_matched = int((match >= 0).sum())
    if n_labeled == 0 or 2 * n_matched < n_labeled:
        raise InputError(
            f"{first_frame_path} and {input_path} do not belong together: only {n_matched} of "
            f"the {n_labeled} labeled first-frame markers are within {match_tol_mm:g} mm of one "
            f"of the {clouds[0].shape[0]} points of the input's first frame"
        )
    first = np.full((len(labels), 3), np.nan)
    first[match >= 0] = clouds[0][match[match >= 0]]
    log.info("first frame: %d of %d labeled markers matched", n_matched, n_labeled)

    labeler.start(labels, first, rec.rate)
    if tuple(labeler.labels) != labels:
        raise InputError(f"labeler {labeler.name!r} changed the label order")  # pragma: no cover
    return _label_frames(
        labeler,
        source,
        output_path,
        first=(first, match),
        first_frame_labeled=n_labeled,
        progress=progress,
        wall0=wall0,
    )


def label_file_models(
    input_path: PathLike,
    model_paths: Sequence[PathLike],
    output_path: PathLike,
    *,
    count: int = 1,
    params: OnlineParams | None = None,
    progress: bool = False,
) -> tuple[LabelSummary, ConsistencyReport]:
    """Label ``input_path`` from subject model files alone (no labeled frame) into ``output_path``.

    Each model is used ``count`` times (subjects ``Name``, ``Name_2``, ...). The output has the
    same channels and residual convention as :func:`label_file`. Also returns a
    :class:`ConsistencyReport` of the labeled result against the models.
    """
    from mocaplabel.io.model import read_model

    wall0 = time.perf_counter()
    if count < 1:
        raise ConfigError(f"--count must be at least 1, got {count}")
    if not model_paths:
        raise ConfigError("at least one --model file is needed")
    check_output(output_path, inputs=(input_path, *model_paths))
    models = [inst for path in model_paths for inst in read_model(path).instances(count)]
    names = [m.name for m in models]
    if len(set(names)) != len(names):
        raise ConfigError(
            f"two models have the same subject name ({', '.join(names)}): rename one (train --name)"
        )
    source = _read_input(input_path)
    labeler = OnlineLabeler(params)
    labeler.start_models(models, source.recording.rate)
    summary = _label_frames(
        labeler, source, output_path, first=None,
        first_frame_labeled=0, progress=progress, wall0=wall0,
    )  # fmt: skip
    out = read(output_path)
    return summary, check_consistency(models, out)


@dataclass(frozen=True)
class ConsistencyReport:
    """Self-consistency of a labeled result against its subject models.

    ``duplicate_labels``: frames where one label sits on two points (must be 0).
    ``pairs_checked``: rigid-body marker pairs measured together, summed over frames;
    ``pairs_out_of_range``: those whose distance lies outside the model's training range
    widened by ``margin_mm``. ``labeled_share``: labeled points / all input points.
    """

    frames: int
    duplicate_labels: int
    pairs_checked: int
    pairs_out_of_range: int
    margin_mm: float
    labeled_points: int
    input_points: int

    @property
    def labeled_share(self) -> float:
        return self.labeled_points / self.input_points if self.input_points else 0.0

    @property
    def out_of_range_share(self) -> float:
        return self.pairs_out_of_range / self.pairs_checked if self.pairs_checked else 0.0


def check_consistency(
    models: Sequence[SubjectModel], labeled: Recording, *, margin_mm: float = 10.0
) -> ConsistencyReport:
    """Check a labeled recording (as :func:`label_file_models` writes it) against ``models``."""
    index = {label: i for i, label in enumerate(labeled.labels)}
    measured = labeled.residuals > 0
    checked = out_of_range = 0
    for model in models:
        cols = np.array([index.get(label, -1) for label in model.labels])
        for body in model.bodies:
            b = np.array(body)
            for x in range(len(b)):
                for y in range(x + 1, len(b)):
                    i, j = b[x], b[y]
                    if cols[i] < 0 or cols[j] < 0:
                        continue
                    both = measured[:, cols[i]] & measured[:, cols[j]]
                    d = np.linalg.norm(
                        labeled.positions[both, cols[i]] - labeled.positions[both, cols[j]], axis=1
                    )
                    lo = model.dist_min[i, j] - margin_mm
                    hi = model.dist_max[i, j] + margin_mm
                    checked += int(both.sum())
                    out_of_range += int(np.count_nonzero((d < lo) | (d > hi)))
    # one label per point: two labeled channels of a frame at the same position
    lab_cols = np.array([i for i, name in enumerate(labeled.labels) if ":" in name])
    dup = 0
    for t in range(labeled.n_frames):
        p = labeled.positions[t, lab_cols][measured[t, lab_cols]]
        if p.shape[0] > 1 and np.unique(p, axis=0).shape[0] < p.shape[0]:
            dup += 1
    all_pts = int(np.count_nonzero(measured))
    return ConsistencyReport(
        frames=labeled.n_frames,
        duplicate_labels=dup,
        pairs_checked=checked,
        pairs_out_of_range=out_of_range,
        margin_mm=margin_mm,
        labeled_points=int(np.count_nonzero(measured[:, lab_cols])) if lab_cols.size else 0,
        input_points=all_pts,
    )


def nothing_labeled(
    input_path: PathLike, model_paths: Sequence[PathLike], report: ConsistencyReport
) -> str:
    """Why a labeling from models that labeled no point is an error, naming the mismatch: each
    model's marker set beside the input's channel names (when it has named channels)."""
    from mocaplabel.io.model import read_model

    rec = read(input_path)
    names = {m for m, keep in zip(rec.marker_names, rec.labeled, strict=True) if keep}
    parts = []
    for path in model_paths:
        model = read_model(path)
        markers = [split_label(x)[1] for x in model.labels]
        line = f"model {model.name!r} ({Path(path).name}) has {len(markers)} markers"
        if names:
            absent = [m for m in markers if m not in names]
            line += f", {len(markers) - len(absent)} of them among the input's {len(names)} "
            line += "channel names" + (f" (not: {_few(absent)})" if absent else "")
        parts.append(line)
    return (
        f"the models labeled nothing: 0 of the {report.input_points} points of {input_path}; "
        "its markers do not fit their marker sets (" + "; ".join(parts) + "). Train a model "
        "on a take with this take's marker set (mocaplabel train LABELED -o MODEL.json)"
    )


def _few(names: Sequence[str], limit: int = 8) -> str:
    more = f", ... {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def format_consistency(r: ConsistencyReport) -> str:
    """The self-consistency lines ``mocaplabel label --model`` prints."""
    return (
        f"labeled points: {r.labeled_points} of {r.input_points} ({100 * r.labeled_share:.1f} %)\n"
        f"labels used twice in a frame: {r.duplicate_labels} of {r.frames} frames\n"
        f"rigid-body distances outside the model's range (+/- {r.margin_mm:g} mm): "
        f"{r.pairs_out_of_range} of {r.pairs_checked} ({100 * r.out_of_range_share:.2f} %)"
    )


def _label_frames(
    labeler: Labeler,
    source: _Input,
    output_path: PathLike,
    *,
    first: tuple[FloatArray, IntArray] | None,
    first_frame_labeled: int,
    progress: bool,
    wall0: float,
) -> LabelSummary:
    """Run ``labeler`` over the frames (from frame 1 when ``first`` gives frame 0), write C3D
    keeping the input's first frame number, residuals and, for a C3D input, the rest of it."""
    clouds, point_res = source.clouds, source.residuals
    rate = source.recording.rate
    out_labels = tuple(labeler.labels)
    m, n_frames = len(out_labels), len(clouds)
    pos = np.full((n_frames, m, 3), np.nan)
    res = np.full((n_frames, m), -1.0)
    tracks = _UnlabeledTracks(n_frames)
    n_unlabeled = 0
    n_matched = 0
    if first is not None:
        first_pos, match = first
        pos[0] = first_pos
        res[0, match >= 0] = point_res[0][match[match >= 0]]
        taken0 = np.zeros(clouds[0].shape[0], dtype=bool)
        taken0[match[match >= 0]] = True
        tracks.push(0, clouds[0][~taken0], point_res[0][~taken0])
        n_unlabeled = int((~taken0).sum())
        n_matched = int((match >= 0).sum())

    from tqdm import tqdm

    label_seconds = 0.0
    start = 1 if first is not None else 0
    with tqdm(
        total=n_frames - start,
        desc=f"labeling ({labeler.name})",
        unit="frame",
        disable=None if progress else True,  # None: off when stderr is not a terminal
        leave=False,
    ) as bar:
        for t in range(start, n_frames):
            pts = clouds[t]
            t0 = time.perf_counter()
            result = labeler.label(pts)
            label_seconds += time.perf_counter() - t0
            finite = np.isfinite(result.positions).all(axis=1)
            measured = ((result.flags & FLAG_MEASURED) != 0) & finite
            recovered = ((result.flags & FLAG_RECOVERED) != 0) & finite & ~measured
            pos[t, measured | recovered] = result.positions[measured | recovered]
            taken = measured & (result.point_index >= 0)
            res[t, taken] = point_res[t][result.point_index[taken]]
            res[t, measured & ~taken] = MEASURED_RESIDUAL  # a measured marker names its point
            res[t, recovered] = 0.0
            loose = pts[result.unlabeled]
            tracks.push(t, loose, point_res[t][result.unlabeled])
            n_unlabeled += int(loose.shape[0])
            bar.update()

    k = tracks.positions.shape[1]
    extra = tuple(f"{UNLABELED_PREFIX}{i}" for i in range(k))
    out = Recording(
        labels=out_labels + extra,
        positions=np.concatenate([pos, tracks.positions], axis=1),
        rate=rate,
        residuals=np.concatenate([res, tracks.residuals], axis=1),
        source=str(output_path),
        first_frame=source.recording.first_frame,
    )
    if Path(output_path).suffix.lower() == ".trc":
        write_trc(output_path, out)  # no residuals, analog or parameters in a TRC
    else:
        write_c3d(output_path, out, take=source.take)
    return LabelSummary(
        input_path=str(source.path),
        output_path=str(output_path),
        labeler=labeler.name,
        rate=rate,
        frames=n_frames,
        markers=m,
        first_frame_labeled=first_frame_labeled,
        first_frame_matched=n_matched,
        measured=int((res > 0).sum()),
        recovered=int((res == 0).sum()),
        missing=int((res < 0).sum()),
        unlabeled=n_unlabeled,
        unlabeled_channels=k,
        label_seconds=label_seconds,
        wall_seconds=time.perf_counter() - wall0,
    )


def format_label_summary(s: LabelSummary) -> str:
    """The summary ``mocaplabel label`` prints."""
    n = max(s.samples, 1)
    first = (  # none in model mode: no labeled frame was given
        [f"  first frame:  {s.first_frame_matched} of {s.first_frame_labeled} labeled markers "
         "matched"] if s.first_frame_labeled else []
    )  # fmt: skip
    return "\n".join(
        [
            f"labeled {s.input_path} -> {s.output_path} with {s.labeler!r}",
            *first,
            f"  frames:       {s.frames} at {s.rate:g} Hz",
            f"  markers:      {s.markers}",
            f"  measured:     {s.measured} samples ({100.0 * s.measured_fraction:.1f} %)",
            f"  recovered:    {s.recovered} samples ({100.0 * s.recovered / n:.1f} %)",
            f"  missing:      {s.missing} samples ({100.0 * s.missing / n:.1f} %)",
            f"  unlabeled:    {s.unlabeled} points ({s.unlabeled_per_frame:.2f} per frame, "
            f"{s.unlabeled_channels} * channels)",
            f"  speed:        {s.label_fps:.0f} frames/s labeling, {s.wall_fps:.0f} frames/s "
            f"wall ({s.label_seconds:.2f} s labeling, {s.wall_seconds:.2f} s total)",
        ]
    )


# ================================================================ training ==================
@dataclass(frozen=True)
class BodySummary:
    """One rigid body: its markers (indices into the subject's markers and names)."""

    index: tuple[int, ...]
    markers: tuple[str, ...]
    #: largest standard deviation ``A`` of a pair distance inside the body (mm)
    max_sd_mm: float
    #: largest mean pair distance ``D`` inside the body (mm)
    max_distance_mm: float


@dataclass(frozen=True, eq=False)
class SubjectStructure:
    """One subject's structure: ``mean`` ``D`` (Eq. 1) and ``sd`` ``A`` (Eq. 2) over its
    ``markers``, the rigid bodies found, and the markers left out (seen too rarely)."""

    name: str
    markers: tuple[str, ...]
    mean: FloatArray
    sd: FloatArray
    bodies: tuple[BodySummary, ...]
    untracked: tuple[str, ...]


@dataclass(frozen=True)
class TrainSummary:
    """What :func:`train_structure` found, per subject."""

    source: str
    rate: float
    start: int
    stop: int
    params: ClusterParams
    subjects: tuple[SubjectStructure, ...]

    @property
    def frames(self) -> int:
        return self.stop - self.start

    def subject(self, name: str) -> SubjectStructure:
        for s in self.subjects:
            if s.name == name:
                return s
        raise InputError(
            f"no subject {name!r} in {self.source}; subjects: "
            + ", ".join(repr(s.name) for s in self.subjects)
        )


def _labeled_subjects(path: PathLike, subject: str | None) -> tuple[Recording, tuple[str, ...]]:
    """The labeled channels of ``path`` and its subject names (only ``subject`` if given)."""
    rec = read(path)
    labeled = np.flatnonzero(rec.labeled)
    if labeled.size == 0:
        raise InputError(f"{path}: no labeled (Subject:Marker) channels to train from")
    rec = rec.select(labeled)
    names = tuple(rec.subject_names())
    if subject is not None:
        if subject not in names:
            raise InputError(
                f"{path}: no subject {subject!r}; subjects: " + ", ".join(repr(n) for n in names)
            )
        names = (subject,)
    return rec, names


def train_structure(
    path: PathLike,
    *,
    subject: str | None = None,
    frames: tuple[int | None, int | None] | None = None,
    params: ClusterParams | None = None,
) -> TrainSummary:
    """Pair statistics and rigid bodies of each subject of a labeled recording.

    Only labeled (``Subject:Marker``) channels count; ``subject`` keeps one subject prefix.
    ``frames`` is a ``(start, stop)`` range like a slice (``None`` = open end); the default is
    the first :data:`TRAIN_FRAMES` frames, the paper's training window. Clustering as the online
    labeler trains (:func:`mocaplabel.core.structure.train_bodies`), with ``params``.
    """
    params = params or ClusterParams()
    rec, names = _labeled_subjects(path, subject)
    if subject is not None:
        rec = rec.subject(subject)
    start, stop = frames if frames is not None else (0, TRAIN_FRAMES)
    start = 0 if start is None else start
    stop = rec.n_frames if stop is None else min(stop, rec.n_frames)
    if start < 0 or start >= rec.n_frames or stop <= start:
        raise InputError(
            f"{path}: frame range {start}:{stop} is empty or outside the recording's "
            f"{rec.n_frames} frames"
        )
    if stop - start < 3:
        raise InputError(f"{path}: frame range {start}:{stop} is too short (at least 3 frames)")
    window = rec.positions[start:stop].copy()
    window[~(rec.residuals[start:stop] >= 0)] = np.nan
    subject_of = np.array([names.index(s) for s in rec.subjects], dtype=np.intp)
    bodies, untracked = train_bodies(
        window, subject_of, params, min_frames=max(3, (stop - start) // 5)
    )
    markers = rec.marker_names
    out = []
    for k, name in enumerate(names):
        idx = np.flatnonzero(subject_of == k)
        local = {int(g): i for i, g in enumerate(idx)}
        mean, sd, _ = pair_distance_stats(window[:, idx])
        summaries = []
        for body in bodies:
            if int(body[0]) not in local:
                continue
            li = np.array([local[int(g)] for g in body], dtype=np.intp)
            iu, ju = np.triu_indices(li.size, 1)
            sub_sd, sub_mean = sd[li[iu], li[ju]], mean[li[iu], li[ju]]
            summaries.append(
                BodySummary(
                    index=tuple(int(i) for i in li),
                    markers=tuple(markers[int(g)] for g in body),
                    max_sd_mm=_nanmax(sub_sd),
                    max_distance_mm=_nanmax(sub_mean),
                )
            )
        out.append(
            SubjectStructure(
                name=name,
                markers=tuple(markers[int(g)] for g in idx),
                mean=mean,
                sd=sd,
                bodies=tuple(summaries),
                untracked=tuple(markers[int(g)] for g in untracked if int(g) in local),
            )
        )
    return TrainSummary(
        source=str(path),
        rate=rec.rate,
        start=start,
        stop=stop,
        params=params,
        subjects=tuple(out),
    )


def _nanmax(values: FloatArray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else float("nan")


def format_train_summary(summary: TrainSummary) -> str:
    """Per subject, each rigid body's markers with its max internal deviation and largest pair
    distance, then the untracked markers (what ``mocaplabel train --show`` prints)."""
    p = summary.params
    lines = [
        f"{summary.source}: frames {summary.start}:{summary.stop} ({summary.frames} frames at "
        f"{summary.rate:g} Hz); rigid below {p.rigid_sd_mm:g} mm, bodies of "
        f"{p.min_size}-{p.max_size} markers"
    ]
    for s in summary.subjects:
        lines.append(
            f"subject {s.name or '(no prefix)'}: {len(s.markers)} markers, "
            f"{len(s.bodies)} rigid bodies"
        )
        for b, body in enumerate(s.bodies):
            lines.append(
                f"  body {b:2d}: max deviation {body.max_sd_mm:5.1f} mm, largest distance "
                f"{body.max_distance_mm:6.1f} mm: {' '.join(body.markers)}"
            )
        lines.append(f"  untracked: {' '.join(s.untracked) if s.untracked else '(none)'}")
    return "\n".join(lines)


def body_order(structure: SubjectStructure) -> list[int]:
    """Marker indices ordered by body (each marker once, in its first body), untracked last."""
    order: dict[int, None] = {}
    for body in structure.bodies:
        order.update(dict.fromkeys(body.index))
    order.update(dict.fromkeys(range(len(structure.markers))))
    return list(order)


def plot_deviation_matrix(
    summary: TrainSummary,
    subject: str | None,
    path: PathLike,
    *,
    threshold_mm: float | None = None,
) -> Path:
    """Write the paper's Fig. 3 as a PNG: the subject's deviation matrix ``A`` with markers
    ordered by body, brighter = smaller deviation, black at or above ``threshold_mm`` (default
    four times the rigidity threshold) and where unknown; each body outlined in its own colour
    (dashed where it borrows a marker first placed in another body). ``subject`` may be None
    when the summary has one subject."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    if subject is None:
        if len(summary.subjects) != 1:
            raise InputError(
                "choose a subject to plot: " + ", ".join(repr(s.name) for s in summary.subjects)
            )
        structure = summary.subjects[0]
    else:
        structure = summary.subject(subject)
    thr = threshold_mm if threshold_mm is not None else 4.0 * summary.params.rigid_sd_mm
    if not thr > 0:
        raise InputError(f"threshold_mm must be positive, got {threshold_mm}")
    order = body_order(structure)
    pos_of = {m: i for i, m in enumerate(order)}
    a = structure.sd[np.ix_(order, order)]
    shade = np.where(np.isfinite(a) & (a < thr), 1.0 - np.clip(a, 0.0, thr) / thr, 0.0)
    n = len(order)

    size = max(6.0, 0.16 * n + 2.5)
    fig = Figure(figsize=(size + 1.2, size))
    ax = fig.add_subplot()
    img = ax.imshow(shade, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
    cbar = fig.colorbar(img, ax=ax, fraction=0.04, pad=0.02)
    ticks = np.linspace(0.0, 1.0, 5)
    cbar.set_ticks(list(ticks))
    cbar.set_ticklabels([f"{(1.0 - v) * thr:.0f}" for v in ticks[:-1]] + ["0"])
    cbar.set_label(f"standard deviation of pair distance A (mm); black: >= {thr:g} mm")
    cmap = _body_colours(len(structure.bodies))
    owner: dict[int, int] = {}
    for b, body in enumerate(structure.bodies):
        colour = cmap[b]
        own = [pos_of[i] for i in body.index if owner.setdefault(i, b) == b]
        borrowed = [pos_of[i] for i in body.index if owner[i] != b]
        if own:
            lo, hi = min(own), max(own)
            ax.add_patch(
                Rectangle((lo - 0.5, lo - 0.5), hi - lo + 1, hi - lo + 1,
                          fill=False, edgecolor=colour, linewidth=2.0)
            )  # fmt: skip
            for j in borrowed:
                for x, y in ((j, lo), (lo, j)):
                    w, h = (1, hi - lo + 1) if x == j else (hi - lo + 1, 1)
                    ax.add_patch(
                        Rectangle((x - 0.5, y - 0.5), w, h, fill=False, edgecolor=colour,
                                  linewidth=1.5, linestyle="--")
                    )  # fmt: skip
    names = [structure.markers[i] for i in order]
    ax.set_xticks(range(n), names, rotation=90, fontsize=7)
    ax.set_yticks(range(n), names, fontsize=7)
    for labels in (ax.get_xticklabels(), ax.get_yticklabels()):
        for i, text in zip(order, labels, strict=True):
            if i in owner:
                text.set_color(cmap[owner[i]])
    ax.set_title(
        f"{structure.name or 'subject'}: pair-distance deviation A, frames "
        f"{summary.start}:{summary.stop}, {len(structure.bodies)} rigid bodies"
    )
    fig.tight_layout()
    out = Path(path)
    try:
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise FileFormatError(out, f"cannot write the plot: {exc.strerror or exc}") from exc
    return out


def _body_colours(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` distinct body colours: tab10's strong hues then tab20's light ones, without grey
    (invisible on the matrix), cycling when there are more bodies than colours."""
    from matplotlib import colormaps

    strong, light = colormaps["tab10"], colormaps["tab20"]
    palette = [strong(i) for i in range(10) if i != 7] + [
        light(2 * i + 1) for i in range(10) if i != 7
    ]
    return [tuple(float(c) for c in palette[i % len(palette)]) for i in range(n)]  # type: ignore[misc]


# ================================================================ subject models ============
def model_name(subject: str, recording: Recording) -> str:
    """Model name of ``subject`` of ``recording``: the prefix, else the file's stem."""
    if subject:
        return subject
    stem = Path(recording.source).stem if recording.source else ""
    return stem.replace(":", "_") or "Subject"


def train_models(
    path: PathLike,
    *,
    subject: str | None = None,
    frames: tuple[int | None, int | None] | None = None,
    params: ModelParams | None = None,
    name: str | None = None,
) -> list[SubjectModel]:
    """One :class:`~mocaplabel.core.model.SubjectModel` per subject of a labeled recording.

    ``frames`` is a ``(start, stop)`` range like a slice; the default is the whole recording
    (a model is trained on everything the subject did). ``subject`` keeps one subject prefix;
    ``name`` renames the model (one subject only). Models are named by :func:`model_name`.
    """
    params = params or ModelParams()
    rec, names = _labeled_subjects(path, subject)
    if name is not None and len(names) > 1:
        raise InputError(f"{path}: a model name needs one subject (--subject); found {names}")
    start, stop = frames if frames is not None else (0, None)
    start = 0 if start is None else start
    stop = rec.n_frames if stop is None else min(stop, rec.n_frames)
    if start < 0 or start >= rec.n_frames or stop - start < 3:
        raise InputError(
            f"{path}: frame range {start}:{stop} is empty, shorter than 3 frames or outside "
            f"the recording's {rec.n_frames} frames"
        )
    out = []
    for s in names:
        sub = rec.subject(s).frames(start, stop)
        window = sub.positions.copy()
        window[~(sub.residuals >= 0)] = np.nan
        out.append(
            fit_subject_model(
                window,
                sub.marker_names,
                name or model_name(s, rec),
                rec.rate,
                params,
                source=Path(str(path)).name,
                frames=(start, stop),
            )
        )
    return out


def model_paths(output: PathLike, models: list[SubjectModel]) -> list[Path]:
    """Where ``train -o OUTPUT`` writes: ``OUTPUT`` for one model, ``OUTPUT-stem_Name.json``
    (beside it) for each of several."""
    out = Path(output)
    if len(models) == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{m.name}{out.suffix or '.json'}") for m in models]


def format_model(model: SubjectModel, path: PathLike) -> str:
    """One line describing a written model."""
    return (
        f"model: {path} ({model.name}: {model.n_markers} markers, {len(model.bodies)} rigid "
        f"bodies, frames {model.frames[0]}:{model.frames[1]} of {model.source} at "
        f"{model.rate:g} Hz)"
    )
