"""Motion model: one constant-velocity Kalman filter per marker, vectorised over all markers.

The paper's Eq. 3 ``x^{t+1} = A x^t + w``, ``w ~ N(0, Q)`` and Eq. 4 ``y^t = H x^t + v``,
``v ~ N(0, R)``, with state ``[x, y, z, vx, vy, vz]``. We take ``Q`` as the white-noise
acceleration model with a per-marker acceleration variance ``q_k`` (learned in training: a foot
moves unlike a chest) and an isotropic ``R = r I``. Because ``Q``, ``R`` and ``H`` treat the three
axes alike, the 6×6 covariance is three identical 2×2 (position, velocity) blocks, so each
marker's covariance is stored as three numbers ``p00, p01, p11`` and every step is a handful of
array operations over all markers at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def learn_process_noise(
    positions: FloatArray, dt: float, *, floor: float, inflation: float = 4.0
) -> FloatArray:
    """Per-marker acceleration variance ``q_k`` (mm²/s⁴ per axis) from tracked trajectories.

    ``positions`` is ``(T, M, 3)`` with NaN gaps. The second difference
    ``a_t = (x_{t+1} - 2 x_t + x_{t-1}) / dt²`` samples the acceleration that ``w`` in Eq. 3 models;
    ``q_k = inflation · mean(a²)`` (the training window is calm; live motion is not), at least
    ``floor``. Markers with fewer than one acceleration sample get the median of the others.
    """
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise InputError(f"positions must be (T, M, 3), got {positions.shape}")
    m = positions.shape[1]
    if positions.shape[0] < 3:
        return np.full(m, floor)
    acc = (positions[2:] - 2.0 * positions[1:-1] + positions[:-2]) / dt**2
    ok = np.isfinite(acc)
    n = ok.sum(axis=(0, 2))
    total = np.where(ok, acc**2, 0.0).sum(axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    q = inflation * sq
    known = np.isfinite(q)
    fill = float(np.median(q[known])) if known.any() else floor
    q = np.where(known, q, fill)
    return np.maximum(q, floor)


@dataclass
class KalmanBank:
    """Constant-velocity Kalman filters for ``M`` markers (Eq. 3-4), all updated together.

    ``pos`` and ``vel`` are ``(M, 3)``; ``p00, p01, p11`` the per-axis covariance blocks;
    ``q`` the per-marker acceleration variance; ``r`` the measurement variance (mm²).
    ``alive`` marks filters that have been initialised from a measurement.
    """

    pos: FloatArray
    vel: FloatArray
    p00: FloatArray
    p01: FloatArray
    p11: FloatArray
    q: FloatArray
    r: float
    alive: BoolArray

    @classmethod
    def create(
        cls,
        pos: FloatArray,
        vel: FloatArray,
        q: FloatArray,
        r: float,
        *,
        vel_var: float = 1.0e6,
    ) -> KalmanBank:
        """Filters started at ``pos``/``vel`` (NaN rows = not yet alive)."""
        m = pos.shape[0]
        alive = np.all(np.isfinite(pos), axis=1)
        vel = np.where(np.isfinite(vel), vel, 0.0)
        return cls(
            pos=np.where(alive[:, None], pos, 0.0),
            vel=np.where(alive[:, None], vel, 0.0),
            p00=np.full(m, r),
            p01=np.zeros(m),
            p11=np.full(m, vel_var),
            q=np.asarray(q, dtype=np.float64).copy(),
            r=float(r),
            alive=alive,
        )

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])

    def predict(self, dt: float) -> None:
        """Time update ``x⁻ = A x``, ``P⁻ = A P Aᵀ + Q`` (Eq. 3) for every marker (new arrays;
        compiled)."""
        # P⁻ = F P Fᵀ + Q with F = [[1, dt], [0, 1]], Q = q [[dt⁴/4, dt³/2], [dt³/2, dt²]]
        self.pos, self.p00, self.p01, self.p11 = _predict(
            self.pos, self.vel, self.p00, self.p01, self.p11, self.q, dt, dt**3, dt**4
        )

    def innovation_var(self) -> FloatArray:
        """Per-axis innovation variance ``S = H P⁻ Hᵀ + R`` (Eq. 4)."""
        return self.p00 + self.r

    def mahalanobis_sq(self, points: FloatArray, *, min_var: float = 0.0) -> FloatArray:
        """``(M, P)`` squared Mahalanobis distance of every point to every marker's prediction.

        ``min_var`` floors the innovation variance: a filter that has converged on a calm
        stretch must still admit the jolt of a heel strike.
        """
        # |x - p|² = |x|² + |p|² - 2 x·p: one matrix product instead of an (M, P, 3) array
        # (at 3 m from the origin the rounding is 1e-9 mm², far below any gate)
        d2 = (self.pos**2).sum(axis=1)[:, None] + (points**2).sum(axis=1)[None, :]
        d2 -= 2.0 * (self.pos @ points.T)
        np.maximum(d2, 0.0, out=d2)
        return d2 / np.maximum(self.innovation_var(), min_var)[:, None]

    def update(self, which: BoolArray, y: FloatArray, r: FloatArray | float | None = None) -> None:
        """Measurement update for markers ``which`` with observations ``y`` (rows of ``(M, 3)``).

        ``r`` overrides the measurement variance (per marker), e.g. for model-recovered positions.
        Markers not yet alive are (re)started at their observation.
        """
        rv = np.empty(self.n)  # writable, as every call passes it: one compiled signature
        rv[:] = self.r if r is None else r
        _update(
            np.ascontiguousarray(which, dtype=np.bool_),
            np.ascontiguousarray(y, dtype=np.float64),
            rv,
            self.pos,
            self.vel,
            self.p00,
            self.p01,
            self.p11,
            self.alive,
        )

    def swap(self, i: int, j: int) -> None:
        """Exchange the filters of markers ``i`` and ``j`` (their labels were swapped)."""
        for name in ("pos", "vel", "p00", "p01", "p11", "q", "alive"):
            arr = getattr(self, name)
            arr[[i, j]] = arr[[j, i]]

    def damp_velocity(self, which: BoolArray, factor: float) -> None:
        """Shrink the velocity of markers unseen this frame so a lost marker does not fly away."""
        self.vel[which] *= factor


@njit(cache=True)
def _predict(
    pos: FloatArray,
    vel: FloatArray,
    p00: FloatArray,
    p01: FloatArray,
    p11: FloatArray,
    q: FloatArray,
    dt: float,
    dt3: float,
    dt4: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:meth:`KalmanBank.predict`: the predicted positions and covariance blocks (new arrays;
    ``dt3``, ``dt4``: ``dt`` cubed and to the fourth, as Python raises them)."""
    n = pos.shape[0]
    out = np.empty((n, 3))
    a = np.empty(n)
    b = np.empty(n)
    c = np.empty(n)
    for m in range(n):
        for k in range(3):
            out[m, k] = pos[m, k] + vel[m, k] * dt
        a[m] = p00[m] + 2.0 * dt * p01[m] + dt * dt * p11[m] + q[m] * dt4 / 4.0
        b[m] = p01[m] + dt * p11[m] + q[m] * dt3 / 2.0
        c[m] = p11[m] + q[m] * dt * dt
    return out, a, b, c


