"""Automatic identification: find subjects' markers in an unlabeled frame from their models.

No labeled frame, no prediction: given the :class:`~mocaplabel.core.model.SubjectModel` of each
subject expected in the volume and one frame of points, :func:`identify` names each subject's
markers. It works in any pose and position, so it starts the labeler cold and re-acquires a body
(or a whole subject) whose markers were all lost.

1. **Bodies.** For every rigid body, point tuples whose pairwise distances match the model's
   ``D`` within ``tol = tol_sd·A + tol_mm``: neighbour pairs from a ``cKDTree`` within the
   largest body distance, the body grown marker by marker from a seed pair, each step keeping
   only points consistent with every marker already placed (vectorised over all partial
   matches). A body may miss ``max_missing`` markers. Each match is scored with the paper's
   Eq. 5, ``C = Σ exp(-(D_ij - D'_ij)² / (2 A_ij²)) / N`` over the body's ``N`` pairs (absent
   markers score 0). Distances cannot tell a body from its mirror image: matches of 4+ markers
   whose proper (rotation-only) Kabsch fit to the model's body shape is clearly worse than an
   improper one are rejected as mirrored.
2. **Subjects.** Per subject, hypotheses grown from the best body matches (seeds): bodies are
   added best-first when consistent with those already chosen (shared markers on the same
   point, no point for two markers, cross-body distances within their training range,
   widened by ``cross_margin_mm + cross_margin_frac·max``). A hypothesis scores the mean of its
   bodies' ``C`` over all the subject's bodies. Its handedness is checked too: each body plus
   the markers most rigidly attached to it is fitted (Kabsch) to the model's template pose with
   and without reflection; a hypothesis whose groups vote for the reflection is rejected.
3. **Frame.** Globally greedy, like Algorithm 1: the best hypothesis of any subject is fixed,
   its points taken from the others, the hypotheses that used them are regrown, and so on. Models
   applied to several people (``--count N``, :meth:`SubjectModel.instances`) are separate
   entries; the instances are assigned one after the other.

4. **Fill.** A marker of a found subject whose bodies could not be matched (a body-mate was
   hidden) takes the free point that fits its distances to its rigid mates.
5. **Relaxed pass.** Bodies still missing are looked for again with motion-independent ranges
   (the shortest chain of rigid links bounds every distance), anchored on the markers found:
   for motions unlike the training one.

Cost: the body growth and the subject hypotheses are vectorised over candidates; Python loops
run over bodies and seeds only. A cold start of 5 subjects x 41-45 markers takes 0.1-0.3 s;
one lost body of a tracked subject about 2 ms (``bench/bench_identify.py``).

``known`` positions (markers the online labeler already tracks) anchor a subject: its lost bodies
are then only accepted where they fit the tracked ones, and a body that shares markers with
tracked ones is matched with those markers fixed.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from mocaplabel.core.model import SubjectModel
from mocaplabel.errors import InputError

log = logging.getLogger("mocaplabel.core.identify")

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class IdentifyParams:
    """Hyperparameters of :func:`identify` (defaults are what the labeler uses).

    ``tol_sd``, ``tol_mm``: a body pair matches when ``|d - D| <= tol_sd·A + tol_mm``.
    ``score_sd_floor_mm``: ``A`` in Eq. 5 is ``sqrt(A² + floor²)`` (noise on top of training).
    ``cross_margin_mm``, ``cross_margin_frac``: a pair across bodies of a subject must lie in
    its training range ``[min, max]`` widened by ``cross_margin_mm + cross_margin_frac·max``.
    ``max_missing``: markers a body match may miss; ``min_present``: markers it must have
    (bodies smaller than that need all of theirs). ``max_partials``: partial matches kept per
    growth step (the best by Eq. 5 so far). ``keep_per_body``: matches kept per body.
    ``seeds``: hypotheses grown per subject. ``min_body_score``: smallest Eq. 5 score of an
    accepted body match; ``min_subject_score``: smallest subject score (mean ``C`` over its
    bodies) of an accepted subject; ``min_bodies``: fewest bodies of an accepted subject
    (without ``known`` markers). ``mirror_margin_mm``: a match is mirrored when its proper fit's
    RMS exceeds the improper one's by this much. ``fill_sd_mm``, ``fill_min_mates``: a marker
    of a found subject left without a point (its bodies could not be matched, e.g. a body-mate
    was occluded) takes the free point that fits its distances to at least ``fill_min_mates``
    placed markers whose ``A`` to it is at most ``fill_sd_mm`` (0 mates disables).
    ``link_sd_mm``, ``link_mm``, ``link_min_share``: pairs across bodies with ``A`` at most
    ``link_sd_mm`` are rigid links; a body match is kept when at least ``link_min_share`` of its
    links to placed markers lie within ``tol_sd·A + tol_mm + link_mm`` of ``D`` (links are as
    rigid as the training motion made them, so a new motion may break a few). A match of 4+
    markers scoring at least ``strong_score`` is distinctive enough to skip the link test
    (``> 1`` disables). ``chain_ranges``: replace the training ranges of cross-body pairs by
    motion-independent upper bounds (the shortest chain of rigid links, no lower bound): better
    on motions unlike the training one, worse among look-alike people (off by default).
    ``relaxed_pass``: after the main pass, look again for the bodies still missing of each found
    subject with ``chain_ranges``, anchored on the markers found (tracked neighbours keep
    look-alikes apart).
    """

    tol_sd: float = 3.0
    tol_mm: float = 6.0
    score_sd_floor_mm: float = 3.0
    cross_margin_mm: float = 30.0
    cross_margin_frac: float = 0.1
    max_missing: int = 1
    min_present: int = 3
    max_partials: int = 20000
    keep_per_body: int = 12
    seeds: int = 6
    min_body_score: float = 0.1
    min_subject_score: float = 0.15
    min_bodies: int = 2
    mirror_margin_mm: float = 3.0
    fill_sd_mm: float = 15.0
    link_sd_mm: float = 15.0
    link_mm: float = 20.0
    link_min_share: float = 0.5
    strong_score: float = 0.7
    chain_ranges: bool = False
    relaxed_pass: bool = True
    fill_min_mates: int = 2

    def __post_init__(self) -> None:
        for name in (
            "tol_sd",
            "tol_mm",
            "score_sd_floor_mm",
            "cross_margin_mm",
            "cross_margin_frac",
        ):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        if self.tol_mm <= 0 or self.score_sd_floor_mm <= 0:
            raise InputError("tol_mm and score_sd_floor_mm must be positive")
        if self.max_missing < 0 or self.min_present < 2:
            raise InputError("max_missing must be >= 0 and min_present >= 2")
        if self.max_partials < 1 or self.keep_per_body < 1 or self.seeds < 1:
            raise InputError("max_partials, keep_per_body and seeds must be at least 1")
        if self.min_bodies < 1:
            raise InputError("min_bodies must be at least 1")


@dataclass(frozen=True, eq=False)
class SubjectIdentification:
    """What :func:`identify` found for one model.

    ``assign``: ``(M,)`` point index of each marker, -1 where not found (markers given as
    ``known`` are -1 too: they were not looked for). ``body_found``: ``(B,)`` which bodies were
    matched; ``body_score``: ``(B,)`` their Eq. 5 score (0 where not found). ``score``: mean of
    ``body_score`` over the bodies looked for, in ``[0, 1]``; ``found``: the subject was accepted.
    """

    name: str
    assign: IntArray
    body_found: BoolArray
    body_score: FloatArray
    score: float

    @property
    def found(self) -> bool:
        return bool(np.any(self.assign >= 0))

    @property
    def n_found(self) -> int:
        return int(np.count_nonzero(self.assign >= 0))


@dataclass(frozen=True, eq=False)
class Identification:
    """Per model (in the order given), a :class:`SubjectIdentification`; no point used twice."""

    subjects: tuple[SubjectIdentification, ...]
    n_points: int

    def taken(self) -> BoolArray:
        """``(P,)`` points given to some marker."""
        out = np.zeros(self.n_points, dtype=bool)
        for s in self.subjects:
            out[s.assign[s.assign >= 0]] = True
        return out


def label_points(models: Sequence[SubjectModel], ident: Identification) -> list[str | None]:
    """Per point, the ``Subject:Marker`` label :func:`identify` gave it, or ``None``."""
    out: list[str | None] = [None] * ident.n_points
    for model, s in zip(models, ident.subjects, strict=True):
        for m in np.flatnonzero(s.assign >= 0):
            out[int(s.assign[m])] = f"{model.name}:{model.markers[m]}"
    return out


# ---------------------------------------------------------------------- point graph ----------
@dataclass
class _Graph:
    """All points (real then virtual) and their neighbour pairs in CSR form (both directions)."""

    pts: FloatArray
    n_real: int
    owner_model: IntArray  # -1 for real points, model index for virtual (known) points
    owner_marker: IntArray
    free: BoolArray  # real points not excluded / not yet taken
    indptr: IntArray
    dst: IntArray
    dist: FloatArray
    key: FloatArray  # src * span + dist, sorted: the ring [lo, hi] around a point is one slice
    span: float


def _build_graph(
    pts: FloatArray,
    virt: FloatArray,
    v_model: IntArray,
    v_marker: IntArray,
    radius: float,
    exclude: BoolArray,
) -> _Graph:
    allp = np.concatenate([pts, virt]) if virt.size else pts
    n = allp.shape[0]
    # only points that can take a marker are nodes: free real points and the known positions
    nodes = np.concatenate([np.flatnonzero(~exclude), pts.shape[0] + np.arange(virt.shape[0])])
    if nodes.size >= 2 and radius > 0:
        tree = cKDTree(allp[nodes])
        pairs = nodes[tree.query_pairs(radius, output_type="ndarray").astype(np.intp)]
    else:
        pairs = np.zeros((0, 2), dtype=np.intp)
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    dist = np.linalg.norm(allp[src] - allp[dst], axis=1)
    order = np.lexsort((dist, src))  # by point, then by distance: rings are slices
    src, dst, dist = src[order], dst[order], dist[order]
    indptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    span = 2.0 * radius + 1.0
    key = src * span + dist
    owner_model = np.concatenate([np.full(pts.shape[0], -1, dtype=np.intp), v_model])
    owner_marker = np.concatenate([np.full(pts.shape[0], -1, dtype=np.intp), v_marker])
    free = np.concatenate([~exclude, np.zeros(virt.shape[0], dtype=bool)])
    return _Graph(allp, pts.shape[0], owner_model, owner_marker, free, indptr, dst, dist, key, span)


# ---------------------------------------------------------------------- body matching --------
def _growth_order(mean: FloatArray, tol: FloatArray) -> IntArray:
    """Seed pair = the longest relative to its tolerance; then the best-spread marker next."""
    n = mean.shape[0]
    rel = np.where(np.eye(n, dtype=bool), -np.inf, mean / tol)
    i, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
    order = [int(i), int(j)]
    rest = [k for k in range(n) if k not in order]
    while rest:
        spread = [float(np.min(mean[k, order])) for k in rest]
        order.append(rest.pop(int(np.argmax(spread))))
    return np.array(order, dtype=np.intp)


def _kabsch_rms(shape: FloatArray, pts: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Batched RMS of the best proper and improper fits of ``shape`` to each row of ``pts``.

    ``shape`` is ``(n, 3)`` or ``(K, n, 3)``, ``pts`` ``(K, n, 3)``, ``w`` ``(K, n)`` weights
    (0 = absent). Returns ``(proper, improper)``, each ``(K,)`` mm.
    """
    ws = np.maximum(w.sum(axis=1), 1e-12)[:, None, None]
    s = np.nan_to_num(shape)
    if s.ndim == 2:
        s = s[None]
    wk = w[:, :, None]
    cs = (wk * s).sum(axis=1, keepdims=True) / ws
    cp = (wk * pts).sum(axis=1, keepdims=True) / ws
    a = (s - cs) * wk
    q = pts - cp
    h = np.einsum("kni,knj->kij", a, q)
    sv = np.linalg.svd(h, compute_uv=False)
    det = np.linalg.det(h)
    ss = (a * (s - cs)).sum(axis=(1, 2)) + (wk * q * q).sum(axis=(1, 2))
    top = sv[:, 0] + sv[:, 1]
    # min over rotations of Σ w|R s - p|² = ss - 2(σ1 + σ2 ± σ3); the sign of det(H) decides
    # which of the two (proper / improper) reaches σ1 + σ2 + σ3.
    plus = ss - 2.0 * (top + sv[:, 2])
    minus = ss - 2.0 * (top - sv[:, 2])
    proper = np.where(det >= 0, plus, minus)
    improper = np.where(det >= 0, minus, plus)
    n = ws[:, 0, 0]
    return np.sqrt(np.maximum(proper, 0) / n), np.sqrt(np.maximum(improper, 0) / n)


