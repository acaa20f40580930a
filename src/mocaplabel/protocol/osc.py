"""OSC output of labeled frames (docs/design.md §3; Qualisys' layout is the model;
docs/protocol.md §7).

One labeled frame becomes one logical bundle, split into datagrams (each an OSC bundle with the
"immediately" timetag) no larger than the chosen profile:

- ``/mocap/<session>/frame``  ``i frame_number, i time_hi, i time_lo, i n_subjects`` (first)
- ``/mocap/<session>/<subject>/<marker>``  ``f x, f y, f z, i flags`` per visible marker
- ``/mocap/<session>/unlabeled``  ``i first, i total, b xyz (float32 LE), b ids (int32 LE)``
- ``/mocap/<session>/frame/end``  ``i frame_number`` (last)

Only int32 ``i``, float32 ``f``, string ``s`` and blob ``b`` arguments are used (OscJack accepts
nothing else). Messages are built with python-osc's :class:`OscMessageBuilder` (header, end and
unlabeled messages, and the address/type-tag template of each marker, whose three floats and
flags are then packed in the same big-endian layout, vectorised); datagrams are laid out exactly as
:class:`OscBundleBuilder` lays them out, which the tests check byte for byte.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Mapping, Sequence
from typing import Any, Literal, TypeAlias

import numpy as np
from numpy.typing import NDArray
from pythonosc.osc_message_builder import OscMessageBuilder

from mocaplabel.errors import ProtocolError
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import UNITS, UP_AXES, LabeledFrame, SubjectInfo

Preset: TypeAlias = Literal["unity", "unreal", "raw"]
PRESETS: tuple[str, ...] = ("unity", "unreal", "raw")

PROFILES: dict[str, int] = {"default": 1472, "oscjack": 4096}
"""Datagram size profiles in bytes: 1,472 (fits an Ethernet MTU) and 4,096 (OscJack/OscCore)."""

BUNDLE_HEADER = b"#bundle\x00" + b"\x00\x00\x00\x00\x00\x00\x00\x01"
"""``#bundle`` and the timetag 1 ("immediately"): the first 16 bytes of every datagram."""

_MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_MIN_PROFILE = 64
_MAX_PROFILE = 65507
_MARKER_ARGS = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("flags", ">i4")])


def _bad(message: str, code: ErrorCode = ErrorCode.BAD_FIELD) -> ProtocolError:
    return ProtocolError(code, message)


