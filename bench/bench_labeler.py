"""Per-frame time of the labeler (``online-v2``) on real-recording scenes, beside ``online``
(the first version) and the closest-point baseline in the same run.

Issue 24's speed protocol: real CMU/HDM05 performers of 41 markers (``cmu-hdm05`` scenes of 1, 5
and 10 people at 120 Hz, the preset's degradation: 0.5 mm noise, 3 % occlusion, one ghost per
frame), each labeler started from the scene's labeled first frame, every ``label()`` call timed
with :func:`time.perf_counter` on one thread (a child process whose BLAS/OpenMP pools are
limited to one thread before numpy loads, as in ``bench_online``). Every call counts for
``online-v2`` and the baseline, the fits of its subject models and its identification searches
included; ``online-v2 bg`` runs those two in a process of its own, as the realtime server does
(:class:`mocaplabel.server.identifier.ProcessIdentifier`, on the other core), with the frames
paced at the capture rate; ``online`` is timed
after its bootstrap (closest-point tracking of its first frames, then training), as in
``bench_online``. The compiled kernels of ``online-v2`` are loaded (or compiled) once before any
labeler is timed (:func:`mocaplabel.core.labeler.warmup.warm_up`, outside the measured frames,
as a realtime worker would at its start). Reported: median, p99 and max per call, the median
over the baseline's, and the accuracy over all frames.

From the repository root: ``python -m bench.bench_labeler [--subjects 1 5 10] [--frames 1200]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.bench_online import THREAD_VARS, _one_thread, _table

SUBJECTS = (1, 5, 10)
N_FRAMES = 1200
RATE = 120.0
#: ``online-v2 bg``: identification searches and model fits in a process of their own (as the
#: realtime server runs them), the frames paced at the capture rate so that results come back
#: after as many frames as they would live
LABELERS = ("online-v2", "online-v2 bg", "online", "closest-point")
BACKGROUND = " bg"
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"
CHILD_TIMEOUT_S = 1800
#: issue 24's targets for 10 people (ms): median, p99, max; and 1 person's p99
TARGET_10 = (2.0, 4.0, 10.0)
TARGET_1_P99 = 0.5


def _time_run(scene: Any, name: str) -> dict[str, Any]:
    """One run of labeler ``name`` from the scene's first frame: times (ms) and accuracy."""
    import numpy as np

    from mocaplabel.core.registry import make_labeler
    from mocaplabel.eval.metrics import labeler_body_scale, score
    from mocaplabel.server.identifier import ProcessIdentifier

    paced = name.endswith(BACKGROUND)
    labeler = make_labeler(name.removesuffix(BACKGROUND))
    identifier = ProcessIdentifier.start() if paced else None
    if identifier is not None:
        labeler.use_identifier(identifier)  # type: ignore[attr-defined]
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    clock = time.perf_counter
    results, times, tracking = [], [], []
    try:
        begin = clock()
        for t in range(1, scene.n_frames):
            if paced:  # the frame arrives at its capture time
                wait = begin + (t - 1) / scene.rate - clock()
                if wait > 0:
                    time.sleep(wait)
            points = scene.frame(t).copy()
            tracking.append(bool(getattr(labeler, "trained", True)))
            t0 = clock()
            results.append(labeler.label(points))
            times.append((clock() - t0) * 1e3)
    finally:
        if identifier is not None:
            identifier.close()
    ms = np.asarray(times)[np.asarray(tracking)]
    metrics = score(
        scene,
        results,
        start=1,
        body_scale=labeler_body_scale(labeler, scene.n_markers),
        labels=labeler.labels,
    )
    return {
        "labeler": name,
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.quantile(ms, 0.99)),
        "max_ms": float(ms.max()),
        "timed": int(ms.size),
        "accuracy": float(metrics.accuracy),
    }


def measure(subjects: Sequence[int], n_frames: int) -> dict[str, Any]:
    """Time every labeler on every scene (in this process); plain data for JSON."""
    from mocaplabel.core.labeler.warmup import warm_up
    from mocaplabel.sim.presets import named_scene

    rows = []
    with _one_thread() as how:
        warm_up()  # numba's first calls (a cache load, or a compile) outside the timed frames
        for n in subjects:
            scene = named_scene("cmu-hdm05", DATA, n_subjects=n, n_frames=n_frames, rate=RATE)
            for name in LABELERS:
                row = _time_run(scene, name)
                rows.append({"subjects": n, "markers": scene.n_markers, **row})
    return {"rows": rows, "frames": n_frames, "threads_limited_by": how}


def report(data: dict[str, Any]) -> str:
    """The table of a :func:`measure` result."""
    rows = data["rows"]
    base = {r["subjects"]: r["median_ms"] for r in rows if r["labeler"] == "closest-point"}
    body = [
        (
            str(r["subjects"]),
            str(r["markers"]),
            r["labeler"],
            f"{r['median_ms']:.2f}",
            f"{r['p99_ms']:.2f}",
            f"{r['max_ms']:.1f}",
            f"{r['median_ms'] / base[r['subjects']]:.1f}",
            str(r["timed"]),
            f"{100 * r['accuracy']:.2f}",
        )
        for r in rows
    ]
    header = ("people", "markers", "labeler", "median ms", "p99 ms", "max ms", "x base")
    lines = _table((*header, "calls timed", "accuracy %"), body)
    med, p99, top = TARGET_10
    lines += [
        "",
        f"cmu-hdm05 scenes, {data['frames']} frames at {RATE:g} Hz, from the labeled first "
        f"frame; one thread ({data['threads_limited_by']}).",
        f"Issue 24's targets: 10 people median <= {med:g} ms, p99 <= {p99:g} ms, max <= "
        f"{top:g} ms; 1 person p99 <= {TARGET_1_P99:g} ms.",
    ]
    return "\n".join(lines)


def run_child(subjects: Sequence[int], n_frames: int) -> dict[str, Any]:
    """:func:`measure` in a fresh interpreter whose thread variables are 1 before numpy loads."""
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "bench.bench_labeler", "--child", "--frames", str(n_frames)]
    cmd += ["--subjects", *(str(n) for n in subjects)]
    env = {**os.environ, **THREAD_VARS}
    proc = subprocess.run(
        cmd, cwd=root, env=env, stdout=subprocess.PIPE, text=True, timeout=CHILD_TIMEOUT_S
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed (exit {proc.returncode}): {' '.join(cmd)}")
    data: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return data


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="bench_labeler", description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=list(SUBJECTS))
    ap.add_argument("--frames", type=int, default=N_FRAMES)
    ap.add_argument("--child", action="store_true", help="measure here, print JSON (internal)")
    args = ap.parse_args(list(argv))
    if args.frames < 100 or min(args.subjects) < 1:
        ap.error("need --frames >= 100 and subject counts >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> str:
    """Run the benchmark in a one-thread child process; its report."""
    if not DATA.is_dir():
        return f"(skipped: the shared recordings folder {DATA} is absent)"
    args = _parse(argv or [])
    return report(run_child(args.subjects, args.frames))


if __name__ == "__main__":
    _args = _parse(sys.argv[1:])
    if _args.child:
        print(json.dumps(measure(_args.subjects, _args.frames)))
    else:
        print(main(sys.argv[1:]))
