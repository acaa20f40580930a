"""The C3D binary layout, read with numpy: header, parameter section and the 3D point block.

This module checks a file *before* it is handed to ezc3d, so that a damaged file gives a
:class:`~mocaplabel.errors.FileFormatError` instead of a crash inside the C++ library, and it
decodes the point block itself for the cases ezc3d does not cover (more than 65,535 frames).

Layout (c3d.org, "The C3D file format", chapters 2-3):

* 512-byte blocks. Block 1 is the header: byte 0 is the first parameter block (1-based),
  byte 1 the key ``0x50``; 16-bit words follow (points, analog samples per frame, first and last
  frame, max gap, scale (float), data start block, analog samples per point frame, rate (float)).
* The parameter section starts with 4 bytes (reserved, reserved, number of blocks, processor type
  83 + n: 84 Intel, 85 DEC, 86 MIPS), then group and parameter records.
* The data section holds, per frame, ``4 * points`` words (x, y, z, residual/camera word) and then
  the analog samples; words are float32 when POINT:SCALE < 0, else int16 scaled by POINT:SCALE.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import FileFormatError

BLOCK = 512
KEY = 0x50
INTEL, DEC, MIPS = 84, 85, 86
PROCESSORS = {INTEL: "Intel", DEC: "DEC", MIPS: "MIPS"}
#: Parameter type codes: character, byte, int16, float32.
CHAR, BYTE, INT, FLOAT = -1, 1, 2, 4
TYPE_NAMES = {CHAR: "text", BYTE: "byte", INT: "integer", FLOAT: "float"}
#: The header's 16-bit last-frame field saturates here; longer files need the parameters.
MAX_HEADER_FRAME = 0xFFFF


@dataclass(frozen=True)
class RawParameter:
    """One parameter record as stored: its type code, dimensions and value bytes; ``offset`` is
    the byte offset of the value bytes in the file (-1 when unknown)."""

    type: int
    dims: tuple[int, ...]
    data: bytes
    offset: int = -1
    description: bytes = b""
    locked: bool = False
    #: The name as stored (the keys of :attr:`Layout.parameters` are stripped and upper case).
    spelling: str = ""


@dataclass(frozen=True)
class RawGroup:
    """One group record as stored: its name (stripped, upper case), description, lock flag and
    the name as stored."""

    name: str
    description: bytes = b""
    locked: bool = False
    spelling: str = ""


@dataclass(frozen=True)
class Layout:
    """What the header and the parameter section say about a C3D file."""

    file_size: int
    processor: int
    n_points: int
    analog_words: int  # analog samples per point frame (channels x subframes)
    first_frame: int  # as stored (1-based by the standard, 0 in some files)
    last_frame: int
    scale: float  # < 0: float32 data; > 0: int16 data times scale
    data_start: int  # 1-based 512-byte block of the data section
    rate: float
    parameters: dict[tuple[str, str], RawParameter] = field(repr=False)
    #: The group records, in file order.
    groups: tuple[RawGroup, ...] = field(default=(), repr=False)
    #: All-zero frames at the end that are the zero padding of the last block.
    padding_frames: int = 0

    @property
    def word_size(self) -> int:
        return 4 if self.scale < 0 else 2

    @property
    def frame_words(self) -> int:
        return 4 * self.n_points + self.analog_words

    @property
    def frame_bytes(self) -> int:
        return self.frame_words * self.word_size

    @property
    def data_offset(self) -> int:
        return (self.data_start - 1) * BLOCK

    @property
    def header_frames(self) -> int:
        """Frame count from the 16-bit header fields (what ezc3d reads)."""
        first = self.first_frame
        last = self.last_frame
        if first == 0:  # some writers store 0-based frame numbers
            return last + 1
        return last - first + 1

    @property
    def frames_in_file(self) -> int:
        """How many whole frames the bytes after the data start can hold."""
        if self.frame_bytes == 0:
            return 0
        return max(0, self.file_size - self.data_offset) // self.frame_bytes

    def ints(self, group: str, name: str) -> list[int] | None:
        """An integer (or byte) parameter's values, ``None`` if absent or of another type."""
        p = self.parameters.get((group, name))
        if p is None or p.type not in (INT, BYTE):
            return None
        dtype = _int_dtype(self.processor) if p.type == INT else np.dtype(np.int8)
        return [int(x) for x in np.frombuffer(p.data, dtype=dtype)]

    def floats(self, group: str, name: str) -> list[float] | None:
        """A float parameter's values, ``None`` if absent or of another type."""
        p = self.parameters.get((group, name))
        if p is None or p.type != FLOAT:
            return None
        return [float(x) for x in decode_floats(p.data, self.processor)]

    def n_frames(self) -> int:
        """The real frame count, following the extended-frames conventions past 65,535.

        When the header's last frame is saturated (65,535), the count comes from
        TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD (two 16-bit words each, low word first),
        then POINT:LONG_FRAMES (float), then a float POINT:FRAMES, and last from the file size.
        """
        frames = self.header_frames
        if self.last_frame != MAX_HEADER_FRAME:
            return frames
        start = self.ints("TRIAL", "ACTUAL_START_FIELD")
        end = self.ints("TRIAL", "ACTUAL_END_FIELD")
        if start is not None and end is not None and len(start) >= 2 and len(end) >= 2:
            first = (start[0] & 0xFFFF) + ((start[1] & 0xFFFF) << 16)
            last = (end[0] & 0xFFFF) + ((end[1] & 0xFFFF) << 16)
            if last >= first:
                return max(frames, last - first + 1)
        for group, name in (("POINT", "LONG_FRAMES"), ("POINT", "FRAMES")):
            values = self.floats(group, name)
            if values and np.isfinite(values[0]) and values[0] >= 1:
                return max(frames, round(values[0]))
        # Vicon style: the header says 65535 and the data simply goes on to the end of the file
        # (the zero padding of the last block is not counted as frames).
        if self.runs_to_end_of_file():
            return self.frames_in_file - self.padding_frames
        return frames

    def first_frame_number(self) -> int:
        """The number of the first frame: TRIAL:ACTUAL_START_FIELD (two 16-bit words, low word
        first) when it is there, else the header's (1-based by the standard, 0 in some files)."""
        start = self.ints("TRIAL", "ACTUAL_START_FIELD")
        if start is not None and len(start) >= 2:
            first = (start[0] & 0xFFFF) + ((start[1] & 0xFFFF) << 16)
            if first == self.first_frame or self.last_frame == MAX_HEADER_FRAME:
                return first
        return self.first_frame

    def runs_to_end_of_file(self) -> bool:
        """True when only the file size can say how many frames there are."""
        if self.last_frame != MAX_HEADER_FRAME or not self.frame_bytes:
            return False
        if self.ints("TRIAL", "ACTUAL_END_FIELD") or self.floats("POINT", "LONG_FRAMES"):
            return False
        if self.floats("POINT", "FRAMES"):
            return False
        spare = self.file_size - self.data_offset - self.header_frames * self.frame_bytes
        return spare >= BLOCK


