"""An articulated human skeleton carrying a Plug-in-Gait/CMU-style marker set.

The body frame is right-handed, millimetres: ``x`` forward, ``y`` to the subject's left, ``z`` up.
Every segment is a rigid frame attached to its parent at a joint; markers are fixed offsets in
their segment's frame, so all markers of one segment keep their pair distances exactly (what
the labeler's rigid-body clustering relies on), while markers on different segments move
relative to each other as the joints rotate.

Joint rotations are given as Euler angles ``(rx, ry, rz)`` in radians, composed as
``R = Rz(rz) @ Ry(ry) @ Rx(rx)`` in the parent's frame. With the segments of the neutral pose
(limbs hanging down the ``-z`` axis, feet pointing ``+x``):

* hip and shoulder flexion (limb forward) is ``ry = -angle``; knee flexion is ``ry = +angle``;
  elbow flexion is ``ry = -angle``; ankle dorsiflexion (toes up) is ``ry = -angle``;
* trunk and head flexion (leaning forward) is ``ry = +angle``;
* abduction (limb away from the midline) is ``rx = +angle`` on the left, ``-angle`` on the right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: Height (mm) at which the offsets below are given; other heights scale them uniformly.
REFERENCE_HEIGHT_MM = 1750.0


@dataclass(frozen=True)
class Segment:
    """One rigid segment: its parent (``-1`` for the root) and joint position in the parent."""

    name: str
    parent: int
    joint: tuple[float, float, float]


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: its name, the segment carrying it and its offset in that segment's frame."""

    name: str
    segment: int
    offset: tuple[float, float, float]


def _side(name: str, side: str) -> str:
    return name.replace("?", side)


def _build() -> tuple[tuple[Segment, ...], tuple[MarkerSpec, ...]]:
    segs: list[Segment] = [
        # Root: mid-point of the two hip joint centres.
        Segment("pelvis", -1, (0.0, 0.0, 0.0)),
        Segment("thorax", 0, (-30.0, 0.0, 120.0)),  # lumbar joint
        Segment("head", 1, (-20.0, 0.0, 450.0)),  # neck joint (C7 level)
    ]
    markers: list[MarkerSpec] = [
        MarkerSpec("LFHD", 2, (85.0, 55.0, 170.0)),
        MarkerSpec("RFHD", 2, (85.0, -55.0, 170.0)),
        MarkerSpec("LBHD", 2, (-80.0, 55.0, 140.0)),
        MarkerSpec("RBHD", 2, (-80.0, -55.0, 140.0)),
        MarkerSpec("C7", 1, (-60.0, 0.0, 430.0)),
        MarkerSpec("T10", 1, (-110.0, 0.0, 200.0)),
        MarkerSpec("CLAV", 1, (70.0, 0.0, 390.0)),
        MarkerSpec("STRN", 1, (110.0, 0.0, 230.0)),
        MarkerSpec("RBAK", 1, (-105.0, -85.0, 300.0)),
        MarkerSpec("LASI", 0, (60.0, 120.0, 80.0)),
        MarkerSpec("RASI", 0, (60.0, -120.0, 80.0)),
        MarkerSpec("LPSI", 0, (-110.0, 45.0, 110.0)),
        MarkerSpec("RPSI", 0, (-110.0, -45.0, 110.0)),
    ]
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        ua = len(segs)
        segs += [
            Segment(f"{side.lower()}_upperarm", 1, (-30.0, sgn * 175.0, 370.0)),
            Segment(f"{side.lower()}_forearm", ua, (0.0, 0.0, -320.0)),
            Segment(f"{side.lower()}_hand", ua + 1, (0.0, 0.0, -255.0)),
        ]
        markers += [
            MarkerSpec(_side("?SHO", side), ua, (-5.0, sgn * 20.0, 45.0)),
            MarkerSpec(_side("?UPA", side), ua, (-40.0, sgn * 45.0, -150.0)),
            MarkerSpec(_side("?ELB", side), ua, (0.0, sgn * 35.0, -300.0)),
            MarkerSpec(_side("?FRM", side), ua + 1, (-20.0, sgn * 38.0, -120.0)),
            MarkerSpec(_side("?WRA", side), ua + 1, (35.0, sgn * 5.0, -250.0)),
            MarkerSpec(_side("?WRB", side), ua + 1, (-35.0, sgn * 5.0, -250.0)),
            MarkerSpec(_side("?FIN", side), ua + 2, (10.0, sgn * 8.0, -85.0)),
        ]
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        th = len(segs)
        segs += [
            Segment(f"{side.lower()}_thigh", 0, (0.0, sgn * 85.0, 0.0)),
            Segment(f"{side.lower()}_shank", th, (0.0, 0.0, -430.0)),
            Segment(f"{side.lower()}_foot", th + 1, (0.0, 0.0, -420.0)),
        ]
        markers += [
            MarkerSpec(_side("?THI", side), th, (0.0, sgn * 75.0, -230.0)),
            MarkerSpec(_side("?THF", side), th, (75.0, sgn * 10.0, -150.0)),
            MarkerSpec(_side("?KNE", side), th, (0.0, sgn * 55.0, -430.0)),
            MarkerSpec(_side("?SHN", side), th + 1, (55.0, 0.0, -150.0)),
            MarkerSpec(_side("?TIB", side), th + 1, (0.0, sgn * 60.0, -220.0)),
            MarkerSpec(_side("?ANK", side), th + 1, (0.0, sgn * 40.0, -420.0)),
            MarkerSpec(_side("?HEE", side), th + 2, (-70.0, 0.0, -25.0)),
            MarkerSpec(_side("?TOE", side), th + 2, (150.0, sgn * 5.0, -30.0)),
            MarkerSpec(_side("?MT5", side), th + 2, (110.0, sgn * 40.0, -45.0)),
        ]
    return tuple(segs), tuple(markers)


