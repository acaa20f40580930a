"""Each label checked against its neighbourhood's pair distances (Eq. 1-2) and its body's pose;
contradicted labels compete again.

A measured marker whose links to its measured partners (at least two) are mostly off their mean
distance ``D`` by more than ``link_z`` sds ``A`` and more than ``link_mm`` (a link a bent joint
explains does not count: the partner breaks as well with the partners the marker still holds
to, as a back plate's links to the pelvis all break when the spine bends), or whose point is that
far from where its body's pose puts it, is contradicted (distances cannot see a mirror image; a
pose can, once its neighbourhood has been seen in as many frames as its prior counts as). Two
neighbours each of which fits its other links better on the other's point are traded (a vote
misses a trade between markers that sit alike towards most partners). The contradicted and
traded markers then compete again for the points they hold and the free points near them
(within :data:`NEAR_MM`), by how well each point fits their links to the partners that are not
contradicted (mean ``min(z², Z2_CAP)``), their bodies' poses and, as a tie-breaker, their own
motion: one optimal assignment, each marker taking a point. Two markers that traded points get
them back; a marker on a ghost beside its own point moves to it; a marker whose links merely
changed (a joint that had not bent for seconds) keeps its point, since no other fits better.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from mocaplabel.core.labeler.numeric import cap, dot3, norm3, pairwise_sum
from mocaplabel.core.labeler.params import VerifyParams
from mocaplabel.core.labeler.state import PRIOR_OBSERVATIONS, BoolArray, Prediction, Structure
from mocaplabel.core.types import FloatArray, IntArray

#: Free points this close (mm) to a contradicted marker's point compete for it too.
NEAR_MM = 60.0
#: A link's squared z counts at most this much in the competition, and so does the body's.
Z2_CAP = 25.0
#: The marker's own motion counts at most this much: a tie-breaker.
MOTION_Z2_CAP = 9.0
#: A broken link is put down to a bent joint when the partner breaks as well with this many of
#: the partners the marker holds to: a group of three that moved together (with one, a chain
#: of markers each on its neighbour's point vouches for itself).
BENT_GROUP = 2


def _links(s: Structure) -> tuple[IntArray, FloatArray, FloatArray]:
    rows = np.arange(s.partners.shape[0])[:, None]
    link = np.maximum(s.link, 0)
    return np.maximum(s.partners, 0), s.mean[rows, link], s.posterior_var()[rows, link]


@njit(cache=True)
def _bent(
    a: int,
    partners_m: IntArray,
    holds: BoolArray,
    cand: IntArray,
    mean: FloatArray,
    post: FloatArray,
    count: FloatArray,
    positions: FloatArray,
    measured: BoolArray,
    link_mm: float,
    link_z: float,
) -> bool:
    """True if a marker's broken link to its partner ``a`` is one a bent joint explains: ``a``
    breaks as well with :data:`BENT_GROUP` of the partners the marker still holds to
    (``holds``; their own pairs, among ``a``'s candidates, off their means by as much). A
    marker on a wrong point breaks with partners that still hold to each other; a group of
    markers that moved together (a plate across a bending spine) breaks only across the
    joint."""
    n_bent = 0
    for b in range(partners_m.shape[0]):
        if not holds[b]:
            continue
        pb = partners_m[b]
        for c in range(cand.shape[1]):
            if cand[a, c] != pb:
                continue
            if count[a, c] >= 1 and measured[a] and measured[pb]:
                d = norm3(
                    positions[pb, 0] - positions[a, 0],
                    positions[pb, 1] - positions[a, 1],
                    positions[pb, 2] - positions[a, 2],
                )
                off = abs(d - mean[a, c])
                if off > link_mm and off > link_z * np.sqrt(post[a, c]):
                    n_bent += 1
            break
    return n_bent >= BENT_GROUP


@njit(cache=True)
def _contradicted(
    partners: IntArray,
    link: IntArray,
    cand: IntArray,
    mean: FloatArray,
    post: FloatArray,
    count: FloatArray,
    positions: FloatArray,
    measured: BoolArray,
    link_mm: float,
    link_z: float,
    body_mu: FloatArray,
    body_var: FloatArray,
    body_ok: BoolArray,
    far_z2: float,
) -> BoolArray:
    """:func:`contradicted`, marker by marker (``body_ok`` all False: no body)."""
    n_markers, k = partners.shape
    out = np.zeros(n_markers, dtype=np.bool_)
    broken = np.zeros(k, dtype=np.bool_)
    holds = np.zeros(k, dtype=np.bool_)
    for m in range(n_markers):
        if not measured[m]:
            continue
        n_links = 0
        for j in range(k):
            broken[j] = False
            holds[j] = False
            p = partners[m, j]
            if p < 0 or link[m, j] < 0 or not measured[p]:
                continue
            n_links += 1
            slot = link[m, j]
            d = norm3(
                positions[p, 0] - positions[m, 0],
                positions[p, 1] - positions[m, 1],
                positions[p, 2] - positions[m, 2],
            )
            off = abs(d - mean[m, slot])
            if off > link_mm and off > link_z * np.sqrt(post[m, slot]):
                broken[j] = True
            else:
                holds[j] = True
        n_bad = 0
        for j in range(k):
            if broken[j] and not _bent(
                partners[m, j],
                partners[m],
                holds,
                cand,
                mean,
                post,
                count,
                positions,
                measured,
                link_mm,
                link_z,
            ):
                n_bad += 1
        if n_links >= 2 and 2 * n_bad > n_links:
            out[m] = True
        elif body_ok[m]:
            miss2 = (positions[m, 0] - body_mu[m, 0]) ** 2
            miss2 += (positions[m, 1] - body_mu[m, 1]) ** 2
            miss2 += (positions[m, 2] - body_mu[m, 2]) ** 2
            if miss2 > link_mm * link_mm and miss2 > far_z2 * body_var[m]:
                # a neighbourhood seen in fewer frames than its prior counts as is not yet
                # known to be rigid: its pose may not overrule the label
                seen = np.inf
                for j in range(k):
                    if partners[m, j] >= 0:
                        seen = min(seen, count[m, max(link[m, j], 0)])
                out[m] = seen >= PRIOR_OBSERVATIONS
    return out


def contradicted(
    s: Structure,
    positions: FloatArray,
    measured: BoolArray,
    p: VerifyParams,
    body: Prediction | None = None,
) -> BoolArray:
    """``(M,)`` measured markers most of whose measured links break the structure, or whose
    point is off where their body's pose puts them (``body``) by more than ``link_z`` sds and
    ``link_mm``: distances cannot see a mirror image (two markers swapped across a limb keep
    every distance), a pose can. Compiled (numba): one pass over the markers."""
    n = s.partners.shape[0]
    if body is None:
        body = Prediction(np.zeros((n, 3)), np.zeros(n), np.zeros(n, dtype=bool))
    return _contradicted(
        s.partners,
        s.link,
        s.cand,
        s.mean,
        s.posterior_var(),
        s.n,
        np.ascontiguousarray(positions, dtype=np.float64),
        np.ascontiguousarray(measured),
        float(p.link_mm),
        float(p.link_z),
        np.ascontiguousarray(body.mu, dtype=np.float64),
        np.ascontiguousarray(body.var, dtype=np.float64),
        np.ascontiguousarray(body.ok),
        3.0 * p.link_z**2,
    )


@njit(cache=True)
def _gains(
    partners: IntArray,
    link: IntArray,
    mean_all: FloatArray,
    post: FloatArray,
    positions: FloatArray,
    measured: BoolArray,
) -> tuple[FloatArray, BoolArray]:
    """``(M, K)`` what each marker gains on its ``j``-th partner's point (:func:`traded`;
    ``-inf`` where that link is not measured at both ends, and where the partner does not have
    the marker among its own partners: no trade is weighed there), and where it is measured."""
    n_markers, k = partners.shape
    gain = np.full((n_markers, k), -np.inf)
    ok = np.zeros((n_markers, k), dtype=np.bool_)
    part = np.zeros((k, 3))
    mean = np.empty(k)
    var = np.empty(k)
    z_own = np.empty(k)
    z_other = np.empty(k)
    apart = np.empty((k, k))  # the distances between the marker's partners' points
    for m in range(n_markers):
        for j in range(k):
            p = max(partners[m, j], 0)
            slot = max(link[m, j], 0)
            mean[j] = mean_all[m, slot]
            var[j] = post[m, slot]
            ok[m, j] = partners[m, j] >= 0 and link[m, j] >= 0 and measured[m] and measured[p]
            for a in range(3):
                part[j, a] = positions[p, a] if ok[m, j] else 0.0
        o0 = positions[m, 0] if measured[m] else 0.0
        o1 = positions[m, 1] if measured[m] else 0.0
        o2 = positions[m, 2] if measured[m] else 0.0
        for j in range(k):
            d0, d1, d2 = part[j, 0] - o0, part[j, 1] - o1, part[j, 2] - o2
            own = np.sqrt(dot3(d0, d1, d2, d0, d1, d2))
            z_own[j] = cap((own - mean[j]) ** 2 / var[j], Z2_CAP) if ok[m, j] else 0.0
        stay_all = pairwise_sum(z_own, k)
        for j in range(k):
            apart[j, j] = 0.0
            for q in range(j + 1, k):  # symmetric: a pair's squares are the same either way
                d0 = part[q, 0] - part[j, 0]
                d1 = part[q, 1] - part[j, 1]
                d2 = part[q, 2] - part[j, 2]
                apart[j, q] = apart[q, j] = np.sqrt(dot3(d0, d1, d2, d0, d1, d2))
        for j in range(k):
            if not ok[m, j] or not _has(partners, partners[m, j], m):
                continue
            # i's links that count when it trades with partner j: the measured ones but the
            # one to j (its distance to itself, 0 against its mean, is taken out again)
            for q in range(k):
                z = (apart[j, q] - mean[q]) ** 2 / var[q] if ok[m, q] else 0.0
                z_other[q] = cap(z, Z2_CAP) if ok[m, q] else 0.0
            move = pairwise_sum(z_other, k) - z_other[j]
            gain[m, j] = (stay_all - z_own[j]) - move
    return gain, ok


@njit(cache=True, inline="always")
def _has(partners: IntArray, p: int, m: int) -> bool:
    """Whether ``m`` is among ``p``'s partners."""
    for b in range(partners.shape[1]):  # noqa: SIM110 (compiled: a loop, not a generator)
        if partners[p, b] == m:
            return True
    return False


