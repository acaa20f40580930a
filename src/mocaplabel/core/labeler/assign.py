"""The frame's one assignment: every marker to a point or to "missing", every point to a marker
or to "ghost", at the least total cost.

Each marker's expected point is a mixture of Gaussians (mm, per-axis variance plus the
measurement's ``R``): its motion and body predictions fused (a product of the two, their
precisions added) with prior weight ``(1 - ε_m)(1 - ε_b)``; the motion prediction alone,
``(1 - ε_m) ε_b`` (the body is wrong); the body's alone, ``ε_m (1 - ε_b)`` (the motion followed
a wrong point); the motion prediction widened by a jolt, ``ε_m``; the body's widened (its
shape changed), ``ε_b``; and a point identification placed it on, when there is one. The cost
of giving point ``p`` to marker ``m`` is the negative log-likelihood ratio of "``m`` made
``p``" against "``m`` was missed and ``p`` is a ghost":

    c(m, p) = -log max_k w_k N(p; μ_k, s_k² I) - log(P_D / (1 - P_D)) + log λ

with ``P_D`` the detection probability and ``λ`` the ghost density (per mm³). The best
component stands for the sum (a max-mixture). Only pairs with ``c < 0`` can be worth taking; they
form a sparse bipartite graph, completed with a "missing" node per marker and a "ghost" node per
point, and solved exactly by one minimum-weight full matching over the whole frame (LAPJV, dense
while small, LAPJVsp above): its connected components are solved together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from mocaplabel.core.labeler.params import AssignParams
from mocaplabel.core.labeler.state import BoolArray, Prediction
from mocaplabel.core.types import FloatArray, IntArray

#: Nearest points looked at around each component's centre.
NEIGHBOURS = 4
#: Markers plus points up to which the matching is solved as a dense square problem (faster
#: there than building the sparse graph); above, sparse.
DENSE_NODES = 300
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class Component:
    """One mixture component per marker: centre ``mu`` ``(M, 3)``, per-axis variance of the
    point ``var`` ``(M,)`` (mm², measurement included), log prior weight ``logw``, ``ok``."""

    mu: FloatArray
    var: FloatArray
    logw: float
    ok: BoolArray


def components(
    motion: Prediction,
    body: Prediction | None,
    found: Prediction | None,
    r: float,
    p: AssignParams,
) -> list[Component]:
    """The mixture of each marker's predictions (see the module docstring)."""
    em, eb = p.motion_outlier, p.body_outlier
    out = []
    if motion.wide is not None:  # the marker jolted: its motion prediction, wide
        out.append(Component(motion.mu, motion.wide + r, math.log(em), motion.ok))
    if body is None or not body.ok.any():
        out.append(Component(motion.mu, motion.var + r, math.log(1 - em), motion.ok))
    else:
        both = motion.ok & body.ok
        only_m = motion.ok & ~body.ok
        only_b = body.ok & ~motion.ok
        with np.errstate(invalid="ignore", divide="ignore"):
            # product of N(x̂, S) and N(b, σ²): precision 1/S + 1/σ², mean precision-weighted
            prec = 1.0 / motion.var + 1.0 / body.var
            fused = (motion.mu / motion.var[:, None] + body.mu / body.var[:, None]) / prec[:, None]
            fused_var = 1.0 / prec
        out.append(Component(fused, fused_var + r, math.log((1 - em) * (1 - eb)), both))
        out.append(Component(motion.mu, motion.var + r, math.log((1 - em) * eb), both))
        out.append(Component(body.mu, body.var + r, math.log(em * (1 - eb)), both))
        out.append(Component(motion.mu, motion.var + r, math.log(1 - em), only_m))
        out.append(Component(body.mu, body.var + r, math.log(1 - eb), only_b))
        if body.wide is not None:  # the body roughly right, its shape changed
            out.append(Component(body.mu, body.wide + r, math.log(eb), body.ok))
    if found is not None and found.ok.any():
        out.append(Component(found.mu, found.var + r, math.log(0.5), found.ok))
    return out


