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
   improper one are rejected as mirrored. Besides the model's bodies, the mates a hidden hub
   marker would strand (an ankle in every 3-marker foot body) are matched as bodies of their
   own where they are rigid to each other (:func:`_hubless`).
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
5. **Relaxed pass.** Bodies still missing are looked for again with motion-independent upper
   bounds (the shortest chain of rigid links bounds every distance), anchored on the markers
   found: for motions unlike the training one.

Cost: all bodies of a model are grown at once (every partial match of every body is a row;
each step is vectorised over all of them), and a subject's seeds after the first are grown in
lockstep (each step vectorised over the hypotheses, with the same choices as one at a time).
Per-model tables (padded bodies in growth order, cross-body ranges, attachment orders) are
cached on the model's arrays. A hypothesis stops as soon as it cannot beat the best one; seeds
a settled hypothesis already holds are not grown; hypotheses are regrown only when they lost a
point to another subject; the relaxed pass runs only for bodies not matched. On a loaded
2-core machine (``bench/bench_identify.py``): a cold start of 5 subjects x 41-45 markers
45-130 ms, one whole subject lost 4-13 ms, one lost body of a tracked subject about 2 ms.

``known`` positions (markers the online labeler already tracks) anchor a subject: its lost bodies
are then only accepted where they fit the tracked ones, and a body that shares markers with
tracked ones is matched with those markers fixed.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar, cast

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from mocaplabel.core.model import SubjectModel
from mocaplabel.errors import InputError

log = logging.getLogger("mocaplabel.core.identify")

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]
_T = TypeVar("_T")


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
    RMS exceeds the improper one's by this much. ``mirror_fit_mm``, ``mirror_veto_mm``: a
    rigid cluster of 4+ markers placed in full that fits the template mirrored within
    ``mirror_fit_mm`` and as it is at least ``mirror_veto_mm`` worse is taken back from its
    hypothesis (0 disables; see :func:`_unflip`). ``fill_sd_mm``, ``fill_min_mates``: a marker
    of a found subject left without a point (its bodies could not be matched, e.g. a body-mate
    was occluded) takes the free point that fits its distances to at least ``fill_min_mates``
    placed markers whose ``A`` to it is at most ``fill_sd_mm`` (0 mates disables). A subject
    anchored by ``known`` markers is filled even when none of its bodies matched (a hidden ankle
    leaves every 3-marker foot body two markers), from mates of ``A`` at most
    ``fill_pair_sd_mm`` only (a model trained on another session's placement, filling from
    loose mates, put wrong points on the raw S09 take). With ``fill_pairs``, two markers rigid
    to each other and to one placed mate each (``A`` at most ``fill_pair_sd_mm``) are placed
    together (see :func:`_fill_pairs`).
    ``link_sd_mm``, ``link_mm``, ``link_min_share``: pairs across bodies with ``A`` at most
    ``link_sd_mm`` are rigid links; a body match is kept when at least ``link_min_share`` of its
    links to placed markers lie within ``tol_sd·A + tol_mm + link_mm`` of ``D`` (links are as
    rigid as the training motion made them, so a new motion may break a few). A match of 4+
    markers scoring at least ``strong_score`` is distinctive enough to skip the link test
    (``> 1`` disables). ``chain_ranges``: replace the upper ends of the training ranges of
    cross-body pairs by motion-independent bounds (the shortest chain of rigid links), and with
    ``chain_keep_min`` off their lower ends by none: better on motions unlike the training one,
    worse among look-alike people (off by default). The lower ends matter for the labeler's
    models of its own training window: without them, wrist and waist markers found again took
    wrong points (CMU/HDM05 at 120 Hz, 99.81 → 99.67 %).
    ``relaxed_pass``: after the main pass, look again for the bodies still missing of each found
    subject with ``chain_ranges`` (no lower ends: with them, 61.2 % of the raw S09 take's points
    got labels instead of 67.2 %) and ``tol_mm`` raised to ``relaxed_tol_mm``, anchored on the
    markers found (tracked neighbours keep look-alikes apart; markers placed again for another
    session sit a few tens of millimetres off the model's ``D``). ``settled_score``: a hypothesis
    scoring at least this that matched every body with a usable match is settled: the later seeds it
    already holds are not grown (they would mostly grow it again). ``retry_score``, ``retry_seeds``:
    a subject looked for alone from nothing (the others known or excluded) whose best accepted
    hypothesis scores below ``retry_score`` is grown from up to ``retry_seeds`` seeds (a motion
    unlike the training one makes the greedy growth err more; more seeds, more chances; 0 disables);
    with ``retry_crowd`` also a subject looked for from nothing among others (a cold start).
    ``hubless_bodies``: a marker whose every body holds one hub marker and has at most
    ``min_present`` markers is stranded when the hub is hidden (an ankle in every 3-marker foot
    body leaves each of them two markers, too few to match); the largest sets of 3-8 mates a hub
    strands, as rigid to each other as the hub's bodies, are matched as extra bodies (see
    :func:`_hubless`).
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
    mirror_fit_mm: float = 8.0
    mirror_veto_mm: float = 12.0
    fill_sd_mm: float = 15.0
    link_sd_mm: float = 15.0
    link_mm: float = 20.0
    link_min_share: float = 0.5
    strong_score: float = 0.7
    chain_ranges: bool = False
    chain_keep_min: bool = True
    relaxed_pass: bool = True
    relaxed_tol_mm: float = 16.0
    fill_min_mates: int = 2
    fill_pairs: bool = True
    fill_pair_sd_mm: float = 5.0
    settled_score: float = 0.6
    retry_score: float = 0.6
    retry_seeds: int = 24
    retry_crowd: bool = True
    hubless_bodies: bool = True

    def __post_init__(self) -> None:
        for name in (
            "tol_sd",
            "tol_mm",
            "score_sd_floor_mm",
            "cross_margin_mm",
            "cross_margin_frac",
            "mirror_margin_mm",
            "mirror_fit_mm",
            "mirror_veto_mm",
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
        if self.retry_seeds < 0:
            raise InputError(f"retry_seeds must be >= 0, got {self.retry_seeds!r}")
        for name in ("settled_score", "retry_score"):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be non-negative, got {getattr(self, name)!r}")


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


_PER_MODEL: dict[tuple[object, ...], tuple[SubjectModel, object]] = {}


def _per_model(model: SubjectModel, key: tuple[object, ...], make: Callable[[], _T]) -> _T:
    """``make()`` computed once per model (its arrays) and ``key`` (the parameters it uses)."""
    full = (id(model.mean), *key)
    hit = _PER_MODEL.get(full)
    if hit is not None and hit[0].mean is model.mean:
        return cast(_T, hit[1])
    value = make()
    if len(_PER_MODEL) > 1024:
        _PER_MODEL.clear()
    _PER_MODEL[full] = (model, value)
    return value


@dataclass(frozen=True, eq=False)
class _BodyTables:
    """Every body of a model padded to ``W`` slots, in growth order (``(B, W)``, ``(B, W, W)``).

    ``marker``: model marker per slot (-1 = padding); ``inv``: body-order column of each
    growth-order slot; ``d``, ``tol``, ``var2``: the pairs' ``D``, tolerance and Eq. 5 ``2A²``;
    ``shape``/``shape_ok``: body shape per slot; ``size``, ``need``, ``max_missing``,
    ``n_pairs``, ``spread2``, ``radius`` (largest ``D`` + tolerance, mm) per body.
    """

    marker: IntArray
    inv: IntArray
    d: FloatArray
    tol: FloatArray
    var2: FloatArray
    shape: FloatArray
    shape_ok: BoolArray
    size: IntArray
    need: IntArray
    max_missing: IntArray
    n_pairs: FloatArray
    spread2: FloatArray
    radius: FloatArray


def _growth_orders(d: FloatArray, tol: FloatArray, size: IntArray) -> IntArray:
    """The order a body's markers are placed in, for every padded body: ``(B, W)``, padding
    slots last.

    ``d``, ``tol`` ``(B, W, W)`` in body order, ``size`` ``(B,)``. The seed pair is the
    longest relative to its tolerance (``D / tol``); each next marker is the best spread, the
    one farthest from its nearest placed marker. Every maximum is the first in body order.
    """
    nb, w, _ = d.shape
    rows = np.arange(nb)
    slot = np.arange(w)
    valid = slot[None, :] < size[:, None]
    pair = valid[:, :, None] & valid[:, None, :] & ~np.eye(w, dtype=bool)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(pair, d / tol, -np.inf)
    i, j = np.divmod(np.argmax(rel.reshape(nb, -1), axis=1), w)
    order = np.zeros((nb, w), dtype=np.intp)
    order[:, 0], order[:, 1] = i, j
    placed = np.zeros((nb, w), dtype=bool)
    placed[rows, i] = placed[rows, j] = True
    nearest = np.minimum(d[rows, i], d[rows, j])  # each marker's distance to the ordered set
    for step in range(2, w):
        k = np.argmax(np.where(valid & ~placed, nearest, -np.inf), axis=1)
        order[:, step] = k
        placed[rows, k] = True
        nearest = np.minimum(nearest, d[rows, k])
    return np.where(valid, order, slot[None, :])


def _body_tables(model: SubjectModel, p: IdentifyParams) -> _BodyTables:
    def make() -> _BodyTables:
        arrays = model.body_arrays()
        nb = len(arrays)
        w = max((b.size for b in arrays), default=2)
        size = np.array([b.size for b in arrays], dtype=np.intp)
        members = np.full((nb, w), -1, dtype=np.intp)
        for b, body in enumerate(arrays):
            members[b, : body.size] = body
        valid = np.arange(w)[None, :] < size[:, None]
        pair = valid[:, :, None] & valid[:, None, :]
        mi = np.maximum(members, 0)
        d_b = np.where(pair, model.mean[mi[:, :, None], mi[:, None, :]], 0.0)
        a_b = np.where(pair, np.nan_to_num(model.sd[mi[:, :, None], mi[:, None, :]], nan=0.0), 0.0)
        t_b = np.where(pair, p.tol_sd * a_b + p.tol_mm, np.inf)
        order = _growth_orders(d_b, t_b, size)
        rows = np.arange(nb)[:, None, None]
        o_r, o_c = order[:, :, None], order[:, None, :]
        marker = np.where(valid, np.take_along_axis(members, order, axis=1), -1)
        inv = np.where(valid, np.argsort(order, axis=1), 0)
        a_o = a_b[rows, o_r, o_c]
        d = np.where(pair, d_b[rows, o_r, o_c], 0.0)
        tol = np.where(pair, t_b[rows, o_r, o_c], np.inf)
        var2 = np.where(pair, 2.0 * (a_o**2 + p.score_sd_floor_mm**2), 1.0)
        shape = np.zeros((nb, w, 3))
        for b, s_b in enumerate(model.body_shapes):
            shape[b, : s_b.shape[0]] = s_b
        shape = np.where(valid[:, :, None], np.take_along_axis(shape, order[:, :, None], 1), np.nan)
        shape_ok = np.all(np.isfinite(shape), axis=2)
        need = np.minimum(p.min_present, size)
        upper = np.triu(np.ones((w, w), dtype=bool), 1)
        # mean A² over the body's pairs (in body order, as one array each: the same sums)
        spread2 = np.array([float(np.mean(a_b[b][upper & pair[b]] ** 2)) for b in range(nb)])
        return _BodyTables(
            marker,
            inv,
            d,
            tol,
            var2,
            np.nan_to_num(shape),
            shape_ok,
            size,
            need,
            np.minimum(p.max_missing, size - need),
            size * (size - 1) / 2,
            spread2 + p.score_sd_floor_mm**2,
            np.nanmax(np.where(pair, d_b + t_b, -np.inf), axis=(1, 2)),
        )

    key = ("bodies", p.tol_sd, p.tol_mm, p.score_sd_floor_mm, p.min_present, p.max_missing)
    return _per_model(model, key, make)


def _hubless(model: SubjectModel, min_present: int) -> list[tuple[int, ...]]:
    """Extra bodies for the mates of a hub marker whose bodies are all too small to lose it.

    A marker ``x`` is stranded by a hub ``h`` when every body holding ``x`` holds ``h`` too and
    has at most ``min_present`` markers: with ``h`` hidden none of them can match (an ankle in
    every 3-marker foot body). Among the markers ``h`` strands, the largest sets of 3-8 whose
    pairs are all as rigid as the hub's bodies (``A`` at most the largest ``A`` inside them)
    become bodies of their own, unless an existing body already holds them.
    """
    bodies = [frozenset(b) for b in model.bodies]
    sd = np.asarray(model.sd)
    extra: list[tuple[int, ...]] = []
    for h in range(model.n_markers):
        mine = [b for b in bodies if h in b]
        if len(mine) < 2:
            continue  # one body: its mates have no other body to lose
        holders = {x: [b for b in bodies if x in b] for x in set().union(*mine) - {h}}
        stranded = sorted(
            x for x, bs in holders.items() if all(h in b and len(b) <= min_present for b in bs)
        )
        if len(stranded) < 3:
            continue
        a_max = max(float(np.nanmax(sd[np.ix_(sorted(b), sorted(b))])) for b in mine)
        sub = sd[np.ix_(stranded, stranded)]
        rigid = np.isfinite(sub) & (sub <= a_max)
        for size in range(min(len(stranded), 8), 2, -1):
            sets = [
                tuple(stranded[i] for i in c)
                for c in itertools.combinations(range(len(stranded)), size)
                if rigid[np.ix_(c, c)].all()
            ]
            sets = [b for b in sets if not any(frozenset(b) <= o for o in bodies)]
            if sets:
                extra.extend(b for b in sets if b not in extra)
                break
    return extra


def _matching_model(model: SubjectModel, p: IdentifyParams) -> SubjectModel:
    """``model`` with its hubless bodies (:func:`_hubless`) added at the end, for matching only."""
    if not p.hubless_bodies:
        return model

    def make() -> SubjectModel:
        extra = _hubless(model, p.min_present)
        if not extra:
            return model
        shapes = []
        for body in extra:
            rows = np.asarray(model.template)[list(body)]
            seen = np.all(np.isfinite(rows), axis=1)
            centre = rows[seen].mean(axis=0) if seen.any() else np.zeros(3)
            shapes.append(rows - centre)  # the template pose (NaN rows where unseen)
        return dataclasses.replace(
            model,
            bodies=model.bodies + tuple(extra),
            body_shapes=model.body_shapes + tuple(shapes),
            mean=np.array(model.mean),  # its own arrays: the per-model caches key on them
        )

    return _per_model(model, ("hubless", p.min_present), make)


def _ranks(group: IntArray, value: FloatArray) -> tuple[IntArray, IntArray]:
    """Rows sorted by group then by ``value`` descending, and each one's rank in its group."""
    o = np.lexsort((-value, group))
    g = group[o]
    first = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1]
    start = np.repeat(first, np.diff(np.r_[first, g.size]))
    return o, np.arange(g.size) - start


