"""Small recordings made on the fly for the io tests (seeded, no shared data needed)."""

from __future__ import annotations

import numpy as np

from mocaplabel.io import Recording


def make_recording(
    n_frames: int = 50, n_points: int = 6, seed: int = 0, subject: str = "S1", rate: float = 120.0
) -> Recording:
    """Random float32-exact positions with gaps, residuals on a 0.25 mm grid, 0 and -1."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(0.0, 400.0, (n_frames, n_points, 3)).astype(np.float32).astype(np.float64)
    res = (rng.integers(1, 200, (n_frames, n_points)) * 0.25).astype(np.float64)
    res[rng.random((n_frames, n_points)) < 0.1] = 0.0
    gaps = rng.random((n_frames, n_points)) < 0.1
    res[gaps] = -1.0
    pos[gaps] = np.nan
    prefix = f"{subject}:" if subject else ""
    labels = tuple(f"{prefix}M{i}" for i in range(n_points))
    return Recording(labels, pos, rate, res)


def same_to_float32(a: Recording, b: Recording) -> None:
    """Assert labels, rate, positions (with NaN pattern) and residuals agree as float32."""
    assert a.labels == b.labels
    assert np.float32(a.rate) == np.float32(b.rate)
    np.testing.assert_array_equal(np.float32(a.positions), np.float32(b.positions))
    np.testing.assert_array_equal(np.float32(a.residuals), np.float32(b.residuals))