def _threshold(p: AssignParams) -> float:
    """``log(P_D / (1 - P_D)) - log λ``: a pair is worth taking while its -log w N is below."""
    density = p.ghost_per_m3 * 1e-9  # per mm³
    return math.log(p.detect_prob / (1.0 - p.detect_prob)) - math.log(density)


@njit(cache=True)
def _price(
    cand: IntArray,
    points: FloatArray,
    mu: FloatArray,
    var: FloatArray,
    base: FloatArray,
    limit: float,
) -> FloatArray:
    """``(M, C)`` cost of each marker's candidate points: the least over the components ``k``
    of ``base[k] + |p - mu[k]|² / (2 var[k]) - limit`` (``inf`` where none prices it)."""
    n_comps, n_markers = base.shape
    n_points = points.shape[0]
    best = np.full(cand.shape, np.inf)
    for m in range(n_markers):
        for j in range(cand.shape[1]):
            p = cand[m, j]
            if p >= n_points:
                continue
            for k in range(n_comps):
                if not base[k, m] < np.inf:
                    continue
                d2 = 0.0
                for a in range(3):
                    d2 += (points[p, a] - mu[k, m, a]) ** 2
                cost = base[k, m] + d2 / (2.0 * var[k, m]) - limit
                if cost < best[m, j]:
                    best[m, j] = cost
    return best


def pair_costs(
    points: FloatArray, comps: Sequence[Component], p: AssignParams, tree: cKDTree | None = None
) -> tuple[IntArray, IntArray, FloatArray]:
    """The pairs ``(marker, point)`` with a negative cost, and their costs.

    Each distinct centre (motion, body, fused, found) is queried once for its
    :data:`NEIGHBOURS` nearest points within the widest gate of its components; every
    component then prices each marker's candidates, and a pair costs its best component's."""
    n_points = points.shape[0]
    empty = np.zeros(0, dtype=np.intp)
    if n_points == 0 or not comps:
        return empty, empty, np.zeros(0)
    limit = _threshold(p)
    n_markers = comps[0].mu.shape[0]
    tree = tree if tree is not None else cKDTree(points)
    k = min(NEIGHBOURS, n_points)
    # per component (rows): -log w N at the centre, and the gate (c < 0 inside it)
    mus = np.stack([c.mu for c in comps])
    variances = np.stack([c.var for c in comps])
    ok = np.stack([c.ok for c in comps])
    logw = np.array([c.logw for c in comps])
    var = np.where(ok, variances, 1.0)  # markers it does not predict are priced out below
    b = 1.5 * (_LOG_2PI + np.log(var)) - logw[:, None]
    room = limit - b
    good = ok & (room > 0)
    base = np.where(good, b, np.inf)
    radius = np.where(good, np.sqrt(2.0 * var * np.maximum(room, 0.0)), -1.0)
    grids = []
    centres: dict[int, list[int]] = {}
    for n, c in enumerate(comps):
        centres.setdefault(id(c.mu), []).append(n)
    for members in centres.values():  # a few distinct centres
        reach = radius[members].max(axis=0)
        idx = np.flatnonzero(reach > 0)
        grid = np.full((n_markers, k), n_points, dtype=np.intp)
        if idx.size:
            mu = mus[members[0], idx]
            _, near = tree.query(mu, k=k, distance_upper_bound=float(reach[idx].max()))
            grid[idx] = np.asarray(near, dtype=np.intp).reshape(idx.size, k)
        grids.append(grid)
    cand = np.sort(np.concatenate(grids, axis=1), axis=1)
    cand[:, 1:][cand[:, 1:] == cand[:, :-1]] = n_points  # each point once per marker
    # each component prices every candidate (max-mixture), compiled
    best = _price(cand, points, mus, variances, base, limit)
    rows, slot = np.nonzero((cand < n_points) & (best < 0.0))
    return rows, cand[rows, slot], best[rows, slot]