def _int_dtype(processor: int) -> np.dtype[np.int16]:
    return np.dtype(">i2") if processor == MIPS else np.dtype("<i2")


def _uint_dtype(processor: int) -> np.dtype[np.uint16]:
    return np.dtype(">u2") if processor == MIPS else np.dtype("<u2")


def decode_floats(data: bytes | npt.NDArray[np.uint8], processor: int) -> npt.NDArray[np.float32]:
    """Decode 32-bit floats stored by an Intel (little-endian IEEE), MIPS (big-endian IEEE) or
    DEC (VAX F-float) processor."""
    if processor == MIPS:
        return np.frombuffer(data, dtype=">f4").astype(np.float32)
    if processor != DEC:
        return np.frombuffer(data, dtype="<f4").astype(np.float32)
    # VAX F-float: two little-endian 16-bit words, the first holding sign, exponent (bias 128)
    # and the high mantissa bits; the value is 0.1m x 2^(e-128) = (IEEE reading of the swapped
    # words) / 4. Exponent 0 means zero.
    words = np.frombuffer(data, dtype="<u2").reshape(-1, 2).astype(np.uint32)
    bits = (words[:, 0] << 16) | words[:, 1]
    out = bits.view(np.float32) / np.float32(4.0)
    out[(bits & 0x7F800000) == 0] = 0.0
    return out.astype(np.float32)


def _fail(path: Path, problem: str) -> FileFormatError:
    return FileFormatError(path, problem)