@dataclass
class _BodyMatches:
    rows: IntArray  # (K, n) point index per body marker, -1 absent
    score: FloatArray  # (K,) Eq. 5


def _match_body(
    g: _Graph,
    k: int,
    body: IntArray,
    shape: FloatArray,
    mean: FloatArray,
    sd: FloatArray,
    known: BoolArray,
    p: IdentifyParams,
) -> _BodyMatches:
    """Candidate matches of one rigid body (model ``k``), best first."""
    n = body.size
    d_b = mean[np.ix_(body, body)]
    a_b = np.nan_to_num(sd[np.ix_(body, body)], nan=0.0)
    tol = p.tol_sd * a_b + p.tol_mm
    var2 = 2.0 * (a_b**2 + p.score_sd_floor_mm**2)
    order = _growth_order(d_b, tol)
    need = min(p.min_present, n)
    max_missing = min(p.max_missing, n - need)
    pts = g.pts
    n_all = pts.shape[0]
    # per body slot, which points may take it: free real points, or its own known position
    slot_known = known[body]
    virt_of = np.full(n, -1, dtype=np.intp)
    if slot_known.any():
        vmask = g.owner_model == k
        for sl in np.flatnonzero(slot_known):
            hit = np.flatnonzero(vmask & (g.owner_marker == body[sl]))
            virt_of[sl] = hit[0] if hit.size else -1

    def allowed(cand: IntArray, s: int) -> BoolArray:
        if virt_of[s] >= 0:
            return cand == virt_of[s]
        return g.free[cand]

    partial = np.zeros((1, 0), dtype=np.intp)
    acc = np.zeros(1)
    miss = np.zeros(1, dtype=np.intp)
    for step in range(n):
        s = int(order[step])
        present = partial >= 0
        has = np.any(present, axis=1) if step else np.zeros(partial.shape[0], dtype=bool)
        new_rows: list[IntArray] = []
        new_pts: list[IntArray] = []
        new_acc: list[FloatArray] = []
        # rows with an anchor: neighbours of the anchor point in the ring around D
        r_has = np.flatnonzero(has)
        if r_has.size:
            col = np.argmax(present[r_has], axis=1)
            anchor = partial[r_has, col]
            a_slot = order[col]
            ring_d = d_b[s, a_slot]
            ring_t = tol[s, a_slot]
            base = anchor * g.span
            starts = np.searchsorted(g.key, base + np.maximum(ring_d - ring_t, 0.0), "left")
            ends = np.searchsorted(g.key, base + ring_d + ring_t, "right")
            ends = np.minimum(ends, g.indptr[anchor + 1])
            lens = np.maximum(ends - starts, 0)
            total = int(lens.sum())
            if total:
                rep = np.repeat(np.arange(r_has.size), lens)
                off = np.arange(total) - np.repeat(np.cumsum(lens) - lens, lens)
                e = np.repeat(starts, lens) + off
                cand = g.dst[e]
                ring = d_b[s, a_slot][rep]
                ok = np.abs(g.dist[e] - ring) <= tol[s, a_slot][rep]
                ok &= allowed(cand, s)
                rep, cand = rep[ok], cand[ok]
                rows = r_has[rep]
                sc = acc[rows].copy()
                good = np.ones(rows.size, dtype=bool)
                for c in range(step):
                    pc = partial[rows, c]
                    here = pc >= 0
                    d = np.linalg.norm(pts[cand] - pts[np.maximum(pc, 0)], axis=1)
                    dev = d - d_b[s, order[c]]
                    good &= ~here | ((np.abs(dev) <= tol[s, order[c]]) & (pc != cand))
                    sc += np.where(here, np.exp(-(dev**2) / var2[s, order[c]]), 0.0)
                new_rows.append(rows[good])
                new_pts.append(cand[good])
                new_acc.append(sc[good])
        # rows with nothing placed yet: any allowed point
        r_none = np.flatnonzero(~has)
        if r_none.size:
            pool = np.flatnonzero(allowed(np.arange(n_all), s))
            new_rows.append(np.repeat(r_none, pool.size))
            new_pts.append(np.tile(pool, r_none.size))
            new_acc.append(np.repeat(acc[r_none], pool.size))
        # the marker may be absent
        r_miss = np.flatnonzero(miss < max_missing)
        new_rows.append(r_miss)
        new_pts.append(np.full(r_miss.size, -1, dtype=np.intp))
        new_acc.append(acc[r_miss])
        rows = np.concatenate(new_rows)
        if rows.size == 0:
            return _BodyMatches(np.zeros((0, n), dtype=np.intp), np.zeros(0))
        cand = np.concatenate(new_pts)
        acc = np.concatenate(new_acc)
        partial = np.concatenate([partial[rows], cand[:, None]], axis=1)
        miss = miss[rows] + (cand < 0)
        # rows that can no longer reach `need` present markers are dropped
        alive = (step + 1 - miss) + (n - step - 1) >= need
        if partial.shape[0] > p.max_partials:
            keep = np.argpartition(-(acc + alive * 1e3), p.max_partials - 1)[: p.max_partials]
            alive_idx = keep[alive[keep]]
        else:
            alive_idx = np.flatnonzero(alive)
        partial, acc, miss = partial[alive_idx], acc[alive_idx], miss[alive_idx]
    present = partial >= 0
    enough = present.sum(axis=1) >= need
    partial, acc, present = partial[enough], acc[enough], present[enough]
    if partial.shape[0] == 0:
        return _BodyMatches(np.zeros((0, n), dtype=np.intp), np.zeros(0))
    n_pairs = n * (n - 1) / 2
    score = acc / n_pairs  # Eq. 5 (absent markers' pairs count as 0)
    # reorder columns from growth order back to body order
    inv = np.argsort(order)
    rows_b = partial[:, inv]
    pres_b = present[:, inv]
    # mirror test (4+ markers present with a known shape)
    shape_ok = np.all(np.isfinite(shape), axis=1)
    w = (pres_b & shape_ok[None]).astype(np.float64)
    test = w.sum(axis=1) >= 4
    if test.any():
        pp = pts[np.maximum(rows_b[test], 0)]
        proper, improper = _kabsch_rms(shape, pp, w[test])
        mirrored = proper > improper + p.mirror_margin_mm
        # a swap of two symmetric markers is a reflection too: weigh each match by its proper
        # fit to the body shape, against the body's typical deformation
        spread2 = float(np.mean(a_b[np.triu_indices(n, 1)] ** 2)) + p.score_sd_floor_mm**2
        rows_t = np.flatnonzero(test)
        score[rows_t] *= np.exp(-(proper**2) / (2.0 * spread2))
        score[rows_t[mirrored]] = -1.0
    order_s = np.argsort(-score, kind="stable")
    order_s = order_s[score[order_s] >= p.min_body_score][: p.keep_per_body]
    return _BodyMatches(rows_b[order_s], score[order_s])


