"""A labeling scored against the take's own labels (``mocaplabel score OUTPUT LABELED``).

The two files are lined up by frame number (each file's first frame and index), and in each
frame a labeled marker of the take is found in the output by its position (the output's points
are the take's own points, as ``strip`` then ``label`` leave them: equal within
:data:`SAME_POINT_MM`). Each of the take's marker samples is then correct (the output gives that
point the marker's label), wrong (another label) or not labeled; an output label on a point that
is none of the take's labeled markers is a ghost labeled. Labels are compared like with like: as
``Subject:Marker`` when both files name the same subjects, else by marker name when each has one
subject (a take without prefixes, a model named otherwise). A frame the output does not hold
(no point at all in it: a frame a realtime server skipped, a gap of ``record``) is counted
apart and not scored, so the accuracy is the labeling's over the frames it labeled.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mocaplabel.errors import InputError
from mocaplabel.io import read
from mocaplabel.io.recording import Recording, split_label

#: Two points closer than this (mm) are the same point (float32 rounding of one position).
SAME_POINT_MM = 1e-3


@dataclass(frozen=True)
class SubjectScore:
    """One subject of the take: its marker samples and how many the output labeled right."""

    name: str
    samples: int
    correct: int
    wrong: int

    @property
    def accuracy(self) -> float:
        return self.correct / self.samples if self.samples else float("nan")


@dataclass(frozen=True)
class FileScore:
    """The output ``output`` against the take ``truth`` over ``frames`` common frames from
    ``first_frame``, ``frames_absent`` of which the output does not hold (not scored): per
    subject, ghosts labeled, and the take's markers never labeled right."""

    output: str
    truth: str
    first_frame: int
    frames: int
    subjects: tuple[SubjectScore, ...]
    ghosts_labeled: int
    never_labeled: tuple[str, ...]
    markers: int
    by_marker_name: bool
    frames_absent: int = 0

    @property
    def samples(self) -> int:
        return sum(s.samples for s in self.subjects)

    @property
    def correct(self) -> int:
        return sum(s.correct for s in self.subjects)

    @property
    def wrong(self) -> int:
        return sum(s.wrong for s in self.subjects)

    @property
    def accuracy(self) -> float:
        return self.correct / self.samples if self.samples else float("nan")


def score_files(output: str | os.PathLike[str], truth: str | os.PathLike[str]) -> FileScore:
    """Score the labeled file ``output`` against the labeled take ``truth`` (module docstring)."""
    out, ref = read(output), read(truth)
    if not ref.labeled.any():
        raise InputError(f"{truth}: no labeled channel to score against")
    start = max(out.first_frame, ref.first_frame)
    stop = min(out.first_frame + out.n_frames, ref.first_frame + ref.n_frames)
    if stop <= start:
        raise InputError(
            f"{output} (frames {out.first_frame}-{out.first_frame + out.n_frames - 1}) and "
            f"{truth} (frames {ref.first_frame}-{ref.first_frame + ref.n_frames - 1}) have no "
            "frame in common"
        )
    out = _labeled(out).frames(start - out.first_frame, stop - out.first_frame)
    ref = _labeled(ref).frames(start - ref.first_frame, stop - ref.first_frame)
    by_name = _compare_by_marker_name(out, ref)
    key = (lambda x: split_label(x)[1]) if by_name else (lambda x: x)
    ref_keys = [key(x) for x in ref.labels]
    out_index = {k: j for j, k in enumerate(key(x) for x in out.labels)}
    # the output channel carrying each take marker's label (-1: the output has no such label)
    same_label = np.array([out_index.get(k, -1) for k in ref_keys])
    correct = np.zeros(ref.n_points, dtype=np.int64)
    wrong = np.zeros(ref.n_points, dtype=np.int64)
    samples = np.zeros(ref.n_points, dtype=np.int64)
    ghosts = absent = 0
    for t in range(ref.n_frames):
        if not _present(out, t).any():  # a frame the output does not hold
            absent += 1
            continue
        truth_here = np.flatnonzero(_present(ref, t))
        out_here = np.flatnonzero(_present(out, t) & (out.residuals[t] > 0))  # measured only
        samples[truth_here] += 1
        if truth_here.size == 0 or out_here.size == 0:
            ghosts += out_here.size
            continue
        a, b = ref.positions[t][truth_here], out.positions[t][out_here]
        d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
        near = d <= SAME_POINT_MM
        hit = near.any(axis=1)  # the take's marker is labeled in the output
        chosen = out_here[np.argmax(near, axis=1)]
        right = hit & (chosen == same_label[truth_here])
        correct[truth_here[right]] += 1
        wrong[truth_here[hit & ~right]] += 1
        ghosts += int((~near.any(axis=0)).sum())
    subject_of = [split_label(x)[0] for x in ref.labels]
    subjects = []
    for name in dict.fromkeys(subject_of):
        idx = [i for i, s in enumerate(subject_of) if s == name]
        subjects.append(
            SubjectScore(
                name, int(samples[idx].sum()), int(correct[idx].sum()), int(wrong[idx].sum())
            )
        )
    never = tuple(x for x, c, n in zip(ref.labels, correct, samples, strict=True) if n and not c)
    return FileScore(
        str(output),
        str(truth),
        start,
        stop - start,
        tuple(subjects),
        ghosts,
        never,
        ref.n_points,
        by_name,
        absent,
    )


def _labeled(rec: Recording) -> Recording:
    return rec.select([i for i, keep in enumerate(rec.labeled) if keep])


def _present(rec: Recording, t: int) -> np.ndarray:
    return np.isfinite(rec.positions[t]).all(axis=1) & (rec.residuals[t] >= 0)


def _compare_by_marker_name(out: Recording, ref: Recording) -> bool:
    a, b = set(out.subject_names()), set(ref.subject_names())
    return a != b and len(a) <= 1 and len(b) <= 1


def format_score(s: FileScore) -> str:
    """The lines ``mocaplabel score`` prints."""
    n = max(s.samples, 1)
    how = "by marker name" if s.by_marker_name else "as Subject:Marker"
    lines = [
        f"scored {s.output} against {s.truth} (labels compared {how}): {s.frames} frames from "
        f"frame {s.first_frame}"
        + (f", {s.frames_absent} of them not in the output (not scored)" if s.frames_absent
           else ""),
        f"  accuracy:       {100 * s.accuracy:.2f} % of {s.samples} marker samples of the take "
        "labeled right (in the frames the output holds)",
        f"  wrong label:    {s.wrong} samples ({100 * s.wrong / n:.2f} %)",
        f"  not labeled:    {s.samples - s.correct - s.wrong} samples "
        f"({100 * (s.samples - s.correct - s.wrong) / n:.2f} %)",
        f"  ghosts labeled: {s.ghosts_labeled} output labels on points that are no marker of "
        "the take",
        f"  never right:    {len(s.never_labeled)} of {s.markers} markers never labeled right"
        + (f" ({', '.join(s.never_labeled[:8])}{' ...' if len(s.never_labeled) > 8 else ''})"
           if s.never_labeled else ""),
    ]  # fmt: skip
    for sub in s.subjects:
        lines.append(
            f"  subject {sub.name or '(no prefix)'}: {100 * sub.accuracy:.2f} % of "
            f"{sub.samples} samples"
        )
    return "\n".join(lines)