@njit(cache=True)
def _trades(partners: IntArray, gain: FloatArray, ok: BoolArray, least: float) -> BoolArray:
    """Markers ``i`` with a partner ``j`` that has ``i`` among its own partners, both gaining
    more than ``least`` together by trading points (the partner's gain: its first slot of
    ``i``)."""
    n_markers, k = partners.shape
    out = np.zeros(n_markers, dtype=np.bool_)
    for m in range(n_markers):
        for j in range(k):
            if not ok[m, j]:
                continue
            p = partners[m, j]
            back = -1
            for b in range(k):
                if partners[p, b] == m:
                    back = b
                    break
            if back >= 0 and gain[m, j] + gain[p, back] > least:
                out[m] = True
                out[p] = True
    return out


def traded(s: Structure, positions: FloatArray, measured: BoolArray, p: VerifyParams) -> BoolArray:
    """``(M,)`` measured markers that fit their links better on a partner's point, and the
    partner on theirs, than each on its own: two neighbours that traded points.

    A vote of links cannot see such a trade when the two markers sit nearly alike towards
    their other partners (a toe and the first metatarsal towards heel and ankle): only one or
    two links break. The test weighs all of them instead: for each marker ``i`` and partner
    ``j``, both measured, the summed squared z (each capped at :data:`Z2_CAP`) of their links to
    their other measured partners (Eq. 1-2) on their own points and on each other's. A trade
    whose sum is lower by more than ``2 link_z²`` (each marker off by ``link_z`` sds on one
    link) marks both; the competition then decides where they go. Compiled (numba)."""
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    seen = np.ascontiguousarray(measured)
    gain, ok = _gains(s.partners, s.link, s.mean, s.posterior_var(), pos, seen)
    return _trades(s.partners, gain, ok, 2.0 * p.link_z**2) & seen


