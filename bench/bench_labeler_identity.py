"""Does ``online-v2`` still label exactly as before? Its per-frame output on a few fixed
tuning-half scenes, compared with that of another commit (or of a saved reference).

A speed change must not change what the labeler says. This records, frame by frame, every
marker's point (``point_index``), reported position (measured or recovered) and confidence on
fixed scenes of the suite's tuning half (docs/suite.md; never the test half): two recordings
as captured from their first frame (``vicon53_nick_freeform_001``, whose swaps exercise
verification, and ``cmu_02_05_punch_strike``, whose RSHN is acquired late), a 30 Hz composition
of eight people from its first frame, a 120 Hz composition of five started from models
(identification inside ``label()``), and ``bench_labeler``'s ten-person cmu-hdm05 scene. Both
sides are recorded in one-thread child processes (as the speed benchmarks run), the reference
from ``git archive`` of the commit given, run by this same file. Reported per scene: frames
whose labels differ (and the first of them), and the largest difference of a position or a
confidence where the labels agree; a label that differs is a changed output, whatever its
cause.

From the repository root::

    python -m bench.bench_labeler_identity --against d4cc748   # this tree against a commit
    python -m bench.bench_labeler_identity --save ref.npz      # this tree's output, kept
    python -m bench.bench_labeler_identity --reference ref.npz # this tree against a saved one

``python -m bench labeler_identity`` compares the working tree with ``HEAD`` (about 3 min;
nothing to do when ``src`` is as committed).
``--labeler NAME`` records another registered labeler (``online``: the first version, which
shares the motion model; its model-start scene is left out). The exit status is 1 when a
label differs.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mocap"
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
LABELER = "online-v2"
#: (suite case of the tuning half, start, frames kept: None for all); the bench scene apart
CASES: tuple[tuple[str, str, int | None], ...] = (
    ("vicon53_nick_freeform_001", "first-frame", 2400),
    ("cmu_02_05_punch_strike", "first-frame", None),
    ("tune-08-8p-30Hz", "first-frame", None),
    ("tune-06-5p-120Hz", "models", None),
)
BENCH_SCENE = ("cmu-hdm05", 10, 600, 120.0)  # preset, people, frames, rate
CHILD_TIMEOUT_S = 1800


# --- recording (runs in a child, against whichever mocaplabel is on the path) ----------------
def _scenes() -> list[tuple[str, Any, Any]]:
    """``(key, scene, models or None)`` of every fixed scene; only tuning-half cases."""
    from mocaplabel.eval.suite import suite_cases
    from mocaplabel.eval.suite.cases import build
    from mocaplabel.eval.suite.split import load_split
    from mocaplabel.sim.presets import named_scene

    split = load_split()
    cases = {c.name: c for c in suite_cases(split, "tune")}
    out = []
    for name, start, limit in CASES:
        case = cases[name]  # a KeyError here: the case left the tuning half
        if limit is not None:
            case = dataclasses.replace(case, settings={**case.settings, "limit": limit})
        built = build(case, split, DATA)
        if start == "models":
            scene = built.model_scene if built.model_scene is not None else built.scene
            out.append((f"{name} ({start})", scene, built.models))
        else:
            out.append((f"{name} ({start})", built.scene, None))
    preset, people, frames, rate = BENCH_SCENE
    scene = named_scene(preset, DATA, n_subjects=people, n_frames=frames, rate=rate)
    out.append((f"{preset} {people} people ({frames} frames)", scene, None))
    return out


def record(path: Path, name: str = LABELER) -> None:
    """Label every fixed scene with labeler ``name``; save each frame's output to ``path``."""
    import logging

    import numpy as np

    from mocaplabel.core.registry import make_labeler

    logging.disable(logging.WARNING)  # the labelers' notes on their scenes: not what is compared
    arrays: dict[str, Any] = {}
    keys: list[str] = []
    for key, scene, models in _scenes():
        n = len(keys)
        labeler: Any = make_labeler(name)
        if models is None:
            labeler.start(scene.labels, scene.first_frame(), scene.rate)
        elif hasattr(labeler, "start_models"):
            labeler.start_models(models, scene.rate)
        else:
            continue
        index, pos, conf = [], [], []
        for t in range(1, scene.n_frames):
            result = labeler.label(scene.frame(t).copy())
            index.append(result.point_index)
            pos.append(result.positions)
            conf.append(result.confidence)
        keys.append(key)
        arrays[f"index{n}"] = np.stack(index).astype(np.int32)
        arrays[f"positions{n}"] = np.stack(pos)
        arrays[f"confidence{n}"] = np.stack(conf)
    np.savez_compressed(path, keys=np.array(keys), **arrays)


def _record_in_child(path: Path, src: Path | None, name: str) -> None:
    """:func:`record` in a one-thread child; ``src``: the ``mocaplabel`` sources to use."""
    env = {**os.environ, **THREAD_VARS}
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
    cmd = [sys.executable, str(Path(__file__).resolve()), "--record", str(path), "--labeler", name]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, timeout=CHILD_TIMEOUT_S)
    if proc.returncode != 0:
        raise RuntimeError(f"recording failed (exit {proc.returncode}): {' '.join(cmd)}")


