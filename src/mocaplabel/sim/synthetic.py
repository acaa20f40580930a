"""Built-in synthetic subjects: procedural motions of the skeleton, needing no data files.

A motion is a :class:`MotionTrack`: local joint angles of every segment for every frame, plus the
root's yaw rate and forward speed. The root path is integrated from those, the body is kept on
the floor (its lowest sole point at height 0), and forward kinematics turns everything into
marker trajectories at once (numpy over all frames; the only Python loop is over the 15
segments).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording
from mocaplabel.sim.skeleton import (
    MARKER_NAMES,
    REFERENCE_HEIGHT_MM,
    SEGMENT_INDEX,
    SEGMENTS,
    Body,
    euler_matrices,
    forward_kinematics,
    make_body,
    marker_positions,
    sole_heights,
)

FloatArray = npt.NDArray[np.float64]

#: The base motions; ``"mix"`` sequences and blends them.
BASE_MOTIONS = ("walk", "turn", "reach", "wave", "crouch")
MOTIONS = (*BASE_MOTIONS, "mix")

_S = SEGMENT_INDEX
_DEG = np.pi / 180.0


@dataclass(frozen=True, eq=False)
class MotionTrack:
    """Local joint angles ``(T, S, 3)`` (radians), root yaw rate ``(T,)`` (rad/s) and forward
    speed ``(T,)`` (mm/s, along the current heading)."""

    angles: FloatArray
    yaw_rate: FloatArray
    speed: FloatArray


def _smooth01(x: FloatArray) -> FloatArray:
    """Smoothstep on [0, 1] (zero slope at both ends), clipped outside."""
    u = np.clip(x, 0.0, 1.0)
    out: FloatArray = u * u * (3.0 - 2.0 * u)
    return out


def _cycle(t: FloatArray, period: float, phase: float = 0.0) -> FloatArray:
    """Raised cosine ``(1 - cos)/2`` in [0, 1] with the given period (s)."""
    out: FloatArray = 0.5 - 0.5 * np.cos(2.0 * np.pi * t / period + phase)
    return out


def _blank(n: int) -> MotionTrack:
    return MotionTrack(np.zeros((n, len(SEGMENTS), 3)), np.zeros(n), np.zeros(n))


def _set(a: FloatArray, seg: str, axis: int, value: FloatArray | float) -> None:
    a[:, _S[seg], axis] += value


def _gait(t: FloatArray, rng: np.random.Generator, scale: float, amount: float) -> MotionTrack:
    """A walking gait (joint angles only) at stride frequency ~0.9 Hz, amplitudes × ``amount``."""
    n = t.shape[0]
    track = _blank(n)
    a = track.angles
    freq = rng.uniform(0.85, 0.95) / np.sqrt(scale)  # strides per second
    phi = 2.0 * np.pi * freq * t + rng.uniform(0.0, 2.0 * np.pi)
    hip_amp = rng.uniform(20.0, 25.0) * _DEG * amount
    arm_amp = rng.uniform(12.0, 20.0) * _DEG * amount
    for side, sgn, ph in (("l", 1.0, 0.0), ("r", -1.0, np.pi)):
        p = phi + ph
        _set(a, f"{side}_thigh", 1, -(5.0 * _DEG * amount + hip_amp * np.sin(p)))
        knee = 5.0 * _DEG + 55.0 * _DEG * amount * np.maximum(0.0, np.cos(p)) ** 2
        _set(a, f"{side}_shank", 1, knee)
        _set(a, f"{side}_foot", 1, -8.0 * _DEG * amount * np.sin(p + 0.5))
        _set(a, f"{side}_thigh", 0, sgn * 3.0 * _DEG)
        # Arms swing with the opposite leg.
        _set(a, f"{side}_upperarm", 1, arm_amp * np.sin(p))
        _set(a, f"{side}_upperarm", 0, sgn * 8.0 * _DEG)
        _set(a, f"{side}_forearm", 1, -(20.0 * _DEG + 10.0 * _DEG * amount * np.sin(p + 0.3)))
    _set(a, "pelvis", 2, 5.0 * _DEG * amount * np.sin(phi))
    _set(a, "pelvis", 0, 3.0 * _DEG * amount * np.sin(phi + 0.5 * np.pi))
    _set(a, "thorax", 2, -6.0 * _DEG * amount * np.sin(phi))
    _set(a, "thorax", 1, 4.0 * _DEG)
    stride = rng.uniform(1.25, 1.40) * 1000.0 * scale  # mm per stride
    track.speed[:] = stride * freq * amount
    return track


def _walk(t: FloatArray, rng: np.random.Generator, scale: float) -> MotionTrack:
    """Straight walking at ~1.2 m/s (for a 1.75 m subject)."""
    return _gait(t, rng, scale, 1.0)


def _turn(t: FloatArray, rng: np.random.Generator, scale: float) -> MotionTrack:
    """Slow walking along a tight circle (radius ~0.8 m), turning one way and then back."""
    track = _gait(t, rng, scale, 0.6)
    radius = rng.uniform(600.0, 1000.0) * scale
    period = rng.uniform(6.0, 9.0)
    sign = rng.choice([-1.0, 1.0])
    # Turning direction reverses smoothly every half period.
    direction = sign * np.cos(2.0 * np.pi * t / period)
    track.yaw_rate[:] = direction * track.speed / radius
    _set(track.angles, "thorax", 2, 10.0 * _DEG * direction)
    _set(track.angles, "head", 2, 15.0 * _DEG * direction)
    return track


def _stand(t: FloatArray, rng: np.random.Generator) -> MotionTrack:
    """Standing but never still: weight shifts between the legs (knees and hips working),
    trunk sway and loosely swinging arms, so every joint moves even in a short window."""
    n = t.shape[0]
    track = _blank(n)
    a = track.angles
    sway = rng.uniform(2.0, 4.0) * _DEG * np.sin(2.0 * np.pi * t / rng.uniform(3.0, 5.0))
    shift_f = rng.uniform(0.6, 0.9)  # weight shifts per second
    shift = np.sin(2.0 * np.pi * shift_f * t + rng.uniform(0.0, 2.0 * np.pi))
    arm_f = rng.uniform(0.5, 0.8)
    arm = np.sin(2.0 * np.pi * arm_f * t + rng.uniform(0.0, 2.0 * np.pi))
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        bend = 10.0 * _DEG + 7.0 * _DEG * sgn * shift  # the unloaded leg bends
        _set(a, f"{side}_thigh", 1, -(5.0 * _DEG + 0.6 * bend))
        _set(a, f"{side}_thigh", 0, sgn * (4.0 * _DEG + 2.0 * _DEG * shift))
        _set(a, f"{side}_shank", 1, bend)
        _set(a, f"{side}_foot", 1, -0.4 * bend)
        _set(a, f"{side}_upperarm", 0, sgn * (7.0 * _DEG + 3.0 * _DEG * arm))
        _set(a, f"{side}_upperarm", 1, sgn * 8.0 * _DEG * arm)
        _set(a, f"{side}_forearm", 1, -(18.0 * _DEG + 10.0 * _DEG * sgn * arm))
        _set(a, f"{side}_hand", 1, 8.0 * _DEG * arm)
    _set(a, "pelvis", 0, 2.0 * _DEG * shift)
    _set(a, "thorax", 0, -2.0 * _DEG * shift)
    _set(a, "thorax", 1, sway)
    _set(a, "head", 2, 0.5 * sway + 8.0 * _DEG * arm)
    return track


def _reach(t: FloatArray, rng: np.random.Generator, scale: float) -> MotionTrack:
    """Standing, reaching with alternating arms to seeded targets, the trunk leaning in."""
    track = _stand(t, rng)
    a = track.angles
    period = rng.uniform(2.2, 3.0) * np.sqrt(scale)
    n_reach = int(np.ceil(t[-1] / period)) + 2 if t.size else 1
    k = np.floor(t / period).astype(np.intp)
    u = _cycle(t, period)  # 0 at rest, 1 at full reach
    first = int(rng.integers(2))
    side_of = (np.arange(n_reach) + first) % 2  # 0 left, 1 right
    flex = rng.uniform(50.0, 120.0, n_reach) * _DEG
    abd = rng.uniform(-10.0, 40.0, n_reach) * _DEG
    lean = rng.uniform(5.0, 25.0, n_reach) * _DEG
    for s, (side, sgn) in enumerate((("l", 1.0), ("r", -1.0))):
        on = (side_of[k] == s) * u
        _set(a, f"{side}_upperarm", 1, -flex[k] * on)
        _set(a, f"{side}_upperarm", 0, sgn * abd[k] * on)
        # Elbow bends on the way and straightens at the target.
        _set(a, f"{side}_forearm", 1, -(70.0 * _DEG * np.sin(np.pi * on)))
        _set(a, f"{side}_hand", 1, -15.0 * _DEG * on)
        _set(a, "thorax", 2, -sgn * 15.0 * _DEG * on)
    _set(a, "thorax", 1, lean[k] * u)
    _set(a, "head", 1, 0.5 * lean[k] * u)
    return track


def _wave(t: FloatArray, rng: np.random.Generator, scale: float) -> MotionTrack:
    """Standing, raising one arm and waving the forearm at ~2 Hz (hand speeds up to ~3 m/s)."""
    track = _stand(t, rng)
    a = track.angles
    side, sgn = (("l", 1.0), ("r", -1.0))[int(rng.integers(2))]
    period = rng.uniform(5.0, 7.0)
    # Arm raised for a good part of each period, down briefly between waving bouts.
    up = _smooth01(1.6 * _cycle(t, period, -0.5 * np.pi) - 0.2)
    freq = rng.uniform(1.8, 2.3)
    amp = rng.uniform(24.0, 30.0) * _DEG
    # The forearm waves only once the arm is (nearly) up.
    osc = np.sin(2.0 * np.pi * freq * t) * _smooth01(3.0 * up - 2.0)
    _set(a, f"{side}_upperarm", 0, sgn * (125.0 * _DEG + 4.0 * _DEG * osc) * up)
    _set(a, f"{side}_upperarm", 1, -20.0 * _DEG * up)
    _set(a, f"{side}_forearm", 1, -25.0 * _DEG * up)
    _set(a, f"{side}_forearm", 0, sgn * amp * osc * up)
    _set(a, f"{side}_hand", 0, sgn * 8.0 * _DEG * osc * up)
    _set(a, "thorax", 0, -sgn * 4.0 * _DEG * up)
    return track


def _crouch(t: FloatArray, rng: np.random.Generator, scale: float) -> MotionTrack:
    """Squatting down and up (hips ~95°, knees ~115° at the bottom), arms forward for balance."""
    track = _stand(t, rng)
    a = track.angles
    period = rng.uniform(2.8, 3.6) * np.sqrt(scale)
    depth = rng.uniform(0.75, 1.0) * _cycle(t, period, rng.uniform(-0.3, 0.3))
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        _set(a, f"{side}_thigh", 1, -95.0 * _DEG * depth)
        _set(a, f"{side}_thigh", 0, sgn * 10.0 * _DEG * depth)
        _set(a, f"{side}_shank", 1, 115.0 * _DEG * depth)
        _set(a, f"{side}_foot", 1, -25.0 * _DEG * depth)
        _set(a, f"{side}_upperarm", 1, -70.0 * _DEG * depth)
        _set(a, f"{side}_forearm", 1, -20.0 * _DEG * depth)
    _set(a, "thorax", 1, 35.0 * _DEG * depth)
    _set(a, "head", 1, -20.0 * _DEG * depth)
    return track


_GENERATORS: dict[str, Callable[[FloatArray, np.random.Generator, float], MotionTrack]] = {
    "walk": _walk,
    "turn": _turn,
    "reach": _reach,
    "wave": _wave,
    "crouch": _crouch,
}


def _mix(t: FloatArray, rng: np.random.Generator, scale: float, rate: float) -> MotionTrack:
    """A seeded sequence of the base motions (2.5-4 s each), cross-faded over ~0.6 s."""
    n = t.shape[0]
    tracks = [_GENERATORS[m](t, rng, scale) for m in BASE_MOTIONS]
    # Piecewise-constant choice of motion, smoothed into weights that sum to one.
    bounds = [0.0]
    while bounds[-1] < (t[-1] if n else 0.0):
        bounds.append(bounds[-1] + rng.uniform(2.5, 4.0))
    order = rng.permutation(len(BASE_MOTIONS))
    piece = np.searchsorted(np.asarray(bounds[1:]), t, side="right")
    choice = order[piece % len(order)]
    onehot = np.zeros((n, len(tracks)))
    onehot[np.arange(n), choice] = 1.0
    width = max(1, round(0.6 * rate))
    kernel = np.hanning(width + 2)[1:-1]
    kernel /= kernel.sum()
    pad = np.pad(onehot, ((width, width), (0, 0)), mode="edge")
    w = np.stack([np.convolve(pad[:, k], kernel, mode="same") for k in range(len(tracks))], 1)
    w = w[width : width + n]
    w /= w.sum(axis=1, keepdims=True)
    angles = np.einsum("tk,ktsa->tsa", w, np.stack([tr.angles for tr in tracks]))
    yaw_rate = np.einsum("tk,kt->t", w, np.stack([tr.yaw_rate for tr in tracks]))
    speed = np.einsum("tk,kt->t", w, np.stack([tr.speed for tr in tracks]))
    return MotionTrack(angles, yaw_rate, speed)


def motion_track(
    motion: str, n_frames: int, rate: float, rng: np.random.Generator, scale: float = 1.0
) -> MotionTrack:
    """The joint-angle track of a named motion (see :data:`MOTIONS`)."""
    t = np.arange(n_frames) / rate
    if motion == "mix":
        return _mix(t, rng, scale, rate)
    try:
        gen = _GENERATORS[motion]
    except KeyError:
        raise InputError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}") from None
    return gen(t, rng, scale)


def animate(body: Body, track: MotionTrack, rate: float, heading: float = 0.0) -> FloatArray:
    """Marker trajectories ``(T, M, 3)`` of ``body`` performing ``track``.

    The root heading integrates the yaw rate, the root path integrates the speed along the
    heading (starting at the origin), and each frame is lifted so the lowest sole touches z = 0.
    """
    n = track.angles.shape[0]
    yaw = heading + np.concatenate([[0.0], np.cumsum(track.yaw_rate[:-1])]) / rate
    step = track.speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1) / rate
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step[:-1], axis=0)])
    angles = track.angles.copy()
    angles[:, _S["pelvis"], 2] += yaw
    local = euler_matrices(angles)
    root = np.zeros((n, 3))
    root[:, :2] = xy
    rot, org = forward_kinematics(body, root, local)
    lift = -sole_heights(body, rot, org)
    org[..., 2] += lift[:, None]
    return marker_positions(body, rot, org)


def synthetic_subject(
    name: str,
    motion: str = "walk",
    *,
    n_frames: int = 600,
    rate: float = 120.0,
    height_mm: float = 1750.0,
    seed: int = 0,
) -> Recording:
    """A synthetic subject ``name`` performing ``motion``, as a labeled recording.

    Labels are ``name:MARKER`` for the 45 markers of :data:`~mocaplabel.sim.skeleton.MARKERS`;
    positions are millimetres, Z up, feet on the floor, no gaps. ``walk`` and ``turn`` travel
    (1.2 m/s straight; slower along a circle), ``reach``, ``wave`` and ``crouch`` stay in place,
    ``mix`` sequences all five. Body proportions, marker placement, timing, amplitudes and the
    initial heading vary with ``seed``; the same arguments always give the same recording.
    """
    if not name or ":" in name:
        raise InputError(f"subject name must be non-empty and contain no ':', got {name!r}")
    if int(n_frames) < 1:
        raise InputError(f"n_frames must be at least 1, got {n_frames!r}")
    if not np.isfinite(rate) or rate <= 0:
        raise InputError(f"rate must be a positive number, got {rate!r}")
    if motion not in MOTIONS:
        raise InputError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}")
    rng = np.random.default_rng(seed)
    body = make_body(height_mm, rng)
    scale = height_mm / REFERENCE_HEIGHT_MM
    heading = float(rng.uniform(-np.pi, np.pi))
    track = motion_track(motion, int(n_frames), float(rate), rng, scale)
    positions = animate(body, track, float(rate), heading)
    return Recording(
        labels=tuple(f"{name}:{m}" for m in MARKER_NAMES),
        positions=positions,
        rate=float(rate),
        source=f"synthetic:{motion}",
    )
