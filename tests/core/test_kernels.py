"""The numba rigid fit ``kernels.kabsch`` against the numpy reference ``recovery.kabsch``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocaplabel.core import kernels, recovery

TOL = 1e-9  #: R (unitless) and t (mm) agreement with numpy; residuals relative


def residual(
    r: np.ndarray, t: np.ndarray, src: np.ndarray, dst: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """Σ w |R s + t - d|² per row over the points of positive weight (NaN points ignored)."""
    ok = w > 0
    s = np.where(ok[:, :, None], src, 0.0)
    d = np.where(ok[:, :, None], dst, 0.0)
    e = np.einsum("bij,bnj->bni", r, s) + t[:, None] - d
    return np.where(ok, w * (e**2).sum(axis=2), 0.0).sum(axis=1)


def spread(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Σ w (|s - s̄|² + |d - d̄|²) per row: the scale of the residual's rounding error."""
    ok = (w > 0)[:, :, None]
    wsum = np.maximum(w.sum(axis=1), 1e-12)[:, None, None]
    out = np.zeros(len(w))
    for x in (src, dst):
        x0 = np.where(ok, x, 0.0)
        c = (w[:, :, None] * x0).sum(axis=1, keepdims=True) / wsum
        out += np.where(ok[:, :, 0], w * ((x0 - c) ** 2).sum(axis=2), 0.0).sum(axis=1)
    return out


def assert_proper(r: np.ndarray, t: np.ndarray) -> None:
    assert np.isfinite(r).all() and np.isfinite(t).all()
    assert np.allclose(np.einsum("bji,bjk->bik", r, r), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-12)


def check_against_numpy(src: np.ndarray, dst: np.ndarray, w: np.ndarray, *, unique: bool) -> None:
    """Both fits: proper rotations, equal residuals, and (``unique``) equal ``R`` and ``t``."""
    r0, t0 = recovery.kabsch(src, dst, w)
    r1, t1 = kernels.kabsch(src, dst, w)
    assert r1.shape == r0.shape and t1.shape == t0.shape
    assert r1.dtype == np.float64 and t1.dtype == np.float64
    assert_proper(r1, t1)
    e0 = residual(r0, t0, src, dst, w)
    e1 = residual(r1, t1, src, dst, w)
    # relative 1e-9, but no finer than rounding: |ΔR| ~ 1e-15 moves the residual by about
    # 1e-15 · sqrt(residual · spread), so near-exact fits get a floor of 1e-12 · spread
    slack = TOL * e0 + 1e-12 * spread(src, dst, w)
    assert np.all(np.abs(e1 - e0) <= slack), np.max(np.abs(e1 - e0) - slack)
    if unique:
        np.testing.assert_allclose(r1, r0, rtol=0, atol=TOL)
        np.testing.assert_allclose(t1, t0, rtol=0, atol=TOL)


def rigid(b: int, n: int, seed: int, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Marker-like point sets (±100 mm) moved by random rotations and ±1000 mm translations."""
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(b, n, 3)) * 100
    rot = Rotation.random(b, random_state=seed).as_matrix()
    dst = np.einsum("bij,bnj->bni", rot, src) + rng.normal(size=(b, 1, 3)) * 1000
    return src, dst + rng.normal(size=dst.shape) * noise


@pytest.mark.parametrize("n", [3, 5, 8])
def test_random_rows_random_weights_match_numpy(n: int) -> None:
    """Unrelated random point sets with random positive weights: R, t, residual as numpy."""
    rng = np.random.default_rng(n)
    src = rng.normal(size=(300, n, 3)) * 100 + rng.normal(size=(300, 1, 3)) * 1000
    dst = rng.normal(size=(300, n, 3)) * 100
    w = rng.uniform(0.05, 3.0, size=(300, n))
    check_against_numpy(src, dst, w, unique=True)


def test_zero_weights_and_nan_points_are_ignored() -> None:
    """Points of weight 0 (some NaN) change nothing: same fit as numpy and as without them."""
    rng = np.random.default_rng(1)
    src, dst = rigid(200, 8, seed=1, noise=2.0)
    w = rng.uniform(0.2, 2.0, size=(200, 8))
    for b in range(200):
        w[b, rng.choice(8, size=rng.integers(1, 6), replace=False)] = 0.0  # >= 3 points left
    nan_src, nan_dst = src.copy(), dst.copy()
    hide = (w == 0) & (rng.random(w.shape) < 0.7)
    nan_src[hide] = np.nan
    nan_dst[hide & (rng.random(w.shape) < 0.5)] = np.nan
    check_against_numpy(nan_src, nan_dst, w, unique=True)
    r, t = kernels.kabsch(nan_src, nan_dst, w)
    r_far, t_far = kernels.kabsch(np.where(w[:, :, None] > 0, src, 1e6), dst, w)
    np.testing.assert_allclose(r, r_far, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, t_far, rtol=0, atol=1e-9)


def test_exact_rigid_motion_is_recovered() -> None:
    """Noise-free rigid motions (incl. identity and half turns) come back to 1e-10, as numpy's."""
    src, dst = rigid(100, 5, seed=2)
    truth = Rotation.random(100, random_state=2).as_matrix()
    half = Rotation.from_rotvec(np.pi * np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]))
    truth[:5] = np.concatenate([np.eye(3)[None], half.as_matrix()])
    shift = np.random.default_rng(2).normal(size=(100, 3)) * 1000
    dst = np.einsum("bij,bnj->bni", truth, src) + shift[:, None]
    r, t = kernels.kabsch(src, dst, np.ones((100, 5)))
    np.testing.assert_allclose(r, truth, rtol=0, atol=1e-10)
    np.testing.assert_allclose(t, shift, rtol=0, atol=1e-10)
    check_against_numpy(src, dst, np.ones((100, 5)), unique=True)


