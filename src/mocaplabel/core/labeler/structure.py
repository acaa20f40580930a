"""Rigid neighbourhoods, learned and refined from the labeler's own tracking (Eq. 1-2).

Each marker keeps running statistics of its distance to its :data:`~.state.CANDIDATES` nearest
markers of the same subject: the mean ``D`` and variance ``A²`` of Eq. 1-2, as a running mean
at first and an exponential one with time constant ``memory_s`` once that many frames are in.
Its neighbourhood is the ``partners`` candidates whose distance varies least (sd under
``rigid_sd_mm``; the labeled first frame is each pair's first observation, and the prior on
its variance holds it rigid until motion says otherwise), chosen again every ``refresh_s``: a
neighbourhood chosen while the subject barely moved is dropped once motion
shows it spans a joint. Its reference shape (the marker and its partners) follows the body:
each frame the measured configuration is aligned to it (Kabsch) and blended in, row by row
where a row lies within :data:`SHAPE_GATE_SD` sds of its place, so it stays current while the
marker is hidden.
"""

from __future__ import annotations

import numpy as np

from mocaplabel.core.labeler.params import StructureParams
from mocaplabel.core.labeler.state import CANDIDATES, BoolArray, Structure
from mocaplabel.core.types import FloatArray, IntArray

#: Partners of one neighbourhood must be rigid to each other to this many ``rigid_sd_mm``
#: (their fit weighs each by its steadiness; a residual left by a bent one widens the body).
MUTUAL_FACTOR = 2.0
#: A pair's deviation from its mean counts at most this many posterior sds in its statistics.
CLIP_SD = 3.0
#: A measured row of a neighbourhood further than this many sds (of its distance to the
#: marker, at least :data:`SHAPE_SD_FLOOR_MM`) from its reference place is not blended in: a
#: point taken by mistake must not become the shape.
SHAPE_GATE_SD = 3.0
SHAPE_SD_FLOOR_MM = 2.0
#: Observations a model's statistics count as, when a labeler starts from models.
MODEL_OBSERVATIONS = 200.0


def _nearest(dist: FloatArray, same: BoolArray) -> IntArray:
    """``(M, C)`` the ``C`` nearest markers of the same subject by ``dist`` (-1 where fewer)."""
    d = np.where(same & np.isfinite(dist), dist, np.inf)
    np.fill_diagonal(d, np.inf)
    c = min(CANDIDATES, d.shape[1])
    order = np.argsort(d, axis=1, kind="stable")[:, :c]
    ok = np.isfinite(np.take_along_axis(d, order, axis=1))
    out = np.full((d.shape[0], CANDIDATES), -1, dtype=np.intp)
    out[:, :c] = np.where(ok, order, -1)
    return out


def _pair_distances(positions: FloatArray, cand: IntArray) -> FloatArray:
    """``(M, C)`` distance from each marker to each candidate (NaN where either is unknown)."""
    other = positions[np.maximum(cand, 0)]
    d = np.linalg.norm(other - positions[:, None, :], axis=2)
    return np.where(cand >= 0, d, np.nan)


def start_from_frame(s: Structure, first: FloatArray, subject_of: IntArray) -> None:
    """Candidates from the labeled first frame: each marker's nearest markers of its subject,
    their distances there its first observation."""
    dist = np.linalg.norm(first[:, None, :] - first[None, :, :], axis=2)
    s.cand = _nearest(dist, subject_of[:, None] == subject_of[None, :])
    update_statistics(s, first, np.all(np.isfinite(first), axis=1), 1.0)


def start_from_models(
    s: Structure, mean: FloatArray, sd: FloatArray, template: FloatArray, subject_of: IntArray
) -> None:
    """Candidates, statistics and reference shapes from subject models laid side by side:
    ``mean``/``sd`` ``(M, M)`` (NaN across subjects), ``template`` ``(M, 3)`` one pose."""
    s.cand = _nearest(mean, subject_of[:, None] == subject_of[None, :])
    slot = np.maximum(s.cand, 0)
    rows = np.arange(s.cand.shape[0])[:, None]
    known = (s.cand >= 0) & np.isfinite(mean[rows, slot]) & np.isfinite(sd[rows, slot])
    s.mean = np.where(known, mean[rows, slot], np.nan)
    s.var = np.where(known, sd[rows, slot] ** 2, np.nan)
    s.n = np.where(known, MODEL_OBSERVATIONS, 0.0)
    s.built = True


