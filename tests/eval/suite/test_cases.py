"""The suite's scenes: recordings as captured (nothing added) and drawn compositions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocaplabel.errors import ConfigError
from mocaplabel.eval.suite.cases import (
    COMPOSITION_RANGES,
    Case,
    build,
    composition_cases,
    draw_composition,
    recording_cases,
)
from mocaplabel.eval.suite.split import load_split
from mocaplabel.io import read
from mocaplabel.sim.scene import GHOST


def _case(name: str, quick: bool = True) -> Case:
    return next(c for c in recording_cases(load_split(), "all", quick=quick) if c.name == name)


def test_a_recording_as_captured_keeps_its_gaps_and_adds_nothing(shared_mocap: Path) -> None:
    """Every labeled sample with data is emitted exactly as recorded (no noise), every gap stays
    a gap, and the recording's own unlabeled points are its only ghosts."""
    built = build(_case("pig_kick", quick=False), load_split(), shared_mocap)
    rec = read(shared_mocap / "pig_kick.c3d")
    scene = built.scene
    assert scene.n_frames == rec.n_frames and scene.rate == rec.rate
    assert np.array_equal(scene.visible, np.isfinite(rec.positions[:, rec.labeled]).all(axis=2))
    tt, pp = np.nonzero(scene.point_marker >= 0)
    assert np.array_equal(scene.points[tt, pp], scene.truth[tt, scene.point_marker[tt, pp]])
    extra = rec.positions[:, ~rec.labeled]
    n_extra = np.isfinite(extra).all(axis=2).sum()
    assert (scene.point_marker == GHOST).sum() == n_extra > 0
    assert all(label.startswith("pig_kick:") for label in scene.labels)  # named after the file


def test_unlabeled_channels_that_repeat_a_marker_are_not_points(shared_mocap: Path) -> None:
    """HDM05's *0..*2 channels copy labeled markers: they add no ghost."""
    built = build(_case("hdm05_mm_01-02_03_120"), load_split(), shared_mocap)
    assert (built.scene.point_marker == GHOST).sum() == 0


def test_models_come_from_another_take_or_from_the_first_third(shared_mocap: Path) -> None:
    """CMU 85's takes train each other's model and label the whole take; a performer with one
    take is labeled from a model of its first third, on its last two thirds only."""
    split = load_split()
    takes = build(_case("cmu_85_02_jumptwist"), split, shared_mocap)
    assert takes.case.settings["model"] == "other take: cmu_85_12_breakdance.c3d"
    assert takes.model_scene is takes.scene
    one = build(_case("pig_running"), split, shared_mocap)
    assert one.case.settings["model"].startswith("first third")
    assert one.model_scene is not None and one.models is not None
    assert one.model_scene.n_frames == one.scene.n_frames - round(one.scene.n_frames / 3)
    assert one.models[0].markers == tuple(x.split(":")[1] for x in one.scene.labels)


def test_compositions_are_drawn_within_the_ranges_and_the_same_every_time() -> None:
    split = load_split()
    cases = composition_cases(split, "test", 8)
    assert cases == composition_cases(split, "test", 8)  # fixed seeds
    r = COMPOSITION_RANGES
    for k, c in enumerate(cases):
        s = c.settings
        assert c.half == "test" and s["rate"] == r["rates"][k % 4]
        assert r["people"][0] <= len(s["people"]) <= r["people"][1]
        assert (
            r["closest_approach_mm"][0] <= s["closest_approach_mm"] <= r["closest_approach_mm"][1]
        )
        assert r["noise_mm"][0] <= s["noise_mm"] <= r["noise_mm"][1]
        assert r["ghost_rate"][0] <= s["ghost_rate"] <= r["ghost_rate"][1]
        assert any(p["enter_s"] == 0 for p in s["people"])
        assert all(split.half_of(p["file"]) == "test" for p in s["people"])
        performers = [split.performer(p["file"]) for p in s["people"] if not p["mirrored"]]
        assert len(performers) == len(set(performers))  # no one twice, but as a mirrored copy
    with pytest.raises(ConfigError):
        draw_composition(split, "all", 0)


def test_a_composition_hides_late_entrants_in_the_model_scene_only(shared_mocap: Path) -> None:
    """People who enter late are absent from the model start's first seconds; the first-frame
    start has them in its labeled frame. People who leave are gone from both."""
    split = load_split()
    case = next(
        c
        for c in composition_cases(split, "tune", 16, quick=True)
        if any(p["enter_s"] > 0 for p in c.settings["people"])
    )
    built = build(case, split, shared_mocap)
    assert built.model_scene is not None and built.model_scene is not built.scene
    assert built.models is not None
    names = [m.name for m in built.models]
    who = built.scene.marker_subject
    for k, p in enumerate(case.settings["people"]):
        cols = who == built.scene.subjects.index(names[k])
        if p["enter_s"] > 0:
            first = int(p["enter_s"] * case.rate)
            assert not built.model_scene.visible[: first - 1, cols].any()
            assert built.scene.visible[0, cols].any()
        if p["away"] is not None:
            start = round(p["away"][0] * case.rate)
            assert not built.scene.visible[start + 1, cols].any()
            assert not built.model_scene.visible[start + 1, cols].any()