def inspect(path: Path) -> Layout:
    """Read and check the header and parameter section of a C3D file.

    Raises :class:`FileFormatError` for anything that would make a C3D reader misbehave: a missing
    or short file, a wrong key byte or processor type, a parameter section that runs past the end
    of the file or whose records do not chain, unknown parameter types, or a data section that is
    shorter than the header says.
    """
    try:
        size = os.stat(path).st_size
        with open(path, "rb") as handle:
            head = handle.read(BLOCK)
            if len(head) < BLOCK:
                raise _fail(path, f"too short for a C3D file ({size} bytes, a header is 512)")
            first_block = head[0]
            if head[1] != KEY:
                raise _fail(path, f"not a C3D file (key byte is 0x{head[1]:02x}, expected 0x50)")
            if first_block < 2:
                raise _fail(path, f"bad parameter-section pointer {first_block} in the header")
            start = (first_block - 1) * BLOCK
            if start + 4 > size:
                raise _fail(
                    path,
                    f"truncated: the parameter section starts at byte {start} "
                    f"but the file has {size} bytes",
                )
            handle.seek(start)
            section_head = handle.read(4)
            n_blocks, processor = section_head[2], section_head[3]
            if processor not in PROCESSORS:
                raise _fail(path, f"unknown processor type {processor} (expected 84, 85 or 86)")
            if n_blocks < 1:
                raise _fail(path, "the parameter section claims 0 blocks")
            end = start + n_blocks * BLOCK
            if end > size:
                raise _fail(
                    path,
                    f"truncated: the parameter section needs {n_blocks} blocks (up to byte {end}) "
                    f"but the file has {size} bytes",
                )
            handle.seek(start)
            section = handle.read(n_blocks * BLOCK)
    except OSError as exc:
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc

    u16 = _uint_dtype(processor)
    words = np.frombuffer(head[:20], dtype=u16)
    n_points, analog_measurements, first, last = (int(x) for x in words[1:5])
    data_start = int(words[8])
    analog_per_frame = int(words[9])
    scale = float(decode_floats(head[12:16], processor)[0])
    rate = float(decode_floats(head[20:24], processor)[0])

    groups, parameters = _walk_parameters(path, section, processor, start)
    for group, name in sorted(NEEDS_VALUE & parameters.keys()):
        if not parameters[group, name].data:  # ezc3d 1.7 dies of a segfault on it
            raise _fail(path, f"parameter {group}:{name} has no value")

    # POINT:DATA_START and POINT:USED are authoritative when present (the readers follow them).
    used = _first_int(parameters, ("POINT", "USED"), processor)
    if used is not None and used & 0xFFFF != n_points:
        raise _fail(path, f"header says {n_points} points but POINT:USED says {used & 0xFFFF}")
    ds = _first_int(parameters, ("POINT", "DATA_START"), processor)
    if ds is not None and ds & 0xFFFF:
        data_start = ds & 0xFFFF
    # POINT:SCALE wins over the header copy (ezc3d, for one, leaves the header at -1).
    scale_param = parameters.get(("POINT", "SCALE"))
    if scale_param is not None and scale_param.type == FLOAT and len(scale_param.data) >= 4:
        from_param = float(decode_floats(scale_param.data[:4], processor)[0])
        if np.isfinite(from_param) and from_param != 0:
            scale = from_param
    if not np.isfinite(scale) or scale == 0:
        scale = -1.0  # a zero scale can only mean float data (int16 data would be all zero)
    if analog_per_frame and analog_measurements % analog_per_frame:
        raise _fail(
            path,
            f"{analog_measurements} analog samples per frame is not a multiple of "
            f"{analog_per_frame} samples per channel",
        )
    if data_start < 2 or data_start * BLOCK <= start:
        raise _fail(path, f"bad data-section pointer (block {data_start})")
    layout = Layout(
        file_size=size,
        processor=processor,
        n_points=n_points,
        analog_words=analog_measurements,
        first_frame=first,
        last_frame=last,
        scale=scale,
        data_start=data_start,
        rate=rate,
        parameters=parameters,
        groups=groups,
    )
    if layout.runs_to_end_of_file():
        layout = replace(layout, padding_frames=_padding_frames(path, layout))
    if n_points or analog_measurements:
        if first > last and first != 0:
            raise _fail(path, f"header frame range is empty (first {first}, last {last})")
        frames = layout.n_frames()
        needed = layout.data_offset + frames * layout.frame_bytes
        if needed > size:
            raise _fail(
                path,
                f"truncated: {frames} frames of {layout.frame_bytes} bytes need {needed} bytes, "
                f"the file has {size}",
            )
    return layout


