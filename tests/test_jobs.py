"""Offline jobs: labeling an exported scene file to a labeled C3D, and training structure."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.core.registry import make_labeler
from mocaplabel.core.structure import ClusterParams
from mocaplabel.errors import ConfigError, FileFormatError, InputError
from mocaplabel.io import Recording, read, write_c3d
from mocaplabel.jobs import (
    LabelSummary,
    format_label_summary,
    format_train_summary,
    label_file,
    make_job_labeler,
    plot_deviation_matrix,
    train_structure,
)
from mocaplabel.sim.export import export_scene, first_frame_recording
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene
from tests.conftest import require_shared

N_FRAMES = 400


@dataclass(frozen=True)
class Exported:
    scene: Scene
    unlabeled: Path
    first: Path
    folder: Path


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    folder = tmp_path_factory.mktemp("scene")
    scene = synthetic_scene(2, n_frames=N_FRAMES, seed=0)
    export_scene(scene, folder / "take.c3d", folder / "first.c3d")
    return Exported(scene, folder / "take.c3d", folder / "first.c3d", folder)


@pytest.fixture(scope="module")
def labeled_online(exported: Exported) -> tuple[LabelSummary, Recording]:
    out = exported.folder / "online.c3d"
    summary = label_file(exported.unlabeled, exported.first, out, labeler=make_labeler("online"))
    return summary, read(out)


@pytest.fixture(scope="module")
def labeled_baseline(exported: Exported) -> tuple[LabelSummary, Recording]:
    out = exported.folder / "baseline.c3d"
    labeler = make_labeler("closest-point")
    summary = label_file(exported.unlabeled, exported.first, out, labeler=labeler)
    return summary, read(out)


def _correct_fraction(scene: Scene, rec: Recording) -> float:
    """Fraction of the scene's visible marker samples that the output gives as measured within
    5 mm of the truth."""
    idx = [rec.labels.index(label) for label in scene.labels]
    pos, res = rec.positions[:, idx], rec.residuals[:, idx]
    err = np.linalg.norm(pos - scene.truth, axis=2)
    good = scene.visible & (res > 0) & (err <= 5.0)
    return float(good.sum() / scene.visible.sum())


def _check_channels_and_residuals(scene: Scene, rec: Recording, summary: LabelSummary) -> None:
    labeled = [x for x in rec.labels if not x.startswith("*")]
    unlabeled = [x for x in rec.labels if x.startswith("*")]
    assert labeled == list(scene.labels)
    assert unlabeled == [f"*{k}" for k in range(len(unlabeled))]
    assert rec.labels == tuple(labeled + unlabeled)
    assert rec.n_frames == scene.n_frames and rec.rate == scene.rate
    finite = np.asarray(np.isfinite(rec.positions).all(axis=2), dtype=bool)
    missing = rec.residuals == -1
    assert np.array_equal(missing, ~finite)  # missing == -1 exactly where NaN
    assert ((rec.residuals > 0) | (rec.residuals == 0) | missing).all()
    n = len(scene.labels)
    res = rec.residuals[:, :n]
    assert summary.measured == int((res > 0).sum())
    assert summary.recovered == int((res == 0).sum())
    assert summary.missing == int((res == -1).sum())
    assert summary.frames == scene.n_frames and summary.markers == n
    # every emitted point is either a measured marker or an unlabeled channel, never both
    n_points = int(scene.n_points.sum())
    assert summary.measured + summary.unlabeled == n_points
    assert int(finite[:, n:].sum()) == summary.unlabeled


def test_online_label_file_output_channels_residuals_and_accuracy(
    exported: Exported, labeled_online: tuple[LabelSummary, Recording]
) -> None:
    """Labeling an exported scene with the online labeler writes one channel per scene label
    plus *N channels, honours the C3D residual conventions, and labels >= 95 % of visible
    samples within 5 mm of the truth; frame 0 is the labeled first frame."""
    summary, rec = labeled_online
    _check_channels_and_residuals(exported.scene, rec, summary)
    assert summary.labeler == "online"
    assert summary.first_frame_matched == summary.first_frame_labeled
    assert _correct_fraction(exported.scene, rec) >= 0.95
    first = exported.scene.first_frame()
    n = len(exported.scene.labels)
    np.testing.assert_allclose(rec.positions[0, :n], first, atol=1e-3)
    assert summary.recovered > 0  # the online labeler fills occlusions
    assert summary.label_fps > 0 and summary.wall_seconds >= summary.label_seconds


def test_baseline_label_file_is_consistent_and_online_beats_it(
    exported: Exported,
    labeled_online: tuple[LabelSummary, Recording],
    labeled_baseline: tuple[LabelSummary, Recording],
) -> None:
    """The closest-point baseline's output follows the same conventions (never recovers) and
    is correct for a majority of samples, but less often than the online labeler."""
    summary, rec = labeled_baseline
    _check_channels_and_residuals(exported.scene, rec, summary)
    assert summary.recovered == 0
    base = _correct_fraction(exported.scene, rec)
    assert base >= 0.6
    assert _correct_fraction(exported.scene, labeled_online[1]) > base


def test_unlabeled_channels_keep_stable_ids(
    labeled_baseline: tuple[LabelSummary, Recording],
) -> None:
    """A *k channel present in consecutive frames moves little (points are continued by
    nearest neighbour, not re-packed each frame), and K is the most unlabeled points of a frame."""
    summary, rec = labeled_baseline
    star = np.array([x.startswith("*") for x in rec.labels])
    pos = rec.positions[:, star]
    step = np.linalg.norm(np.diff(pos, axis=0), axis=2)
    both = np.isfinite(step)
    assert both.any()
    assert float(np.median(step[both])) < 20.0
    per_frame = np.isfinite(pos).all(axis=2).sum(axis=1)
    assert summary.unlabeled_channels == star.sum() == per_frame.max()


def test_summary_text_names_the_counts(labeled_online: tuple[LabelSummary, Recording]) -> None:
    """The printed summary gives frames, markers, measured %, recovered, missing, unlabeled and
    both speeds."""
    summary, _ = labeled_online
    text = format_label_summary(summary)
    for word in ("frames", "markers", "measured", "recovered", "missing", "unlabeled", "/s"):
        assert word in text
    assert f"{100 * summary.measured_fraction:.1f} %" in text


def test_first_frame_file_with_extra_frames_and_unlabeled_channels(
    exported: Exported, tmp_path: Path
) -> None:
    """Only the first frame of the labeled file is used and its *N channels are ignored; a
    marker moved out of tolerance starts absent instead of failing the match."""
    first = first_frame_recording(exported.scene)
    pos = np.repeat(first.positions, 3, axis=0)
    pos[1:] += 500.0  # later frames are nonsense: must be ignored
    pos[0, 0] += 50.0  # one marker out of tolerance
    extra = np.full((3, 1, 3), 1.0e4)
    rec = Recording((*first.labels, "*0"), np.concatenate([pos, extra], axis=1), first.rate)
    write_c3d(tmp_path / "first3.c3d", rec)
    summary = label_file(
        exported.unlabeled,
        tmp_path / "first3.c3d",
        tmp_path / "out.c3d",
        labeler=make_labeler("closest-point"),
    )
    assert summary.markers == len(first.labels)
    assert summary.first_frame_matched == summary.first_frame_labeled - 1
    out = read(tmp_path / "out.c3d")
    assert out.residuals[0, 0] == -1 and np.isnan(out.positions[0, 0]).all()


def test_first_frame_that_does_not_match_raises_input_error(
    exported: Exported, tmp_path: Path
) -> None:
    """A labeled first frame from another take (points far from the input's) raises InputError
    saying the files do not belong together, with the numbers; no output is written."""
    first = first_frame_recording(exported.scene)
    moved = Recording(first.labels, first.positions + 300.0, first.rate)
    write_c3d(tmp_path / "other.c3d", moved)
    with pytest.raises(InputError, match=r"do not belong together: only 0 of the 90"):
        label_file(
            exported.unlabeled,
            tmp_path / "other.c3d",
            tmp_path / "out.c3d",
            labeler=make_labeler("online"),
        )
    assert not (tmp_path / "out.c3d").exists()


def test_missing_and_damaged_files_raise_file_format_error_naming_them(
    exported: Exported, tmp_path: Path
) -> None:
    """A missing input, a damaged first-frame file, or an unwritable output raise
    FileFormatError naming the file."""
    labeler = make_labeler("closest-point")
    missing = tmp_path / "nope.c3d"
    with pytest.raises(FileFormatError, match=r"nope\.c3d"):
        label_file(missing, exported.first, tmp_path / "o.c3d", labeler=labeler)
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file")
    with pytest.raises(FileFormatError, match=r"bad\.c3d"):
        label_file(exported.unlabeled, bad, tmp_path / "o.c3d", labeler=labeler)
    with pytest.raises(FileFormatError, match="no-dir"):
        label_file(exported.unlabeled, exported.first, tmp_path / "no-dir" / "o.c3d",
                   labeler=labeler)  # fmt: skip


def test_make_job_labeler_train_frames() -> None:
    """--train-frames builds the online labeler with that training window; asking it of the
    baseline is a configuration error."""
    labeler = make_job_labeler("online", train_frames=30)
    assert labeler.name == "online"
    assert labeler.params.train_frames == 30  # type: ignore[attr-defined]
    assert make_job_labeler("closest-point").name == "closest-point"
    with pytest.raises(ConfigError, match="train-frames"):
        make_job_labeler("closest-point", train_frames=30)
    with pytest.raises(ConfigError, match="unknown labeler"):
        make_job_labeler("nope")


def test_train_structure_on_synthetic_recording_covers_every_marker(
    labeled_online: tuple[LabelSummary, Recording], exported: Exported
) -> None:
    """Training on a labeled synthetic recording gives, per subject, rigid bodies that together
    cover every marker (none untracked), each rigid (small max deviation) and of 3-6 markers."""
    path = exported.folder / "online.c3d"  # written by labeled_online; *N channels are ignored
    summary = train_structure(path, frames=(0, 100))
    assert [s.name for s in summary.subjects] == list(exported.scene.subjects)
    assert summary.frames == 100
    for s in summary.subjects:
        covered = {m for body in s.bodies for m in body.markers}
        assert covered == set(s.markers)
        assert not s.untracked
        for body in s.bodies:
            assert 3 <= len(body.markers) <= 6
            assert body.max_sd_mm <= 2 * summary.params.rigid_sd_mm
            assert 0 < body.max_distance_mm < 1000
    one = train_structure(path, subject="Ben", params=ClusterParams(max_size=4))
    assert [s.name for s in one.subjects] == ["Ben"] and one.frames == 50
    assert all(len(b.markers) <= 4 for b in one.subjects[0].bodies)
    with pytest.raises(InputError, match="no subject 'Zed'"):
        train_structure(path, subject="Zed")
    with pytest.raises(InputError, match="frame range"):
        train_structure(path, frames=(5000, None))


def test_plot_deviation_matrix_writes_png(
    labeled_online: tuple[LabelSummary, Recording], exported: Exported, tmp_path: Path
) -> None:
    """The Fig. 3 plot of one subject's deviation matrix is written as a PNG; with several
    subjects and none chosen it asks for one."""
    summary = train_structure(exported.folder / "online.c3d")
    out = plot_deviation_matrix(summary, "Ada", tmp_path / "fig3.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="choose a subject"):
        plot_deviation_matrix(summary, None, tmp_path / "x.png")


def test_train_structure_on_real_recording(tmp_path: Path) -> None:
    """On the real CMU punch recording the first 50 frames give rigid bodies for its subject,
    and the report lists them."""
    path = require_shared() / "cmu_02_05_punch_strike.c3d"
    if not path.exists():
        pytest.skip(f"{path} not found")
    summary = train_structure(path)
    assert len(summary.subjects) == 1
    s = summary.subjects[0]
    assert len(s.bodies) >= 5
    covered = {m for body in s.bodies for m in body.markers} | set(s.untracked)
    assert covered == set(s.markers)
    text = format_train_summary(summary)
    assert s.name in text and "body  0" in text and "untracked" in text
    plot_deviation_matrix(summary, None, tmp_path / "cmu.png")
    assert (tmp_path / "cmu.png").stat().st_size > 1000