def solve(
    n_markers: int, n_points: int, rows: IntArray, cols: IntArray, cost: FloatArray
) -> tuple[IntArray, FloatArray]:
    """The least-cost assignment: ``(M,)`` point of each marker (-1: missing) and its cost.

    Rows of the matching are markers, then one "ghost" node per point; columns are points, then
    one "missing" node per marker. Marker ``m`` meets its own "missing" node, point ``p`` its own
    "ghost" node, both at cost 0; every candidate pair ``(m, p)`` costs ``c(m, p)`` and brings
    the edge "ghost of p" - "missing of m" at cost 0, so that a full matching always exists and
    its cost is the sum of the pairs taken. Weights are shifted by a constant (every full
    matching has the same number of edges), as the sparse solver wants them positive. A pair
    whose marker and point have no other candidate is taken without the solver; a small rest
    is solved densely (:data:`DENSE_NODES`).
    """
    assign = np.full(n_markers, -1, dtype=np.intp)
    taken_cost = np.zeros(n_markers)
    # a pair whose marker and point have no other candidate is its own component: taken
    # (its cost is negative, so it beats "missing" and "ghost")
    alone = (np.bincount(rows, minlength=n_markers)[rows] == 1) & (
        np.bincount(cols, minlength=n_points)[cols] == 1
    )
    assign[rows[alone]] = cols[alone]
    taken_cost[rows[alone]] = cost[alone]
    rows, cols, cost = rows[~alone], cols[~alone], cost[~alone]
    if rows.size == 0:
        return assign, taken_cost
    # only markers and points with a candidate pair take part
    mk, m_inv = np.unique(rows, return_inverse=True)
    pt, p_inv = np.unique(cols, return_inverse=True)
    nm, npt = mk.size, pt.size
    if nm + npt <= DENSE_NODES:
        # small: the same matching as a dense square problem (LAPJV), every ghost-missing
        # pair allowed at cost 0, absent pairs forbidden
        square = np.full((nm + npt, npt + nm), np.inf)
        square[m_inv, p_inv] = cost
        square[np.arange(nm), npt + np.arange(nm)] = 0.0
        square[nm + np.arange(npt), np.arange(npt)] = 0.0
        square[nm:, npt:] = 0.0
        col_of = linear_sum_assignment(square)[1]
    else:
        shift = 1.0 - min(float(cost.min()), 0.0)
        r = np.concatenate([m_inv, np.arange(nm), nm + np.arange(npt), nm + p_inv])
        c = np.concatenate([p_inv, npt + np.arange(nm), np.arange(npt), npt + m_inv])
        w = np.concatenate([cost, np.zeros(nm), np.zeros(npt), np.zeros(cost.size)]) + shift
        graph = csr_matrix((w, (r, c)), shape=(nm + npt, npt + nm))
        col_of = min_weight_full_bipartite_matching(graph)[1]
    matched = col_of[:nm]
    real = matched < npt
    assign[mk[real]] = pt[matched[real]]
    # the cost of each pair taken: look its (marker, point) key up among the candidates'
    keys = m_inv.astype(np.int64) * npt + p_inv
    order = np.argsort(keys)
    got = np.flatnonzero(real)
    where = order[np.searchsorted(keys[order], got.astype(np.int64) * npt + matched[got])]
    taken_cost[mk[got]] = cost[where]
    return assign, taken_cost


def assign_frame(
    points: FloatArray,
    comps: Sequence[Component],
    p: AssignParams,
    *,
    tree: cKDTree | None = None,
    forbid: BoolArray | None = None,
) -> tuple[IntArray, FloatArray]:
    """The frame's assignment (see :func:`solve`); ``forbid`` ``(M, P)``-indexable pairs are
    left out (a label released by verification does not come straight back)."""
    n_markers = comps[0].mu.shape[0] if comps else 0
    rows, cols, cost = pair_costs(points, comps, p, tree)
    if forbid is not None and rows.size:
        keep = ~forbid[rows, cols]
        rows, cols, cost = rows[keep], cols[keep], cost[keep]
    return solve(n_markers, points.shape[0], rows, cols, cost)
