"""The labeler registry: labelers by name, and optional steps switched off by name."""

from __future__ import annotations

import pytest

from mocaplabel.core.online import STEPS, OnlineLabeler, OnlineParams
from mocaplabel.core.registry import BASELINE, labeler_names, labeler_steps, make_labeler
from mocaplabel.errors import ConfigError


def test_every_registered_labeler_is_made_by_name() -> None:
    for name in labeler_names():
        assert make_labeler(name).name == name


def test_a_step_switched_off_by_name_changes_only_its_settings() -> None:
    """without=("twins",) gives the default settings but the twins step's."""
    lab = make_labeler("online", without=("twins", "refit"))
    assert isinstance(lab, OnlineLabeler)
    expected = OnlineParams(twin_mm=0.0, refit_times=0)
    assert lab.params == expected
    assert labeler_steps("online") == tuple(STEPS) and "twins" in STEPS


def test_every_step_of_the_online_labeler_can_be_switched_off() -> None:
    for step in STEPS:
        params = OnlineParams().without(step)
        assert params != OnlineParams(), step


def test_unknown_steps_are_refused_with_the_valid_names() -> None:
    with pytest.raises(ConfigError, match="has no step 'nope'; its steps: repair, rescue"):
        make_labeler("online", without=["nope"])
    with pytest.raises(ConfigError, match="'closest-point' has no step 'x'; it has no optional"):
        make_labeler(BASELINE, without=["x"])
    with pytest.raises(ConfigError, match="unknown labeler 'moon'"):
        make_labeler("moon")
