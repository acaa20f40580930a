"""Peak memory of recording a long take to C3D (``mocaplabel record -o FILE.c3d``).

A synthetic take is fed, frame by frame, to the C3D builder of ``mocaplabel record``
(:class:`mocaplabel.client.labeled_c3d.LabeledC3DBuilder`, what the recorder does with each
labeled frame it receives), which then writes the C3D. The take: ``subjects`` people of 41
markers at 120 Hz (a little motion, 3 % of samples occluded, 5 % recovered) and ghost points
that churn: every frame each ghost ends with probability 0.3 and new ones start (Poisson, mean
1), each with a new track id, as the tracker gives them (about 3 alive at once, one new id per
frame). The measurement runs in a fresh child process (``--child``, prints JSON); its peak
resident memory is ``ru_maxrss``, the memory after the imports is reported beside it.

What is not here: the WebSocket receive path and the stream spool (a subscription's queue is
bounded, the spool is a file written as frames come; neither keeps frames in memory), and
decoding msgpack messages (about 1 ms a frame: it would make a 10-minute take take minutes).

From the repository root: ``python -m bench record`` or
``python bench/bench_record.py [--take 5:10 ...] [--max-unlabeled 64]`` (subjects:minutes).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Default takes: (subjects, minutes).
TAKES = ((1, 1.0), (5, 10.0))
RATE = 120.0
MARKERS = 41
BLOCK = 1024
CHILD_TIMEOUT_S = 1800


def _rss_mb() -> float:
    """Resident memory now (Linux /proc), MB."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 1e6


def measure(subjects: int, minutes: float, max_unlabeled: int) -> dict[str, Any]:
    """Feed the take to a LabeledC3DBuilder in a temporary folder, write the C3D."""
    from mocaplabel.client.labeled_c3d import LabeledC3DBuilder
    from mocaplabel.protocol.messages import FLAG_MEASURED, FLAG_OCCLUDED, FLAG_RECOVERED

    rss_start = _rss_mb()
    rng = np.random.default_rng(0)
    n_frames = round(minutes * 60 * RATE)
    m = subjects * MARKERS
    labels = tuple(f"S{s}:M{i}" for s in range(subjects) for i in range(MARKERS))
    base = rng.uniform(-2000, 2000, (m, 3)).astype(np.float32)
    ghosts = np.zeros((0, 3), dtype=np.float32)
    ghost_ids = np.zeros(0, dtype=np.int32)
    next_id = 0
    ids_seen = 0
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "take.c3d"
        t0 = time.perf_counter()
        builder = LabeledC3DBuilder(path, RATE, max_unlabeled=max_unlabeled)
        for a in range(0, n_frames, BLOCK):
            k = min(BLOCK, n_frames - a)
            phase = (a + np.arange(k, dtype=np.float32))[:, None, None] / RATE
            pos = base + 100 * np.sin(phase + base / 500).astype(np.float32)
            u = rng.random((k, m))
            flags = np.where(u < 0.03, FLAG_OCCLUDED, FLAG_MEASURED).astype(np.uint8)
            flags[(u >= 0.03) & (u < 0.08)] = FLAG_RECOVERED
            pos[flags == FLAG_OCCLUDED] = np.nan
            for j in range(k):
                alive = rng.random(ghost_ids.size) >= 0.3
                born = int(rng.poisson(1.0))
                ghosts = np.concatenate(
                    [ghosts[alive] + 2, rng.uniform(-2500, 2500, (born, 3)).astype(np.float32)]
                )
                ghost_ids = np.concatenate(
                    [ghost_ids[alive], np.arange(next_id, next_id + born, dtype=np.int32)]
                )
                next_id += born
                ids_seen += born
                builder.add_arrays(labels, pos[j], flags[j], ghosts, ghost_ids)
        t1 = time.perf_counter()
        summary = builder.finish()
        t2 = time.perf_counter()
        size_mb = path.stat().st_size / 1e6
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3  # KiB on Linux
    return {
        "subjects": subjects,
        "minutes": minutes,
        "frames": n_frames,
        "markers": m,
        "track_ids": ids_seen,
        "channels": summary.unlabeled_channels,
        "max_unlabeled": max_unlabeled,
        "dropped": summary.unlabeled_dropped,
        "file_mb": size_mb,
        "rss_start_mb": rss_start,
        "peak_mb": peak_mb,
        "feed_s": t1 - t0,
        "write_s": t2 - t1,
    }


def run_child(subjects: int, minutes: float, max_unlabeled: int) -> dict[str, Any]:
    """:func:`measure` in a fresh interpreter (so its peak memory is the take's alone)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--take",
           f"{subjects}:{minutes:g}", "--max-unlabeled", str(max_unlabeled)]  # fmt: skip
    proc = subprocess.run(
        cmd, stdout=subprocess.PIPE, text=True, timeout=CHILD_TIMEOUT_S, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed (exit {proc.returncode}): {' '.join(cmd)}")
    data: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return data


def report(rows: Sequence[dict[str, Any]]) -> str:
    header = ("subjects", "minutes", "frames", "markers", "track ids", "*N channels",
              "dropped", "file MB", "RSS start MB", "peak RSS MB", "feed s", "write s")  # fmt: skip
    body = [
        (
            str(r["subjects"]),
            f"{r['minutes']:g}",
            str(r["frames"]),
            str(r["markers"]),
            str(r["track_ids"]),
            f"{r['channels']} of {r['max_unlabeled']}",
            str(r["dropped"]),
            f"{r['file_mb']:.0f}",
            f"{r['rss_start_mb']:.0f}",
            f"{r['peak_mb']:.0f}",
            f"{r['feed_s']:.1f}",
            f"{r['write_s']:.1f}",
        )
        for r in rows
    ]
    widths = [max(len(x[i]) for x in (header, *body)) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(x, widths, strict=True)) for x in (header, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append("peak RSS: ru_maxrss of a fresh process that fed the take and wrote the C3D")
    return "\n".join(lines)


def _take(text: str) -> tuple[int, float]:
    subjects, _, minutes = text.partition(":")
    try:
        s, m = int(subjects), float(minutes)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a take is SUBJECTS:MINUTES, got {text!r}") from None
    if s < 1 or not m > 0:
        raise argparse.ArgumentTypeError(f"need subjects >= 1 and minutes > 0, got {text!r}")
    return s, m


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="bench_record", description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=_take, action="append", metavar="SUBJECTS:MINUTES")
    ap.add_argument("--max-unlabeled", type=int, default=64)
    ap.add_argument("--child", action="store_true", help="measure here, print JSON (internal)")
    return ap.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> str:
    """Each take measured in its own child process; the table (``argv``: options, or none)."""
    args = _parse(argv or [])
    takes = args.take or TAKES
    return report([run_child(s, m, args.max_unlabeled) for s, m in takes])


if __name__ == "__main__":
    _args = _parse(sys.argv[1:])
    if _args.child:
        (_s, _m), *_ = _args.take or TAKES
        print(json.dumps(measure(_s, _m, _args.max_unlabeled)))
    else:
        print(main(sys.argv[1:]))
