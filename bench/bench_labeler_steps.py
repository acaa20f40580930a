"""Where ``online-v2``'s frame goes: the time of each step of its pipeline, per frame.

The scene and thread settings of ``bench_labeler`` (cmu-hdm05, 120 Hz, 1,200 frames, from the
labeled first frame, one thread, a child process): each step method of
:class:`mocaplabel.core.labeler.pipeline.OnlineLabeler` is wrapped with a timer, and the table
gives, per step, its calls per frame and the median, mean and p99 of one call, beside the whole
``label()`` call. The subject models are fitted inline here (no identification process): the
update step's p99 holds them. The compiled kernels are loaded before the timed frames
(:func:`mocaplabel.core.labeler.warmup.warm_up`).

From the repository root: ``python -m bench.bench_labeler_steps [--subjects 10] [--frames 1200]``.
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

from bench.bench_labeler import DATA, RATE
from bench.bench_online import THREAD_VARS

STEPS = ("_assign", "_pose", "_find", "_verify", "_acquire", "_recover", "_update")
CHILD_TIMEOUT_S = 900


def measure(subjects: int, n_frames: int) -> dict[str, Any]:
    """Per-step and whole-frame times (ms) of one run."""
    import numpy as np

    from mocaplabel.core.labeler.warmup import warm_up
    from mocaplabel.core.registry import make_labeler
    from mocaplabel.sim.presets import named_scene

    warm_up()  # numba's first calls (a cache load, or a compile) outside the timed frames
    scene = named_scene("cmu-hdm05", DATA, n_subjects=subjects, n_frames=n_frames, rate=RATE)
    labeler: Any = make_labeler("online-v2")
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    times: dict[str, list[float]] = {name: [] for name in STEPS}
    for name in STEPS:
        step = getattr(labeler, name)

        def timed(*args: Any, _step: Any = step, _name: str = name, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            out = _step(*args, **kwargs)
            times[_name].append(time.perf_counter() - t0)
            return out

        setattr(labeler, name, timed)
    total = []
    for t in range(1, scene.n_frames):
        points = scene.frame(t).copy()
        t0 = time.perf_counter()
        labeler.label(points)
        total.append(time.perf_counter() - t0)
    frames = len(total)
    rows = {}
    for name, values in [*times.items(), ("label()", total)]:
        v = np.asarray(values) * 1e3
        rows[name] = {
            "calls": len(v) / frames,
            "median": float(np.median(v)) if v.size else float("nan"),
            "mean": float(v.mean()) if v.size else float("nan"),
            "p99": float(np.quantile(v, 0.99)) if v.size else float("nan"),
        }
    return {"subjects": subjects, "frames": frames, "rows": rows}


def report(data: dict[str, Any]) -> str:
    lines = [
        f"{data['subjects']} people, {data['frames']} frames: ms per call",
        "step       calls/frame  median    mean     p99",
    ]
    for name, r in data["rows"].items():
        lines.append(
            f"{name.lstrip('_'):10s} {r['calls']:11.2f} {r['median']:7.3f} {r['mean']:7.3f}"
            f" {r['p99']:7.2f}"
        )
    return "\n".join(lines)


def run_child(subjects: int, n_frames: int) -> dict[str, Any]:
    """:func:`measure` in a child process whose BLAS/OpenMP pools hold one thread."""
    env = {**os.environ, **THREAD_VARS}
    root = Path(__file__).resolve().parents[1]
    code = (
        "import json, sys; from bench.bench_labeler_steps import measure; "
        f"print(json.dumps(measure({subjects}, {n_frames})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
        check=True,
    )
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main(argv: Sequence[str] | None = None) -> str:
    """Run the benchmark in a one-thread child process; its report."""
    parser = argparse.ArgumentParser(prog="python -m bench.bench_labeler_steps")
    parser.add_argument("--subjects", type=int, default=10)
    parser.add_argument("--frames", type=int, default=1200)
    args = parser.parse_args(list(argv or []))
    if args.frames < 100 or args.subjects < 1:
        parser.error("need --frames >= 100 and --subjects >= 1")
    if not DATA.is_dir():
        return f"(skipped: the shared recordings folder {DATA} is absent)"
    return report(run_child(args.subjects, args.frames))


if __name__ == "__main__":
    print(main(sys.argv[1:]))
