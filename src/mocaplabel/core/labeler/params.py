"""Every setting of the labeler, grouped by the step that uses it, each validated.

Each group is a frozen dataclass; :class:`LabelerParams` holds one of each. The optional steps
of the per-frame pipeline (:data:`STEPS`) can be switched off by name
(:meth:`LabelerParams.without`), for the accuracy suite's ablation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from mocaplabel.errors import ConfigError, InputError

#: The optional per-frame steps, by name; each is switched off by :meth:`LabelerParams.without`.
STEPS = ("pose", "verify", "acquire", "identify")
#: Recovery methods: a rigid fit of each hidden marker's neighbourhood, or the paper's
#: displacement vectors.
RECOVERY_METHODS = ("rigid", "displacement")


def _check(
    name: str, value: float, lo: float, hi: float = math.inf, *, open_lo: bool = False
) -> None:
    ok = math.isfinite(value) and (value > lo if open_lo else value >= lo) and value <= hi
    if not ok:
        low = f"> {lo:g}" if open_lo else f">= {lo:g}"
        high = f" and <= {hi:g}" if math.isfinite(hi) else ""
        raise InputError(f"{name} must be a number {low}{high}, got {value!r}")


@dataclass(frozen=True)
class PredictParams:
    """Each marker's motion prediction (Eq. 3-4: one constant-velocity Kalman filter each).

    ``measurement_sd_mm``: sd of a measured point about its marker, per axis (mm, > 0; Eq. 4's
    ``R``). ``accel_sd_mm_s2``: sd of the acceleration the filter allows, per axis (mm/s², > 0;
    Eq. 3's ``Q``); from models, the least a model's own is raised to. ``min_sd_mm``: the
    prediction's sd is at least this (mm, >= 0): a filter settled on a calm stretch must still
    admit a jolt. ``jolt_mm_s2``: the acceleration of a strike or an impact (mm/s², > 0): with
    prior probability ``motion_outlier`` (:class:`AssignParams`) a marker moves that much off
    its constant-velocity path, a wide second motion prediction. ``max_sd_mm``: the motion
    prediction of a marker unseen in the last frame is none once it is less sure than this
    (sd, mm, > 0): the marker, unseen while it moved fast or for long, is lost, found again
    only by its body or by identification; the wide predictions (motion and body) have this
    sd.
    """

    measurement_sd_mm: float = 1.0
    accel_sd_mm_s2: float = 6000.0
    min_sd_mm: float = 3.0
    jolt_mm_s2: float = 300000.0
    max_sd_mm: float = 25.0

    def __post_init__(self) -> None:
        _check("measurement_sd_mm", self.measurement_sd_mm, 0.0, open_lo=True)
        _check("accel_sd_mm_s2", self.accel_sd_mm_s2, 0.0, open_lo=True)
        _check("min_sd_mm", self.min_sd_mm, 0.0)
        _check("jolt_mm_s2", self.jolt_mm_s2, 0.0, open_lo=True)
        _check("max_sd_mm", self.max_sd_mm, 0.0, open_lo=True)


@dataclass(frozen=True)
class StructureParams:
    """Each marker's rigid neighbourhood, learned and refined from tracked motion (Eq. 1-2).

    ``partners``: markers of its subject in each marker's neighbourhood (3-8; a pose needs
    three): those whose distance to it varies least. ``rigid_sd_mm``: a partner's distance
    varies by at most this (sd, mm, > 0); a pair is taken to vary this much until frames show
    otherwise (the prior of its variance). ``memory_s``: time constant of the pair statistics
    (seconds of capture, > 0): rigidity is a property of the body, judged over a long stretch
    of motion.
    ``shape_s``: time constant of each neighbourhood's reference shape (seconds, > 0): it
    follows the body.
    ``refresh_s``: neighbourhoods are chosen again this often (seconds, > 0).
    """

    partners: int = 5
    rigid_sd_mm: float = 10.0
    memory_s: float = 10.0
    shape_s: float = 1.0
    refresh_s: float = 0.5

    def __post_init__(self) -> None:
        if not 3 <= self.partners <= 8:
            raise InputError(f"partners must be in 3..8, got {self.partners!r}")
        _check("rigid_sd_mm", self.rigid_sd_mm, 0.0, open_lo=True)
        _check("memory_s", self.memory_s, 0.0, open_lo=True)
        _check("shape_s", self.shape_s, 0.0, open_lo=True)
        _check("refresh_s", self.refresh_s, 0.0, open_lo=True)


@dataclass(frozen=True)
class AssignParams:
    """The frame's one assignment of markers to points (or to "missing"; points to "ghost").

    ``detect_prob``: probability that a marker is seen in a frame (0-1, open). ``ghost_per_m3``:
    expected ghost points per cubic metre per frame (> 0): with ``detect_prob`` it prices a
    point left unlabeled against a marker left missing. ``motion_outlier``, ``body_outlier``:
    prior probability that a marker's motion prediction, or its body's, is wrong (0-0.5): each
    marker's likelihood is a mixture of both predictions fused and of each alone.
    ``body_sd_floor_mm``: a body prediction's sd is at least this (mm, > 0).
    """

    detect_prob: float = 0.97
    ghost_per_m3: float = 100.0
    motion_outlier: float = 0.05
    body_outlier: float = 0.05
    body_sd_floor_mm: float = 1.5

    def __post_init__(self) -> None:
        _check("detect_prob", self.detect_prob, 0.0, 1.0, open_lo=True)
        if self.detect_prob >= 1.0:
            raise InputError(f"detect_prob must be below 1, got {self.detect_prob!r}")
        _check("ghost_per_m3", self.ghost_per_m3, 0.0, open_lo=True)
        _check("motion_outlier", self.motion_outlier, 0.0, 0.5, open_lo=True)
        _check("body_outlier", self.body_outlier, 0.0, 0.5, open_lo=True)
        _check("body_sd_floor_mm", self.body_sd_floor_mm, 0.0, open_lo=True)


@dataclass(frozen=True)
class VerifyParams:
    """Each label against its neighbourhood's pair distances (Eq. 1-2) and its body's pose.

    A label is contradicted, and competes again, when most of its measured links (at least two)
    are off their mean distance by more than ``link_z`` sds and more than ``link_mm`` (> 0
    each), or when its point is as far off where its body's pose puts it (per-axis sds).
    """

    link_z: float = 3.0
    link_mm: float = 8.0

    def __post_init__(self) -> None:
        _check("link_z", self.link_z, 0.0, open_lo=True)
        _check("link_mm", self.link_mm, 0.0, open_lo=True)


@dataclass(frozen=True)
class AcquireParams:
    """Markers never placed, acquired from a point nobody explains that moves with their body.

    ``frames``: frames in a row (>= 2) such a point must keep its distances to at least three
    measured markers of one subject within ``rigid_sd_mm`` (sd, mm, > 0).
    """

    frames: int = 10
    rigid_sd_mm: float = 10.0

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise InputError(f"frames must be at least 2, got {self.frames!r}")
        _check("rigid_sd_mm", self.rigid_sd_mm, 0.0, open_lo=True)


@dataclass(frozen=True)
class RecoverParams:
    """Hidden markers' estimates. ``method``: ``"rigid"`` (the neighbourhood's Kabsch fit) or
    ``"displacement"`` (the paper's displacement vectors). ``predict_s``: a hidden marker with
    no neighbourhood fit is reported at its motion prediction this long (seconds, >= 0)."""

    method: str = "rigid"
    predict_s: float = 0.05

    def __post_init__(self) -> None:
        if self.method not in RECOVERY_METHODS:
            raise InputError(f"method must be one of {RECOVERY_METHODS}, got {self.method!r}")
        _check("predict_s", self.predict_s, 0.0)


@dataclass(frozen=True)
class IdentifyStepParams:
    """Lost markers found from subject models (given, or fitted to the labeler's own tracking).

    ``every_s``: seconds of capture between identification runs while markers are lost (>= 0;
    0: every frame). ``window_s``: from a labeled frame, each subject's own model is fitted
    to a uniform sample of all the frames labeled so far after this many seconds (> 0), and
    again each time the time labeled has doubled.
    """

    every_s: float = 1.0 / 30.0
    window_s: float = 2.0

    def __post_init__(self) -> None:
        _check("every_s", self.every_s, 0.0)
        _check("window_s", self.window_s, 0.0, open_lo=True)


@dataclass(frozen=True)
class LabelerParams:
    """All settings, one group per step; ``enabled``: the optional steps that run."""

    predict: PredictParams = field(default_factory=PredictParams)
    structure: StructureParams = field(default_factory=StructureParams)
    assign: AssignParams = field(default_factory=AssignParams)
    verify: VerifyParams = field(default_factory=VerifyParams)
    acquire: AcquireParams = field(default_factory=AcquireParams)
    recover: RecoverParams = field(default_factory=RecoverParams)
    identify: IdentifyStepParams = field(default_factory=IdentifyStepParams)
    enabled: frozenset[str] = frozenset(STEPS)

    def __post_init__(self) -> None:
        unknown = set(self.enabled) - set(STEPS)
        if unknown:
            raise InputError(f"unknown steps {sorted(unknown)}; the steps are {', '.join(STEPS)}")

    def runs(self, step: str) -> bool:
        return step in self.enabled

    def without(self, *steps: str) -> LabelerParams:
        """These settings with the named optional steps switched off."""
        for step in steps:
            if step not in STEPS:
                raise ConfigError(
                    f"the labeler has no step {step!r}; its steps: {', '.join(STEPS)}"
                )
        return replace(self, enabled=self.enabled - set(steps))

    def count(self) -> int:
        """How many settings there are (the optional steps' switches not counted)."""
        groups = [getattr(self, f.name) for f in fields(self) if f.name != "enabled"]
        return sum(len(fields(g)) for g in groups)
