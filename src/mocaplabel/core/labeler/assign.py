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
        both, only_m, only_b, fused, fused_var, motion_var, body_var = _fuse(
            motion.mu, motion.var, motion.ok, body.mu, body.var, body.ok, float(r)
        )
        out.append(Component(fused, fused_var, math.log((1 - em) * (1 - eb)), both))
        out.append(Component(motion.mu, motion_var, math.log((1 - em) * eb), both))
        out.append(Component(body.mu, body_var, math.log(em * (1 - eb)), both))
        out.append(Component(motion.mu, motion_var, math.log(1 - em), only_m))
        out.append(Component(body.mu, body_var, math.log(1 - eb), only_b))
        if body.wide is not None:  # the body roughly right, its shape changed
            out.append(Component(body.mu, body.wide + r, math.log(eb), body.ok))
    if found is not None and found.ok.any():
        out.append(Component(found.mu, found.var + r, math.log(0.5), found.ok))
    return out


@njit(cache=True, error_model="numpy")
def _fuse(
    motion_mu: FloatArray,
    motion_var: FloatArray,
    motion_ok: BoolArray,
    body_mu: FloatArray,
    body_var: FloatArray,
    body_ok: BoolArray,
    r: float,
) -> tuple[BoolArray, BoolArray, BoolArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`components`' markers with both predictions, motion's only and body's only, and
    the product of ``N(x̂, S)`` and ``N(b, σ²)``: precision ``1/S + 1/σ²``, mean
    precision-weighted; the variances of the point (``r`` added) of it, of motion and of body."""
    n = motion_var.shape[0]
    both = np.empty(n, dtype=np.bool_)
    only_m = np.empty(n, dtype=np.bool_)
    only_b = np.empty(n, dtype=np.bool_)
    fused = np.empty((n, 3))
    fused_var = np.empty(n)
    m_var = np.empty(n)
    b_var = np.empty(n)
    for m in range(n):
        both[m] = motion_ok[m] and body_ok[m]
        only_m[m] = motion_ok[m] and not body_ok[m]
        only_b[m] = body_ok[m] and not motion_ok[m]
        prec = 1.0 / motion_var[m] + 1.0 / body_var[m]
        for a in range(3):
            fused[m, a] = (motion_mu[m, a] / motion_var[m] + body_mu[m, a] / body_var[m]) / prec
        fused_var[m] = 1.0 / prec + r
        m_var[m] = motion_var[m] + r
        b_var[m] = body_var[m] + r
    return both, only_m, only_b, fused, fused_var, m_var, b_var


def _threshold(p: AssignParams) -> float:
    """``log(P_D / (1 - P_D)) - log λ``: a pair is worth taking while its -log w N is below."""
    density = p.ghost_per_m3 * 1e-9  # per mm³
    return math.log(p.detect_prob / (1.0 - p.detect_prob)) - math.log(density)


@njit(cache=True, inline="always")
def _nearest(
    swept: FloatArray,
    order: IntArray,
    axes: IntArray,
    centre: FloatArray,
    bound: float,
    out: IntArray,
    best: FloatArray,
) -> None:
    """The ``len(out)`` points nearest to ``centre`` closer than ``bound`` (as ``cKDTree.query``
    with ``distance_upper_bound``: squared distances summed axis by axis, strictly below
    ``bound²``), into ``out`` (the number of points where fewer; ``best``: room for their
    squared distances). ``swept`` ``(3, P)``: the points' coordinates sorted along ``axes[0]``
    (point ``order[s]`` at column ``s``): only the slab within ``bound`` of the centre along it
    is looked at, and a point already that far along ``axes[1]`` is passed over (its squared
    distance cannot be smaller)."""
    n_points = swept.shape[1]
    k = out.shape[0]
    limit = bound * bound
    for j in range(k):
        out[j] = n_points
        best[j] = np.inf
    a0, a1 = axes[0], axes[1]
    keys = swept[a0]
    # a slab a little wider than the bound: the squared-distance test alone decides
    reach = bound * (1.0 + 1e-9) + 1e-9
    s = np.searchsorted(keys, centre[a0] - reach)
    hi_key = centre[a0] + reach
    c0, c1, c2 = centre[0], centre[1], centre[2]
    while s < n_points and keys[s] <= hi_key:
        if (centre[a1] - swept[a1, s]) ** 2 < limit:
            d2 = (c0 - swept[0, s]) ** 2
            d2 += (c1 - swept[1, s]) ** 2
            d2 += (c2 - swept[2, s]) ** 2
            if d2 < limit and d2 < best[k - 1]:
                p = order[s]
                j = k - 1
                while j > 0 and (best[j - 1] > d2 or (best[j - 1] == d2 and out[j - 1] > p)):
                    best[j] = best[j - 1]
                    out[j] = out[j - 1]
                    j -= 1
                best[j] = d2
                out[j] = p
        s += 1


@njit(cache=True)
def _pairs(
    points: FloatArray,
    mu: FloatArray,
    var: FloatArray,
    log_var: FloatArray,
    ok: BoolArray,
    logw: FloatArray,
    group: IntArray,
    n_groups: int,
    limit: float,
    k: int,
) -> tuple[IntArray, IntArray, FloatArray]:
    """:func:`pair_costs` after its inputs are stacked: ``mu`` ``(C, M, 3)``, ``var``,
    ``log_var`` (the log of ``var`` where ``ok``, else 0), ``ok`` ``(C, M)``, ``logw`` ``(C,)``,
    ``group`` ``(C,)`` the distinct centre each component shares (numbered in order).

    Per component and marker: the cost at the centre ``b = 1.5 (log 2π + log s²) - log w``
    and its gate (the pair is worth taking inside ``sqrt(2 s² (limit - b))``); per distinct
    centre, the :data:`NEIGHBOURS` nearest points within the widest gate of its components
    (every marker of that centre the same bound: the widest of all); then every component
    prices each marker's candidates (max-mixture), and the pairs of negative cost come out
    marker by marker, point by point."""
    n_comps, n_markers = var.shape
    n_points = points.shape[0]
    base = np.full((n_comps, n_markers), np.inf)
    radius = np.full((n_comps, n_markers), -1.0)
    for c in range(n_comps):
        for m in range(n_markers):
            v = var[c, m] if ok[c, m] else 1.0
            b = 1.5 * (_LOG_2PI + log_var[c, m]) - logw[c]
            room = limit - b
            if ok[c, m] and room > 0:
                base[c, m] = b
                radius[c, m] = np.sqrt(2.0 * v * room)
    # the points sorted along the axis they spread most on (then the next), for the sweeps
    spread = np.empty(3)
    for a in range(3):
        lo, hi = np.inf, -np.inf
        for p in range(n_points):
            lo = min(lo, points[p, a])
            hi = max(hi, points[p, a])
        spread[a] = hi - lo
    axes = np.argsort(-spread)
    order = np.argsort(points[:, axes[0]])
    swept = np.empty((3, n_points))
    for s in range(n_points):
        for a in range(3):
            swept[a, s] = points[order[s], a]
    cand = np.full((n_markers, n_groups * k), n_points, dtype=np.intp)
    reach = np.empty(n_markers)
    best = np.empty(k)
    for g in range(n_groups):
        first = -1
        for c in range(n_comps):
            if group[c] == g:
                first = c if first < 0 else first
        bound = -np.inf
        for m in range(n_markers):
            reach[m] = -np.inf
            for c in range(n_comps):
                if group[c] == g:
                    reach[m] = max(reach[m], radius[c, m])
            if reach[m] > 0:
                bound = max(bound, reach[m])
        for m in range(n_markers):
            if reach[m] > 0:
                near = cand[m, g * k : (g + 1) * k]
                _nearest(swept, order, axes, mu[first, m], bound, near, best)
    rows = np.empty(n_markers * n_groups * k, dtype=np.intp)
    cols = np.empty_like(rows)
    cost = np.empty(rows.size)
    n_out = 0
    width = n_groups * k
    row = np.empty(width, dtype=np.intp)
    for m in range(n_markers):
        for j in range(width):  # the candidates in order (insertion: a dozen at most)
            p = cand[m, j]
            i = j
            while i > 0 and row[i - 1] > p:
                row[i] = row[i - 1]
                i -= 1
            row[i] = p
        for j in range(width):
            p = row[j]
            if p >= n_points or (j > 0 and row[j - 1] == p):
                continue  # each point once per marker
            least = np.inf
            for c in range(n_comps):
                if not base[c, m] < np.inf:
                    continue
                d2 = 0.0
                for a in range(3):
                    d2 += (points[p, a] - mu[c, m, a]) ** 2
                price = base[c, m] + d2 / (2.0 * var[c, m]) - limit
                if price < least:
                    least = price
            if least < 0.0:
                rows[n_out] = m
                cols[n_out] = p
                cost[n_out] = least
                n_out += 1
    return rows[:n_out], cols[:n_out], cost[:n_out]


def pair_costs(
    points: FloatArray, comps: Sequence[Component], p: AssignParams, tree: cKDTree | None = None
) -> tuple[IntArray, IntArray, FloatArray]:
    """The pairs ``(marker, point)`` with a negative cost, and their costs.

    Each distinct centre (motion, body, fused, found) is searched once for its
    :data:`NEIGHBOURS` nearest points within the widest gate of its components; every
    component then prices each marker's candidates, and a pair costs its best component's.
    Compiled (numba), the search a sweep along the points' widest axis; ``tree`` is not
    needed (accepted for callers that have one)."""
    n_points = points.shape[0]
    empty = np.zeros(0, dtype=np.intp)
    if n_points == 0 or not comps:
        return empty, empty, np.zeros(0)
    mus = np.stack([c.mu for c in comps])
    variances = np.stack([c.var for c in comps])
    ok = np.stack([c.ok for c in comps])
    logw = np.array([c.logw for c in comps])
    log_var = np.log(np.where(ok, variances, 1.0))  # numpy's log, as the costs always had
    centres: dict[int, int] = {}
    group = np.array([centres.setdefault(id(c.mu), len(centres)) for c in comps], dtype=np.intp)
    return _pairs(
        np.ascontiguousarray(points, dtype=np.float64),
        mus,
        variances,
        log_var,
        ok,
        logw,
        group,
        len(centres),
        _threshold(p),
        min(NEIGHBOURS, n_points),
    )


@njit(cache=True)
def _split(
    n_markers: int, n_points: int, rows: IntArray, cols: IntArray, cost: FloatArray
) -> tuple[IntArray, FloatArray, IntArray, IntArray, IntArray, IntArray, FloatArray]:
    """:func:`solve`'s bookkeeping: the pairs whose marker and point have no other candidate
    taken (``assign``, ``taken_cost``); the rest's markers ``mk`` and points ``pt`` (sorted, as
    ``np.unique``), each pair's rows in them (``m_inv``, ``p_inv``) and its ``cost``."""
    assign = np.full(n_markers, -1, dtype=np.intp)
    taken_cost = np.zeros(n_markers)
    per_marker = np.zeros(n_markers, dtype=np.intp)
    per_point = np.zeros(n_points, dtype=np.intp)
    for i in range(rows.shape[0]):
        per_marker[rows[i]] += 1
        per_point[cols[i]] += 1
    n_rest = 0
    for i in range(rows.shape[0]):
        if per_marker[rows[i]] == 1 and per_point[cols[i]] == 1:
            assign[rows[i]] = cols[i]
            taken_cost[rows[i]] = cost[i]
        else:
            n_rest += 1
    # only markers and points with a pair left take part, in order
    m_at = np.full(n_markers, -1, dtype=np.intp)
    p_at = np.full(n_points, -1, dtype=np.intp)
    for i in range(rows.shape[0]):
        if not (per_marker[rows[i]] == 1 and per_point[cols[i]] == 1):
            m_at[rows[i]] = 0
            p_at[cols[i]] = 0
    nm = 0
    for m in range(n_markers):
        if m_at[m] == 0:
            m_at[m] = nm
            nm += 1
    npt = 0
    for p in range(n_points):
        if p_at[p] == 0:
            p_at[p] = npt
            npt += 1
    mk = np.empty(nm, dtype=np.intp)
    pt = np.empty(npt, dtype=np.intp)
    for m in range(n_markers):
        if m_at[m] >= 0:
            mk[m_at[m]] = m
    for p in range(n_points):
        if p_at[p] >= 0:
            pt[p_at[p]] = p
    m_inv = np.empty(n_rest, dtype=np.intp)
    p_inv = np.empty(n_rest, dtype=np.intp)
    rest = np.empty(n_rest)
    j = 0
    for i in range(rows.shape[0]):
        if not (per_marker[rows[i]] == 1 and per_point[cols[i]] == 1):
            m_inv[j] = m_at[rows[i]]
            p_inv[j] = p_at[cols[i]]
            rest[j] = cost[i]
            j += 1
    return assign, taken_cost, mk, pt, m_inv, p_inv, rest