def update_statistics(
    s: Structure, positions: FloatArray, measured: BoolArray, alpha: float
) -> None:
    """One frame into the pair statistics (Eq. 1-2): running mean and variance of each
    candidate pair measured at both ends, exponential with weight ``alpha`` once enough. Each
    deviation counts at most :data:`CLIP_SD` posterior sds (Huber): a wrong label moves the
    statistics little, a joint that bends widens them frame after frame."""
    d = _pair_distances(np.where(measured[:, None], positions, np.nan), s.cand)
    ok = np.isfinite(d)
    if not ok.any():
        return
    n = s.n[ok] + 1.0
    a = np.maximum(alpha, 1.0 / n)
    first = ~np.isfinite(s.mean[ok])
    mean = np.where(first, d[ok], s.mean[ok])
    var = np.where(np.isfinite(s.var[ok]), s.var[ok], 0.0)
    limit = CLIP_SD * np.sqrt(s.posterior_var()[ok])
    delta = np.clip(d[ok] - mean, -limit, limit)
    s.mean[ok] = mean + a * delta  # D ← D + a (d - D)
    s.var[ok] = (1.0 - a) * (var + a * delta * delta)  # A² ← (1 - a)(A² + a (d - D)²)
    s.n[ok] = np.minimum(n, 1e9)


def choose_partners(s: Structure, history: FloatArray, p: StructureParams) -> None:
    """Each marker's neighbourhood: up to ``partners`` candidates rigid to it (posterior sd of
    their distance at most ``rigid_sd_mm``, :meth:`~.state.Structure.posterior_var`) and nearly
    rigid to each other (:data:`MUTUAL_FACTOR`), the most rigid first. A marker whose neighbourhood
    changes gets a new reference shape from the latest frame of ``history`` ``(F, M, 3)``
    (oldest first, NaN: not measured) that measured it and three of its new partners; one
    never measured with them keeps its old neighbourhood."""
    sd = np.sqrt(s.posterior_var())
    usable = (s.cand >= 0) & (s.n >= 1) & (sd <= p.rigid_sd_mm)
    key = np.where(usable, sd, np.inf)
    order = np.argsort(key, axis=1, kind="stable")
    # greedily, most rigid first: a candidate joins if it is rigid to the partners already in
    # (the pose fit takes the whole neighbourhood as one rigid body)
    n_markers = s.cand.shape[0]
    rigid = np.zeros((n_markers, n_markers), dtype=bool)
    loose = (s.cand >= 0) & (s.n >= 1) & (sd <= MUTUAL_FACTOR * p.rigid_sd_mm)
    mm, cc = np.nonzero(loose)
    rigid[mm, s.cand[mm, cc]] = True
    rigid &= rigid.T  # known (nearly) rigid both ways
    new = np.full((n_markers, p.partners), -1, dtype=np.intp)
    link = np.full((n_markers, p.partners), -1, dtype=np.intp)
    count = np.zeros(n_markers, dtype=np.intp)
    rows = np.arange(n_markers)
    for k in range(order.shape[1]):  # the dozen candidates, in order, for every marker at once
        slot = order[:, k]
        c = s.cand[rows, slot]
        ok = usable[rows, slot] & (count < p.partners)
        inside = new >= 0
        clash = inside & ~rigid[np.maximum(new, 0), np.maximum(c, 0)[:, None]]
        ok &= ~clash.any(axis=1)
        at = np.flatnonzero(ok)
        new[at, count[at]] = c[at]
        link[at, count[at]] = slot[at]
        count[at] += 1
    # compare as sets: the same partners in another order keep their reference rows
    changed = (np.sort(new, axis=1) != np.sort(s.partners, axis=1)).any(axis=1)
    # partners no longer rigid leave at once, whether or not a new shape can be made now
    rows_all = rows[:, None]
    old_sd = sd[rows_all, np.maximum(s.link, 0)]
    gone = (s.partners >= 0) & ~((s.link >= 0) & (old_sd <= p.rigid_sd_mm))
    if gone.any():
        s.partners[gone] = -1
        s.link[gone] = -1
        s.ref_ok[:, 1:][gone] = False
    idx = np.flatnonzero(changed)
    if idx.size == 0:
        return
    rows = np.concatenate([idx[:, None], new[idx]], axis=1)  # the marker, then its partners
    seen = np.all(np.isfinite(history[:, np.maximum(rows, 0)]), axis=3) & (rows >= 0)  # (F, n, K+1)
    usable_f = seen[:, :, 0] & (seen[:, :, 1:].sum(axis=2) >= 3)
    has = usable_f.any(axis=0)
    last = history.shape[0] - 1 - np.argmax(usable_f[::-1], axis=0)
    idx, rows, last = idx[has], rows[has], last[has]
    if idx.size == 0:
        return
    s.partners[idx] = new[idx]
    s.link[idx] = link[idx]
    have = seen[last, np.flatnonzero(has)]
    pos = history[last[:, None], np.maximum(rows, 0)]
    s.ref[idx] = np.where(have[:, :, None], pos, np.nan)
    s.ref_ok[idx] = have
    s.pose_age[idx] = np.inf  # a new reference: the remembered rotation no longer applies
    s.built = True


