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
from numba import njit

from mocaplabel.core.kernels import _kabsch_rows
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


@njit(cache=True, error_model="numpy")
def _middle_eigenvalue(a: float, b: float, c: float, d: float, e: float, f: float) -> float:
    """The middle eigenvalue of the symmetric 3×3 matrix ``[[a, d, e], [d, b, f], [e, f, c]]``
    (Smith 1961: the trigonometric solution of the characteristic cubic)."""
    p1 = d * d + e * e + f * f
    q = (a + b + c) / 3.0
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:
        return q
    p = np.sqrt(p2 / 6.0)
    b00, b11, b22 = (a - q) / p, (b - q) / p, (c - q) / p
    b01, b02, b12 = d / p, e / p, f / p
    det = (
        b00 * (b11 * b22 - b12 * b12)
        - b01 * (b01 * b22 - b12 * b02)
        + b02 * (b01 * b12 - b11 * b02)
    )
    half = min(max(det / 2.0, -1.0), 1.0)
    phi = np.arccos(half) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return 3.0 * q - largest - smallest


@njit(cache=True, error_model="numpy")
def _fit_all(
    partners: IntArray,
    link_var: FloatArray,
    ref: FloatArray,
    ref_ok: BoolArray,
    positions: FloatArray,
    measured: BoolArray,
    pose_r: FloatArray,
    pose_age: FloatArray,
    max_age_s: float,
    est: FloatArray,
    ok: BoolArray,
    rms: FloatArray,
    used: BoolArray,
    r_out: FloatArray,
    t_out: FloatArray,
    full: BoolArray,
    lever: FloatArray,
) -> None:
    """:func:`fit_poses`, marker by marker (the outputs are filled in place)."""
    n_markers, k = partners.shape
    src = np.zeros((1, k, 3))
    dst = np.zeros((1, k, 3))
    w = np.zeros((1, k))
    r1 = np.empty((1, 3, 3))
    t1 = np.empty((1, 3))
    miss = np.zeros(k)
    for m in range(n_markers):
        if not ref_ok[m, 0]:
            continue
        n = 0
        for j in range(k):
            p = partners[m, j]
            use = p >= 0 and measured[p] and ref_ok[m, j + 1]
            used[m, j] = use
            w[0, j] = 1.0 / max(link_var[m, j], 1.0) if use else 0.0
            for a in range(3):
                src[0, j, a] = ref[m, j + 1, a] if use else 0.0
                dst[0, j, a] = positions[p, a] if use else 0.0
            n += use
        if n == 0:
            continue
        fitted = False
        if n >= 3:
            # the measured partners must span a plane (second principal spread)
            c0 = c1 = c2 = 0.0
            for j in range(k):
                if used[m, j]:
                    c0 += dst[0, j, 0]
                    c1 += dst[0, j, 1]
                    c2 += dst[0, j, 2]
            c0 /= n
            c1 /= n
            c2 /= n
            sxx = syy = szz = sxy = sxz = syz = 0.0
            for j in range(k):
                if used[m, j]:
                    x, y, z = dst[0, j, 0] - c0, dst[0, j, 1] - c1, dst[0, j, 2] - c2
                    sxx += x * x
                    syy += y * y
                    szz += z * z
                    sxy += x * y
                    sxz += x * z
                    syz += y * z
            mid = _middle_eigenvalue(sxx / n, syy / n, szz / n, sxy / n, sxz / n, syz / n)
            if np.sqrt(max(mid, 0.0)) >= MIN_SPREAD_MM:
                _kabsch_rows(src, dst, w, r1, t1)
                # one trim: refit without the worst partner where it misses badly and three remain
                worst, total = -1, 0.0
                for j in range(k):
                    miss[j] = 0.0
                    if used[m, j]:
                        e2 = 0.0
                        for a in range(3):
                            v = r1[0, a, 0] * src[0, j, 0] + r1[0, a, 1] * src[0, j, 1]
                            v += r1[0, a, 2] * src[0, j, 2] + t1[0, a] - dst[0, j, a]
                            e2 += v * v
                        miss[j] = np.sqrt(e2)
                        total += miss[j]
                        if worst < 0 or miss[j] > miss[worst]:
                            worst = j
                others = max((total - miss[worst]) / max(n - 1, 1), 1.0)
                if n >= 4 and miss[worst] > max(TRIM_SD * others, TRIM_MM):
                    used[m, worst] = False
                    w[0, worst] = 0.0
                    n -= 1
                    _kabsch_rows(src, dst, w, r1, t1)
                fitted = True
                full[m] = True
        if not fitted:
            if pose_age[m] > max_age_s:
                for j in range(k):
                    used[m, j] = False
                continue
            # one or two partners: the last full fit's rotation, this frame's translation
            wsum = 0.0
            for j in range(k):
                if used[m, j]:
                    wsum += w[0, j]
            tx = ty = tz = 0.0
            cx = cy = cz = 0.0
            for j in range(k):
                if used[m, j]:
                    wj = w[0, j] / wsum if wsum > 0.0 else 1.0 / n
                    for a in range(3):
                        rot = pose_r[m, a, 0] * src[0, j, 0] + pose_r[m, a, 1] * src[0, j, 1]
                        rot += pose_r[m, a, 2] * src[0, j, 2]
                        d = wj * (dst[0, j, a] - rot)
                        if a == 0:
                            tx += d
                        elif a == 1:
                            ty += d
                        else:
                            tz += d
                    cx += src[0, j, 0] / n
                    cy += src[0, j, 1] / n
                    cz += src[0, j, 2] / n
            for a in range(3):
                for b in range(3):
                    r1[0, a, b] = pose_r[m, a, b]
            t1[0, 0], t1[0, 1], t1[0, 2] = tx, ty, tz
            lx, ly, lz = ref[m, 0, 0] - cx, ref[m, 0, 1] - cy, ref[m, 0, 2] - cz
            lever[m] = np.sqrt(lx * lx + ly * ly + lz * lz)
        # every reference row moved by the pose; the fit's residual over the partners used
        e2sum = 0.0
        for j in range(k + 1):
            for a in range(3):
                if ref_ok[m, j]:
                    v = r1[0, a, 0] * ref[m, j, 0] + r1[0, a, 1] * ref[m, j, 1]
                    est[m, j, a] = v + r1[0, a, 2] * ref[m, j, 2] + t1[0, a]
                else:
                    est[m, j, a] = np.nan
            if j > 0 and used[m, j - 1]:
                for a in range(3):
                    v = est[m, j, a] - dst[0, j - 1, a]
                    e2sum += v * v
        rms[m] = np.sqrt(e2sum / n)
        ok[m] = True
        for a in range(3):
            t_out[m, a] = t1[0, a]
            for b in range(3):
                r_out[m, a, b] = r1[0, a, b]


