"""Rigid neighbourhoods, learned and refined from the labeler's own tracking (Eq. 1-2).

Each marker keeps running statistics of its distance to its :data:`~.state.CANDIDATES` nearest
markers of the same subject: the mean ``D`` and variance ``A²`` of Eq. 1-2, as a running mean
at first and an exponential one with time constant ``memory_s`` once that many frames are in.
Its neighbourhood is the ``partners`` candidates whose distance varies least (sd under
``rigid_sd_mm``; the labeled first frame is each pair's first observation, and the prior on
its variance holds it rigid until motion says otherwise), chosen again every ``refresh_s`` and
whenever a partner leaves: a partner leaves the frame motion shows it is clearly loose
(:func:`drop_loose`, at :data:`MUTUAL_FACTOR` times the rigid sd), so a neighbourhood chosen
while the subject barely moved stops spanning a joint as soon as the joint bends. Its reference
shape (the marker and its partners) follows the body: each frame the measured configuration is
aligned to it (Kabsch) and blended in, row by row where a row lies within
:data:`SHAPE_GATE_SD` sds of its place, so it stays current while the
marker is hidden.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocaplabel.core.labeler.params import StructureParams
from mocaplabel.core.labeler.state import CANDIDATES, PRIOR_OBSERVATIONS, BoolArray, Structure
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
    s.statistics_changed()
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
    s.statistics_changed()
    s.built = True


def update_statistics(
    s: Structure, positions: FloatArray, measured: BoolArray, alpha: float
) -> None:
    """One frame into the pair statistics (Eq. 1-2): running mean and variance of each
    candidate pair measured at both ends, exponential with weight ``alpha`` once enough. Each
    deviation counts at most :data:`CLIP_SD` posterior sds (Huber): a wrong label moves the
    statistics little, a joint that bends widens them frame after frame. Compiled: one pass
    over the pairs."""
    _update_pairs(
        s.cand, s.n, s.mean, s.var, positions, measured, alpha, s.prior_var, PRIOR_OBSERVATIONS
    )
    s.statistics_changed()


@njit(cache=True)
def _update_pairs(
    cand: IntArray,
    count: FloatArray,
    mean: FloatArray,
    var: FloatArray,
    positions: FloatArray,
    measured: BoolArray,
    alpha: float,
    prior_var: float,
    prior_n: float,
) -> None:
    """:func:`update_statistics`, pair by pair (``count``, ``mean``, ``var`` updated in place)."""
    n_markers, n_cand = cand.shape
    for m in range(n_markers):
        if not measured[m]:
            continue
        for c in range(n_cand):
            j = cand[m, c]
            if j < 0 or not measured[j]:
                continue
            d = 0.0
            for a in range(3):
                d += (positions[j, a] - positions[m, a]) ** 2
            d = np.sqrt(d)
            n_old = count[m, c]
            v = var[m, c] if np.isfinite(var[m, c]) else 0.0
            mu = mean[m, c] if np.isfinite(mean[m, c]) else d
            n = n_old + 1.0
            w = max(alpha, 1.0 / n)
            delta = d - mu
            if n_old > 0.0:  # at most CLIP_SD posterior sds (a first observation is not clipped)
                limit = CLIP_SD * np.sqrt((n_old * v + prior_n * prior_var) / (n_old + prior_n))
                delta = min(max(delta, -limit), limit)
            mean[m, c] = mu + w * delta  # D ← D + a (d - D)
            var[m, c] = (1.0 - w) * (v + w * delta * delta)  # A² ← (1 - a)(A² + a (d - D)²)
            count[m, c] = min(n, 1e9)


def choose_partners(s: Structure, history: FloatArray, p: StructureParams) -> None:
    """Each marker's neighbourhood: up to ``partners`` candidates rigid to it (posterior sd of
    their distance at most ``rigid_sd_mm``, :meth:`~.state.Structure.posterior_var`) and nearly
    rigid to each other (:data:`MUTUAL_FACTOR`), the most rigid first. A marker whose neighbourhood
    changes gets a new reference shape from the latest frame of ``history`` ``(F, M, 3)``
    (oldest first, NaN: not measured) that measured it and three of its new partners; one
    never measured with them keeps its old neighbourhood. Compiled (numba)."""
    new, link, changed = _choose(
        s.cand, s.n, s.posterior_var(), s.partners, p.partners, p.rigid_sd_mm, MUTUAL_FACTOR
    )
    # partners no longer rigid leave at once, whether or not a new shape can be made now
    drop_loose(s, p.rigid_sd_mm)
    idx = np.flatnonzero(changed)
    if idx.size == 0:
        return
    rows = np.concatenate([idx[:, None], new[idx]], axis=1)  # the marker, then its partners
    last, have = _latest(np.ascontiguousarray(history, dtype=np.float64), rows)
    has = last >= 0
    idx, rows, last, have = idx[has], rows[has], last[has], have[has]
    if idx.size == 0:
        return
    s.partners[idx] = new[idx]
    s.link[idx] = link[idx]
    pos = history[last[:, None], np.maximum(rows, 0)]
    s.ref[idx] = np.where(have[:, :, None], pos, np.nan)
    s.ref_ok[idx] = have
    s.pose_age[idx] = np.inf  # a new reference: the remembered rotation no longer applies
    s.built = True


@njit(cache=True)
def _choose(
    cand: IntArray,
    count: FloatArray,
    post: FloatArray,
    partners: IntArray,
    k: int,
    rigid_sd_mm: float,
    mutual: float,
) -> tuple[IntArray, IntArray, BoolArray]:
    """:func:`choose_partners`' choice: each marker's new partners ``(M, k)`` and their slots
    in ``cand``, and whether they differ (as sets) from ``partners``."""
    n_markers, n_cand = cand.shape
    sd = np.sqrt(post)
    usable = np.zeros((n_markers, n_cand), dtype=np.bool_)
    loose = np.zeros((n_markers, n_cand), dtype=np.bool_)
    for m in range(n_markers):
        for c in range(n_cand):
            known = cand[m, c] >= 0 and count[m, c] >= 1
            usable[m, c] = known and sd[m, c] <= rigid_sd_mm
            loose[m, c] = known and sd[m, c] <= mutual * rigid_sd_mm
    # pairs known (nearly) rigid both ways
    rigid = np.zeros((n_markers, n_markers), dtype=np.bool_)
    for m in range(n_markers):
        for c in range(n_cand):
            if loose[m, c]:
                rigid[m, cand[m, c]] = True
    for m in range(n_markers):
        for c in range(n_cand):
            q = cand[m, c]
            if loose[m, c] and not rigid[q, m]:
                rigid[m, q] = False
    new = np.full((n_markers, k), -1, dtype=np.intp)
    link = np.full((n_markers, k), -1, dtype=np.intp)
    changed = np.zeros(n_markers, dtype=np.bool_)
    order = np.empty(n_cand, dtype=np.intp)
    key = np.empty(n_cand)
    mine = np.empty(k, dtype=np.intp)
    theirs = np.empty(k, dtype=np.intp)
    for m in range(n_markers):
        # the candidates by their sd, the most rigid first (stable: ties in slot order)
        for c in range(n_cand):
            key[c] = sd[m, c] if usable[m, c] else np.inf
            i = c
            while i > 0 and key[order[i - 1]] > key[c]:
                order[i] = order[i - 1]
                i -= 1
            order[i] = c
        # greedily: a candidate joins if it is (nearly) rigid, both ways, to the partners
        # already in (the pose fit takes the whole neighbourhood as one rigid body)
        n = 0
        for i in range(n_cand):
            slot = order[i]
            c = cand[m, slot]
            if not usable[m, slot] or n >= k:
                continue
            fits = True
            for j in range(n):
                if not rigid[new[m, j], c]:
                    fits = False
                    break
            if fits:
                new[m, n] = c
                link[m, n] = slot
                n += 1
        # compare as sets: the same partners in another order keep their reference rows
        for j in range(k):  # insertion sorts of a few
            a, b = new[m, j], partners[m, j]
            i = j
            while i > 0 and mine[i - 1] > a:
                mine[i] = mine[i - 1]
                i -= 1
            mine[i] = a
            i = j
            while i > 0 and theirs[i - 1] > b:
                theirs[i] = theirs[i - 1]
                i -= 1
            theirs[i] = b
        for j in range(k):
            if mine[j] != theirs[j]:
                changed[m] = True
    return new, link, changed


@njit(cache=True)
def _latest(history: FloatArray, rows: IntArray) -> tuple[IntArray, BoolArray]:
    """For each row of markers (the marker, then its partners; -1: none), the latest frame of
    ``history`` that measured the marker and three of them (-1: none) and which it measured."""
    n_frames = history.shape[0]
    n, width = rows.shape
    last = np.full(n, -1, dtype=np.intp)
    have = np.zeros((n, width), dtype=np.bool_)
    seen = np.empty(width, dtype=np.bool_)
    for i in range(n):
        for f in range(n_frames - 1, -1, -1):
            count = 0
            for j in range(width):
                q = rows[i, j]
                seen[j] = q >= 0
                if q >= 0:
                    for a in range(3):
                        seen[j] = seen[j] and np.isfinite(history[f, q, a])
                if j > 0 and seen[j]:
                    count += 1
            if seen[0] and count >= 3:
                last[i] = f
                for j in range(width):
                    have[i, j] = seen[j]
                break
    return last, have


def drop_loose(s: Structure, rigid_sd_mm: float) -> IntArray:
    """Partners whose distance to their marker is no longer rigid (posterior sd over
    ``rigid_sd_mm``) leave its neighbourhood; the markers that lost one. The labeler runs it
    every frame at :data:`MUTUAL_FACTOR` times its rigid sd (clearly loose: a neighbourhood
    chosen on the first frame's prior alone spans a joint the moment the joint bends, long
    before the next choice of partners), and each choice of partners at the rigid sd.
    Compiled (numba)."""
    return _drop_loose(s.partners, s.link, s.ref_ok, s.posterior_var(), rigid_sd_mm**2)


@njit(cache=True)
def _drop_loose(
    partners: IntArray, link: IntArray, ref_ok: BoolArray, post: FloatArray, most: float
) -> IntArray:
    """:func:`drop_loose` in place; the markers that lost a partner."""
    n_markers, k = partners.shape
    lost = np.zeros(n_markers, dtype=np.bool_)
    for m in range(n_markers):
        for j in range(k):
            if partners[m, j] < 0:
                continue
            if not (link[m, j] >= 0 and post[m, max(link[m, j], 0)] <= most):
                partners[m, j] = -1
                link[m, j] = -1
                ref_ok[m, j + 1] = False
                lost[m] = True
    return np.flatnonzero(lost)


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
    ``fitted``) is brought back to its reference frame by that pose, ``x_ref = Rᵀ (x - t)``,
    then its measured rows move the reference rows towards them (unknown rows are set). A row
    off its place by more than :data:`SHAPE_GATE_SD` sds of its distance to the marker (the
    marker's own row: its steadiest partner's; at least :data:`SHAPE_SD_FLOOR_MM`) is a wrong
    point and left out. Compiled: one pass over the neighbourhoods."""
    _blend_shapes(
        s.partners, s.link_var(), s.ref, s.ref_ok, r, t, fitted, positions, measured, beta
    )


