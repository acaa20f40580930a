"""The rest of a take: what a C3D file written from another one keeps of it.

A labeled output is a new set of point channels over the same capture, so it keeps everything of
the input file (the *take*) that is not those channels: every group and parameter (EVENT, SEG,
MANUFACTURER, PROCESSING, FORCE_PLATFORM, ...) record for record, with its description and lock
flag, the analog samples of every frame as stored, the header's events and interpolation gap, and
the first-frame number.

ezc3d lays out the output's own records (the POINT channels, SUBJECTS and the frame counts), as it
does for any file mocaplabel writes; its writer cannot copy a take (it retypes byte parameters,
trims text, rewrites ANALOG:OFFSET and adds parameters of its own), so the take's records are
copied here, from the raw records :mod:`mocaplabel.io._c3dbin` walks. Values are converted to
Intel byte order (the output is an Intel float file); analog words go as float32, which holds
every int16 exactly, so ANALOG:SCALE / OFFSET / GEN_SCALE apply to them unchanged.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import _c3dbin
from mocaplabel.io._c3dbin import BLOCK, RawGroup, RawParameter

#: POINT parameters that describe the point channels and the data layout: always the output's.
_POINT_OWN = re.compile(r"^(USED|FRAMES|SCALE|DATA_START|RATE|LABELS\d*|DESCRIPTIONS\d*)$")
#: Most 512-byte blocks a parameter section can have (its block count is one byte).
MAX_SECTION_BLOCKS = 255

Key = tuple[str, str]


@dataclass(frozen=True)
class Take:
    """A C3D file whose non-point content an output keeps: its path, layout and header block."""

    path: Path
    layout: _c3dbin.Layout
    header: bytes
    n_frames: int

    @property
    def first_frame(self) -> int:
        return self.layout.first_frame_number()

    @property
    def analog_words(self) -> int:
        return self.layout.analog_words

    @property
    def units(self) -> str:
        """The take's POINT:UNITS, lower case (the output's positions use them)."""
        units = self.layout.parameters.get(("POINT", "UNITS"))
        return units.data.decode("ascii", "replace").strip().lower() if units else ""

    def analog(self, start: int, count: int) -> np.ndarray:
        """The analog words of frames ``start:start + count``, ``(count, analog_words)``."""
        return _c3dbin.read_analog_words(self.path, self.layout, start, count)


def open_take(path: Path) -> Take:
    """Check and describe ``path`` as a take (:class:`FileFormatError` if it is not a C3D)."""
    layout = _c3dbin.inspect(path)
    try:
        with open(path, "rb") as handle:
            header = handle.read(BLOCK)
    except OSError as exc:  # pragma: no cover - inspect has just read it
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    n_frames = layout.n_frames() if layout.n_points or layout.analog_words else 0
    return Take(path, layout, header, n_frames)


def intel_value(param: RawParameter, processor: int) -> bytes:
    """A parameter's value bytes in Intel order (text and bytes are left as they are)."""
    if processor == _c3dbin.INTEL or param.type in (_c3dbin.CHAR, _c3dbin.BYTE):
        return param.data
    if param.type == _c3dbin.FLOAT:
        return _c3dbin.decode_floats(param.data, processor).astype("<f4").tobytes()
    big = processor == _c3dbin.MIPS
    return np.frombuffer(param.data, dtype=">i2" if big else "<i2").astype("<i2").tobytes()


def merged_records(
    own: _c3dbin.Layout, take: Take, values: Mapping[Key, bytes]
) -> list[tuple[RawGroup, list[tuple[str, RawParameter]]]]:
    """The output's groups and their parameters: the take's in its order, its POINT channel
    records and :data:`_OWN_GROUPS` replaced by ``own``'s, then ``own``'s other groups the take
    lacks. ``values`` sets the value bytes of some parameters (Intel order)."""
    t_layout = take.layout
    rotation = t_layout.ints("ROTATION", "USED")
    skip_take = {"ROTATION"} if rotation and rotation[0] else set()  # its data is not copied
    out: list[tuple[RawGroup, list[tuple[str, RawParameter]]]] = []
    names: list[str] = []
    for group in t_layout.groups:
        if group.name in skip_take:
            continue
        taken = _params_of(t_layout, group.name, t_layout.processor)
        mine = _params_of(own, group.name, own.processor)
        if group.name == "POINT":
            own_point = [(k, p) for k, p in mine if _POINT_OWN.match(k) or k == "LONG_FRAMES"]
            have = {k for k, _ in own_point}
            params = own_point + [
                (k, p) for k, p in taken if not _POINT_OWN.match(k) and k not in have
            ]
        elif group.name == "SUBJECTS" and mine and _texts(mine, "NAMES") != _texts(taken, "NAMES"):
            params = mine  # other subjects than the take's: its per-subject lists do not apply
        elif group.name == "TRIAL":
            params = _with(taken, mine)
        else:
            params = taken
        out.append((group, params))
        names.append(group.name)
    for group in own.groups:
        if group.name not in names:
            out.append((group, _params_of(own, group.name, own.processor)))
    return [(g, [(k, _set(p, values.get((g.name, k)))) for k, p in params]) for g, params in out]


