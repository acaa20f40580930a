"""The labeler's settings: every group validates its ranges; optional steps switch off by name."""

from __future__ import annotations

import math
from typing import Any

import pytest

from mocaplabel.core.labeler import Labeler
from mocaplabel.core.labeler.params import (
    STEPS,
    AcquireParams,
    AssignParams,
    IdentifyStepParams,
    LabelerParams,
    PredictParams,
    RecoverParams,
    StructureParams,
    VerifyParams,
)
from mocaplabel.errors import ConfigError, InputError, MocapLabelError

INVALID: list[tuple[type[Any], str, object]] = [
    (PredictParams, "measurement_sd_mm", 0.0),
    (PredictParams, "measurement_sd_mm", -1.0),
    (PredictParams, "measurement_sd_mm", math.nan),
    (PredictParams, "accel_sd_mm_s2", 0.0),
    (PredictParams, "accel_sd_mm_s2", math.inf),
    (PredictParams, "min_sd_mm", -0.1),
    (PredictParams, "jolt_mm_s2", 0.0),
    (PredictParams, "max_sd_mm", 0.0),
    (StructureParams, "partners", 1),
    (StructureParams, "partners", 9),
    (StructureParams, "rigid_sd_mm", 0.0),
    (StructureParams, "memory_s", 0.0),
    (StructureParams, "shape_s", -1.0),
    (StructureParams, "refresh_s", 0.0),
    (AssignParams, "detect_prob", 0.0),
    (AssignParams, "detect_prob", 1.0),
    (AssignParams, "detect_prob", 1.5),
    (AssignParams, "ghost_per_m3", 0.0),
    (AssignParams, "motion_outlier", 0.0),
    (AssignParams, "motion_outlier", 0.6),
    (AssignParams, "body_outlier", 0.0),
    (AssignParams, "body_outlier", 0.51),
    (AssignParams, "body_sd_floor_mm", 0.0),
    (VerifyParams, "link_z", 0.0),
    (VerifyParams, "link_mm", -2.0),
    (StructureParams, "partners", 2),  # a pose needs three partners
    (AcquireParams, "frames", 1),
    (AcquireParams, "rigid_sd_mm", 0.0),
    (RecoverParams, "method", "kalman"),
    (RecoverParams, "predict_s", -0.01),
    (RecoverParams, "predict_s", math.nan),
    (IdentifyStepParams, "every_s", -1.0),
    (IdentifyStepParams, "window_s", 0.0),
]

VALID_EDGES: list[tuple[type[Any], str, object]] = [
    (PredictParams, "min_sd_mm", 0.0),
    (StructureParams, "partners", 3),
    (StructureParams, "partners", 8),
    (AssignParams, "detect_prob", 0.999),
    (AssignParams, "motion_outlier", 0.5),
    (AssignParams, "body_outlier", 0.5),
    (AcquireParams, "frames", 2),
    (RecoverParams, "method", "displacement"),
    (RecoverParams, "predict_s", 0.0),
    (IdentifyStepParams, "every_s", 0.0),
]


@pytest.mark.parametrize(("group", "name", "value"), INVALID)
def test_each_group_rejects_values_out_of_range(group: type[Any], name: str, value: object) -> None:
    """A setting outside its documented range raises InputError naming the setting."""
    with pytest.raises(InputError, match=name):
        group(**{name: value})


@pytest.mark.parametrize(("group", "name", "value"), VALID_EDGES)
def test_each_group_accepts_the_edges_of_its_ranges(
    group: type[Any], name: str, value: object
) -> None:
    """Values on the closed ends of the ranges are accepted and kept."""
    assert getattr(group(**{name: value}), name) == value


def test_defaults_are_valid_and_errors_belong_to_the_tree() -> None:
    """The defaults construct; the validation error is a MocapLabelError."""
    p = LabelerParams()
    assert p.enabled == frozenset(STEPS)
    assert issubclass(InputError, MocapLabelError)
    assert issubclass(ConfigError, MocapLabelError)


def test_at_most_25_settings() -> None:
    """The labeler keeps to at most 25 settings (step switches not counted), one group each."""
    n = LabelerParams().count()
    assert 7 <= n <= 25


def test_without_switches_named_steps_off() -> None:
    """without() drops exactly the named optional steps; the original is unchanged."""
    p = LabelerParams()
    q = p.without("pose", "acquire")
    assert not q.runs("pose")
    assert not q.runs("acquire")
    assert q.runs("verify")
    assert q.runs("identify")
    assert all(p.runs(s) for s in STEPS)
    assert q.without().enabled == q.enabled


def test_without_rejects_unknown_step_names() -> None:
    """A step name that is not one of STEPS is a ConfigError, also through Labeler(without=)."""
    with pytest.raises(ConfigError, match="posee"):
        LabelerParams().without("posee")
    with pytest.raises(ConfigError):
        Labeler(without=["verify", "nonsense"])


def test_enabled_rejects_unknown_steps() -> None:
    """LabelerParams(enabled=...) with an unknown name is an InputError."""
    with pytest.raises(InputError, match="bogus"):
        LabelerParams(enabled=frozenset({"pose", "bogus"}))