# ---------------------------------------------------------------------- subjects -------------
@dataclass
class _Hyp:
    assign: IntArray  # (M,) point index (real or virtual) or -1
    body_score: FloatArray
    score: float
    points: IntArray  # real points used


def _body_links(model: SubjectModel) -> FloatArray:
    """``(B, B)``: how rigidly two bodies are attached, the smallest ``A`` over their pairs.

    0 when they share a marker; ``inf`` when no pair was ever co-visible. Cached per model.
    """
    hit = _LINKS.get(id(model.mean))
    if hit is not None and hit[0].mean is model.mean:
        return hit[1]
    sd = np.where(np.isfinite(model.sd), model.sd, np.inf)
    nb = len(model.bodies)
    links = np.full((nb, nb), np.inf)
    arrays = model.body_arrays()
    for i in range(nb):
        for j in range(nb):
            if i != j:
                links[i, j] = float(sd[np.ix_(arrays[i], arrays[j])].min())
    if len(_LINKS) > 256:
        _LINKS.clear()
    _LINKS[id(model.mean)] = (model, links)
    return links


_LINKS: dict[int, tuple[SubjectModel, FloatArray]] = {}
_CHAIN: dict[int, tuple[SubjectModel, FloatArray]] = {}


def _chain_bound(model: SubjectModel, link_sd: float) -> FloatArray:
    """Upper bound of each pair's distance in any pose: the shortest chain of rigid links.

    By the triangle inequality ``d(i, j) <= Σ d`` along any path; over pairs with
    ``A <= link_sd`` taken at their largest training distance, the shortest such path (Floyd-
    Warshall) bounds ``d(i, j)`` however the subject moves, as long as links stay rigid.
    """
    hit = _CHAIN.get(id(model.mean))
    if hit is not None and hit[0].mean is model.mean:
        return hit[1]
    rigid = np.isfinite(model.sd) & (model.sd <= link_sd)
    dist = np.where(rigid, model.dist_max, np.inf)
    np.fill_diagonal(dist, 0.0)
    for k in range(dist.shape[0]):
        dist = np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :])
    dist = np.where(np.isfinite(model.mean), np.maximum(dist, model.dist_max), np.nan)
    if len(_CHAIN) > 256:
        _CHAIN.clear()
    _CHAIN[id(model.mean)] = (model, dist)
    return dist


