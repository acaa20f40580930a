"""Small hand-made scenes with ground truth, for unit tests and benchmarks.

These are not a substitute for :mod:`mocaplabel.sim` (real recordings, realistic occlusion and
ghosts); they build a :class:`~mocaplabel.sim.scene.Scene` directly from given true trajectories
so that a test can know exactly what every point is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError
from mocaplabel.sim.scene import GHOST, PAD, FloatArray, Scene


def scene_from_truth(
    labels: Sequence[str],
    truth: FloatArray,
    *,
    rate: float = 120.0,
    visible: npt.NDArray[np.bool_] | None = None,
    ghosts: Sequence[FloatArray] | None = None,
    noise: FloatArray | None = None,
    shuffle: bool = True,
    seed: int = 0,
) -> Scene:
    """A scene that emits ``truth[t, m]`` (+ ``noise``) for every visible marker, plus ghosts.

    ``visible`` ``(T, M)`` defaults to every marker with finite truth; ``ghosts[t]`` ``(G_t, 3)``
    are extra points of frame ``t``; ``noise`` ``(T, M, 3)`` is added to emitted markers. Points
    are shuffled per frame (seeded) unless ``shuffle`` is false, in which case the visible
    markers come first in marker order, then the ghosts.
    """
    truth = np.asarray(truth, dtype=np.float64)
    if truth.ndim != 3 or truth.shape[2] != 3:
        raise InputError(f"truth must have shape (T, M, 3), got {truth.shape}")
    n_frames, n_markers, _ = truth.shape
    finite = np.asarray(np.isfinite(truth).all(axis=2), dtype=bool)
    vis: npt.NDArray[np.bool_] = (
        finite if visible is None else np.asarray(visible, dtype=bool) & finite
    )
    if vis.shape != (n_frames, n_markers):
        raise InputError(f"visible must have shape {(n_frames, n_markers)}, got {vis.shape}")
    ghost_list = [np.zeros((0, 3))] * n_frames if ghosts is None else list(ghosts)
    if len(ghost_list) != n_frames:
        raise InputError(f"ghosts must give one (G, 3) array per frame ({n_frames})")
    noise_arr = np.zeros_like(truth) if noise is None else np.asarray(noise, dtype=np.float64)
    if noise_arr.shape != truth.shape:
        raise InputError(f"noise must have shape {truth.shape}, got {noise_arr.shape}")

    counts = vis.sum(axis=1) + np.array([len(g) for g in ghost_list], dtype=np.intp)
    width = int(counts.max()) if n_frames else 0
    points = np.full((n_frames, width, 3), np.nan)
    point_marker = np.full((n_frames, width), PAD, dtype=np.intp)
    point_noise = np.zeros((n_frames, width, 3))
    rng = np.random.default_rng(seed)
    for t in range(n_frames):  # building a test scene, not a hot path
        idx = np.flatnonzero(vis[t])
        g = np.asarray(ghost_list[t], dtype=np.float64).reshape(-1, 3)
        pts = np.concatenate([truth[t, idx] + noise_arr[t, idx], g])
        who = np.concatenate([idx, np.full(len(g), GHOST, dtype=np.intp)])
        nz = np.concatenate([noise_arr[t, idx], np.zeros((len(g), 3))])
        order = rng.permutation(len(pts)) if shuffle else np.arange(len(pts))
        n = len(pts)
        points[t, :n] = pts[order]
        point_marker[t, :n] = who[order]
        point_noise[t, :n] = nz[order]
    return Scene(
        labels=tuple(labels),
        rate=float(rate),
        truth=truth,
        points=points,
        n_points=counts.astype(np.intp),
        point_marker=point_marker,
        point_noise=point_noise,
        params={"kind": "hand-made"},
    )


def random_walk_scene(
    n_subjects: int = 5,
    markers_per_subject: int = 41,
    *,
    n_frames: int = 600,
    rate: float = 120.0,
    spacing_mm: float = 2000.0,
    body_mm: float = 400.0,
    speed_mm_s: float = 600.0,
    ghost_rate: float = 1.0,
    seed: int = 0,
) -> Scene:
    """Subjects as rigid-ish marker clouds drifting on random walks, well apart, with ghosts.

    Each subject is ``markers_per_subject`` markers spread over ``body_mm`` around a centre on a
    grid ``spacing_mm`` apart; centres and markers move by smooth random walks (speed about
    ``speed_mm_s``). ``ghost_rate`` is the mean number of ghost points per frame (Poisson).
    """
    if n_subjects < 1 or markers_per_subject < 1 or n_frames < 1:
        raise InputError("random_walk_scene needs at least one subject, marker and frame")
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_subjects)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1)
    centres = np.zeros((n_subjects, 3))
    centres[:, :2] = grid.reshape(-1, 2)[:n_subjects] * spacing_mm
    centres[:, 2] = 1000.0
    offsets = rng.uniform(-body_mm / 2, body_mm / 2, size=(n_subjects, markers_per_subject, 3))
    step = speed_mm_s / rate
    drift = np.cumsum(rng.normal(0, step / np.sqrt(3), size=(n_frames, n_subjects, 1, 3)), 0)
    wobble = np.cumsum(
        rng.normal(0, step / 10, size=(n_frames, n_subjects, markers_per_subject, 3)), 0
    )
    wobble = np.clip(wobble, -body_mm / 8, body_mm / 8)
    truth = centres[None, :, None] + offsets[None] + drift + wobble
    truth = truth.reshape(n_frames, n_subjects * markers_per_subject, 3)
    labels = [
        f"S{s + 1}:M{m + 1:02d}" for s in range(n_subjects) for m in range(markers_per_subject)
    ]
    lo, hi = truth.reshape(-1, 3).min(0), truth.reshape(-1, 3).max(0)
    ghosts = [rng.uniform(lo, hi, size=(rng.poisson(ghost_rate), 3)) for _ in range(n_frames)]
    return scene_from_truth(labels, truth, rate=rate, ghosts=ghosts, seed=seed)
