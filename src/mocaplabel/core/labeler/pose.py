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
from mocaplabel.core.labeler.numeric import max_nan, pairwise_sum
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


@njit(cache=True, error_model="numpy", inline="always")
def _spread_enough(a: float, b: float, c: float, d: float, e: float, f: float) -> bool:
    """Whether the middle eigenvalue of the covariance ``[[a, d, e], [d, b, f], [e, f, c]]``
    is at least :data:`MIN_SPREAD_MM` squared. Most neighbourhoods span far more: for a
    covariance ``λ2 >= e2 / (3 tr)`` (``e2`` the sum of its principal 2×2 minors, as
    ``e2 <= 3 λ1 λ2``), and where that bound is twice the threshold the answer is yes without
    the eigenvalue (its rounding is orders of magnitude below that margin); else it is
    computed (:func:`_middle_eigenvalue`)."""
    least = MIN_SPREAD_MM * MIN_SPREAD_MM
    trace = a + b + c
    minors = (a * b - d * d) + (a * c - e * e) + (b * c - f * f)
    if trace > 0.0 and minors >= 2.0 * least * 3.0 * trace:
        return True
    return bool(np.sqrt(max(_middle_eigenvalue(a, b, c, d, e, f), 0.0)) >= MIN_SPREAD_MM)


@njit(cache=True, error_model="numpy")
def _fit_all(
    partners: IntArray,
    link: IntArray,
    post: FloatArray,
    ref: FloatArray,
    ref_ok: BoolArray,
    positions: FloatArray,
    measured: BoolArray,
    pose_r: FloatArray,
    pose_age: FloatArray,
    max_age_s: float,
    todo: BoolArray,
    est: FloatArray,
    ok: BoolArray,
    rms: FloatArray,
    used: BoolArray,
    r_out: FloatArray,
    t_out: FloatArray,
    full: BoolArray,
    lever: FloatArray,
) -> None:
    """:func:`fit_poses`, marker by marker, for the markers ``todo`` (their rows of the
    outputs are filled in place, as :meth:`Poses.none`'s where no pose is had). ``post``: the
    posterior variances of the candidate pairs (:meth:`Structure.posterior_var`), ``link`` each
    partner's slot in them; unknown reference rows and positions count as 0."""
    n_markers, k = partners.shape
    src = np.zeros((1, k, 3))
    dst = np.zeros((1, k, 3))
    w = np.zeros((1, k))
    r1 = np.empty((1, 3, 3))
    t1 = np.empty((1, 3))
    miss = np.zeros(k)
    for m in range(n_markers):
        if not todo[m]:
            continue
        for j in range(k + 1):  # as Poses.none, until fitted
            for a in range(3):
                est[m, j, a] = np.nan
        ok[m] = False
        rms[m] = np.nan
        full[m] = False
        lever[m] = 0.0
        for j in range(k):
            used[m, j] = False
        for a in range(3):
            t_out[m, a] = 0.0
            for b in range(3):
                r_out[m, a, b] = 1.0 if a == b else 0.0
        if not ref_ok[m, 0]:
            continue
        n = 0
        for j in range(k):
            p = partners[m, j]
            use = p >= 0 and measured[p] and ref_ok[m, j + 1]
            used[m, j] = use
            # the partner's link variance (Structure.link_var): inf where it has none
            var = post[m, max(link[m, j], 0)]
            if not (p >= 0 and link[m, j] >= 0 and np.isfinite(var)):
                var = np.inf
            w[0, j] = 1.0 / max(var, 1.0) if use else 0.0
            for a in range(3):
                src[0, j, a] = ref[m, j + 1, a] if use else 0.0
                x = positions[max(p, 0), a]
                dst[0, j, a] = (x if np.isfinite(x) else 0.0) if use else 0.0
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
            if _spread_enough(sxx / n, syy / n, szz / n, sxy / n, sxz / n, syz / n):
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


@dataclass
class _Fitted:
    """The last call of :func:`fit_poses`, kept on its structure: the neighbourhoods it fitted
    (copies), the positions it fitted them to and its fits (never handed out: copies are)."""

    post: FloatArray
    partners: IntArray
    link: IntArray
    ref: FloatArray
    ref_ok: BoolArray
    pose_r: FloatArray
    pose_age: FloatArray
    max_age_s: float
    positions: FloatArray
    measured: BoolArray
    poses: Poses