def _grow(
    g: _Graph,
    model: SubjectModel,
    bodies: list[IntArray],
    matches: list[_BodyMatches],
    usable: list[BoolArray],
    consider: BoolArray,
    seed: tuple[int, int] | None,
    known_pos: FloatArray,
    p: IdentifyParams,
) -> _Hyp:
    """Grow one hypothesis from the seed body match (or the known markers) over the skeleton.

    The next body is the one most rigidly attached to those placed (shared markers first), so
    each is checked against its close neighbours: shared markers on the same point, no point
    for two markers, pairs with ``A <= link_sd_mm`` within ``tol_sd·A + tol_mm + link_mm`` of
    ``D``, every pair within its widened training range. Among consistent matches the one that
    also fits its rigid neighbours best (Eq. 5 over those pairs) wins.
    """
    m = model.n_markers
    margin = p.cross_margin_mm + p.cross_margin_frac * model.dist_max
    if p.chain_ranges:
        lo = np.where(np.isfinite(model.dist_min), -np.inf, np.nan)
        hi = _chain_bound(model, p.link_sd_mm) + margin
    else:
        lo = model.dist_min - margin
        hi = model.dist_max + margin
    sd_all = np.where(np.isfinite(model.sd), model.sd, np.inf)
    stack = np.stack([lo, hi, sd_all, model.mean])
    links = _body_links(model)
    assign = np.full(m, -1, dtype=np.intp)
    pos = known_pos.copy()
    owner = np.full(g.pts.shape[0], -1, dtype=np.intp)  # marker of this subject using a point
    is_placed = np.all(np.isfinite(pos), axis=1)
    body_score = np.zeros(len(bodies))
    remaining = [b for b in range(len(bodies)) if consider[b] and matches[b].score.size]
    done: list[int] = []
    # bodies holding known markers count as placed for the ordering
    anchored = [b for b in range(len(bodies)) if np.any(is_placed[bodies[b]])]
    first = True
    while remaining:
        if first and seed is not None:
            b = seed[0]
        else:
            near = done + anchored
            if near:
                attach = links[np.ix_(remaining, near)].min(axis=1)
                best = -np.array([float(matches[x].score[0]) for x in remaining])
                b = remaining[int(np.lexsort((best, attach))[0])]
            else:
                b = max(remaining, key=lambda x: float(matches[x].score[0]))
        remaining.remove(b)
        mt = matches[b]
        ok = usable[b].copy()
        if first and seed is not None:
            ok[:] = False
            ok[seed[1]] = usable[b][seed[1]]
        first = False
        if not ok.any():
            continue
        body = bodies[b]
        rows = mt.rows
        present = rows >= 0
        for j, mk in enumerate(body):
            cur = assign[mk]
            ok &= ~present[:, j] | (cur < 0) | (rows[:, j] == cur)
        # a point may not serve two markers of this subject
        o = owner[np.maximum(rows, 0)]
        ok &= ~np.any(present & (o >= 0) & (o != body[None]), axis=1)
        # cross-body distances to markers already placed (or known)
        was = is_placed[body]
        is_placed[body] = False
        placed = np.flatnonzero(is_placed)
        is_placed[body] = was
        bonus = np.zeros(rows.shape[0])
        if placed.size and ok.any():
            rp = g.pts[np.maximum(rows, 0)]
            d = np.linalg.norm(rp[:, :, None, :] - pos[placed][None, None], axis=3)
            # NaN range (never co-visible): no test
            sub = stack[:, body][:, :, placed]  # lo, hi, A, D of the body x placed pairs
            viol = (d < sub[0][None]) | (d > sub[1][None])
            a_c = sub[2]
            rigid = a_c <= p.link_sd_mm
            dev = d - sub[3][None]
            viol &= present[:, :, None]
            ok &= ~np.any(viol, axis=(1, 2))
            if rigid.any():
                use = rigid[None] & present[:, :, None]
                fits = np.abs(dev) <= (p.tol_sd * a_c + p.tol_mm + p.link_mm)[None]
                n_use = np.maximum(use.sum(axis=(1, 2)), 1)
                share = np.where(use, fits, False).sum(axis=(1, 2)) / n_use
                # a distinctive match (4+ markers fitting the body well) needs no links
                strong = (np.sum(present, axis=1) >= 4) & (mt.score >= p.strong_score)
                ok &= (share >= p.link_min_share) | ~np.any(use, axis=(1, 2)) | strong
                gauss = np.exp(-(dev**2) / (2.0 * (a_c**2 + p.score_sd_floor_mm**2))[None])
                bonus = np.where(use, gauss, 0.0).sum(axis=(1, 2)) / max(int(rigid.sum()), 1)
        pick = np.flatnonzero(ok)
        if pick.size == 0:
            continue
        if pick.size > 1 and placed.size:
            pick = _upright(model, body, rows[pick], pick, placed, pos, g.pts, p)
        r = int(pick[int(np.argmax(mt.score[pick] + bonus[pick]))])
        body_score[b] = mt.score[r]
        done.append(b)
        for j, mk in enumerate(body):
            pt = int(rows[r, j])
            if pt >= 0:
                assign[mk] = pt
                pos[mk] = g.pts[pt]
                owner[pt] = mk
                is_placed[mk] = True
    n_consider = max(int(np.count_nonzero(consider)), 1)
    score = float(body_score[consider].sum() / n_consider)
    if _mirror_vote(model, pos, p) > 0:
        score = 0.0
    real = assign[(assign >= 0) & (assign < g.n_real)]
    return _Hyp(assign, body_score, score, np.unique(real))