@pytest.mark.parametrize("noise", [0.5, 5.0, 50.0])
def test_noisy_fits_match_numpy(noise: float) -> None:
    """Rigid motions plus Gaussian noise (0.5 to 50 mm on ±100 mm sets): same fit as numpy."""
    src, dst = rigid(300, 6, seed=3, noise=noise)
    w = np.random.default_rng(3).uniform(0.5, 1.5, size=(300, 6))
    check_against_numpy(src, dst, w, unique=True)


def test_collinear_points_give_a_minimiser() -> None:
    """Points on a line (rotation about it is free): finite proper R with numpy's residual."""
    rng = np.random.default_rng(4)
    direction = rng.normal(size=(50, 1, 3))
    src = direction * rng.normal(size=(50, 4, 1)) * 100 + rng.normal(size=(50, 1, 3)) * 500
    rot = Rotation.random(50, random_state=4).as_matrix()
    dst = np.einsum("bij,bnj->bni", rot, src) + rng.normal(size=(50, 1, 3)) * 1000
    w = np.ones((50, 4))
    check_against_numpy(src, dst, w, unique=False)
    r, _ = kernels.kabsch(src, dst, w)  # exact data: the line is mapped onto the moved line
    axis = np.einsum("bij,bj->bi", r, src[:, 1] - src[:, 0])
    np.testing.assert_allclose(axis, dst[:, 1] - dst[:, 0], rtol=0, atol=1e-9)
    check_against_numpy(src, dst + rng.normal(size=dst.shape) * 5, w, unique=False)
    two = rng.normal(size=(50, 2, 3)) * 100  # two points: always collinear
    check_against_numpy(
        two, rng.normal(size=(50, 2, 3)) * 100, rng.uniform(0.5, 2, (50, 2)), unique=False
    )


def test_coplanar_points_match_numpy() -> None:
    """Points in a plane (rotation still unique), noisy or not: same R, t and residual."""
    rng = np.random.default_rng(5)
    flat = rng.normal(size=(100, 5, 3)) * 100
    flat[:, :, 2] = 0.0
    tilt = Rotation.random(100, random_state=50).as_matrix()
    src = np.einsum("bij,bnj->bni", tilt, flat)
    rot = Rotation.random(100, random_state=5).as_matrix()
    dst = np.einsum("bij,bnj->bni", rot, src) + rng.normal(size=(100, 1, 3)) * 1000
    check_against_numpy(src, dst, np.ones((100, 5)), unique=True)
    check_against_numpy(src, dst + rng.normal(size=dst.shape), np.ones((100, 5)), unique=True)


