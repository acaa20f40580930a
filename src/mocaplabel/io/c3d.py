"""Read and write C3D files as :class:`~mocaplabel.io.recording.Recording`.

Division of labour (see ``docs/c3d-library.md`` for the measurement behind it):

* :mod:`mocaplabel.io._c3dbin` checks the header and the parameter section before anything else
  touches the file, so a damaged file raises :class:`~mocaplabel.errors.FileFormatError` and
  never reaches the C++ library; it also decodes and encodes the 3D point block with numpy.
* ``ezc3d`` parses the parameters on read and lays out the header and parameter section on write.

The point block is ours because ezc3d 1.7.2 (a) reads at most 65,535 frames, whatever the
extended-frames parameters say, and (b) swaps the residual and camera-mask bytes of the fourth
point word relative to the C3D standard (residual in the low byte, camera mask in bits 8-14).
"""

from __future__ import annotations

import os
import struct
import tempfile
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import _c3dbin, _c3dtake
from mocaplabel.io._common import FILE_MODE, check_labels_writable, clean_labels, logger
from mocaplabel.io.recording import Recording, is_unlabeled, split_label

#: Millimetres per unit of POINT:UNITS. Empty units mean mm (Clouthier files leave it empty).
UNIT_TO_MM = {"": 1.0, "mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "millimetre": 1.0,
              "millimetres": 1.0, "cm": 10.0, "m": 1000.0, "meter": 1000.0, "meters": 1000.0,
              "metre": 1000.0, "metres": 1000.0}  # fmt: skip

_TYPE_CHAR, _TYPE_INT, _TYPE_FLOAT = -1, 2, 4
#: Largest first-frame number written (TRIAL:ACTUAL_START_FIELD holds 32 bits).
_MAX_FIRST_FRAME = 0x7FFFFFFF


def _ezc3d() -> Any:
    import ezc3d

    return ezc3d


# --- reading ---------------------------------------------------------------------------------


def read_c3d(path: str | os.PathLike[str]) -> Recording:
    """Read the 3D points of a C3D file.

    Positions are millimetres (POINT:UNITS honoured), shape ``(T, N, 3)``, NaN where the point
    is invalid (negative residual word) or all zero. Residuals follow the C3D convention:
    ``> 0`` measured (residual byte x |POINT:SCALE|, in mm), ``0`` interpolated or recovered,
    ``-1`` missing. ``first_frame`` is the number of the first frame (the header's, or
    TRIAL:ACTUAL_START_FIELD past 65,535). Labels past 255 points (POINT:LABELS2, LABELS3,
    ...) are merged; Vicon subject prefixes from SUBJECTS:LABEL_PREFIXES are applied when the
    labels lack them; empty labels become ``*N`` and duplicates get ``_2``, ``_3``, ... (logged).

    Raises :class:`FileFormatError` naming the file for anything damaged or unsupported.
    """
    p = Path(path)
    layout = _c3dbin.inspect(p)
    params = _parameters(p)
    n = layout.n_points
    n_frames = layout.n_frames() if n else 0

    labels = _merged_text(p, params, "POINT", "LABELS")
    if len(labels) < n:
        labels = labels + [""] * (n - len(labels))
    labels = _apply_subject_prefix(p, params, labels[:n])

    factor = _unit_factor(p, params)
    rate = _rate(p, params, layout)
    if n:
        positions, residuals = _c3dbin.read_points(p, layout, n_frames)
        # A gap is a negative residual or a point stored as exactly (0, 0, 0).
        gap = np.isnan(positions).any(axis=2) | (positions == 0.0).all(axis=2)
        positions[gap] = np.nan
        residuals[gap] = -1.0
        if factor != 1.0:
            positions *= factor
            residuals = np.where(residuals > 0, residuals * factor, residuals)
    else:
        positions = np.zeros((n_frames, 0, 3))
        residuals = np.zeros((n_frames, 0))
    return Recording(
        labels=clean_labels(labels, p),
        positions=positions,
        rate=rate,
        residuals=residuals,
        source=str(p),
        first_frame=layout.first_frame_number(),
    )


