"""Fitting rigid bodies: the paper's Algorithm 1, with Eq. 5 scoring, vectorised.

Every body's exhaustive search is done at once: all candidate assignments of all bodies are
enumerated as rows of one array, and each row's Eq. 5 score is a sum of per-link values gathered
from small per-body link tables. Algorithm 1's loop then never re-scores anything: removing a
fixed body's points from another body's candidate sets only *invalidates* rows, so "search the
changed bodies again" is a masked segment maximum. Bodies whose best row is untouched by the
bodies fixed before them are fixed in the same pass, in order of score — the result is exactly
that of fixing them one per iteration, since scores only fall as candidates are removed.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class FitParams:
    """Parameters of the search.

    ``unassigned_z``: a link with an unassigned end scores as a link whose distance is off by this
    many deviations (the paper's "large constant" ``D'`` is ``unassigned_z = ∞``, i.e. 0). A finite
    value makes leaving a marker unassigned better than taking a point that fits worse than that,
    so ghosts and very noisy points stay unlabeled. ``motion_weight`` adds the motion cue as a
    tie-breaker: each assigned marker adds ``motion_weight · exp(-m²/2)`` (``m`` its Mahalanobis
    distance) before the division by ``N``. ``max_combinations`` bounds one body's search: beyond
    it the worst candidates of its markers are dropped (the paper's "best K").

    ``tie_z``: where distances cannot tell assignments apart, the motion model has its say.
    Among a body's assignments with as many markers as its Eq. 5 best and every measured link
    within ``tie_z`` deviations of ``D`` (the best one too), the one of largest joint Gaussian
    log-likelihood ``-Σ z²/2 - Σ m²/2`` (links' deviations, markers' Mahalanobis distances) is
    taken. Eq. 5's bounded sum barely moves between such rows: one visible link of a
    near-equilateral triangle of wrist and finger markers fits either label (``z`` 0.14 against
    0.55) while the motion model is sure (``m²`` 3.6 against 16.5). 0 turns the rule off (Eq. 5
    alone, the paper).
    """

    unassigned_z: float = 3.0
    motion_weight: float = 0.02
    max_combinations: int = 4096
    tie_z: float = 2.0

    @property
    def unassigned_value(self) -> float:
        return float(np.exp(-0.5 * self.unassigned_z**2)) if np.isfinite(self.unassigned_z) else 0.0


@dataclass(frozen=True, eq=False)
class BodySet:
    """Rigid bodies as a padded table: ``markers[b, s]`` is the marker in slot ``s`` (-1 = none)."""

    markers: IntArray
    pair_i: IntArray
    pair_j: IntArray

    @classmethod
    def from_lists(cls, bodies: list[IntArray]) -> BodySet:
        if not bodies:
            raise InputError("at least one rigid body is needed")
        n_max = max(len(b) for b in bodies)
        if n_max > 8:
            raise InputError(f"rigid bodies have at most 8 markers, got {n_max}")
        table = np.full((len(bodies), n_max), -1, dtype=np.intp)
        for k, b in enumerate(bodies):
            table[k, : len(b)] = b
        pi, pj = np.triu_indices(n_max, 1)
        return cls(table, pi.astype(np.intp), pj.astype(np.intp))

    @property
    def n_bodies(self) -> int:
        return int(self.markers.shape[0])

    @property
    def sizes(self) -> IntArray:
        return (self.markers >= 0).sum(axis=1)

    @property
    def pair_valid(self) -> BoolArray:
        """``(B, pairs)``: both slots of the pair hold a marker."""
        return (self.markers[:, self.pair_i] >= 0) & (self.markers[:, self.pair_j] >= 0)

    @property
    def n_links(self) -> FloatArray:
        """``N`` of Eq. 5: the number of links of each body."""
        s = self.sizes
        return np.maximum(s * (s - 1) / 2.0, 1.0)

    def lists(self) -> list[IntArray]:
        return [row[row >= 0] for row in self.markers]


@dataclass(frozen=True, eq=False)
class FitResult:
    """Outcome of Algorithm 1 for one frame."""

    assign: IntArray  #: ``(M,)`` point taken by each marker, -1 none
    marker_score: FloatArray  #: ``(M,)`` score of the body that assigned the marker (0 if none)
    body_score: FloatArray  #: ``(B,)`` score of each body's fixed assignment (Eq. 5)
    body_points: IntArray  #: ``(B, n_max)`` point of each slot in the fixed assignment
    n_combinations: int  #: rows enumerated over all bodies
    n_passes: int  #: passes of the fixing loop


@functools.lru_cache(maxsize=4096)
def _combo_table(options: tuple[int, ...]) -> IntArray:
    """All choices for slots with ``options[s]`` choices each (0 = unassigned), product order."""
    grid = np.indices(options, dtype=np.intp).reshape(len(options), -1).T
    grid.setflags(write=False)
    return grid


def cap_candidates(bodies: BodySet, cand: IntArray, max_combinations: int) -> IntArray:
    """Drop the worst candidates of markers in bodies whose search would exceed the cap.

    ``cand`` is ``(M, K)`` with candidates in order of preference and -1 for none. The same
    capped sets feed every body (candidates are per marker).
    """
    cand = cand.copy()
    counts = (cand >= 0).sum(axis=1)
    table = bodies.markers
    opts = np.where(table >= 0, counts[np.maximum(table, 0)] + 1, 1)
    over = np.flatnonzero(np.prod(opts.astype(np.float64), axis=1) > max_combinations)
    for b in over:  # rare: only bodies in a crowd
        row = table[b][table[b] >= 0]
        while np.prod((counts[row] + 1).astype(np.float64)) > max_combinations:
            worst = row[np.argmax(counts[row])]
            counts[worst] -= 1
            cand[worst, counts[worst]] = -1
    return cand


def fit_rigid_bodies(
    bodies: BodySet,
    mean: FloatArray,
    sd: FloatArray,
    points: FloatArray,
    cand: IntArray,
    cand_m2: FloatArray,
    params: FitParams = FitParams(),
) -> FitResult:
    """Algorithm 1: label the frame's ``points`` by fitting all rigid bodies.

    ``mean``/``sd`` are ``(B, pairs)`` link distances ``D`` and deviations ``A`` (Eq. 1-2) in the
    order of ``bodies.pair_i/pair_j``; ``cand`` ``(M, K)`` each marker's candidate points (best
    first, then -1 = none: only a row's first ``(cand >= 0).sum()`` entries are read) and
    ``cand_m2`` their squared Mahalanobis distances.
    """
    n_markers, k = cand.shape
    b_count, n_max = bodies.markers.shape
    table = bodies.markers
    slot_marker = np.maximum(table, 0)
    real = table >= 0

    # --- per-marker candidate positions, slot 0 = unassigned --------------------------------
    cidx = np.concatenate([np.full((n_markers, 1), -1, dtype=np.intp), cand], axis=1)
    cpos = np.full((n_markers, k + 1, 3), np.nan)
    has = cidx >= 0
    cpos[has] = points[cidx[has]]
    unary = np.zeros((n_markers, k + 1))
    unary[:, 1:] = np.where(cand >= 0, params.motion_weight * np.exp(-0.5 * cand_m2), 0.0)
    loglik = np.zeros((n_markers, k + 1))  # motion log-likelihood of each choice (ties)
    loglik[:, 1:] = np.where(cand >= 0, -0.5 * cand_m2, -np.inf)

    # --- enumerate every body's assignments (the exhaustive search, all bodies at once) ------
    counts = (cand >= 0).sum(axis=1)
    opts = np.where(real, counts[slot_marker] + 1, 1)
    tables = [_combo_table(tuple(row)) for row in opts.tolist()]
    sizes = np.array([t.shape[0] for t in tables], dtype=np.intp)
    choice = np.concatenate(tables, axis=0)  # (C, n_max)
    body_of = np.repeat(np.arange(b_count, dtype=np.intp), sizes)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.intp)

    # --- each row's links: the Eq. 5 term of every pair of its choices ------------------------
    # (gathers by flat index: (marker, choice) -> marker·(K+1) + choice)
    width = k + 1
    ci = choice[:, bodies.pair_i]  # (C, pairs) choice of each link's ends
    cj = choice[:, bodies.pair_j]
    fi = slot_marker[:, bodies.pair_i][body_of] * width + ci
    fj = slot_marker[:, bodies.pair_j][body_of] * width + cj
    flat_pos = cpos.reshape(-1, 3)
    diff = np.take(flat_pos, fi, axis=0) - np.take(flat_pos, fj, axis=0)  # (C, pairs, 3)
    dprime = np.sqrt((diff**2).sum(axis=2))  # D'_r(i, j)
    open_end = np.isnan(dprime)
    m_row = mean[body_of]
    a = sd[body_of]
    # (NaN kept out of exp: it takes a slow path there)
    off = np.where(open_end, 0.0, m_row - dprime)
    row_links = np.exp(-(off**2) / (2.0 * a * a))  # Eq. 5 term
    row_links[open_end] = params.unassigned_value
    pv_row = bodies.pair_valid[body_of]
    row_links[~pv_row] = 0.0
    flat_idx = cidx.ravel()
    pi_, pj_ = flat_idx[fi], flat_idx[fj]
    clash = (pi_ == pj_) & (pi_ >= 0) & pv_row  # one point for two markers of a body: no
    row_slot = slot_marker[body_of] * width + choice  # (C, n_max) flat (marker, choice)
    real_row = real[body_of]
    score = row_links.sum(axis=1)
    score += np.where(real_row, unary.ravel()[row_slot], 0.0).sum(axis=1)
    score /= bodies.n_links[body_of]  # Eq. 5: divide by N
    valid = ~clash.any(axis=1)
    tie = params.tie_z > 0
    if tie:
        chosen_m = real_row & (choice > 0)
        n_chosen = chosen_m.sum(axis=1)
        measured_link = pv_row & (ci > 0) & (cj > 0)
        # every measured link within tie_z deviations: exp(-z²/2) >= exp(-tie_z²/2)
        fits = ~(measured_link & (row_links < np.exp(-0.5 * params.tie_z**2))).any(axis=1)
        row_ll = np.where(chosen_m, loglik.ravel()[row_slot], 0.0).sum(axis=1)
        # joint Gaussian log-likelihood of the row: -Σ z²/2 over its measured links (the log of
        # their Eq. 5 terms) and -Σ m²/2 over its markers (Eq. 4's innovation)
        row_ll += np.where(measured_link, np.log(np.maximum(row_links, 1e-300)), 0.0).sum(axis=1)

    combo_m = np.where(real_row, table[body_of], -1)
    combo_p = np.where(real_row, flat_idx[row_slot], -1)

    # --- Algorithm 1 loop ----------------------------------------------------------------------
    assign = np.full(n_markers, -1, dtype=np.intp)
    marker_score = np.zeros(n_markers)
    owner = np.full(points.shape[0] + 1, -1, dtype=np.intp)  # last entry absorbs index -1
    satisfied = np.zeros(b_count, dtype=bool)
    body_score = np.zeros(b_count)
    body_points = np.full((b_count, n_max), -1, dtype=np.intp)
    passes = 0
    neg = -np.inf
    while not satisfied.all():
        passes += 1
        masked = np.where(valid & ~satisfied[body_of], score, neg)
        segmax = np.maximum.reduceat(masked, starts)
        hit = np.flatnonzero((masked == segmax[body_of]) & np.isfinite(masked))
        best = np.full(b_count, -1, dtype=np.intp)
        best[body_of[hit[::-1]]] = hit[::-1]  # first (lowest) row of each body's maximum
        eq5_best = best
        if tie:
            best = _motion_ties(masked, best, body_of, starts, n_chosen, fits, row_ll)
        todo = np.flatnonzero(~satisfied)
        todo = todo[np.lexsort((todo, -segmax[todo]))]  # argmax order, ties to the lower body
        # Fix the bodies in that order until one whose choice (or its Eq. 5 best, which sets
        # the ties) lost a point to the bodies fixed before it in this pass: all at once. A
        # choice loses a point when one of its points went to another marker before it, or
        # one of its markers (shared with an earlier body) got another point or none.
        n_todo = todo.size
        pos = np.arange(n_todo)
        rows_t = best[todo]
        has_row = rows_t >= 0
        rows_0 = np.maximum(rows_t, 0)
        t_m, t_p = combo_m[rows_0], combo_p[rows_0]  # (T, n_max)
        gives = has_row[:, None] & (t_m >= 0) & (t_p >= 0)  # the assignments fixing makes
        g_pos = np.broadcast_to(pos[:, None], t_m.shape)[gives]
        g_m, g_p = t_m[gives], t_p[gives]
        # the first body (in order) to give each point, and each marker, and what it gave
        first_p = np.full(owner.size, n_todo, dtype=np.intp)
        np.minimum.at(first_p, g_p, g_pos)
        first_m = np.full(n_markers, n_todo, dtype=np.intp)
        np.minimum.at(first_m, g_m, g_pos)
        p_marker = np.full(owner.size, -1, dtype=np.intp)
        at = g_pos == first_p[g_p]
        p_marker[g_p[at]] = g_m[at]
        m_point = np.full(n_markers, -1, dtype=np.intp)
        at = g_pos == first_m[g_m]
        m_point[g_m[at]] = g_p[at]
        stop = n_todo
        for rows_c in (rows_t, eq5_best[todo]):
            check = has_row & (rows_c >= 0)
            c_m, c_p = combo_m[np.maximum(rows_c, 0)], combo_p[np.maximum(rows_c, 0)]
            slots = check[:, None] & (c_m >= 0)
            c_pos = np.broadcast_to(pos[:, None], c_m.shape)[slots]
            c_m, c_p = c_m[slots], c_p[slots]
            c_pt = np.maximum(c_p, 0)
            lost = (c_p >= 0) & (first_p[c_pt] < c_pos) & (p_marker[c_pt] != c_m)
            lost |= (first_m[c_m] < c_pos) & (m_point[c_m] != c_p)
            if lost.any():
                stop = min(stop, int(c_pos[lost].min()))
        done = todo[:stop]
        satisfied[done] = True
        fixed = has_row[:stop]
        body_score[done[fixed]] = score[rows_t[:stop][fixed]]
        body_points[done[fixed]] = combo_p[rows_t[:stop][fixed]]
        now = g_pos < stop
        assign[g_m[now]] = g_p[now]
        owner[g_p[now]] = g_m[now]
        np.maximum.at(marker_score, g_m[now], score[rows_t[g_pos[now]]])
        if satisfied.all():
            break
        # Lines 14-17: remove the fixed points from the other bodies' candidate sets, and tie
        # markers shared with a fixed body to the point that body gave them.
        taken = (combo_p >= 0) & (owner[combo_p] >= 0) & (owner[combo_p] != combo_m)
        am = np.where(combo_m >= 0, assign[np.maximum(combo_m, 0)], -1)
        forced = (combo_m >= 0) & (am >= 0) & (combo_p != am)
        valid &= ~(taken | forced).any(axis=1)
    return FitResult(
        assign=assign,
        marker_score=marker_score,
        body_score=body_score,
        body_points=body_points,
        n_combinations=int(choice.shape[0]),
        n_passes=passes,
    )


def _motion_ties(
    masked: FloatArray,
    best: IntArray,
    body_of: IntArray,
    starts: IntArray,
    n_chosen: IntArray,
    fits: BoolArray,
    row_ll: FloatArray,
) -> IntArray:
    """Per body, the row the motion model prefers among those distances cannot tell apart.

    Rows tie with the body's Eq. 5 best when they assign as many markers and every measured link
    of both fits ``D`` within ``tie_z`` deviations (``fits``); of those the first with the largest
    joint (links and motion) log-likelihood ``row_ll`` wins. Bodies without a valid row keep -1.
    """
    has = best >= 0
    ref = np.maximum(best, 0)[body_of]
    tied = np.isfinite(masked) & fits & (n_chosen == n_chosen[ref]) & fits[ref] & has[body_of]
    key = np.where(tied, row_ll, -np.inf)
    keymax = np.maximum.reduceat(key, starts)
    hit = np.flatnonzero(tied & (key == keymax[body_of]))
    out = best.copy()
    out[body_of[hit[::-1]]] = hit[::-1]
    return out
