"""Reports of an evaluation: a plain-text table for the terminal and a stable JSON document.

JSON layout (``schema`` = :data:`SCHEMA`; every number is a plain ``int``/``float``, undefined
values such as the precision of a labeler that gave no label are ``null``)::

    {
      "schema": "mocaplabel.eval/1",
      "scene": {... scene parameters, "frames", "rate", "markers", "subjects", "ghosts" ...},
      "runs": [
        {
          "labeler": "closest-point", "rate_hz": 120.0, "downsample": 1, "frames": 1199,
          "accuracy": 0.97, "precision": 0.98, "recall": 0.97, "ghost_false_label_rate": 0.4,
          "counts": {"real": .., "correct": .., "labels": .., "ghosts": .., "ghost_labeled": ..,
                     "hidden": .., "recovered": ..},
          "subject_accuracy": {"S1": 0.99, ...},
          "instance_permutation": {"Ada": "Ada_2", "Ada_2": "Ada", ...} or {},
          "recovery": {"median_mm": .., "mean_mm": .., "p90_mm": .., "median_rel": ..,
                       "mean_rel": .., "p90_rel": .., "coverage": .., "body_scale_source": "..",
                       "by_gap": {"gap_lo": [..], "gap_hi": [..], "n": [..], "q25": [..],
                                  "median": [..], "q75": [..], "q25_mm": [..], "median_mm": [..],
                                  "q75_mm": [..]}},
          "time_ms": {"median": .., "p99": .., "mean": ..},
          "cost_ratio": 1.0,
          "per_frame": {"frame": [..], "accuracy": [..], "time_ms": [..]}
        }, ...
      ]
    }

Accuracies, precision, recall, rates and coverage are fractions in ``[0, 1]`` (the table shows
percentages); relative recovery errors are fractions of the rigid body's largest pair distance.
``instance_permutation`` (labeler subject → scene subject) is non-empty when instances of one
performer were matched by name over the whole run before scoring (a labeler started from one
model per performer, QTM's ``--count`` semantics); the table marks such rows with
:data:`MATCHED_MARK` and explains it below.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mocaplabel.eval.run import EvalReport, LabelerRun

SCHEMA = "mocaplabel.eval/1"

#: Appended to the labeler cell of a run scored with instances matched by name.
MATCHED_MARK = "*"

COLUMNS = (
    "labeler",
    "Hz",
    "frames",
    "acc %",
    "prec %",
    "recall %",
    "ghost lab %",
    "rec med mm",
    "rec med rel",
    "rec p90 mm",
    "t med ms",
    "t p99 ms",
    "cost ×base",
)


def _num(x: Any) -> Any:
    """Plain JSON value: numpy scalars to int/float, NaN/Inf to None, containers recursively."""
    if isinstance(x, Mapping):
        return {str(k): _num(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return [_num(v) for v in x.tolist()]
    if isinstance(x, (list, tuple)):
        return [_num(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)
        return f if math.isfinite(f) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x * scale:.{digits}f}"


def table_rows(report: EvalReport) -> list[list[str]]:
    """One row of formatted cells per run (labeler × rate), in :data:`COLUMNS` order."""
    rows = []
    for r in report.runs:
        m = r.metrics
        rows.append(
            [
                r.labeler + (MATCHED_MARK if m.instances_matched else ""),
                f"{r.rate:g}",
                str(m.n_frames),
                _fmt(m.accuracy, 100),
                _fmt(m.precision, 100),
                _fmt(m.recall, 100),
                _fmt(m.ghost_false_label_rate, 100),
                _fmt(m.recovery_median_mm, digits=1),
                _fmt(m.recovery_median_rel, digits=3),
                _fmt(m.recovery_p90_mm, digits=1),
                _fmt(r.time_median_ms, digits=3),
                _fmt(r.time_p99_ms, digits=3),
                _fmt(r.cost_ratio, digits=2),
            ]
        )
    return rows


def matched_notes(report: EvalReport) -> list[str]:
    """Footnotes for runs scored with instances matched by name (one per labeler)."""
    notes = []
    for name in report.labelers:
        runs = [r for r in report.runs if r.labeler == name and r.metrics.instances_matched]
        if not runs:
            continue
        notes.append(
            f"{MATCHED_MARK} {name}: instances of one performer matched by name over the whole "
            "run (QTM --count semantics)"
        )
        for r in runs:
            swaps = r.metrics.instances_swapped
            if swaps:
                text = ", ".join(f"{a} as {b}" for a, b in swaps.items())
                notes.append(f"  {r.rate:g} Hz: scored {text}")
    return notes


def format_table(report: EvalReport) -> str:
    """The terminal table: aligned plain text, one row per labeler × rate, and notes."""
    rows = table_rows(report)
    cells = [list(COLUMNS), *rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(COLUMNS))]

    def line(row: Sequence[str]) -> str:
        first = row[0].ljust(widths[0])
        rest = (c.rjust(w) for c, w in zip(row[1:], widths[1:], strict=True))
        return "  ".join([first, *rest]).rstrip()

    out = [line(COLUMNS), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    sources = sorted({r.metrics.body_scale_source for r in report.runs if r.metrics.n_recovered})
    notes = []
    if sources:
        notes.append(
            "recovery rel = error / largest marker-pair distance of: " + "; ".join(sources)
        )
    if any(r.metrics.n_recovered == 0 for r in report.runs):
        notes.append("'-' in recovery columns: no hidden marker was recovered")
    notes += matched_notes(report)
    scene = report.scene
    if scene:
        name = scene.get("name") or scene.get("kind") or scene.get("source") or "?"
        desc = f"scene: {name}, "
        desc += f"{len(scene.get('subjects', []))} subjects, {scene.get('markers', '?')} markers"
        notes.insert(0, desc)
    return "\n".join([*out, "", *notes]) if notes else "\n".join(out)


def run_to_json(run: LabelerRun) -> dict[str, Any]:
    """One run as a JSON-ready dict (see the module docstring)."""
    m = run.metrics
    doc = {
        "labeler": run.labeler,
        "rate_hz": run.rate,
        "downsample": run.downsample,
        "frames": m.n_frames,
        "accuracy": m.accuracy,
        "precision": m.precision,
        "recall": m.recall,
        "ghost_false_label_rate": m.ghost_false_label_rate,
        "counts": {
            "real": m.n_real,
            "correct": m.n_correct,
            "labels": m.n_labels,
            "ghosts": m.n_ghosts,
            "ghost_labeled": m.n_ghost_labeled,
            "hidden": m.n_hidden,
            "recovered": m.n_recovered,
        },
        "subject_accuracy": m.subject_accuracy,
        "instance_permutation": dict(m.instance_permutation),
        "recovery": {
            "median_mm": m.recovery_median_mm,
            "mean_mm": m.recovery_mean_mm,
            "p90_mm": m.recovery_p90_mm,
            "median_rel": m.recovery_median_rel,
            "mean_rel": m.recovery_mean_rel,
            "p90_rel": m.recovery_p90_rel,
            "coverage": m.recovery_coverage,
            "body_scale_source": m.body_scale_source,
            "by_gap": m.recovery_vs_gap(),
        },
        "time_ms": {
            "median": run.time_median_ms,
            "p99": run.time_p99_ms,
            "mean": run.time_mean_ms,
        },
        "cost_ratio": run.cost_ratio,
        "per_frame": {
            "frame": m.frames,
            "accuracy": m.frame_accuracy,
            "time_ms": run.times_ms,
        },
    }
    result: dict[str, Any] = _num(doc)
    return result


def to_json(report: EvalReport) -> dict[str, Any]:
    """The whole report as a stable JSON-ready dict of plain Python values."""
    return {
        "schema": SCHEMA,
        "scene": _num(report.scene),
        "runs": [run_to_json(r) for r in report.runs],
    }
