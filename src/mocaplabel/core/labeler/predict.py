"""Each marker's motion prediction: its Kalman filter's time update (Eq. 3-4).

The prediction of a marker never seen, or whose sd has grown past ``max_sd_mm`` while it was
unseen (a marker measured in the last frame always has one), is dropped: the marker is lost,
and only its body or identification can place it again. Each filter's acceleration variance
``q`` follows its innovations (covariance matching, :func:`adapt_noise`): a calm start teaches
a kicking foot nothing about kicks.
"""

from __future__ import annotations

import numpy as np

from mocaplabel.core.labeler.params import PredictParams
from mocaplabel.core.labeler.state import BoolArray, Prediction, Tracks
from mocaplabel.core.types import FloatArray

#: Weight of one frame in each marker's running mean of its normalised innovation squared.
NIS_RATE = 0.2
#: One frame's normalised innovation counts at most this much.
NIS_CLIP = 50.0


def predict(tracks: Tracks, dt: float, p: PredictParams) -> Prediction:
    """Advance every filter by ``dt`` seconds; where each tracked marker's point is expected.

    ``var`` is the per-axis innovation variance ``S = H P⁻ Hᵀ + R`` (Eq. 4), at least
    ``min_sd_mm²``; ``wide`` adds the displacement a jolt of ``jolt_mm_s2`` makes in ``dt``
    (``a dt² / 2``, per axis).
    """
    kal = tracks.kalman
    kal.predict(dt)  # x⁻ = A x, P⁻ = A P Aᵀ + Q (Eq. 3)
    var = np.maximum(kal.innovation_var(), p.min_sd_mm**2)
    ok = kal.alive & ((tracks.unseen == 0) | (var <= p.max_sd_mm**2))
    var = np.where(ok, var, np.inf)
    wide = np.minimum(var + (0.5 * p.jolt_mm_s2 * dt * dt) ** 2, p.max_sd_mm**2)
    wide = np.maximum(wide, var)
    return Prediction(mu=kal.pos.copy(), var=var, ok=ok, wide=wide)


def adapt_noise(tracks: Tracks, measured: BoolArray, y: FloatArray, p: PredictParams) -> None:
    """Covariance matching, before the measurement update: scale each measured marker's ``q``
    until its innovations fit ``S``. The normalised innovation squared
    ``ν = |y - x⁻|² / (3 S)`` should average 1; its running mean ``ν̄`` multiplies ``q`` by
    ``ν̄^NIS_RATE`` each frame, within ``[accel_sd², jolt²]``."""
    kal = tracks.kalman
    ok = measured & kal.alive
    s = kal.innovation_var()
    innov2 = np.where(ok[:, None], y - kal.pos, 0.0) ** 2
    nis = np.minimum(innov2.sum(axis=1) / (3.0 * s), NIS_CLIP)
    tracks.nis = np.where(ok, (1.0 - NIS_RATE) * tracks.nis + NIS_RATE * nis, tracks.nis)
    q = kal.q * np.where(ok, tracks.nis**NIS_RATE, 1.0)
    kal.q = np.clip(q, tracks.q_floor, p.jolt_mm_s2**2)