def _upright(
    model: SubjectModel,
    body: IntArray,
    rows: IntArray,
    pick: IntArray,
    placed: IntArray,
    pos: FloatArray,
    pts: FloatArray,
    p: IdentifyParams,
) -> IntArray:
    """Drop candidate matches that are mirror images relative to their placed neighbours.

    Swapping two symmetric markers of a small body (inner/outer wrist) is a reflection that
    distances cannot see: the body plus its two most rigidly attached placed markers is fitted
    to the template pose with and without reflection. Keeps ``pick`` if all would go.
    """
    sd = np.where(np.isfinite(model.sd), model.sd, np.inf)
    tmpl_ok = np.all(np.isfinite(model.template), axis=1)
    cand = placed[tmpl_ok[placed]]
    if cand.size == 0:
        return pick
    worst = sd[np.ix_(cand, body)].max(axis=1)
    ext = cand[np.argsort(worst, kind="stable")[:2]]
    ext = ext[np.isfinite(sd[np.ix_(ext, body)].max(axis=1))]
    if ext.size == 0:
        return pick
    grp = np.concatenate([body, ext])
    shape = np.nan_to_num(model.template[grp])
    k = rows.shape[0]
    p_body = pts[np.maximum(rows, 0)]
    p_ext = np.broadcast_to(pos[ext], (k, ext.size, 3))
    xyz = np.concatenate([p_body, p_ext], axis=1)
    w = np.concatenate(
        [(rows >= 0) & tmpl_ok[body][None], np.ones((k, ext.size), dtype=bool)], axis=1
    ).astype(np.float64)
    test = w.sum(axis=1) >= 4
    if not test.any():
        return pick
    proper, improper = _kabsch_rms(shape, xyz[test], w[test])
    bad = np.zeros(k, dtype=bool)
    bad[np.flatnonzero(test)] = proper > improper + p.mirror_margin_mm
    return pick[~bad] if not np.all(bad) else pick


