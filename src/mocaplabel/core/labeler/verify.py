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
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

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
    every distance), a pose can."""
    slot, mean, var = _links(s)
    both = (s.partners >= 0) & (s.link >= 0) & measured[:, None] & measured[slot]
    d = np.linalg.norm(positions[slot] - positions[:, None, :], axis=2)
    with np.errstate(invalid="ignore"):
        off = np.abs(d - mean)
        bad = both & (off > p.link_mm) & (off > p.link_z * np.sqrt(var))
    n_links = both.sum(axis=1)
    # only a marker the vote would condemn is asked whether a bent joint explains its links
    vote = np.flatnonzero((n_links >= 2) & (2 * bad.sum(axis=1) > n_links))
    if vote.size:
        bad[vote] &= ~_bent(s, vote, positions, measured, bad[vote], (both & ~bad)[vote], p)
    out: BoolArray = (n_links >= 2) & (2 * bad.sum(axis=1) > n_links)
    if body is not None:
        with np.errstate(invalid="ignore"):
            miss2 = ((positions - body.mu) ** 2).sum(axis=1)
            far = (miss2 > p.link_mm**2) & (miss2 > 3.0 * p.link_z**2 * body.var)
        # a neighbourhood seen in fewer frames than its prior counts as is not yet known to
        # be rigid: its pose may not overrule the label
        rows = np.arange(s.partners.shape[0])[:, None]
        seen = np.where(s.partners >= 0, s.n[rows, np.maximum(s.link, 0)], np.inf).min(axis=1)
        out |= measured & body.ok & far & (seen >= PRIOR_OBSERVATIONS)
    return out


def _bent(
    s: Structure,
    rows: IntArray,
    positions: FloatArray,
    measured: BoolArray,
    bad: BoolArray,
    hold: BoolArray,
    p: VerifyParams,
) -> BoolArray:
    """``(R, K)`` broken links ``bad`` of the markers ``rows`` that a bent joint explains:
    the partner breaks as well with :data:`BENT_GROUP` partners the marker still holds to
    (their own pairs, among the partner's candidates, off their means by as much). A marker on
    a wrong point breaks with partners that still hold to each other; a group of markers that
    moved together (a plate across a bending spine) breaks only across the joint."""
    k = s.partners.shape[1]
    n = rows.size
    slot = np.maximum(s.partners[rows], 0)  # the markers ``rows``' partners
    # pair (a, b) of i's partners: b's column among a's candidates (M, Ka, Kb)
    cand_a = s.cand[slot]  # (M, Ka, C)
    col = cand_a[:, :, None, :] == slot[:, None, :, None]  # (M, Ka, Kb, C)
    known = col.any(axis=3)
    c = np.argmax(col, axis=3)
    a_idx = slot[:, :, None]
    pair_mean = s.mean[a_idx, c]
    pair_var = s.posterior_var()[a_idx, c]
    b_idx = np.broadcast_to(slot[:, None, :], (n, k, k))
    pd = np.linalg.norm(positions[a_idx] - positions[b_idx], axis=3)
    with np.errstate(invalid="ignore"):
        off = np.abs(pd - pair_mean)
        broke = (
            known
            & (s.n[a_idx, c] >= 1)
            & measured[a_idx]
            & measured[b_idx]
            & (off > p.link_mm)
            & (off > p.link_z * np.sqrt(pair_var))
        )
    return bad & ((broke & hold[:, None, :]).sum(axis=2) >= BENT_GROUP)


def traded(s: Structure, positions: FloatArray, measured: BoolArray, p: VerifyParams) -> BoolArray:
    """``(M,)`` measured markers that fit their links better on a partner's point, and the
    partner on theirs, than each on its own: two neighbours that traded points.

    A vote of links cannot see such a trade when the two markers sit nearly alike towards
    their other partners (a toe and the first metatarsal towards heel and ankle): only one or
    two links break. The test weighs all of them instead: for each marker ``i`` and partner
    ``j``, both measured, the summed squared z (each capped at :data:`Z2_CAP`) of their links to
    their other measured partners (Eq. 1-2) on their own points and on each other's. A trade
    whose sum is lower by more than ``2 link_z²`` (each marker off by ``link_z`` sds on one
    link) marks both; the competition then decides where they go."""
    slot, mean, var = _links(s)
    n = s.partners.shape[0]
    ok = (s.partners >= 0) & (s.link >= 0) & measured[:, None] & measured[slot]  # (M, K)
    # distance from marker i's own point and from its j-th partner's point to each of i's
    # partners k: (M, K) and (M, Kj, K)
    part = np.where(ok[:, :, None], positions[slot], 0.0)  # (M, K, 3)
    own_d = part - np.where(measured[:, None], positions, 0.0)[:, None, :]
    own = np.sqrt(np.einsum("mkc,mkc->mk", own_d, own_d))
    other_d = part[:, None, :, :] - part[:, :, None, :]
    other = np.sqrt(np.einsum("mjkc,mjkc->mjk", other_d, other_d))
    z_own = np.where(ok, np.minimum((own - mean) ** 2 / var, Z2_CAP), 0.0)
    z_other = np.where(
        ok[:, None, :], np.minimum((other - mean[:, None, :]) ** 2 / var[:, None, :], Z2_CAP), 0.0
    )
    # i's links that count when it trades with partner j: the measured ones but the one to j
    # (z_other's diagonal is the partner's distance to itself, 0 against its mean)
    stay = z_own.sum(axis=1)[:, None] - z_own  # (M, Kj)
    move = z_other.sum(axis=2) - np.einsum("mjj->mj", z_other)
    gain_i = np.where(ok, stay - move, -np.inf)  # what i gains on its j-th partner's point
    # what the partner gains on i's point: i among the partner's own partners
    j = slot
    where = s.partners[j] == np.arange(n)[:, None, None]  # (M, Kj, Kpartner)
    has = where.any(axis=2) & ok
    back = np.where(has, np.argmax(where, axis=2), 0)
    gain_j = np.where(has, gain_i[j, back], -np.inf)
    pair = has & (gain_i + gain_j > 2.0 * p.link_z**2)
    out = pair.any(axis=1)
    out[j[pair]] = True
    return out & measured


def compete(
    s: Structure,
    points: FloatArray,
    assign: IntArray,
    bad: BoolArray,
    tree: cKDTree | None,
    motion_mu: FloatArray,
    motion_var: FloatArray,
    motion_ok: BoolArray,
    body: Prediction | None = None,
) -> IntArray:
    """The assignment with the contradicted markers ``bad`` re-assigned by their links, their
    bodies' poses (``body``) and their own motion predictions (``motion_mu`` ``(M, 3)``,
    per-axis ``motion_var``). The motion counts at most :data:`MOTION_Z2_CAP`: a motion model
    follows whatever point its marker was given, so it only breaks ties between points the
    structure finds alike."""
    markers = np.flatnonzero(bad)
    if markers.size == 0:
        return assign
    held = assign[markers]
    taken = np.zeros(points.shape[0], dtype=bool)
    taken[assign[assign >= 0]] = True
    options = set(held.tolist())
    if tree is not None:
        for near in tree.query_ball_point(points[held], NEAR_MM):  # a few markers
            options.update(q for q in near if not taken[q])
    cand = np.array(sorted(options), dtype=np.intp)
    measured = assign >= 0
    positions = np.full((assign.shape[0], 3), np.nan)
    positions[measured] = points[assign[measured]]
    slot, mean, var = _links(s)
    sure = measured & ~bad  # partners that vouch: measured and not contradicted themselves
    use = (s.partners[markers] >= 0) & (s.link[markers] >= 0) & sure[slot[markers]]
    part = positions[slot[markers]]  # (R, K, 3)
    d = np.linalg.norm(part[:, :, None, :] - points[cand][None, None, :, :], axis=3)  # (R, K, Q)
    z2 = np.minimum((d - mean[markers][:, :, None]) ** 2 / var[markers][:, :, None], Z2_CAP)
    n_use = use.sum(axis=1)
    cost = np.where(use[:, :, None], z2, 0.0).sum(axis=1) / np.maximum(n_use, 1)[:, None]
    # its own motion: the squared z of each point from its prediction, capped like a link's
    dm = ((points[cand][None, :, :] - motion_mu[markers][:, None, :]) ** 2).sum(axis=2)
    with np.errstate(invalid="ignore"):
        zm = np.minimum(dm / (3.0 * motion_var[markers][:, None]), MOTION_Z2_CAP)
    cost = cost + np.where(motion_ok[markers][:, None], zm, 0.0)
    if body is not None:  # where its body's pose puts it, capped like a link
        db = ((points[cand][None, :, :] - body.mu[markers][:, None, :]) ** 2).sum(axis=2)
        with np.errstate(invalid="ignore"):
            zb = np.minimum(db / (3.0 * body.var[markers][:, None]), Z2_CAP)
        has = body.ok[markers]
        cost = cost + np.where(has[:, None], zb, 0.0)
        n_use = n_use + has
    # a marker with no partner to judge by keeps its point
    own = cand[None, :] == held[:, None]
    cost = np.where((n_use == 0)[:, None], np.where(own, 0.0, Z2_CAP), cost)
    rows, cols = linear_sum_assignment(cost)
    out = assign.copy()
    out[markers[rows]] = cand[cols]
    return out
