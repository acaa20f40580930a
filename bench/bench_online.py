"""Per-frame time of the online labeler on scenes of 1, 5 and 10 subjects, beside the baseline.

The labeler runs from a labeled first frame (``online``) and from subject models trained on the
scene's truth (``online-models``), where identification of whatever is missing runs inside each
``label()`` call; that labeler's first call (every subject from nothing) is reported apart.
Identification off the labeling path is measured with frames fed at the capture rate, as a live
system sends them (``@120Hz``: each call waits for its frame's time, unless it is behind):
``online-models@120Hz`` identifies inside ``label()`` as above, ``online-models-bg@120Hz`` in a
process of its own (:class:`mocaplabel.server.identifier.ProcessIdentifier`, on another core;
the realtime server's default), so its results come back frames later.

Scenes are sim's synthetic ones (``mocaplabel.sim.presets.synthetic_scene``: 45-marker subjects
at 120 Hz, default degradation — 0.5 mm noise, 3 % occlusion, 1 ghost per frame — people
interacting). Each ``label()`` call is timed with :func:`time.perf_counter`. For the online
labeler the bootstrap calls (closest-point tracking of the first ``train_frames`` frames, the
last of which trains the models) are reported apart from the tracking calls after training; the
baseline's times skip the same number of first frames, so the cost ratio compares like frames.

The measurement runs on one core: a child process (``--child``) started with the BLAS/OpenMP
thread variables set to 1 before numpy loads (the runner has usually imported numpy already,
and those variables are read only when the BLAS library loads); ``threadpoolctl`` limits the
pools too when it is installed. Each labeler runs ``REPEATS`` times per scene and the best
(smallest) median and p99 are kept, which filters out the noise of a shared machine.

From the repository root: ``python bench/bench_online.py [--subjects 5] [--frames 600]``.
"""

from __future__ import annotations

import os
import sys

#: Thread-count variables of the BLAS/OpenMP libraries numpy and scipy may load.
THREAD_VARS = {
    name: "1"
    for name in (
        "OMP_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "MKL_NUM_THREADS",
        "BLIS_NUM_THREADS",
        "VECLIB_MAXIMUM_THREADS",
        "NUMEXPR_NUM_THREADS",
    )
}
if __name__ == "__main__" and "numpy" not in sys.modules:
    # Run as a script (the measuring child, or by hand): limit the thread pools before numpy.
    os.environ.update(THREAD_VARS)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

SUBJECTS = (1, 5, 10)
N_FRAMES = 600
REPEATS = 3  #: runs per labeler and scene; the best median (and best p99) is kept
RATE = 120.0
BUDGET_MS = 1e3 / RATE  #: real-time budget per frame at 120 Hz
#: ``online-models``: the online labeler started from subject models (trained on the scene's
#: truth) with no labeled frame, so identification runs in the loop (issue 4's frame budget)
LABELERS = (
    "online",
    "online-models",
    "online-models@120Hz",
    "online-models-bg@120Hz",
    "closest-point",
)
CHILD_TIMEOUT_S = 900


# ---------------------------------------------------------------------- measuring child ------
@contextlib.contextmanager
def _one_thread() -> Iterator[str]:
    """Limit the BLAS/OpenMP pools with threadpoolctl if installed; say how threads are limited."""
    try:
        threadpoolctl = importlib.import_module("threadpoolctl")
    except ImportError:
        unset = [k for k, v in THREAD_VARS.items() if os.environ.get(k) != v]
        yield "environment variables" + (f" (not set: {', '.join(unset)})" if unset else "")
        return
    with threadpoolctl.threadpool_limits(limits=1):
        yield "threadpoolctl and environment variables"


def _os_threads() -> int | None:
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    return None


def _time_run(scene: Any, name: str) -> tuple[list[Any], list[float], list[bool], Any, float]:
    """One run of labeler ``name`` on ``scene``: results, times (ms), trained-before-call flags,
    the labeler, and the time of its ``start()`` (ms; from models it builds identification's
    tables, or has its identifier build them)."""
    from mocaplabel.core.online import ModelStartLabeler
    from mocaplabel.core.registry import make_labeler
    from mocaplabel.eval.run import models_from_truth
    from mocaplabel.server.identifier import ProcessIdentifier

    base, _, rate = name.partition("@")
    paced = bool(rate)
    identifier = ProcessIdentifier.start() if base == "online-models-bg" else None
    labeler: Any
    if base.startswith("online-models"):
        labeler = ModelStartLabeler(models_from_truth(scene), identifier=identifier)
    else:
        labeler = make_labeler(name)
    clock = time.perf_counter
    t0 = clock()
    labeler.start(scene.labels, scene.first_frame(), scene.rate)
    start_ms = (clock() - t0) * 1e3
    results, times, trained = [], [], []
    try:
        start = clock()
        for t in range(1, scene.n_frames):
            if paced:  # the frame arrives at its capture time
                wait = start + (t - 1) / scene.rate - clock()
                if wait > 0:
                    time.sleep(wait)
            points = scene.frame(t).copy()
            was_trained = bool(getattr(labeler, "trained", True))
            t0 = clock()
            result = labeler.label(points)
            times.append((clock() - t0) * 1e3)
            results.append(result)
            trained.append(was_trained)
    finally:
        if identifier is not None:
            identifier.close()
    return results, times, trained, labeler, start_ms


