"""The per-marker constant-velocity Kalman filters (Eq. 3-4)."""

from __future__ import annotations

import itertools

import numpy as np

from mocaplabel.core.motion import KalmanBank, learn_process_noise


def test_exact_constant_velocity_is_predicted_exactly() -> None:
    """Fed exact constant-velocity tracks, the filters' predictions converge onto them."""
    dt = 1 / 120
    vel = np.array([[1000.0, 0, 0], [0, -500.0, 200.0], [0, 0, 0]])
    start = np.array([[0.0, 0, 0], [100.0, 200, 300], [5.0, 5, 5]])
    bank = KalmanBank.create(start, np.zeros((3, 3)), np.full(3, 1.0), r=1.0)
    err = []
    for t in range(1, 200):
        bank.predict(dt)
        truth = start + vel * t * dt
        err.append(np.abs(bank.pos - truth).max())
        bank.update(np.ones(3, dtype=bool), truth)
    assert err[-1] < 1e-3
    assert np.allclose(bank.vel, vel, atol=0.5)


def test_unseen_marker_uncertainty_grows() -> None:
    """A marker that is not measured gets a wider gate every frame, so it can be found again."""
    bank = KalmanBank.create(np.zeros((1, 3)), np.zeros((1, 3)), np.array([1e6]), r=1.0)
    s = []
    for _ in range(10):
        bank.predict(1 / 120)
        s.append(float(bank.innovation_var()[0]))
    assert all(b > a for a, b in itertools.pairwise(s))


def test_mahalanobis_scales_with_uncertainty() -> None:
    """Squared Mahalanobis distance is squared distance over the innovation variance."""
    bank = KalmanBank.create(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2), r=4.0)
    pts = np.array([[2.0, 0, 0], [0, 0, 4.0]])
    m2 = bank.mahalanobis_sq(pts)
    s = bank.innovation_var()
    assert np.allclose(m2, np.array([[4.0, 16.0], [4.0, 16.0]]) / s[:, None])


def test_update_starts_dead_filters_at_their_observation() -> None:
    """A filter with no position yet (absent from the first frame) starts at its first point."""
    start = np.array([[0.0, 0, 0], [np.nan, np.nan, np.nan]])
    bank = KalmanBank.create(start, np.zeros((2, 3)), np.ones(2), r=1.0)
    assert bank.alive.tolist() == [True, False]
    bank.update(np.array([False, True]), np.array([[0.0, 0, 0], [7.0, 8, 9]]))
    assert bank.alive.all()
    assert np.array_equal(bank.pos[1], [7.0, 8, 9])


def test_process_noise_is_learned_per_marker() -> None:
    """A marker that accelerates hard (a foot) gets more process noise than a still one (chest)."""
    rng = np.random.default_rng(0)
    t = np.arange(60) / 120
    foot = np.stack([300 * np.sin(2 * np.pi * 2 * t), 0 * t, 0 * t], axis=1)
    chest = np.stack([100 * t, 0 * t, 0 * t], axis=1)
    pos = np.stack([foot, chest], axis=1) + rng.normal(size=(60, 2, 3)) * 0.01
    q = learn_process_noise(pos, 1 / 120, floor=1.0)
    assert q[0] > 100 * q[1]


def test_swap_exchanges_two_filters() -> None:
    """``swap`` exchanges every part of two markers' filters and leaves the others alone."""
    bank = KalmanBank.create(
        np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0]]),
        np.array([[1.0, 0, 0], [2, 0, 0], [3, 0, 0]]),
        np.array([1.0, 2.0, 3.0]),
        1.0,
    )
    bank.p00[:] = [1.0, 2.0, 3.0]
    bank.alive[1] = False
    bank.swap(0, 1)
    assert bank.pos[:, 0].tolist() == [10.0, 0.0, 20.0]
    assert bank.vel[:, 0].tolist() == [2.0, 1.0, 3.0]
    assert bank.q.tolist() == [2.0, 1.0, 3.0]
    assert bank.p00.tolist() == [2.0, 1.0, 3.0]
    assert bank.alive.tolist() == [False, True, True]
