"""Missing-marker recovery from a body's visible markers (Section III-C), batched over bodies.

Two estimators, both working on every body of a frame at once:

* :func:`recover_displacement` — the paper's: each visible marker ``j`` predicts the missing
  marker ``m`` as ``x_j + (T_m - T_j)``, with the displacement vectors ``T_m - T_j`` taken from the
  body's recent shape ``T``; the estimate is the average of those predictions.
* :func:`recover_rigid` — ours: where three or more markers are visible, the least-squares rigid
  motion (Kabsch) of the recent shape onto them, applied to the missing marker. Unlike the
  displacement vectors it follows the body's rotation during the gap.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def recover_displacement(template: FloatArray, current: FloatArray, seen: BoolArray) -> FloatArray:
    """Average of the visible markers' displacement-vector predictions (paper, Fig. 4).

    ``template`` and ``current`` are ``(B, n, 3)``, ``seen`` ``(B, n)`` marks the markers measured
    now (and known in the template). Returns ``(B, n, 3)`` estimates, NaN for bodies with no
    visible marker or slots unknown in the template.
    """
    ok = seen & np.all(np.isfinite(template), axis=2) & np.all(np.isfinite(current), axis=2)
    w = ok[:, :, None].astype(np.float64)
    n = w.sum(axis=1)  # (B, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        # mean_j (x_j + T_m - T_j) = T_m + mean_j (x_j - T_j)
        shift = (np.where(ok[:, :, None], current - template, 0.0)).sum(axis=1) / n
    est = template + shift[:, None, :]
    est[(n[:, 0] == 0)] = np.nan
    return est


def kabsch(src: FloatArray, dst: FloatArray, weight: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid motions ``dst ≈ R src + t`` per batch row (Kabsch / Umeyama, no scale).

    ``src``/``dst`` ``(B, n, 3)``; ``weight`` ``(B, n)`` (0 excludes a point; NaN points must
    have weight 0). Returns ``R`` ``(B, 3, 3)`` and ``t`` ``(B, 3)``.
    """
    w = weight[:, :, None]
    wsum = np.maximum(w.sum(axis=1), 1e-12)
    s0 = np.where(w > 0, src, 0.0)
    d0 = np.where(w > 0, dst, 0.0)
    cs = (w * s0).sum(axis=1) / wsum
    cd = (w * d0).sum(axis=1) / wsum
    hs = (s0 - cs[:, None]) * w
    hd = d0 - cd[:, None]
    h = np.einsum("bni,bnj->bij", hs, hd)  # cross-covariance Σ w (s - s̄)(d - d̄)ᵀ
    u, _, vt = np.linalg.svd(h)
    det = np.linalg.det(np.einsum("bji,bkj->bik", vt, u))  # det(V Uᵀ)
    fix = np.ones((src.shape[0], 3))
    fix[:, 2] = np.sign(det + (det == 0))  # reflection guard
    r = np.einsum("bji,bj,bkj->bik", vt, fix, u)  # R = V diag(1, 1, d) Uᵀ
    t = cd - np.einsum("bij,bj->bi", r, cs)
    return r, t


def recover_rigid(
    template: FloatArray, current: FloatArray, seen: BoolArray, *, min_spread_mm: float = 5.0
) -> FloatArray:
    """Rigid (Kabsch) recovery where at least three non-collinear markers are visible.

    Returns ``(B, n, 3)`` estimates; NaN for bodies with fewer than three usable visible markers
    or whose visible markers are nearly collinear (second principal spread < ``min_spread_mm``).
    """
    ok = seen & np.all(np.isfinite(template), axis=2) & np.all(np.isfinite(current), axis=2)
    out = np.full(template.shape, np.nan)
    usable = ok.sum(axis=1) >= 3
    if not usable.any():
        return out
    idx = np.flatnonzero(usable)
    src = template[idx]
    dst = current[idx]
    w = ok[idx].astype(np.float64)
    # collinearity check on the template's visible markers
    s0 = np.where(w[:, :, None] > 0, src, 0.0)
    c = (s0 * w[:, :, None]).sum(axis=1) / w.sum(axis=1, keepdims=True)
    cov = np.einsum("bni,bnj->bij", (s0 - c[:, None]) * w[:, :, None], s0 - c[:, None])
    ev = np.linalg.eigvalsh(cov / w.sum(axis=1)[:, None, None])
    spread = np.sqrt(np.maximum(ev[:, 1], 0.0))
    r, t = kabsch(np.where(w[:, :, None] > 0, src, 0.0), np.where(w[:, :, None] > 0, dst, 0.0), w)
    tmpl = np.where(np.isfinite(src), src, np.nan)
    est = np.einsum("bij,bnj->bni", r, tmpl) + t[:, None, :]
    est[spread < min_spread_mm] = np.nan
    out[idx] = est
    return out
