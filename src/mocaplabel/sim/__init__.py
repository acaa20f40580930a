"""Synthetic subjects and multi-person scene composition with ground truth.

The heavy pieces are imported on first use, so ``import mocaplabel.sim`` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mocaplabel.sim.scene import GHOST, PAD, Scene

if TYPE_CHECKING:
    from mocaplabel.sim.compose import compose
    from mocaplabel.sim.degrade import degrade, occlusion_rate_for
    from mocaplabel.sim.export import export_scene
    from mocaplabel.sim.presets import named_scene, real_scene, scene_names, synthetic_scene
    from mocaplabel.sim.synthetic import synthetic_subject

_LAZY = {
    "compose": "mocaplabel.sim.compose",
    "degrade": "mocaplabel.sim.degrade",
    "occlusion_rate_for": "mocaplabel.sim.degrade",
    "export_scene": "mocaplabel.sim.export",
    "named_scene": "mocaplabel.sim.presets",
    "real_scene": "mocaplabel.sim.presets",
    "scene_names": "mocaplabel.sim.presets",
    "synthetic_scene": "mocaplabel.sim.presets",
    "synthetic_subject": "mocaplabel.sim.synthetic",
}

__all__ = [
    "GHOST",
    "PAD",
    "Scene",
    "compose",
    "degrade",
    "export_scene",
    "named_scene",
    "occlusion_rate_for",
    "real_scene",
    "scene_names",
    "synthetic_scene",
    "synthetic_subject",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mocaplabel.sim' has no attribute {name!r}")