@njit(cache=True)
def _blend_shapes(
    partners: IntArray,
    link_var: FloatArray,
    ref: FloatArray,
    ref_ok: BoolArray,
    r: FloatArray,
    t: FloatArray,
    fitted: BoolArray,
    positions: FloatArray,
    measured: BoolArray,
    beta: float,
) -> None:
    """:func:`update_shapes`, neighbourhood by neighbourhood (``ref``, ``ref_ok`` in place)."""
    n_markers, k = partners.shape
    aligned = np.empty(3)
    for m in range(n_markers):
        if not fitted[m]:
            continue
        steadiest = np.inf
        for j in range(k):
            if np.isfinite(link_var[m, j]):
                steadiest = min(steadiest, np.sqrt(link_var[m, j]))
        for row in range(k + 1):
            who = m if row == 0 else partners[m, row - 1]
            if who < 0 or not measured[who]:
                continue
            for a in range(3):  # world → reference frame: x_ref = Rᵀ (x - t)
                aligned[a] = 0.0
                for b in range(3):
                    aligned[a] += r[m, b, a] * (positions[who, b] - t[m, b])
            if ref_ok[m, row]:
                sd = steadiest if row == 0 else np.sqrt(link_var[m, row - 1])
                sd = sd if np.isfinite(sd) else 0.0
                gate = SHAPE_GATE_SD * max(sd, SHAPE_SD_FLOOR_MM)
                off = 0.0
                for a in range(3):
                    off += (aligned[a] - ref[m, row, a]) ** 2
                if np.sqrt(off) > gate:
                    continue
                for a in range(3):
                    ref[m, row, a] = (1.0 - beta) * ref[m, row, a] + beta * aligned[a]
            else:
                for a in range(3):
                    ref[m, row, a] = aligned[a]
                ref_ok[m, row] = True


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
    s.statistics_changed()
