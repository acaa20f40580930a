"""Each marker's body prediction: its rigid neighbourhood's pose from the partners' points.

For marker ``m`` with partners ``j`` and reference shape ``ref`` (``m`` first), the pose is the
least-squares rigid motion ``(R, t)`` taking the partners' reference rows onto their measured
positions (Kabsch), fitted once, then again without the partner that misses by most when it
misses by more than :data:`TRIM_SD` sds and :data:`TRIM_MM` (a partner on a wrong point must not
move the body). ``m`` is expected at ``R ref_m + t``, with the per-axis variance its
partners' distances leave (each fitted partner ``j`` fixes ``m`` along one direction to
within its distance's sd ``A_j``: ``3 / Σ_j A_j⁻²``, at least the floor). This is
Algorithm 1's role (each rigid body placed from its candidates, scored against its structure)
done as a robust fit per neighbourhood, batched over all markers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocaplabel.core.kernels import kabsch
from mocaplabel.core.labeler.state import BoolArray, Prediction, Structure
from mocaplabel.core.types import FloatArray, IntArray

#: A partner whose fitted position misses by more than this many sds (of the fit's own
#: residuals, at least 1 mm) and :data:`TRIM_MM` is left out and the pose fitted again.
TRIM_SD = 3.0
TRIM_MM = 6.0
#: How fast a body may turn (rad/s) while its rotation is only remembered, not fitted.
TURN_RAD_S = 3.0
#: The neighbourhood's measured partners must span at least this much (mm, second principal
#: spread) for a pose: three nearly collinear markers leave a rotation free.
MIN_SPREAD_MM = 5.0


@dataclass
class Poses:
    """The fitted neighbourhoods: ``est`` ``(M, K + 1, 3)`` every reference row moved by its
    pose (row 0: the marker itself), ``ok`` ``(M,)`` where a pose was had, ``rms`` ``(M,)``
    the partners' fit residual (mm), ``used`` ``(M, K)`` the partners each fit used, ``r``,
    ``t`` the poses, ``full`` ``(M,)`` where three or more partners fixed the rotation, and
    ``lever`` ``(M,)`` how far the marker lies from the partners used (mm) where only the
    translation was fitted."""

    est: FloatArray
    ok: BoolArray
    rms: FloatArray
    used: BoolArray
    r: FloatArray
    t: FloatArray
    full: BoolArray
    lever: FloatArray

    @classmethod
    def none(cls, n_markers: int, k: int) -> Poses:
        return cls(
            np.full((n_markers, k + 1, 3), np.nan),
            np.zeros(n_markers, dtype=bool),
            np.full(n_markers, np.nan),
            np.zeros((n_markers, k), dtype=bool),
            np.tile(np.eye(3), (n_markers, 1, 1)),
            np.zeros((n_markers, 3)),
            np.zeros(n_markers, dtype=bool),
            np.zeros(n_markers),
        )


def _spread(pts: FloatArray, w: BoolArray) -> FloatArray:
    """Second principal spread (mm) of each row's weighted points ``(B, n, 3)``."""
    n = np.maximum(w.sum(axis=1), 1)[:, None]
    c = np.where(w[:, :, None], pts, 0.0).sum(axis=1) / n
    d = np.where(w[:, :, None], pts - c[:, None], 0.0)
    cov = np.einsum("bni,bnj->bij", d, d) / n[:, :, None]
    ev = np.linalg.eigvalsh(cov)  # ascending
    return np.sqrt(np.maximum(ev[:, 1], 0.0))


def _weights(s: Structure, rows: IntArray) -> FloatArray:
    """Each partner's weight: as much as its distance to the marker is steady (``1 / A²``)."""
    return 1.0 / np.maximum(s.link_var()[rows], 1.0)


