"""Each marker's motion prediction: its Kalman filter's time update (Eq. 3-4).

The prediction of a marker never seen, or whose sd has grown past ``max_sd_mm`` while it was
unseen (a marker measured in the last frame always has one), is dropped: the marker is lost,
and only its body or identification can place it again. Each filter's acceleration variance
``q`` follows its innovations (covariance matching, :func:`adapt_noise`): a calm start teaches
a kicking foot nothing about kicks.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocaplabel.core.labeler.numeric import cap, max_nan
from mocaplabel.core.labeler.params import PredictParams
from mocaplabel.core.labeler.state import BoolArray, Prediction, Tracks
from mocaplabel.core.types import FloatArray, IntArray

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
    var, ok, wide = _spread(
        kal.p00,
        kal.r,
        kal.alive,
        tracks.unseen,
        p.min_sd_mm**2,
        p.max_sd_mm**2,
        (0.5 * p.jolt_mm_s2 * dt * dt) ** 2,
    )
    return Prediction(mu=kal.pos.copy(), var=var, ok=ok, wide=wide)


@njit(cache=True)
def _spread(
    p00: FloatArray,
    r: float,
    alive: BoolArray,
    unseen: IntArray,
    least: float,
    most: float,
    jolt: float,
) -> tuple[FloatArray, BoolArray, FloatArray]:
    """:func:`predict`'s variances: ``var`` (inf where the prediction is dropped), ``ok`` and
    ``wide``; ``least``, ``most``: the squared sds, ``jolt`` the jolt's squared displacement."""
    n = p00.shape[0]
    var = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    wide = np.empty(n)
    for m in range(n):
        v = max_nan(p00[m] + r, least)
        ok[m] = alive[m] and (unseen[m] == 0 or v <= most)
        var[m] = v if ok[m] else np.inf
        w = cap(var[m] + jolt, most)
        wide[m] = max_nan(w, var[m])
    return var, ok, wide


def adapt_noise(tracks: Tracks, measured: BoolArray, y: FloatArray, p: PredictParams) -> None:
    """Covariance matching, before the measurement update: scale each measured marker's ``q``
    until its innovations fit ``S``. The normalised innovation squared
    ``ν = |y - x⁻|² / (3 S)`` should average 1; its running mean ``ν̄`` multiplies ``q`` by
    ``ν̄^NIS_RATE`` each frame, within ``[accel_sd², jolt²]``."""
    kal = tracks.kalman
    ok, tracks.nis = _innovations(
        np.ascontiguousarray(measured),
        kal.alive,
        kal.p00,
        kal.r,
        np.ascontiguousarray(y, dtype=np.float64),
        kal.pos,
        tracks.nis,
        1.0 - NIS_RATE,
    )
    q = kal.q * np.where(ok, tracks.nis**NIS_RATE, 1.0)  # numpy's power, as always
    kal.q = np.clip(q, tracks.q_floor, p.jolt_mm_s2**2)


@njit(cache=True)
def _innovations(
    measured: BoolArray,
    alive: BoolArray,
    p00: FloatArray,
    r: float,
    y: FloatArray,
    pos: FloatArray,
    nis: FloatArray,
    keep: float,
) -> tuple[BoolArray, FloatArray]:
    """:func:`adapt_noise`'s markers to adapt and their new running ``nis`` (a new array;
    ``keep``: the weight of the old one)."""
    n = measured.shape[0]
    ok = np.empty(n, dtype=np.bool_)
    out = np.empty(n)
    for m in range(n):
        ok[m] = measured[m] and alive[m]
        if not ok[m]:
            out[m] = nis[m]
            continue
        innov2 = (y[m, 0] - pos[m, 0]) ** 2
        innov2 += (y[m, 1] - pos[m, 1]) ** 2
        innov2 += (y[m, 2] - pos[m, 2]) ** 2
        now = cap(innov2 / (3.0 * (p00[m] + r)), NIS_CLIP)
        out[m] = keep * nis[m] + NIS_RATE * now
    return ok, out