@njit(cache=True)
def _options(points: FloatArray, assign: IntArray, markers: IntArray, near_mm: float) -> IntArray:
    """The points ``markers`` compete for, in order: those they hold, and the free points
    within ``near_mm`` of one of those (none when negative; ``<=``, as a ball query)."""
    n_points = points.shape[0]
    taken = np.zeros(n_points, dtype=np.bool_)
    for m in range(assign.shape[0]):
        if assign[m] >= 0:
            taken[assign[m]] = True
    option = np.zeros(n_points, dtype=np.bool_)
    limit = near_mm * near_mm
    for r in range(markers.shape[0]):
        held = assign[markers[r]]
        option[held] = True
        if near_mm < 0.0:
            continue
        for q in range(n_points):
            if taken[q] or option[q]:
                continue
            d2 = (points[q, 0] - points[held, 0]) ** 2
            d2 += (points[q, 1] - points[held, 1]) ** 2
            d2 += (points[q, 2] - points[held, 2]) ** 2
            if d2 <= limit:
                option[q] = True
    return np.flatnonzero(option)


@njit(cache=True)
def _competition(
    points: FloatArray,
    assign: IntArray,
    bad: BoolArray,
    markers: IntArray,
    cand: IntArray,
    partners: IntArray,
    link: IntArray,
    mean: FloatArray,
    post: FloatArray,
    motion_mu: FloatArray,
    motion_var: FloatArray,
    motion_ok: BoolArray,
    body_mu: FloatArray,
    body_var: FloatArray,
    body_ok: BoolArray,
) -> FloatArray:
    """``(R, Q)`` the cost of each contradicted marker on each point it competes for
    (:func:`compete`; ``body_ok`` all False: no body)."""
    k = partners.shape[1]
    cost = np.zeros((markers.shape[0], cand.shape[0]))
    for r in range(markers.shape[0]):
        m = markers[r]
        n_use = 0
        for j in range(k):
            p = max(partners[m, j], 0)
            # partners that vouch: measured and not contradicted themselves
            if partners[m, j] < 0 or link[m, j] < 0 or assign[p] < 0 or bad[p]:
                continue
            n_use += 1
            slot = max(link[m, j], 0)
            at = assign[p]
            for q in range(cand.shape[0]):
                c = cand[q]
                d = norm3(
                    points[at, 0] - points[c, 0],
                    points[at, 1] - points[c, 1],
                    points[at, 2] - points[c, 2],
                )
                cost[r, q] += cap((d - mean[m, slot]) ** 2 / post[m, slot], Z2_CAP)
        for q in range(cand.shape[0]):
            cost[r, q] /= max(n_use, 1)
        # its own motion: the squared z of each point from its prediction, capped like a link
        if motion_ok[m]:
            for q in range(cand.shape[0]):
                c = cand[q]
                dm = (points[c, 0] - motion_mu[m, 0]) ** 2
                dm += (points[c, 1] - motion_mu[m, 1]) ** 2
                dm += (points[c, 2] - motion_mu[m, 2]) ** 2
                cost[r, q] += cap(dm / (3.0 * motion_var[m]), MOTION_Z2_CAP)
        if body_ok[m]:  # where its body's pose puts it, capped like a link
            n_use += 1
            for q in range(cand.shape[0]):
                c = cand[q]
                db = (points[c, 0] - body_mu[m, 0]) ** 2
                db += (points[c, 1] - body_mu[m, 1]) ** 2
                db += (points[c, 2] - body_mu[m, 2]) ** 2
                cost[r, q] += cap(db / (3.0 * body_var[m]), Z2_CAP)
        if n_use == 0:  # a marker with no partner to judge by keeps its point
            for q in range(cand.shape[0]):
                cost[r, q] = 0.0 if cand[q] == assign[m] else Z2_CAP
    return cost


