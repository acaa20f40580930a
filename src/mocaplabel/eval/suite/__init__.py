"""The accuracy suite: a scoreboard the labeler cannot be tuned to.

It runs every labeled shared recording as captured (from its own first frame and from a model
of another take or of its first third) and randomized compositions of several people, each in
the half of the fixed split its recordings belong to (:mod:`.split`); scores every run
(:mod:`.runner`), audits the recordings' own labels (:mod:`.audit`) and prints the tables
(:mod:`.report`). ``mocaplabel eval --suite`` is its command line.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocaplabel.core.registry import BASELINE, labeler_steps, make_labeler
from mocaplabel.errors import ConfigError
from mocaplabel.eval.suite.cases import (
    COMPOSITION_RANGES,
    Case,
    composition_cases,
    labeled_recordings,
    recording_cases,
)
from mocaplabel.eval.suite.report import (
    Ablation,
    ablations,
    format_ablation,
    format_audit,
    format_scenes,
    format_summary,
    summarize,
)
from mocaplabel.eval.suite.runner import Row, Task, default_jobs, run_tasks
from mocaplabel.eval.suite.split import ALL, TEST, Split, check_half, load_split

__all__ = ["SuiteResult", "format_suite", "run_suite", "suite_cases"]


@dataclass(frozen=True)
class SuiteResult:
    """Every run of one suite invocation, its ablation and what it was run with."""

    rows: tuple[Row, ...]
    ablation: tuple[Ablation, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)


def suite_cases(
    split: Split, half: str, *, quick: bool = False, compositions: int | None = None
) -> list[Case]:
    """The cases of ``half``: every recording as captured, then the compositions."""
    return [
        *recording_cases(split, half, quick=quick),
        *composition_cases(split, half, compositions, quick=quick),
    ]


def run_suite(
    data_dir: Path,
    *,
    half: str = ALL,
    labelers: Sequence[str] = ("online",),
    without: Sequence[str] = (),
    ablate: bool = False,
    quick: bool = False,
    compositions: int | None = None,
    jobs: int | None = None,
    progress: bool = True,
    split: Split | None = None,
) -> SuiteResult:
    """Run the suite on the recordings in ``data_dir``; the closest-point baseline runs beside
    every labeler. ``without``: steps every labeler runs without. ``ablate``: also run each
    optional step of the first labeler off, one at a time, on the test half."""
    check_half(half)
    folder = Path(data_dir)
    if not folder.is_dir():
        raise ConfigError(f"the recordings folder {folder} does not exist (give --data DIR)")
    split = split or load_split()
    split.check(labeled_recordings(folder), folder)
    names = list(dict.fromkeys(labelers)) or [BASELINE]
    for name in names:  # unknown labelers and steps are refused before anything runs
        make_labeler(name, without=without)
    cases = suite_cases(split, half, quick=quick, compositions=compositions)
    tasks = [Task(c, name, split, str(folder), tuple(without)) for name in names for c in cases]
    steps: tuple[str, ...] = ()
    if ablate:
        target = names[0]
        steps = tuple(s for s in labeler_steps(target) if s not in without)
        if not steps:
            raise ConfigError(f"labeler {target!r} has no optional step to ablate")
        test_cases = [c for c in cases if c.half == TEST] or suite_cases(
            split, TEST, quick=quick, compositions=compositions
        )
        if half not in (ALL, TEST):  # the ablation reports the test half: run it in full too
            tasks += [Task(c, target, split, str(folder), tuple(without)) for c in test_cases]
        tasks += [
            Task(c, target, split, str(folder), (*without, step))
            for step in steps
            for c in test_cases
        ]
    t0 = time.perf_counter()
    rows = run_tasks(tasks, jobs=jobs or default_jobs(), progress=progress)
    wall = time.perf_counter() - t0
    meta = {
        "split": half,
        "quick": quick,
        "labelers": names,
        "without": list(without),
        "ablated": list(steps),
        "cases": len(cases),
        "tasks": len(tasks),
        "jobs": jobs or default_jobs(),
        "wall_s": round(wall, 1),
        "composition_ranges": dict(COMPOSITION_RANGES),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    abl = tuple(a for a in ablations(rows, names[0]) if a.kind) if ablate else ()
    return SuiteResult(tuple(rows), abl, meta)


def format_suite(result: SuiteResult, *, scenes: bool = True) -> str:
    """The suite's tables as text: summary, per scene, audit, ablation, wall time."""
    main = [r for r in result.rows if len(r.without) <= len(result.meta.get("without", []))]
    parts = [
        "Summary (mean over scenes; worst scene; ghosts pooled)",
        format_summary(summarize(main)),
    ]
    if scenes:
        parts += ["", "Per scene", format_scenes(main)]
    parts += [
        "",
        "Truth audit (share of each recording's labeled samples flagged)",
        format_audit(main),
    ]
    if result.ablation:
        parts += [
            "",
            "Ablation (test half): each step switched off alone",
            format_ablation(result.ablation),
        ]
    m = result.meta
    parts += [
        "",
        f"{m.get('cases')} cases, {m.get('tasks')} tasks on {m.get('jobs')} processes: "
        f"{m.get('wall_s')} s wall",
    ]
    return "\n".join(parts)