def update_shapes(
    s: Structure,
    r: FloatArray,
    t: FloatArray,
    fitted: BoolArray,
    positions: FloatArray,
    measured: BoolArray,
    beta: float,
) -> None:
    """Blend this frame's measured neighbourhoods into their reference shapes (weight ``beta``):
    each neighbourhood whose pose was fitted in full (``r``, ``t``: reference → world,
    ``fitted``) is brought back to its reference frame by that pose, then its measured rows
    move the reference rows towards them (unknown rows are set)."""
    rows = np.concatenate([np.arange(s.partners.shape[0])[:, None], s.partners], axis=1)
    have = (rows >= 0) & measured[np.maximum(rows, 0)]
    idx = np.flatnonzero(fitted)
    if idx.size == 0:
        return
    cur = np.where(have[idx, :, None], positions[np.maximum(rows[idx], 0)], 0.0)
    ref = np.where(s.ref_ok[idx, :, None], s.ref[idx], 0.0)
    # world → reference frame: x_ref = Rᵀ (x - t)
    aligned = np.einsum("bji,bnj->bni", r[idx], cur - t[idx][:, None, :])
    # a row off its reference place by far more than its distance varies is a wrong point
    var = np.concatenate([np.full((idx.size, 1), np.nan), s.link_var()[idx]], axis=1)
    sd = np.sqrt(np.where(np.isfinite(var), var, 0.0))
    sd[:, 0] = np.nanmin(np.where(np.isfinite(var[:, 1:]), sd[:, 1:], np.inf), axis=1)
    gate = SHAPE_GATE_SD * np.maximum(np.where(np.isfinite(sd), sd, 0.0), SHAPE_SD_FLOOR_MM)
    far = np.linalg.norm(aligned - ref, axis=2) > gate
    h, k = have[idx], s.ref_ok[idx]
    h = h & ~(far & k)
    blended = np.where((h & k)[:, :, None], (1.0 - beta) * ref + beta * aligned, s.ref[idx])
    blended = np.where((h & ~k)[:, :, None], aligned, blended)
    s.ref[idx] = blended
    s.ref_ok[idx] = k | h


def add_marker(s: Structure, m: int, window: FloatArray, subject_of: IntArray) -> None:
    """Give marker ``m`` (just acquired) candidates and statistics from ``window``
    ``(F, M, 3)``, the frames it was followed in, and enter it among its candidates' own."""
    d = np.linalg.norm(window - window[:, m : m + 1], axis=2)  # (F, M)
    finite = np.isfinite(d)
    seen = finite.sum(axis=0)
    total = np.where(finite, d, 0.0).sum(axis=0)
    mean = np.where(seen > 0, total / np.maximum(seen, 1), np.nan)
    var = np.where(finite, (d - mean) ** 2, 0.0).sum(axis=0) / np.maximum(seen, 1)
    usable = (subject_of == subject_of[m]) & (seen >= 2)
    usable[m] = False
    key = np.where(usable, mean, np.inf)
    order = np.argsort(key, kind="stable")[:CANDIDATES]
    order = order[np.isfinite(key[order])]
    s.cand[m] = -1
    s.cand[m, : order.size] = order
    s.mean[m] = np.nan
    s.var[m] = np.nan
    s.n[m] = 0.0
    s.mean[m, : order.size] = mean[order]
    s.var[m, : order.size] = var[order]
    s.n[m, : order.size] = seen[order]
    for j in order:  # a dozen candidates: enter m among each one's own where it fits
        row = s.cand[j]
        if m in row:
            continue
        free = np.flatnonzero(row < 0)
        if free.size:
            at = int(free[0])
        else:
            at = int(np.argmax(np.where(np.isfinite(s.var[j]), s.var[j], np.inf)))
            if not var[j] < s.var[j, at]:
                continue
        s.cand[j, at], s.mean[j, at], s.var[j, at], s.n[j, at] = m, mean[j], var[j], seen[j]
