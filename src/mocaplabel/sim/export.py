"""Write a scene as the files the ``mocaplabel label`` command takes: unlabeled frames plus a
labeled first frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mocaplabel.errors import InputError
from mocaplabel.io.recording import UNLABELED_PREFIX, Recording
from mocaplabel.sim.scene import Scene


def unlabeled_recording(scene: Scene) -> Recording:
    """The emitted points as channels ``*0 .. *M-1`` (M = most points in a frame).

    Channel identity means nothing: frame ``t`` puts its points in the first ``n_points[t]``
    channels in the scene's (shuffled) order; unused channels are missing (residual -1).
    """
    n_channels = max(int(scene.points.shape[1]), 1)
    positions = np.full((scene.n_frames, n_channels, 3), np.nan)
    positions[:, : scene.points.shape[1]] = scene.points
    return Recording(
        labels=tuple(f"{UNLABELED_PREFIX}{i}" for i in range(n_channels)),
        positions=positions,
        rate=scene.rate,
        source="scene (unlabeled)",
    )


def first_frame_recording(scene: Scene) -> Recording:
    """One labeled frame (``Subject:Marker`` channels): the scene's first frame."""
    if scene.n_frames == 0:
        raise InputError("the scene has no frames")
    return Recording(
        labels=scene.labels,
        positions=scene.first_frame()[None],
        rate=scene.rate,
        source="scene (labeled first frame)",
    )


def export_scene(scene: Scene, unlabeled_path: Path | str, first_frame_path: Path | str) -> None:
    """Write the scene's unlabeled frames and its labeled first frame as two C3D files."""
    from mocaplabel.io import write_c3d

    write_c3d(Path(unlabeled_path), unlabeled_recording(scene))
    write_c3d(Path(first_frame_path), first_frame_recording(scene))