def _match_bodies(
    g: _Graph, k: int, model: SubjectModel, which: IntArray, p: IdentifyParams
) -> dict[int, _BodyMatches]:
    """Candidate matches of the bodies ``which`` of model ``k``, best first, all grown at once.

    Every partial match is a row (its body, a point per growth-order slot or -1); each step
    extends all rows of all bodies by one slot, vectorised: candidates in the ring around the
    row's first placed point, checked against every placed one.
    """
    t = _body_tables(model, p)
    out: dict[int, _BodyMatches] = {}
    if which.size == 0:
        return out
    w = t.marker.shape[1]
    pts = g.pts
    # per slot, the model's own known (virtual) point, if any
    vmap = np.full(model.n_markers, -1, dtype=np.intp)
    vk = np.flatnonzero(g.owner_model == k)
    vmap[g.owner_marker[vk]] = vk
    virt = np.where(t.marker >= 0, vmap[np.maximum(t.marker, 0)], -1)
    pool = np.flatnonzero(g.free)
    bid = which.astype(np.intp)
    partial = np.zeros((bid.size, 0), dtype=np.intp)
    acc = np.zeros(bid.size)
    miss = np.zeros(bid.size, dtype=np.intp)
    for c in range(w):
        active = t.size[bid] > c
        present = partial >= 0
        has = np.any(present, axis=1) if c else np.zeros(bid.size, dtype=bool)
        new_rows: list[IntArray] = []
        new_pts: list[IntArray] = []
        new_acc: list[FloatArray] = []
        r_has = np.flatnonzero(active & has)
        if r_has.size:
            bh = bid[r_has]
            col = np.argmax(present[r_has], axis=1)
            anchor = partial[r_has, col]
            ring_d = t.d[bh, c, col]
            ring_t = t.tol[bh, c, col]
            base = anchor * g.span
            starts = np.searchsorted(g.key, base + np.maximum(ring_d - ring_t, 0.0), "left")
            ends = np.searchsorted(g.key, base + ring_d + ring_t, "right")
            ends = np.minimum(ends, g.indptr[anchor + 1])
            lens = np.maximum(ends - starts, 0)
            total = int(lens.sum())
            if total:
                rep = np.repeat(np.arange(r_has.size), lens)
                e = np.repeat(starts - (np.cumsum(lens) - lens), lens) + np.arange(total)
                cand = g.dst[e]
                ok = np.abs(g.dist[e] - ring_d[rep]) <= ring_t[rep]
                vs = virt[bh[rep], c]
                ok &= np.where(vs >= 0, cand == vs, g.free[cand])
                rows = r_has[rep[ok]]
                cand = cand[ok]
                if c:
                    pc = partial[rows]  # (R, c)
                    here = pc >= 0
                    dd = np.linalg.norm(pts[cand][:, None, :] - pts[np.maximum(pc, 0)], axis=2)
                    br = bid[rows]
                    dev = dd - t.d[br, c, :c]
                    fit = (np.abs(dev) <= t.tol[br, c, :c]) & (pc != cand[:, None])
                    good = np.all(~here | fit, axis=1)
                    sc = acc[rows] + np.where(here, np.exp(-(dev**2) / t.var2[br, c, :c]), 0.0).sum(
                        axis=1
                    )
                    new_rows.append(rows[good])
                    new_pts.append(cand[good])
                    new_acc.append(sc[good])
        r_none = np.flatnonzero(active & ~has)
        if r_none.size:
            vs = virt[bid[r_none], c]
            fixed = r_none[vs >= 0]
            new_rows.append(fixed)
            new_pts.append(vs[vs >= 0])
            new_acc.append(acc[fixed])
            open_ = r_none[vs < 0]
            new_rows.append(np.repeat(open_, pool.size))
            new_pts.append(np.tile(pool, open_.size))
            new_acc.append(np.repeat(acc[open_], pool.size))
        # the slot may be absent (padding slots of smaller bodies are "absent" for free)
        r_miss = np.flatnonzero(~active | (miss < t.max_missing[bid]))
        new_rows.append(r_miss)
        new_pts.append(np.full(r_miss.size, -1, dtype=np.intp))
        new_acc.append(acc[r_miss])
        rows = np.concatenate(new_rows)
        if rows.size == 0:
            break
        cand = np.concatenate(new_pts)
        acc = np.concatenate(new_acc)
        miss = miss[rows] + ((cand < 0) & active[rows])
        partial = np.concatenate([partial[rows], cand[:, None]], axis=1)
        bid = bid[rows]
        # rows that can no longer reach `need` present markers are dropped
        n_b = t.size[bid]
        alive = np.flatnonzero(
            np.minimum(c + 1, n_b) - miss + np.maximum(n_b - c - 1, 0) >= t.need[bid]
        )
        if alive.size > p.max_partials and np.bincount(bid[alive]).max() > p.max_partials:
            o, rank = _ranks(bid[alive], acc[alive])
            alive = alive[o[rank < p.max_partials]]
        partial, acc, miss, bid = partial[alive], acc[alive], miss[alive], bid[alive]
    if partial.shape[1] == w and partial.shape[0]:
        present = partial >= 0
        enough = present.sum(axis=1) >= t.need[bid]
        partial, acc, present, bid = partial[enough], acc[enough], present[enough], bid[enough]
    else:
        partial = np.zeros((0, w), dtype=np.intp)
        present = np.zeros((0, w), dtype=bool)
        acc = np.zeros(0)
        bid = np.zeros(0, dtype=np.intp)
    score = acc / t.n_pairs[bid]  # Eq. 5 (absent markers' pairs count as 0)
    # mirror test (4+ markers present with a known shape), in growth order
    wgt = (present & t.shape_ok[bid]).astype(np.float64)
    test = np.flatnonzero(wgt.sum(axis=1) >= 4)
    if test.size:
        pp = pts[np.maximum(partial[test], 0)]
        proper, improper = _kabsch_rms(t.shape[bid[test]], pp, wgt[test])
        # a swap of two symmetric markers is a reflection too: weigh each match by its proper
        # fit to the body shape, against the body's typical deformation
        score[test] *= np.exp(-(proper**2) / (2.0 * t.spread2[bid[test]]))
        score[test[proper > improper + p.mirror_margin_mm]] = -1.0
    keep = score >= p.min_body_score
    o, rank = _ranks(bid[keep], score[keep])
    sel = np.flatnonzero(keep)[o[rank < p.keep_per_body]]
    bs = bid[sel]
    for b in which:
        mine = sel[bs == b]
        n = int(t.size[b])
        rows_b = partial[mine][:, t.inv[b, :n]] if mine.size else np.zeros((0, n), dtype=np.intp)
        out[int(b)] = _BodyMatches(rows_b, score[mine])
    return out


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
    member = np.zeros((nb, model.n_markers), dtype=bool)
    for b, body in enumerate(model.bodies):
        member[b, list(body)] = True
    # per body, each marker's smallest A to it; then the smallest over the other body's markers
    to_body = np.where(member[:, :, None], sd[None], np.inf).min(axis=1)  # (B, M)
    links = np.where(member[None], to_body[:, None, :], np.inf).min(axis=2)
    np.fill_diagonal(links, np.inf)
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


