"""Structure model: marker-pair distance statistics and rigid bodies.

The paper's Eq. 1 ``D_ij = mean_τ ||M_i^τ - M_j^τ||`` and Eq. 2 ``A_ij = σ(||M_i^τ - M_j^τ||)``
over the training frames (then over a sliding window of ``T`` frames), and the clustering of each
subject's markers into small rigid bodies whose internal distances barely vary (Section III-A).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.cluster.hierarchy import ClusterNode, linkage, to_tree
from scipy.spatial.distance import squareform

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


def pair_distance_stats(positions: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
    """Mean ``D`` (Eq. 1), standard deviation ``A`` (Eq. 2) and sample count of every pair.

    ``positions`` is ``(T, M, 3)`` with NaN gaps; a pair counts in the frames where both markers
    are present. Pairs never seen together get NaN.
    """
    return pair_stats_from_distances(pair_distances(positions))


def pair_distances(positions: FloatArray) -> FloatArray:
    """``(T, M, M)`` distance of every marker pair in every frame (NaN where either is missing).

    Computed once, it serves :func:`pair_stats_from_distances` and the other per-pair reductions
    of a training (ranges, the template's cost) without building the ``(T, M, M, 3)``
    differences again.
    """
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise InputError(f"positions must be (T, M, 3), got {positions.shape}")
    diff = positions[:, :, None, :] - positions[:, None, :, :]
    dist: FloatArray = np.sqrt((diff**2).sum(axis=3))  # ||M_i^τ - M_j^τ||
    return dist


def pair_stats_from_distances(dist: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
    """:func:`pair_distance_stats` from the ``(T, M, M)`` distances of :func:`pair_distances`."""
    seen = np.isfinite(dist)
    count = seen.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = np.where(seen, dist, 0.0).sum(axis=0)
        mean = total / count  # Eq. 1
        dev = np.where(seen, dist - mean[None], 0.0)
        sd = np.sqrt((dev**2).sum(axis=0) / count)  # Eq. 2
    mean[count == 0] = np.nan
    sd[count == 0] = np.nan
    return mean, sd, count.astype(np.intp)


@dataclass(frozen=True)
class ClusterParams:
    """Thresholds of the rigid-body clustering, with their defaults.

    ``rigid_sd_mm``: markers join one body only while every internal pair's distance deviation
    (complete linkage on ``A``) stays below this. ``min_size``/``max_size``: body sizes (the paper
    reports 3-8); a body smaller than ``min_size`` borrows the most rigidly attached markers of
    its neighbours (bodies then share markers, which ties the skeleton together).
    ``min_pair_frames``: a pair seen together in fewer training frames counts as non-rigid.
    ``distance_weight``: markers are clustered on ``sqrt(A² + (w·D)²)``, so two far-apart markers
    that merely stood still together in a calm training window (both feet, a hand resting on a
    thigh) are not taken for one rigid body; 0 clusters on ``A`` alone, as the paper does.
    """

    rigid_sd_mm: float = 6.0
    distance_weight: float = 0.02
    min_size: int = 3
    max_size: int = 6
    min_pair_frames: int = 5

    def __post_init__(self) -> None:
        if not 2 <= self.min_size <= self.max_size <= 8:
            raise InputError(
                f"body sizes must satisfy 2 <= min_size <= max_size <= 8, "
                f"got {self.min_size}, {self.max_size}"
            )
        if not self.rigid_sd_mm > 0:
            raise InputError(f"rigid_sd_mm must be positive, got {self.rigid_sd_mm}")


def _leaves(node: ClusterNode) -> list[int]:
    return [int(x) for x in node.pre_order()]


def cluster_rigid_bodies(
    sd: FloatArray,
    count: IntArray,
    params: ClusterParams = ClusterParams(),
    mean: FloatArray | None = None,
) -> list[IntArray]:
    """Cluster one subject's markers into rigid bodies from their pair deviations ``A``.

    With ``mean`` (``D``) given, the dissimilarity also grows with distance (``distance_weight``).
    Complete-linkage clustering of ``A`` (pairs with too few samples are treated as non-rigid),
    cut at ``rigid_sd_mm``; clusters larger than ``max_size`` are split along the tree; clusters
    smaller than ``min_size`` are extended by the markers most rigidly attached to all of their
    members. Every marker ends up in at least one body. Returns marker-index arrays (sorted).
    """
    m = sd.shape[0]
    if m == 0:
        return []
    if m <= params.min_size:
        return [np.arange(m, dtype=np.intp)]
    big = 1.0e6
    if mean is not None and params.distance_weight > 0:
        sd = np.sqrt(sd**2 + (params.distance_weight * mean) ** 2)
    a = np.where((count >= params.min_pair_frames) & np.isfinite(sd), sd, big)
    a = np.minimum(a, a.T)
    np.fill_diagonal(a, 0.0)
    tree = to_tree(linkage(squareform(a, checks=False), method="complete"))

    clusters: list[list[int]] = []
    stack = [tree]
    while stack:
        node = stack.pop()
        if node.is_leaf() or (node.dist <= params.rigid_sd_mm and node.count <= params.max_size):
            clusters.append(sorted(_leaves(node)))
        else:
            stack.extend([node.get_right(), node.get_left()])

    bodies: list[IntArray] = []
    for members in clusters:
        body = list(members)
        while len(body) < params.min_size:
            others = np.setdiff1d(np.arange(m), body)
            members_ = np.asarray(body, dtype=np.intp)
            worst = a[np.ix_(others, members_)].max(axis=1)  # complete linkage to the body
            body.append(int(others[np.argmin(worst)]))
        bodies.append(np.array(sorted(body), dtype=np.intp))
    # drop exact duplicates that extension can create
    unique: dict[tuple[int, ...], IntArray] = {}
    for b in bodies:
        unique.setdefault(tuple(int(x) for x in b), b)
    return sorted(unique.values(), key=lambda b: int(b[0]))


@dataclass
class BodyValidation:
    """How one body's training compares with the labeled first frame."""

    body: int
    max_sd_mm: float
    first_frame_max_z: float
    ok: bool
    problem: str = ""


@dataclass
class TrainingReport:
    """What training found; ``ok`` is False when the window should not be trusted."""

    frames: int
    bodies: list[list[str]] = field(default_factory=list)
    validations: list[BodyValidation] = field(default_factory=list)
    untracked: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def validate_bodies(
    bodies: Sequence[IntArray],
    mean: FloatArray,
    sd: FloatArray,
    first_frame: FloatArray,
    *,
    sd_floor: float,
    max_z: float,
    rigid_sd_mm: float,
) -> list[BodyValidation]:
    """Check each body against the labeled first frame (the paper's validation step).

    A body is bad when its distances in the labeled frame disagree with the trained ``D`` by more
    than ``max_z`` deviations (closest-point tracking went wrong during training) or when its
    internal deviation exceeds twice ``rigid_sd_mm`` (not enough motion separated its parts).
    """
    out: list[BodyValidation] = []
    for i, body in enumerate(bodies):
        iu, ju = np.triu_indices(len(body), 1)
        bi, bj = body[iu], body[ju]
        d0 = np.linalg.norm(first_frame[bi] - first_frame[bj], axis=1)
        z = np.abs(d0 - mean[bi, bj]) / np.maximum(sd[bi, bj], sd_floor)
        zmax = float(np.nanmax(z)) if np.isfinite(z).any() else 0.0
        sdmax = float(np.nanmax(sd[bi, bj])) if np.isfinite(sd[bi, bj]).any() else np.inf
        problem = ""
        if zmax > max_z:
            problem = f"first-frame distances differ from training by {zmax:.1f} deviations"
        elif sdmax > 2.0 * rigid_sd_mm:
            problem = f"internal distance deviation {sdmax:.1f} mm is not rigid"
        out.append(BodyValidation(i, sdmax, zmax, not problem, problem))
    return out


class SlidingPairStats:
    """Eq. 1-2 over a sliding window of ``T`` frames for a fixed list of marker pairs.

    Keeps running sums so each frame costs ``O(pairs)``; pairs not measured in a frame are left
    out of that frame.
    """

    def __init__(self, pairs_i: IntArray, pairs_j: IntArray, window: int) -> None:
        if window < 2:
            raise InputError(f"sliding window must be at least 2 frames, got {window}")
        self.i = pairs_i
        self.j = pairs_j
        self.window = window
        n = pairs_i.shape[0]
        self._buf = np.full((window, n), np.nan)
        self._head = 0
        self._sum = np.zeros(n)
        self._sumsq = np.zeros(n)
        self._count = np.zeros(n)
        self._ref = np.full(n, np.nan)

    def push(self, positions: FloatArray, measured: npt.NDArray[np.bool_]) -> None:
        """Add one frame (``positions`` ``(M, 3)``; only pairs with both ends measured count)."""
        both = measured[self.i] & measured[self.j]
        d = np.linalg.norm(positions[self.i] - positions[self.j], axis=1)
        fresh = both & np.isnan(self._ref)
        self._ref[fresh] = d[fresh]  # shift: sums of (d - ref) keep the variance accurate
        old = self._buf[self._head]
        had = np.isfinite(old)
        self._sum[had] -= old[had]
        self._sumsq[had] -= old[had] ** 2
        self._count[had] -= 1
        x = np.where(both, d - self._ref, np.nan)
        self._buf[self._head] = x
        self._sum[both] += x[both]
        self._sumsq[both] += x[both] ** 2
        self._count[both] += 1
        self._head = (self._head + 1) % self.window
        if self._head == 0:  # re-sum once per window so rounding never accumulates
            ok = np.isfinite(self._buf)
            vals = np.where(ok, self._buf, 0.0)
            self._sum = vals.sum(axis=0)
            self._sumsq = (vals**2).sum(axis=0)
            self._count = ok.sum(axis=0).astype(np.float64)

    def forget(self, markers: IntArray) -> None:
        """Drop every frame of the pairs that involve ``markers`` (their labels were wrong)."""
        hit = np.isin(self.i, markers) | np.isin(self.j, markers)
        self._buf[:, hit] = np.nan
        self._sum[hit] = 0.0
        self._sumsq[hit] = 0.0
        self._count[hit] = 0.0
        self._ref[hit] = np.nan

    def stats(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(D, A, count)`` per pair over the window (Eq. 1, Eq. 2); NaN where unseen."""
        with np.errstate(invalid="ignore", divide="ignore"):
            shift = self._sum / self._count
            var = np.maximum(self._sumsq / self._count - shift**2, 0.0)
        return self._ref + shift, np.sqrt(var), self._count.copy()


def train_bodies(
    window: FloatArray,
    subject_of: IntArray,
    params: ClusterParams | None = None,
    *,
    min_frames: int = 3,
    distances: FloatArray | None = None,
) -> tuple[list[IntArray], IntArray]:
    """Rigid bodies of every subject from labeled frames that may have gaps (Eq. 1-2, clustering).

    ``window`` is ``(T, M, 3)``, ``subject_of`` ``(M,)`` the subject index of each marker.
    Markers seen in fewer than ``min_frames`` frames are left out and returned as untracked.
    ``distances``: the window's ``(T, M, M)`` pair distances if the caller has them already
    (:func:`~mocaplabel.core.structure.pair_distances`). Returns the bodies (global marker
    indices) and the untracked marker indices.
    """
    params = params or ClusterParams()
    bodies: list[IntArray] = []
    untracked: list[IntArray] = []
    seen = np.all(np.isfinite(window), axis=2)
    for s in np.unique(subject_of):
        idx = np.flatnonzero(subject_of == s)
        known = idx[seen[:, idx].sum(axis=0) >= min_frames]
        untracked.append(np.setdiff1d(idx, known))
        if known.size == 0:
            continue
        if distances is None:
            mean, sd, count = pair_distance_stats(window[:, known])
        else:
            mean, sd, count = pair_stats_from_distances(distances[:, known][:, :, known])
        for body in cluster_rigid_bodies(sd, count, params, mean):
            bodies.append(known[body])
    missing = np.concatenate(untracked) if untracked else np.zeros(0, dtype=np.intp)
    return bodies, missing.astype(np.intp)
