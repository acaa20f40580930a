"""Hidden markers' estimates from their neighbourhoods' poses (Section III-C).

A marker left without a point is placed where its neighbourhood, fitted to the partners'
measured points of this frame, puts it: the rigid (Kabsch) pose by default, or the paper's
displacement vectors (each measured partner ``j`` predicts ``x_j + (ref_m - ref_j)``; their
mean). With neither, a marker unseen for less than ``predict_s`` is reported at its motion
prediction.
"""

from __future__ import annotations

import numpy as np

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
    have = ~measured & np.all(np.isfinite(est), axis=1)
    out = np.where(have[:, None], est, np.nan)
    conf = np.where(have, POSE_CONFIDENCE, 0.0)
    coast = ~measured & ~have & motion.ok & (unseen_s <= p.predict_s)
    out[coast] = motion.mu[coast]
    conf[coast] = MOTION_CONFIDENCE
    return out, conf