def _padding_frames(path: Path, layout: Layout) -> int:
    """How many of the last frames are all-zero bytes inside the final 512-byte block."""
    frames = layout.frames_in_file
    tail = min(frames, BLOCK // layout.frame_bytes + 1)
    if tail == 0:
        return 0
    try:
        with open(path, "rb") as handle:
            handle.seek(layout.data_offset + (frames - tail) * layout.frame_bytes)
            raw = handle.read(tail * layout.frame_bytes)
    except OSError as exc:
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    zero = ~np.frombuffer(raw, dtype=np.uint8).reshape(tail, -1).any(axis=1)
    nonzero = np.flatnonzero(~zero)
    return int(tail if nonzero.size == 0 else tail - 1 - nonzero[-1])


def _first_int(
    parameters: dict[tuple[str, str], RawParameter], key: tuple[str, str], processor: int
) -> int | None:
    p = parameters.get(key)
    if p is None or p.type not in (INT, BYTE) or len(p.data) < abs(p.type):
        return None
    if p.type == BYTE:
        return int(p.data[0])
    return int(np.frombuffer(p.data[:2], dtype=_uint_dtype(processor))[0])


def _s8(byte: int) -> int:
    """A byte as a signed 8-bit integer."""
    return byte - 256 if byte > 127 else byte


#: Parameters whose first value ezc3d 1.7 reads without checking there is one: present with
#: no value (a dimension of 0), they make it die of a segfault.
NEEDS_VALUE = frozenset(
    {("POINT", "USED"), ("POINT", "SCALE"), ("POINT", "RATE"), ("POINT", "FRAMES"),
     ("ANALOG", "USED"), ("ANALOG", "GEN_SCALE"), ("ANALOG", "RATE"),
     ("ROTATION", "USED"), ("ROTATION", "DATA_START"), ("ROTATION", "RATIO")}
)  # fmt: skip

#: Longest group or parameter description read: ezc3d 1.7 reads the length byte as signed, and
#: a longer one makes it allocate and fill gigabytes.
MAX_DESCRIPTION = 127


def _check_description(path: Path, what: str, length: int) -> None:
    if length > MAX_DESCRIPTION:
        raise _fail(
            path,
            f"parameter section: the description of {what} is {length} characters long "
            f"(at most {MAX_DESCRIPTION} can be read)",
        )


def _walk_parameters(
    path: Path, section: bytes, processor: int, base: int = 0
) -> tuple[tuple[RawGroup, ...], dict[tuple[str, str], RawParameter]]:
    """Follow the chain of group and parameter records, checking every size against the section
    (which starts at byte ``base`` of the file): the groups in file order and the parameters by
    ``(group, name)``, in file order."""
    i16 = _int_dtype(processor)
    end = len(section)
    pos = 4
    groups: dict[int, RawGroup] = {}
    pending: list[tuple[int, str, RawParameter]] = []
    seen = 0
    while pos + 2 <= end:
        n_chars = _s8(section[pos])
        if n_chars == 0:
            break
        locked = n_chars < 0
        n_chars = abs(n_chars)
        ident = _s8(section[pos + 1])
        name_end = pos + 2 + n_chars
        if name_end + 2 > end:
            raise _fail(path, f"parameter section: record at byte {pos} runs past its end")
        try:
            spelling = section[pos + 2 : name_end].decode("ascii")
        except UnicodeDecodeError:
            problem = f"parameter section: record at byte {pos} has a non-text name"
            raise _fail(path, problem) from None
        name = spelling.strip().upper()
        offset_at = name_end
        offset = int(np.frombuffer(section[offset_at : offset_at + 2], dtype=i16)[0])
        body = offset_at + 2
        if ident < 0:
            if body + 1 > end or body + 1 + section[body] > end:
                raise _fail(path, f"parameter section: group {name} runs past its end")
            record_end = body + 1 + section[body]
            _check_description(path, f"group {name}", section[body])
            groups[-ident] = RawGroup(name, section[body + 1 : record_end], locked, spelling)
        elif ident > 0:
            if body + 2 > end:
                raise _fail(path, f"parameter section: parameter {name} runs past its end")
            ptype = _s8(section[body])
            if ptype not in TYPE_NAMES:
                raise _fail(path, f"parameter {name} has unknown type code {ptype}")
            n_dims = section[body + 1]
            if n_dims > 7:
                raise _fail(path, f"parameter {name} has {n_dims} dimensions (at most 7)")
            dims_end = body + 2 + n_dims
            if dims_end > end:
                raise _fail(path, f"parameter section: parameter {name} runs past its end")
            if ptype == CHAR and n_dims == 0:  # ezc3d 1.7 dies of a segfault on it
                raise _fail(path, f"parameter {name} is text with no dimensions (no length)")
            dims = tuple(section[body + 2 : dims_end])
            count = int(np.prod(dims)) if n_dims else 1
            data_end = dims_end + abs(ptype) * count
            if data_end + 1 > end or data_end + 1 + section[data_end] > end:
                raise _fail(path, f"parameter section: parameter {name} runs past its end")
            record_end = data_end + 1 + section[data_end]
            _check_description(path, f"parameter {name}", section[data_end])
            param = RawParameter(
                ptype,
                dims,
                section[dims_end:data_end],
                base + dims_end,
                section[data_end + 1 : record_end],
                locked,
                spelling,
            )
            pending.append((ident, name, param))
        else:
            raise _fail(path, f"parameter section: record {name} at byte {pos} has group id 0")
        seen += 1
        if offset == 0:
            break
        nxt = offset_at + offset
        if nxt <= pos or nxt > end:
            raise _fail(path, f"parameter section: record {name} points outside the section")
        if record_end > nxt:  # overlapping records make ezc3d loop forever
            raise _fail(path, f"parameter section: record {name} overlaps the next record")
        pos = nxt
    if not seen:
        raise _fail(path, "parameter section is empty")
    out: dict[tuple[str, str], RawParameter] = {}
    for ident, name, param in pending:
        group = groups.get(ident)
        if group is None:
            raise _fail(path, f"parameter {name} belongs to group {ident}, which does not exist")
        out[(group.name, name)] = param
    return tuple(groups.values()), out


def read_points(
    path: Path, layout: Layout, n_frames: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Decode the 3D point block: positions ``(T, N, 3)`` as stored (NaN where the residual word
    is negative) and residuals ``(T, N)`` (``-1`` invalid, else residual byte x |POINT:SCALE|).

    One read and a few vectorised numpy operations; no loop over frames.
    """
    n, words = layout.n_points, layout.frame_words
    count = n_frames * words
    try:
        with open(path, "rb") as handle:
            handle.seek(layout.data_offset)
            raw = handle.read(count * layout.word_size)
    except OSError as exc:
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if len(raw) < count * layout.word_size:
        raise _fail(path, f"truncated: the data section ends before frame {n_frames}")
    scale = np.float64(np.float32(abs(layout.scale)))
    if layout.scale < 0:
        block = decode_floats(raw, layout.processor).reshape(n_frames, words)[:, : 4 * n]
        block = block.reshape(n_frames, n, 4)
        with np.errstate(invalid="ignore"):  # a signalling NaN in a damaged file stays NaN
            xyz = block[:, :, :3].astype(np.float64)
        word4 = block[:, :, 3]
        invalid = ~(word4 >= 0)  # negative or NaN residual word: no data
        # The fourth float holds an int16: camera mask in the high byte, residual in the low.
        # (A damaged file's word can be inf or past int64: clipped, it casts without a warning.)
        packed = np.where(invalid, 0, np.minimum(word4, 65535)).astype(np.int64)
        residual_byte = packed & 0xFF
    else:
        block16 = np.frombuffer(raw, dtype=_int_dtype(layout.processor))
        block16 = block16.reshape(n_frames, words)[:, : 4 * n].reshape(n_frames, n, 4)
        xyz = block16[:, :, :3].astype(np.float64) * np.float64(np.float32(layout.scale))
        word = block16[:, :, 3]
        invalid = word < 0
        residual_byte = word.astype(np.int64) & 0xFF
    residuals = np.where(invalid, -1.0, residual_byte * scale)
    xyz[invalid] = np.nan
    return xyz, residuals


def read_analog_words(
    path: Path, layout: Layout, start: int, count: int
) -> npt.NDArray[np.float32]:
    """The analog words of frames ``start:start + count`` as stored, ``(count, analog_words)``
    float32: float files give their floats, integer files their int16 values (unsigned when
    ANALOG:FORMAT says so). Scale and offset are left to the reader of the parameters."""
    words = layout.analog_words
    if words == 0 or count == 0:
        return np.zeros((count, words), dtype=np.float32)
    try:
        with open(path, "rb") as handle:
            handle.seek(layout.data_offset + start * layout.frame_bytes)
            raw = handle.read(count * layout.frame_bytes)
    except OSError as exc:
        raise FileFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if len(raw) < count * layout.frame_bytes:
        raise _fail(path, f"truncated: the data section ends before frame {start + count}")
    if layout.scale < 0:
        block = decode_floats(raw, layout.processor)
    else:
        fmt = layout.parameters.get(("ANALOG", "FORMAT"))
        unsigned = fmt is not None and fmt.data.strip().upper().startswith(b"UNSIGNED")
        dtype = _uint_dtype(layout.processor) if unsigned else _int_dtype(layout.processor)
        block = np.frombuffer(raw, dtype=dtype).astype(np.float32)
    return block.reshape(count, layout.frame_words)[:, 4 * layout.n_points :]
