"""Export: the unlabeled C3D and the labeled first frame read back with mocaplabel.io."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from mocaplabel.io.recording import Recording
from mocaplabel.sim.export import export_scene, first_frame_recording, unlabeled_recording
from mocaplabel.sim.presets import synthetic_scene


def _read() -> Callable[[Path], Recording]:
    try:
        from mocaplabel.io import read
    except ImportError as exc:  # pragma: no cover - only before mocaplabel.io exists
        pytest.skip(f"mocaplabel.io is not importable yet ({exc})")
    return read


def test_recordings_built_for_export() -> None:
    """Unlabeled channels *0..*M-1 carry each frame's points; the first frame is labeled."""
    scene = synthetic_scene(2, n_frames=300, ghost_rate=3.0)
    un = unlabeled_recording(scene)
    assert un.labels == tuple(f"*{i}" for i in range(scene.points.shape[1]))
    assert not un.labeled.any()
    assert np.array_equal(un.positions, scene.points, equal_nan=True)
    assert ((un.residuals > 0) == np.isfinite(scene.points).all(axis=2)).all()
    assert (un.residuals[~np.isfinite(scene.points).all(axis=2)] == -1).all()
    first = first_frame_recording(scene)
    assert first.n_frames == 1 and first.labels == scene.labels
    assert np.array_equal(first.positions[0], scene.first_frame(), equal_nan=True)


def test_export_scene_round_trips(tmp_path: Path) -> None:
    """export_scene writes two C3D files that mocaplabel.io.read reads back."""
    read = _read()
    scene = synthetic_scene(2, n_frames=300, ghost_rate=3.0)
    un_path, first_path = tmp_path / "unlabeled.c3d", tmp_path / "first.c3d"
    export_scene(scene, un_path, first_path)
    un = read(un_path)
    assert un.n_frames == scene.n_frames and un.rate == pytest.approx(scene.rate)
    assert un.n_points == scene.points.shape[1]
    assert np.allclose(un.positions, scene.points, atol=1e-3, equal_nan=True)
    first = read(first_path)
    assert first.n_frames == 1 and first.labels == scene.labels
    assert np.allclose(first.positions[0], scene.first_frame(), atol=1e-3)