@dataclass(frozen=True, eq=False)
class _CrossTables:
    """Per model and parameters, the ``(M, M)`` tables :func:`_grow` tests pairs against.

    ``stack``: ``lo``, ``hi`` (allowed range), ``A`` (inf where unknown), ``D``, the link fit
    tolerance, the Eq. 5 ``2(A² + floor²)`` and ``rigid`` (1.0 where ``A <= link_sd_mm``),
    stacked ``(7, M, M)``. ``sd_inf``: ``A`` with inf where unknown; ``tmpl_ok``: ``(M,)``;
    ``template``: the template pose with 0 where unknown ``(M, 3)``; ``attached``: per body,
    the other markers with a template position, most rigidly attached first (largest ``A`` to
    the body's markers, finite only), and the same padded with -1 ``(B, L)``.
    """

    stack: FloatArray
    sd_inf: FloatArray
    tmpl_ok: BoolArray
    template: FloatArray
    attached: tuple[IntArray, ...]
    attached_pad: IntArray


def _cross_tables(model: SubjectModel, p: IdentifyParams) -> _CrossTables:
    def make() -> _CrossTables:
        margin = p.cross_margin_mm + p.cross_margin_frac * model.dist_max
        lo = model.dist_min - margin
        if p.chain_ranges:
            if not p.chain_keep_min:
                lo = np.where(np.isfinite(model.dist_min), -np.inf, np.nan)
            hi = _chain_bound(model, p.link_sd_mm) + margin
        else:
            hi = model.dist_max + margin
        sd_all = np.where(np.isfinite(model.sd), model.sd, np.inf)
        fit = p.tol_sd * sd_all + p.tol_mm + p.link_mm
        var2 = 2.0 * (sd_all**2 + p.score_sd_floor_mm**2)
        rigid = (sd_all <= p.link_sd_mm).astype(np.float64)
        stack = np.stack([lo, hi, sd_all, model.mean, fit, var2, rigid])
        tmpl_ok = np.all(np.isfinite(model.template), axis=1)
        member = np.zeros((len(model.bodies), model.n_markers), dtype=bool)
        for b, body in enumerate(model.bodies):
            member[b, list(body)] = True
        # per body, each other marker's largest A to it; the finite ones, smallest first
        worst = np.where(member[:, None, :], sd_all[None], -np.inf).max(axis=2)  # (B, M)
        ok = tmpl_ok[None] & ~member & np.isfinite(worst)
        order = np.argsort(np.where(ok, worst, np.inf), axis=1, kind="stable")
        count = ok.sum(axis=1)
        attached = [order[b, : count[b]] for b in range(member.shape[0])]
        width = max(int(count.max(initial=0)), 1)
        pad = np.where(np.arange(width)[None] < count[:, None], order[:, :width], -1)
        return _CrossTables(
            stack, sd_all, tmpl_ok, np.nan_to_num(model.template), tuple(attached), pad
        )

    key = (
        "cross",
        p.chain_ranges,
        p.chain_keep_min,
        p.cross_margin_mm,
        p.cross_margin_frac,
        p.link_sd_mm,
        p.tol_sd,
        p.tol_mm,
        p.link_mm,
        p.score_sd_floor_mm,
    )
    return _per_model(model, key, make)