_GROUPS: dict[int, tuple[SubjectModel, FloatArray, IntArray]] = {}


def _chirality_groups(model: SubjectModel) -> tuple[FloatArray, IntArray]:
    """Per body, the body plus its two most rigidly attached markers, padded: ``(G, 5)``.

    Returns the groups' template shapes ``(G, n, 3)`` and marker indices (-1 = padding); only
    groups of 4+ markers with a known template position are kept. Cached per model arrays.
    """
    hit = _GROUPS.get(id(model.mean))
    if hit is not None and hit[0].mean is model.mean:
        return hit[1], hit[2]
    sd = np.where(np.isfinite(model.sd), model.sd, np.inf)
    known = np.all(np.isfinite(model.template), axis=1)
    groups: list[list[int]] = []
    for body in model.bodies:
        b = [i for i in body if known[i]]
        others = np.flatnonzero(known & ~np.isin(np.arange(model.n_markers), b))
        if others.size and b:
            ba = np.array(b, dtype=np.intp)
            worst = sd[np.ix_(others, ba)].max(axis=1)
            extra = others[np.argsort(worst, kind="stable")[:2]]
            extra = extra[np.isfinite(sd[np.ix_(extra, ba)].max(axis=1))]
            b = b + [int(x) for x in extra]
        if len(b) >= 4:
            groups.append(b)
    width = max((len(x) for x in groups), default=4)
    idx = np.full((len(groups), width), -1, dtype=np.intp)
    for k, grp in enumerate(groups):
        idx[k, : len(grp)] = grp
    shapes = np.where((idx >= 0)[:, :, None], model.template[np.maximum(idx, 0)], 0.0)
    if len(_GROUPS) > 256:
        _GROUPS.clear()
    _GROUPS[id(model.mean)] = (model, shapes, idx)
    return shapes, idx


def _mirror_vote(model: SubjectModel, pos: FloatArray, p: IdentifyParams) -> int:
    """Groups fitting the template better mirrored minus groups fitting it better as is."""
    shapes, idx = _chirality_groups(model)
    if idx.shape[0] == 0:
        return 0
    slot = np.maximum(idx, 0)
    w = ((idx >= 0) & np.all(np.isfinite(pos[slot]), axis=2)).astype(np.float64)
    full = w.sum(axis=1) == (idx >= 0).sum(axis=1)
    if not full.any():
        return 0
    pts = np.nan_to_num(pos[slot[full]])
    proper, improper = _kabsch_rms(shapes[full], pts, w[full])
    mirrored = proper > improper + p.mirror_margin_mm
    upright = improper > proper + p.mirror_margin_mm
    return int(np.count_nonzero(mirrored)) - int(np.count_nonzero(upright))


def _seeds(matches: list[_BodyMatches], usable: list[BoolArray], n: int) -> list[tuple[int, int]]:
    """The ``n`` best usable body matches of a subject (bigger matches first at equal score)."""
    cands: list[tuple[float, int, int]] = []
    for b, mt in enumerate(matches):
        for r in np.flatnonzero(usable[b]):
            size = int(np.count_nonzero(mt.rows[r] >= 0))
            cands.append((float(mt.score[r]) * (1.0 + 0.1 * size), b, int(r)))
    cands.sort(key=lambda x: -x[0])
    return [(b, r) for _, b, r in cands[:n]]