def fit_poses(
    structure: Structure, positions: FloatArray, measured: BoolArray, max_age_s: float
) -> Poses:
    """Fit every marker's neighbourhood to the measured positions of its partners.

    With three or more partners spanning a plane (:data:`MIN_SPREAD_MM`) the whole pose is
    fitted, each partner weighted by its steadiness ``1 / A²``, and trimmed once; with one or
    two, only its translation, the rotation kept from the last full fit if that is less than
    ``max_age_s`` old (a hand with two of its markers hidden still predicts the third).
    Compiled (numba): one pass over the markers.
    """
    s = structure
    n_markers, k1 = s.ref_ok.shape
    out = Poses.none(n_markers, k1 - 1)
    out.est[:] = np.nan
    pos = np.ascontiguousarray(np.where(np.isfinite(positions), positions, 0.0))
    _fit_all(
        np.ascontiguousarray(s.partners),
        np.ascontiguousarray(s.link_var()),
        np.ascontiguousarray(np.where(s.ref_ok[:, :, None], s.ref, 0.0)),
        np.ascontiguousarray(s.ref_ok),
        pos,
        np.ascontiguousarray(measured),
        np.ascontiguousarray(s.pose_r),
        np.ascontiguousarray(s.pose_age),
        float(max_age_s),
        out.est,
        out.ok,
        out.rms,
        out.used,
        out.r,
        out.t,
        out.full,
        out.lever,
    )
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