def _texts(params: list[tuple[str, RawParameter]], name: str) -> list[str] | None:
    """The strings of a text parameter among ``params`` (``None`` if absent)."""
    for key, p in params:
        if key == name and p.type == _c3dbin.CHAR and p.dims:
            width = p.dims[0]
            raw = p.data.decode("ascii", "replace")
            return [raw[i : i + width].strip() for i in range(0, len(raw), width or 1)]
    return None


def _params_of(
    layout: _c3dbin.Layout, group: str, processor: int
) -> list[tuple[str, RawParameter]]:
    return [
        (name, replace(p, data=intel_value(p, processor), offset=-1))
        for (g, name), p in layout.parameters.items()
        if g == group
    ]


def _with(
    params: list[tuple[str, RawParameter]], override: list[tuple[str, RawParameter]]
) -> list[tuple[str, RawParameter]]:
    """``params`` with the entries of ``override`` replacing (or appended to) them."""
    extra = dict(override)
    out = [(k, extra.pop(k, p)) for k, p in params]
    return out + list(extra.items())


def _set(param: RawParameter, value: bytes | None) -> RawParameter:
    if value is None:
        return param
    if len(value) != len(param.data):
        raise ValueError(f"value of {len(value)} bytes for a parameter of {len(param.data)}")
    return replace(param, data=value)


def encode_section(groups: Iterable[tuple[RawGroup, list[tuple[str, RawParameter]]]]) -> bytes:
    """An Intel parameter section (whole 512-byte blocks) holding ``groups``."""
    records: list[tuple[str, int, bool, bytes]] = []
    for gid, (group, params) in enumerate(groups, start=1):
        name = group.spelling or group.name
        records.append((name, -gid, group.locked, _counted(group.description)))
        for key, p in params:
            body = struct.pack("<bB", p.type, len(p.dims)) + bytes(p.dims) + p.data
            records.append((p.spelling or key, gid, p.locked, body + _counted(p.description)))
    chunks = []
    for i, (name, ident, locked, body) in enumerate(records):
        raw = name.encode("ascii")
        if not 0 < len(raw) <= 127 or 2 + len(body) > 0x7FFF:
            raise InputError(f"C3D parameter {name!r} cannot be stored (name or value too long)")
        offset = 0 if i == len(records) - 1 else 2 + len(body)
        head = struct.pack("<bb", -len(raw) if locked else len(raw), ident)
        chunks.append(head + raw + struct.pack("<h", offset) + body)
    data = b"".join(chunks)
    n_blocks = -(-(4 + len(data)) // BLOCK)
    if n_blocks > MAX_SECTION_BLOCKS:
        raise InputError(f"the C3D parameters need {n_blocks} blocks (at most 255)")
    head = bytes([1, _c3dbin.KEY, n_blocks, _c3dbin.INTEL])
    return (head + data).ljust(n_blocks * BLOCK, b"\0")


def _counted(text: bytes) -> bytes:
    return bytes([len(text)]) + text


def header_block(
    take: Take,
    *,
    n_points: int,
    scale: float,
    data_start: int,
    rate: float,
    first: int,
    last: int,
) -> bytes:
    """The output's header: its own counts, scale and frame range, the take's analog words,
    interpolation gap and header events (converted to Intel order)."""
    proc = take.layout.processor
    src = take.header
    u16 = np.dtype(">u2") if proc == _c3dbin.MIPS else np.dtype("<u2")
    words = np.frombuffer(src, dtype=u16).astype("<u2")
    out = bytearray(words.tobytes())
    analog_per_channel = int(words[9]) if take.analog_words else 0
    struct.pack_into(
        "<BBHHHHH", out, 0, 2, _c3dbin.KEY, n_points, take.analog_words, first, last, words[5]
    )
    struct.pack_into("<fHHf", out, 12, scale, data_start, analog_per_channel, rate)
    # words 148-149: the label and range section, which is not copied
    struct.pack_into("<HH", out, 294, 0, 0)
    # words 153-188: 18 event times (float); 189-197 display flags and 199-234 labels are bytes
    times = _c3dbin.decode_floats(src[304:376], proc).astype("<f4").tobytes()
    out[304:376] = times
    out[376:394] = src[376:394]
    out[396:468] = src[396:468]
    return bytes(out)
