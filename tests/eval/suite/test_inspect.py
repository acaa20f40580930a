"""Inspecting one case: the report names the markers that went wrong, how and from when."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.core.types import FrameResult
from mocaplabel.errors import ConfigError
from mocaplabel.eval.suite.cases import build, composition_cases
from mocaplabel.eval.suite.inspect import main, report
from mocaplabel.eval.suite.split import load_split


def test_the_report_names_a_swap_and_where_it_began(shared_mocap: Path) -> None:
    split = load_split()
    case = composition_cases(split, "tune", 1, quick=True)[0]
    scene = build(case, split, shared_mocap).scene
    a, b = 0, 1  # two markers of the first subject, swapped from frame 50 on
    results = []
    for t in range(1, scene.n_frames):
        truth = scene.frame_truth(t)
        assign = np.full(scene.n_markers, -1, dtype=np.intp)
        real = np.flatnonzero(truth >= 0)
        assign[truth[real]] = real
        if t >= 50:
            assign[[a, b]] = assign[[b, a]]
        results.append(FrameResult.from_assignment(scene.frame(t), assign))
    text = report(scene, results, scene.labels)
    swapped = [line for line in text.splitlines() if line.strip().startswith(scene.labels[a])]
    assert swapped and f"own from 50 {scene.labels[b]}" in swapped[0]
    assert "accuracy" in text.splitlines()[-1]


def test_a_case_of_the_test_half_needs_to_be_asked_for(shared_mocap: Path) -> None:
    name = composition_cases(load_split(), "test", 1, quick=True)[0].name
    with pytest.raises(ConfigError, match="needs --test"):
        main([name, "--data", str(shared_mocap)])