def measure(subjects: Sequence[int], n_frames: int, repeats: int) -> dict[str, Any]:
    """Time and score every labeler on every scene (in this process); plain data for JSON."""
    import numpy as np

    from mocaplabel.core.online import OnlineParams
    from mocaplabel.eval.metrics import labeler_body_scale, score
    from mocaplabel.sim.presets import synthetic_scene

    skip = OnlineParams().train_frames  # baseline: skip as many first frames as the bootstrap
    rows: list[dict[str, Any]] = []
    with _one_thread() as how:
        for n in subjects:
            t0 = time.perf_counter()
            scene = synthetic_scene(n, n_frames=n_frames, rate=RATE, seed=0)
            build_s = time.perf_counter() - t0
            for name in LABELERS:
                medians, p99s, boot_medians, train_ms, n_boot = [], [], [], [], 0
                start_ms: list[float] = []
                accuracy = float("nan")
                cold_frames = -1
                accuracy_after = float("nan")
                cold_runs: list[int] = []  # per run (-bg: it depends on the process's timing)
                for rep in range(repeats):
                    results, times, trained, labeler, start = _time_run(scene, name)
                    start_ms.append(start)
                    ms = np.asarray(times)
                    is_tracking = np.asarray(trained)
                    if name == "closest-point":
                        is_tracking[: skip - 1] = False
                    if name.startswith("online-models"):
                        is_tracking[0] = False  # the cold start: every subject from nothing
                    tracking, boot = ms[is_tracking], ms[~is_tracking]
                    n_boot = int(boot.size)
                    if tracking.size:
                        medians.append(float(np.median(tracking)))
                        p99s.append(float(np.quantile(tracking, 0.99)))
                    if boot.size:
                        boot_medians.append(float(np.median(boot)))
                        # the last bootstrap call is the one that trains the models
                        train_ms.append(float(boot[-1]))
                    if rep == 0 or name.startswith("online-models-bg"):
                        metrics = score(
                            scene,
                            results,
                            start=1,
                            body_scale=labeler_body_scale(labeler, scene.n_markers),
                            labels=labeler.labels,
                        )
                        # the first frame with 90 % of its points labeled right
                        right = np.asarray(metrics.frame_correct) >= 0.9 * np.maximum(
                            np.asarray(metrics.frame_real), 1
                        )
                        cold_runs.append(int(np.argmax(right)) + 1 if right.any() else -1)
                    if rep == 0:
                        accuracy = metrics.accuracy
                        cold_frames = cold_runs[0]
                        after = max(cold_frames - 1, 0) if right.any() else right.size
                        real_after = int(np.sum(metrics.frame_real[after:]))
                        accuracy_after = (
                            float(np.sum(metrics.frame_correct[after:])) / real_after
                            if real_after
                            else float("nan")
                        )
                rows.append(
                    {
                        "subjects": n,
                        "markers": scene.n_markers,
                        "points": float(scene.n_points.mean()),
                        "labeler": name,
                        "median_ms": min(medians, default=float("nan")),
                        "p99_ms": min(p99s, default=float("nan")),
                        "tracking_frames": n_frames - 1 - n_boot,
                        "boot_frames": n_boot,
                        "boot_median_ms": min(boot_medians, default=float("nan")),
                        "train_ms": min(train_ms, default=float("nan")),
                        "start_ms": min(start_ms),
                        "accuracy": float(accuracy),
                        "cold_frames": cold_frames,
                        "cold_runs": cold_runs,
                        "accuracy_after": accuracy_after,
                        "build_s": build_s,
                    }
                )
        threads = _os_threads()
    return {
        "rows": rows,
        "frames": n_frames,
        "repeats": repeats,
        "threads_limited_by": how,
        "os_threads": threads,
        "baseline_skip": skip - 1,
    }