#: The 15 segments, parents before children.
SEGMENTS, MARKERS = _build()
#: Segment index by name.
SEGMENT_INDEX = {s.name: i for i, s in enumerate(SEGMENTS)}
#: Marker names in channel order.
MARKER_NAMES = tuple(m.name for m in MARKERS)
#: Points on the sole of each foot (in the foot frame) used to keep the body on the floor.
SOLE_POINTS = ((-75.0, 0.0, -60.0), (175.0, 0.0, -60.0))


@dataclass(frozen=True, eq=False)
class Body:
    """A sized instance of the skeleton: joint and marker offsets of one subject (mm)."""

    height_mm: float
    joints: FloatArray  # (S, 3) joint position of each segment in its parent's frame
    marker_offsets: FloatArray  # (M, 3)
    marker_segment: IntArray  # (M,)
    parents: tuple[int, ...]

    @property
    def n_segments(self) -> int:
        return len(self.parents)

    @property
    def n_markers(self) -> int:
        return int(self.marker_offsets.shape[0])


def make_body(
    height_mm: float = REFERENCE_HEIGHT_MM,
    rng: np.random.Generator | None = None,
    *,
    proportion_sd: float = 0.03,
    marker_sd_mm: float = 4.0,
) -> Body:
    """Scale the skeleton to ``height_mm``, with seeded left/right-symmetric proportion changes
    (relative sd ``proportion_sd`` per limb length) and marker placement jitter (``marker_sd_mm``).
    """
    if not np.isfinite(height_mm) or not 500.0 <= height_mm <= 2500.0:
        raise InputError(f"height_mm must be between 500 and 2500 mm, got {height_mm!r}")
    scale = height_mm / REFERENCE_HEIGHT_MM
    joints = np.array([s.joint for s in SEGMENTS], dtype=np.float64) * scale
    offsets = np.array([m.offset for m in MARKERS], dtype=np.float64) * scale
    segment = np.array([m.segment for m in MARKERS], dtype=np.intp)
    if rng is not None:
        # One length factor per segment kind (left and right limbs share it).
        kinds = [s.name.removeprefix("l_").removeprefix("r_") for s in SEGMENTS]
        unique = sorted(set(kinds))
        factor = dict(
            zip(unique, 1.0 + proportion_sd * rng.standard_normal(len(unique)), strict=True)
        )
        seg_factor = np.array([factor[k] for k in kinds])
        # A segment's children joints and its markers scale with the segment's own length.
        parents = np.array([s.parent for s in SEGMENTS])
        joints[1:] *= seg_factor[parents[1:], None]
        offsets *= seg_factor[segment, None]
        offsets += marker_sd_mm * rng.standard_normal(offsets.shape)
    return Body(
        height_mm=float(height_mm),
        joints=joints,
        marker_offsets=offsets,
        marker_segment=segment,
        parents=tuple(s.parent for s in SEGMENTS),
    )