@njit(cache=True)
def _update(
    which: BoolArray,
    y: FloatArray,
    rv: FloatArray,
    pos: FloatArray,
    vel: FloatArray,
    p00: FloatArray,
    p01: FloatArray,
    p11: FloatArray,
    alive: BoolArray,
) -> None:
    """:meth:`KalmanBank.update`, marker by marker, in place."""
    for m in range(which.shape[0]):
        if not which[m]:
            continue
        if alive[m]:
            s = p00[m] + rv[m]  # S = H P⁻ Hᵀ + R
            k0 = p00[m] / s  # K = P⁻ Hᵀ S⁻¹ (position and velocity gains)
            k1 = p01[m] / s
            for k in range(3):
                innov = y[m, k] - pos[m, k]
                pos[m, k] += k0 * innov  # x = x⁻ + K (y - H x⁻)
                vel[m, k] += k1 * innov
            old = p01[m]
            p00[m] = (1.0 - k0) * p00[m]  # P = (I - K H) P⁻
            p01[m] = (1.0 - k0) * old
            p11[m] = p11[m] - k1 * old
        else:
            for k in range(3):
                pos[m, k] = y[m, k]
                vel[m, k] = 0.0
            p00[m] = rv[m]
            p01[m] = 0.0
            p11[m] = 1.0e6
            alive[m] = True
