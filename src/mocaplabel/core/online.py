"""The online labeler: Yu, Li & Deng (2007) Section III, complete, with our improvements.

Per frame (after the bootstrap):

1. Motion model (Eq. 3-4): every marker's Kalman filter predicts; the frame's points within the
   Mahalanobis gate are its candidates, best ``K`` kept.
2. Algorithm 1 (:mod:`mocaplabel.core.fitting`): all rigid bodies are fitted by exhaustive
   search scored with Eq. 5, the best body fixed first, its points removed from the others.
3. Recovery (Section III-C, :mod:`mocaplabel.core.recovery`): a marker left without a point is
   estimated from its body's visible markers — by a rigid (Kabsch) fit of the body's recent shape
   where three or more are visible (default), else the paper's displacement vectors.
4. Update: ``D`` and ``A`` over a sliding window (Eq. 1-2); Kalman filters with the measured
   markers (recovered ones as weaker pseudo-measurements, so the gate stays on the body).

Bootstrap as in the paper: start from a labeled first frame, track the first ``train_frames``
frames by closest point, then train the structure and motion models from them. The clustering is
validated against the labeled frame; a window that fails is reported (logged and kept in
:attr:`OnlineLabeler.training_report_`) and training waits for the next window.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from mocaplabel.core.background import Identifier, IdentifyJob, follow_points
from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.fitting import BodySet, FitParams, cap_candidates, fit_rigid_bodies
from mocaplabel.core.motion import KalmanBank, learn_process_noise
from mocaplabel.core.recovery import kabsch, recover_displacement, recover_rigid
from mocaplabel.core.structure import (
    ClusterParams,
    SlidingPairStats,
    TrainingReport,
    cluster_rigid_bodies,
    pair_distance_stats,
    train_bodies,
    validate_bodies,
)
from mocaplabel.core.types import (
    FloatArray,
    FrameResult,
    IntArray,
    check_points,
)
from mocaplabel.errors import ConfigError, InputError, LabelingError, MocapLabelError

if TYPE_CHECKING:  # identify.py and model.py build on this module's types: imported where used
    from mocaplabel.core.identify import IdentifyParams
    from mocaplabel.core.model import SubjectModel

log = logging.getLogger("mocaplabel.core.online")

RECOVERY_METHODS = ("rigid", "displacement")

#: The optional steps of the per-frame pipeline, by the name that switches each off
#: (``OnlineParams.without``, ``--without``), and the settings that do it.
STEPS: dict[str, dict[str, object]] = {
    "repair": {"repair_far_chi2": 0.0},
    "rescue": {"rescue_chi2": 0.0},
    "second_pass": {"second_gate_chi2": 0.0},
    "identify": {"reacquire": False},
    "consistency": {"suspect_frames": 0},
    "orphans": {"orphan_frames": 0},
    "unswap": {"unswap": False},
    "joint_unswap": {"unswap_joint": False},
    "contradicted": {"rescue_link_mm": 0.0},
    "twins": {"twin_mm": 0.0},
    "near_points": {"near_margin": 0.0},
    "claim": {"claim_mm": 0.0},
    "body_gate": {"body_gate_mm": 0.0},
    "reacquire_bodies": {"reacquire_bodies": False},
    "noise_adaptation": {"noise_adaptation": 0.0},
    "refit": {"refit_times": 0},
}


@dataclass(frozen=True)
class OnlineParams:
    """Hyperparameters of the online labeler (defaults are what `mocaplabel label` uses).

    ``train_frames``: closest-point frames the models are trained on (the paper's 50), at most
    ``train_max_seconds`` of them (0: no cap; 0.84 s keeps 50 at 60 and 120 Hz and makes 25 at
    30 Hz, where closest point errs sooner: CMU/HDM05 89.3 → 93.0 %, vicon53 61.1 → 64.5 %,
    clouthier62 82.3 → 82.6 %). ``window``: frames of the sliding window of Eq. 1-2 (default:
    the training frames).
    ``candidates``: ``K``, the best candidates kept per marker. ``gate_chi2``: squared
    Mahalanobis gate (3 degrees of freedom). ``measurement_sd_mm``: ``R`` of Eq. 4.
    ``recovered_sd_mm``: ``R`` for recovered positions fed back to the filters.
    ``sd_floor_mm``: smallest ``A`` used in Eq. 5 (a perfectly rigid pair still has noise).
    ``accel_floor``: smallest acceleration deviation (mm/s²) learned from the training window;
    ``accel_inflation``: factor on the learned acceleration variance (and on a model's).
    A calm training second teaches a kicking leg almost no acceleration; at 30 Hz its filters
    then lost it at every kick (CMU/HDM05, first-frame start, six seeds at 30 Hz: floor 2000 /
    4000 / 6000 / 8000 mm/s² 97.27 / 97.63 / 98.24 / 98.02 %, ghosts labeled 2.14 / 2.40 /
    2.83 / 3.46 %; at 60 and 120 Hz ``min_innovation_sd_mm`` is the larger gate and nothing
    changes). ``model_accel_floor``: the same for filters started from subject models, whose
    noise comes from whole takes (6000 there made a synthetic model start at 30 Hz swap a pair
    for good, seed 1: 99.99 → 99.15 %; CMU/HDM05 99.21 → 99.28 %).
    ``recovery``: ``"rigid"`` or ``"displacement"``. ``predict_frames``: frames a marker with no
    visible body-mate is still reported from its Kalman prediction. ``velocity_decay``:
    per-frame velocity factor of unseen markers. ``validate_z``: first-frame validation
    threshold (deviations).
    ``max_training_windows``: windows tried before training accepts a flagged one.
    ``bootstrap_gate_mm``: gate of the closest-point bootstrap; ``bootstrap_predict``: match
    to each marker's constant-velocity prediction instead of its last position.
    ``repair_far_chi2``, ``repair_near_chi2``: after Algorithm 1, a marker holding a point outside
    ``m² > far`` gives it up for a free point inside ``m² < near`` of its prediction (0
    disables; see :func:`_repair`).
    ``body_gate_mm``: a marker still without a point whose body has three or more measured
    markers takes the free point within this distance of its Kabsch estimate (0 disables): a
    hand that outran its filter is found from the markers of its body that did not.
    ``rescue_chi2``: markers Algorithm 1 leaves unassigned take an unclaimed point within this
    squared Mahalanobis distance (0 disables); after the trading steps a rescued marker that
    every measured body-mate contradicts, by more than ``rescue_link_mm`` and ``rescue_link_z``
    deviations, loses its point again unless that point persists from the last frame
    (``rescue_link_mm`` = 0 disables the test; see :meth:`OnlineLabeler._drop_contradicted`).
    ``min_innovation_sd_mm``: floor of the gate's
    innovation deviation, so a filter that converged on a calm stretch still admits a jolt.
    ``recovered_growth``: how fast the ``R`` of a fed-back recovered position grows with the frames
    the marker has been unseen (``R = recovered_sd² (1 + growth · unseen)²``).
    ``template_from_recovered``: let recovered positions refresh a body's recent shape (off: a
    wrong recovery would otherwise become the shape the next recovery copies).
    ``noise_adaptation``: rate ``β`` of the innovation-matching adaptation of each marker's process
    noise (0 disables); ``nis_clip`` caps one frame's normalised innovation; ``q_max`` (mm²/s⁴)
    caps the adapted acceleration variance.
    ``reacquire``: look for lost markers with :func:`~mocaplabel.core.identify.identify` (from
    the subject models, or from models fitted to the training window); a marker is lost when
    its filter never started or it has been unseen for ``reacquire_s`` seconds of capture.
    ``identify_every_s``: seconds of capture between identification runs while some subject is
    tracked. Both are rounded to whole frames, at least one, so they mean the same time at any
    frame rate: 1/12 s is 10 frames at 120 Hz, 5 at 60 Hz, 2 at 30 Hz; 1/60 s is every second
    frame at 120 Hz and every frame at 60 Hz and below, so identification costs the same per
    second of capture at any rate (CMU/HDM05, mean of three seeds, at 60 / 30 Hz: 10 frames and
    every second frame 98.92 / 96.53 %, these 99.20 / 96.67 %) (a
    subject that lost ``reidentify_fraction`` of its markers is looked for every frame, afresh:
    its remaining labels are replaced when identification finds ``reidentify_min_markers``;
    lost counts the stale markers, or with ``reidentify_free`` the markers without a point this
    frame if more: a subject that outran its filters in a fast move takes a few wrong points
    and sees its markers come and go, so few stay unseen for ``reacquire_s``;
    when the subject still has at least half its markers labeled, a finding whose points lie a
    median of more than ``reidentify_near_mm`` from the points those markers hold is refused:
    it is a look-alike, another instance of the same person; at most ``reidentify_per_frame``
    subjects are identified afresh in one frame, those waiting longest first, 0: no limit).
    ``reacquire_bodies``: a marker none of whose bodies has a point this frame (a hand that outran
    its filters with all its body-mates) is looked for at once, and taken only within
    ``reacquire_near_mm`` of its prediction. ``orphan_frames``, ``orphan_gate_mm``,
    ``orphan_tol_mm``: a marker in no body (never tracked in training) is acquired from a sibling
    subject with the same marker set (see :meth:`OnlineLabeler._adopt_orphans`; 0 frames disables).
    ``link_sd_mm``, ``link_margin_mm``: started from models, the consistency check also tests
    each body's links, the pairs to the rest of its subject with model ``A`` at most
    ``link_sd_mm``, against ``suspect_tol_sd·A + suspect_tol_mm + link_margin_mm`` (0 disables).
    ``identify``: its parameters. ``window_chain_ranges``: started from a labeled frame, the
    identification models are fitted to the labeler's own training windows, a second or a few
    of calm motion, and the distances between a subject's bodies in a kick or a reach lie
    outside every range they saw; identification then bounds those distances from above by
    the chain of rigid links between them (``IdentifyParams.chain_ranges``; the lower ends stay
    the window's) (CMU/HDM05, first-frame start, seeds 0-2 at 120 / 60 / 30 Hz, with the
    6000 mm/s² floor: 99.78 / 99.05 / 98.22 → 99.79 / 99.31 / 98.50 %; with the floor too,
    from 2000 mm/s² and no chain: vicon53 90.11 / 92.76 / 76.30 → 90.54 / 92.15 / 75.92 %,
    clouthier62 99.17 / 97.45 / 89.25 → 99.54 / 97.44 / 93.61 %; models trained on whole takes
    are left as they are). ``window_hubless``: the same models use
    ``IdentifyParams.hubless_bodies`` (off: their ``A``, from a second of calm motion, is small
    everywhere, so loose mates pass for rigid; seeds 0-2 at 120 / 60 / 30 Hz, on: vicon53
    90.54 / 92.15 / 75.92 → 90.46 / 91.67 / 75.78 %, clouthier62 30 Hz 93.61 → 93.20 %, CMU/HDM05
    unchanged). ``suspect_frames``: frames in a row a body may disagree with
    the trained structure (most of its measured pairs off ``D`` by more than
    ``suspect_tol_sd·A + suspect_tol_mm``) before its labels are dropped and re-identified (0
    disables; in first-frame mode only after the first refit); identification then runs that
    frame whatever its schedule, and with ``suspect_keep`` a dropped marker that identification
    placed nowhere else keeps its point (the labels were right and the body changed: a marker
    that slipped, a refit window that saw the joint at one angle; the tracker would retake the
    point next frame anyway, and the body would be dropped again every ``suspect_frames``;
    CMU/HDM05, mean of three seeds, 120 / 60 / 30 Hz: 99.55 / 99.20 / 96.67 → 99.81 / 99.37 /
    96.57 %). ``refit_seconds``,
    ``refit_times``: after training, the rigid bodies and ``D``/``A`` are learned again from
    each of the first ``refit_times`` windows of this many seconds of tracked frames, at most
    ``refit_max_frames`` of them, evenly spaced; a subject is refitted only from the frames where
    at least ``refit_min_tracked`` of its markers were measured, and keeps its structure when
    fewer than ``refit_min_share`` of the window's frames are such.
    ``second_gate_chi2``, ``second_max_mm``: markers Algorithm 1 left without a point, in bodies
    that hold one, get a second Algorithm 1 over the free points this far from their prediction
    (squared Mahalanobis and mm; chi² 0 disables; see :meth:`OnlineLabeler._second_pass`).
    ``unswap``: two markers of a subject that traded points get them back, judged on the pairs
    rigid to ``unswap_rigid_mm`` (with ``unswap_distance_weight`` per mm of length) in the first
    and the current structure, whose training distance agrees with the labeled first frame
    within ``unswap_first_mm`` (see :meth:`OnlineLabeler._unswap`). ``unswap_bad_mm``,
    ``unswap_good_mm``, ``unswap_ratio``, ``unswap_min_pairs``: the trade's thresholds; started
    from models, whose ``D`` comes from a whole training take, ``unswap_model_bad_mm``,
    ``unswap_model_ratio`` and ``unswap_model_min_pairs`` replace the first, third and fourth (a
    wrist marker has only two reference pairs besides its swapped mate, forearm and finger, and a
    swap of the two wrist markers errs by 7-8 mm on each: synthetic scene at 60 Hz 99.09 →
    99.96 %; vicon53 and clouthier62, seeds 0-1, 120 / 60 / 30 Hz: +0.8 / +0.6 / +1.8 and
    +0.0 / +0.5 / -0.1 points; CMU/HDM05 unchanged). ``unswap_joint``: two neighbouring
    markers are also judged together, on the mean squared deviation of both (see
    :meth:`OnlineLabeler._unswap_joint`; ``unswap_joint_floor_mm``, ``unswap_joint_bad``,
    ``unswap_joint_good``, ``unswap_joint_ratio``), every ``unswap_joint_every_s`` of capture
    (rounded to whole frames, at least one; 0: every frame). Run every frame it costs about
    1.6 ms a frame on five synthetic subjects (median 7.7 → 9.3 ms, over the 8.3 ms of 120 Hz);
    a traded pair stays traded until given back, so every 1/30 s (every fourth frame at
    120 Hz) finds it as well (CMU/HDM05, seeds 0-2: 99.78 / 99.05 / 97.04 → 99.78 / 99.05 /
    97.18 %; synthetic, model start, 30 Hz: 99.72 → 99.98 %) for a median of 7.3 → 7.6 ms.
    ``claim_chi2``, ``claim_mm``: a point that a marker measured last frame predicts within
    ``m² ≤ claim_chi2`` is claimed by it, and is no candidate of a marker unseen last frame that
    is expected more than ``claim_mm`` from it: at its rigid-body estimate of last frame moved on
    by its filter's velocity, or at its filter's prediction without one (0 disables; see
    :meth:`OnlineLabeler._drop_claimed`). A hidden marker's gate grows while it is unseen until
    it reaches its neighbour's point (``m²`` 1.8 for a point 20-odd mm from the prediction), and
    the body fixed first in Algorithm 1 can give it that point; the neighbour's filter then
    loses the point and the two stay swapped. This was the cross-motion foot (97.46 / 97.99 % →
    99.5 / 99.6 % in the two directions) and the largest cause of lasting swaps on every scene
    (CMU/HDM05, mean of three seeds at 120 / 60 / 30 Hz: 98.30 / 98.47 / 95.59 → 99.55 / 98.92 /
    96.53 %).
    ``twin_mm``, ``twin_margin_mm``, ``twin_margin_frac``, ``twin_fit_mm``: a measured marker
    with a free point within ``twin_mm`` of its own takes that point when it lies closer to
    where the marker's body-mates put it (their last-frame shape fitted to this frame, Kabsch),
    by at least ``twin_margin_mm`` and ``twin_margin_frac`` of its own point's distance (mates
    that miss both points by 10 mm do not tell them apart by 2), and within ``twin_fit_mm`` of
    it (0 disables; see :meth:`OnlineLabeler._twins`); or when
    its filter predicts the free point better and its near-rigid neighbours (the body-mates and
    up to ``twin_near_max`` markers of its subject whose training ``A`` to it is at most
    ``twin_near_sd_mm``) put it closer (``twin_near_max`` = 0 disables this second test). Ghosts
    labeled, CMU/HDM05 at 30 Hz, first-frame start, seeds 0-2: 1.93 → 1.40 % (→ 1.27 % with
    ``twin_margin_frac``); see ``docs/experiments/2026-12-22-online-v1-notebook.md``.
    ``near_margin``, ``near_z_cap``, ``near_mm``: after the twins step, a measured marker with
    a free point within ``near_mm`` takes it when the joint Gaussian log-likelihood of its
    links and its motion model, each link's ``z²`` capped at ``near_z_cap²``, is better there
    by ``near_margin`` (0 disables; see :meth:`OnlineLabeler._near_points`). Ghosts labeled,
    CMU/HDM05 at 30 Hz, first-frame start, seeds 0-5, with the rescue test above: 1.77 →
    0.88 %; see ``docs/experiments/2026-12-22-online-v1-notebook.md``.
    ``candidates_skipped``, ``skipped_from``: a frame that comes ``skipped_from`` or more
    frames after the last one labeled (a realtime server skipped the frames in between: the
    labeler fell behind) keeps ``candidates_skipped`` candidates per marker, not
    ``candidates``. Its gates are wide, so with 4 candidates nearly every marker has 4 and the
    exhaustive search grows as 5^n per body: slower still, so more frames are skipped, until
    it labels every eighth frame, badly (five synthetic subjects, every eighth frame: 82.9 ms
    per frame and 79.8 % right with 4 candidates, 14.1 ms and 93.5 % with 2; `make demo` on a
    2-vCPU machine went from 15 frames/s and 30 % right after 20 s to 106 frames/s and
    99.93 %).
    ``background_max_lag_s``, ``background_speed_mm_s``, ``background_gate_mm``,
    ``background_accel_mm_s2``: used only with an identifier
    (:class:`~mocaplabel.core.background.Identifier`), which runs identification off the
    labeling path: a result is taken at most ``background_max_lag_s`` of capture after its
    frame, its points followed to the current frame (see :meth:`OnlineLabeler._collect`).
    """

    train_frames: int = 50
    train_max_seconds: float = 0.84
    window: int | None = None
    candidates: int = 4
    gate_chi2: float = 25.0
    measurement_sd_mm: float = 1.0
    recovered_sd_mm: float = 3.0
    sd_floor_mm: float = 1.0
    accel_floor: float = 6000.0
    model_accel_floor: float = 2000.0
    accel_inflation: float = 4.0
    recovery: str = "rigid"
    predict_frames: int = 5
    velocity_decay: float = 0.8
    validate_z: float = 8.0
    max_training_windows: int = 2
    bootstrap_gate_mm: float = 100.0
    bootstrap_predict: bool = True
    rescue_chi2: float = 9.0
    rescue_link_mm: float = 15.0
    rescue_link_z: float = 10.0
    body_gate_mm: float = 10.0
    repair_far_chi2: float = 6.0
    repair_near_chi2: float = 3.0
    min_innovation_sd_mm: float = 3.0
    recovered_growth: float = 1.0
    template_from_recovered: bool = False
    noise_adaptation: float = 0.2
    nis_clip: float = 50.0
    q_max: float = 4.0e10
    reacquire: bool = True
    reacquire_s: float = 1.0 / 12.0
    identify_every_s: float = 1.0 / 60.0
    reidentify_fraction: float = 0.35
    suspect_frames: int = 3
    suspect_keep: bool = True
    second_gate_chi2: float = 100.0
    second_max_mm: float = 60.0
    unswap: bool = True
    claim_chi2: float = 6.0
    claim_mm: float = 15.0
    unswap_rigid_mm: float = 5.0
    unswap_first_mm: float = 5.0
    unswap_bad_mm: float = 20.0
    unswap_good_mm: float = 8.0
    unswap_ratio: float = 4.0
    unswap_min_pairs: int = 3
    unswap_model_bad_mm: float = 5.0
    unswap_model_ratio: float = 3.0
    unswap_model_min_pairs: int = 2
    unswap_joint: bool = True
    unswap_joint_floor_mm: float = 2.0
    unswap_joint_bad: float = 4.0
    unswap_joint_good: float = 1.0
    unswap_joint_ratio: float = 4.0
    unswap_joint_every_s: float = 1.0 / 30.0
    unswap_distance_weight: float = 0.01
    refit_seconds: float = 4.0
    refit_max_frames: int = 120
    refit_times: int = 2
    refit_min_tracked: float = 0.8
    refit_min_share: float = 0.5
    suspect_tol_sd: float = 3.0
    suspect_tol_mm: float = 8.0
    reidentify_min_markers: int = 6
    reidentify_free: bool = True
    reacquire_bodies: bool = True
    reacquire_near_mm: float = 150.0
    reidentify_near_mm: float = 100.0
    reidentify_per_frame: int = 1
    link_sd_mm: float = 15.0
    link_margin_mm: float = 20.0
    orphan_frames: int = 5
    orphan_gate_mm: float = 250.0
    orphan_tol_mm: float = 6.0
    identify: IdentifyParams | None = None
    window_chain_ranges: bool = True
    window_hubless: bool = False
    twin_mm: float = 20.0
    twin_margin_mm: float = 2.0
    twin_margin_frac: float = 0.25
    twin_fit_mm: float = 12.0
    twin_near_max: int = 8
    twin_near_sd_mm: float = 6.0
    near_margin: float = 6.0
    near_z_cap: float = 5.0
    near_mm: float = 30.0
    candidates_skipped: int = 2
    skipped_from: int = 3
    background_max_lag_s: float = 1.0
    background_speed_mm_s: float = 4000.0
    background_gate_mm: float = 10.0
    background_accel_mm_s2: float = 30000.0
    cluster: ClusterParams = field(default_factory=ClusterParams)
    fit: FitParams = field(default_factory=FitParams)

    def without(self, *steps: str) -> OnlineParams:
        """These parameters with the named optional steps (:data:`STEPS`) switched off."""
        changes: dict[str, object] = {}
        for step in steps:
            if step not in STEPS:
                raise ConfigError(
                    f"the online labeler has no step {step!r}; its steps: {', '.join(STEPS)}"
                )
            changes.update(STEPS[step])
        return replace(self, **changes)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if self.train_frames < 3:
            raise InputError(f"train_frames must be at least 3, got {self.train_frames}")
        if self.candidates < 1:
            raise InputError(f"candidates must be at least 1, got {self.candidates}")
        if self.recovery not in RECOVERY_METHODS:
            raise InputError(f"recovery must be one of {RECOVERY_METHODS}, got {self.recovery!r}")
        if self.window is not None and self.window < 2:
            raise InputError(f"window must be at least 2 frames, got {self.window}")
        for name in ("reacquire_s", "identify_every_s", "unswap_joint_every_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a finite number of seconds >= 0, got {value!r}")
        for name in ("accel_floor", "model_accel_floor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be a finite number of mm/s² > 0, got {value!r}")
        for name in ("rescue_link_mm", "rescue_link_z", "near_margin", "near_z_cap", "near_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("twin_mm", "twin_margin_mm", "twin_fit_mm", "twin_near_sd_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a finite number of mm >= 0, got {value!r}")
        if not (math.isfinite(self.twin_margin_frac) and 0 <= self.twin_margin_frac < 1):
            raise InputError(f"twin_margin_frac must be in [0, 1), got {self.twin_margin_frac!r}")
        if self.twin_near_max < 0:
            raise InputError(f"twin_near_max must be >= 0, got {self.twin_near_max}")
        if self.candidates_skipped < 1 or self.skipped_from < 2:
            raise InputError(
                "candidates_skipped must be at least 1 and skipped_from at least 2, got "
                f"{self.candidates_skipped} and {self.skipped_from}"
            )
        if not (math.isfinite(self.background_max_lag_s) and self.background_max_lag_s > 0):
            raise InputError(
                "background_max_lag_s must be a finite number of seconds > 0, "
                f"got {self.background_max_lag_s!r}"
            )
        for name in ("background_speed_mm_s", "background_gate_mm", "background_accel_mm_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")


class OnlineLabeler:
    """Online labeling of several interacting subjects from a labeled first frame.

    Implements the :class:`~mocaplabel.core.types.Labeler` interface. Learned state carries a
    trailing underscore: ``bodies_`` (marker-index arrays), ``training_report_``, ``kalman_``.
    ``identifier``: where identification jobs go (:mod:`mocaplabel.core.background`; ``None``:
    they run inside :meth:`label`). ``without``: optional steps switched off (:data:`STEPS`).
    """

    _models: tuple[SubjectModel, ...] | None
    _body_mean: FloatArray | None
    _job: _Pending | None
    #: the steps ``without`` may name
    optional_steps: tuple[str, ...] = tuple(STEPS)

    def __init__(
        self,
        params: OnlineParams | None = None,
        *,
        name: str | None = None,
        identifier: Identifier | None = None,
        without: Sequence[str] = (),
    ) -> None:
        self.params = (params or OnlineParams()).without(*without)
        self.name = name or ("online" if self.params.recovery == "rigid" else "online-displacement")
        self._labels: tuple[str, ...] = ()
        self._started = False
        #: where identification jobs go (None: run inside label(), see _reacquire)
        self._identifier = identifier
        self._job_tag = 0  # not reset by start(): a job sent before it may still come back
        self._reset_state()

    # ------------------------------------------------------------------ interface -------------
    @property
    def labels(self) -> tuple[str, ...]:
        return self._labels

    def start(self, labels: Sequence[str], first_frame: FloatArray, rate: float) -> None:
        first = np.asarray(first_frame, dtype=np.float64)
        if first.shape != (len(labels), 3):
            raise InputError(
                f"first_frame must have shape ({len(labels)}, 3) for {len(labels)} labels, "
                f"got {first.shape}"
            )
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        if len(labels) == 0:
            raise InputError("at least one labeled marker is needed")
        self._reset_state()
        self._labels = tuple(str(x) for x in labels)
        subject_names = [x.partition(":")[0] if ":" in x else "" for x in self._labels]
        index = {name: i for i, name in enumerate(dict.fromkeys(subject_names))}
        self._subject_of = np.array([index[n] for n in subject_names], dtype=np.intp)
        self._rate = float(rate)
        self._set_train_frames()
        self._first = first.copy()
        self._first[~np.all(np.isfinite(first), axis=1)] = np.nan
        self._boot = ClosestPointLabeler(self.params.bootstrap_gate_mm)
        self._boot.start(self._labels, self._first, rate)
        self._train_buf.append(self._first.copy())
        self._started = True

    def start_models(self, models: Sequence[SubjectModel], rate: float) -> None:
        """Start from subject models alone: no labeled frame, no training window.

        Every subject is found by identification (:func:`~mocaplabel.core.identify.identify`)
        in the frames that follow; its bodies, ``D``/``A`` and process noise come from its model.
        Subject names must be unique (use :meth:`SubjectModel.instances` for ``--count N``).
        """
        if not models:
            raise InputError("at least one subject model is needed")
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise InputError(f"subject names must be unique, got {names}")
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        self._reset_state()
        self._models = tuple(models)
        self._from_models = True
        self._labels = tuple(label for m in models for label in m.labels)
        sizes = [m.n_markers for m in models]
        self._model_offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
        self._subject_of = np.repeat(np.arange(len(models)), sizes).astype(np.intp)
        self._rate = float(rate)
        self._set_train_frames(bootstrap=False)
        n = len(self._labels)
        mean_all = np.full((n, n), np.nan)
        sd_all = np.full((n, n), np.nan)
        bodies: list[IntArray] = []
        for k, model in enumerate(models):
            off = int(self._model_offsets[k])
            idx = np.arange(off, off + model.n_markers)
            mean_all[np.ix_(idx, idx)] = model.mean
            sd_all[np.ix_(idx, idx)] = model.sd
            bodies.extend(b + off for b in model.body_arrays())
        self._setup_bodies(bodies)
        self._pair_mean, self._pair_sd = mean_all, sd_all
        self._base_mean, self._base_sd = mean_all.copy(), sd_all.copy()
        self._ref_mean, self._ref_sd = self._base_mean, self._base_sd
        self._train_mean = np.where(self._pair_valid, mean_all[self._mi, self._mj], np.nan)
        self._train_sd = np.where(self._pair_valid, sd_all[self._mi, self._mj], np.nan)
        self._body_mean = self._train_mean.copy()
        self._body_sd = self._train_sd.copy()
        q = np.concatenate([m.process_noise for m in models]) * self.params.accel_inflation
        q = np.maximum(q, self.params.model_accel_floor**2)
        self._start_motion(np.full((n, 3), np.nan), np.zeros((n, 3)), q)
        # each body's recent shape starts as its model shape (refreshed once it is measured)
        table = self._bodyset.markers
        b = 0
        for model in models:
            for shape in model.body_shapes:
                self._template[b, : shape.shape[0]] = shape
                b += 1
        assert b == table.shape[0]
        self._started = True
        # identification's tables (half its first call's time) and the bodies' links are built
        # at start, not in the first frames; an identifier builds its tables where jobs run
        self._prepare_identify()
        self._link_table()

    def label(self, points: FloatArray, *, elapsed: int = 1) -> FrameResult:
        """Label the next frame; ``elapsed`` frames have passed since the previous call (a
        real-time server that dropped frames says how many, so the motion model predicts far
        enough)."""
        if not self._started:
            raise LabelingError("label() called before start(): start from a labeled frame first")
        pts = check_points(points)  # raises InputError on bad shape, type or values
        if int(elapsed) != elapsed or elapsed < 1:
            raise InputError(f"elapsed must be a positive number of frames, got {elapsed!r}")
        self._frame += 1
        if self.bodies_ is None:
            return self._bootstrap(pts)
        return self._track(pts, int(elapsed))

    # ------------------------------------------------------------------ extras ----------------
    def use_identifier(self, identifier: Identifier | None) -> None:
        """Send identification jobs to ``identifier`` from now on (``None``: run them inside
        :meth:`label`); a job still out with the previous one is forgotten."""
        self._identifier = identifier
        self._job = None
        if self._from_models:
            self._prepare_identify()

    def __getstate__(self) -> dict[str, Any]:
        """What pickling keeps (a snapshot of the labeler, e.g. to restart it in another
        process): everything but its identifier, whose end of a process cannot travel, and the
        job out with it; unpickled, the labeler identifies inside :meth:`label` until it is
        given one (:meth:`use_identifier`)."""
        state = self.__dict__.copy()
        state["_identifier"] = None
        state["_job"] = None
        return state

    @property
    def identifier(self) -> Identifier | None:
        """Where identification jobs go; ``None`` when they run inside :meth:`label` (also after
        an identifier failed: the labeler then falls back to that)."""
        return self._identifier

    @property
    def trained(self) -> bool:
        return self.bodies_ is not None

    def body_scale(self) -> FloatArray:
        """Per marker, the largest marker-pair distance of its rigid body (Fig. 8's scale)."""
        if self.bodies_ is None or self._body_mean is None:
            return np.full(len(self._labels), np.nan)
        scale = np.zeros(len(self._labels))
        big = np.nanmax(np.where(self._pair_valid, self._train_mean, np.nan), axis=1)
        table = self._bodyset.markers
        for b in range(table.shape[0]):
            row = table[b][table[b] >= 0]
            scale[row] = np.maximum(scale[row], big[b])
        return scale

    def body_labels(self) -> list[list[str]]:
        """Each rigid body's marker labels."""
        return [[self._labels[i] for i in b] for b in (self.bodies_ or [])]

    # ------------------------------------------------------------------ internals -------------
    def _reset_state(self) -> None:
        self.bodies_: list[IntArray] | None = None
        self.training_report_: TrainingReport | None = None
        self.training_reports_: list[TrainingReport] = []
        self.kalman_: KalmanBank | None = None
        self._frame = 0
        self._body_mean = None
        self._train_buf: list[FloatArray] = []
        self._windows_tried = 0
        self._models = None
        self._model_offsets = np.zeros(1, dtype=np.intp)
        self._last_identify = -1_000_000
        self._last_whole = np.zeros(0, dtype=np.intp)
        self._job = None
        self._findable_: npt.NDArray[np.bool_] | None = None
        self._history: FloatArray | None = None
        self._pending_models: tuple[FloatArray, int, dict[int, npt.NDArray[np.bool_]]] | None = None
        self._pending_refit: _Refit | None = None
        self._hist_n = 0
        self._refits = 0
        self._from_models = False

    def _set_train_frames(self, *, bootstrap: bool = True) -> None:
        """Frames of closest-point bootstrap: ``train_frames``, at most ``train_max_seconds``
        (the cap is for the bootstrap: started from models, the sliding window keeps
        ``train_frames``, 94.3 → 96.1 % at 30 Hz on CMU/HDM05)."""
        p = self.params
        n = p.train_frames
        if p.train_max_seconds > 0 and bootstrap:
            n = min(n, max(3, round(p.train_max_seconds * self._rate)))
        self._train_n = n

    def _bootstrap(self, pts: FloatArray) -> FrameResult:
        # Closest point to a constant-velocity prediction rather than to the last position: the
        # paper's rule, made usable at 30-60 Hz where a hand moves 50-100 mm between frames.
        boot = self._boot
        last = boot.last_
        assert last is not None
        if self.params.bootstrap_predict and len(self._train_buf) >= 2:
            prev = self._train_buf[-2]
            cur = self._train_buf[-1]
            step = np.where(np.isfinite(prev) & np.isfinite(cur), cur - prev, 0.0)
            boot.last_ = last + step
        result = boot.label(pts)
        measured = np.where(result.measured[:, None], result.positions, np.nan)
        self._train_buf.append(measured)
        if len(self._train_buf) >= self._train_n:
            self._train(np.stack(self._train_buf))
        return result

    def _train(self, window: FloatArray) -> None:
        p = self.params
        bodies, untracked_idx = train_bodies(
            window, self._subject_of, p.cluster, min_frames=max(3, self._train_n // 5)
        )
        untracked = [self._labels[i] for i in untracked_idx]
        if not bodies:
            self._reject(TrainingReport(len(window), problems=["no marker was tracked"]), window)
            return
        # D and A of pairs within each subject (Eq. 1-2); cross-subject pairs are never needed
        n = len(self._labels)
        mean_all = np.full((n, n), np.nan)
        sd_all = np.full((n, n), np.nan)
        for s in np.unique(self._subject_of):
            idx = np.flatnonzero(self._subject_of == s)
            m_s, sd_s, _ = pair_distance_stats(window[:, idx])
            mean_all[np.ix_(idx, idx)] = m_s
            sd_all[np.ix_(idx, idx)] = sd_s
        vals = validate_bodies(
            bodies,
            mean_all,
            sd_all,
            self._first,
            sd_floor=p.sd_floor_mm,
            max_z=p.validate_z,
            rigid_sd_mm=p.cluster.rigid_sd_mm,
        )
        report = TrainingReport(
            frames=len(window),
            bodies=[[self._labels[i] for i in b] for b in bodies],
            validations=vals,
            untracked=untracked,
            problems=[
                f"body {v.body} ({', '.join(self._labels[i] for i in bodies[v.body])}): {v.problem}"
                for v in vals
                if not v.ok
            ],
        )
        self.training_reports_.append(report)
        self._windows_tried += 1
        if not report.ok and self._windows_tried < p.max_training_windows:
            for msg in report.problems:
                log.warning("training window %d rejected: %s", self._windows_tried, msg)
            self._train_buf = [self._train_buf[-1]]  # the next window replaces it
            return
        if not report.ok:
            for msg in report.problems:
                log.error(
                    "training accepted after %d windows despite: %s", self._windows_tried, msg
                )
        if untracked:
            log.warning("markers not tracked in training (acquired later if seen): %s", untracked)
        self.training_report_ = report
        self._pair_mean, self._pair_sd = mean_all, sd_all
        # the first structure: what a marker whose labels were wrong falls back to, and (where
        # it agrees with the labeled first frame) the reference that tells a swap
        self._base_mean, self._base_sd = mean_all.copy(), sd_all.copy()
        self._ref_mean, self._ref_sd = self._base_mean, self._base_sd
        if p.unswap_first_mm > 0:
            # the labeled first frame is the truth, a closest-point bootstrap may not be: only
            # pairs whose training distance agrees with the first frame are a reference
            first = self._first
            d0 = np.linalg.norm(first[:, None, :] - first[None, :, :], axis=2)
            agree = np.abs(d0 - mean_all) <= p.unswap_first_mm
            self._ref_mean = np.where(agree, mean_all, np.nan)
        self._fit_models(window, bodies)

    def _reject(self, report: TrainingReport, window: FloatArray) -> None:
        self.training_reports_.append(report)
        self._windows_tried += 1
        log.warning("training window rejected: %s", "; ".join(report.problems))
        self._train_buf = [window[-1]]

    def _setup_bodies(self, bodies: list[IntArray]) -> None:
        """Index tables of the rigid bodies, the sliding window and the empty recent shapes."""
        p = self.params
        self.bodies_ = bodies
        bs = BodySet.from_lists(bodies)
        self._bodyset = bs
        self._pair_valid = bs.pair_valid
        mi = np.maximum(bs.markers[:, bs.pair_i], 0)
        mj = np.maximum(bs.markers[:, bs.pair_j], 0)
        self._mi, self._mj = mi, mj
        flat = np.flatnonzero(self._pair_valid.ravel())
        self._flat_pairs = flat
        self._stats = SlidingPairStats(
            mi.ravel()[flat], mj.ravel()[flat], p.window or self._train_n
        )
        self._template = np.full((*bs.markers.shape, 3), np.nan)
        self._bad_frames = np.zeros(bs.markers.shape[0], dtype=np.intp)
        self._orphans = _orphan_table(bodies, self._labels, self._subject_of)
        self._links: tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray] | None = None
        self._unswap_rigid: tuple[npt.NDArray[np.bool_], IntArray, IntArray] | None = None
        # per marker, the markers sharing a body with it, in index order (-1 padding)
        n = len(self._labels)
        mi = np.broadcast_to(bs.markers[:, :, None], (*bs.markers.shape, bs.markers.shape[1]))
        mj = np.swapaxes(mi, 1, 2)
        key = np.unique((mi * n + mj)[(mi >= 0) & (mj >= 0) & (mi != mj)])  # by marker, mate
        owner, mate = key // n, key % n
        count = np.bincount(owner, minlength=n)
        rank = np.arange(key.size) - (np.cumsum(count) - count)[owner]
        self._mates = np.full((n, max(int(count.max(initial=0)), 1)), -1, dtype=np.intp)
        self._mates[owner, rank] = mate
        # aligned with it, the body and pair slot of each link (the first body holding the
        # pair): the link tests of rescues and near points read D and A there
        li, lj = bs.markers[:, bs.pair_i], bs.markers[:, bs.pair_j]  # (B, pairs)
        pb, pk = np.nonzero((li >= 0) & (lj >= 0))
        a, b = li[pb, pk], lj[pb, pk]
        _, first = np.unique(np.concatenate([a * n + b, b * n + a]), return_index=True)  # = key
        self._link_body = np.zeros_like(self._mates)
        self._link_pair = np.zeros_like(self._mates)
        self._link_body[owner, rank] = np.tile(pb, 2)[first]
        self._link_pair[owner, rank] = np.tile(pk, 2)[first]

    def _start_motion(self, pos: FloatArray, vel: FloatArray, q: FloatArray) -> None:
        """One Kalman filter per marker (Eq. 3-4); NaN rows start when first measured."""
        p = self.params
        self.kalman_ = KalmanBank.create(pos, vel, q, p.measurement_sd_mm**2, vel_var=1.0e4)
        alive = np.all(np.isfinite(pos), axis=1)
        self._unseen = np.where(alive, 0, 1_000_000).astype(np.intp)
        self._q_floor = q.copy()
        self._nis = np.ones(len(self._labels))
        self._model_est = np.full((len(self._labels), 3), np.nan)  # last frame's body estimates
        self._prev_pos = np.full((len(self._labels), 3), np.nan)  # last frame's measured markers
        self._contradicted = np.full((len(self._labels), 3), np.nan)  # last frame's dropped rescues

    def _fit_models(self, window: FloatArray, bodies: list[IntArray]) -> None:
        p = self.params
        self._setup_bodies(bodies)
        seen = np.all(np.isfinite(window), axis=2)
        for t in range(window.shape[0]):
            self._stats.push(np.nan_to_num(window[t]), seen[t])
        mean, sd, _ = self._stats.stats()
        self._train_mean = self._unflatten(mean)
        self._train_sd = self._unflatten(sd)
        self._body_mean = self._train_mean.copy()
        self._body_sd = self._train_sd.copy()

        # Motion model: per-marker process noise from the tracked trajectories (Eq. 3).
        dt = 1.0 / self._rate
        q = learn_process_noise(window, dt, floor=p.accel_floor**2, inflation=p.accel_inflation)
        last = _last_known(window)
        prev = _last_known(window[:-1]) if window.shape[0] > 1 else last
        vel = np.where(seen[-1][:, None] & seen[-2][:, None], (last - prev) / dt, 0.0)
        # a marker lost during the bootstrap starts unborn (found again by identification),
        # not alive at a position it left long ago
        recent = np.any(seen[-p.predict_frames :], axis=0)
        self._start_motion(np.where(recent[:, None], last, np.nan), vel, q)
        self._unseen = np.where(seen[-1], 0, 1).astype(np.intp)

        # Recent shape of every body, for recovery (displacement vectors / Kabsch template).
        for t in range(window.shape[0]):
            self._update_template(window[t], seen[t])
        if p.reacquire:
            self._models = self._window_models(window)
            self._models_changed()
        h = round(p.refit_seconds * self._rate)
        if h >= 2 * self._train_n and p.refit_times > 0:
            self._history = np.full((h, len(self._labels), 3), np.nan)
        log.info(
            "trained on %d frames: %d rigid bodies for %d markers",
            window.shape[0],
            len(bodies),
            len(self._labels),
        )

    def _twins(self, pts: FloatArray, assign: IntArray, m2: FloatArray | None) -> None:
        """A marker that took a point next to a free one keeps the one its neighbours predict.

        The sim (and a real camera system) puts ghosts a few millimetres from a marker; at 30 Hz
        neither the motion model nor Eq. 5 with a sliding ``D`` tells the two apart reliably (see
        ``docs/experiments/2026-12-22-online-v1-notebook.md``). The marker's neighbours measured
        in this frame and the last one
        say where it is now: their last-frame shape with the marker, fitted to this frame
        (Kabsch), moved only by 1/30 s of non-rigid motion. A marker with a free point within
        ``twin_mm`` of its own takes it (in place on ``assign``; each free point goes to one
        marker, the largest gain first) when either

        - three or more of its body-mates put the free point closer than its own, by
          ``twin_margin_mm`` and by ``twin_margin_frac`` of the own point's error, and within
          ``twin_fit_mm``; or
        - its filter predicts the free point better (``m²``), and its near-rigid neighbours put
          it closer: three or more of the body-mates and the ``twin_near_max`` markers of its
          subject whose training deviation ``A`` to it is lowest, up to ``twin_near_sd_mm``.
          The two tests fail in different cases (a body of three markers, a heel that flexes),
          and a ghost rarely fools both.
        """
        p = self.params
        prev = self._prev_pos
        has = assign >= 0
        free = np.ones(pts.shape[0], dtype=bool)
        free[assign[has]] = False
        cols = np.flatnonzero(free)
        rows = np.flatnonzero(has & np.all(np.isfinite(prev), axis=1))
        if cols.size == 0 or rows.size == 0:
            return
        d = np.linalg.norm(pts[assign[rows]][:, None, :] - pts[cols][None], axis=2)
        near = d <= p.twin_mm
        keep = near.any(axis=1)
        rows, near = rows[keep], near[keep]
        if rows.size == 0:
            return
        own = assign[rows]

        def estimate(mates: IntArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
            """Where ``mates`` ``(R, W)`` (-1 padding) put each row's marker, and where they can."""
            slot = np.maximum(mates, 0)
            w = (mates >= 0) & has[slot] & np.all(np.isfinite(prev[slot]), axis=2)
            src = np.where(w[:, :, None], prev[slot], 0.0)
            dst = np.where(w[:, :, None], pts[np.maximum(assign[slot], 0)], 0.0)
            rot, t = kabsch(src, dst, w.astype(np.float64))
            return np.einsum("rij,rj->ri", rot, prev[rows]) + t, w.sum(axis=1) >= 3

        def errors(est: FloatArray) -> tuple[FloatArray, FloatArray]:
            e_own = np.linalg.norm(pts[own] - est, axis=1)
            e_free = np.where(near, np.linalg.norm(pts[cols][None] - est[:, None], axis=2), np.inf)
            return e_own, e_free

        # 1. the body-mates alone, by a margin (relative too: an estimate that misses both
        # points by 10 mm does not tell them apart by 2)
        body = self._mates[rows]
        est, ok = estimate(body)
        e_own, e_free = errors(est)
        e_free[~ok] = np.inf
        best = np.argmin(e_free, axis=1)
        e_best = e_free[np.arange(rows.size), best]
        margin = np.maximum(p.twin_margin_mm, p.twin_margin_frac * e_own)
        take = (e_best + margin < e_own) & (e_best <= p.twin_fit_mm)
        gain = np.where(take, e_own - e_best, 0.0)
        if m2 is not None and p.twin_near_max > 0:
            # 2. the filter and the near-rigid neighbours agree (body-mates included)
            sd = np.where(np.isfinite(self._pair_sd[rows]), self._pair_sd[rows], np.inf)
            sd[np.arange(rows.size), rows] = np.inf
            w_near = min(p.twin_near_max, sd.shape[1])
            nearest = np.argsort(sd, axis=1, kind="stable")[:, :w_near]
            close = np.take_along_axis(sd, nearest, axis=1) <= p.twin_near_sd_mm
            mates = np.sort(np.concatenate([body, np.where(close, nearest, -1)], axis=1), axis=1)
            mates[:, 1:][mates[:, 1:] == mates[:, :-1]] = -1  # each neighbour once
            est_x, ok_x = estimate(mates)
            x_own, x_free = errors(est_x)
            m_own = m2[rows, own]
            m_free = np.where(near, m2[rows][:, cols], np.inf)
            agree = near & (m_free < m_own[:, None]) & (x_free < x_own[:, None]) & ok_x[:, None]
            x_free = np.where(agree, x_free, np.inf)
            x_best = np.argmin(x_free, axis=1)
            also = ~take & agree.any(axis=1)
            best = np.where(also, x_best, best)
            gain = np.where(also, x_own - x_free[np.arange(rows.size), x_best], gain)
            take |= also
        if not take.any():
            return
        r, c, gain = rows[take], cols[best[take]], gain[take]
        order = np.argsort(-gain, kind="stable")
        r, c = r[order], c[order]
        _, first = np.unique(c, return_index=True)  # a free point goes to one marker
        assign[r[first]] = c[first]

    def _link_stats(self) -> tuple[FloatArray, FloatArray]:
        """The bodies' ``D`` and ``A`` per pair slot as Eq. 5 reads them (sliding window; ``A``
        floored at ``sd_floor_mm``)."""
        floor = self.params.sd_floor_mm
        assert self._body_mean is not None and self._body_sd is not None
        sd = np.maximum(np.nan_to_num(self._body_sd, nan=floor), floor)
        return np.nan_to_num(self._body_mean, nan=0.0), sd

    def _link_errors(
        self,
        pts: FloatArray,
        assign: IntArray,
        rows: IntArray,
        points: IntArray,
        mean: FloatArray,
        sd: FloatArray,
    ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """The links of marker ``rows[i]`` at point ``points[i]`` to its measured body-mates.

        Returns ``(err, z, ok)``, each ``(R, W)``: the distance error ``d - D`` (mm), the same in
        deviations ``(d - D) / A`` (Eq. 5's terms, from the sliding ``mean`` and ``sd`` of the
        bodies), and which links count: a mate with a point of its own this frame, not this one.
        """
        mates = self._mates[rows]
        held = assign[np.maximum(mates, 0)]
        ok = (mates >= 0) & (held >= 0) & (held != points[:, None])
        d = np.linalg.norm(pts[points][:, None, :] - pts[np.maximum(held, 0)], axis=2)
        body, pair = self._link_body[rows], self._link_pair[rows]
        err = np.where(ok, d - mean[body, pair], 0.0)
        return err, err / sd[body, pair], ok

    def _drop_contradicted(
        self,
        pts: FloatArray,
        assign: IntArray,
        rescued: npt.NDArray[np.bool_],
        mean: FloatArray,
        sd: FloatArray,
        dt: float,
    ) -> None:
        """Take back the rescues that every measured body-mate contradicts (in place).

        A marker hidden for a few frames has a wide gate, and a ghost 10-30 mm from one of its
        body-mates falls inside it (CMU/HDM05 at 30 Hz: a hidden ankle marker took a ghost
        13 mm from its heel, 84 mm away by the model). A marker ``rescued`` ``(M,)`` this frame
        loses its point when each link to its measured body-mates is off by more than
        ``rescue_link_mm`` and ``rescue_link_z`` deviations, unless it was dropped the same way
        in the last frame at a point within ``rescue_link_mm`` of this one (moved on by its
        filter's velocity over ``dt``): the sim's ghosts, like a camera system's, do not
        persist, but a marker that slipped on the suit does, its links off for good (it is kept
        from the second frame on). A marker with no measured body-mate is not judged. This runs
        after the trading steps, so a rescue onto a neighbour's point that they traded back is
        judged at its new point.
        """
        p = self.params
        last = self._contradicted
        self._contradicted = np.full_like(last, np.nan)
        rows = np.flatnonzero(rescued & (assign >= 0))
        if rows.size == 0:
            return
        err, z, ok = self._link_errors(pts, assign, rows, assign[rows], mean, sd)
        off = (np.abs(err) > p.rescue_link_mm) & (np.abs(z) > p.rescue_link_z)
        bad = ok.any(axis=1) & np.all(off | ~ok, axis=1)
        at = pts[assign[rows[bad]]]
        self._contradicted[rows[bad]] = at
        # the same point again (moved on by the filter's velocity): it persists, a ghost does not
        kal = self.kalman_
        assert kal is not None
        moved = last[rows[bad]] + kal.vel[rows[bad]] * dt
        again = np.linalg.norm(at - moved, axis=1) <= p.rescue_link_mm  # NaN: False
        assign[rows[bad][~again]] = -1

    def _near_points(
        self, pts: FloatArray, assign: IntArray, m2: FloatArray, mean: FloatArray, sd: FloatArray
    ) -> None:
        """A marker next to a free point takes it when the point fits its links far better.

        The last word on a ghost a few millimetres from a marker (in place on ``assign``).
        Eq. 5's bounded sum can prefer a point with one perfect link and one off by six
        deviations to one with two good links (CMU/HDM05 at 30 Hz: a heel took a ghost 17 mm
        from its point, ``z`` 0.16 and -6.0 to ankle and toe against 0.77 and -1.8). Each point
        ``x`` is scored by the joint Gaussian log-likelihood of the marker's measured links and
        its motion, ``L(x) = Σ min(z², near_z_cap²) + min(m², gate_chi2)`` (``-2 log``, capped so
        a single wild link or a point outside the gate does not decide); a free point within
        ``near_mm`` of the marker's own is taken when ``L`` is lower by ``near_margin``, unless
        it lies inside the gate of another marker measured in the last frame (``m² ≤
        gate_chi2``: likely that marker's point, as when a wrist passes a hip marker the tracker
        lost this frame). Each free point goes to one marker, the largest gain first; a marker
        with no measured body-mate keeps its point. This runs after the twins step and can undo
        it: of three such cases at 30 Hz (seeds 0-5), two were the twins step's mistakes.
        """
        p = self.params
        has = assign >= 0
        free = np.ones(pts.shape[0], dtype=bool)
        free[assign[has]] = False
        cols = np.flatnonzero(free)
        rows = np.flatnonzero(has)
        if cols.size == 0 or rows.size == 0:
            return
        d = np.linalg.norm(pts[assign[rows]][:, None, :] - pts[cols][None], axis=2)
        ri, ci = np.nonzero(d <= p.near_mm)
        if ri.size == 0:
            return
        r, c = rows[ri], cols[ci]
        cap = p.near_z_cap**2

        def score(points: IntArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
            _, z, ok = self._link_errors(pts, assign, r, points, mean, sd)
            links = np.where(ok, np.minimum(z**2, cap), 0.0).sum(axis=1)
            judged = np.asarray(ok.any(axis=1), dtype=bool)
            return links + np.minimum(m2[r, points], p.gate_chi2), judged

        l_own, judged = score(assign[r])
        l_free, _ = score(c)
        gain = l_own - l_free
        take = judged & (gain > p.near_margin)
        # a point inside another marker's gate is likely that marker's (a hand on the hip)
        others = np.where((self._unseen == 0)[:, None], m2[:, c], np.inf)  # (M, pairs)
        others[r, np.arange(r.size)] = np.inf
        take &= others.min(axis=0) > p.gate_chi2
        if not take.any():
            return
        r, c, gain = r[take], c[take], gain[take]
        order = np.argsort(-gain, kind="stable")
        r, c = r[order], c[order]
        _, first = np.unique(c, return_index=True)  # a free point goes to one marker,
        keep = np.sort(first)
        r, c = r[keep], c[keep]
        _, once = np.unique(r, return_index=True)  # a marker takes one point, its best
        assign[r[once]] = c[once]

    def _remember(self, positions: FloatArray, measured: npt.NDArray[np.bool_]) -> None:
        """Keep the labeled frames since training; refit the structure when enough have come."""
        if self._pending_refit is not None:
            self._refit_step()
        hist = self._history
        if hist is None:
            return
        h = hist.shape[0]
        hist[self._hist_n % h] = np.where(measured[:, None], positions, np.nan)
        self._hist_n += 1
        if self._hist_n % h == 0:
            # the statistics barely change with every frame; the cost does (Eq. 1-2 over M²)
            step = max(1, -(-h // self.params.refit_max_frames))
            n = len(self._labels)
            self._pending_refit = _Refit(
                hist[::step].copy(), [], np.full((n, n), np.nan), np.full((n, n), np.nan)
            )
            self._refits += 1
            if self._refits >= self.params.refit_times:
                self._history = None

    def _refit_step(self) -> None:
        """Re-learn the rigid bodies and ``D``/``A`` from a longer labeled window (Eq. 1-2).

        The bootstrap's 50 frames are calm: pairs across a joint look rigid in them. Seconds of
        tracked motion tell the rigid bodies apart from the rest; the motion model is kept. One
        subject is clustered per frame (no single long frame); the new structure replaces the
        old one once every subject is done.
        """
        p = self.params
        job = self._pending_refit
        assert job is not None
        window = job.window
        s = job.next_subject
        idx = np.flatnonzero(self._subject_of == s)
        seen = np.all(np.isfinite(window[:, idx]), axis=2)
        # only the frames where the subject was tracked: a subject lost in a fast move (its
        # labels dropped or wrong) would teach the structure its own mistakes
        good = seen.mean(axis=1) >= p.refit_min_tracked
        known = idx[seen[good].sum(axis=0) >= max(3, window.shape[0] // 5)]
        if good.sum() < p.refit_min_share * window.shape[0] or known.size < 3:
            old = [b for b in self.bodies_ or [] if self._subject_of[b[0]] == s]
            job.bodies.extend(old)
            job.mean[np.ix_(idx, idx)] = self._pair_mean[np.ix_(idx, idx)]
            job.sd[np.ix_(idx, idx)] = self._pair_sd[np.ix_(idx, idx)]
            log.info(
                "refit keeps the structure of subject %d (tracked in %d frames)", s, good.sum()
            )
        else:
            job.frames[s] = good
            mean, sd, count = pair_distance_stats(window[good][:, known])
            job.mean[np.ix_(known, known)] = mean
            job.sd[np.ix_(known, known)] = sd
            job.bodies.extend(known[b] for b in cluster_rigid_bodies(sd, count, p.cluster, mean))
        job.next_subject += 1
        if job.next_subject <= int(self._subject_of.max()):
            return
        self._pending_refit = None
        if not job.bodies:
            return
        self._setup_bodies(job.bodies)
        self._pair_mean, self._pair_sd = job.mean, job.sd
        self._train_mean = np.where(self._pair_valid, job.mean[self._mi, self._mj], np.nan)
        self._train_sd = np.where(self._pair_valid, job.sd[self._mi, self._mj], np.nan)
        self._body_mean = self._train_mean.copy()
        self._body_sd = self._train_sd.copy()
        seen_all = np.all(np.isfinite(window), axis=2)
        tail = max(0, window.shape[0] - (p.window or self._train_n))
        for t in range(window.shape[0]):
            if t >= tail:
                self._stats.push(np.nan_to_num(window[t]), seen_all[t])
            self._update_template(window[t], seen_all[t])
        if p.reacquire and self._models is not None:
            # the identification models follow one subject per frame too
            self._pending_models = (window, 0, job.frames)
        log.info("refitted on %d tracked frames: %d rigid bodies", window.shape[0], len(job.bodies))

    def _refit_next_model(self) -> None:
        """Refit one subject's identification model from the pending refit window."""
        from mocaplabel.core.model import fit_subject_model
        from mocaplabel.errors import TrainingError

        assert self._pending_models is not None and self._models is not None
        window, k, frames = self._pending_models
        off = self._model_offsets
        idx = np.arange(off[k], off[k + 1])
        old = self._models[k]
        good = frames.get(int(self._subject_of[idx[0]]))
        if good is not None:  # a subject whose structure the refit kept keeps its model too
            try:
                new = fit_subject_model(
                    window[good][:, idx], list(old.markers), old.name, self._rate
                )
            except (TrainingError, InputError) as exc:
                log.warning("keeping the training-window model of %s: %s", old.name, exc)
            else:
                self._models = (*self._models[:k], new, *self._models[k + 1 :])
                self._findable_ = None
                self._models_changed()
        self._pending_models = (window, k + 1, frames) if k + 1 < len(self._models) else None

    def _window_models(self, window: FloatArray) -> tuple[SubjectModel, ...] | None:
        """Subject models fitted to the training window, so lost markers can be found again."""
        from mocaplabel.core.model import fit_subject_model
        from mocaplabel.errors import TrainingError

        models: list[SubjectModel] = []
        offsets = [0]
        for s in range(int(self._subject_of.max()) + 1):
            idx = np.flatnonzero(self._subject_of == s)
            if idx.size == 0 or not np.array_equal(idx, np.arange(offsets[-1], idx[-1] + 1)):
                return None  # subjects must be contiguous blocks of labels
            name = self._labels[idx[0]].partition(":")[0] or f"subject{s}"
            markers = [self._labels[i].partition(":")[2] or self._labels[i] for i in idx]
            try:
                models.append(fit_subject_model(window[:, idx], markers, name, self._rate))
            except (TrainingError, InputError) as exc:
                log.warning("no re-acquisition model for %s: %s", name, exc)
                return None
            offsets.append(int(idx[-1]) + 1)
        self._model_offsets = np.array(offsets, dtype=np.intp)
        return tuple(models)

    def _second_pass(
        self, pts: FloatArray, assign: IntArray, m2: FloatArray, sd: FloatArray, mean: FloatArray
    ) -> None:
        """Algorithm 1 again for markers left without a point, over the free points in a wide gate.

        A fast arm outruns its filters: the true points fall just outside the gate, the markers
        go unassigned and their predictions coast away. Here the markers that hold a point keep
        it (their only candidate); the unassigned ones of bodies that still hold a point are
        offered the free points within ``second_gate_chi2`` and ``second_max_mm`` of their
        prediction, and Eq. 5 against the held points decides (in place on ``assign``).
        """
        p = self.params
        kal = self.kalman_
        assert kal is not None
        taken = np.zeros(pts.shape[0], dtype=bool)
        taken[assign[assign >= 0]] = True
        table = self._bodyset.markers
        held = assign[np.maximum(table, 0)] >= 0
        anchored = np.any((table >= 0) & held, axis=1)  # a body with a point this frame
        lost = np.zeros(len(self._labels), dtype=bool)
        lost[table[anchored][table[anchored] >= 0]] = True
        lost &= (assign < 0) & kal.alive
        if not lost.any() or taken.all():
            return
        k = min(p.candidates, int((~taken).sum()))
        rows = np.flatnonzero(lost)
        mm = np.where(taken[None, :], np.inf, m2[rows])
        part = np.argsort(mm, axis=1, kind="stable")[:, :k]
        pm = np.take_along_axis(mm, part, axis=1)
        dist = np.linalg.norm(pts[part] - kal.pos[rows][:, None, :], axis=2)
        inside = (pm <= p.second_gate_chi2) & (dist <= p.second_max_mm)
        cand = np.full((len(self._labels), k), -1, dtype=np.intp)
        cm2 = np.full((len(self._labels), k), np.inf)
        cand[rows] = np.where(inside, part, -1)
        cm2[rows] = np.where(inside, pm, np.inf)
        offered = np.zeros(len(self._labels), dtype=bool)
        offered[rows] = inside.any(axis=1)
        # only the bodies with a marker offered a point are searched again
        sel = np.flatnonzero(
            anchored & np.any((table >= 0) & offered[np.maximum(table, 0)], axis=1)
        )
        if sel.size == 0:
            return
        have = np.flatnonzero(assign >= 0)
        cand[have, 0] = assign[have]
        cm2[have, 0] = m2[have, assign[have]]
        bs = self._bodyset
        sub = BodySet(bs.markers[sel], bs.pair_i, bs.pair_j)
        cand = cap_candidates(sub, cand, p.fit.max_combinations)
        fit = fit_rigid_bodies(sub, mean[sel], sd[sel], pts, cand, cm2, p.fit)
        got = offered & (fit.assign >= 0)
        assign[got] = fit.assign[got]

    def _unswap(self, pts: FloatArray, assign: IntArray) -> None:
        """Give back points two markers of a subject traded (in place on ``assign``).

        An occluded marker that took its neighbour's point, or two markers of a near-symmetric
        body that traded points, stay wrong: both filters follow the wrong points, the sliding
        ``D`` learns the swapped distances within a window and a refit makes them the model.
        Distances to the rest of the subject still tell. Against the reference pairs (see
        :meth:`_unswap_pairs`), a marker whose median distance error exceeds ``unswap_bad_mm``
        trades points with another such marker of its subject when that brings both under
        ``unswap_good_mm`` and ``unswap_ratio`` times below where they were (the best trades
        first, each marker once), each judged on at least ``unswap_min_pairs`` pairs (started
        from models: ``unswap_model_bad_mm``, ``unswap_model_ratio``, ``unswap_model_min_pairs``).
        The filters, the sliding window, the recent shapes and the refit history of both follow.
        """
        p = self.params
        if self._from_models:
            bad_mm, ratio = p.unswap_model_bad_mm, p.unswap_model_ratio
            min_pairs = p.unswap_model_min_pairs
        else:
            bad_mm, ratio, min_pairs = p.unswap_bad_mm, p.unswap_ratio, p.unswap_min_pairs
        ref_m = self._ref_mean
        rigid, ri, rj = self._unswap_pairs()
        has = assign >= 0
        if has.sum() < 2:  # (an empty frame has no point to index)
            return
        n = len(self._labels)
        x = np.where(has[:, None], pts[np.maximum(assign, 0)], np.nan)
        # a median error above bad_mm puts half the pairs above it, so the mean above half of
        # it: the mean over the reference pairs screens, cheaply
        e = np.abs(np.linalg.norm(x[ri] - x[rj], axis=1) - ref_m[ri, rj])
        ok = np.isfinite(e)
        n_ok = np.bincount(ri[ok], minlength=n)
        mean_e = np.bincount(ri[ok], weights=e[ok], minlength=n) / np.maximum(n_ok, 1)
        sc = np.flatnonzero(has & (n_ok >= min_pairs) & (mean_e > 0.5 * bad_mm))
        if sc.size < 2:
            return
        d = np.linalg.norm(x[sc][:, None, :] - x[None, :, :], axis=2)  # (S, M), NaN unmeasured
        bad = _row_median(np.where(rigid[sc], np.abs(d - ref_m[sc]), np.nan))
        keep = bad > bad_mm
        sc, d, bad = sc[keep], d[keep], bad[keep]
        if sc.size < 2:
            return
        # a's point as label b: d[a, k] against ref[b, k] over b's reference pairs (k ≠ a, b)
        ok_ab = rigid[sc][None, :, :] & np.isfinite(d)[:, None, :]
        cols = np.arange(sc.size)
        ok_ab[cols, :, sc] = False  # k = a
        ok_ab[:, cols, sc] = False  # k = b
        e_ab = np.where(ok_ab, np.abs(d[:, None, :] - ref_m[sc][None, :, :]), np.nan)
        n_ab = ok_ab.sum(axis=2)
        med = _row_median(e_ab.reshape(-1, n)).reshape(sc.size, sc.size)
        worst = np.fmax(med, med.T)  # both labels after the trade
        same = self._subject_of[sc][:, None] == self._subject_of[sc][None, :]
        enough = n_ab >= min_pairs
        good = same & ~np.eye(sc.size, dtype=bool) & enough & enough.T
        # clearly better: a point between two neighbours half fits either label
        good &= (worst <= p.unswap_good_mm) & (worst * ratio <= np.fmin.outer(bad, bad))
        ai, bi = np.nonzero(np.triu(good))
        if ai.size == 0:
            return
        order = np.argsort(worst[ai, bi], kind="stable")
        self._give_back(assign, sc[ai[order]], sc[bi[order]])

    def _unswap_joint(self, pts: FloatArray, assign: IntArray) -> None:
        """Give back points two neighbouring markers traded, judged on both at once (in place).

        :meth:`_unswap` wants each marker's median error over its reference pairs above
        ``unswap_bad_mm``; two wrist markers that traded points have few reference pairs
        (forearm, finger, elbow), one of them equally far from both, so the median can stay low
        while one pair is many deviations off. Here, for every two measured markers that are a
        reference pair of each other (neighbours on one rigid piece), the squared deviations
        ``z² = ((d - D) / sqrt(A² + f²))²`` of both markers to their other reference pairs
        (``f`` = ``unswap_joint_floor_mm``; ``D``, ``A`` of the first structure) are averaged as
        they are and with the two points traded; they trade when the mean is above
        ``unswap_joint_bad`` now, under ``unswap_joint_good`` traded and ``unswap_joint_ratio``
        times lower, with at least two pairs for each (the clearest first, each marker once).
        """
        p = self.params
        _, ri, rj = self._unswap_pairs()
        has = assign >= 0
        sel = (ri < rj) & has[ri] & has[rj]
        a, b = ri[sel], rj[sel]
        if a.size == 0:
            return
        n = len(self._labels)
        x = np.where(has[:, None], pts[np.maximum(assign, 0)], np.nan)
        f = p.unswap_joint_floor_mm
        ref_m, ref_sd = self._ref_mean, self._ref_sd

        def z2(label: IntArray, other: IntArray, point: IntArray) -> FloatArray:
            # ((d - D) / sqrt(A² + f²))² of `label` to `other`, `label` at `point`'s point
            d = np.linalg.norm(x[point] - x[other], axis=-1)
            scale = np.sqrt(np.nan_to_num(ref_sd[label, other], nan=np.inf) ** 2 + f * f)
            return np.where(np.isfinite(d), ((d - ref_m[label, other]) / scale) ** 2, 0.0)

        e = z2(ri, rj, ri)  # every reference pair as it is (the pair list is symmetric)
        total = np.bincount(ri, weights=e, minlength=n)
        count = np.bincount(ri, weights=has[ri] & has[rj], minlength=n)
        # a's and b's terms without their own pair (k ≠ a, b): the screen needs no trade yet
        e_ab = e[sel]
        n_a, n_b = count[a] - 1, count[b] - 1
        now = (total[a] - e_ab + total[b] - e_ab) / np.maximum(n_a + n_b, 1)
        keep = (n_a >= 2) & (n_b >= 2) & (now > p.unswap_joint_bad)
        if not keep.any():
            return
        a, b, now, n_a, n_b = a[keep], b[keep], now[keep], n_a[keep], n_b[keep]
        # each marker's reference partners, padded (ri from np.nonzero is sorted)
        first = np.searchsorted(ri, np.arange(n))
        partners = np.full((n, int(np.bincount(ri, minlength=n).max())), -1, dtype=np.intp)
        partners[ri, np.arange(ri.size) - first[ri]] = rj

        def traded(label: IntArray, point: IntArray) -> FloatArray:
            # marker `label` at the point of marker `point`, over label's reference pairs
            k = partners[label]  # (P, K)
            ok = (k >= 0) & (k != a[:, None]) & (k != b[:, None])
            kk = np.maximum(k, 0)
            val = z2(label[:, None], kk, point[:, None])
            return np.where(ok, val, 0.0).sum(axis=1)

        after = (traded(a, b) + traded(b, a)) / np.maximum(n_a + n_b, 1)
        go = (after < p.unswap_joint_good) & (after * p.unswap_joint_ratio < now)
        if go.any():
            k = np.flatnonzero(go)
            k = k[np.argsort(after[k] - now[k], kind="stable")]  # the clearest first
            self._give_back(assign, a[k], b[k])

    def _give_back(self, assign: IntArray, first: IntArray, second: IntArray) -> None:
        """Trade the points of ``first[k]`` and ``second[k]`` in order, each marker once; their
        filters, sliding window, recent shapes and refit history follow (in place)."""
        kal = self.kalman_
        assert kal is not None
        done = np.zeros(len(self._labels), dtype=bool)
        for i, j in zip(first.tolist(), second.tolist(), strict=True):
            if done[i] or done[j]:
                continue
            assign[[i, j]] = assign[[j, i]]
            kal.swap(i, j)
            self._unseen[[i, j]] = self._unseen[[j, i]]
            self._nis[[i, j]] = self._nis[[j, i]]
            self._model_est[[i, j]] = self._model_est[[j, i]]
            self._prev_pos[[i, j]] = self._prev_pos[[j, i]]
            done[[i, j]] = True
            log.info("%s and %s had traded points: given back", self._labels[i], self._labels[j])
        self._forget(np.flatnonzero(done))

    def _unswap_pairs(self) -> tuple[npt.NDArray[np.bool_], IntArray, IntArray]:
        """The reference pairs of :meth:`_unswap`: mask and index lists, cached until the
        structure changes.

        Pairs of one subject rigid in the first structure (the first training, or the subject
        model) and in the current one: ``sqrt(A² + (w·D)²)`` at most ``unswap_rigid_mm``, with
        ``w`` = ``unswap_distance_weight`` (a calm bootstrap makes a forearm look rigid to the
        head 745 mm away; seconds of motion in the refits do not, but before the first refit
        the current structure is the bootstrap's).
        """
        if self._unswap_rigid is None:
            p = self.params
            w = p.unswap_distance_weight
            same = self._subject_of[:, None] == self._subject_of[None, :]
            rigid = same & np.isfinite(self._ref_mean)
            for mean, sd in ((self._base_mean, self._ref_sd), (self._pair_mean, self._pair_sd)):
                eff = np.sqrt(np.nan_to_num(sd, nan=np.inf) ** 2 + (w * np.nan_to_num(mean)) ** 2)
                rigid &= eff <= p.unswap_rigid_mm
            np.fill_diagonal(rigid, False)
            ri, rj = np.nonzero(rigid)
            self._unswap_rigid = (rigid, ri.astype(np.intp), rj.astype(np.intp))
        return self._unswap_rigid

    def _forget(self, markers: IntArray) -> None:
        """Drop what was learned from the points of ``markers`` (after their labels were wrong).

        Their pairs leave the sliding window and fall back to the reference structure, the
        recent shapes of their bodies are refreshed when next fully measured, and the refit
        history forgets them.
        """
        if markers.size == 0:
            return
        self._stats.forget(markers)
        self._unswap_rigid = None
        self._links = None
        rows = np.isin(self._mi, markers) | np.isin(self._mj, markers)
        base_m = np.where(self._pair_valid, self._base_mean[self._mi, self._mj], np.nan)
        base_sd = np.where(self._pair_valid, self._base_sd[self._mi, self._mj], np.nan)
        back = rows & np.isfinite(base_m)
        assert self._body_mean is not None
        self._train_mean = np.where(back, base_m, self._train_mean)
        self._train_sd = np.where(back, base_sd, self._train_sd)
        self._body_mean = np.where(back, base_m, self._body_mean)
        self._body_sd = np.where(back, base_sd, self._body_sd)
        for m in markers.tolist():
            for arr, base in ((self._pair_mean, self._base_mean), (self._pair_sd, self._base_sd)):
                ok = np.isfinite(base[m])
                arr[m, ok] = base[m, ok]
                arr[ok, m] = base[ok, m]
        touched = np.any(np.isin(self._bodyset.markers, markers), axis=1)
        self._template[touched] = np.nan
        if self._history is not None:
            self._history[:, markers] = np.nan
        if self._pending_refit is not None:
            self._pending_refit.window[:, markers] = np.nan

    def _check_bodies(self, pts: FloatArray, assign: IntArray) -> npt.NDArray[np.bool_]:
        """Drop the labels of bodies that keep disagreeing with the fixed structure model.

        A pair of a body is off when its distance differs from the trained ``D`` (not the sliding
        window, which would learn a mistake) by more than ``suspect_tol_sd·A + suspect_tol_mm``;
        a body with most of its measured pairs off for ``suspect_frames`` frames in a row loses
        its labels and those of the bodies it shares markers with, which are then marked lost so
        identification places them again (in place on ``assign``). Returns the markers dropped.
        """
        p = self.params
        bs = self._bodyset
        has = assign >= 0
        both = self._pair_valid & has[self._mi] & has[self._mj]
        drop = np.zeros(len(self._labels), dtype=bool)
        if not both.any():
            self._bad_frames[:] = 0
            return drop
        pi = pts[np.maximum(assign, 0)]
        d = np.linalg.norm(pi[self._mi] - pi[self._mj], axis=2)  # D' of every body pair
        tol = p.suspect_tol_sd * np.nan_to_num(self._train_sd, nan=0.0) + p.suspect_tol_mm
        off = both & (np.abs(d - np.nan_to_num(self._train_mean, nan=0.0)) > tol)
        n_both = both.sum(axis=1)
        bad = (n_both >= 2) & (2 * off.sum(axis=1) > n_both)
        if p.link_sd_mm > 0 and self._from_models:
            # links: pairs from a body's markers to the rest of its subject that were rigid in
            # the model's training; a body whose links mostly break sits on someone else (a hand
            # that looks like the neighbour's hand it took). Not in first-frame mode: seconds of
            # tracked motion make links look more rigid than they are (-2 points at 120 Hz)
            lb, li, lj, ld, ltol = self._link_table()
            ok = has[li] & has[lj]
            dl = np.linalg.norm(
                pts[np.maximum(assign[li], 0)] - pts[np.maximum(assign[lj], 0)], axis=1
            )
            n_link = np.bincount(lb[ok], minlength=len(bad))
            n_off = np.bincount(lb[ok & (np.abs(dl - ld) > ltol)], minlength=len(bad))
            bad |= (n_link >= 2) & (2 * n_off > n_link)
        self._bad_frames = np.where(bad, self._bad_frames + 1, 0)
        hit = self._bad_frames >= p.suspect_frames
        if not hit.any():
            return drop
        table = bs.markers
        drop[table[hit][table[hit] >= 0]] = True
        touching = np.any((table >= 0) & drop[np.maximum(table, 0)], axis=1)
        drop[table[touching][table[touching] >= 0]] = True
        self._bad_frames[touching] = 0
        assign[drop] = -1
        self._unseen[drop] = np.maximum(self._unseen[drop], self._frames(p.reacquire_s))
        return drop

    def _link_table(self) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray]:
        """Per body, its rigid links to the rest of its subject: ``(body, i, j, D, tol)``."""
        if self._links is None:
            p = self.params
            table = self._bodyset.markers  # (B, W), -1 padding
            n = len(self._labels)
            m = np.maximum(table, 0)
            inside = np.zeros((table.shape[0], n), dtype=bool)
            b_of, _ = np.nonzero(table >= 0)
            inside[b_of, table[table >= 0]] = True  # each body's own markers
            sd = self._pair_sd[m]  # (B, W, N)
            same = self._subject_of[m][:, :, None] == self._subject_of[None, None, :]
            ok = (table >= 0)[:, :, None] & same & ~inside[:, None, :]
            ok &= np.isfinite(sd) & (sd <= p.link_sd_mm)
            lb, w, lj = np.nonzero(ok)  # body, then its slot, then the other marker: in order
            li = table[lb, w]
            ld = self._pair_mean[li, lj]
            ltol = p.suspect_tol_sd * self._pair_sd[li, lj] + p.suspect_tol_mm + p.link_margin_mm
            self._links = (lb, li, lj, ld, ltol)
        return self._links

    def _frames(self, seconds: float) -> int:
        """``seconds`` of capture in whole frames at this take's rate, at least one."""
        return max(1, round(seconds * self._rate))

    def _findable(self) -> npt.NDArray[np.bool_]:
        """Markers in some body of their subject model (the only ones identification finds)."""
        if self._findable_ is None:
            out = np.zeros(len(self._labels), dtype=bool)
            for k, model in enumerate(self._models or ()):
                for b in model.bodies:
                    out[int(self._model_offsets[k]) + np.array(b, dtype=np.intp)] = True
            self._findable_ = out
        return self._findable_

    def _reacquire(
        self, pts: FloatArray, assign: IntArray, kal: KalmanBank, *, now: bool = False
    ) -> None:
        """Find lost markers again by identification against the subject models (in place).

        Lost: never started, or unseen for ``reacquire_s``. The markers measured this frame
        anchor their subjects; the points they took are excluded. Found markers restart their
        filters at the new point. ``now``: run this frame whatever the schedule.

        With an :class:`~mocaplabel.core.background.Identifier` the job is handed to it and
        labeling goes on; its result is taken in the frame it comes back
        (:meth:`_collect`), and no other job is sent while one is out.
        """
        if self._job is not None:
            # one job out at a time; and in the frame its result is taken, the markers it found
            # have restarted filters, so they would look lost to a new request
            self._collect(pts, assign, kal)
            return
        job = self._identify_request(pts, assign, kal, now=now)
        if job is None:
            return
        if self._identifier is None:
            ident = job.job.run()
            found = [s.assign for s in ident.subjects]
            self._take_found(job, found, [s.n_found for s in ident.subjects], pts, assign, kal)
            return
        self._identifier.submit(job.job)
        self._job = job

    def _collect(self, pts: FloatArray, assign: IntArray, kal: KalmanBank) -> None:
        """Take the result of the job out, if it is back (in place on ``assign``).

        The points it found, in the job's frame, are followed through the frames since
        (:func:`~mocaplabel.core.background.follow_points`: nearest free point, within
        ``background_speed_mm_s`` of capture time per frame before a point's step is known and
        ``background_gate_mm`` plus ``background_accel_mm_s2``·dt² after); a result older than
        ``background_max_lag_s`` is dropped (the next job looks afresh). Until the result is
        back, each frame's points and which of them are free are kept, at most
        ``background_max_lag_s`` of them.
        """
        p = self.params
        job = self._job
        assert job is not None and self._identifier is not None
        try:
            back = self._identifier.poll()
        except MocapLabelError as exc:
            self._drop_identifier(exc)
            return
        max_lag = max(1, round(p.background_max_lag_s * self._rate))
        if back is None or back[0] != job.job.tag:
            if len(job.frames) < max_lag:
                job.frames.append((pts.copy(), self._free_for(job, pts, assign)))
            return
        self._job = None
        if self._frame - job.frame > max_lag:
            age = self._frame - job.frame
            log.debug("%s: identification result %d frames old dropped", self.name, age)
            return
        ident = back[1]
        frames = [*job.frames, (pts, self._free_for(job, pts, assign))]
        starts = [
            np.where((s.assign >= 0)[:, None], job.job.points[np.maximum(s.assign, 0)], np.nan)
            for s in ident.subjects
        ]
        if not starts:
            return
        dt = 1.0 / self._rate
        followed = follow_points(
            np.concatenate(starts),
            frames,
            p.background_speed_mm_s * dt + p.background_gate_mm,
            p.background_gate_mm + p.background_accel_mm_s2 * dt * dt,
        )
        found = np.split(followed, np.cumsum([s.shape[0] for s in starts])[:-1])
        n_found = [int(np.count_nonzero(f >= 0)) for f in found]
        self._take_found(job, found, n_found, pts, assign, kal)

    def _free_for(self, job: _Pending, pts: FloatArray, assign: IntArray) -> npt.NDArray[np.bool_]:
        """``(P,)`` points a result of ``job`` may take: not held by markers it does not replace."""
        free = np.ones(pts.shape[0], dtype=bool)
        held = (assign >= 0) & ~job.in_whole
        free[assign[held]] = False
        return free

    def _identify_params(self) -> IdentifyParams | None:
        """The parameters identification jobs run with (``None``: its defaults)."""
        p = self.params
        if self._from_models:
            return p.identify
        from mocaplabel.core.identify import IdentifyParams

        # models fitted to a second of calm training know only its poses: a kick's leg is
        # farther from the hip than any of them; the chain of rigid links bounds it instead
        # (and their A, small everywhere, would take loose mates for rigid hubless bodies)
        base = p.identify or IdentifyParams()
        return replace(
            base,
            chain_ranges=p.window_chain_ranges or base.chain_ranges,
            hubless_bodies=p.window_hubless,
        )

    def _prepare_identify(self) -> None:
        """Have the subject models' identification tables built now, where jobs will run
        (:func:`~mocaplabel.core.identify.prepare`), not in the first frame that needs them."""
        if self._models is None:
            return
        # imported here in any case: an identifier's results are its classes
        from mocaplabel.core.identify import prepare

        if self._identifier is not None:
            try:
                self._identifier.prepare(self._models, self._identify_params())
                return
            except MocapLabelError as exc:  # as when a job fails: identify here from now on
                self._drop_identifier(exc)
        prepare(self._models, self._identify_params())

    def _drop_identifier(self, exc: MocapLabelError) -> None:
        """The identifier failed: say so once, and identify inside :meth:`label` from now on."""
        log.error(
            "%s: background identification failed (%s); identifying in the labeling thread "
            "from now on",
            self.name,
            exc,
        )
        self._identifier = None
        self._job = None

    def _models_changed(self) -> None:
        """An identifier gets new models at once, to build their tables while it is idle, not
        in the next job; inside :meth:`label`, identification builds them when it first needs
        them."""
        if self._identifier is not None:
            self._prepare_identify()

    def _identify_request(
        self, pts: FloatArray, assign: IntArray, kal: KalmanBank, *, now: bool = False
    ) -> _Pending | None:
        """What to look for this frame, as a job (``None``: nothing, or not due)."""
        p = self.params
        models = self._models
        assert models is not None
        stale = (~kal.alive | (self._unseen + 1 >= self._frames(p.reacquire_s))) & self._findable()
        if p.reacquire_bodies:
            # a marker none of whose bodies has a point this frame (a hand that outran its
            # filters with all its body-mates) is looked for at once, not after reacquire_s
            table = self._bodyset.markers
            held = assign[np.maximum(table, 0)] >= 0
            alone = ~np.any((table >= 0) & held, axis=1)  # bodies with no point this frame
            orphaned = np.zeros(len(self._labels), dtype=bool)
            orphaned[table[alone][table[alone] >= 0]] = True
            with_mate = np.zeros(len(self._labels), dtype=bool)
            with_mate[table[~alone][table[~alone] >= 0]] = True
            recent = orphaned & ~with_mate & (assign < 0) & self._findable() & ~stale
            stale |= recent
        else:
            recent = np.zeros(len(self._labels), dtype=bool)
        lost = (assign < 0) & stale
        free = self._findable() & (assign < 0)
        if not (stale.any() or free.any()) or pts.shape[0] == 0:
            return None
        off = self._model_offsets
        findable = self._findable()
        n_models = len(models)
        # a subject that lost most of its markers is identified afresh, its remaining labels
        # included (they may be wrong: points of a returning subject taken one by one)
        # (stale markers, or markers without a point this frame: a subject that lost its
        # markers in a fast move may take a few wrong points, so no marker stays unseen long)
        n_find = np.add.reduceat(findable.astype(np.intp), off[:-1])
        n_stale = np.add.reduceat(stale.astype(np.intp), off[:-1])
        n_free = np.add.reduceat(free.astype(np.intp), off[:-1])
        if not p.reidentify_free:
            n_free = n_stale
        whole = np.maximum(n_stale, n_free) >= p.reidentify_fraction * np.maximum(1, n_find)
        if self._last_whole.shape[0] != n_models:
            self._last_whole = np.full(n_models, -1_000_000, dtype=np.intp)
        limit = p.reidentify_per_frame if self._identifier is None else 0
        if limit > 0 and whole.sum() > limit:
            # identification from nothing costs tens of ms per subject: the subjects waited
            # longest go first, the others next frame (the frame budget holds; off the
            # labeling path all go in one job: one job is out at a time)
            order = np.flatnonzero(whole)[np.argsort(self._last_whole[whole], kind="stable")]
            whole[order[limit:]] = False
        self._last_whole[whole] = self._frame
        due = self._frame - self._last_identify >= self._frames(p.identify_every_s)
        if not (whole.any() or due or now):
            return None
        self._last_identify = self._frame  # the schedule runs whether or not anything is lost
        if not whole.any() and not lost.any():
            return None
        have = assign >= 0
        in_whole = np.repeat(whole, np.diff(off))
        exclude = np.zeros(pts.shape[0], dtype=bool)
        exclude[assign[have & ~in_whole]] = True
        pos = np.full((len(self._labels), 3), np.nan)
        pos[have] = pts[assign[have]]
        looked = [k for k in range(n_models) if whole[k] or lost[off[k] : off[k + 1]].any()]
        wanted = [
            findable[off[k] : off[k + 1]] if whole[k] else lost[off[k] : off[k + 1]] for k in looked
        ]
        known = [None if whole[k] else pos[off[k] : off[k + 1]] for k in looked]
        id_params = self._identify_params()
        self._job_tag += 1
        job = IdentifyJob(
            tag=self._job_tag,
            models=models,
            looked=tuple(looked),
            points=pts.copy() if self._identifier is not None else pts,
            params=id_params,
            exclude=exclude,
            wanted=tuple(wanted),
            known=tuple(known),
        )
        return _Pending(job, self._frame, whole.copy(), recent.copy(), in_whole, [])

    def _take_found(
        self,
        job: _Pending,
        found_assign: Sequence[IntArray],
        n_found: Sequence[int],
        pts: FloatArray,
        assign: IntArray,
        kal: KalmanBank,
    ) -> None:
        """Take what identification found (per looked-for subject, its markers' points in this
        frame, -1 where none) into ``assign`` (in place); found markers restart their filters."""
        p = self.params
        off = self._model_offsets
        findable = self._findable()
        whole, recent = job.whole, job.recent
        looked, wanted = job.job.looked, job.job.wanted
        fresh = np.zeros(len(self._labels), dtype=bool)
        for k, want, found, n in zip(looked, wanted, found_assign, n_found, strict=True):
            block = slice(int(off[k]), int(off[k + 1]))
            if whole[k]:
                if n < p.reidentify_min_markers:
                    continue
                # a subject still mostly labeled says where it is: a finding away from its
                # points is a look-alike (another instance of the same person)
                old = assign[block].copy()
                both = (old >= 0) & (found >= 0)
                mostly = 2 * (old >= 0).sum() >= findable[block].sum()
                if p.reidentify_near_mm > 0 and mostly and both.sum() >= 3:
                    d = np.linalg.norm(pts[found[both]] - pts[old[both]], axis=1)
                    if np.median(d) > p.reidentify_near_mm:
                        continue
                assign[block] = found
                changed = off[k] + np.flatnonzero((found >= 0) & (found != old))
                kal.alive[changed] = False
                fresh[changed] = True
                continue
            got = (found >= 0) & want
            # a marker lost only this frame is still near its prediction (not a look-alike's)
            near = recent[block] & got
            if near.any():
                d = np.linalg.norm(pts[found[near]] - kal.pos[block][near], axis=1)
                got[np.flatnonzero(near)[d > p.reacquire_near_mm]] = False
            idx = off[k] + np.flatnonzero(got)
            if idx.size:
                assign[idx] = found[got]
                kal.alive[idx] = False  # restart at the new point (KalmanBank.update)
                fresh[idx] = True
        # a subject identified afresh without success kept its old points, which identification
        # may just have given to someone else: one point, one marker (the new finding wins)
        has = np.flatnonzero(assign >= 0)
        if has.size > 1:  # (no marker holding a point: nothing to check, nor to index)
            order = has[np.lexsort((~fresh[has], assign[has]))]
            dup = np.concatenate([[False], assign[order][1:] == assign[order][:-1]])
            assign[order[dup]] = -1

    def _adopt_orphans(self, pts: FloatArray, assign: IntArray) -> None:
        """Label markers in no rigid body (never tracked in training) from a sibling subject.

        A marker absent from the labeled first frame and the training window has no ``D``/``A``
        of its own. Another subject wearing the same marker set has it in a body: that subject's
        pose of the marker and its body-mates this frame, scaled to this subject and fitted
        (Kabsch) to the mates measured here, says roughly where the marker should be (people
        and marker placements differ, so the gate is wide). The free point nearest that
        estimate, within ``orphan_gate_mm``, whose distances to the mates hold (within
        ``orphan_tol_mm``) for ``orphan_frames`` frames in a row, is the marker (in place on
        ``assign``); a ghost does not stay put on a body. The refit then clusters it into the
        subject's bodies.
        """
        p = self.params
        o = self._orphans
        assert o is not None
        got = assign >= 0
        todo = ~got[o.marker] & got[o.donor]
        mates = o.mates  # (B, k) markers of this subject, -1 padding
        has = (mates >= 0) & got[np.maximum(mates, 0)] & got[o.donor_mates]
        src = pts[np.maximum(assign[o.donor_mates], 0)]  # the sibling's pose this frame
        src_v = pts[np.maximum(assign[o.donor], 0)]
        ok = todo & (has.sum(axis=1) >= 3)
        free = np.ones(pts.shape[0], dtype=bool)
        free[assign[assign >= 0]] = False
        streak = np.where(ok, o.streak, 0)
        if ok.any() and free.any():
            r = np.flatnonzero(ok)
            w = has[r].astype(np.float64)
            dst = np.where(has[r][:, :, None], pts[assign[np.maximum(mates[r], 0)]], 0.0)
            sv = np.where(has[r][:, :, None], src[r], 0.0)
            cs = (w[:, :, None] * sv).sum(axis=1) / w.sum(axis=1)[:, None]
            cd = (w[:, :, None] * dst).sum(axis=1) / w.sum(axis=1)[:, None]
            spread_s = np.sqrt((w * ((sv - cs[:, None]) ** 2).sum(axis=2)).sum(axis=1))
            spread_d = np.sqrt((w * ((dst - cd[:, None]) ** 2).sum(axis=2)).sum(axis=1))
            scale = spread_d / np.maximum(spread_s, 1e-9)  # people differ in size
            scaled = cs[:, None] + scale[:, None, None] * (sv - cs[:, None])
            rot, t = kabsch(scaled, dst, w)
            v = cs + scale[:, None] * (src_v[r] - cs)
            est = np.einsum("bij,bj->bi", rot, v) + t
            fidx = np.flatnonzero(free)
            d2 = ((est[:, None, :] - pts[fidx][None]) ** 2).sum(axis=2)
            near = np.argmin(d2, axis=1)
            hit = d2[np.arange(r.size), near] <= p.orphan_gate_mm**2
            cand = fidx[near]
            dist = np.linalg.norm(pts[cand][:, None, :] - dst, axis=2)  # to each mate
            last = o.dist[r]
            both = has[r] & np.isfinite(last)
            held = np.where(both, np.abs(dist - np.nan_to_num(last)) <= p.orphan_tol_mm, True)
            held = held.all(axis=1) & (both.sum(axis=1) >= 3)
            streak[r] = np.where(hit, np.where(held, o.streak[r] + 1, 1), 0)
            o.dist[r] = np.where(hit[:, None] & has[r], dist, np.nan)
            sure = hit & (streak[r] >= p.orphan_frames)
            take, pick = o.marker[r[sure]], cand[sure]
            order = np.argsort(-streak[r[sure]], kind="stable")  # the longest streak first
            take, pick = take[order], pick[order]
            _, first_m = np.unique(take, return_index=True)
            take, pick = take[first_m], pick[first_m]
            _, first_p = np.unique(pick, return_index=True)  # one point, one marker
            assign[take[first_p]] = pick[first_p]
        o.dist[~ok] = np.nan
        o.streak[:] = streak

    def _adapt_noise(self, kal: KalmanBank, measured: npt.NDArray[np.bool_], y: FloatArray) -> None:
        """Covariance matching: scale each marker's ``q`` until its innovations fit ``S``.

        The training window is calm; a foot in swing or a hand in a throw is not. The normalised
        innovation squared ``ν = |y - x⁻|² / (3 S)`` (Eq. 4's ``S``) should average 1; its moving
        average ``ν̄`` multiplies ``q`` by ``ν̄^β`` each frame, bounded below by the learned ``q``.
        """
        p = self.params
        beta = p.noise_adaptation
        s = kal.innovation_var()
        innov2 = np.where(measured[:, None], y - kal.pos, 0.0) ** 2
        nis = np.minimum(innov2.sum(axis=1) / (3.0 * s), p.nis_clip)
        self._nis = np.where(measured, (1.0 - beta) * self._nis + beta * nis, self._nis)
        q = kal.q * np.where(measured, self._nis**beta, 1.0)
        kal.q = np.clip(q, self._q_floor, p.q_max)

    def _unflatten(self, values: FloatArray) -> FloatArray:
        out = np.full(self._pair_valid.shape, np.nan)
        out.ravel()[self._flat_pairs] = values
        return out

    def _update_template(self, positions: FloatArray, known: npt.NDArray[np.bool_]) -> None:
        """Bodies whose every marker has a position this frame take it as their recent shape."""
        table = self._bodyset.markers
        slot = np.maximum(table, 0)
        full = np.where(table >= 0, known[slot], True).all(axis=1)
        if full.any():
            self._template[full] = np.where(
                (table[full] >= 0)[:, :, None], positions[slot[full]], np.nan
            )

    def _drop_claimed(
        self, pts: FloatArray, m2: FloatArray, cand: IntArray, cm2: FloatArray, dt: float
    ) -> None:
        """Markers unseen last frame lose the candidates that a tracked marker claims (in place).

        A point is claimed by the marker measured last frame that predicts it best, when that
        marker's ``m²`` (Eq. 3-4 gate) is at most ``claim_chi2``; it stays a candidate of a
        marker unseen last frame only if that marker is expected within ``claim_mm`` of it.
        The unseen marker's covariance has grown, so ``m²`` alone would let it in from 20 or
        30 mm away (see :class:`OnlineParams`). Where it is expected: last frame's estimate from
        its rigid bodies moved on by its filter's velocity, or, without one, the filter's
        prediction (which coasts: a hidden foot marker's filter drifted 58 mm in 11 frames
        while its body estimate stayed within 5 mm).
        """
        p = self.params
        kal = self.kalman_
        assert kal is not None
        tracked = (self._unseen == 0) & kal.alive
        back = ~tracked & kal.alive
        if not tracked.any() or not back.any() or pts.shape[0] == 0:
            return
        claim = np.where(tracked[:, None], m2, np.inf).min(axis=0) <= p.claim_chi2  # (P,)
        rows = np.flatnonzero(back)
        body = self._model_est[rows] + kal.vel[rows] * dt
        at = np.where(np.isfinite(body), body, kal.pos[rows])
        c = cand[rows]
        has = c >= 0
        safe = np.maximum(c, 0)
        dist = np.linalg.norm(pts[safe] - at[:, None, :], axis=2)
        drop = has & claim[safe] & (dist > p.claim_mm)
        if drop.any():
            c[drop] = -1
            left = np.where(drop, np.inf, cm2[rows])
            # the candidates left first, best first (Algorithm 1 reads a row's first few)
            order = np.argsort(left, axis=1, kind="stable")
            cand[rows] = np.take_along_axis(c, order, axis=1)
            cm2[rows] = np.take_along_axis(left, order, axis=1)

    def _track(self, pts: FloatArray, elapsed: int = 1) -> FrameResult:
        p = self.params
        kal = self.kalman_
        assert kal is not None
        n_markers = len(self._labels)
        dt = elapsed / self._rate
        kal.predict(dt)

        # 1. candidates from the motion model: Mahalanobis gate, best K (Eq. 3-4)
        k = min(p.candidates if elapsed < p.skipped_from else p.candidates_skipped, pts.shape[0])
        if k > 0:
            m2 = kal.mahalanobis_sq(pts, min_var=p.min_innovation_sd_mm**2)
            m2[~kal.alive] = np.inf
            # the best K within the gate, best first: the few (marker, point) pairs inside it,
            # sorted by marker then m², ranked within each marker (no sort of whole rows)
            rows, cols = np.nonzero(m2 <= p.gate_chi2)
            vals = m2[rows, cols]
            order = np.lexsort((cols, vals, rows))
            rows, cols, vals = rows[order], cols[order], vals[order]
            rank = np.arange(rows.size) - np.searchsorted(rows, rows, side="left")
            top = rank < k
            cand = np.full((n_markers, k), -1, dtype=np.intp)
            cm2 = np.full((n_markers, k), np.inf)
            cand[rows[top], rank[top]] = cols[top]
            cm2[rows[top], rank[top]] = vals[top]
            if p.claim_mm > 0:
                self._drop_claimed(pts, m2, cand, cm2, dt)
            cand = cap_candidates(self._bodyset, cand, p.fit.max_combinations)
        else:
            cand = np.full((n_markers, 1), -1, dtype=np.intp)
            cm2 = np.full((n_markers, 1), np.inf)

        # 2. Algorithm 1 with the current structure model (Eq. 5)
        mean, sd = self._link_stats()
        fit = fit_rigid_bodies(self._bodyset, mean, sd, pts, cand, cm2, p.fit)
        assign = fit.assign.copy()
        if p.repair_far_chi2 > 0 and k > 0:
            _repair(assign, cand, cm2, p.repair_far_chi2, p.repair_near_chi2)
        rescued = None
        if p.rescue_chi2 > 0 and k > 0:
            s_raw = kal.innovation_var()
            ratio = np.maximum(s_raw, p.min_innovation_sd_mm**2) / s_raw
            unassigned = assign < 0
            _rescue(assign, cand, cm2 * ratio[:, None], p.rescue_chi2)  # the filter's own gate
            rescued = unassigned & (assign >= 0)
        if p.second_gate_chi2 > 0 and k > 0:
            self._second_pass(pts, assign, m2, sd, mean)
        if p.reacquire and self._models is not None:
            dropped = None
            if p.suspect_frames > 0 and (self._refits > 0 or self._from_models):
                held = assign.copy()
                dropped = self._check_bodies(pts, assign)
            self._reacquire(pts, assign, kal, now=dropped is not None and bool(dropped.any()))
            if dropped is not None and p.suspect_keep and dropped.any():
                # identification placed none of them elsewhere: the labels were right and the
                # structure is what changed (the tracker would retake them next frame anyway)
                taken = np.zeros(pts.shape[0], dtype=bool)
                taken[assign[assign >= 0]] = True
                back = dropped & (assign < 0)
                back[back] = ~taken[held[back]]
                assign[back] = held[back]
        if p.orphan_frames > 0 and self._orphans is not None:
            self._adopt_orphans(pts, assign)
        if p.unswap:
            self._unswap(pts, assign)
            if p.unswap_joint and self._frame % self._frames(p.unswap_joint_every_s) == 0:
                self._unswap_joint(pts, assign)
        if rescued is not None and p.rescue_link_mm > 0:
            self._drop_contradicted(pts, assign, rescued, mean, sd, dt)
        if p.twin_mm > 0:
            self._twins(pts, assign, m2 if k > 0 else None)
        if p.near_margin > 0 and k > 0:
            self._near_points(pts, assign, m2, mean, sd)
        measured = assign >= 0

        # 3. recovery of markers left without a point
        positions = np.full((n_markers, 3), np.nan)
        positions[measured] = pts[assign[measured]]
        table = self._bodyset.markers
        slot = np.maximum(table, 0)
        current = np.where((table >= 0)[:, :, None], positions[slot], np.nan)
        seen_slots = (table >= 0) & measured[slot]
        # only bodies missing a marker need an estimate (each body's is computed alone)
        gaps = np.flatnonzero(((table >= 0) & ~seen_slots).any(axis=1))
        est = np.full(current.shape, np.nan)
        if gaps.size:
            tmpl, cur, seen_g = self._template[gaps], current[gaps], seen_slots[gaps]
            disp = recover_displacement(tmpl, cur, seen_g)
            if p.recovery == "rigid":
                rigid_est = recover_rigid(tmpl, cur, seen_g)
                est[gaps] = np.where(np.isnan(rigid_est), disp, rigid_est)
            else:
                est[gaps] = disp
        n_seen = seen_slots.sum(axis=1)
        want = (table >= 0) & ~seen_slots & np.all(np.isfinite(est), axis=2)
        b_idx, s_idx = np.nonzero(want)
        rec = np.full((n_markers, 3), np.nan)
        rec_conf = np.zeros(n_markers)
        if b_idx.size:
            mk = table[b_idx, s_idx]
            order = np.lexsort((-n_seen[b_idx], mk))  # per marker, the body seeing most first
            mk, bsel, ssel = mk[order], b_idx[order], s_idx[order]
            first = np.concatenate([[True], mk[1:] != mk[:-1]])
            mk, bsel, ssel = mk[first], bsel[first], ssel[first]
            rec[mk] = est[bsel, ssel]
            rec_conf[mk] = 0.5 * n_seen[bsel] / np.maximum(self._bodyset.sizes[bsel], 1)
            if p.body_gate_mm > 0:
                rigid = n_seen[bsel] >= 3  # a Kabsch fit, not displacement vectors
                got = _take_near(pts, assign, mk[rigid], rec[mk[rigid]], p.body_gate_mm)
                if got.size:
                    measured[got] = True
                    positions[got] = pts[assign[got]]
                    rec[got] = np.nan
        unseen = self._unseen + elapsed
        unseen[measured] = 0
        by_model = np.all(np.isfinite(rec), axis=1)
        predict = ~measured & ~by_model & kal.alive & (unseen <= p.predict_frames)
        rec[predict] = kal.pos[predict]
        rec_conf[predict] = 0.1
        recovered = ~measured & np.all(np.isfinite(rec), axis=1)
        positions[recovered] = rec[recovered]

        # 4. updates: motion model (Eq. 3-4), structure model (Eq. 1-2), recent shapes
        if p.noise_adaptation > 0:
            self._adapt_noise(kal, measured & kal.alive, positions)
        kal.update(measured, np.where(measured[:, None], positions, 0.0))
        if by_model.any() and p.recovered_sd_mm > 0:
            # the longer a marker is unseen, the less its model estimate is trusted
            r_rec = (
                p.recovered_sd_mm**2 * (1.0 + p.recovered_growth * unseen.astype(np.float64)) ** 2
            )
            kal.update(~measured & by_model, np.where(by_model[:, None], rec, 0.0), r_rec)
        kal.damp_velocity(~measured, p.velocity_decay)
        self._unseen = unseen
        self._stats.push(np.nan_to_num(positions), measured)
        mean_w, sd_w, cnt = self._stats.stats()
        mean_w = self._unflatten(mean_w)
        sd_w = self._unflatten(sd_w)
        cnt_w = self._unflatten(cnt)
        enough = cnt_w >= 3
        self._body_mean = np.where(enough, mean_w, self._train_mean)
        self._body_sd = np.where(enough, sd_w, self._train_sd)
        self._update_template(
            positions, (measured | recovered) if p.template_from_recovered else measured
        )
        if self._pending_models is not None:
            self._refit_next_model()
        self._remember(positions, measured)
        self._model_est = np.where(by_model[:, None], rec, np.nan)
        self._prev_pos = np.where(measured[:, None], positions, np.nan)

        confidence = np.where(measured, np.clip(fit.marker_score, 0.0, 1.0), rec_conf)
        estimates = np.where(recovered[:, None], positions, np.nan)
        return FrameResult.from_assignment(pts, assign, estimates, confidence)


def displacement_labeler(*, without: Sequence[str] = ()) -> OnlineLabeler:
    """The online labeler with the paper's displacement-vector recovery (for side-by-side runs)."""
    return OnlineLabeler(OnlineParams(recovery="displacement"), without=without)


@dataclass
class _Pending:
    """An identification job out (or about to run): what it was for, and the frames since."""

    job: IdentifyJob
    frame: int  #: the labeler's frame count when it was made
    whole: npt.NDArray[np.bool_]  #: (S,) subjects identified afresh
    recent: npt.NDArray[np.bool_]  #: (M,) markers lost only this frame
    in_whole: npt.NDArray[np.bool_]  #: (M,) markers of those subjects
    #: per frame since: its points and which of them the result may take
    frames: list[tuple[FloatArray, npt.NDArray[np.bool_]]]


@dataclass
class _Refit:
    """A structure refit in progress: its window and what the subjects done so far gave."""

    window: FloatArray
    bodies: list[IntArray]
    mean: FloatArray
    sd: FloatArray
    next_subject: int = 0
    frames: dict[int, npt.NDArray[np.bool_]] = field(default_factory=dict)


@dataclass
class _Orphans:
    """Markers in no rigid body, each with a sibling subject that has the same marker.

    ``marker``: the orphans ``(B,)`` (one row per sibling); ``donor``: the sibling's marker of
    the same name; ``mates``: this subject's markers that share a body with the donor marker in
    the sibling ``(B, k)`` (-1 padding), ``donor_mates``: the sibling's markers of those names;
    ``streak``, ``dist``: frames in a row a candidate point kept its distances to the mates,
    and those distances.
    """

    marker: IntArray
    donor: IntArray
    mates: IntArray
    donor_mates: IntArray
    streak: IntArray
    dist: FloatArray


def _orphan_table(
    bodies: list[IntArray], labels: Sequence[str], subject_of: IntArray
) -> _Orphans | None:
    """The :class:`_Orphans` of a structure (None when no marker outside a body has a sibling)."""
    n = len(labels)
    in_body = np.zeros(n, dtype=bool)
    for b in bodies:
        in_body[b] = True
    if in_body.all():
        return None
    names = [x.partition(":")[2] or x for x in labels]
    where = {(int(subject_of[i]), names[i]): i for i in range(n)}
    rows: list[tuple[int, int, list[int], list[int]]] = []
    for u in np.flatnonzero(~in_body):
        s = int(subject_of[u])
        for d in np.unique(subject_of):
            v = where.get((int(d), names[u]))
            if d == s or v is None or not in_body[v]:
                continue
            near = np.unique(np.concatenate([b for b in bodies if v in b]))
            pairs = [
                (where[(s, names[m])], int(m))
                for m in near
                if m != v and (s, names[m]) in where and in_body[where[(s, names[m])]]
            ]
            if len(pairs) >= 3:
                rows.append((int(u), v, [a for a, _ in pairs], [c for _, c in pairs]))
    if not rows:
        return None
    k = max(len(r[2]) for r in rows)
    mates = np.full((len(rows), k), -1, dtype=np.intp)
    donor_mates = np.zeros((len(rows), k), dtype=np.intp)
    for i, r in enumerate(rows):
        mates[i, : len(r[2])] = r[2]
        donor_mates[i, : len(r[3])] = r[3]
    return _Orphans(
        marker=np.array([r[0] for r in rows], dtype=np.intp),
        donor=np.array([r[1] for r in rows], dtype=np.intp),
        mates=mates,
        donor_mates=donor_mates,
        streak=np.zeros(len(rows), dtype=np.intp),
        dist=np.full((len(rows), k), np.nan),
    )


def _row_median(values: FloatArray) -> FloatArray:
    """Median of each row over its finite entries (NaN for a row with none); sorting puts NaN
    last, so the middle of the first ``count`` entries is taken (no masked arrays: fast)."""
    count = np.isfinite(values).sum(axis=1)
    srt = np.sort(values, axis=1)
    lo = np.take_along_axis(srt, np.maximum((count - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(srt, np.maximum(count // 2, 0)[:, None], axis=1)[:, 0]
    return np.where(count > 0, 0.5 * (lo + hi), np.nan)


def _repair(assign: IntArray, cand: IntArray, cm2: FloatArray, far: float, near: float) -> None:
    """Undo Algorithm 1 choices the motion model flatly contradicts (in place).

    Eq. 5 only sees distances: where a body's ``D`` lags its motion, a ghost can fit the links a
    little better than the marker's own point. A marker that took a point far outside its
    prediction (``m² > far``) while a point right on it (``m² < near``) is free takes that
    point. (Handing a point from one marker to another this way was tried and dropped: on
    near-symmetric bodies one wrong hand-over became a swap that lasted for the rest of a take.)
    """
    hit = (cand == assign[:, None]) & (assign[:, None] >= 0)
    m2_now = np.where(hit.any(axis=1), np.where(hit, cm2, np.inf).min(axis=1), np.inf)
    far_m = (assign >= 0) & (m2_now > far)
    if not far_m.any():
        return
    taken = np.zeros(int(max(cand.max(), assign.max())) + 2, dtype=bool)
    taken[assign[assign >= 0]] = True
    near_c = far_m[:, None] & (cand >= 0) & ~taken[np.maximum(cand, 0)] & (cm2 < near)
    rows = np.flatnonzero(near_c.any(axis=1))
    if rows.size:
        best = np.argmin(np.where(near_c[rows], cm2[rows], np.inf), axis=1)
        pts_b = cand[rows, best]
        _, keep = np.unique(pts_b, return_index=True)  # one marker per point
        assign[rows[keep]] = pts_b[keep]


def _take_near(
    pts: FloatArray, assign: IntArray, markers: IntArray, est: FloatArray, radius: float
) -> IntArray:
    """Markers without a point take the free point nearest their rigid-body estimate.

    ``est`` ``(n, 3)`` are the Kabsch estimates of ``markers``; a point within ``radius`` mm that
    no marker took is given, one-to-one (Hungarian on distance). Returns the markers that got one
    (``assign`` is updated in place).
    """
    if markers.size == 0 or pts.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    free = np.ones(pts.shape[0], dtype=bool)
    free[assign[assign >= 0]] = False
    cols = np.flatnonzero(free)
    if cols.size == 0:
        return np.zeros(0, dtype=np.intp)
    d = np.linalg.norm(est[:, None, :] - pts[cols][None, :, :], axis=2)
    ok = d <= radius
    rows = np.flatnonzero(ok.any(axis=1))
    if rows.size == 0:
        return np.zeros(0, dtype=np.intp)
    cost = np.where(ok[rows], d[rows], 1.0e9)
    r, c = linear_sum_assignment(cost)
    good = cost[r, c] < 1.0e9
    got = markers[rows[r[good]]]
    assign[got] = cols[c[good]]
    return got


def _rescue(assign: IntArray, cand: IntArray, cm2: FloatArray, chi2: float) -> None:
    """Give markers Algorithm 1 left unassigned the unclaimed point their motion model is sure of.

    Only points no marker took, within the tight Mahalanobis gate ``chi2``, matched one-to-one
    (Hungarian on squared Mahalanobis distance). This keeps a marker whose body was trained stiffer
    than it moves from being dropped for good: once measured again its links re-learn.
    """
    free = assign < 0
    if not free.any():
        return
    taken = np.zeros(int(max(cand.max(), assign.max())) + 2, dtype=bool)
    taken[assign[assign >= 0]] = True
    ok = free[:, None] & (cand >= 0) & (cm2 <= chi2)
    ok &= ~taken[np.maximum(cand, 0)]
    rows = np.flatnonzero(ok.any(axis=1))
    if rows.size == 0:
        return
    cols = np.unique(cand[rows][ok[rows]])
    cost = np.full((rows.size, cols.size), 1.0e9)
    rr, kk = np.nonzero(ok[rows])
    cc = np.searchsorted(cols, cand[rows[rr], kk])
    cost[rr, cc] = np.minimum(cost[rr, cc], cm2[rows[rr], kk])
    r, c = linear_sum_assignment(cost)
    good = cost[r, c] < 1.0e9
    assign[rows[r[good]]] = cols[c[good]]


def _last_known(window: FloatArray) -> FloatArray:
    """Each marker's last finite position in ``(T, M, 3)`` (NaN if never seen)."""
    seen = np.all(np.isfinite(window), axis=2)
    t = window.shape[0] - 1 - np.argmax(seen[::-1], axis=0)
    out = window[t, np.arange(window.shape[1])]
    out[~seen.any(axis=0)] = np.nan
    return out


class ModelStartLabeler:
    """The online labeler started from subject models, behind the first-frame interface.

    For side-by-side evaluations: :meth:`start` ignores the labeled frame (only its labels are
    checked against the models') and starts from ``models`` alone, so every subject is found
    by identification.
    """

    def __init__(
        self,
        models: Sequence[SubjectModel],
        params: OnlineParams | None = None,
        *,
        name: str = "online-models",
        identifier: Identifier | None = None,
    ) -> None:
        self.name = name
        self.models = tuple(models)
        self.online = OnlineLabeler(params, name=name, identifier=identifier)

    @property
    def labels(self) -> tuple[str, ...]:
        return self.online.labels

    def start(self, labels: Sequence[str], first_frame: FloatArray, rate: float) -> None:
        expected = tuple(label for m in self.models for label in m.labels)
        if tuple(labels) != expected:
            raise InputError(
                f"the models' {len(expected)} labels are not the frame's {len(labels)} labels "
                "in the same order"
            )
        self.online.start_models(self.models, rate)

    def label(self, points: FloatArray, *, elapsed: int = 1) -> FrameResult:
        return self.online.label(points, elapsed=elapsed)

    def body_scale(self) -> FloatArray:
        return self.online.body_scale()

    def interchangeable_subjects(self) -> list[list[str]]:
        """Groups of subject names that are instances of one model, in model order.

        Models whose arrays are the same objects (:meth:`SubjectModel.instances`,
        :meth:`SubjectModel.renamed`) or equal, marker by marker name (one model listing its
        markers in another order), are instances: which of them is which person is arbitrary
        (QTM's ``--count``), so an evaluation may match their names over a whole run. Every
        subject is in exactly one group; a subject with a model of its own is a group of one.
        """
        groups: list[tuple[SubjectModel, list[str]]] = []
        for model in self.models:
            for first, names in groups:
                if self._same_model(first, model):
                    names.append(model.name)
                    break
            else:
                groups.append((model, [model.name]))
        return [names for _, names in groups]

    @staticmethod
    def _same_model(a: SubjectModel, b: SubjectModel) -> bool:
        if a is b:
            return True
        if sorted(a.markers) != sorted(b.markers) or len(a.bodies) != len(b.bodies):
            return False
        where = {x: i for i, x in enumerate(b.markers)}
        p = np.array([where[x] for x in a.markers], dtype=np.intp)  # a's marker i is b's p[i]
        sq = np.ix_(p, p)
        pairs = [
            (a.mean, b.mean[sq]),
            (a.sd, b.sd[sq]),
            (a.count, b.count[sq]),
            (a.dist_min, b.dist_min[sq]),
            (a.dist_max, b.dist_max[sq]),
            (a.process_noise, b.process_noise[p]),
            (a.template, b.template[p]),
        ]
        if not all(np.array_equal(x, y, equal_nan=True) for x, y in pairs):
            return False
        for body_a, shape_a, body_b, shape_b in zip(
            a.bodies, a.body_shapes, b.bodies, b.body_shapes, strict=True
        ):
            rows_b = {b.markers[i]: row for i, row in zip(body_b, shape_b, strict=True)}
            if set(rows_b) != {a.markers[i] for i in body_a}:
                return False
            for i, row in zip(body_a, shape_a, strict=True):
                if not np.array_equal(row, rows_b[a.markers[i]], equal_nan=True):
                    return False
        return True