def _parameters(path: Path) -> dict[str, Any]:
    try:
        c = _ezc3d().c3d(str(path))
        groups = c["parameters"]
        return {name: dict(groups[name]) for name in groups}
    except Exception as exc:  # ezc3d raises RuntimeError, ValueError, IOError, ...
        raise FileFormatError(path, f"cannot parse the C3D parameters ({exc})") from exc


def _param(
    path: Path, params: dict[str, Any], group: str, name: str, types: tuple[int, ...]
) -> Any | None:
    """The value of ``group:name``, ``None`` if absent; wrong type is a FileFormatError."""
    entry = params.get(group, {}).get(name)
    if entry is None:
        return None
    if entry["type"] not in types:
        got = _c3dbin.TYPE_NAMES.get(entry["type"], str(entry["type"]))
        want = " or ".join(_c3dbin.TYPE_NAMES[t] for t in types)
        raise FileFormatError(path, f"parameter {group}:{name} is {got}, expected {want}")
    return entry["value"]


def _text_list(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value]
    return [str(x) for x in value]


def _merged_text(path: Path, params: dict[str, Any], group: str, name: str) -> list[str]:
    """``NAME`` followed by ``NAME2``, ``NAME3``, ... (the >255-entries convention)."""
    out = _text_list(_param(path, params, group, name, (_TYPE_CHAR,)) or [])
    i = 2
    while (more := _param(path, params, group, f"{name}{i}", (_TYPE_CHAR,))) is not None:
        out += _text_list(more)
        i += 1
    return out


def _apply_subject_prefix(path: Path, params: dict[str, Any], labels: list[str]) -> list[str]:
    """Vicon: when SUBJECTS:USES_PREFIXES is 1 but the labels carry no ``Subject:`` prefix,
    prefix the named channels with the single subject's SUBJECTS:LABEL_PREFIXES entry."""
    if any(":" in x for x in labels):
        return labels
    uses = _param(path, params, "SUBJECTS", "USES_PREFIXES", (_TYPE_INT, 1))
    prefixes = _param(path, params, "SUBJECTS", "LABEL_PREFIXES", (_TYPE_CHAR,))
    if uses is None or prefixes is None or int(np.ravel(uses)[0]) != 1:
        return labels
    distinct = list(dict.fromkeys(x.strip() for x in _text_list(prefixes) if x.strip()))
    if len(distinct) != 1:
        if distinct:
            logger.warning(
                "%s: %d subject prefixes but unprefixed labels; subjects left unknown",
                path,
                len(distinct),
            )
        return labels
    prefix = distinct[0] if distinct[0].endswith(":") else distinct[0] + ":"
    return [x if is_unlabeled(x.strip()) else prefix + x.strip() for x in labels]


def _unit_factor(path: Path, params: dict[str, Any]) -> float:
    units = _text_list(_param(path, params, "POINT", "UNITS", (_TYPE_CHAR,)) or [""])
    unit = (units[0] if units else "").strip().lower()
    if unit not in UNIT_TO_MM:
        raise FileFormatError(path, f"unsupported POINT:UNITS {unit!r} (expected mm, cm or m)")
    return UNIT_TO_MM[unit]


def _rate(path: Path, params: dict[str, Any], layout: _c3dbin.Layout) -> float:
    value = _param(path, params, "POINT", "RATE", (_TYPE_FLOAT, _TYPE_INT))
    rate = float(np.ravel(value)[0]) if value is not None and np.size(value) else layout.rate
    if not np.isfinite(rate) or rate <= 0:
        rate = layout.rate
    if not np.isfinite(rate) or rate <= 0:
        raise FileFormatError(path, f"no valid frame rate (POINT:RATE / header: {rate!r})")
    return rate


# --- writing ---------------------------------------------------------------------------------