def _bounds(
    matches: list[_BodyMatches], usable: list[BoolArray], consider: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """Per body, its best match's score (-inf: not looked for / none) and best usable one's."""
    nb = len(matches)
    top = np.full(nb, -np.inf)
    reach = np.zeros(nb)
    for b in range(nb):
        mt = matches[b]
        if consider[b] and mt.score.size:
            top[b] = mt.score[0]
            u = usable[b]
            first = int(np.argmax(u))
            reach[b] = mt.score[first] if u[first] else 0.0
    return top, reach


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
    beat: float = -np.inf,
    trained: int | None = None,
) -> _Hyp | None:
    """Grow one hypothesis from the seed body match (or the known markers) over the skeleton.

    The next body is the one most rigidly attached to those placed (shared markers first), so
    each is checked against its close neighbours: shared markers on the same point, no point
    for two markers, pairs with ``A <= link_sd_mm`` within ``tol_sd·A + tol_mm + link_mm`` of
    ``D``, every pair within its widened training range. Among consistent matches the one that
    also fits its rigid neighbours best (Eq. 5 over those pairs) wins.

    Returns ``None`` as soon as the hypothesis cannot score above ``beat`` (its bodies so far
    plus the best usable match of each body left).
    """
    m = model.n_markers
    nb = len(bodies)
    ct = _cross_tables(model, p)
    stack = ct.stack
    links = _body_links(model)
    assign = np.full(m, -1, dtype=np.intp)
    pos = known_pos.copy()
    owner = np.full(g.pts.shape[0], -1, dtype=np.intp)  # marker of this subject using a point
    is_placed = np.all(np.isfinite(pos), axis=1)
    body_score = np.zeros(nb)
    n_consider = max(int(np.count_nonzero(consider)), 1)
    top, reach0 = _bounds(matches, usable, consider)
    reach = reach0.copy()  # the best usable score of each body: the hypothesis's score bound
    rem = np.isfinite(top)
    attach = np.full(nb, np.inf)  # how rigidly each body is attached to those placed
    any_near = False
    if is_placed.any():  # bodies holding known markers count as placed
        for b in range(nb):
            if np.any(is_placed[bodies[b]]):
                attach = np.minimum(attach, links[:, b])
                any_near = True
    if seed is not None:
        reach[seed[0]] = matches[seed[0]].score[seed[1]] if usable[seed[0]][seed[1]] else 0.0
    limit = beat * n_consider + 1e-9  # equal is not above: ties go to the first
    if reach[rem].sum() <= limit:
        return None
    first = True
    while rem.any():
        if first and seed is not None:
            b = seed[0]
        else:
            cand = np.flatnonzero(rem)
            if any_near:
                b = int(cand[np.lexsort((-top[cand], attach[cand]))[0]])
            else:
                b = int(cand[int(np.argmax(top[cand]))])
        rem[b] = False
        if body_score.sum() + reach[rem].sum() + reach[b] <= limit:
            return None
        mt = matches[b]
        if first and seed is not None:
            ok = np.zeros(mt.score.size, dtype=bool)
            ok[seed[1]] = usable[b][seed[1]]
        else:
            ok = usable[b].copy()
        first = False
        if not ok.any():
            continue
        body = bodies[b]
        rows = mt.rows
        present = rows >= 0
        safe = np.maximum(rows, 0)
        cur = assign[body]
        ok &= np.all(~present | (cur < 0) | (rows == cur), axis=1)
        # a point may not serve two markers of this subject
        o = owner[safe]
        ok &= ~np.any(present & (o >= 0) & (o != body), axis=1)
        # cross-body distances to markers already placed (or known)
        others = is_placed.copy()
        others[body] = False
        placed = np.flatnonzero(others)
        bonus: FloatArray | None = None
        if placed.size and ok.any():
            diff = g.pts[safe][:, :, None, :] - pos[placed]
            d = np.sqrt(np.einsum("knpi,knpi->knp", diff, diff))
            # NaN range (never co-visible): no test
            lo, hi, _, mean, fit, var2, rigid = stack[:, body[:, None], placed[None, :]]
            pres3 = present[:, :, None]
            ok &= ~np.any(((d < lo) | (d > hi)) & pres3, axis=(1, 2))
            n_rigid = int(np.count_nonzero(rigid))
            if n_rigid:
                dev = d - mean
                use = (rigid > 0) & pres3
                n_use = use.sum(axis=(1, 2))
                fits = (use & (np.abs(dev) <= fit)).sum(axis=(1, 2))
                # a distinctive match (4+ markers fitting the body well) needs no links
                strong = (present.sum(axis=1) >= 4) & (mt.score >= p.strong_score)
                ok &= (fits >= p.link_min_share * np.maximum(n_use, 1)) | (n_use == 0) | strong
                bonus = (np.exp(-(dev**2) / var2) * use).sum(axis=(1, 2)) / n_rigid
        pick = np.flatnonzero(ok)
        if pick.size == 0:
            continue
        if pick.size > 1 and placed.size:
            pick = _upright(ct, b, body, rows[pick], pick, others, pos, g.pts, p)
        value = mt.score[pick] if bonus is None else mt.score[pick] + bonus[pick]
        r = int(pick[int(np.argmax(value))])
        body_score[b] = mt.score[r]
        attach = np.minimum(attach, links[:, b])
        any_near = True
        sel = present[r]
        mk = body[sel]
        pt = rows[r][sel]
        assign[mk] = pt
        pos[mk] = g.pts[pt]
        owner[pt] = mk
        is_placed[mk] = True
    _unflip(model, assign, body_score, pos, g.n_real, p, trained)
    score = float(body_score[consider].sum() / n_consider)
    if _mirror_vote(model, pos, p) > 0:
        score = 0.0
    real = assign[(assign >= 0) & (assign < g.n_real)]
    return _Hyp(assign, body_score, score, np.unique(real))


@dataclass(frozen=True, eq=False)
class _Padded:
    """A subject's body matches padded to ``(B, K, W)``: point per slot (-1), score (-inf pad),
    and each body's markers ``(B, W)`` (-1 pad)."""

    rows: IntArray
    score: FloatArray
    marker: IntArray


def _padded(bodies: list[IntArray], matches: list[_BodyMatches]) -> _Padded:
    nb = len(bodies)
    kk = max((mt.score.size for mt in matches), default=0)
    w = max((b.size for b in bodies), default=1)
    rows = np.full((nb, max(kk, 1), w), -1, dtype=np.intp)
    score = np.full((nb, max(kk, 1)), -np.inf)
    marker = np.full((nb, w), -1, dtype=np.intp)
    for b, (body, mt) in enumerate(zip(bodies, matches, strict=True)):
        marker[b, : body.size] = body
        rows[b, : mt.score.size, : body.size] = mt.rows
        score[b, : mt.score.size] = mt.score
    return _Padded(rows, score, marker)


