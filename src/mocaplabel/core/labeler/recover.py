"""Hidden markers' estimates from their neighbourhoods' poses (Section III-C).

A marker left without a point is placed where its neighbourhood, fitted to the partners'
measured points of this frame, puts it: the rigid (Kabsch) pose by default, or the paper's
displacement vectors (each measured partner ``j`` predicts ``x_j + (ref_m - ref_j)``; their
mean). With neither, a marker unseen for less than ``predict_s`` is reported at its motion
prediction.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocaplabel.core.labeler.params import RecoverParams
from mocaplabel.core.labeler.pose import Poses
from mocaplabel.core.labeler.state import BoolArray, Prediction, Structure
from mocaplabel.core.types import FloatArray

#: Confidence of an estimate from a neighbourhood's pose, and from motion alone.
POSE_CONFIDENCE = 0.5
MOTION_CONFIDENCE = 0.1


def _displacement(s: Structure, positions: FloatArray, measured: BoolArray) -> FloatArray:
    """The paper's displacement vectors: mean over measured partners of ``x_j + ref_m - ref_j``."""
    slot = np.maximum(s.partners, 0)
    use = (s.partners >= 0) & measured[slot] & s.ref_ok[:, 1:] & s.ref_ok[:, :1]
    pred = positions[slot] + (s.ref[:, :1] - s.ref[:, 1:])
    n = use.sum(axis=1)
    with np.errstate(invalid="ignore"):
        mean = np.where(use[:, :, None], pred, 0.0).sum(axis=1) / n[:, None]
    return np.where((n > 0)[:, None], mean, np.nan)


@njit(cache=True)
def _place(
    est: FloatArray,
    measured: BoolArray,
    motion_mu: FloatArray,
    motion_ok: BoolArray,
    unseen_s: FloatArray,
    predict_s: float,
) -> tuple[FloatArray, FloatArray]:
    """:func:`recover` once each marker's estimate ``est`` ``(M, 3)`` is had (NaN: none)."""
    n = est.shape[0]
    out = np.full((n, 3), np.nan)
    conf = np.zeros(n)
    for m in range(n):
        if measured[m]:
            continue
        if np.isfinite(est[m, 0]) and np.isfinite(est[m, 1]) and np.isfinite(est[m, 2]):
            for a in range(3):
                out[m, a] = est[m, a]
            conf[m] = POSE_CONFIDENCE
        elif motion_ok[m] and unseen_s[m] <= predict_s:
            for a in range(3):
                out[m, a] = motion_mu[m, a]
            conf[m] = MOTION_CONFIDENCE
    return out, conf


def recover(
    s: Structure,
    poses: Poses,
    motion: Prediction,
    positions: FloatArray,
    measured: BoolArray,
    unseen_s: FloatArray,
    p: RecoverParams,
) -> tuple[FloatArray, FloatArray]:
    """Estimates ``(M, 3)`` of the markers without a point (NaN: none) and their confidence."""
    if p.method == "rigid":
        est = np.where(poses.ok[:, None], poses.est[:, 0], np.nan)
    else:
        est = _displacement(s, positions, measured)
    n = est.shape[0]
    return _place(
        est,
        np.ascontiguousarray(measured),
        np.ascontiguousarray(motion.mu, dtype=np.float64),
        np.ascontiguousarray(motion.ok),
        np.ascontiguousarray(np.broadcast_to(unseen_s, (n,)), dtype=np.float64),
        float(p.predict_s),
    )