def euler_matrices(angles: FloatArray) -> FloatArray:
    """Rotation matrices ``Rz(rz) @ Ry(ry) @ Rx(rx)`` for angles ``(..., 3)`` -> ``(..., 3, 3)``."""
    a = np.asarray(angles, dtype=np.float64)
    cx, cy, cz = np.cos(a[..., 0]), np.cos(a[..., 1]), np.cos(a[..., 2])
    sx, sy, sz = np.sin(a[..., 0]), np.sin(a[..., 1]), np.sin(a[..., 2])
    r = np.empty((*a.shape[:-1], 3, 3))
    r[..., 0, 0] = cz * cy
    r[..., 0, 1] = cz * sy * sx - sz * cx
    r[..., 0, 2] = cz * sy * cx + sz * sx
    r[..., 1, 0] = sz * cy
    r[..., 1, 1] = sz * sy * sx + cz * cx
    r[..., 1, 2] = sz * sy * cx - cz * sx
    r[..., 2, 0] = -sy
    r[..., 2, 1] = cy * sx
    r[..., 2, 2] = cy * cx
    return r


def forward_kinematics(
    body: Body, root_position: FloatArray, local_rotations: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Global segment rotations ``(T, S, 3, 3)`` and origins ``(T, S, 3)`` over all frames.

    ``root_position`` is ``(T, 3)``; ``local_rotations[t, s]`` rotates segment ``s`` relative to
    its parent (for the root: relative to the world). One pass over the 15 segments, every frame
    at once: ``R_s = R_parent @ R_local``, ``p_s = p_parent + R_parent @ joint_s``.
    """
    n_frames = root_position.shape[0]
    s_count = body.n_segments
    if local_rotations.shape != (n_frames, s_count, 3, 3):
        raise InputError(
            f"local_rotations must be {(n_frames, s_count, 3, 3)}, got {local_rotations.shape}"
        )
    rot = np.empty_like(local_rotations)
    pos = np.empty((n_frames, s_count, 3))
    for s, parent in enumerate(body.parents):
        if parent < 0:
            rot[:, s] = local_rotations[:, s]
            pos[:, s] = root_position + rot[:, s] @ body.joints[s]
        else:
            rot[:, s] = rot[:, parent] @ local_rotations[:, s]
            pos[:, s] = pos[:, parent] + rot[:, parent] @ body.joints[s]
    return rot, pos


def marker_positions(body: Body, rotations: FloatArray, origins: FloatArray) -> FloatArray:
    """Marker positions ``(T, M, 3)``: ``p_m = p_seg + R_seg @ offset_m``."""
    seg = body.marker_segment
    out: FloatArray = origins[:, seg] + np.einsum(
        "tmij,mj->tmi", rotations[:, seg], body.marker_offsets
    )
    return out


def sole_heights(body: Body, rotations: FloatArray, origins: FloatArray) -> FloatArray:
    """Height ``(T,)`` of the lowest sole point of either foot (for floor contact)."""
    feet = [SEGMENT_INDEX["l_foot"], SEGMENT_INDEX["r_foot"]]
    scale = body.height_mm / REFERENCE_HEIGHT_MM
    sole = np.array(SOLE_POINTS) * scale
    pts = origins[:, feet, None, :] + np.einsum("tfij,pj->tfpi", rotations[:, feet], sole)
    heights: FloatArray = pts[..., 2].min(axis=(1, 2))
    return heights
