"""Multi-person scenes composed from single-person labeled recordings (real or synthetic).

Each recording is brought to a common frame rate, rotated to Z up, re-centred (its own
horizontal drift removed, so someone who walks across the room stays at their place), extended
in time to the scene's length (played forwards then backwards, or looped), turned to a seeded
heading and placed on a circle. The circle then shrinks: the subjects slide towards each other
until neighbouring centres are ``closest_approach_mm`` apart, hold there, and part again. The
first part of the scene always keeps them far apart, because the labeler trains there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording, split_label

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: Ways to make a recording longer: ``mirror`` plays it forwards, backwards, forwards...
#: (no jumps), ``loop`` restarts it (a jump at each wrap unless the motion is cyclic).
EXTEND_MODES = ("mirror", "loop")

#: Marker names (upper case) taken as head / foot markers when detecting the vertical axis.
_HEAD = frozenset(
    {"LFHD", "RFHD", "LBHD", "RBHD", "FHD", "BHD", "LHD", "RHD", "ARIEL", "HEAD", "C7"}
)
_FEET = frozenset(
    {
        *(f"{s}{m}" for s in "LR" for m in ("TOE", "HEE", "ANK", "MT5", "MT1", "FTF", "ANL")),
        *(f"{s}_{m}" for s in "LR" for m in ("FM1", "FM5", "FCC", "FAL")),
    }
)


# --- single-recording transforms -------------------------------------------------------------
def labeled_channels(recording: Recording) -> Recording:
    """Only the labeled channels (``*N`` and empty labels dropped)."""
    idx = np.flatnonzero(recording.labeled)
    if idx.size == 0:
        raise InputError(f"{recording.source or 'recording'} has no labeled channels")
    return recording.select(idx)


def resample(recording: Recording, rate: float) -> Recording:
    """The recording at another frame rate, by linear interpolation between neighbouring frames.

    A sample that needs a missing (NaN) source frame stays missing: gaps stay gaps.
    """
    if not np.isfinite(rate) or rate <= 0:
        raise InputError(f"rate must be a positive number, got {rate!r}")
    if math.isclose(rate, recording.rate, rel_tol=1e-12):
        return recording
    n_in = recording.n_frames
    n_out = int(np.floor((n_in - 1) * rate / recording.rate + 1e-9)) + 1
    src = np.arange(n_out) * (recording.rate / rate)
    i0 = np.minimum(np.floor(src + 1e-9).astype(np.intp), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w = np.clip(src - i0, 0.0, 1.0)[:, None, None]
    p = recording.positions
    # x(t) = (1 - w) x[i0] + w x[i1]; exact source frames are copied (a NaN neighbour is unused).
    pos = np.where(w == 0.0, p[i0], (1.0 - w) * p[i0] + w * p[i1])
    return Recording(recording.labels, pos, float(rate), source=recording.source)


def vertical_axis(recording: Recording) -> tuple[int, float]:
    """The recording's up axis and its sign, e.g. ``(2, 1.0)`` for Z up, ``(1, 1.0)`` for Y up.

    Uses the head-minus-feet vector when head and foot markers are named (their median over
    frames), else the axis of largest per-frame extent, pointing to where most markers are.
    """
    pos = recording.positions
    names = [m.upper() for m in recording.marker_names]
    head = [i for i, n in enumerate(names) if n in _HEAD]
    feet = [i for i, n in enumerate(names) if n in _FEET]
    with np.errstate(all="ignore"):
        if head and feet:
            d = np.nanmedian(
                np.nanmean(pos[:, head], axis=1) - np.nanmean(pos[:, feet], axis=1), axis=0
            )
            if np.all(np.isfinite(d)) and np.abs(d).max() > 0:
                axis = int(np.argmax(np.abs(d)))
                return axis, float(np.sign(d[axis]))
        extent = np.nanmedian(np.nanmax(pos, axis=1) - np.nanmin(pos, axis=1), axis=0)
        if not np.all(np.isfinite(extent)):
            return 2, 1.0
        axis = int(np.argmax(extent))
        v = pos[..., axis]
        mid = 0.5 * (np.nanmax(v, axis=1) + np.nanmin(v, axis=1))
        above = np.nanmedian(np.nanmedian(v, axis=1) - mid)
    return axis, 1.0 if not above < 0 else -1.0


def up_rotation(axis: int, sign: float) -> FloatArray:
    """A proper rotation (det +1) taking ``sign * e_axis`` to +Z."""
    r3 = np.zeros(3)
    r3[axis] = sign
    if axis == 2:
        r1 = np.array([1.0, 0.0, 0.0])
    else:
        r1 = np.zeros(3)
        r1[(axis + 1) % 3] = 1.0
    r2 = np.cross(r3, r1)
    return np.stack([r1, r2, r3])


def to_z_up(recording: Recording) -> Recording:
    """The recording rotated so its detected up axis becomes +Z (unchanged if already Z up)."""
    axis, sign = vertical_axis(recording)
    if axis == 2 and sign > 0:
        return recording
    rot = up_rotation(axis, sign)
    pos = recording.positions @ rot.T
    return Recording(recording.labels, pos, recording.rate, recording.residuals, recording.source)


def horizontal_centre(positions: FloatArray) -> FloatArray:
    """Mean horizontal position ``(T, 2)`` of the markers of each frame, gaps interpolated."""
    with np.errstate(all="ignore"):
        c = np.nanmean(positions[..., :2], axis=1)
    ok = np.isfinite(c).all(axis=1)
    if not ok.any():
        return np.zeros_like(c)
    t = np.arange(c.shape[0])
    return np.stack([np.interp(t, t[ok], c[ok, k]) for k in range(2)], axis=1)


def recentre(recording: Recording, window_s: float = 1.0) -> Recording:
    """Remove the horizontal drift: subtract the subject's centre, smoothed over ``window_s``.

    The smoothing is a quadratic Savitzky-Golay fit, so steady walking is removed right up to
    the ends of the recording. The vertical axis is kept; sway faster than the window stays.
    """
    c = horizontal_centre(recording.positions)
    n = c.shape[0]
    width = round(window_s * recording.rate) | 1  # odd
    if width > n:
        width = n if n % 2 else n - 1
    if width >= 3:
        smooth = savgol_filter(c, width, polyorder=min(2, width - 1), axis=0, mode="interp")
    else:
        smooth = c
    pos = recording.positions.copy()
    pos[..., :2] -= smooth[:, None, :]
    return Recording(recording.labels, pos, recording.rate, recording.residuals, recording.source)


def extended_frames(
    n_source: int, n_frames: int, offset: int = 0, mode: str = "mirror"
) -> IntArray:
    """Source frame index of each output frame when a recording of ``n_source`` frames is
    played from ``offset`` for ``n_frames`` frames, ``mirror``-ed (ping-pong) or ``loop``-ed."""
    if mode not in EXTEND_MODES:
        raise InputError(f"extend must be one of {', '.join(EXTEND_MODES)}, got {mode!r}")
    if n_source < 1:
        raise InputError("cannot extend an empty recording")
    i = np.arange(n_frames, dtype=np.intp) + int(offset)
    if mode == "loop" or n_source == 1:
        out: IntArray = np.mod(i, n_source)
        return out
    period = 2 * (n_source - 1)
    k = np.mod(i, period)
    mirrored: IntArray = np.where(k < n_source, k, period - k)
    return mirrored


def extend(
    recording: Recording, n_frames: int, *, mode: str = "mirror", offset: int = 0
) -> Recording:
    """The recording played for ``n_frames`` frames starting at frame ``offset`` (see
    :func:`extended_frames`); also usable to shorten or shift it."""
    idx = extended_frames(recording.n_frames, n_frames, offset, mode)
    return Recording(
        recording.labels,
        recording.positions[idx],
        recording.rate,
        recording.residuals[idx],
        recording.source,
    )


def _side_swaps(name: str) -> list[str]:
    """Candidate left/right counterparts: ``LKNE``/``RKNE``, ``L_IAS``/``R_IAS`` (prefix),
    ``PVUL``/``PVUR`` (suffix)."""
    flip = {"L": "R", "R": "L"}
    out = []
    if len(name) > 1 and name[0] in flip and (name[1].isupper() or name[1] in "_0123456789"):
        out.append(flip[name[0]] + name[1:])
    if len(name) > 1 and name[-1] in flip and name[-2].isupper():
        out.append(name[:-1] + flip[name[-1]])
    return out


def mirror_left_right(recording: Recording) -> Recording:
    """A mirror-image performer: reflected through a vertical plane (``y -> -y``) with left and
    right marker names swapped (where the counterpart exists in the set), so the marker layout
    stays anatomically valid. Markers without a counterpart (e.g. ``RBAK``) keep their name."""
    markers = recording.marker_names
    present = set(markers)
    labels = []
    for label, marker in zip(recording.labels, markers, strict=True):
        subject, _ = split_label(label)
        swapped = next((c for c in _side_swaps(marker) if c in present), marker)
        labels.append(f"{subject}:{swapped}" if subject else swapped)
    pos = recording.positions.copy()
    pos[..., 1] *= -1.0
    return Recording(tuple(labels), pos, recording.rate, recording.residuals, recording.source)


def _yaw(positions: FloatArray, angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out: FloatArray = positions @ rot.T
    return out


# --- scene composition -----------------------------------------------------------------------
def _subject_name(recording: Recording, k: int) -> str:
    names = recording.subject_names()
    if len(names) > 1:
        raise InputError(
            f"{recording.source or f'recording {k}'} holds {len(names)} subjects "
            f"({', '.join(names)}); compose takes one subject per recording "
            "(use Recording.subject to split it)"
        )
    if names and names[0]:
        return names[0]
    if recording.source and not recording.source.startswith("synthetic"):
        return Path(recording.source).stem.replace(":", "_") or f"S{k + 1}"
    return f"S{k + 1}"


def unique_names(names: Sequence[str]) -> list[str]:
    """The names with later duplicates suffixed ``_2``, ``_3``... (compared case-insensitively,
    since some tools fold case)."""
    seen: set[str] = set()
    out = []
    for name in names:
        base = name.replace(":", "_") or "S"
        cand, n = base, 1
        while cand.lower() in seen:
            n += 1
            cand = f"{base}_{n}"
        seen.add(cand.lower())
        out.append(cand)
    return out


def _approach_profile(
    n_frames: int,
    rate: float,
    far: float,
    near: float,
    hold_apart_s: float,
    approach_time_s: float | None,
) -> FloatArray:
    """Slot radius ``(T,)``: ``far`` while apart, raised-cosine to ``near``, hold, part again."""
    t = np.arange(n_frames) / rate
    duration = n_frames / rate
    rest = max(duration - hold_apart_s, 0.0)
    if approach_time_s is None:
        # Walking pace (~0.9 m/s on average, ~1.4 m/s at the peak), within the time available.
        approach = min(max((far - near) / 900.0, 0.5), rest / 2.5 if rest > 0 else 0.5)
    else:
        approach = float(approach_time_s)
    approach = max(approach, 1.0 / rate)
    t0 = hold_apart_s
    t1 = t0 + approach
    hold_close = rest - 2.5 * approach
    # Part again only if there is time to hold close for at least one approach time.
    t2 = t1 + hold_close if hold_close >= approach else np.inf
    u_in = np.clip((t - t0) / approach, 0.0, 1.0)
    u_out = np.clip((t - t2) / approach, 0.0, 1.0) if np.isfinite(t2) else np.zeros_like(t)
    s_in = 0.5 - 0.5 * np.cos(np.pi * u_in)
    s_out = 0.5 - 0.5 * np.cos(np.pi * u_out)
    radius: FloatArray = far + (near - far) * (s_in - s_out)
    return radius


def compose(
    recordings: Sequence[Recording],
    *,
    names: Sequence[str] | None = None,
    closest_approach_mm: float = 350.0,
    start_spacing_mm: float = 4000.0,
    approach_time_s: float | None = None,
    time_offsets_s: Sequence[float] | None = None,
    n_frames: int | None = None,
    rate: float | None = None,
    extend: str = "mirror",
    seed: int = 0,
    hold_apart_s: float = 1.0,
) -> Recording:
    """A multi-person recording: the subjects of ``recordings`` walking up to each other.

    Each recording holds one subject (its labeled channels are used, ``*N`` ones dropped). The
    ``K`` subjects start on a circle of radius ``start_spacing_mm / 2`` (neighbouring centres
    ``start_spacing_mm * sin(pi / K)`` apart), each at a seeded heading; after ``hold_apart_s``
    (at least 1 s is sensible: the labeler trains on the first frames) the circle shrinks over
    ``approach_time_s`` (default: walking pace) until neighbouring subject centres are
    ``closest_approach_mm`` apart, holds, and grows back if time allows. Subject centres are
    the recordings' own (smoothed) horizontal centres, so real drift across the room is removed.

    ``rate`` defaults to the first recording's; others are resampled. ``n_frames`` defaults to
    the longest recording; shorter ones are extended by ``extend`` (``"mirror"`` or ``"loop"``).
    ``time_offsets_s[k]`` starts subject ``k`` that many seconds into its recording. Labels are
    ``Name:Marker`` with ``names`` (or each recording's subject name), made unique. Source gaps
    stay NaN.
    """
    if len(recordings) == 0:
        raise InputError("compose needs at least one recording")
    k_count = len(recordings)
    if names is not None and len(names) != k_count:
        raise InputError(f"{len(names)} names for {k_count} recordings")
    if time_offsets_s is not None and len(time_offsets_s) != k_count:
        raise InputError(f"{len(time_offsets_s)} time offsets for {k_count} recordings")
    if extend not in EXTEND_MODES:
        raise InputError(f"extend must be one of {', '.join(EXTEND_MODES)}, got {extend!r}")
    if not closest_approach_mm >= 0 or not start_spacing_mm > 0:
        raise InputError("closest_approach_mm must be >= 0 and start_spacing_mm > 0")
    if closest_approach_mm > start_spacing_mm:
        raise InputError(
            f"closest_approach_mm ({closest_approach_mm}) exceeds start_spacing_mm "
            f"({start_spacing_mm})"
        )
    if hold_apart_s < 0 or (approach_time_s is not None and approach_time_s <= 0):
        raise InputError("hold_apart_s must be >= 0 and approach_time_s > 0")
    out_rate = float(recordings[0].rate if rate is None else rate)
    rng = np.random.default_rng(seed)

    subjects = [labeled_channels(r) for r in recordings]
    raw_names = (
        list(names) if names is not None else [_subject_name(r, k) for k, r in enumerate(subjects)]
    )
    final_names = unique_names(raw_names)
    prepared = [recentre(to_z_up(resample(r, out_rate))) for r in subjects]
    total = int(n_frames) if n_frames is not None else max(r.n_frames for r in prepared)
    if total < 1:
        raise InputError(f"n_frames must be at least 1, got {n_frames!r}")

    # Slots: neighbouring centres on a circle are 2 r sin(pi / K) apart.
    if k_count > 1:
        chord = 2.0 * math.sin(math.pi / k_count)
        radius = _approach_profile(
            total,
            out_rate,
            start_spacing_mm / 2.0,
            closest_approach_mm / chord,
            float(hold_apart_s),
            approach_time_s,
        )
    else:
        radius = np.zeros(total)
    base_angle = float(rng.uniform(0.0, 2.0 * np.pi))
    headings = rng.uniform(-np.pi, np.pi, k_count)

    labels: list[str] = []
    blocks: list[FloatArray] = []
    for k, rec in enumerate(prepared):
        offset = 0 if time_offsets_s is None else round(float(time_offsets_s[k]) * out_rate)
        idx = extended_frames(rec.n_frames, total, offset, extend)
        pos = _yaw(rec.positions[idx], float(headings[k]))
        angle = base_angle + 2.0 * math.pi * k / k_count
        pos[..., 0] += (radius * math.cos(angle))[:, None]
        pos[..., 1] += (radius * math.sin(angle))[:, None]
        blocks.append(pos)
        labels += [f"{final_names[k]}:{m}" for m in rec.marker_names]
    return Recording(
        labels=tuple(labels),
        positions=np.concatenate(blocks, axis=1),
        rate=out_rate,
        source="compose(" + ", ".join(r.source or "?" for r in recordings) + ")",
    )