def write_c3d(
    path: str | os.PathLike[str],
    recording: Recording,
    *,
    residual_scale: float | None = None,
    take: str | os.PathLike[str] | None = None,
) -> None:
    """Write ``recording`` as a float C3D file (Intel, millimetres), its first frame numbered
    ``recording.first_frame``.

    ``take`` names the C3D file the recording was made from (the same frames): the output then
    keeps everything of it that is not its point channels (every group and parameter, the analog
    samples, the header events; ``mocaplabel.io._c3dtake``), and its POINT:UNITS.

    Each point's fourth word follows the standard: ``-1`` missing (coordinates 0), ``0`` for a
    recovered point (residual 0 and camera mask 0), else the residual byte ``1..255`` (camera
    mask 0: we do not know the cameras). Residuals are stored as multiples of |POINT:SCALE|;
    ``residual_scale`` sets it, by default it is found so that residuals already on an 8-bit
    grid (any file we read) are kept exactly, and otherwise it is ``max residual / 255``.
    More than 255 points go to POINT:LABELS2, ... and more than 65,535 frames set
    TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD and POINT:LONG_FRAMES.

    The file appears at ``path`` only when complete (temporary file + ``os.replace``); it is
    written through :class:`C3DWriter`, :data:`WRITE_CHUNK_FRAMES` frames at a time.
    """
    n, t = recording.n_points, recording.n_frames
    if n == 0 or t == 0:
        raise InputError(f"cannot write an empty recording ({t} frames, {n} points) to C3D")
    pos, res = recording.positions, recording.residuals
    if residual_scale is None:
        measured = np.all(np.isfinite(pos), axis=2) & (res > 0)
        scale = _residual_scale(res[measured])
    else:
        scale = float(residual_scale)
    with C3DWriter(
        path,
        recording.labels,
        recording.rate,
        t,
        residual_scale=scale,
        first_frame=recording.first_frame,
        take=take,
    ) as writer:
        for a in range(0, t, WRITE_CHUNK_FRAMES):
            writer.write(pos[a : a + WRITE_CHUNK_FRAMES], res[a : a + WRITE_CHUNK_FRAMES])


#: Frames :func:`write_c3d` hands to :class:`C3DWriter` at a time (bounds its working memory).
WRITE_CHUNK_FRAMES = 4096


