"""Read and write TRC files (the OpenSim / Motion Analysis tab-separated marker format).

Layout: five header lines (``PathFileType``; the names of the header values; the values, among
them ``DataRate``, ``NumFrames``, ``NumMarkers`` and ``Units``; ``Frame#  Time  name1 . . name2``;
``X1 Y1 Z1 ...``), often a blank line, then one row per frame: frame number, time and three
coordinates per marker. An empty cell is a missing coordinate.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mocaplabel.errors import FileFormatError, InputError
from mocaplabel.io._common import atomic_target, check_labels_writable, clean_labels
from mocaplabel.io.recording import Recording

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_HEADER_LINES = 5


def read_trc(path: str | os.PathLike[str]) -> Recording:
    """Read a TRC file: positions in millimetres (``Units`` m and cm are converted), NaN for
    empty cells, rate from ``DataRate``. Every data row must have the same columns as the header
    promises and there must be ``NumFrames`` of them; otherwise :class:`FileFormatError`."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise FileFormatError(p, f"cannot read file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FileFormatError(p, "not a TRC file (not UTF-8 text)") from exc
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    parts = text.split("\n", _HEADER_LINES)
    if not parts[0].startswith("PathFileType"):
        raise FileFormatError(p, "not a TRC file (first line does not start with PathFileType)")
    if len(parts) < _HEADER_LINES:
        raise FileFormatError(p, f"truncated: the TRC header has {len(parts)} of 5 lines")
    keys = [k.strip() for k in parts[1].split("\t")]
    values = [v.strip() for v in parts[2].split("\t")]
    header = dict(zip(keys, values, strict=False))
    for key in ("DataRate", "NumFrames", "NumMarkers", "Units"):
        if not header.get(key):
            raise FileFormatError(p, f"TRC header has no {key} value")
    try:
        rate = float(header["DataRate"])
        n_frames = int(header["NumFrames"])
        n = int(header["NumMarkers"])
    except ValueError as exc:
        raise FileFormatError(p, f"TRC header value is not a number ({exc})") from exc
    if not np.isfinite(rate) or rate <= 0 or n_frames < 0 or n < 0:
        raise FileFormatError(
            p, f"TRC header values out of range (DataRate {rate}, NumFrames {n_frames}, "
            f"NumMarkers {n})"
        )  # fmt: skip
    unit = header["Units"].lower()
    if unit not in UNIT_TO_MM:
        raise FileFormatError(p, f"unsupported TRC Units {header['Units']!r} (mm, cm or m)")

    names_line = parts[3].split("\t")
    if [x.strip() for x in names_line[:2]] != ["Frame#", "Time"]:
        raise FileFormatError(p, "TRC line 4 must start with Frame# and Time")
    names = [x.strip() for x in names_line[2 : 2 + 3 * n : 3]]
    extra = [x for x in names_line[2 + 3 * n :] if x.strip()]
    if len(names) != n or extra or (n and not all(names)):
        found = len([x for x in names_line[2:] if x.strip()])
        raise FileFormatError(p, f"NumMarkers is {n} but line 4 names {found} markers")

    body = parts[5] if len(parts) > _HEADER_LINES else ""
    skipped = len(body) - len(body.lstrip("\n"))
    first_line = _HEADER_LINES + 1 + skipped
    table = _parse_rows(p, body.strip("\n"), 2 + 3 * n, first_line)
    if table.shape[0] != n_frames:
        raise FileFormatError(
            p, f"NumFrames is {n_frames} but the file has {table.shape[0]} data rows"
        )
    positions = table[:, 2:].reshape(n_frames, n, 3) * UNIT_TO_MM[unit]
    positions[np.isnan(positions).any(axis=2)] = np.nan
    first = table[0, 0] if n_frames else 1.0
    first_frame = int(first) if np.isfinite(first) and first >= 0 and first == int(first) else 1
    return Recording(
        labels=clean_labels(names, p),
        positions=positions,
        rate=rate,
        source=str(p),
        first_frame=first_frame,
    )


def _parse_rows(path: Path, body: str, width: int, first_line: int) -> npt.NDArray[np.float64]:
    """The data rows as a ``(rows, width)`` float array (NaN for empty cells), vectorised.

    A row may carry one extra empty trailing field (a trailing tab); any other column count is
    an error naming the line.
    """
    if not body:
        return np.zeros((0, width))
    text = body + "\n"
    raw = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    newlines = np.flatnonzero(raw == 10)
    tabs = np.cumsum(raw == 9)[newlines]
    fields = np.diff(tabs, prepend=0) + 1
    trailing_tab = raw[newlines - 1] == 9
    good = (fields == width) | ((fields == width + 1) & trailing_tab)
    if not good.all():
        bad = int(np.flatnonzero(~good)[0])
        raise FileFormatError(
            path,
            f"line {first_line + bad}: {int(fields[bad])} columns, expected {width} "
            f"(2 + 3 x NumMarkers)",
        )
    tokens = np.array(text.replace("\n", "\t").split("\t"))
    starts = np.concatenate(([0], np.cumsum(fields)[:-1]))
    cells = np.char.strip(tokens[starts[:, None] + np.arange(width)[None, :]])
    cells[cells == ""] = "nan"
    try:
        return cells.astype(np.float64)
    except ValueError as exc:
        raise FileFormatError(path, f"data is not numeric ({exc})") from exc


def write_trc(path: str | os.PathLike[str], recording: Recording) -> None:
    """Write ``recording`` as a TRC file in millimetres; missing points are empty cells.

    Coordinates are written with 9 significant digits of their float32 value, so a read gives
    them back exactly to float32. TRC has no residuals: a read gives 1 for present points.
    Frames are numbered from ``recording.first_frame`` (Frame#, OrigDataStartFrame).
    The file appears at ``path`` only when complete (temporary file + ``os.replace``).
    """
    p = Path(path)
    check_labels_writable(recording.labels, "TRC")
    t, n = recording.n_frames, recording.n_points
    pos = recording.positions
    if np.isinf(pos).any():
        raise InputError("positions contain infinities")
    rate = repr(float(recording.rate))
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{p.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
        "OrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{t}\t{n}\tmm\t{rate}\t{recording.first_frame}\t{t}",
        "\t".join(["Frame#", "Time", *(f"{x}\t\t" for x in recording.labels)]),
        "\t".join(["", "", *(f"X{i}\tY{i}\tZ{i}" for i in range(1, n + 1))]),
        "",
    ]
    missing = np.isnan(pos).any(axis=2)
    values = np.char.mod("%.9g", pos.astype(np.float32).reshape(t, 3 * n))
    values[np.repeat(missing, 3, axis=1)] = ""
    frames = np.char.mod("%d", recording.first_frame + np.arange(t))[:, None]
    times = np.char.mod("%.9g", np.arange(t) / recording.rate)[:, None]
    cells = np.concatenate([frames, times, values], axis=1).astype(object)
    cells[:, :-1] += "\t"
    cells[:, -1] += "\n"
    text = "\n".join(lines) + "\n" + "".join(cells.ravel().tolist())
    with atomic_target(p, ".tmp.trc") as tmp:
        tmp.write_text(text, encoding="ascii", newline="\n")
