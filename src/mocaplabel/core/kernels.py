"""Compiled (numba) kernels for the hot numeric loops; first: the batched rigid fit.

:func:`kabsch` is a drop-in replacement for :func:`mocaplabel.core.recovery.kabsch`: the same
arguments, the same weighted least-squares rigid motion ``dst ≈ R src + t`` per batch row, the same
centroids and cross-covariance, but the optimal rotation comes from Horn's closed-form solution
with unit quaternions instead of a per-row LAPACK SVD, whose call overhead dominates for 3×3
matrices:

    B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
    J. Opt. Soc. Am. A 4(4), 629-642 (1987).

From the cross-covariance ``H = Σ w (s - s̄)(d - d̄)ᵀ`` Horn builds a symmetric 4×4 matrix ``N``;
the unit quaternion that maximises ``qᵀ N q`` (the eigenvector of the largest eigenvalue) is the
optimal *proper* rotation, so no reflection guard is needed: for mirrored data it gives the same
rotation as the SVD with ``det(V Uᵀ)`` fixed to +1. The eigenvector is found with a cyclic Jacobi
eigen solver on ``N`` (at most ``_MAX_SWEEPS`` sweeps, stopping once the off-diagonal part is at
rounding level), which is robust when eigenvalues are close or repeated.

Degenerate rows (documented, and tested against ``recovery.kabsch``):

* no point with positive weight (total weight 0, or ``n == 0``): ``R = I``, ``t = 0``, as numpy;
* exactly one point with positive weight: ``R = I``, ``t = d̄ - s̄`` (numpy gives the same when its
  cross-covariance rounds to exactly zero, as with unit weights; otherwise its rotation comes from
  a rounding-level matrix and is arbitrary; the residual is zero in both);
* cross-covariance exactly zero (e.g. coincident points, unit weights): ``R = I``, ``t = d̄ - s̄``;
* collinear points (rotation about the line free), or mirrored sets with two equal singular
  values: some minimiser, finite with ``det R = +1``. The residual equals the numpy version's;
  ``R`` and ``t`` need not.
* nearly collinear points, whose rotation about the line is fixed only by structure below about
  1e-4 of their extent: ill-conditioned for both methods. Residuals agree to the rounding level
  of the spread (about 1e-15 · Σ w |x - x̄|²), not always to 1e-9 of the tiny residual itself; and
  when such a line lies along a coordinate axis the SVD of the (then graded) ``H`` resolves the
  rotation better, which ``N`` cannot, as its diagonal sums ``H``'s.

With weights ``>= 0`` the centroids and the cross-covariance are those of ``recovery.kabsch`` term
for term: points of weight 0 are skipped (so NaN points at weight 0 are ignored) and the total
weight is clamped at ``1e-12``. Negative weights are not meant to be used (they enter the formulas
as in numpy but are not counted as points).

The jitted loop compiles on the first call (not on import) and is cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]

_MAX_SWEEPS = 12  #: cyclic Jacobi sweeps on the 4×4 matrix (4-6 are typical to converge)
_OFF_TOL = 1e-32  #: stop when Σ off-diagonal² <= _OFF_TOL, N scaled to ‖N‖_F = 1 (~1e-16 ‖N‖)


@njit(cache=True, error_model="numpy")
def _rot(app: float, aqq: float, apq: float) -> tuple[float, float, float, float]:
    """Jacobi rotation zeroing ``a_pq``: the new ``a_pp``, ``a_qq`` and the rotation's ``s, τ``.

    Numerical Recipes' form (``t = tan φ`` is the smaller root, ``τ = s / (1 + c)``), written with
    ``d = a_qq - a_pp`` so that no division by ``a_pq`` is needed; ``a_pq = 0`` gives the identity.
    """
    d = aqq - app
    den = abs(d) + np.sqrt(d * d + 4.0 * apq * apq)
    t = 2.0 * apq / den if den > 0.0 else 0.0
    if d < 0.0:
        t = -t
    c = 1.0 / np.sqrt(t * t + 1.0)
    s = t * c
    return app - t * apq, aqq + t * apq, s, s / (1.0 + c)


@njit(cache=True, error_model="numpy")
def _mix(xp: float, xq: float, s: float, tau: float) -> tuple[float, float]:
    """Apply a Jacobi rotation to a pair ``(x_p, x_q)`` (a row of ``a`` or of the eigenvectors)."""
    return xp - s * (xq + tau * xp), xq + s * (xp - tau * xq)


@njit(cache=True, error_model="numpy")
def _top_eigvec4(
    a00: float,
    a01: float,
    a02: float,
    a03: float,
    a11: float,
    a12: float,
    a13: float,
    a22: float,
    a23: float,
    a33: float,
) -> tuple[float, float, float, float]:
    """Unit eigenvector of the largest eigenvalue of a symmetric 4×4 matrix (upper triangle given).

    Cyclic Jacobi in scalars (kept in registers), the six rotations of a sweep ordered in disjoint
    pairs (0,1)(2,3), (0,2)(1,3), (0,3)(1,2) so that each pair's square roots can overlap. The
    matrix is scaled to unit Frobenius norm first (same eigenvectors, no overflow). For a zero
    matrix, or on ties, the first of the largest eigenvalues wins, so ``N = 0`` gives (1, 0, 0, 0).
    """
    fro = (
        a00 * a00
        + a11 * a11
        + a22 * a22
        + a33 * a33
        + 2.0 * (a01 * a01 + a02 * a02 + a03 * a03 + a12 * a12 + a13 * a13 + a23 * a23)
    )
    if fro > 0.0:
        k = 1.0 / np.sqrt(fro)
        a00 *= k
        a01 *= k
        a02 *= k
        a03 *= k
        a11 *= k
        a12 *= k
        a13 *= k
        a22 *= k
        a23 *= k
        a33 *= k
    v00, v01, v02, v03 = 1.0, 0.0, 0.0, 0.0
    v10, v11, v12, v13 = 0.0, 1.0, 0.0, 0.0
    v20, v21, v22, v23 = 0.0, 0.0, 1.0, 0.0
    v30, v31, v32, v33 = 0.0, 0.0, 0.0, 1.0
    for _ in range(_MAX_SWEEPS):
        off = a01 * a01 + a02 * a02 + a03 * a03 + a12 * a12 + a13 * a13 + a23 * a23
        if off <= _OFF_TOL:
            break
        # (0, 1) and (2, 3)
        a00, a11, s, tau = _rot(a00, a11, a01)
        a22, a33, s2, tau2 = _rot(a22, a33, a23)
        a01 = 0.0
        a23 = 0.0
        a02, a12 = _mix(a02, a12, s, tau)
        a03, a13 = _mix(a03, a13, s, tau)
        a02, a03 = _mix(a02, a03, s2, tau2)
        a12, a13 = _mix(a12, a13, s2, tau2)
        v00, v01 = _mix(v00, v01, s, tau)
        v10, v11 = _mix(v10, v11, s, tau)
        v20, v21 = _mix(v20, v21, s, tau)
        v30, v31 = _mix(v30, v31, s, tau)
        v02, v03 = _mix(v02, v03, s2, tau2)
        v12, v13 = _mix(v12, v13, s2, tau2)
        v22, v23 = _mix(v22, v23, s2, tau2)
        v32, v33 = _mix(v32, v33, s2, tau2)
        # (0, 2) and (1, 3)
        a00, a22, s, tau = _rot(a00, a22, a02)
        a11, a33, s2, tau2 = _rot(a11, a33, a13)
        a02 = 0.0
        a13 = 0.0
        a01, a12 = _mix(a01, a12, s, tau)
        a03, a23 = _mix(a03, a23, s, tau)
        a01, a03 = _mix(a01, a03, s2, tau2)
        a12, a23 = _mix(a12, a23, s2, tau2)
        v00, v02 = _mix(v00, v02, s, tau)
        v10, v12 = _mix(v10, v12, s, tau)
        v20, v22 = _mix(v20, v22, s, tau)
        v30, v32 = _mix(v30, v32, s, tau)
        v01, v03 = _mix(v01, v03, s2, tau2)
        v11, v13 = _mix(v11, v13, s2, tau2)
        v21, v23 = _mix(v21, v23, s2, tau2)
        v31, v33 = _mix(v31, v33, s2, tau2)
        # (0, 3) and (1, 2)
        a00, a33, s, tau = _rot(a00, a33, a03)
        a11, a22, s2, tau2 = _rot(a11, a22, a12)
        a03 = 0.0
        a12 = 0.0
        a01, a13 = _mix(a01, a13, s, tau)
        a02, a23 = _mix(a02, a23, s, tau)
        a01, a02 = _mix(a01, a02, s2, tau2)
        a13, a23 = _mix(a13, a23, s2, tau2)
        v00, v03 = _mix(v00, v03, s, tau)
        v10, v13 = _mix(v10, v13, s, tau)
        v20, v23 = _mix(v20, v23, s, tau)
        v30, v33 = _mix(v30, v33, s, tau)
        v01, v02 = _mix(v01, v02, s2, tau2)
        v11, v12 = _mix(v11, v12, s2, tau2)
        v21, v22 = _mix(v21, v22, s2, tau2)
        v31, v32 = _mix(v31, v32, s2, tau2)
    q0, qx, qy, qz, best = v00, v10, v20, v30, a00
    if a11 > best:
        q0, qx, qy, qz, best = v01, v11, v21, v31, a11
    if a22 > best:
        q0, qx, qy, qz, best = v02, v12, v22, v32, a22
    if a33 > best:
        q0, qx, qy, qz = v03, v13, v23, v33
    qn = 1.0 / np.sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz)
    return q0 * qn, qx * qn, qy * qn, qz * qn


@njit(cache=True, error_model="numpy", inline="always")
def _kabsch_rows(
    src: FloatArray, dst: FloatArray, weight: FloatArray, r_out: FloatArray, t_out: FloatArray
) -> None:
    """Fill ``r_out`` ``(B, 3, 3)`` and ``t_out`` ``(B, 3)`` row by row (see :func:`kabsch`)."""
    n_rows = weight.shape[0]
    n_pts = weight.shape[1]
    for b in range(n_rows):
        # weighted centroids, as recovery.kabsch: coordinates of points with w <= 0 taken as 0
        # (in scalars: no scratch arrays to allocate per call)
        wsum = 0.0
        n_pos = 0
        cs0 = cs1 = cs2 = 0.0
        cd0 = cd1 = cd2 = 0.0
        for i in range(n_pts):
            w = weight[b, i]
            wsum += w
            if w > 0.0:
                n_pos += 1
                cs0 += w * src[b, i, 0]
                cs1 += w * src[b, i, 1]
                cs2 += w * src[b, i, 2]
                cd0 += w * dst[b, i, 0]
                cd1 += w * dst[b, i, 1]
                cd2 += w * dst[b, i, 2]
        wsum = max(wsum, 1e-12)
        cs0 /= wsum
        cs1 /= wsum
        cs2 /= wsum
        cd0 /= wsum
        cd1 /= wsum
        cd2 /= wsum
        # cross-covariance H = Σ w (s - s̄)(d - d̄)ᵀ
        sxx = sxy = sxz = syx = syy = syz = szx = szy = szz = 0.0
        if n_pos >= 2:
            for i in range(n_pts):
                w = weight[b, i]
                if w == 0.0:
                    continue  # contributes exactly 0 in recovery.kabsch too
                pos = w > 0.0
                hs0 = ((src[b, i, 0] if pos else 0.0) - cs0) * w
                hs1 = ((src[b, i, 1] if pos else 0.0) - cs1) * w
                hs2 = ((src[b, i, 2] if pos else 0.0) - cs2) * w
                e0 = (dst[b, i, 0] if pos else 0.0) - cd0
                e1 = (dst[b, i, 1] if pos else 0.0) - cd1
                e2 = (dst[b, i, 2] if pos else 0.0) - cd2
                sxx += hs0 * e0
                sxy += hs0 * e1
                sxz += hs0 * e2
                syx += hs1 * e0
                syy += hs1 * e1
                syz += hs1 * e2
                szx += hs2 * e0
                szy += hs2 * e1
                szz += hs2 * e2
        # Horn's symmetric 4×4 N; its top eigenvector is the rotation quaternion (q0, qx, qy, qz)
        q0, qx, qy, qz = _top_eigvec4(
            sxx + syy + szz,
            syz - szy,
            szx - sxz,
            sxy - syx,
            sxx - syy - szz,
            sxy + syx,
            szx + sxz,
            -sxx + syy - szz,
            syz + szy,
            -sxx - syy + szz,
        )
        r_out[b, 0, 0] = q0 * q0 + qx * qx - qy * qy - qz * qz
        r_out[b, 0, 1] = 2.0 * (qx * qy - q0 * qz)
        r_out[b, 0, 2] = 2.0 * (qx * qz + q0 * qy)
        r_out[b, 1, 0] = 2.0 * (qy * qx + q0 * qz)
        r_out[b, 1, 1] = q0 * q0 - qx * qx + qy * qy - qz * qz
        r_out[b, 1, 2] = 2.0 * (qy * qz - q0 * qx)
        r_out[b, 2, 0] = 2.0 * (qz * qx - q0 * qy)
        r_out[b, 2, 1] = 2.0 * (qz * qy + q0 * qx)
        r_out[b, 2, 2] = q0 * q0 - qx * qx - qy * qy + qz * qz
        t_out[b, 0] = cd0 - (r_out[b, 0, 0] * cs0 + r_out[b, 0, 1] * cs1 + r_out[b, 0, 2] * cs2)
        t_out[b, 1] = cd1 - (r_out[b, 1, 0] * cs0 + r_out[b, 1, 1] * cs1 + r_out[b, 1, 2] * cs2)
        t_out[b, 2] = cd2 - (r_out[b, 2, 0] * cs0 + r_out[b, 2, 1] * cs1 + r_out[b, 2, 2] * cs2)


def kabsch(src: FloatArray, dst: FloatArray, weight: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid motions ``dst ≈ R src + t`` per batch row (Horn's quaternion method).

    Same contract as :func:`mocaplabel.core.recovery.kabsch`: ``src``/``dst`` ``(B, n, 3)``,
    ``weight`` ``(B, n)`` (0 excludes a point; NaN points must have weight 0). Returns ``R``
    ``(B, 3, 3)`` (always a proper rotation) and ``t`` ``(B, 3)``, new float64 arrays. Degenerate
    rows are described in the module docstring. Raises ``ValueError`` on mismatched shapes.
    """
    s = np.ascontiguousarray(src, dtype=np.float64)
    d = np.ascontiguousarray(dst, dtype=np.float64)
    w = np.ascontiguousarray(weight, dtype=np.float64)
    if s.ndim != 3 or s.shape[2] != 3 or d.shape != s.shape or w.shape != s.shape[:2]:
        raise ValueError(
            f"kabsch needs src, dst (B, n, 3) and weight (B, n); got {s.shape}, {d.shape}, "
            f"{w.shape}"
        )
    r = np.empty((s.shape[0], 3, 3))
    t = np.empty((s.shape[0], 3))
    _kabsch_rows(s, d, w, r, t)
    return r, t
