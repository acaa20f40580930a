"""Missing-marker recovery: the paper's displacement vectors and the rigid (Kabsch) fit."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mocaplabel.core.recovery import kabsch, recover_displacement, recover_rigid


def rigid_case(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    template = rng.normal(size=(6, 5, 3)) * 100
    rot = Rotation.random(6, random_state=seed).as_matrix()
    shift = rng.normal(size=(6, 3)) * 1000
    current = np.einsum("bij,bnj->bni", rot, template) + shift[:, None]
    return template, current


def test_kabsch_is_exact_on_a_rigid_motion() -> None:
    """Kabsch returns the rotation and translation that produced the points."""
    template, current = rigid_case()
    r, t = kabsch(template, current, np.ones(template.shape[:2]))
    moved = np.einsum("bij,bnj->bni", r, template) + t[:, None]
    assert np.allclose(moved, current, atol=1e-9)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_rigid_recovery_is_exact_with_three_visible() -> None:
    """With three of five markers visible, the two hidden ones are recovered exactly."""
    template, current = rigid_case(1)
    seen = np.ones((6, 5), dtype=bool)
    seen[:, 3:] = False
    est = recover_rigid(template, current, seen)
    assert np.allclose(est, current, atol=1e-9)


def test_rigid_recovery_needs_three_non_collinear() -> None:
    """Two visible markers, or three on a line, give no rigid estimate."""
    template = np.array([[[0.0, 0, 0], [100, 0, 0], [200, 0, 0], [0, 50, 0]]])
    seen = np.array([[True, True, True, False]])
    assert np.isnan(recover_rigid(template, template, seen)).all()
    seen2 = np.array([[True, False, False, True]])
    assert np.isnan(recover_rigid(template, template, seen2)).all()


def test_displacement_average_follows_translation_exactly() -> None:
    """The displacement-vector average is exact for a pure translation."""
    template, _ = rigid_case(2)
    current = template + np.array([10.0, -20.0, 30.0])
    seen = np.ones((6, 5), dtype=bool)
    seen[:, 0] = False
    est = recover_displacement(template, current, seen)
    assert np.allclose(est, current)


def test_displacement_misses_rotation_that_rigid_follows() -> None:
    """After a rotation the paper's estimate is off while the rigid fit is exact."""
    template, current = rigid_case(3)
    seen = np.ones((6, 5), dtype=bool)
    seen[:, 0] = False
    disp = recover_displacement(template, current, seen)
    rigid = recover_rigid(template, current, seen)
    assert np.abs(rigid[:, 0] - current[:, 0]).max() < 1e-9
    assert np.abs(disp[:, 0] - current[:, 0]).max() > 1.0
