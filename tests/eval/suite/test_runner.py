"""The harness's honesty: the truth scores 1.0, the baseline's suite score is its own score."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.core.registry import BASELINE
from mocaplabel.core.types import FloatArray, FrameResult
from mocaplabel.eval.run import evaluate
from mocaplabel.eval.suite import run_suite
from mocaplabel.eval.suite.cases import Built, Case, build, composition_cases, recording_cases
from mocaplabel.eval.suite.runner import FIRST_FRAME, MODELS, Task, label_scene, run_task, score_run
from mocaplabel.eval.suite.split import Split, load_split
from mocaplabel.sim.scene import Scene


class TruthLabeler:
    """Labels each frame from the scene's ground truth, frame after frame as label() is called."""

    name = "truth"

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.t = 0

    @property
    def labels(self) -> tuple[str, ...]:
        return self.scene.labels

    def start(self, labels: object, first_frame: FloatArray, rate: float) -> None:
        self.t = 0

    def label(self, points: FloatArray) -> FrameResult:
        self.t += 1
        truth = self.scene.frame_truth(self.t)
        assign = np.full(self.scene.n_markers, -1, dtype=np.intp)
        real = np.flatnonzero(truth >= 0)
        assign[truth[real]] = real
        return FrameResult.from_assignment(points, assign)


def _composition(shared: Path) -> tuple[Split, Case, Built]:
    split = load_split()
    case = composition_cases(split, "test", 1, quick=True)[0]
    return split, case, build(case, split, shared)


def test_a_labeler_that_returns_the_truth_scores_one_with_no_ghost(shared_mocap: Path) -> None:
    _, _, built = _composition(shared_mocap)
    scene = built.scene
    assert (scene.point_marker == -1).any()  # the scene has ghosts to get wrong
    results, times = label_scene(scene, TruthLabeler(scene))
    s = score_run(scene, results, times, audit=built.audit)
    assert s.accuracy == 1.0 and s.ghosts_labeled == 0 and s.ghosts > 0
    assert s.never_labeled == () and s.n_errors == 0 and s.first_tenth == s.last_tenth == 1.0
    assert s.acquire_max == 0.0


def test_the_baselines_suite_score_is_its_score_on_the_same_scene(shared_mocap: Path) -> None:
    """The suite scores the closest-point baseline exactly as evaluate() does on the scene."""
    split, case, built = _composition(shared_mocap)
    (row,) = run_task(Task(case, BASELINE, split, str(shared_mocap)))
    direct = evaluate(built.scene, {}, progress=False).run(BASELINE).metrics
    assert row.labeler == BASELINE and row.mode == FIRST_FRAME
    assert row.scores.accuracy == direct.accuracy
    assert (row.scores.ghosts, row.scores.ghosts_labeled) == (
        direct.n_ghosts,
        direct.n_ghost_labeled,
    )
    assert row.scores.n_correct == direct.n_correct and row.scores.n_real == direct.n_real


def test_a_task_runs_the_labeler_from_both_starts_beside_the_baseline(shared_mocap: Path) -> None:
    """The online labeler's task gives the baseline's row, a first-frame row and a model row,
    each with the baseline's times measured in the same process."""
    split = load_split()
    case = next(
        c for c in recording_cases(split, "test", quick=True) if c.name.startswith("hamner")
    )
    rows = run_task(Task(case, "online", split, str(shared_mocap)))
    assert [(r.labeler, r.mode) for r in rows] == [
        (BASELINE, FIRST_FRAME),
        ("online", FIRST_FRAME),
        ("online", MODELS),
    ]
    for r in rows:
        assert r.baseline_time_ms is not None and r.scores.time_median_ms > 0
        assert 0.9 < r.scores.accuracy <= 1.0
    ablated = run_task(Task(case, "online", split, str(shared_mocap), ("twins",)))
    assert ablated[1].without == ("twins",) and ablated[0].without == ()


def test_ablating_a_labeler_without_steps_is_refused(shared_mocap: Path) -> None:
    from mocaplabel.errors import ConfigError

    with pytest.raises(ConfigError, match="no optional step"):
        run_suite(shared_mocap, labelers=[BASELINE], ablate=True, quick=True, compositions=1)