# ---------------------------------------------------------------------- parent / report ------
def run_child(subjects: Sequence[int], n_frames: int, repeats: int) -> dict[str, Any]:
    """:func:`measure` in a fresh interpreter whose thread variables are 1 before numpy loads."""
    env = {**os.environ, **THREAD_VARS}
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        "--frames",
        str(n_frames),
        "--repeats",
        str(repeats),
        "--subjects",
        *(str(n) for n in subjects),
    ]
    # stderr (the labeler's training warnings, a traceback) goes straight to the terminal
    proc = subprocess.run(
        cmd, env=env, stdout=subprocess.PIPE, text=True, timeout=CHILD_TIMEOUT_S, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed (exit {proc.returncode}): {' '.join(cmd)}")
    data: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return data


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in (header, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def report(data: dict[str, Any]) -> str:
    """The tables of a :func:`measure` result."""
    rows = data["rows"]
    base = {r["subjects"]: r["median_ms"] for r in rows if r["labeler"] == "closest-point"}
    header = (
        "subjects",
        "markers",
        "points/fr",
        "labeler",
        "median ms",
        "p99 ms",
        "frames/s",
        "x base",
        f"{BUDGET_MS:.2f} ms met",
        "accuracy %",
    )
    body = []
    for r in rows:
        ratio = r["median_ms"] / base[r["subjects"]] if base.get(r["subjects"]) else float("nan")
        body.append(
            (
                str(r["subjects"]),
                str(r["markers"]),
                f"{r['points']:.0f}",
                r["labeler"],
                f"{r['median_ms']:.3f}",
                f"{r['p99_ms']:.3f}",
                f"{1e3 / r['median_ms']:.0f}",
                f"{ratio:.1f}",
                "yes" if r["p99_ms"] <= BUDGET_MS else "no",
                f"{100 * r['accuracy']:.2f}",
            )
        )
    lines = _table(header, body)
    online = [r for r in rows if r["labeler"] == "online"]
    if online:
        lines.append("")
        lines.append("online bootstrap (closest-point tracking, then training), not in the above:")
        lines += _table(
            ("subjects", "frames", "median ms", "training call ms"),
            [
                (
                    str(r["subjects"]),
                    str(r["boot_frames"]),
                    f"{r['boot_median_ms']:.3f}",
                    f"{r['train_ms']:.1f}",
                )
                for r in online
            ],
        )
    models = [r for r in rows if r["labeler"].startswith("online-models")]
    if models:
        lines.append("")
        lines.append(
            "online-models: started from subject models, no labeled frame; identification of "
            "what is missing runs"
        )
        lines.append(
            "inside label() (every 1/60 s: every 2nd frame here, and every frame for a subject "
            "that lost 35 %); the first call, not in the above,"
        )
        lines.append(
            "identifies every subject from nothing (-bg: it only sends the job; the result comes "
            "back frames later, followed to the"
        )
        lines.append(
            "current frame). @120Hz: frames fed at 120 Hz. Right from frame: the first frame "
            "with 90 % of its points labeled right (-bg: in each run; accuracy: the first run)."
        )
        lines.append(
            "start(): before the first frame, the labeler builds identification's tables (-bg: "
            "sends the models; the process builds them)."
        )
        lines += _table(
            (
                "subjects",
                "labeler",
                "start ms",
                "first call ms",
                "right from frame",
                "accuracy % from it",
            ),
            [
                (
                    str(r["subjects"]),
                    r["labeler"],
                    f"{r['start_ms']:.1f}",
                    f"{r['train_ms']:.1f}",
                    " ".join(str(c) for c in r["cold_runs"]),
                    f"{100 * r['accuracy_after']:.2f}",
                )
                for r in models
            ],
        )
    threads = data["os_threads"]
    limited = data["threads_limited_by"] + (f", {threads} OS thread(s)" if threads else "")
    lines += [
        "",
        f"{data['frames']} frames at {RATE:g} Hz per scene (sim synthetic, seed 0); timed: the "
        "label() calls after training (online), after the first (online-models),",
        f"after frame {data['baseline_skip']} (baseline); best of {data['repeats']} runs for "
        "median and p99 each; accuracy over all frames (first run)",
        f"met: p99 within the {BUDGET_MS:.2f} ms budget of {RATE:g} Hz; x base: median / "
        f"baseline median; one thread (BLAS limited by {limited})",
    ]
    return "\n".join(lines)


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="bench_online", description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=list(SUBJECTS))
    ap.add_argument("--frames", type=int, default=N_FRAMES)
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ap.add_argument("--child", action="store_true", help="measure here, print JSON (internal)")
    args = ap.parse_args(list(argv))
    if args.frames < 100 or args.repeats < 1 or min(args.subjects) < 1:
        ap.error("need --frames >= 100, --repeats >= 1 and subject counts >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> str:
    """Run the benchmark in a one-thread child process; its report (``argv``: options, or none)."""
    args = _parse(argv or [])
    return report(run_child(args.subjects, args.frames, args.repeats))


if __name__ == "__main__":
    _args = _parse(sys.argv[1:])
    if _args.child:
        print(json.dumps(measure(_args.subjects, _args.frames, _args.repeats)))
    else:
        print(main(sys.argv[1:]))
