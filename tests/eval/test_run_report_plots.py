"""Evaluation runs, the report (table, JSON) and the Fig. 6 / Fig. 8 plots, on hand-made scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.text import Annotation

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.types import FloatArray, FrameResult
from mocaplabel.errors import InputError
from mocaplabel.eval.plots import (
    figure_accuracy_vs_rate,
    figure_recovery_vs_gap,
    plot_accuracy_vs_rate,
    plot_recovery_vs_gap,
)
from mocaplabel.eval.report import COLUMNS, SCHEMA, format_table, to_json
from mocaplabel.eval.run import EvalReport, evaluate, evaluate_rates
from mocaplabel.eval.toy import random_walk_scene, scene_from_truth
from mocaplabel.sim.scene import Scene

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def hold_labeler() -> ClosestPointLabeler:
    """The baseline that also reports unassigned markers recovered at their last position."""
    return ClosestPointLabeler(report_last=True)


def occluded_scene(k: int = 1) -> Scene:
    """Two slow subjects with hidden bursts of different lengths, down-sampled by ``k``."""
    scene = random_walk_scene(2, 6, n_frames=240, speed_mm_s=200.0, ghost_rate=0.5, seed=4)
    visible = np.ones((scene.n_frames, scene.n_markers), dtype=bool)
    for m, (start, length) in enumerate([(20, 3), (50, 8), (90, 15), (150, 30)]):
        visible[start : start + length, m] = False
    truth = scene.truth[::k]
    ghosts = [np.zeros((0, 3))] * len(truth)
    return scene_from_truth(
        scene.labels, truth, rate=scene.rate / k, visible=visible[::k], ghosts=ghosts, seed=k
    )


def test_evaluate_adds_baseline_and_times_every_frame() -> None:
    """Every labeler runs on frames 1..T-1, timed; the baseline runs beside, cost ratio 1."""
    scene = occluded_scene()
    report = evaluate(scene, {"hold": hold_labeler}, progress=False)
    assert report.labelers == ("closest-point", "hold")
    base, hold = report.run("closest-point"), report.run("hold")
    assert base.metrics.n_frames == scene.n_frames - 1 == base.times_ms.size
    assert base.cost_ratio == pytest.approx(1.0)
    assert hold.cost_ratio is not None and hold.cost_ratio > 0
    assert base.time_median_ms > 0 and base.time_p99_ms >= base.time_median_ms
    assert base.metrics.accuracy == 1.0  # slow, well apart, no noise
    assert base.metrics.n_recovered == 0 and hold.metrics.n_recovered == hold.metrics.n_hidden


def test_evaluate_rates_gives_one_run_per_labeler_and_rate() -> None:
    """Accuracy vs frame rate: runs at 120, 60 and 30 Hz for each labeler."""
    report = evaluate_rates(occluded_scene, (1, 2, 4), {"hold": hold_labeler}, progress=False)
    assert report.rates == (120.0, 60.0, 30.0)
    assert len(report.runs) == 6
    assert [r.downsample for r in report.runs if r.labeler == "hold"] == [1, 2, 4]
    with pytest.raises(InputError):
        evaluate_rates(occluded_scene, (0,), progress=False)


def test_evaluate_rejects_one_frame_scene() -> None:
    """A scene must have a frame to start from and at least one to label."""
    scene = scene_from_truth(["S:a"], np.zeros((1, 1, 3)))
    with pytest.raises(InputError):
        evaluate(scene, {}, progress=False)


def test_labeler_body_scale_is_used() -> None:
    """A labeler exposing body_scale() gets its recovery error scaled by it."""

    class Scaled(ClosestPointLabeler):
        def body_scale(self) -> FloatArray:
            return np.full(len(self.labels), 1000.0)

    scene = occluded_scene()
    report = evaluate(scene, {"scaled": lambda: Scaled(report_last=True)}, progress=False)
    m = report.run("scaled").metrics
    np.testing.assert_allclose(m.recovery_error_rel, m.recovery_error_mm / 1000.0)
    assert m.body_scale_source == "labeler rigid bodies"


def test_json_round_trips_and_is_plain() -> None:
    """to_json gives plain Python values that survive json.dumps/loads unchanged (no NaN)."""
    report = evaluate_rates(occluded_scene, (1, 2), {"hold": hold_labeler}, progress=False)
    doc = to_json(report)
    text = json.dumps(doc, allow_nan=False)
    assert json.loads(text) == doc
    assert doc["schema"] == SCHEMA
    run = doc["runs"][1]
    assert run["labeler"] == "hold" and run["rate_hz"] == 120.0
    assert isinstance(run["counts"]["real"], int) and isinstance(run["accuracy"], float)
    assert len(run["per_frame"]["accuracy"]) == run["frames"]
    assert doc["runs"][0]["recovery"]["median_mm"] is None  # baseline recovers nothing
    assert run["recovery"]["by_gap"]["n"]


def test_table_has_a_row_per_labeler_and_rate() -> None:
    """The terminal table: header, rule, one aligned row per run, notes."""
    report = evaluate_rates(occluded_scene, (1, 2), {"hold": hold_labeler}, progress=False)
    lines = format_table(report).splitlines()
    assert lines[0].split()[:3] == list(COLUMNS[:3])
    rows = [ln for ln in lines[2:6]]
    assert [r.split()[:2] for r in rows] == [
        ["closest-point", "120"],
        ["hold", "120"],
        ["closest-point", "60"],
        ["hold", "60"],
    ]
    assert "100.00" in rows[0]


def test_plots_write_png_files(tmp_path: Path) -> None:
    """Both figures are written as non-empty PNGs, creating the folder."""
    report = evaluate_rates(occluded_scene, (1, 2, 4), {"hold": hold_labeler}, progress=False)
    fig6 = plot_accuracy_vs_rate(report, tmp_path / "out" / "fig6.png")
    fig8 = plot_recovery_vs_gap(report, tmp_path / "out" / "fig8.png")
    for path in (fig6, fig8):
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000


def test_figures_name_the_scene_and_keep_their_lines_apart() -> None:
    """Fig. 6: each labeler its own dash and marker, and its values on its own side of the
    points; Fig. 8: relative error and, beside it, millimetres; both titles name the scene."""
    labelers = {"hold": hold_labeler, "hold too": hold_labeler}
    report = evaluate_rates(occluded_scene, (1, 2), labelers, progress=False, scene_name="toy")
    fig6 = figure_accuracy_vs_rate(report)
    (ax,) = fig6.axes
    assert ax.get_title().startswith("Labeling accuracy vs frame rate: toy")
    lines = [line for line in ax.get_lines() if line.get_label() in labelers]
    assert len(lines) == 2
    assert len({(line.get_linestyle(), line.get_marker()) for line in lines}) == 2
    # the same accuracy at the same rate (the baseline too): value labels do not sit on each other
    offsets = {text.xyann[1] for text in ax.texts if isinstance(text, Annotation)}
    assert len(offsets) == len(report.labelers) == 3
    assert lines[0].get_color() != lines[1].get_color()
    fig8 = figure_recovery_vs_gap(report)
    rel, mm = fig8.axes[:2]
    assert "largest pair distance" in rel.get_ylabel() and mm.get_ylabel().endswith("(mm)")
    assert fig8.get_suptitle().endswith(": toy (2 subjects)")
    drawn = [line for line in mm.get_lines() if "median" in str(line.get_label())]
    assert drawn and all(np.nanmax(line.get_ydata()) > 1.0 for line in drawn)  # mm, not ratio
    colours = [[line.get_color() for line in a.get_lines() if "median" in str(line.get_label())]
               for a in (rel, mm)]  # fmt: skip
    assert colours[0] == colours[1]  # a labeler has one colour in both panels


def test_recovery_plot_without_recovered_markers(tmp_path: Path) -> None:
    """A report where nothing was recovered still gives a readable (noted) figure."""
    report = evaluate(occluded_scene(), {}, progress=False)
    path = plot_recovery_vs_gap(report, tmp_path / "fig8.png")
    assert path.read_bytes().startswith(PNG_MAGIC)


def test_empty_report_plots(tmp_path: Path) -> None:
    """An empty report does not crash the plotting."""
    report = EvalReport(runs=())
    assert plot_accuracy_vs_rate(report, tmp_path / "a.png").stat().st_size > 0


def test_wrong_labeler_output_is_reported() -> None:
    """A labeler returning results for the wrong number of markers is an InputError."""

    class Broken(ClosestPointLabeler):
        def label(self, points: FloatArray) -> FrameResult:
            return FrameResult.from_assignment(points, np.array([-1]))

    with pytest.raises(InputError):
        evaluate(occluded_scene(), {"broken": Broken}, progress=False)