def convert_points(
    xyz_mm: NDArray[Any], preset: Preset, units: str = "mm", up: str = "z"
) -> NDArray[np.float32]:
    """Convert (N, 3) points in ``units`` (the session's, mm by default) to a preset's frame.

    ``up`` is the capture's up axis (``"z"``: right-handed Z up, as Qualisys and Vicon's default;
    ``"y"``: right-handed Y up, as OptiTrack and some Vicon set-ups). A Y-up capture is first
    turned to Z up by the rotation of +90 degrees about X, (x, y, z) -> (x, -z, y), so a person
    stands upright in the engine whichever way the capture was set up.
    ``unity``: metres, Y up, left-handed: (x, z, y) / 1000 of the Z-up millimetre values.
    ``unreal``: centimetres, Z up, left-handed: (x, -y, z) / 10 of the Z-up millimetre values.
    ``raw``: as received (the session's units and axes). NaN stays NaN. Returns float32 (N, 3).
    """
    if preset not in PRESETS:
        raise _bad(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    if units not in UNITS:
        raise _bad(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    if up not in UP_AXES:
        raise _bad(f"up must be one of {', '.join(UP_AXES)}, got {up!r}")
    pts = np.asarray(xyz_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise _bad(f"points must have shape (N, 3), got {pts.shape}")
    if preset == "raw":
        return np.ascontiguousarray(pts, dtype=np.float32)
    mm = pts * _MM_PER_UNIT[units]
    if up == "y":
        mm = np.stack([mm[:, 0], -mm[:, 2], mm[:, 1]], axis=1)  # R_x(+90 deg): Y up -> Z up
    if preset == "unity":
        out = mm[:, [0, 2, 1]] / 1000.0  # right-handed Z-up mm → left-handed Y-up m
    else:
        out = np.stack([mm[:, 0], -mm[:, 1], mm[:, 2]], axis=1) / 10.0  # → left-handed Z-up cm
    return np.ascontiguousarray(out, dtype=np.float32)


def _int32(value: int) -> int:
    """Wrap an integer to a signed int32 (two's complement of its low 32 bits)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


def split_time(time_us: int) -> tuple[int, int]:
    """Split an int64 microsecond time into int32 words: t = hi * 2**32 + (lo & 0xFFFFFFFF)."""
    return _int32(time_us >> 32), _int32(time_us)


def join_time(hi: int, lo: int) -> int:
    """Inverse of :func:`split_time`."""
    return (hi << 32) | (lo & 0xFFFFFFFF)


def frame_number(frame: LabeledFrame) -> int:
    """The OSC frame number: ``source_frame`` if known (>= 0), else ``seq``, wrapped to int32."""
    return _int32(frame.source_frame if frame.source_frame >= 0 else frame.seq)


def frame_time_us(frame: LabeledFrame) -> int:
    """The OSC frame time: ``source_time_us`` if known (>= 0), else ``publish_time_us``."""
    return frame.source_time_us if frame.source_time_us >= 0 else frame.publish_time_us


def build_message(address: str, args: Sequence[tuple[Any, str]]) -> bytes:
    """One OSC message built with python-osc's builder; ``args`` are (value, type tag) pairs."""
    builder = OscMessageBuilder(address)
    for value, tag in args:
        builder.add_arg(value, tag)
    try:
        return bytes(builder.build().dgram)
    except Exception as exc:  # python-osc's BuildError or struct.error
        raise _bad(f"cannot build OSC message {address!r}: {exc}") from exc


def _element(message: bytes) -> bytes:
    """A bundle element: the message's big-endian int32 size, then the message."""
    return struct.pack(">i", len(message)) + message


@functools.lru_cache(maxsize=16384)
def _template(address: str) -> bytes:
    """A marker message's bundle element without its 16 argument bytes: the element size, the
    address and the ``,fffi`` type tags."""
    return _element(build_message(address, [(0.0, "f"), (0.0, "f"), (0.0, "f"), (0, "i")]))[:-16]


class OscEncoder:
    """Turns the labeled frames of one session into OSC datagrams (see the module docstring).

    ``subjects`` gives each subject's marker names (from ``Opened``/``Description``); a subject
    not listed, or a marker beyond its list, is named by its index (``"0"``, ``"1"``, ...).
    Positions are converted from ``units`` and the capture's ``up`` axis by ``preset``
    (:func:`convert_points`). ``profile`` is
    the largest datagram in bytes. Address templates are cached per subject.
    """

    def __init__(
        self,
        subjects: Sequence[SubjectInfo] | Mapping[str, Sequence[str]] = (),
        *,
        preset: Preset = "raw",
        units: str = "mm",
        profile: int = PROFILES["default"],
        include_unlabeled: bool = True,
        up: str = "z",
    ) -> None:
        if preset not in PRESETS:
            raise _bad(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        if units not in UNITS:
            raise _bad(f"units must be one of {', '.join(UNITS)}, got {units!r}")
        if up not in UP_AXES:
            raise _bad(f"up must be one of {', '.join(UP_AXES)}, got {up!r}")
        if (
            isinstance(profile, bool)
            or not isinstance(profile, int)
            or not _MIN_PROFILE <= profile <= _MAX_PROFILE
        ):
            raise _bad(
                f"profile must be a byte count in [{_MIN_PROFILE}, {_MAX_PROFILE}], got {profile!r}"
            )
        if isinstance(subjects, Mapping):
            self._markers = {name: tuple(markers) for name, markers in subjects.items()}
        else:
            self._markers = {s.name: s.markers for s in subjects}
        self.preset: Preset = preset
        self.units = units
        self.up = up
        self.profile = profile
        self.include_unlabeled = include_unlabeled
        self._templates: dict[tuple[str, str, int], list[bytes]] = {}

    def _marker_templates(self, session: str, subject: str, count: int) -> list[bytes]:
        key = (session, subject, count)
        templates = self._templates.get(key)
        if templates is None:
            names = list(self._markers.get(subject, ()))[:count]
            names += [str(i) for i in range(len(names), count)]
            templates = [_template(f"/mocap/{session}/{subject}/{name}") for name in names]
            if len(self._templates) > 4096:
                self._templates.clear()
            self._templates[key] = templates
        return templates

    def _head_elements(self, frame: LabeledFrame) -> list[bytes]:
        """Bundle elements of the header, then of every visible marker, in subject order."""
        session = frame.session
        number = frame_number(frame)
        hi, lo = split_time(frame_time_us(frame))
        out = [
            _element(
                build_message(
                    f"/mocap/{session}/frame",
                    [(number, "i"), (hi, "i"), (lo, "i"), (len(frame.subjects), "i")],
                )
            )
        ]
        for subject in frame.subjects:
            m = subject.positions.shape[0]
            if m == 0:
                continue
            templates = self._marker_templates(session, subject.name, m)
            xyz = convert_points(subject.positions, self.preset, self.units, self.up)
            visible = np.all(np.isfinite(xyz), axis=1)
            args = np.empty(m, dtype=_MARKER_ARGS)
            args["x"], args["y"], args["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            args["flags"] = subject.flags
            raw = args.tobytes()
            for i in np.flatnonzero(visible).tolist():
                out.append(templates[i] + raw[16 * i : 16 * i + 16])
        return out

    def datagrams(self, frame: LabeledFrame) -> list[bytes]:
        """One frame → one or more OSC bundle datagrams, each at most ``profile`` bytes.

        Raises ProtocolError TOO_LARGE only if a single message cannot fit in a datagram.
        """
        elements = self._head_elements(frame)
        end = build_message(f"/mocap/{frame.session}/frame/end", [(frame_number(frame), "i")])
        return _pack(elements, _element(end), frame, self)


def _unlabeled_message(
    address: str, first: int, total: int, xyz: NDArray[np.float32], ids: NDArray[np.int32]
) -> bytes:
    return build_message(
        address,
        [
            (first, "i"),
            (total, "i"),
            (np.ascontiguousarray(xyz, dtype="<f4").tobytes(), "b"),
            (np.ascontiguousarray(ids, dtype="<i4").tobytes(), "b"),
        ],
    )


def _padded_string_size(text: str) -> int:
    n = len(text.encode("utf-8")) + 1
    return n + (-n % 4)


def _pack(
    elements: list[bytes], end: bytes, frame: LabeledFrame, encoder: OscEncoder
) -> list[bytes]:
    """Pack bundle elements greedily into datagrams of at most ``encoder.profile`` bytes."""
    profile = encoder.profile
    capacity = profile - len(BUNDLE_HEADER)
    datagrams: list[bytes] = []
    current: list[bytes] = []
    used = 0

    def flush() -> None:
        nonlocal current, used
        if current:
            datagrams.append(BUNDLE_HEADER + b"".join(current))
        current, used = [], 0

    def too_large(size: int) -> ProtocolError:
        return _bad(
            f"an OSC message of {size - 4} bytes cannot fit a {profile}-byte datagram",
            ErrorCode.TOO_LARGE,
        )

    def add(element: bytes) -> None:
        nonlocal used
        size = len(element)
        if size > capacity:
            raise too_large(size)
        if used + size > capacity:
            flush()
        current.append(element)
        used += size

    for element in elements:  # inlined add(): this loop runs once per visible marker
        size = len(element)
        if used + size > capacity:
            if size > capacity:
                raise too_large(size)
            flush()
        current.append(element)
        used += size
    u = frame.unlabeled.shape[0]
    if encoder.include_unlabeled and u:
        address = f"/mocap/{frame.session}/unlabeled"
        # message size = address + ",iibb" (8) + 2 ints (8) + 2 blob sizes (8) + 16 bytes per point
        fixed = _padded_string_size(address) + 8 + 8 + 8
        per_full = (capacity - 4 - fixed) // 16
        if per_full < 1:
            raise _bad(
                f"an unlabeled point cannot fit a {profile}-byte datagram", ErrorCode.TOO_LARGE
            )
        xyz = convert_points(frame.unlabeled, encoder.preset, encoder.units, encoder.up)
        first = 0
        while first < u:
            fits = (capacity - used - 4 - fixed) // 16
            if fits < 1:
                flush()
                fits = per_full
            stop = min(u, first + fits)
            add(
                _element(
                    _unlabeled_message(
                        address, first, u, xyz[first:stop], frame.unlabeled_ids[first:stop]
                    )
                )
            )
            first = stop
    add(end)
    flush()
    return datagrams


def osc_datagrams(
    frame: LabeledFrame,
    *,
    preset: Preset = "raw",
    units: str = "mm",
    profile: int = PROFILES["default"],
    include_unlabeled: bool = True,
    subjects: Sequence[SubjectInfo] | Mapping[str, Sequence[str]] = (),
    up: str = "z",
) -> list[bytes]:
    """One labeled frame → OSC bundle datagrams of at most ``profile`` bytes each (``up``: the
    capture's up axis, see :func:`convert_points`).

    ``subjects`` names the markers (``SubjectInfo`` of the session, or a mapping subject →
    marker names); markers without a name are addressed by their index. For a stream of frames,
    keep one :class:`OscEncoder` per session instead (it caches the address templates).
    """
    encoder = OscEncoder(
        subjects,
        preset=preset,
        units=units,
        profile=profile,
        include_unlabeled=include_unlabeled,
        up=up,
    )
    return encoder.datagrams(frame)