def fit_poses(
    structure: Structure, positions: FloatArray, measured: BoolArray, max_age_s: float
) -> Poses:
    """Fit every marker's neighbourhood to the measured positions of its partners.

    With three or more partners the whole pose is fitted (and trimmed once); with one or two,
    only its translation, the rotation kept from the last full fit if that is less than
    ``max_age_s`` old (a hand with two of its markers hidden still predicts the third).
    """
    s = structure
    n_markers, k1 = s.ref_ok.shape
    out = Poses.none(n_markers, k1 - 1)
    slot = np.maximum(s.partners, 0)
    use = (s.partners >= 0) & measured[slot] & s.ref_ok[:, 1:]
    n_use = use.sum(axis=1)
    cand = np.flatnonzero((n_use >= 3) & s.ref_ok[:, 0])
    if cand.size:
        src = np.where(s.ref_ok[cand, :, None], s.ref[cand], 0.0)
        dst = np.where(use[cand, :, None], positions[slot[cand]], 0.0)
        w = use[cand]
        spread_ok = _spread(dst, w) >= MIN_SPREAD_MM
        cand, src, dst, w = cand[spread_ok], src[spread_ok], dst[spread_ok], w[spread_ok]
    if cand.size:
        steady = _weights(s, cand)
        r, t = kabsch(src[:, 1:], dst, w * steady)
        # one trim: refit without the worst partner where it misses badly and three remain
        moved = np.einsum("bij,bnj->bni", r, src[:, 1:]) + t[:, None, :]
        miss = np.where(w, np.linalg.norm(moved - dst, axis=2), 0.0)
        worst = np.argmax(miss, axis=1)
        rows = np.arange(cand.size)
        others = np.where(w, miss, 0.0).sum(axis=1) - miss[rows, worst]
        spread = np.maximum(others / np.maximum(w.sum(axis=1) - 1, 1), 1.0)
        trim = (miss[rows, worst] > np.maximum(TRIM_SD * spread, TRIM_MM)) & (w.sum(axis=1) >= 4)
        if trim.any():
            w2 = w[trim].copy()
            w2[np.arange(w2.shape[0]), worst[trim]] = False
            r[trim], t[trim] = kabsch(src[trim, 1:], dst[trim], w2 * steady[trim])
            w[trim] = w2
        full = np.einsum("bij,bnj->bni", r, src) + t[:, None, :]
        fit = np.linalg.norm(full[:, 1:] - dst, axis=2)
        out.rms[cand] = np.sqrt(np.where(w, fit**2, 0.0).sum(axis=1) / np.maximum(w.sum(axis=1), 1))
        out.est[cand] = np.where(s.ref_ok[cand, :, None], full, np.nan)
        out.ok[cand] = True
        out.full[cand] = True
        out.used[cand] = w
        out.r[cand], out.t[cand] = r, t
    # one or two partners: the last full fit's rotation, this frame's translation
    part = np.flatnonzero(~out.ok & (n_use >= 1) & s.ref_ok[:, 0] & (s.pose_age <= max_age_s))
    if part.size:
        r = s.pose_r[part]
        w = use[part]
        src = np.where(s.ref_ok[part, :, None], s.ref[part], 0.0)
        dst = np.where(w[:, :, None], positions[slot[part]], 0.0)
        rotated = np.einsum("bij,bnj->bni", r, src)
        wt = w * _weights(s, part)
        t = (wt[:, :, None] * (dst - rotated[:, 1:])).sum(axis=1) / wt.sum(axis=1)[:, None]
        est = rotated + t[:, None, :]
        fit = np.linalg.norm(est[:, 1:] - dst, axis=2)
        centre = (w[:, :, None] * src[:, 1:]).sum(axis=1) / w.sum(axis=1)[:, None]
        out.lever[part] = np.linalg.norm(src[:, 0] - centre, axis=1)
        out.rms[part] = np.sqrt(np.where(w, fit**2, 0.0).sum(axis=1) / w.sum(axis=1))
        out.est[part] = np.where(s.ref_ok[part, :, None], est, np.nan)
        out.ok[part] = True
        out.used[part] = w
        out.r[part], out.t[part] = r, t
    return out


def remember(structure: Structure, poses: Poses, dt: float) -> None:
    """Keep this frame's full fits as each neighbourhood's last pose; the others age."""
    s = structure
    s.pose_age = s.pose_age + dt
    s.pose_r[poses.full] = poses.r[poses.full]
    s.pose_age[poses.full] = 0.0


def body_prediction(
    structure: Structure,
    poses: Poses,
    floor_mm: float,
    hidden_s: FloatArray,
    shape_s: float,
    wide_sd_mm: float,
) -> Prediction:
    """Where each marker's neighbourhood puts it, with the variance its partners' distances
    leave, growing with the time ``hidden_s`` the marker has been unseen (its place in the shape
    was last refreshed then: the variance doubles every ``shape_s``, as a random walk's), plus
    the square of the partners' own fit residual (a neighbourhood that is not rigid this frame
    predicts badly). ``wide``: the body roughly right but its shape changed (a shoulder marker
    when the arm rises), sd ``wide_sd_mm``."""
    info = np.where(poses.used, 1.0 / np.maximum(structure.link_var(), 1e-6), 0.0).sum(axis=1)
    with np.errstate(divide="ignore"):
        var = np.maximum(3.0 / info, floor_mm**2) * (1.0 + hidden_s / shape_s)
    var = var + np.where(np.isfinite(poses.rms), poses.rms, 0.0) ** 2  # a bent body fits badly
    # a kept rotation has turned since: the marker's lever arm times the angle it may have made
    kept = poses.ok & ~poses.full
    age = np.where(kept, structure.pose_age, 0.0) + 1e-3
    turned = np.where(kept, poses.lever * TURN_RAD_S * age, 0.0)
    var = var + turned**2
    mu = poses.est[:, 0].copy()
    ok = poses.ok & np.all(np.isfinite(mu), axis=1)
    var = np.where(ok, var, np.inf)
    return Prediction(mu=mu, var=var, ok=ok, wide=np.maximum(var, wide_sd_mm**2))
