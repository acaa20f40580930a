"""Measure the two Python C3D libraries, ezc3d and c3d (py-c3d), on the shared recordings.

For every C3D file in ../shared/data/mocap: best-of-3 wall time to read all points, and whether
the library gives the manifest's frame count, rate, number of points and labels. Two files
written here cover what the shared set lacks: 300 points (labels past 255 live in
POINT:LABELS2) and 70,000 frames (past the header's 16-bit frame count). A last column times
``mocaplabel.io.read_c3d`` for comparison. Run: ``python bench/c3d_libraries.py``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"


def best_of(n: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def read_ezc3d(path: Path) -> dict[str, Any]:
    import ezc3d

    c = ezc3d.c3d(str(path))
    point = c["parameters"]["POINT"]
    pts = c["data"]["points"]
    return {
        "frames": pts.shape[2],
        "rate": float(point["RATE"]["value"][0]),
        "points": pts.shape[1],
        "labels": [x.strip() for x in point["LABELS"]["value"]],
    }


def read_pyc3d(path: Path) -> dict[str, Any]:
    import c3d

    with warnings.catch_warnings(), open(path, "rb") as handle:
        warnings.simplefilter("ignore")
        reader = c3d.Reader(handle)
        frames = np.array([points for _, points, _ in reader.read_frames()])
        return {
            "frames": frames.shape[0],
            "rate": float(reader.point_rate),
            "points": frames.shape[1],
            "labels": [x.strip() for x in reader.point_labels],
        }


def read_ours(path: Path) -> dict[str, Any]:
    from mocaplabel.io import read_c3d

    rec = read_c3d(path)
    return {"frames": rec.n_frames, "rate": rec.rate, "points": rec.n_points, "labels": None}


def check(got: dict[str, Any] | Exception, want: dict[str, Any]) -> str:
    if isinstance(got, Exception):
        return f"error: {type(got).__name__}"
    problems = [key for key in ("frames", "rate", "points") if float(got[key]) != float(want[key])]
    labels, expected = got["labels"], want.get("labels")
    if labels is not None and expected is not None and labels != expected:
        problems.append(f"labels ({len(got['labels'])} of {len(want['labels'])})")
    return "ok" if not problems else "WRONG " + ", ".join(problems)


def measure(
    name: str, path: Path, want: dict[str, Any], readers: dict[str, Callable[[Path], Any]]
) -> list[str]:
    row = [name]
    for reader in readers.values():
        try:
            seconds, got = best_of(3, lambda r=reader: r(path))  # type: ignore[misc]
        except Exception as exc:  # a library failing is a result, not a crash of the bench
            seconds, got = float("nan"), exc
        row += [f"{seconds * 1000:.1f}", check(got, want)]
    return row


def synthetic_files(folder: Path) -> list[tuple[str, Path, dict[str, Any]]]:
    from mocaplabel.io import Recording, write_c3d

    rng = np.random.default_rng(0)
    out = []
    for name, n_points, n_frames in (("written_300_points", 300, 100),
                                     ("written_70000_frames", 3, 70_000)):  # fmt: skip
        labels = tuple(f"S:M{i}" for i in range(n_points))
        pos = rng.normal(0, 500, (n_frames, n_points, 3))
        path = folder / f"{name}.c3d"
        write_c3d(path, Recording(labels, pos, 120.0))
        out.append((name, path, {"frames": n_frames, "rate": 120.0, "points": n_points,
                                 "labels": list(labels)}))  # fmt: skip
    return out


def main() -> int:
    if not (SHARED / "manifest.json").is_file():
        print(f"skipped: shared recordings not found at {SHARED}")
        return 0
    manifest = json.loads((SHARED / "manifest.json").read_text())
    readers: dict[str, Callable[[Path], Any]] = {"ezc3d": read_ezc3d}
    try:
        import c3d  # noqa: F401

        readers["c3d"] = read_pyc3d
    except ImportError:
        print("c3d (py-c3d) is not importable: measuring ezc3d only")
    readers["mocaplabel.io"] = read_ours

    header = ["file"]
    for lib in readers:
        header += [f"{lib} ms", f"{lib} check"]
    rows = []
    for name in sorted(x for x in manifest if x.endswith(".c3d")):
        entry = manifest[name]
        want = {"frames": entry["frames"], "rate": entry["rate"], "points": entry["n_points"],
                "labels": entry.get("all_point_labels")}  # fmt: skip
        rows.append(measure(name, SHARED / name, want, readers))
    with tempfile.TemporaryDirectory() as tmp:
        for name, path, want in synthetic_files(Path(tmp)):
            rows.append(measure(name, path, want, readers))

    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, ["-" * w for w in widths], *rows]:
        print(" | ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)))
    totals = ["total (shared files)"]
    for i in range(1, len(header), 2):
        vals = [float(r[i]) for r in rows[:-2]]
        totals += [f"{sum(vals):.1f}", ""]
    print(" | ".join(cell.ljust(w) for cell, w in zip(totals, widths, strict=True)))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    sys.exit(main())