def test_single_point_and_zero_weight_rows() -> None:
    """One weighted point: R = I, t = d - s. No weight (or n = 0): R = I, t = 0; as numpy."""
    rng = np.random.default_rng(6)
    src = rng.normal(size=(4, 5, 3)) * 100
    dst = rng.normal(size=(4, 5, 3)) * 100
    w = np.zeros((4, 5))
    w[0, 2] = 1.0  # one point, unit weight: numpy's cross-covariance is exactly 0 too
    w[1, 4] = 0.37  # one point, other weight
    src[3, 1:] = np.nan  # row 3: zero total weight, NaN points
    r, t = kernels.kabsch(src, dst, w)
    np.testing.assert_array_equal(r, np.broadcast_to(np.eye(3), (4, 3, 3)))
    np.testing.assert_allclose(t[0], dst[0, 2] - src[0, 2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(t[1], dst[1, 4] - src[1, 4], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(t[2:], 0.0)
    r0, t0 = recovery.kabsch(src[[0, 2, 3]], dst[[0, 2, 3]], w[[0, 2, 3]])
    np.testing.assert_allclose(r[[0, 2, 3]], r0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(t[[0, 2, 3]], t0, rtol=0, atol=1e-12)
    check_against_numpy(src, dst, w, unique=False)
    r_empty, t_empty = kernels.kabsch(np.zeros((3, 0, 3)), np.zeros((3, 0, 3)), np.zeros((3, 0)))
    np.testing.assert_array_equal(r_empty, np.broadcast_to(np.eye(3), (3, 3, 3)))
    np.testing.assert_array_equal(t_empty, 0.0)


def test_coincident_points_give_identity() -> None:
    """All source points at one place (cross-covariance exactly 0): R = I, t = d̄ - s̄, as numpy."""
    src = np.broadcast_to(np.array([1.0, 2.0, 4.0]), (1, 4, 3)).copy()
    dst = np.array([[[0.0, 0, 0], [8, 0, 0], [0, 8, 0], [0, 0, 8]]])
    r, t = kernels.kabsch(src, dst, np.ones((1, 4)))
    np.testing.assert_array_equal(r[0], np.eye(3))
    np.testing.assert_array_equal(t[0], [1.0, 0.0, -2.0])
    check_against_numpy(src, dst, np.ones((1, 4)), unique=True)


def test_mirrored_point_sets_give_proper_rotations() -> None:
    """Mirror images (det H < 0): still det R = +1, and numpy's guarded R, t and residual."""
    src, _ = rigid(200, 6, seed=7)
    mirror = np.diag([-1.0, 1.0, 1.0])
    rot = Rotation.random(200, random_state=7).as_matrix()
    dst = np.einsum("bij,jk,bnk->bni", rot, mirror, src) + 300.0
    w = np.random.default_rng(7).uniform(0.5, 2.0, size=(200, 6))
    check_against_numpy(src, dst, w, unique=True)
    noisy = dst + np.random.default_rng(8).normal(size=dst.shape) * 3
    check_against_numpy(src, noisy, w, unique=True)
    # a mirrored symmetric set: two equal singular values, the rotation is not unique
    sym = np.array([[[100.0, 0, 0], [-100, 0, 0], [0, 100, 0], [0, -100, 0], [0, 0, 50]]])
    check_against_numpy(sym, sym * [1, 1, -1], np.ones((1, 5)), unique=False)


def test_empty_batch() -> None:
    """B = 0 rows: empty (0, 3, 3) and (0, 3) float64 results, as numpy."""
    r, t = kernels.kabsch(np.zeros((0, 5, 3)), np.zeros((0, 5, 3)), np.zeros((0, 5)))
    assert r.shape == (0, 3, 3) and t.shape == (0, 3)
    assert r.dtype == np.float64 and t.dtype == np.float64


def test_inputs_are_converted_and_shapes_checked() -> None:
    """Non-contiguous or integer/float32 inputs give the float64 fit; bad shapes raise."""
    src, dst = rigid(20, 5, seed=9, noise=1.0)
    w = np.ones((20, 5))
    r, t = kernels.kabsch(src, dst, w)
    int_w: np.ndarray = np.ones((5, 20), dtype=np.int64).T  # not float64, not C-contiguous
    r2, t2 = kernels.kabsch(np.asfortranarray(src), dst[:, ::-1][:, ::-1], int_w)
    np.testing.assert_array_equal(r, r2)
    np.testing.assert_array_equal(t, t2)
    r3, _ = kernels.kabsch(src.astype(np.float32), dst.astype(np.float32), w)
    np.testing.assert_allclose(r3, r, atol=1e-4)
    with pytest.raises(ValueError, match="kabsch needs"):
        kernels.kabsch(src, dst[:, :4], w)
    with pytest.raises(ValueError, match="kabsch needs"):
        kernels.kabsch(src, dst, w[:, :4])
    with pytest.raises(ValueError, match="kabsch needs"):
        kernels.kabsch(src[..., :2], dst[..., :2], w)


def test_import_does_not_compile() -> None:
    """Importing the module compiles nothing; the kernel is compiled on its first call."""
    code = (
        "import mocaplabel.core.kernels as k; "
        "print(len(k._kabsch_rows.signatures), len(k._top_eigvec4.signatures))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.split() == ["0", "0"]