def _grow_many(
    g: _Graph,
    model: SubjectModel,
    pad: _Padded,
    usable: list[BoolArray],
    consider: BoolArray,
    seeds: list[tuple[int, int]],
    p: IdentifyParams,
    beat: float = -np.inf,
    trained: int | None = None,
) -> list[_Hyp | None]:
    """:func:`_grow` from several seeds at once (no known markers), in lockstep.

    Hypothesis ``h`` visits the same bodies in the same order and makes the same choices as
    ``_grow`` from its seed would; every step is vectorised over the hypotheses.
    """
    n_h = len(seeds)
    m = model.n_markers
    nb, kk, _ = pad.rows.shape
    ct = _cross_tables(model, p)
    stack = ct.stack
    links = _body_links(model)
    n_pts = g.pts.shape[0]
    hs = np.arange(n_h)
    use_ok = np.zeros((nb, kk), dtype=bool)
    for bi, u in enumerate(usable):
        use_ok[bi, : u.size] = u
    top, reach0 = _bounds_padded(pad, use_ok, consider)
    n_consider = max(int(np.count_nonzero(consider)), 1)
    assign = np.full((n_h, m), -1, dtype=np.intp)
    pos = np.full((n_h, m, 3), np.nan)
    owner = np.full((n_h, n_pts), -1, dtype=np.intp)
    is_placed = np.zeros((n_h, m), dtype=bool)
    body_score = np.zeros((n_h, nb))
    reach = np.repeat(reach0[None], n_h, axis=0)
    sb = np.array([s[0] for s in seeds], dtype=np.intp)
    sr = np.array([s[1] for s in seeds], dtype=np.intp)
    reach[hs, sb] = np.where(use_ok[sb, sr], pad.score[sb, sr], 0.0)
    rem = np.repeat(np.isfinite(top)[None], n_h, axis=0)
    attach = np.full((n_h, nb), np.inf)
    limit = beat * n_consider + 1e-9
    alive = reach.sum(axis=1, where=rem) > limit
    att_pad = ct.attached_pad
    first = True
    while True:
        active = alive & np.any(rem, axis=1)
        if not active.any():
            break
        b: IntArray
        if first:
            b = sb.copy()
        else:
            m1 = np.min(np.where(rem, attach, np.inf), axis=1)
            tie = rem & (attach == m1[:, None])
            b = np.argmax(np.where(tie, top[None], -np.inf), axis=1)
        b = np.where(active, b, 0)
        rem[hs[active], b[active]] = False
        bound = body_score.sum(axis=1) + reach.sum(axis=1, where=rem) + reach[hs, b]
        alive &= ~active | (bound > limit)
        active &= alive
        if first:
            ok = (np.arange(kk)[None] == sr[:, None]) & use_ok[sb, sr][:, None]
            first = False
        else:
            ok = use_ok[b].copy()
        ok &= active[:, None]
        if not ok.any():
            continue
        rows = pad.rows[b]  # (H, K, W)
        present = rows >= 0
        safe = np.maximum(rows, 0)
        bm = pad.marker[b]  # (H, W)
        bvalid = bm >= 0
        bsafe = np.maximum(bm, 0)
        cur = np.where(bvalid, np.take_along_axis(assign, bsafe, axis=1), -1)[:, None, :]
        ok &= np.all(~present | (cur < 0) | (rows == cur), axis=2)
        o = owner[hs[:, None, None], safe]
        ok &= ~np.any(present & (o >= 0) & (o != bm[:, None, :]), axis=2)
        others = is_placed.copy()
        hh, jj = np.nonzero(bvalid)
        others[hh, bm[hh, jj]] = False
        has_placed = np.any(others, axis=1)
        bonus = np.zeros((n_h, kk))
        # cross-body tests, on the candidate rows only and the markers placed somewhere
        th, tk = np.nonzero(ok & has_placed[:, None])
        if th.size:
            cols = np.flatnonzero(np.any(others, axis=0))
            pn = present[th, tk]  # (N, W)
            pos_n = pos[th][:, cols]  # (N, U, 3)
            diff = g.pts[safe[th, tk]][:, :, None, :] - pos_n[:, None]
            d = np.sqrt(np.einsum("nwui,nwui->nwu", diff, diff))  # NaN: not placed
            lo, hi, _, mean, fit, var2, rigid = stack[:, bsafe[th][:, :, None], cols]
            pair = bvalid[th][:, :, None] & others[th][:, None, cols]  # (N, W, U)
            p3 = pn[:, :, None] & pair
            good = ~np.any(((d < lo) | (d > hi)) & p3, axis=(1, 2))
            rig = (rigid > 0) & pair
            n_rigid = np.count_nonzero(rig, axis=(1, 2))
            dev = d - mean
            use = rig & pn[:, :, None]
            n_use = use.sum(axis=(1, 2))
            fits = (use & (np.abs(dev) <= fit)).sum(axis=(1, 2))
            strong = (pn.sum(axis=1) >= 4) & (pad.score[b[th], tk] >= p.strong_score)
            link_ok = (fits >= p.link_min_share * np.maximum(n_use, 1)) | (n_use == 0) | strong
            good &= link_ok | (n_rigid == 0)
            ok[th, tk] = good
            gauss = np.where(use, np.exp(-(dev**2) / var2), 0.0).sum(axis=(1, 2))
            bonus[th, tk] = np.where(n_rigid > 0, gauss / np.maximum(n_rigid, 1), 0.0)
        # mirror images relative to the placed neighbours (see _upright)
        multi = (np.count_nonzero(ok, axis=1) > 1) & has_placed
        if multi.any():
            att = att_pad[b]  # (H, L)
            av = (att >= 0) & np.take_along_axis(others, np.maximum(att, 0), axis=1)
            first2 = av & (np.cumsum(av, axis=1) <= 2)
            ext = np.full((n_h, 2), -1, dtype=np.intp)
            eh, el = np.nonzero(first2)
            slot = np.cumsum(first2, axis=1)[eh, el] - 1
            ext[eh, slot] = att[eh, el]
            ev = ext >= 0
            multi &= np.any(ev, axis=1)
            if multi.any():
                grp = np.concatenate([bm, ext], axis=1)  # (H, W + 2)
                shape = np.where((grp >= 0)[:, :, None], ct.template[np.maximum(grp, 0)], 0.0)
                p_ext = np.take_along_axis(pos, np.maximum(ext, 0)[:, :, None], axis=1)
                p_ext = np.nan_to_num(p_ext)
                xyz = np.concatenate(
                    [g.pts[safe], np.broadcast_to(p_ext[:, None], (n_h, kk, 2, 3))], axis=2
                )
                wb = present & (bvalid & ct.tmpl_ok[bsafe])[:, None, :]
                wgt = np.concatenate([wb, np.broadcast_to(ev[:, None, :], (n_h, kk, 2))], axis=2)
                wgt = wgt.astype(np.float64)
                test = multi[:, None] & ok & (wgt.sum(axis=2) >= 4)
                th, tk = np.nonzero(test)
                bad = np.zeros((n_h, kk), dtype=bool)
                if th.size:
                    proper, improper = _kabsch_rms(shape[th], xyz[th, tk], wgt[th, tk])
                    bad[th, tk] = proper > improper + p.mirror_margin_mm
                all_bad = ~np.any(ok & ~bad, axis=1)
                ok &= ~(bad & (multi & ~all_bad)[:, None])
        got = np.any(ok, axis=1)
        if not got.any():
            continue
        value = np.where(ok, pad.score[b] + bonus, -np.inf)
        r = np.argmax(value, axis=1)
        gh = hs[got]
        gb, gr = b[got], r[got]
        body_score[gh, gb] = pad.score[gb, gr]
        attach[gh] = np.minimum(attach[gh], links[gb])
        sel = present[gh, gr]  # (G, W)
        ih, jw = np.nonzero(sel)
        hh2 = gh[ih]
        mk = bm[gh][ih, jw]
        pt = rows[gh, gr][ih, jw]
        assign[hh2, mk] = pt
        pos[hh2, mk] = g.pts[pt]
        owner[hh2, pt] = mk
        is_placed[hh2, mk] = True
    out: list[_Hyp | None] = []
    for h in range(n_h):
        if not alive[h]:
            out.append(None)
            continue
        _unflip(model, assign[h], body_score[h], pos[h], g.n_real, p, trained)
        score = float(body_score[h, consider].sum() / n_consider)
        if _mirror_vote(model, pos[h], p) > 0:
            score = 0.0
        a = assign[h]
        real = a[(a >= 0) & (a < g.n_real)]
        out.append(_Hyp(a, body_score[h], score, np.unique(real)))
    return out