def _fill(
    g: _Graph,
    model: SubjectModel,
    h: _Hyp,
    want: BoolArray,
    known_pos: FloatArray,
    taken: BoolArray,
    p: IdentifyParams,
) -> bool:
    """Give wanted, unplaced markers of a found subject the free point their rigid mates imply.

    Updates ``h.assign`` and ``taken`` in place; returns whether a marker was placed. Candidates
    lie in the ring around one mate; every mate's distance must match ``D`` within
    ``tol_sd·A + tol_mm``; markers take points best-first (Eq. 5 over their mates), one point
    per marker.
    """
    pos = known_pos.copy()
    placed = h.assign >= 0
    pos[placed] = g.pts[h.assign[placed]]
    have = np.all(np.isfinite(pos), axis=1)
    sd = np.where(np.isfinite(model.sd), model.sd, np.inf)
    free = g.free & ~taken
    offers: list[tuple[float, int, int]] = []
    for m in np.flatnonzero(want & ~have):
        mates = np.flatnonzero(have & (sd[m] <= p.fill_sd_mm))
        mates = mates[mates != m]
        if mates.size < p.fill_min_mates:
            continue
        d_m = model.mean[m, mates]
        a_m = sd[m, mates]
        tol = p.tol_sd * a_m + p.tol_mm
        # candidates: free real points within the ring around the first mate
        diff = np.linalg.norm(g.pts[: g.n_real] - pos[mates[0]], axis=1)
        cand = np.flatnonzero(free[: g.n_real] & (np.abs(diff - d_m[0]) <= tol[0]))
        if cand.size == 0:
            continue
        d = np.linalg.norm(g.pts[cand][:, None, :] - pos[mates][None], axis=2)
        dev = d - d_m[None]
        ok = np.all(np.abs(dev) <= tol[None], axis=1)
        if not ok.any():
            continue
        sc = np.exp(-(dev**2) / (2.0 * (a_m**2 + p.score_sd_floor_mm**2))).mean(axis=1)
        sc[~ok] = -1.0
        best = int(np.argmax(sc))
        offers.append((float(sc[best]), int(m), int(cand[best])))
    offers.sort(key=lambda x: -x[0])
    changed = False
    for score, mk, pt in offers:
        if score < p.min_body_score or taken[pt] or h.assign[mk] >= 0:
            continue
        h.assign[mk] = pt
        taken[pt] = True
        changed = True
    return changed