@njit(cache=True)
def _square(nm: int, npt: int, m_inv: IntArray, p_inv: IntArray, cost: FloatArray) -> FloatArray:
    """The dense square problem of :func:`solve`: markers then ghosts (rows), points then
    missing (columns); absent pairs forbidden (inf), each node's own null and every
    ghost-missing pair at cost 0."""
    square = np.full((nm + npt, npt + nm), np.inf)
    for i in range(m_inv.shape[0]):
        square[m_inv[i], p_inv[i]] = cost[i]
    for m in range(nm):
        square[m, npt + m] = 0.0
    for p in range(npt):
        square[nm + p, p] = 0.0
    for r in range(nm, nm + npt):
        for c in range(npt, npt + nm):
            square[r, c] = 0.0
    return square


@njit(cache=True)
def _take(
    assign: IntArray,
    taken_cost: FloatArray,
    mk: IntArray,
    pt: IntArray,
    m_inv: IntArray,
    p_inv: IntArray,
    cost: FloatArray,
    col_of: IntArray,
) -> None:
    """The matching's pairs (``col_of``: each row's column) into ``assign`` and their costs."""
    npt = pt.shape[0]
    for m in range(mk.shape[0]):
        if col_of[m] < npt:
            assign[mk[m]] = pt[col_of[m]]
    for i in range(m_inv.shape[0]):
        if col_of[m_inv[i]] == p_inv[i]:
            taken_cost[mk[m_inv[i]]] = cost[i]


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
    whose marker and point have no other candidate is taken without the solver (its cost is
    negative, so it beats "missing" and "ghost"); a small rest is solved densely
    (:data:`DENSE_NODES`). The bookkeeping around the solver is compiled (numba).
    """
    assign, taken_cost, mk, pt, m_inv, p_inv, cost = _split(
        int(n_markers),
        int(n_points),
        np.ascontiguousarray(rows, dtype=np.intp),
        np.ascontiguousarray(cols, dtype=np.intp),
        np.ascontiguousarray(cost, dtype=np.float64),
    )
    if m_inv.size == 0:
        return assign, taken_cost
    nm, npt = mk.size, pt.size
    if nm + npt <= DENSE_NODES:
        # small: the same matching as a dense square problem (LAPJV)
        col_of = linear_sum_assignment(_square(nm, npt, m_inv, p_inv, cost))[1]
    else:
        shift = 1.0 - min(float(cost.min()), 0.0)
        r = np.concatenate([m_inv, np.arange(nm), nm + np.arange(npt), nm + p_inv])
        c = np.concatenate([p_inv, npt + np.arange(nm), np.arange(npt), npt + m_inv])
        w = np.concatenate([cost, np.zeros(nm), np.zeros(npt), np.zeros(cost.size)]) + shift
        graph = csr_matrix((w, (r, c)), shape=(nm + npt, npt + nm))
        col_of = min_weight_full_bipartite_matching(graph)[1]
    _take(assign, taken_cost, mk, pt, m_inv, p_inv, cost, np.asarray(col_of, dtype=np.intp))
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