def _bounds_padded(
    pad: _Padded, use_ok: BoolArray, consider: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`_bounds` on padded matches."""
    has = np.isfinite(pad.score[:, 0]) & consider
    top = np.where(has, pad.score[:, 0], -np.inf)
    first = np.argmax(use_ok, axis=1)
    any_u = np.any(use_ok, axis=1)
    reach = np.where(has & any_u, pad.score[np.arange(pad.score.shape[0]), first], 0.0)
    return top, reach


def _upright(
    ct: _CrossTables,
    b: int,
    body: IntArray,
    rows: IntArray,
    pick: IntArray,
    others: BoolArray,
    pos: FloatArray,
    pts: FloatArray,
    p: IdentifyParams,
) -> IntArray:
    """Drop candidate matches that are mirror images relative to their placed neighbours.

    Swapping two symmetric markers of a small body (inner/outer wrist) is a reflection that
    distances cannot see: the body ``b`` plus its two most rigidly attached placed markers
    (``others``: ``(M,)`` placed outside the body) is fitted to the template pose with and
    without reflection. Keeps ``pick`` if all would go.
    """
    att = ct.attached[b]
    ext = att[others[att]][:2]
    if ext.size == 0:
        return pick
    grp = np.concatenate([body, ext])
    shape = ct.template[grp]
    k = rows.shape[0]
    xyz = np.concatenate(
        [pts[np.maximum(rows, 0)], np.broadcast_to(pos[ext], (k, ext.size, 3))], axis=1
    )
    w = np.ones((k, grp.size))
    w[:, : body.size] = (rows >= 0) & ct.tmpl_ok[body]
    test = w.sum(axis=1) >= 4
    if not test.any():
        return pick
    proper, improper = _kabsch_rms(shape, xyz[test], w[test])
    bad = np.zeros(k, dtype=bool)
    bad[test] = proper > improper + p.mirror_margin_mm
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
    member = np.zeros((len(model.bodies), model.n_markers), dtype=bool)
    for b, body in enumerate(model.bodies):
        member[b, list(body)] = known[list(body)]
    # per body, each other known marker's largest A to its known markers; the two smallest
    # (stable: the first in marker order on a tie), if finite
    worst = np.where(member[:, None, :], sd[None], -np.inf).max(axis=2)  # (B, M)
    others = known[None] & ~member
    two = np.argsort(np.where(others, worst, np.inf), axis=1, kind="stable")[:, :2]
    keep = np.take_along_axis(others & np.isfinite(worst), two, axis=1)
    groups: list[list[int]] = []
    for b, body in enumerate(model.bodies):
        grp = [i for i in body if known[i]] + [int(x) for x in two[b][keep[b]]]
        if len(grp) >= 4:
            groups.append(grp)
    shapes, idx = _template_groups(model, groups)
    if len(_GROUPS) > 256:
        _GROUPS.clear()
    _GROUPS[id(model.mean)] = (model, shapes, idx)
    return shapes, idx


def _template_groups(
    model: SubjectModel, groups: Sequence[Sequence[int]]
) -> tuple[FloatArray, IntArray]:
    """Marker groups padded to one width: their template shapes ``(G, W, 3)`` (0 in padding)
    and marker indices ``(G, W)`` (-1 padding)."""
    width = max((len(x) for x in groups), default=4)
    idx = np.full((len(groups), width), -1, dtype=np.intp)
    for k, grp in enumerate(groups):
        idx[k, : len(grp)] = grp
    shapes = np.where((idx >= 0)[:, :, None], model.template[np.maximum(idx, 0)], 0.0)
    return shapes, idx


def _rigid_clusters(model: SubjectModel, trained: int | None) -> tuple[FloatArray, IntArray]:
    """The model's rigid clusters of 4+ markers with a known template position, padded.

    A cluster is a body of 4+ markers, or two bodies sharing two markers (two triangles on a
    foot: ankle-heel-fifth metatarsal and heel-toe-fifth metatarsal), with no other marker
    added: unlike the chirality groups, nothing that only happened to stay near the body in
    training. Only the first ``trained`` bodies count (None: all): the hubless bodies added for
    matching (:func:`_matching_model`) are as rigid as their hub's bodies, but no more (both
    shoulders and upper arms of a synthetic subject: a shape that turns over as the arms
    rise). Returns template shapes ``(C, W, 3)`` and marker indices ``(C, W)`` (-1 padding).
    """
    n_bodies = len(model.bodies) if trained is None else trained

    def make() -> tuple[FloatArray, IntArray]:
        known = np.all(np.isfinite(model.template), axis=1)
        sets: list[tuple[int, ...]] = []
        bodies = [frozenset(b) for b in model.bodies[:n_bodies]]
        cands = [b for b in bodies if len(b) >= 4]
        for i, a in enumerate(bodies):
            cands += [a | b for b in bodies[i + 1 :] if len(a & b) >= 2 and len(a | b) >= 4]
        for c in cands:
            key = tuple(sorted(i for i in c if known[i]))
            if len(key) >= 4 and key not in sets:
                sets.append(key)
        return _template_groups(model, sets)

    return _per_model(model, ("rigid_clusters", n_bodies), make)


def _unflip(
    model: SubjectModel,
    assign: IntArray,
    body_score: FloatArray,
    pos: FloatArray,
    n_real: int,
    p: IdentifyParams,
    trained: int | None = None,
) -> None:
    """Take back the bodies of a hypothesis that put a rigid cluster on a mirror image.

    A rigid cluster (:func:`_rigid_clusters`) placed in full that fits the template pose
    mirrored within ``mirror_fit_mm`` and as it is ``mirror_veto_mm`` worse is on the wrong
    points: a leg taken on the other leg's (a foot is as chiral as a hand; its bodies are
    triangles, each its own mirror image). Every body holding one of its markers loses its
    score, and the real points of markers no scoring body holds are given back; ``assign``,
    ``body_score`` and ``pos`` (``(M, 3)``, NaN unplaced) change in place. The rest of the
    hypothesis stands: the chirality vote (:func:`_mirror_vote`) of the groups placed right
    would outvote the cluster, and the whole subject is not lost for one foot.
    """
    if p.mirror_veto_mm <= 0:
        return
    shapes, idx = _rigid_clusters(model, trained)
    if idx.shape[0] == 0:
        return
    slot = np.maximum(idx, 0)
    full = np.all(np.all(np.isfinite(pos[slot]), axis=2) | (idx < 0), axis=1)
    if not full.any():
        return
    w = (idx[full] >= 0).astype(np.float64)
    proper, improper = _kabsch_rms(shapes[full], np.nan_to_num(pos[slot[full]]), w)
    flip = (improper <= p.mirror_fit_mm) & (proper >= improper + p.mirror_veto_mm)
    if not flip.any():
        return
    bad = np.zeros(model.n_markers, dtype=bool)
    rows = idx[full][flip]
    bad[rows[rows >= 0]] = True
    held = np.zeros(model.n_markers, dtype=bool)
    for b, body in enumerate(model.bodies):
        if bad[list(body)].any():
            body_score[b] = 0.0
        elif body_score[b] > 0:
            held[list(body)] = True
    off = (assign >= 0) & (assign < n_real) & ~held
    assign[off] = -1
    pos[off] = np.nan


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
    nonempty = [b for b, mt in enumerate(matches) if mt.score.size]
    if not nonempty:
        return []
    score = np.concatenate([matches[b].score for b in nonempty])
    size = np.concatenate([np.count_nonzero(matches[b].rows >= 0, axis=1) for b in nonempty])
    body = np.concatenate([np.full(matches[b].score.size, b) for b in nonempty])
    row = np.concatenate([np.arange(matches[b].score.size) for b in nonempty])
    ok = np.flatnonzero(np.concatenate([usable[b] for b in nonempty]))
    value = score[ok] * (1.0 + 0.1 * size[ok])
    best = ok[np.argsort(-value, kind="stable")[:n]]
    return [(int(body[i]), int(row[i])) for i in best]


def _fill_state(
    g: _Graph, model: SubjectModel, h: _Hyp, known_pos: FloatArray, taken: BoolArray
) -> tuple[FloatArray, BoolArray, FloatArray, BoolArray]:
    """Positions of the placed and known markers, which are placed, ``A`` (``inf`` unknown),
    and the free real points: what :func:`_fill` and :func:`_fill_pairs` start from."""
    pos = known_pos.copy()
    placed = h.assign >= 0
    pos[placed] = g.pts[h.assign[placed]]
    have = np.all(np.isfinite(pos), axis=1)
    sd = np.where(np.isfinite(model.sd), model.sd, np.inf)
    free = g.free[: g.n_real] & ~taken[: g.n_real]
    return pos, have, sd, free


def _mate_fit(
    g: _Graph,
    model: SubjectModel,
    sd: FloatArray,
    pos: FloatArray,
    free: BoolArray,
    m: int,
    mates: IntArray,
    p: IdentifyParams,
) -> tuple[IntArray, FloatArray]:
    """Free real points whose distance to every one of ``mates`` matches marker ``m``'s ``D``
    within ``tol_sd·A + tol_mm`` (candidates from the ring around the first mate), and their
    Eq. 5 terms, one column per mate."""
    d_m = model.mean[m, mates]
    a_m = sd[m, mates]
    tol = p.tol_sd * a_m + p.tol_mm
    real = g.pts[: g.n_real]
    diff = np.linalg.norm(real - pos[mates[0]], axis=1)
    cand = np.flatnonzero(free & (np.abs(diff - d_m[0]) <= tol[0]))
    dev = np.linalg.norm(real[cand][:, None, :] - pos[mates][None], axis=2) - d_m[None]
    ok = np.all(np.abs(dev) <= tol[None], axis=1)
    terms = np.exp(-(dev[ok] ** 2) / (2.0 * (a_m**2 + p.score_sd_floor_mm**2)))
    return cand[ok], terms


def _fill(
    g: _Graph,
    model: SubjectModel,
    h: _Hyp,
    want: BoolArray,
    known_pos: FloatArray,
    taken: BoolArray,
    p: IdentifyParams,
    sd_max: float,
) -> bool:
    """Give wanted, unplaced markers of a found subject the free point their rigid mates imply.

    Mates are the placed markers whose ``A`` to the marker is at most ``sd_max``.
    Updates ``h.assign`` and ``taken`` in place; returns whether a marker was placed. Candidates
    lie in the ring around one mate; every mate's distance must match ``D`` within
    ``tol_sd·A + tol_mm``; markers take points best-first (Eq. 5 over their mates), one point
    per marker.
    """
    pos, have, sd, free = _fill_state(g, model, h, known_pos, taken)
    offers: list[tuple[float, int, int]] = []
    for m in np.flatnonzero(want & ~have):
        mates = np.flatnonzero(have & (sd[m] <= sd_max))
        mates = mates[mates != m]
        if mates.size < p.fill_min_mates:
            continue
        cand, terms = _mate_fit(g, model, sd, pos, free, int(m), mates, p)
        if cand.size == 0:
            continue
        sc = terms.mean(axis=1)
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


def _fill_pairs(
    g: _Graph,
    model: SubjectModel,
    h: _Hyp,
    want: BoolArray,
    known_pos: FloatArray,
    taken: BoolArray,
    p: IdentifyParams,
) -> bool:
    """Place two wanted markers together where each has too few placed rigid mates alone.

    A hidden hub marker (an ankle in every 3-marker foot body) leaves each of its bodies two
    markers, and a shank marker next to it one placed mate (the knee): neither a body match nor
    :func:`_fill` can place them. Two unplaced markers rigid to each other (``A`` at most
    ``fill_pair_sd_mm``, as to their mates) with at least one placed mate each are a body of
    three or more: each marker's candidates fit all its placed mates' ``D`` within
    ``tol_sd·A + tol_mm``, the pair's distance fits theirs, and Eq. 5 over all those pairs
    ranks the offers (best first, one point per marker). Updates ``h.assign`` and ``taken``;
    returns whether it placed any.
    """
    pos, have, sd, free = _fill_state(g, model, h, known_pos, taken)
    real = g.pts[: g.n_real]
    # per marker: candidate points fitting every placed mate, and their summed Eq. 5 terms
    cands: dict[int, tuple[IntArray, FloatArray, int]] = {}
    for m in np.flatnonzero(want & ~have):
        mates = np.flatnonzero(have & (sd[m] <= p.fill_pair_sd_mm))
        mates = mates[mates != m]
        if mates.size == 0 or mates.size >= max(p.fill_min_mates, 1):
            continue  # no anchor, or enough for _fill alone
        c, terms = _mate_fit(g, model, sd, pos, free, int(m), mates, p)
        if c.size:
            cands[int(m)] = (c, terms.sum(axis=1), int(mates.size))
    offers: list[tuple[float, int, int, int, int]] = []
    keys = sorted(cands)
    for i, u in enumerate(keys):
        for v in keys[i + 1 :]:
            if sd[u, v] > p.fill_pair_sd_mm:
                continue
            cu, su, ku = cands[u]
            cv, sv, kv = cands[v]
            dev = np.linalg.norm(real[cu][:, None, :] - real[cv][None], axis=2) - model.mean[u, v]
            ok = (np.abs(dev) <= p.tol_sd * sd[u, v] + p.tol_mm) & (cu[:, None] != cv[None])
            if not ok.any():
                continue
            link = np.exp(-(dev**2) / (2.0 * (sd[u, v] ** 2 + p.score_sd_floor_mm**2)))
            sc = np.where(ok, (su[:, None] + sv[None] + link) / (ku + kv + 1), -1.0)
            a, b = np.unravel_index(int(np.argmax(sc)), sc.shape)
            offers.append((float(sc[a, b]), u, int(cu[a]), v, int(cv[b])))
    offers.sort(key=lambda x: -x[0])
    changed = False
    for score, u, pu, v, pv in offers:
        if score < p.min_body_score or taken[pu] or taken[pv]:
            continue
        if h.assign[u] >= 0 or h.assign[v] >= 0:
            continue
        h.assign[u], h.assign[v] = pu, pv
        taken[pu] = taken[pv] = True
        changed = True
    return changed


def _relaxed(p: IdentifyParams) -> IdentifyParams:
    """The relaxed pass's parameters (step 5 of :func:`identify`)."""
    return dataclasses.replace(
        p,
        chain_ranges=True,
        chain_keep_min=False,
        relaxed_pass=False,
        tol_mm=max(p.tol_mm, p.relaxed_tol_mm),
    )