def _sources_of(rev: str) -> Path:
    """The ``src`` folder of commit ``rev``, unpacked once into the temp folder (numba's
    cache lives beside it, so a second comparison against it compiles nothing)."""
    sha = subprocess.run(
        ["git", "rev-parse", "--verify", f"{rev}^{{commit}}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if sha.returncode != 0:
        raise SystemExit(f"not a commit: {rev!r} ({sha.stderr.strip()})")
    where = Path(tempfile.gettempdir()) / f"mocaplabel-identity-{sha.stdout.strip()[:12]}"
    if not (where / "src" / "mocaplabel").is_dir():
        where.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(
            ["git", "archive", sha.stdout.strip(), "src"], cwd=ROOT, capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", str(where)], input=archive.stdout, check=True)
    return where / "src"


# --- comparing -------------------------------------------------------------------------------
def compare(ours: Path, theirs: Path, name: str = LABELER) -> tuple[str, bool]:
    """The table of differences between two recordings; whether every label agrees."""
    import numpy as np

    a, b = np.load(ours), np.load(theirs)
    if list(a["keys"]) != list(b["keys"]):
        raise SystemExit(f"the recordings hold other scenes: {list(a['keys'])} / {list(b['keys'])}")
    lines = [
        f"{'scene':44s} {'frames':>6s} {'markers':>7s} {'label diffs':>11s} "
        f"{'frames diff':>11s} {'first':>6s} {'max |dpos| mm':>13s} {'max |dconf|':>11s}"
    ]
    same = True
    for n, key in enumerate(a["keys"]):
        ia, ib = a[f"index{n}"], b[f"index{n}"]
        pa, pb = a[f"positions{n}"], b[f"positions{n}"]
        ca, cb = a[f"confidence{n}"], b[f"confidence{n}"]
        differ = ia != ib
        rows = np.flatnonzero(differ.any(axis=1))
        agree = ~differ
        gap = np.abs(pa - pb)[agree]
        nan_pattern = (np.isnan(pa) != np.isnan(pb))[agree].any()
        dpos = float(np.nanmax(gap)) if np.isfinite(gap).any() else 0.0
        dconf = float(np.max(np.abs(ca - cb)[agree], initial=0.0))
        same &= rows.size == 0
        first = str(int(rows[0]) + 1) if rows.size else "-"
        note = " (NaN pattern differs)" if nan_pattern else ""
        lines.append(
            f"{key:44s} {ia.shape[0]:6d} {ia.shape[1]:7d} {int(differ.sum()):11d} "
            f"{rows.size:11d} {first:>6s} {dpos:13.3g} {dconf:11.3g}{note}"
        )
    verdict = "every label the same" if same else "LABELS DIFFER"
    lines += ["", f"{name}: {verdict} (frames counted from 1, the first labeled frame)."]
    return "\n".join(lines), same


def run(argv: Sequence[str]) -> tuple[str, bool]:
    """Parse ``argv``, record and compare; the report and whether the labels agree."""
    ap = argparse.ArgumentParser(prog="bench_labeler_identity", description=__doc__.splitlines()[0])
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--against", metavar="REV", help="compare with commit REV (default HEAD)")
    how.add_argument("--reference", metavar="FILE", type=Path, help="compare with a saved file")
    how.add_argument("--save", metavar="FILE", type=Path, help="save this tree's output, only")
    how.add_argument("--record", metavar="FILE", type=Path, help=argparse.SUPPRESS)  # the child
    ap.add_argument("--labeler", default=LABELER, help=f"the labeler to record (default {LABELER})")
    args = ap.parse_args(list(argv))
    if args.record is not None:
        record(args.record, args.labeler)
        return "", True
    if not DATA.is_dir():
        return f"(skipped: the shared recordings folder {DATA} is absent)", True
    with tempfile.TemporaryDirectory() as tmp:
        ours = Path(tmp) / "ours.npz" if args.save is None else args.save
        _record_in_child(ours, ROOT / "src", args.labeler)
        if args.save is not None:
            return f"saved {args.labeler}'s output on the fixed scenes to {args.save}", True
        theirs = args.reference
        if theirs is None:
            theirs = Path(tmp) / "theirs.npz"
            _record_in_child(theirs, _sources_of(args.against or "HEAD"), args.labeler)
        text, same = compare(ours, theirs, args.labeler)
        against = args.reference or (args.against or "HEAD")
        return f"this tree against {against}:\n{text}", same


def main(argv: Sequence[str] | None = None) -> str:
    """Compare this tree with ``HEAD`` (or as ``argv`` says); the report. Without arguments
    and with ``src`` as committed there is nothing to compare: say so (in seconds)."""
    if not argv:
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "src"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=False,
        )
        if dirty.returncode == 0 and not dirty.stdout.strip():
            return (
                "src/ is as committed: nothing to compare with HEAD "
                "(python -m bench.bench_labeler_identity --against REV compares with a commit)"
            )
    return run(argv or [])[0]


if __name__ == "__main__":
    _text, _same = run(sys.argv[1:])
    if _text:
        print(_text)
    sys.exit(0 if _same else 1)
