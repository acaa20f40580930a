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
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io import _c3dbin
from mocaplabel.io._common import atomic_target, check_labels_writable, clean_labels, logger
from mocaplabel.io.recording import Recording, is_unlabeled

#: Millimetres per unit of POINT:UNITS. Empty units mean mm (Clouthier files leave it empty).
UNIT_TO_MM = {"": 1.0, "mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "millimetre": 1.0,
              "millimetres": 1.0, "cm": 10.0, "m": 1000.0, "meter": 1000.0, "meters": 1000.0,
              "metre": 1000.0, "metres": 1000.0}  # fmt: skip

_TYPE_CHAR, _TYPE_INT, _TYPE_FLOAT = -1, 2, 4


def _ezc3d() -> Any:
    import ezc3d

    return ezc3d


# --- reading ---------------------------------------------------------------------------------


def read_c3d(path: str | os.PathLike[str]) -> Recording:
    """Read the 3D points of a C3D file.

    Positions are millimetres (POINT:UNITS honoured), shape ``(T, N, 3)``, NaN where the point
    is invalid (negative residual word) or all zero. Residuals follow the C3D convention:
    ``> 0`` measured (residual byte x |POINT:SCALE|, in mm), ``0`` interpolated or recovered,
    ``-1`` missing. Labels past 255 points (POINT:LABELS2, LABELS3, ...) are merged; Vicon
    subject prefixes from SUBJECTS:LABEL_PREFIXES are applied when the labels lack them;
    empty labels become ``*N`` and duplicates get ``_2``, ``_3``, ... (logged).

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
    path: str | os.PathLike[str], recording: Recording, *, residual_scale: float | None = None
) -> None:
    """Write ``recording`` as a float C3D file (Intel, millimetres).

    Each point's fourth word follows the standard: ``-1`` missing (coordinates 0), ``0`` for a
    recovered point (residual 0 and camera mask 0), else the residual byte ``1..255`` (camera
    mask 0: we do not know the cameras). Residuals are stored as multiples of |POINT:SCALE|;
    ``residual_scale`` sets it, by default it is found so that residuals already on an 8-bit
    grid (any file we read) are kept exactly, and otherwise it is ``max residual / 255``.
    More than 255 points go to POINT:LABELS2, ... and more than 65,535 frames set
    TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD and POINT:LONG_FRAMES.

    The file appears at ``path`` only when complete (temporary file + ``os.replace``).
    """
    p = Path(path)
    check_labels_writable(recording.labels, "C3D")
    n, t = recording.n_points, recording.n_frames
    if n == 0 or t == 0:
        raise InputError(f"cannot write an empty recording ({t} frames, {n} points) to C3D")
    pos = recording.positions
    res = recording.residuals
    finite = np.isfinite(pos)
    if (~finite & ~np.isnan(pos)).any():
        raise InputError("positions contain infinities")
    missing = ~finite.all(axis=2) | ~(res >= 0)
    measured = ~missing & (res > 0)
    scale = _residual_scale(res[measured]) if residual_scale is None else float(residual_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"residual_scale must be a positive number, got {residual_scale!r}")
    scale32 = np.float64(np.float32(scale))

    # The standard's fourth word, as a float: camera mask (0) << 8 | residual byte; -1 missing.
    residual_byte = np.clip(np.rint(np.where(measured, res, 0.0) / scale32), 1, 255)
    word = np.where(missing, -1.0, np.where(measured, residual_byte, 0.0))
    block = np.empty((t, n, 4), dtype=np.float32)
    block[:, :, :3] = np.where(missing[:, :, None], 0.0, pos)
    block[:, :, 3] = word

    c = _ezc3d().c3d()
    point = c["parameters"]["POINT"]
    point["RATE"]["value"] = [float(recording.rate)]
    point["UNITS"]["value"] = ["mm"]
    point["SCALE"]["value"] = [-float(np.float32(scale))]
    point["LABELS"]["value"] = list(recording.labels)
    if t > _c3dbin.MAX_HEADER_FRAME:
        point["LONG_FRAMES"] = _ez_param(_TYPE_FLOAT, np.array([float(t)]))
        c["parameters"]["TRIAL"] = {
            "__METADATA__": {"DESCRIPTION": "Extended frame range", "IS_LOCKED": False},
            "ACTUAL_START_FIELD": _ez_param(_TYPE_INT, _int16_words(1)),
            "ACTUAL_END_FIELD": _ez_param(_TYPE_INT, _int16_words(t)),
        }
    subjects = [s for s in dict.fromkeys(recording.subject_names()) if s]
    if subjects:
        c["parameters"]["SUBJECTS"] = {
            "__METADATA__": {"DESCRIPTION": "Subjects (Vicon layout)", "IS_LOCKED": False},
            "USED": _ez_param(_TYPE_INT, np.array([len(subjects)])),
            "NAMES": _ez_param(_TYPE_CHAR, subjects),
            "LABEL_PREFIXES": _ez_param(_TYPE_CHAR, [f"{s}:" for s in subjects]),
            "USES_PREFIXES": _ez_param(_TYPE_INT, np.array([1])),
            "IS_STATIC": _ez_param(_TYPE_INT, np.array([0])),
        }
    # ezc3d lays out header and parameters; the point block is then overwritten with ours.
    points = np.ones((4, n, t))
    points[:3] = np.transpose(block[:, :, :3], (2, 1, 0))
    c["data"]["points"] = points
    c["data"]["meta_points"] = {
        "residuals": np.where(missing.T, -1.0, 0.0)[None],
        "camera_masks": np.zeros((7, n, t), dtype=bool),
    }
    with atomic_target(p, ".tmp.c3d") as tmp:
        try:
            c.write(str(tmp))
        except Exception as exc:
            raise FileFormatError(p, f"cannot write C3D ({exc})") from exc
        layout = _c3dbin.inspect(tmp)
        if layout.n_points != n or layout.n_frames() != t or layout.scale >= 0:
            raise FileFormatError(p, "ezc3d wrote an unexpected layout")  # pragma: no cover
        _write_point_block(tmp, layout, block, scale=-float(np.float32(scale)))
    logger.debug("%s: wrote %d frames x %d points", p, t, n)


def _ez_param(ptype: int, value: Any) -> dict[str, Any]:
    return {"type": ptype, "description": "", "is_locked": False, "value": value}


def _int16_words(frame: int) -> npt.NDArray[np.int64]:
    """A 32-bit frame number as two signed 16-bit words, low word first (TRIAL convention)."""
    lo, hi = frame & 0xFFFF, frame >> 16
    return np.array([(lo + 0x8000) % 0x10000 - 0x8000, hi])


def _write_point_block(
    path: Path, layout: _c3dbin.Layout, block: npt.NDArray[np.float32], scale: float
) -> None:
    """Overwrite the point block with ours, and the header's copy of POINT:SCALE (words 7-8),
    which ezc3d leaves at -1 (readers such as py-c3d reject the mismatch)."""
    t, n, _ = block.shape
    header = np.memmap(path, dtype="<f4", mode="r+", offset=12, shape=(1,))
    header[0] = scale
    header.flush()
    del header
    data = np.memmap(
        path, dtype="<f4", mode="r+", offset=layout.data_offset, shape=(t, layout.frame_words)
    )
    data[:, : 4 * n] = block.reshape(t, 4 * n)
    data.flush()
    del data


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