def identify(
    models: Sequence[SubjectModel],
    points: FloatArray,
    *,
    params: IdentifyParams | None = None,
    exclude: BoolArray | None = None,
    wanted: Sequence[BoolArray | None] | None = None,
    known: Sequence[FloatArray | None] | None = None,
) -> Identification:
    """Find each model's markers among ``points`` with no labeled frame and no prediction.

    ``points`` is ``(P, 3)`` mm (NaN rows are ignored). ``exclude`` ``(P,)`` marks points
    already taken (e.g. labeled by the tracker). ``wanted``, per model, ``(M,)`` markers to look
    for (default all; only bodies containing a wanted marker are matched). ``known``, per model,
    ``(M, 3)`` positions of markers already tracked (NaN where unknown): they anchor the subject
    (cross-body consistency) and fix their slots in bodies being matched. Returns one
    :class:`SubjectIdentification` per model, in order; no point is given to two markers.
    """
    p = params or IdentifyParams()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must be (P, 3), got {pts.shape}")
    n_pts = pts.shape[0]
    ex = np.zeros(n_pts, dtype=bool) if exclude is None else np.asarray(exclude, dtype=bool)
    if ex.shape != (n_pts,):
        raise InputError(f"exclude must be ({n_pts},), got {ex.shape}")
    ex = ex | ~np.all(np.isfinite(pts), axis=1)
    pts = np.where(ex[:, None], 0.0, pts)
    n_models = len(models)
    if wanted is not None and len(wanted) != n_models:
        raise InputError(f"wanted needs one entry per model ({n_models}), got {len(wanted)}")
    if known is not None and len(known) != n_models:
        raise InputError(f"known needs one entry per model ({n_models}), got {len(known)}")

    want: list[BoolArray] = []
    kpos: list[FloatArray] = []
    for k, model in enumerate(models):
        mk = model.n_markers
        w = None if wanted is None else wanted[k]
        wk = np.ones(mk, dtype=bool) if w is None else np.asarray(w, dtype=bool)
        if wk.shape != (mk,):
            raise InputError(f"wanted[{k}] must be ({mk},), got {wk.shape}")
        kn = None if known is None else known[k]
        kp = np.full((mk, 3), np.nan) if kn is None else np.array(kn, dtype=np.float64)
        if kp.shape != (mk, 3):
            raise InputError(f"known[{k}] must be ({mk}, 3), got {kp.shape}")
        kp[~np.all(np.isfinite(kp), axis=1)] = np.nan
        want.append(wk & ~np.all(np.isfinite(kp), axis=1))
        kpos.append(kp)

    # virtual points: the known markers' positions, usable only by their own slot
    v_pts, v_model, v_marker = [], [], []
    radius = 0.0
    consider: list[BoolArray] = []
    for k, model in enumerate(models):
        kn_mask = np.all(np.isfinite(kpos[k]), axis=1)
        cons = np.array([bool(want[k][list(b)].any()) for b in model.bodies], dtype=bool)
        consider.append(cons)
        for bi in np.flatnonzero(cons):
            members = np.array(model.bodies[bi], dtype=np.intp)
            sub = model.mean[np.ix_(members, members)]
            tol = p.tol_sd * np.nan_to_num(model.sd[np.ix_(members, members)]) + p.tol_mm
            radius = max(radius, float(np.nanmax(sub + tol)))
        for i in np.flatnonzero(kn_mask):
            v_pts.append(kpos[k][i])
            v_model.append(k)
            v_marker.append(int(i))
    virt = np.array(v_pts, dtype=np.float64).reshape(-1, 3)
    g = _build_graph(
        pts,
        virt,
        np.array(v_model, dtype=np.intp),
        np.array(v_marker, dtype=np.intp),
        radius,
        ex,
    )

    # 1. body matches (shared between instances of one model when nothing is known)
    cache: dict[tuple[int, int], _BodyMatches] = {}
    all_matches: list[list[_BodyMatches]] = []
    all_bodies: list[list[IntArray]] = []
    for k, model in enumerate(models):
        bodies = model.body_arrays()
        kn_mask = np.all(np.isfinite(kpos[k]), axis=1)
        mlist: list[_BodyMatches] = []
        for b, body in enumerate(bodies):
            if not consider[k][b]:
                mlist.append(_BodyMatches(np.zeros((0, body.size), dtype=np.intp), np.zeros(0)))
                continue
            key = (id(model.mean), b)
            if not kn_mask.any() and key in cache:
                mlist.append(cache[key])
                continue
            mt = _match_body(g, k, body, model.body_shapes[b], model.mean, model.sd, kn_mask, p)
            if not kn_mask.any():
                cache[key] = mt
            mlist.append(mt)
        all_matches.append(mlist)
        all_bodies.append(bodies)

    # 2-3. hypotheses per subject, fixed globally best-first
    taken = np.zeros(g.pts.shape[0], dtype=bool)

    def usable_rows(k: int) -> list[BoolArray]:
        out = []
        for mt in all_matches[k]:
            r = mt.rows
            out.append(~np.any((r >= 0) & taken[np.maximum(r, 0)], axis=1))
        return out

    def hypotheses(k: int) -> list[_Hyp]:
        us = usable_rows(k)
        # a subject with tracked markers grows from them; otherwise from its best body matches
        has_known = bool(np.all(np.isfinite(kpos[k]), axis=1).any())
        seeds: list[tuple[int, int] | None] = (
            [None] if has_known else list(_seeds(all_matches[k], us, p.seeds))
        )
        return [
            _grow(g, models[k], all_bodies[k], all_matches[k], us, consider[k], s, kpos[k], p)
            for s in seeds
        ]

    def acceptable(k: int, h: _Hyp) -> bool:
        if h.score < p.min_subject_score:
            return False
        n_b = int(np.count_nonzero(h.body_score > 0))
        has_known = bool(np.all(np.isfinite(kpos[k]), axis=1).any())
        return n_b >= (1 if has_known else min(p.min_bodies, int(consider[k].sum())))

    pending = {k: hypotheses(k) for k in range(n_models) if consider[k].any()}
    chosen: dict[int, _Hyp] = {}
    while pending:
        best_k, best_h = -1, None
        for k, hs in pending.items():
            for h in hs:
                if acceptable(k, h) and (best_h is None or h.score > best_h.score):
                    best_k, best_h = k, h
        if best_h is None:
            break
        chosen[best_k] = best_h
        del pending[best_k]
        taken[best_h.points] = True
        for k, hs in pending.items():
            if any(np.any(taken[h.points]) for h in hs):
                pending[k] = hypotheses(k)

    # 4. markers of found subjects whose bodies could not be matched (a mate was hidden)
    if p.fill_min_mates > 0:
        for k, h in chosen.items():
            for _ in range(3):  # a filled marker can be the mate another one needs
                if not _fill(g, models[k], h, want[k], kpos[k], taken, p):
                    break

    # 5. bodies still missing: a relaxed pass (motion-independent ranges) anchored on the
    # markers found, for motions unlike the training one
    if p.relaxed_pass:
        relaxed = dataclasses.replace(p, chain_ranges=True, relaxed_pass=False)
        for k, h in chosen.items():
            missing = want[k] & (h.assign < 0)
            if not any(missing[list(b)].any() for b in models[k].bodies):
                continue
            anchor = kpos[k].copy()
            placed = h.assign >= 0
            anchor[placed] = g.pts[h.assign[placed]]
            more = identify(
                [models[k]],
                pts,
                params=relaxed,
                exclude=ex | taken[:n_pts],
                wanted=[missing],
                known=[anchor],
            ).subjects[0]
            new = more.assign >= 0
            if new.any():
                h.assign[new] = more.assign[new]
                taken[more.assign[new]] = True
                h.body_score = np.maximum(h.body_score, more.body_score)
                h.score = float(h.body_score[consider[k]].sum() / max(int(consider[k].sum()), 1))

    subjects = []
    for k, model in enumerate(models):
        nb = len(model.bodies)
        hyp = chosen.get(k)
        if hyp is None:
            subjects.append(
                SubjectIdentification(
                    model.name,
                    np.full(model.n_markers, -1, dtype=np.intp),
                    np.zeros(nb, dtype=bool),
                    np.zeros(nb),
                    0.0,
                )
            )
            continue
        a = np.where(hyp.assign < g.n_real, hyp.assign, -1)
        subjects.append(
            SubjectIdentification(model.name, a, hyp.body_score > 0, hyp.body_score, hyp.score)
        )
    return Identification(tuple(subjects), n_pts)
