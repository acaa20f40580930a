"""End to end on sim's synthetic scenes: the baseline is perfect when nothing is hard and
clearly worse once people interact (the paper's point, Section IV)."""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

import pytest

from mocaplabel.eval.run import evaluate


@pytest.fixture(scope="module")
def presets() -> ModuleType:
    try:
        return importlib.import_module("mocaplabel.sim.presets")
    except ImportError as exc:
        pytest.skip(f"mocaplabel.sim.presets not available yet: {exc}")


def baseline_accuracy(presets: ModuleType, **kw: Any) -> float:
    scene = presets.synthetic_scene(2, n_frames=480, seed=0, **kw)
    return evaluate(scene, {}, progress=False).run("closest-point").metrics.accuracy


def test_baseline_perfect_without_interaction_occlusion_noise(presets: ModuleType) -> None:
    """No interaction (people 3 m apart), no occlusion, no noise, no ghosts: 100%."""
    clean = {"noise_mm": 0.0, "occlusion_fraction": 0.0, "ghost_rate": 0.0}
    assert baseline_accuracy(presets, closest_approach_mm=3000.0, **clean) == 1.0


def test_baseline_clearly_worse_with_interaction(presets: ModuleType) -> None:
    """With the usual noise, occlusion and ghosts, people passing within 100 mm cost the
    baseline several points of accuracy compared with the same scene kept 3 m apart."""
    apart = baseline_accuracy(presets, closest_approach_mm=3000.0)
    close = baseline_accuracy(presets, closest_approach_mm=100.0)
    assert close < 0.9
    assert close < apart - 0.03
