"""One suite case, looked at closely: where a labeler goes wrong, marker by marker.

``python -m mocaplabel.eval.suite.inspect CASE [--models] [--labeler NAME]`` builds one case of
the suite (by its name, e.g. ``tune-11-7p-240Hz`` or ``vicon53_nick_freeform_001``), labels it
from its first frame (or from models) and prints:

- each subject's accuracy in every tenth of the scene, the first frame it is seen and the
  first it has a correct label;
- the markers with the most errors: how many frames they were unlabeled while visible, on
  another subject's point, on a point of their own subject, on a ghost; and the first frame
  of each kind with what the marker held then.

Only the tuning half is inspected unless ``--test`` is given: the test half is for reporting,
and reading its failures is how a default gets chosen on it.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mocaplabel.core.registry import make_labeler
from mocaplabel.core.types import FrameResult
from mocaplabel.errors import ConfigError
from mocaplabel.eval.suite import suite_cases
from mocaplabel.eval.suite.cases import Case, build
from mocaplabel.eval.suite.runner import label_scene
from mocaplabel.eval.suite.split import TEST, TUNE, load_split
from mocaplabel.sim.scene import Scene

TENTHS = 10


def _cases(halves: Sequence[str]) -> dict[str, Case]:
    split = load_split()
    return {c.name: c for half in halves for c in suite_cases(split, half)}


def _held(scene_point_marker: np.ndarray, results: Sequence[FrameResult]) -> np.ndarray:
    """(F, M) true marker index of the point each marker took: -1 none, -2 a ghost."""
    m = results[0].point_index.shape[0]
    out = np.full((len(results), m), -1, dtype=np.int64)
    for f, r in enumerate(results):
        taken = r.point_index >= 0
        truth = scene_point_marker[f + 1]
        held = truth[r.point_index[taken]]
        out[f, taken] = np.where(held >= 0, held, -2)
    return out


def report(scene: Scene, results: Sequence[FrameResult], labels: Sequence[str]) -> str:
    """Each subject's accuracy by tenth and the worst markers (see the module docstring)."""
    order = [list(labels).index(name) for name in scene.labels]  # scene marker -> labeler row
    held = _held(scene.point_marker, results)[:, order]  # (F, M) in scene order
    visible = scene.visible[1 : 1 + len(results)]
    own = np.arange(scene.n_markers)
    correct = visible & (held == own)
    subject = np.array([name.split(":", 1)[0] for name in scene.labels])
    lines = []
    n = correct.shape[0]
    edges = np.linspace(0, n, TENTHS + 1).astype(int)
    lines.append(
        "subject".ljust(16)
        + " ".join(f"{k + 1:>6}" for k in range(TENTHS))
        + "  seen from / labeled from (frame)"
    )
    for s in dict.fromkeys(subject):
        cols = subject == s
        cells = []
        for a, b in itertools.pairwise(edges):
            v = visible[a:b, cols].sum()
            cells.append(f"{100 * correct[a:b, cols].sum() / v:6.1f}" if v else "     -")
        seen = visible[:, cols].any(axis=1)
        right = correct[:, cols].any(axis=1)
        when = [str(int(np.argmax(x)) + 1) if x.any() else "never" for x in (seen, right)]
        lines.append(s[:15].ljust(16) + " ".join(cells) + "  " + " / ".join(when))
    errors = visible & ~correct
    worst = np.argsort(-errors.sum(axis=0))[:15]
    lines.append("")
    lines.append("marker (frames wrong: unlabeled / other subject / own subject / ghost)")
    for m in worst:
        if not errors[:, m].any():
            break
        h = held[:, m]
        err = errors[:, m]
        kinds = {
            "unlabeled": err & (h == -1),
            "other": err & (h >= 0) & (subject[np.maximum(h, 0)] != subject[m]),
            "own": err & (h >= 0) & (subject[np.maximum(h, 0)] == subject[m]),
            "ghost": err & (h == -2),
        }
        counts = " / ".join(str(int(k.sum())) for k in kinds.values())
        firsts = []
        for kind, mask in kinds.items():
            if mask.any():
                f = int(np.argmax(mask))
                what = scene.labels[h[f]] if h[f] >= 0 else ""
                firsts.append(f"{kind} from {f + 1}{' ' + what if what else ''}")
        lines.append(f"  {scene.labels[m]}: {counts}; " + ", ".join(firsts))
    total = visible.sum()
    lines.append(f"\naccuracy {100 * correct.sum() / total:.2f} % of {int(total)} samples")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mocaplabel.eval.suite.inspect")
    parser.add_argument("case", help="the case's name, as the suite's scene table shows it")
    parser.add_argument("--models", action="store_true", help="start from subject models")
    parser.add_argument("--labeler", default="online-v2", help="labeler (default online-v2)")
    parser.add_argument("--test", action="store_true", help="allow a case of the test half")
    parser.add_argument(
        "--data",
        default=os.environ.get("MOCAPLABEL_DATA", "../shared/data/mocap"),
        help="the shared recordings (default: $MOCAPLABEL_DATA, else ../shared/data/mocap)",
    )
    args = parser.parse_args(argv)
    halves = [TUNE, TEST] if args.test else [TUNE]
    cases = _cases(halves)
    if args.case not in cases:
        raise ConfigError(
            f"no case {args.case!r} in the {' and '.join(halves)} half"
            + ("" if args.test else " (the test half needs --test)")
        )
    case = cases[args.case]
    built = build(case, load_split(), Path(args.data))
    labeler = make_labeler(args.labeler)
    if args.models:
        if built.models is None:
            raise ConfigError(f"case {args.case!r} has no models")
        scene = built.model_scene if built.model_scene is not None else built.scene
        start = getattr(labeler, "start_models")  # noqa: B009
        results, _ = label_scene(scene, labeler, lambda: start(built.models, scene.rate))
    else:
        scene = built.scene
        results, _ = label_scene(scene, labeler)
    print(report(scene, results, labeler.labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