@njit(cache=True)
def _same_neighbourhoods(
    partners: IntArray,
    link: IntArray,
    ref: FloatArray,
    ref_ok: BoolArray,
    pose_r: FloatArray,
    pose_age: FloatArray,
    old_partners: IntArray,
    old_link: IntArray,
    old_ref: FloatArray,
    old_ref_ok: BoolArray,
    old_pose_r: FloatArray,
    old_pose_age: FloatArray,
) -> bool:
    """Whether every neighbourhood is as it was (NaN in ``ref`` only where unknown)."""
    if partners.shape != old_partners.shape or ref.shape != old_ref.shape:
        return False
    n_markers, k = partners.shape
    for m in range(n_markers):
        if pose_age[m] != old_pose_age[m] and not (
            np.isnan(pose_age[m]) and np.isnan(old_pose_age[m])
        ):
            return False
        for j in range(k):
            if partners[m, j] != old_partners[m, j] or link[m, j] != old_link[m, j]:
                return False
        for j in range(k + 1):
            if ref_ok[m, j] != old_ref_ok[m, j]:
                return False
            if ref_ok[m, j]:
                for a in range(3):
                    if ref[m, j, a] != old_ref[m, j, a]:
                        return False
        for a in range(3):
            for b in range(3):
                if pose_r[m, a, b] != old_pose_r[m, a, b]:
                    return False
    return True


@njit(cache=True)
def _moved(
    partners: IntArray,
    positions: FloatArray,
    measured: BoolArray,
    old_positions: FloatArray,
    old_measured: BoolArray,
) -> BoolArray:
    """``(M,)`` the markers one of whose partners was measured, or left unmeasured, or moved
    since the positions of the last fit: only their fits can differ."""
    n_markers, k = partners.shape
    changed = np.zeros(positions.shape[0], dtype=np.bool_)
    for p in range(positions.shape[0]):
        if measured[p] != old_measured[p]:
            changed[p] = True
        elif measured[p]:
            for a in range(3):
                if positions[p, a] != old_positions[p, a]:
                    changed[p] = True
    out = np.zeros(n_markers, dtype=np.bool_)
    for m in range(n_markers):
        for j in range(k):
            if partners[m, j] >= 0 and changed[partners[m, j]]:
                out[m] = True
    return out


def fit_poses(
    structure: Structure, positions: FloatArray, measured: BoolArray, max_age_s: float
) -> Poses:
    """Fit every marker's neighbourhood to the measured positions of its partners.

    With three or more partners spanning a plane (:data:`MIN_SPREAD_MM`) the whole pose is
    fitted, each partner weighted by its steadiness ``1 / A²``, and trimmed once; with one or
    two, only its translation, the rotation kept from the last full fit if that is less than
    ``max_age_s`` old (a hand with two of its markers hidden still predicts the third).
    Compiled (numba): one pass over the markers. A second call on an unchanged structure (the
    frame's poses fitted again once its labels are final) fits again only the markers one of
    whose partners' points changed: a fit depends on nothing else, so the others are copied.
    """
    s = structure
    n_markers, k1 = s.ref_ok.shape
    post = s.posterior_var()
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    seen = np.ascontiguousarray(measured)
    last = s._fits
    if (
        isinstance(last, _Fitted)
        and last.post is post
        and last.max_age_s == max_age_s
        and last.positions.shape == pos.shape
        and _same_neighbourhoods(
            s.partners,
            s.link,
            s.ref,
            s.ref_ok,
            s.pose_r,
            s.pose_age,
            last.partners,
            last.link,
            last.ref,
            last.ref_ok,
            last.pose_r,
            last.pose_age,
        )
    ):
        # the same neighbourhoods: the kept fits, refitted where a partner's point changed
        todo = _moved(s.partners, pos, seen, last.positions, last.measured)
        kept = last.poses
        last.positions, last.measured = pos.copy(), seen.copy()
    else:
        todo = np.ones(n_markers, dtype=bool)
        k = k1 - 1
        kept = Poses(
            np.empty((n_markers, k1, 3)),
            np.empty(n_markers, dtype=bool),
            np.empty(n_markers),
            np.empty((n_markers, k), dtype=bool),
            np.empty((n_markers, 3, 3)),
            np.empty((n_markers, 3)),
            np.empty(n_markers, dtype=bool),
            np.empty(n_markers),
        )
        s._fits = _Fitted(
            post,
            s.partners.copy(),
            s.link.copy(),
            s.ref.copy(),
            s.ref_ok.copy(),
            s.pose_r.copy(),
            s.pose_age.copy(),
            float(max_age_s),
            pos.copy(),
            seen.copy(),
            kept,
        )
    _fit_all(
        s.partners,
        s.link,
        post,
        s.ref,
        s.ref_ok,
        pos,
        seen,
        s.pose_r,
        s.pose_age,
        float(max_age_s),
        todo,
        kept.est,
        kept.ok,
        kept.rms,
        kept.used,
        kept.r,
        kept.t,
        kept.full,
        kept.lever,
    )
    return _copy(kept)  # the kept fits stay the structure's own


