"""Each marker's motion prediction (Kalman time update) and the covariance matching of its q."""

from __future__ import annotations

import numpy as np
import pytest

from mocaplabel.core.labeler.params import PredictParams
from mocaplabel.core.labeler.predict import NIS_CLIP, NIS_RATE, adapt_noise, predict
from mocaplabel.core.labeler.state import Tracks

R = 1.0  # measurement variance (mm²)
Q = 6000.0**2  # acceleration variance (mm²/s⁴)


def _tracks(first: np.ndarray, *, p00: float = 1.0, p11: float = 1.0e4) -> Tracks:
    """Filters at ``first`` with a chosen (position, velocity) covariance."""
    t = Tracks.start(first, np.full(first.shape[0], Q), R)
    t.kalman.p00[:] = p00
    t.kalman.p01[:] = 0.0
    t.kalman.p11[:] = p11
    return t


def _expected_s(dt: float, p00: float = 1.0, p11: float = 1.0e4, q: float = Q) -> float:
    """Per-axis innovation variance after a time update from (p00, 0, p11)."""
    return p00 + dt * dt * p11 + q * dt**4 / 4.0 + R


def test_constant_velocity_prediction() -> None:
    """Each filter's point is expected at position + velocity · dt."""
    first = np.array([[0.0, 0.0, 1000.0], [500.0, -200.0, 900.0]])
    t = _tracks(first)
    vel = np.array([[100.0, 0.0, -50.0], [0.0, 2000.0, 0.0]])  # mm/s
    t.kalman.vel = vel.copy()
    pred = predict(t, 0.01, PredictParams(min_sd_mm=0.0))
    np.testing.assert_allclose(pred.mu, first + vel * 0.01)
    assert pred.ok.all()
    # twice more: the velocity keeps carrying the prediction
    predict(t, 0.01, PredictParams(min_sd_mm=0.0))
    pred = predict(t, 0.01, PredictParams(min_sd_mm=0.0))
    np.testing.assert_allclose(pred.mu, first + vel * 0.03)


def test_variance_is_the_innovation_variance_and_grows_with_dt() -> None:
    """var = p00 + dt² p11 + q dt⁴/4 + R exactly (min_sd 0), larger for a longer dt."""
    first = np.zeros((1, 3))
    p = PredictParams(min_sd_mm=0.0, max_sd_mm=1000.0)
    short = predict(_tracks(first), 0.01, p)
    long = predict(_tracks(first), 0.02, p)
    assert short.var[0] == pytest.approx(_expected_s(0.01))
    assert long.var[0] == pytest.approx(_expected_s(0.02))
    assert long.var[0] > short.var[0]


def test_variance_is_floored_at_min_sd() -> None:
    """A settled filter still admits min_sd_mm: var is at least min_sd²."""
    t = _tracks(np.zeros((1, 3)), p00=0.0, p11=0.0)
    t.kalman.q[:] = 0.0
    pred = predict(t, 0.01, PredictParams(min_sd_mm=3.0))
    assert pred.var[0] == pytest.approx(9.0)


def test_never_seen_marker_has_no_prediction() -> None:
    """A NaN row of the first frame (never measured) predicts nothing: ok False, var inf."""
    first = np.array([[0.0, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    pred = predict(_tracks(first), 0.01, PredictParams())
    assert pred.ok.tolist() == [True, False]
    assert np.isinf(pred.var[1])


def test_unseen_marker_is_lost_once_its_sd_passes_max_sd() -> None:
    """A marker unseen last frame whose sd has grown past max_sd_mm loses its prediction; the
    same uncertainty is kept for a marker measured in the last frame."""
    first = np.zeros((2, 3))
    t = _tracks(first, p00=1.0, p11=1.0e6)  # sd after 0.01 s: about 10 mm
    t.unseen[:] = [0, 3]
    p = PredictParams(min_sd_mm=0.0, max_sd_mm=5.0)
    pred = predict(t, 0.01, p)
    assert _expected_s(0.01, p11=1.0e6) > p.max_sd_mm**2
    assert pred.ok.tolist() == [True, False]
    assert np.isfinite(pred.var[0])
    assert np.isinf(pred.var[1])
    # with a looser max_sd the unseen marker is still predicted
    t2 = _tracks(first, p00=1.0, p11=1.0e6)
    t2.unseen[:] = [0, 3]
    assert predict(t2, 0.01, PredictParams(min_sd_mm=0.0, max_sd_mm=20.0)).ok.all()


def test_wide_prediction_adds_a_jolt_capped_at_max_sd() -> None:
    """wide = min(var + (jolt dt²/2)², max_sd²), never below var."""
    first = np.zeros((1, 3))
    dt = 0.01
    p = PredictParams(min_sd_mm=0.0, jolt_mm_s2=300000.0, max_sd_mm=1000.0)
    pred = predict(_tracks(first), dt, p)
    assert pred.wide is not None
    jolt = (0.5 * p.jolt_mm_s2 * dt * dt) ** 2
    assert pred.wide[0] == pytest.approx(pred.var[0] + jolt)
    capped = predict(_tracks(first), dt, PredictParams(min_sd_mm=0.0, max_sd_mm=5.0))
    assert capped.wide is not None
    assert capped.wide[0] == pytest.approx(max(25.0, capped.var[0]))
    assert capped.wide[0] >= capped.var[0]


def test_adapt_noise_raises_q_after_a_large_innovation() -> None:
    """A measured marker whose point lands far from its prediction gets a larger q (by
    nis̄^NIS_RATE, nis̄ its running normalised innovation); an unmeasured one is untouched."""
    first = np.zeros((2, 3))
    t = _tracks(first)
    p = PredictParams()
    predict(t, 0.01, p)
    s = t.kalman.innovation_var()
    q_before = t.kalman.q.copy()
    y = t.kalman.pos.copy()
    y[0] += [30.0, 0.0, 0.0]
    y[1] += [30.0, 0.0, 0.0]
    adapt_noise(t, np.array([True, False]), y, p)
    nis = min(30.0**2 / (3.0 * s[0]), NIS_CLIP)
    expected_nis = (1.0 - NIS_RATE) * 1.0 + NIS_RATE * nis
    assert t.nis[0] == pytest.approx(expected_nis)
    assert t.kalman.q[0] == pytest.approx(q_before[0] * expected_nis**NIS_RATE)
    assert t.kalman.q[0] > q_before[0]
    assert t.nis[1] == 1.0
    assert t.kalman.q[1] == q_before[1]


def test_adapt_noise_lowers_q_after_small_innovations_but_not_below_its_floor() -> None:
    """Innovations smaller than S shrink q, never below q_floor; q never exceeds jolt²."""
    first = np.zeros((1, 3))
    t = _tracks(first)
    p = PredictParams()
    t.kalman.q[:] = 4.0 * Q  # above its floor Q
    yes = np.array([True])
    for _ in range(200):
        predict(t, 0.01, p)
        y = t.kalman.pos.copy()  # a perfect point
        adapt_noise(t, yes, y, p)
        t.kalman.update(yes, y)
    assert t.kalman.q[0] == pytest.approx(t.q_floor[0])
    # huge innovations: q rises, up to jolt² at most
    for _ in range(200):
        predict(t, 0.01, p)
        y = t.kalman.pos + 1.0e4
        adapt_noise(t, yes, y, p)
        t.kalman.update(yes, y)
    assert t.kalman.q[0] == pytest.approx(p.jolt_mm_s2**2)