def prepare(
    models: Sequence[SubjectModel], params: IdentifyParams | None = None, *, relaxed: bool = True
) -> None:
    """Build the per-model tables :func:`identify` uses with ``params``, so that its first call
    does not pay for them (on five 45-marker subjects they are half of that call's time).

    ``relaxed=False``: the main pass's tables only (the relaxed pass needs its own, a third of
    the time, and only for subjects with a body not found). A labeler started from models, or
    a worker process sent them, calls this once; the tables are cached per model arrays
    (bounded), as :func:`identify` caches them itself, so a second call builds only what is
    missing.
    """
    p = params or IdentifyParams()
    passes = [p, _relaxed(p)] if p.relaxed_pass and relaxed else [p]
    for given in models:
        model = given
        for q in passes:  # the relaxed pass extends the main pass's matching model
            model = _matching_model(model, q)
            _body_tables(model, q)
            _cross_tables(model, q)
            _body_links(model)
            _chirality_groups(model)
            _rigid_clusters(model, len(given.bodies))


def identify(
    models: Sequence[SubjectModel],
    points: FloatArray,
    *,
    params: IdentifyParams | None = None,
    exclude: BoolArray | None = None,
    wanted: Sequence[BoolArray | None] | None = None,
    known: Sequence[FloatArray | None] | None = None,
    trained_bodies: Sequence[int] | None = None,
) -> Identification:
    """Find each model's markers among ``points`` with no labeled frame and no prediction.

    ``points`` is ``(P, 3)`` mm (NaN rows are ignored). ``exclude`` ``(P,)`` marks points
    already taken (e.g. labeled by the tracker). ``wanted``, per model, ``(M,)`` markers to look
    for (default all; only bodies containing a wanted marker are matched). ``known``, per model,
    ``(M, 3)`` positions of markers already tracked (NaN where unknown): they anchor the subject
    (cross-body consistency) and fix their slots in bodies being matched. ``trained_bodies``,
    per model, how many of its bodies are its own, the rest added for matching (default: all;
    the relaxed pass looks again with the models :func:`_matching_model` extended). Returns one
    :class:`SubjectIdentification` per model, in order; no point is given to two markers.
    """
    p = params or IdentifyParams()
    given = models
    models = [_matching_model(m, p) for m in given]
    # the models' own bodies, before the hubless ones
    trained = [len(m.bodies) for m in given] if trained_bodies is None else list(trained_bodies)
    if len(trained) != len(given):
        raise InputError(
            f"trained_bodies needs one entry per model ({len(given)}), got {len(trained)}"
        )
    for k, (n, m) in enumerate(zip(trained, given, strict=True)):
        if not 0 <= n <= len(m.bodies):
            raise InputError(f"trained_bodies[{k}] must be in [0, {len(m.bodies)}], got {n!r}")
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
        if cons.any():
            radius = max(radius, float(_body_tables(model, p).radius[cons].max()))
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
        shared = not kn_mask.any()
        todo = [
            b
            for b in range(len(bodies))
            if consider[k][b] and not (shared and (id(model.mean), b) in cache)
        ]
        fresh = _match_bodies(g, k, model, np.array(todo, dtype=np.intp), p)
        mlist: list[_BodyMatches] = []
        for b, body in enumerate(bodies):
            if not consider[k][b]:
                mlist.append(_BodyMatches(np.zeros((0, body.size), dtype=np.intp), np.zeros(0)))
                continue
            mt = fresh[b] if b in fresh else cache[(id(model.mean), b)]
            if b >= len(given[k].bodies):
                # a hubless body is for points not found yet: a match of known markers alone
                # says nothing new (and would count the subject as found by a body)
                new = np.any((mt.rows >= 0) & (mt.rows < g.n_real), axis=1)
                mt = _BodyMatches(mt.rows[new], mt.score[new])
            if shared:
                cache[(id(model.mean), b)] = mt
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

    def acceptable(k: int, h: _Hyp) -> bool:
        if h.score < p.min_subject_score:
            return False
        n_b = int(np.count_nonzero(h.body_score > 0))
        has_known = bool(np.all(np.isfinite(kpos[k]), axis=1).any())
        return n_b >= (1 if has_known else min(p.min_bodies, int(consider[k].sum())))

    memo: dict[int, dict[tuple[int, int], _Hyp | None]] = {k: {} for k in range(n_models)}
    scratch = [
        k
        for k in range(n_models)
        if consider[k].any() and not np.all(np.isfinite(kpos[k]), axis=1).any()
    ]
    alone = len(scratch) == 1
    padded: dict[int, _Padded] = {}

    def hypotheses(k: int) -> list[_Hyp]:
        us = usable_rows(k)
        # a subject with tracked markers grows from them; otherwise from its best body matches
        has_known = bool(np.all(np.isfinite(kpos[k]), axis=1).any())
        seeds: list[tuple[int, int] | None] = (
            [None] if has_known else list(_seeds(all_matches[k], us, max(p.seeds, p.retry_seeds)))
        )
        more = seeds[p.seeds :]
        seeds = seeds[: p.seeds]
        # a hypothesis that cannot beat the best acceptable one so far is not grown to the end
        # (only the best of a subject is ever chosen; ties go to the first)
        # settled: scores well and matched every body that has a usable match
        matchable = consider[k] & np.array([bool(u.any()) for u in us])

        def settled(h: _Hyp) -> bool:
            return h.score >= p.settled_score and bool(np.all(h.body_score[matchable] > 0))

        def grow(s: tuple[int, int] | None) -> _Hyp | None:
            return _grow(
                g, models[k], all_bodies[k], all_matches[k], us, consider[k], s, kpos[k], p,
                trained=trained[k],
            )  # fmt: skip

        def grow_many(todo: list[tuple[int, int]], beat: float) -> list[_Hyp | None]:
            if k not in padded:
                padded[k] = _padded(all_bodies[k], all_matches[k])
            return _grow_many(g, models[k], padded[k], us, consider[k], todo, p, beat, trained[k])

        out: list[_Hyp] = []
        beat = -np.inf
        if has_known or len(seeds) <= 1:
            for s in seeds:
                h = grow(s)
                if h is not None:
                    out.append(h)
            return out

        def holds(o: _Hyp, s: tuple[int, int]) -> bool:
            body = all_bodies[k][s[0]]
            return settled(o) and np.array_equal(o.assign[body], all_matches[k][s[0]].rows[s[1]])

        # the first seed alone: if it settles, the seeds it holds are not grown
        todo: list[tuple[int, int]] = []
        got: dict[tuple[int, int], _Hyp | None] = {}
        for i, s in enumerate(seeds):
            assert s is not None
            h = memo[k].get(s)
            if h is not None and not np.any(taken[h.points]):
                got[s] = h  # this seed's last hypothesis kept all its points
            elif i == 0:
                got[s] = grow(s)
            else:
                todo.append(s)
        for h in got.values():
            if h is not None and acceptable(k, h):
                beat = max(beat, h.score)
        early = [h for h in got.values() if h is not None]
        todo = [s for s in todo if not any(holds(o, s) for o in early)]
        if todo:
            got.update(zip(todo, grow_many(todo, beat), strict=True))
        # an accepted but poor best (a motion unlike the training one, or a pose where the
        # best body matches lead the growth astray: male's feet swapped left for right at a
        # cold start): more seeds, more chances
        for h in got.values():
            if h is not None and acceptable(k, h):
                beat = max(beat, h.score)
        if (alone or p.retry_crowd) and np.isfinite(beat) and beat < p.retry_score and more:
            todo = []
            for s in more:
                assert s is not None
                h = memo[k].get(s)
                if h is not None and not np.any(taken[h.points]):
                    got[s] = h
                else:
                    todo.append(s)
            if todo:
                got.update(zip(todo, grow_many(todo, beat), strict=True))
            seeds = seeds + list(more)
        memo[k].update(got)
        for s in seeds:
            assert s is not None
            h = got.get(s)
            if h is None or any(holds(o, s) for o in out):
                continue
            out.append(h)
        return out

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

    # 4. markers of found subjects whose bodies could not be matched (a mate was hidden);
    # a subject anchored by known markers is found even when none of its bodies matched
    anchored_only: set[int] = set()  # found by the fill alone: no relaxed pass (step 5)
    if p.fill_min_mates > 0:
        for k in range(n_models):
            if k in chosen or not np.all(np.isfinite(kpos[k]), axis=1).any():
                continue
            anchored_only.add(k)
            mk = models[k].n_markers
            empty = _Hyp(
                np.full(mk, -1, dtype=np.intp),
                np.zeros(len(models[k].bodies)),
                0.0,
                np.zeros(0, dtype=np.intp),
            )
            chosen[k] = empty
        for k, h in list(chosen.items()):
            # found by no body: only the rigid mates (a model off this session's placement
            # would otherwise fill from loose ones)
            sd_max = p.fill_pair_sd_mm if k in anchored_only else p.fill_sd_mm
            for _ in range(6):  # a filled marker can be the mate another one needs
                if _fill(g, models[k], h, want[k], kpos[k], taken, p, sd_max):
                    continue
                if not (p.fill_pairs and _fill_pairs(g, models[k], h, want[k], kpos[k], taken, p)):
                    break
            if k in anchored_only and not np.any(h.assign >= 0):
                del chosen[k]  # anchored, but nothing placed

    # 5. bodies still missing: a relaxed pass (motion-independent ranges) anchored on the
    # markers found, for motions unlike the training one
    if p.relaxed_pass:
        relaxed = _relaxed(p)
        for k, h in chosen.items():
            if k in anchored_only:
                continue  # no body of it matched: too little to anchor looser bodies on
            # markers of the bodies not matched (a matched body's absent marker was looked for
            # with the same body distances already, and by the fill)
            lost = np.zeros(models[k].n_markers, dtype=bool)
            nb = len(given[k].bodies)  # (a hubless body unmatched: its hub was not hidden)
            for bl in np.flatnonzero(consider[k][:nb] & (h.body_score[:nb] <= 0)):
                lost[list(models[k].bodies[int(bl)])] = True
            missing = want[k] & (h.assign < 0) & lost
            if not missing.any():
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
                trained_bodies=[trained[k]],
            ).subjects[0]
            new = more.assign >= 0
            if new.any():
                h.assign[new] = more.assign[new]
                taken[more.assign[new]] = True
                h.body_score = np.maximum(h.body_score, more.body_score)
                h.score = float(h.body_score[consider[k]].sum() / max(int(consider[k].sum()), 1))

    subjects = []
    for k, model in enumerate(given):
        nb = len(model.bodies)  # the given bodies (the hubless ones come after them)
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
        bs = hyp.body_score[:nb]
        subjects.append(SubjectIdentification(model.name, a, bs > 0, bs, hyp.score))
    return Identification(tuple(subjects), n_pts)
