"""Turn a labeled recording into what an optical system would emit, keeping the truth.

:func:`degrade` down-samples, hides markers in occlusion bursts, adds Gaussian noise, mixes in
ghost points and shuffles each frame, returning a :class:`~mocaplabel.sim.scene.Scene` that
records, for every emitted point, which marker it is (or :data:`~mocaplabel.sim.scene.GHOST`)
and the exact noise added. Everything is drawn from a numpy Generator seeded by ``seed``, one
independent stream per stage, so changing one parameter does not reshuffle the others.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording
from mocaplabel.sim.scene import GHOST, PAD, Scene

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

#: Padding (mm) added around the markers' bounding box for uniformly placed ghosts.
VOLUME_PADDING_MM = 200.0
#: Ghosts near a marker are at least this fraction of ``ghost_near_mm`` away from it.
GHOST_MIN_FRACTION = 0.2


def _check_length(occlusion_length: tuple[int, int]) -> tuple[int, int]:
    lo, hi = (int(x) for x in occlusion_length)
    if lo < 1 or hi < lo:
        raise InputError(
            f"occlusion_length must be (min, max) with 1 <= min <= max, got {occlusion_length}"
        )
    return lo, hi


def _hidden_fraction(rate: float, lo: int, hi: int) -> float:
    """Expected hidden fraction for burst start probability ``rate``.

    A sample is visible iff no burst covers it: a burst starting ``j`` frames earlier covers it
    when its length exceeds ``j``, so ``P(visible) = prod_j (1 - rate * P(L > j))``.
    """
    j = np.arange(hi)
    p_longer = np.clip((hi - np.maximum(j, lo - 1)) / (hi - lo + 1), 0.0, 1.0)
    return float(1.0 - np.prod(1.0 - rate * p_longer))


def occlusion_rate_for(fraction: float, occlusion_length: tuple[int, int] = (1, 20)) -> float:
    """Burst start probability per (marker, frame) that hides about ``fraction`` of samples
    with burst lengths uniform in ``occlusion_length`` (frames)."""
    lo, hi = _check_length(occlusion_length)
    if not 0.0 <= fraction < 1.0:
        raise InputError(f"occlusion fraction must be in [0, 1), got {fraction!r}")
    if fraction == 0.0:
        return 0.0
    a, b = 0.0, 1.0
    for _ in range(60):  # bisection: the hidden fraction grows with the rate
        mid = 0.5 * (a + b)
        if _hidden_fraction(mid, lo, hi) < fraction:
            a = mid
        else:
            b = mid
    return 0.5 * (a + b)


def _occlusion(
    rng: np.random.Generator, shape: tuple[int, int], rate: float, lo: int, hi: int, clean: int
) -> BoolArray:
    """Hidden mask ``(T, M)``: bursts start with probability ``rate`` at frames >= ``clean``."""
    n_frames, n_markers = shape
    start = rng.random(shape) < rate
    start[:clean] = False
    tt, mm = np.nonzero(start)
    length = rng.integers(lo, hi + 1, size=tt.size)
    # Difference array: +1 where a burst starts, -1 just after it ends; cumulative sum > 0.
    diff = np.zeros((n_frames + 1, n_markers), dtype=np.int32)
    np.add.at(diff, (tt, mm), 1)
    np.add.at(diff, (np.minimum(tt + length, n_frames), mm), -1)
    hidden: BoolArray = np.cumsum(diff[:-1], axis=0) > 0
    return hidden


def _ghosts(
    rng: np.random.Generator,
    truth: FloatArray,
    visible: BoolArray,
    rate: float,
    near_fraction: float,
    near_mm: float,
    clean: int,
    near_sd_mm: float | None = None,
) -> tuple[IntArray, FloatArray]:
    """Ghost count per frame ``(T,)`` and positions ``(T, G, 3)`` (NaN beyond the count).

    A near ghost is a random visible marker plus an offset: in a shell of radius
    ``[GHOST_MIN_FRACTION, 1] * near_mm``, or, with ``near_sd_mm``, Gaussian of that sd per axis.
    """
    n_frames = truth.shape[0]
    count = np.asarray(rng.poisson(rate, size=n_frames), dtype=np.intp)
    count[:clean] = 0
    g_max = int(count.max()) if n_frames else 0
    ghosts = np.full((n_frames, g_max, 3), np.nan)
    if g_max == 0:
        return count, ghosts
    tt, gg = np.nonzero(np.arange(g_max)[None, :] < count[:, None])
    n = tt.size
    # Uniform in the capture volume: the markers' bounding box, padded.
    finite = truth[np.isfinite(truth).all(axis=2)]
    lo = finite.min(axis=0) - VOLUME_PADDING_MM if finite.size else np.full(3, -2000.0)
    hi = finite.max(axis=0) + VOLUME_PADDING_MM if finite.size else np.full(3, 2000.0)
    pos = lo + (hi - lo) * rng.random((n, 3))
    # Near ones: a random visible marker of the frame plus a random offset in a shell.
    n_vis = visible.sum(axis=1)
    near = (rng.random(n) < near_fraction) & (n_vis[tt] > 0)
    rank = np.floor(rng.random(n) * n_vis[tt]).astype(np.intp)
    direction = rng.standard_normal((n, 3))
    if near_sd_mm is None:
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        offset = near_mm * rng.uniform(GHOST_MIN_FRACTION, 1.0, n)[:, None] * direction
    else:
        offset = near_sd_mm * direction
    if near.any():
        cum = np.cumsum(visible[tt[near]], axis=1)
        marker = np.argmax(cum > rank[near, None], axis=1)
        pos[near] = truth[tt[near], marker] + offset[near]
    ghosts[tt, gg] = pos
    return count, ghosts


def _with_extra_ghosts(
    ghosts: FloatArray, count: IntArray, extra: FloatArray, n_frames: int
) -> tuple[FloatArray, IntArray]:
    """Synthetic ghosts ``(T, G, 3)`` (``count`` per frame) with ``extra``'s finite points
    packed in after them, frame by frame: the new ``(T, G', 3)`` array and counts."""
    more = np.asarray(extra, dtype=np.float64)
    if more.ndim != 3 or more.shape[0] != n_frames or more.shape[2] != 3:
        raise InputError(f"extra_ghosts must have shape ({n_frames}, G, 3), got {more.shape}")
    ok = np.isfinite(more).all(axis=2)
    n_more = ok.sum(axis=1).astype(np.intp)
    total = count + n_more
    width = int(total.max()) if n_frames else 0
    out = np.full((n_frames, width, 3), np.nan)
    out[:, : ghosts.shape[1]] = ghosts
    # each extra point goes to slot count[t] + (its rank among the frame's finite extra points)
    tt, gg = np.nonzero(ok)
    rank = np.cumsum(ok, axis=1)[tt, gg] - 1
    out[tt, count[tt] + rank] = more[tt, gg]
    return out, total


def degrade(
    recording: Recording,
    *,
    noise_mm: float = 0.0,
    occlusion_rate: float = 0.0,
    occlusion_length: tuple[int, int] = (1, 20),
    ghost_rate: float = 0.0,
    ghost_near_fraction: float = 0.5,
    ghost_near_mm: float = 30.0,
    downsample: int = 1,
    shuffle: bool = True,
    seed: int = 0,
    clean_start_frames: int = 50,
    occlusion_before_downsample: bool = False,
    ghost_near_sd_mm: float | None = None,
    hidden: BoolArray | None = None,
    extra_ghosts: FloatArray | None = None,
) -> Scene:
    """The unlabeled scene an optical system would emit for ``recording``, with ground truth.

    In order: keep every ``downsample``-th frame; hide markers in bursts (each (marker, frame)
    starts one with probability ``occlusion_rate``, length uniform in ``occlusion_length``
    output frames; see :func:`occlusion_rate_for`); add Gaussian noise of ``noise_mm`` sd per
    axis; add a Poisson(``ghost_rate``) number of ghosts per frame, a ``ghost_near_fraction`` of
    them within ``ghost_near_mm`` of a visible marker, the rest uniform in the padded bounding
    box of all markers; shuffle each frame's points (unless ``shuffle`` is false). The first
    ``clean_start_frames`` output frames (at least frame 0, the labeled first frame) have no
    occlusion and no ghosts. Source gaps (NaN) are simply not emitted.

    ``occlusion_before_downsample``: bursts are drawn at the recording's own rate (lengths in its
    frames) and then down-sampled with the frames, as cameras lose markers during capture; the
    clean start is then ``clean_start_frames * downsample`` source frames. ``ghost_near_sd_mm``:
    near ghosts are Gaussian around their marker with this sd per axis (default: the shell of
    ``ghost_near_mm``). ``hidden`` ``(T_out, M)``: samples that are never emitted whatever the
    clean start says (a person not yet in the volume, or gone out of it). ``extra_ghosts``
    ``(T_out, G, 3)``: points the capture itself emitted beside its labeled markers (NaN: none),
    added as ghosts in every frame, the first included.
    """
    lo_len, hi_len = _check_length(occlusion_length)
    checks = {
        "noise_mm": noise_mm >= 0,
        "occlusion_rate": 0.0 <= occlusion_rate <= 1.0,
        "ghost_rate": ghost_rate >= 0,
        "ghost_near_fraction": 0.0 <= ghost_near_fraction <= 1.0,
        "ghost_near_mm": ghost_near_mm > 0,
        "downsample": int(downsample) == downsample and downsample >= 1,
        "clean_start_frames": clean_start_frames >= 0,
        "ghost_near_sd_mm": ghost_near_sd_mm is None or ghost_near_sd_mm > 0,
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise InputError(f"invalid degrade parameter(s): {', '.join(bad)}")
    step = int(downsample)
    keep = np.flatnonzero(recording.labeled)
    if keep.size == 0:
        raise InputError(f"{recording.source or 'recording'} has no labeled channels")
    truth = np.ascontiguousarray(recording.positions[::step][:, keep])
    labels = tuple(recording.labels[i] for i in keep)
    n_frames, n_markers, _ = truth.shape
    clean = min(max(int(clean_start_frames), 1), n_frames)

    occ_rng, noise_rng, ghost_rng, order_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    available = np.isfinite(truth).all(axis=2)
    if occlusion_before_downsample:
        n_source = recording.n_frames
        clean_source = min(clean * step, n_source)
        occluded = _occlusion(
            occ_rng, (n_source, n_markers), occlusion_rate, lo_len, hi_len, clean_source
        )[::step]
    else:
        occluded = _occlusion(occ_rng, (n_frames, n_markers), occlusion_rate, lo_len, hi_len, clean)
    if hidden is not None:
        forced = np.asarray(hidden, dtype=bool)
        if forced.shape != (n_frames, n_markers):
            raise InputError(f"hidden must have shape {(n_frames, n_markers)}, got {forced.shape}")
        occluded = occluded | forced
    visible = available & ~occluded
    noise = (
        noise_mm * noise_rng.standard_normal(truth.shape) if noise_mm > 0 else np.zeros_like(truth)
    )
    g_count, ghosts = _ghosts(
        ghost_rng,
        truth,
        visible,
        ghost_rate,
        ghost_near_fraction,
        ghost_near_mm,
        clean,
        ghost_near_sd_mm,
    )
    if extra_ghosts is not None:
        ghosts, g_count = _with_extra_ghosts(ghosts, g_count, extra_ghosts, n_frames)
    g_max = ghosts.shape[1]

    # Candidate slots per frame: every marker, then every ghost slot; keep the valid ones.
    valid = np.concatenate([visible, np.arange(g_max)[None, :] < g_count[:, None]], axis=1)
    cand_marker = np.concatenate(
        [
            np.broadcast_to(np.arange(n_markers), (n_frames, n_markers)),
            np.full((n_frames, g_max), GHOST),
        ],
        axis=1,
    )
    cand_noise = np.concatenate([noise, np.zeros((n_frames, g_max, 3))], axis=1)
    # points = truth[marker] + noise, computed once so the identity holds exactly.
    cand_points = np.concatenate([truth + noise, ghosts], axis=1)
    # Pack each frame's valid slots to the front, in random order: sort by a random key with
    # invalid slots keyed past every valid one (argsort-based packing, no loop over frames).
    width = n_markers + g_max
    if shuffle:
        key = order_rng.random((n_frames, width))
    else:
        key = np.broadcast_to(np.arange(width, dtype=np.float64), (n_frames, width)).copy()
    key[~valid] = np.inf
    order = np.argsort(key, axis=1, kind="stable")
    n_points = valid.sum(axis=1).astype(np.intp)
    p_max = int(n_points.max()) if n_frames else 0
    order = order[:, :p_max]
    rows = np.arange(n_frames)[:, None]
    filled = np.arange(p_max)[None, :] < n_points[:, None]
    points = np.where(filled[..., None], cand_points[rows, order], np.nan)
    point_marker = np.where(filled, cand_marker[rows, order], PAD).astype(np.intp)
    point_noise = np.where(filled[..., None], cand_noise[rows, order], np.nan)

    params = {
        "noise_mm": float(noise_mm),
        "occlusion_rate": float(occlusion_rate),
        "occlusion_length": (lo_len, hi_len),
        "ghost_rate": float(ghost_rate),
        "ghost_near_fraction": float(ghost_near_fraction),
        "ghost_near_mm": float(ghost_near_mm),
        "downsample": step,
        "shuffle": bool(shuffle),
        "seed": int(seed),
        "clean_start_frames": clean,
        "occlusion_before_downsample": bool(occlusion_before_downsample),
        "ghost_near_sd_mm": None if ghost_near_sd_mm is None else float(ghost_near_sd_mm),
        "source": recording.source,
        "source_rate": float(recording.rate),
    }
    return Scene(
        labels=labels,
        rate=recording.rate / step,
        truth=truth,
        points=points,
        n_points=n_points,
        point_marker=point_marker,
        point_noise=point_noise,
        params=params,
    )


def hidden_fraction(scene: Scene) -> float:
    """Fraction of the markers' available (non-NaN) samples that were not emitted."""
    available = np.isfinite(scene.truth).all(axis=2)
    n = int(available.sum())
    return math.nan if n == 0 else float((available & ~scene.visible).sum() / n)