def compete(
    s: Structure,
    points: FloatArray,
    assign: IntArray,
    bad: BoolArray,
    tree: cKDTree | bool | None,
    motion_mu: FloatArray,
    motion_var: FloatArray,
    motion_ok: BoolArray,
    body: Prediction | None = None,
) -> IntArray:
    """The assignment with the contradicted markers ``bad`` re-assigned by their links, their
    bodies' poses (``body``) and their own motion predictions (``motion_mu`` ``(M, 3)``,
    per-axis ``motion_var``). The motion counts at most :data:`MOTION_Z2_CAP`: a motion model
    follows whatever point its marker was given, so it only breaks ties between points the
    structure finds alike. ``tree``: the frame's points' tree, or ``True``: the free points
    within :data:`NEAR_MM` of those held compete too (found here, the tree itself is not
    needed); ``None`` or ``False``: only the points held. The options and their costs are
    compiled (numba)."""
    markers = np.flatnonzero(bad)
    if markers.size == 0:
        return assign
    pts = np.ascontiguousarray(points, dtype=np.float64)
    assign = np.ascontiguousarray(assign, dtype=np.intp)
    near = tree is not None and tree is not False
    cand = _options(pts, assign, markers, NEAR_MM if near else -1.0)
    n = assign.shape[0]
    if body is None:
        body = Prediction(np.zeros((n, 3)), np.zeros(n), np.zeros(n, dtype=bool))
    cost = _competition(
        pts,
        assign,
        np.ascontiguousarray(bad),
        markers,
        cand,
        s.partners,
        s.link,
        s.mean,
        s.posterior_var(),
        np.ascontiguousarray(motion_mu, dtype=np.float64),
        np.ascontiguousarray(motion_var, dtype=np.float64),
        np.ascontiguousarray(motion_ok),
        np.ascontiguousarray(body.mu, dtype=np.float64),
        np.ascontiguousarray(body.var, dtype=np.float64),
        np.ascontiguousarray(body.ok),
    )
    rows, cols = linear_sum_assignment(cost)
    out = assign.copy()
    out[markers[rows]] = cand[cols]
    return out