def _copy(poses: Poses) -> Poses:
    p = poses
    return Poses(
        p.est.copy(),
        p.ok.copy(),
        p.rms.copy(),
        p.used.copy(),
        p.r.copy(),
        p.t.copy(),
        p.full.copy(),
        p.lever.copy(),
    )


def remember(structure: Structure, poses: Poses, dt: float) -> None:
    """Keep this frame's full fits as each neighbourhood's last pose; the others age."""
    s = structure
    s.pose_age = s.pose_age + dt
    s.pose_r[poses.full] = poses.r[poses.full]
    s.pose_age[poses.full] = 0.0


@njit(cache=True)
def _body(
    used: BoolArray,
    link_var: FloatArray,
    rms: FloatArray,
    ok: BoolArray,
    full: BoolArray,
    lever: FloatArray,
    est: FloatArray,
    pose_age: FloatArray,
    hidden_s: FloatArray,
    floor2: float,
    shape_s: float,
    wide2: float,
) -> tuple[FloatArray, FloatArray, BoolArray, FloatArray]:
    """:func:`body_prediction`, marker by marker: ``mu``, ``var``, ``ok``, ``wide``."""
    n_markers, k = used.shape
    mu = np.empty((n_markers, 3))
    var = np.empty(n_markers)
    good = np.empty(n_markers, dtype=np.bool_)
    wide = np.empty(n_markers)
    terms = np.empty(k)
    for m in range(n_markers):
        for j in range(k):
            terms[j] = 1.0 / max_nan(link_var[m, j], 1e-6) if used[m, j] else 0.0
        info = pairwise_sum(terms, k)
        spread = 3.0 / info if info != 0.0 else np.inf
        v = max_nan(spread, floor2) * (1.0 + hidden_s[m] / shape_s)
        fit = rms[m] if np.isfinite(rms[m]) else 0.0
        v = v + fit**2  # a bent body fits badly
        # a kept rotation has turned since: the marker's lever arm times the angle it may
        # have made
        kept = ok[m] and not full[m]
        age = (pose_age[m] if kept else 0.0) + 1e-3
        turned = lever[m] * TURN_RAD_S * age if kept else 0.0
        v = v + turned**2
        finite = True
        for a in range(3):
            mu[m, a] = est[m, 0, a]
            finite = finite and np.isfinite(est[m, 0, a])
        good[m] = ok[m] and finite
        var[m] = v if good[m] else np.inf
        wide[m] = max_nan(var[m], wide2)
    return mu, var, good, wide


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
    when the arm rises), sd ``wide_sd_mm``. Compiled (numba)."""
    n = poses.ok.shape[0]
    mu, var, ok, wide = _body(
        np.ascontiguousarray(poses.used),
        np.ascontiguousarray(structure.link_var()),
        np.ascontiguousarray(poses.rms, dtype=np.float64),
        np.ascontiguousarray(poses.ok),
        np.ascontiguousarray(poses.full),
        np.ascontiguousarray(poses.lever, dtype=np.float64),
        np.ascontiguousarray(poses.est, dtype=np.float64),
        np.ascontiguousarray(structure.pose_age, dtype=np.float64),
        np.ascontiguousarray(np.broadcast_to(hidden_s, (n,)), dtype=np.float64),
        float(floor_mm**2),
        float(shape_s),
        float(wide_sd_mm**2),
    )
    return Prediction(mu=mu, var=var, ok=ok, wide=wide)
