"""Hand-made rigid neighbourhoods for the labeler's step tests (not a test module)."""

from __future__ import annotations

import numpy as np

from mocaplabel.core.labeler.state import PRIOR_OBSERVATIONS, Structure
from mocaplabel.core.types import FloatArray

#: Marker 0 (first row) and five partners, a rigid body in its own frame (mm).
REF = np.array(
    [
        [0.0, 0.0, 0.0],
        [100.0, 0.0, 0.0],
        [0.0, 120.0, 0.0],
        [0.0, 0.0, 90.0],
        [80.0, 70.0, -40.0],
        [-60.0, 50.0, 60.0],
    ]
)
PRIOR_VAR = 100.0
PAIR_VAR = 1.0
PAIR_N = 100.0
#: Each partner's posterior variance of its distance to marker 0.
LINK_VAR = (PAIR_N * PAIR_VAR + PRIOR_OBSERVATIONS * PRIOR_VAR) / (PAIR_N + PRIOR_OBSERVATIONS)


def rotation(axis: list[float], angle: float) -> FloatArray:
    """Rodrigues: the rotation by ``angle`` (rad) about ``axis``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


ROT = rotation([1.0, 2.0, -0.5], 0.7)
SHIFT = np.array([400.0, -250.0, 1000.0])


def neighbourhood(ref: FloatArray, k: int | None = None) -> Structure:
    """Markers ``0..n-1`` at ``ref``; marker 0's neighbourhood is all the others (its reference
    shape ``ref``, pair sd 1 mm over 100 frames); no other marker has one."""
    n = ref.shape[0]
    k = n - 1 if k is None else k
    s = Structure.empty(n, k, PRIOR_VAR)
    parts = np.arange(1, n)
    s.cand[0, : n - 1] = parts
    s.n[0, : n - 1] = PAIR_N
    s.mean[0, : n - 1] = np.linalg.norm(ref[1:] - ref[0], axis=1)
    s.var[0, : n - 1] = PAIR_VAR
    s.partners[0, : n - 1] = parts
    s.link[0, : n - 1] = np.arange(n - 1)
    s.ref[0, :n] = ref
    s.ref_ok[0, :n] = True
    s.built = True
    return s


def world(ref: FloatArray = REF) -> FloatArray:
    """``ref`` moved by ROT and SHIFT."""
    return ref @ ROT.T + SHIFT
