"""A truth audit: samples of a recording's own labels that look implausible.

Before a disagreement between a labeler and a recording is blamed on the recording, the suite
checks the recording's labels. A labeled sample is flagged when its trajectory

- **jumps out and back**: one to :data:`SPIKE_MAX_FRAMES` samples in a row each leave the
  straight line between the samples around them by more than :data:`SPIKE_MM`, and one of them
  by more than the distance those two samples are apart (motion that fast would not come back);
- **breaks its rigid neighbours discontinuously**: from one frame to the next its distance to
  at least :data:`RIGID_MIN_BROKEN` markers of its subject that are otherwise rigid to it
  (robust distance sd, 1.4826 × the median absolute deviation, under :data:`RIGID_SD_MM`)
  changes by more than :data:`RIGID_JUMP_MM`, and to most of those seen in both frames;
- **swaps with another marker**: two markers of one subject each land where the other was one
  frame before, having moved more than :data:`SWAP_MIN_MM`;
- **duplicates another channel**: it lies within :data:`DUPLICATE_MM` of another marker of its
  subject.

The audit changes no score: it tells how many of a labeler's errors fall on flagged samples.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from mocaplabel.core.types import FloatArray, IntArray

BoolArray = npt.NDArray[np.bool_]

#: Out-and-back excursions up to this many samples are looked for.
SPIKE_MAX_FRAMES = 3
#: An excursion must leave the line between its neighbours by more than this (mm).
SPIKE_MM = 15.0
#: Pairs whose distance varies less than this (sd over the recording, mm) are rigid.
RIGID_SD_MM = 5.0
#: A rigid pair's distance changing by more than this from one frame to the next breaks it (mm).
RIGID_JUMP_MM = 10.0
#: A sample breaks its neighbours when at least this many rigid pairs break at once.
RIGID_MIN_BROKEN = 2
#: At most this many evenly spaced frames estimate which pairs are rigid.
RIGID_SAMPLE_FRAMES = 1000
#: Both markers of a swap moved more than this from the last frame (mm).
SWAP_MIN_MM = 10.0
#: Two channels this close (mm) are one point labeled twice.
DUPLICATE_MM = 0.5
#: The reasons, in report order.
REASONS = ("spike", "rigid", "swap", "duplicate")


@dataclass(frozen=True, eq=False)
class Audit:
    """Flagged samples ``(T, M)`` and, per reason, how many samples it flagged."""

    flagged: BoolArray
    by_reason: Mapping[str, int] = field(default_factory=dict)
    n_samples: int = 0

    @property
    def share(self) -> float:
        """Flagged samples / labeled samples with data."""
        return float(self.flagged.sum()) / self.n_samples if self.n_samples else float("nan")


def _spikes(pos: FloatArray) -> BoolArray:
    """Samples of out-and-back excursions, ``(T, M)``, for one subject's ``(T, M, 3)``."""
    n = pos.shape[0]
    out = np.zeros(pos.shape[:2], dtype=bool)
    for length in range(1, SPIKE_MAX_FRAMES + 1):  # a few lengths, each vectorised
        if n < length + 2:
            break
        a = pos[: n - length - 1]  # sample before the excursion
        b = pos[length + 1 :]  # sample after it
        span = np.linalg.norm(b - a, axis=2)
        worst = np.zeros(span.shape)
        least = np.full(span.shape, np.inf)
        for k in range(1, length + 1):
            w = k / (length + 1)
            off = np.linalg.norm(pos[k : n - length - 1 + k] - ((1 - w) * a + w * b), axis=2)
            worst = np.maximum(worst, off)
            least = np.minimum(least, off)
        with np.errstate(invalid="ignore"):
            hit = (least > SPIKE_MM) & (worst > span)
        for k in range(1, length + 1):
            out[k : n - length - 1 + k] |= hit
    return out


def _pair_distances(pos: FloatArray) -> FloatArray:
    return np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=3)


def _rigid_breaks(dist: FloatArray) -> BoolArray:
    """Samples whose rigid neighbours' distances jump from the last frame, ``(T, M)``."""
    n, m = dist.shape[:2]
    out = np.zeros((n, m), dtype=bool)
    if n < 2:
        return out
    sample = dist[:: max(1, n // RIGID_SAMPLE_FRAMES)]
    with warnings.catch_warnings():  # pairs never seen together have no sd: NaN, not rigid
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(sample, axis=0)
        sd = 1.4826 * np.nanmedian(np.abs(sample - centre), axis=0)
    rigid = (sd < RIGID_SD_MM) & ~np.eye(m, dtype=bool)
    jump = np.abs(np.diff(dist, axis=0))  # (T-1, M, M), NaN where either frame lacks one
    both = np.isfinite(jump) & rigid
    broken = both & (jump > RIGID_JUMP_MM)
    n_broken = broken.sum(axis=2)
    n_both = both.sum(axis=2)
    out[1:] = (n_broken >= RIGID_MIN_BROKEN) & (2 * n_broken > n_both)
    return out


def _swaps(pos: FloatArray) -> BoolArray:
    """Samples where two markers traded places since the last frame, ``(T, M)``."""
    n, m = pos.shape[:2]
    out = np.zeros((n, m), dtype=bool)
    if n < 2 or m < 2:
        return out
    now, before = pos[1:], pos[:-1]
    moved = np.linalg.norm(now - before, axis=2)  # (T-1, M)
    # cross[t, i, j]: where i is now against where j was
    cross = np.linalg.norm(now[:, :, None, :] - before[:, None, :, :], axis=3)
    half = 0.5 * np.minimum(moved[:, :, None], moved[:, None, :])
    with np.errstate(invalid="ignore"):
        swap = (cross < half) & (np.transpose(cross, (0, 2, 1)) < half)
        swap &= (moved[:, :, None] > SWAP_MIN_MM) & (moved[:, None, :] > SWAP_MIN_MM)
    swap &= ~np.eye(m, dtype=bool)
    out[1:] = swap.any(axis=2)
    return out


def _duplicates(dist: FloatArray) -> BoolArray:
    m = dist.shape[1]
    with np.errstate(invalid="ignore"):
        close = (dist < DUPLICATE_MM) & ~np.eye(m, dtype=bool)
    flagged: BoolArray = np.any(close, axis=2)
    return flagged


def audit_truth(truth: FloatArray, subject_of: IntArray) -> Audit:
    """Audit the labeled trajectories ``truth`` ``(T, M, 3)`` (mm, NaN gaps), subject by
    subject (``subject_of`` ``(M,)``): which samples look implausible, and why."""
    pos = np.asarray(truth, dtype=np.float64)
    known: BoolArray = np.all(np.isfinite(pos), axis=2)
    flagged = np.zeros(known.shape, dtype=bool)
    counts = dict.fromkeys(REASONS, 0)
    for s in np.unique(subject_of):  # one subject at a time: pair arrays stay (T, m, m)
        cols = np.flatnonzero(subject_of == s)
        sub = np.where(known[:, cols, None], pos[:, cols], np.nan)
        dist = _pair_distances(sub)
        found = {
            "spike": _spikes(sub),
            "rigid": _rigid_breaks(dist),
            "swap": _swaps(sub),
            "duplicate": _duplicates(dist),
        }
        for reason, mask in found.items():
            mask &= known[:, cols]
            counts[reason] += int(mask.sum())
            flagged[:, cols] |= mask
    return Audit(flagged=flagged, by_reason=counts, n_samples=int(known.sum()))