class C3DWriter:
    """Write a float C3D file (Intel, millimetres) a block of frames at a time.

    The channels (``labels``), the frame ``rate`` (Hz) and the number of frames ``n_frames`` are
    fixed when it is created, with the number of the first frame ``first_frame`` (the take's, or 1,
    when not given) and the ``take`` whose rest the file keeps (:func:`write_c3d`; it must have
    ``n_frames`` frames); :meth:`write` then appends frames, holding nothing but the block it
    is given, so a file of any length is written in the memory of one block. Point words follow
    :func:`write_c3d`; ``residual_scale`` is |POINT:SCALE| (mm per residual byte, positive; 1.0
    by default). ezc3d lays out the header and the parameter section (for one frame; the frame
    counts are then set in place: header last frame, POINT:FRAMES, ROTATION:DATA_START, and
    TRIAL / POINT:LONG_FRAMES past 65,535 frames); the point block is ours.

    The data goes to a temporary file beside ``path`` (``.NAME.XXXX.tmp.c3d``); :meth:`close`
    checks that ``n_frames`` frames were written and renames it to ``path`` (replacing any file
    there atomically), :meth:`abort` deletes it and leaves ``path`` as it was. Used as a context
    manager it closes on success and aborts on an exception. Errors: :class:`InputError` for
    data or arguments that cannot be written, :class:`FileFormatError` (naming ``path``) when
    the file cannot be written.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        labels: Sequence[str],
        rate: float,
        n_frames: int,
        *,
        residual_scale: float = 1.0,
        first_frame: int | None = None,
        take: str | os.PathLike[str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.labels = tuple(str(x) for x in labels)
        check_labels_writable(self.labels, "C3D")
        n = len(self.labels)
        if not 1 <= n <= _c3dbin.MAX_HEADER_FRAME:
            raise InputError(f"a C3D file holds 1 to 65,535 point channels, got {n}")
        if int(n_frames) != n_frames or n_frames < 1:
            raise InputError(f"cannot write {n_frames!r} frames to C3D (at least 1)")
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        if not np.isfinite(residual_scale) or residual_scale <= 0:
            raise InputError(f"residual_scale must be a positive number, got {residual_scale!r}")
        self.n_frames = int(n_frames)
        self.rate = float(rate)
        self.take = None if take is None else _c3dtake.open_take(Path(take))
        if self.take is not None and self.take.n_frames != self.n_frames:
            raise InputError(
                f"{take} has {self.take.n_frames} frames, the recording written from it "
                f"{self.n_frames}: a file keeps the rest of a take of the same frames only"
            )
        if first_frame is None:
            first_frame = 1 if self.take is None else self.take.first_frame
        if int(first_frame) != first_frame or not 0 <= first_frame <= _MAX_FIRST_FRAME:
            raise InputError(f"first frame must be 0 to {_MAX_FIRST_FRAME}, got {first_frame!r}")
        self.first_frame = int(first_frame)
        units = "mm" if self.take is None else self.take.units
        self._factor = UNIT_TO_MM.get(units, 0.0)
        if not self._factor:
            raise InputError(f"{take}: unsupported POINT:UNITS {units!r}")
        self.frames_written = 0
        self._scale = np.float64(np.float32(residual_scale))
        self._fh: BinaryIO | None = None
        try:
            fd, name = tempfile.mkstemp(
                dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp.c3d"
            )
            os.close(fd)
        except OSError as exc:
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        self.temp_path = Path(name)
        try:
            data_offset = self._write_head()
            self._fh = open(self.temp_path, "r+b")  # noqa: SIM115 - closed by close/abort
            self._fh.truncate(data_offset)
            self._fh.seek(data_offset)
        except OSError as exc:
            self.abort()
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        except BaseException:
            self.abort()
            raise

    @property
    def closed(self) -> bool:
        return self._fh is None

    @property
    def last_frame(self) -> int:
        """The number of the last frame."""
        return self.first_frame + self.n_frames - 1

    def _write_head(self) -> int:
        """Header and parameter section (ezc3d, one frame), with the frame counts set, and the
        rest of the take when there is one; returns the byte offset of the data."""
        n, t = len(self.labels), self.n_frames
        first, last = self.first_frame, self.last_frame
        scale = -float(np.float32(self._scale / self._factor))
        c = _ezc3d().c3d()
        point = c["parameters"]["POINT"]
        point["RATE"]["value"] = [self.rate]
        point["UNITS"]["value"] = ["mm"]
        point["SCALE"]["value"] = [scale]
        point["LABELS"]["value"] = list(self.labels)
        if t > _c3dbin.MAX_HEADER_FRAME:
            point["LONG_FRAMES"] = _ez_param(_TYPE_FLOAT, np.array([float(t)]))
        if last >= _c3dbin.MAX_HEADER_FRAME or self._take_has_trial_range():
            c["parameters"]["TRIAL"] = {
                "__METADATA__": {"DESCRIPTION": "Extended frame range", "IS_LOCKED": False},
                "ACTUAL_START_FIELD": _ez_param(_TYPE_INT, _int16_words(first)),
                "ACTUAL_END_FIELD": _ez_param(_TYPE_INT, _int16_words(last)),
            }
        subjects = [s for s in dict.fromkeys(_subject_names(self.labels)) if s]
        if subjects:
            c["parameters"]["SUBJECTS"] = {
                "__METADATA__": {"DESCRIPTION": "Subjects (Vicon layout)", "IS_LOCKED": False},
                "USED": _ez_param(_TYPE_INT, np.array([len(subjects)])),
                "NAMES": _ez_param(_TYPE_CHAR, subjects),
                "LABEL_PREFIXES": _ez_param(_TYPE_CHAR, [f"{s}:" for s in subjects]),
                "USES_PREFIXES": _ez_param(_TYPE_INT, np.array([1])),
                "IS_STATIC": _ez_param(_TYPE_INT, np.array([0])),
            }
        c["data"]["points"] = np.zeros((4, n, 1))
        c["data"]["meta_points"] = {
            "residuals": np.full((1, n, 1), -1.0),
            "camera_masks": np.zeros((7, n, 1), dtype=bool),
        }
        try:
            c.write(str(self.temp_path))
        except Exception as exc:
            raise FileFormatError(self.path, f"cannot write C3D ({exc})") from exc
        layout = _c3dbin.inspect(self.temp_path)
        if (
            layout.n_points != n
            or layout.processor != _c3dbin.INTEL
            or layout.first_frame != 1
            or layout.analog_words
        ):
            raise FileFormatError(self.path, "ezc3d wrote an unexpected layout")  # pragma: no cover
        frames16 = min(t, _c3dbin.MAX_HEADER_FRAME)
        if self.take is not None:
            return self._splice_take(layout, scale, frames16)
        data_blocks = -(-t * layout.frame_bytes // _c3dbin.BLOCK)
        with open(self.temp_path, "r+b") as fh:
            # header words: 4-5 first and last frame (1-based words at bytes 6 and 8), 7-8
            # POINT:SCALE (which ezc3d leaves at -1; readers such as py-c3d reject the mismatch)
            fh.seek(6)
            fh.write(struct.pack("<HH", *self._header_range()))
            fh.seek(12)
            fh.write(struct.pack("<f", scale))
            _patch_int16(fh, layout, ("POINT", "FRAMES"), frames16)
            _patch_int16(
                fh,
                layout,
                ("ROTATION", "DATA_START"),
                min(layout.data_start + data_blocks, _c3dbin.MAX_HEADER_FRAME),
            )
        return layout.data_offset

    def _header_range(self) -> tuple[int, int]:
        """The header's 16-bit first and last frame (the TRIAL fields hold longer ranges)."""
        top = _c3dbin.MAX_HEADER_FRAME
        return min(self.first_frame, top), min(self.last_frame, top)

    def _take_has_trial_range(self) -> bool:
        return self.take is not None and (
            self.take.layout.ints("TRIAL", "ACTUAL_START_FIELD") is not None
        )

    def _splice_take(self, own: _c3dbin.Layout, scale: float, frames16: int) -> int:
        """Rewrite the head as the take's records around ezc3d's point records
        (:mod:`mocaplabel.io._c3dtake`); returns the byte offset of the data."""
        assert self.take is not None
        take = self.take
        frame_bytes = 4 * (4 * len(self.labels) + take.analog_words)
        data_blocks = -(-self.n_frames * frame_bytes // _c3dbin.BLOCK)

        def section(data_start: int) -> bytes:
            values = {
                ("POINT", "FRAMES"): struct.pack("<H", frames16),
                ("POINT", "SCALE"): struct.pack("<f", scale),
                ("POINT", "DATA_START"): struct.pack("<H", data_start),
            }
            rotation = own.parameters.get(("ROTATION", "DATA_START"))
            if rotation is not None and len(rotation.data) == 2:
                end = min(data_start + data_blocks, _c3dbin.MAX_HEADER_FRAME)
                values["ROTATION", "DATA_START"] = struct.pack("<H", end)
            return _c3dtake.encode_section(_c3dtake.merged_records(own, take, values))

        size = len(section(2))  # the values do not change the size; the data start does not
        data_start = 2 + size // _c3dbin.BLOCK
        first, last = self._header_range()
        header = _c3dtake.header_block(
            take,
            n_points=len(self.labels),
            scale=scale,
            data_start=data_start,
            rate=self.rate,
            first=first,
            last=last,
        )
        with open(self.temp_path, "r+b") as fh:
            fh.write(header + section(data_start))
            fh.truncate()
        return (data_start - 1) * _c3dbin.BLOCK

    def write(self, positions: npt.ArrayLike, residuals: npt.ArrayLike) -> None:
        """Append frames: ``positions`` ``(K, N, 3)`` mm (NaN missing) and ``residuals``
        ``(K, N)`` (``> 0`` measured, ``0`` recovered, ``-1`` missing). Nothing is appended when
        they are of the wrong shape, hold infinities, or would exceed ``n_frames``."""
        if self._fh is None:
            raise InputError(f"{self.path}: the C3D writer is closed")
        pos = np.asarray(positions, dtype=np.float64)
        res = np.asarray(residuals, dtype=np.float64)
        n = len(self.labels)
        if pos.ndim != 3 or pos.shape[1:] != (n, 3):
            raise InputError(f"positions must have shape (K, {n}, 3), got {pos.shape}")
        if res.shape != pos.shape[:2]:
            raise InputError(f"residuals must have shape {pos.shape[:2]}, got {res.shape}")
        k = pos.shape[0]
        if self.frames_written + k > self.n_frames:
            raise InputError(
                f"{self.path}: {self.frames_written + k} frames would exceed the "
                f"{self.n_frames} declared"
            )
        finite = np.isfinite(pos)
        if (~finite & ~np.isnan(pos)).any():
            raise InputError("positions contain infinities")
        missing = ~finite.all(axis=2) | ~(res >= 0)
        measured = ~missing & (res > 0)
        # The standard's fourth word, as a float: camera mask (0) << 8 | residual byte; -1 missing.
        residual_byte = np.clip(np.rint(np.where(measured, res, 0.0) / self._scale), 1, 255)
        points = np.empty((k, n, 4), dtype="<f4")
        points[:, :, :3] = np.where(missing[:, :, None], 0.0, pos / self._factor)
        points[:, :, 3] = np.where(missing, -1.0, np.where(measured, residual_byte, 0.0))
        block = points.reshape(k, 4 * n)
        if self.take is not None and self.take.analog_words:
            analog = self.take.analog(self.frames_written, k).astype("<f4")
            block = np.concatenate([block, analog], axis=1)
        try:
            self._fh.write(block.tobytes())
        except OSError as exc:
            self.abort()
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        self.frames_written += k

    def close(self) -> None:
        """Finish the file and rename it to :attr:`path`. :class:`InputError` (and the file
        discarded) when fewer than ``n_frames`` frames were written. Idempotent."""
        fh, self._fh = self._fh, None
        if fh is None:
            return
        try:
            if self.frames_written != self.n_frames:
                raise InputError(
                    f"{self.path}: {self.frames_written} frames written of the {self.n_frames} "
                    "declared; file discarded"
                )
            end = fh.tell()
            fh.write(bytes(-end % _c3dbin.BLOCK))  # the last block, zero-padded
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            layout = _c3dbin.inspect(self.temp_path)
            if layout.n_frames() != self.n_frames:  # pragma: no cover - our own layout
                raise FileFormatError(self.path, "the written frame count does not read back")
            os.chmod(self.temp_path, FILE_MODE)
            os.replace(self.temp_path, self.path)
        except OSError as exc:
            fh.close()
            self.temp_path.unlink(missing_ok=True)
            raise FileFormatError(self.path, f"cannot write file: {exc.strerror or exc}") from exc
        except BaseException:
            fh.close()
            self.temp_path.unlink(missing_ok=True)
            raise
        logger.debug("%s: wrote %d frames x %d points", self.path, self.n_frames, len(self.labels))

    def abort(self) -> None:
        """Discard what was written; the file at :attr:`path` (if any) is left as it was."""
        fh, self._fh = self._fh, None
        if fh is not None:
            fh.close()
        self.temp_path.unlink(missing_ok=True)

    def __enter__(self) -> C3DWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _subject_names(labels: Sequence[str]) -> list[str]:
    return [split_label(x)[0] for x in labels if not is_unlabeled(x)]


def _patch_int16(fh: BinaryIO, layout: _c3dbin.Layout, key: tuple[str, str], value: int) -> None:
    """Set the first value of an integer parameter in place (as ezc3d stores frame counts:
    unsigned 16-bit). Absent parameters are left alone."""
    param = layout.parameters.get(key)
    if param is None or param.type != _c3dbin.INT or param.offset < 0 or len(param.data) < 2:
        return
    fh.seek(param.offset)
    fh.write(struct.pack("<H", value))


def _ez_param(ptype: int, value: Any) -> dict[str, Any]:
    return {"type": ptype, "description": "", "is_locked": False, "value": value}


def _int16_words(frame: int) -> npt.NDArray[np.int64]:
    """A 32-bit frame number as two signed 16-bit words, low word first (TRIAL convention)."""
    lo, hi = frame & 0xFFFF, frame >> 16
    return np.array([(lo + 0x8000) % 0x10000 - 0x8000, hi])


def _residual_scale(measured: npt.NDArray[np.float64]) -> float:
    """|POINT:SCALE| for the residual bytes: a grid step on which every measured residual lies
    (as in files we read), else ``max / 255``; 1.0 when nothing is measured."""
    values = np.unique(measured)
    if values.size == 0:
        return 1.0
    top = float(values[-1])
    if values.size <= 255:
        smallest = float(values[0])
        for j in range(1, 256):
            step = np.float64(np.float32(smallest / j))
            k = np.rint(values / step)
            if k[-1] > 255:
                break
            if np.array_equal(np.float32(k * step), np.float32(values)):
                return float(step)
    logger.info("residuals are not on an 8-bit grid; stored to 1/255 of their maximum")
    return top / 255.0
