"""The suite's scenes: each shared recording as captured, and randomized compositions.

A :class:`Case` is a plain, JSON-able description (what a report prints and a worker process
rebuilds from); :func:`build` turns it into the scenes a labeler runs on, the subject models a
model start uses, and the truth audit of each scene.

**Recordings as captured.** A recording's labeled channels are the markers, with their real
gaps; its unlabeled channels (``*N``) are points the capture emitted beside them and enter as
ghosts (samples that merely repeat a labeled marker are left out). Nothing is added: no noise,
occlusion, or ghost of ours. Points are shuffled in every frame. A first-frame start labels the
whole recording from frame 0, every labeled channel listed (absent ones too). A model start
uses a model trained on another take of the same performer where the split names one, labeling
the whole recording; otherwise the model is trained on the first third and the last two thirds
are labeled.

**Compositions.** Two to eight people, drawn from different performers of one half (a mirrored
copy of one of them where the half has too few), each cropped to what its model did not see as
above, placed by :func:`~mocaplabel.sim.compose.compose` and degraded by
:func:`~mocaplabel.sim.degrade.degrade` with settings drawn per scene from
:data:`COMPOSITION_RANGES` and recorded in the case. People who leave the volume and come back
do so from either start; people who enter late do so in the model start's scene only (a
first-frame start has everyone in its labeled frame).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.errors import ConfigError, InputError
from mocaplabel.eval.suite.audit import Audit, audit_truth
from mocaplabel.eval.suite.split import HALVES, RECORDING_SUFFIXES, Split, check_half
from mocaplabel.io import read
from mocaplabel.io.recording import Recording, is_unlabeled, split_label
from mocaplabel.sim.compose import compose, labeled_channels, mirror_left_right, unique_names
from mocaplabel.sim.degrade import degrade, occlusion_rate_for
from mocaplabel.sim.scene import Scene

RECORDING, COMPOSITION = "recording", "composition"
#: A model trained on this leading share of a recording labels the rest of it.
MODEL_SHARE = 1.0 / 3.0
#: An unlabeled sample this close to a labeled marker of its frame repeats it (mm): not a point.
REPEAT_MM = 1.0
#: The composer's ranges, drawn uniformly per scene (rates cycle through ``rates``).
COMPOSITION_RANGES: Mapping[str, Any] = {
    "people": (2, 8),
    "rates": (30.0, 60.0, 120.0, 240.0),
    "duration_s": (8.0, 16.0),
    "closest_approach_mm": (250.0, 800.0),
    "hold_apart_s": (1.0, 2.0),
    "occlusion_fraction": (0.01, 0.08),
    "burst_max_frames": (10, 60),
    "ghost_rate": (0.0, 3.0),
    "ghost_sd_mm": (20.0, 60.0),
    "noise_mm": (0.3, 2.0),
    "p_enter_late": 0.2,
    "enter_after_s": (1.0, 4.0),
    "p_leave": 0.2,
    "away_s": (1.0, 3.0),
}
#: Frame rate at which compositions are captured before rate reduction (240 Hz ones at 240).
CAPTURE_RATE = 120.0
#: ``--quick``: recordings are cut to this many frames, compositions to this many seconds and
#: this many per half.
QUICK_FRAMES = 1200
QUICK_DURATION_S = 6.0
QUICK_COMPOSITIONS = 4
#: Compositions per half in the full suite.
FULL_COMPOSITIONS = 16


@dataclass(frozen=True)
class Case:
    """One scene of the suite: its kind, name, half and everything it is built from."""

    kind: str
    name: str
    half: str
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return float(self.settings["rate"])


@dataclass(frozen=True, eq=False)
class Built:
    """A case made concrete: the scene of each start mode, the models, the audits."""

    case: Case
    scene: Scene
    model_scene: Scene | None = None
    models: tuple[SubjectModel, ...] | None = None
    audit: Audit | None = None
    model_audit: Audit | None = None


# --- reading ---------------------------------------------------------------------------------
def labeled_recordings(folder: Path) -> list[str]:
    """File names of the recordings in ``folder`` that have labeled channels, sorted."""
    out = []
    for path in sorted(Path(folder).iterdir()):
        recording = path.suffix.lower() in RECORDING_SUFFIXES and path.is_file()
        if recording and read(path).labeled.any():
            out.append(path.name)
    return out


def subject_name(recording: Recording, file: str) -> str:
    """The recording's subject name, or the file's stem for a file without ``Subject:``."""
    names = [n for n in recording.subject_names() if n]
    if len(names) > 1:
        raise InputError(f"{file} holds {len(names)} subjects; the suite takes one per recording")
    return names[0] if names else Path(file).stem


def _person(folder: Path, file: str) -> Recording:
    """The recording's labeled channels, named ``Subject:Marker``, with its ``*N`` points."""
    rec = read(folder / file)
    return rec.with_subject(subject_name(rec, file))


def _split_points(rec: Recording) -> tuple[Recording, np.ndarray]:
    """The labeled channels, and the unlabeled points ``(T, G, 3)`` that repeat none of them."""
    marks = labeled_channels(rec)
    extra = rec.positions[:, [i for i, x in enumerate(rec.labels) if is_unlabeled(x)]]
    if extra.shape[1]:
        gap = np.linalg.norm(extra[:, :, None, :] - marks.positions[:, None, :, :], axis=3)
        with np.errstate(invalid="ignore"):
            repeat = (gap < REPEAT_MM).any(axis=2)
        extra = np.where(repeat[..., None], np.nan, extra)
    return marks, extra


def captured_scene(rec: Recording, seed: int = 0) -> Scene:
    """``rec`` as its capture system emitted it: labeled channels as markers (real gaps),
    unlabeled ones as ghosts, every frame shuffled; nothing added."""
    marks, extra = _split_points(rec)
    return degrade(
        marks,
        shuffle=True,
        seed=seed,
        clean_start_frames=1,
        extra_ghosts=extra if extra.shape[1] else None,
    )


# --- models ----------------------------------------------------------------------------------
def _model_source(
    split: Split, folder: Path, file: str, rec: Recording, limit: int | None
) -> tuple[Recording, Recording, str]:
    """What a model of ``file``'s performer is trained on, the part of ``rec`` it labels, and
    how it was chosen: another take (whole) where the split names one with the same markers,
    else the first :data:`MODEL_SHARE` of ``rec`` (labeling the rest)."""
    other = split.other_take(file)
    if other is not None:
        take = labeled_channels(read(folder / other))
        if limit is not None:
            take = take.frames(0, limit)
        if set(take.marker_names) == set(rec.marker_names):
            return take, rec, f"other take: {other}"
    cut = max(3, round(rec.n_frames * MODEL_SHARE))
    if rec.n_frames - cut < 2:
        raise InputError(f"{file}: {rec.n_frames} frames are too few to train on a third")
    return rec.frames(0, cut), rec.frames(cut), f"first third: frames 0-{cut - 1}"


def train_model(training: Recording, markers: Sequence[str], name: str) -> SubjectModel:
    """A subject model named ``name`` with ``markers`` (in that order) from ``training``."""
    where = {m: i for i, m in enumerate(training.marker_names)}
    pos = training.positions[:, [where[m] for m in markers]]
    return fit_subject_model(pos, list(markers), name, training.rate, source=training.source)


# --- recordings as captured --------------------------------------------------------------------
def recording_cases(split: Split, half: str, quick: bool = False) -> list[Case]:
    """One case per recording of ``half``, in split order."""
    check_half(half)
    limit = QUICK_FRAMES if quick else None
    return [
        Case(RECORDING, Path(f).stem, split.half_of(f), {"file": f, "limit": limit, "seed": k})
        for k, f in enumerate(split.recordings(half))
    ]


def _build_recording(case: Case, split: Split, folder: Path) -> Built:
    file = str(case.settings["file"])
    limit = case.settings.get("limit")
    rec = _person(folder, file)
    if limit is not None:
        rec = rec.frames(0, int(limit))
    seed = int(case.settings.get("seed", 0))
    scene = captured_scene(rec, seed)
    marks = labeled_channels(rec)
    training, part, how = _model_source(split, folder, file, marks, limit)
    name = subject_name(rec, file)
    model = train_model(training, marks.marker_names, name)
    if part.n_frames == rec.n_frames:
        model_scene = scene
    else:
        first = rec.n_frames - part.n_frames
        model_scene = captured_scene(rec.frames(first), seed)
    settings = dict(case.settings, rate=rec.rate, model=how, frames=rec.n_frames)
    done = Case(case.kind, case.name, case.half, settings)
    audit = audit_truth(scene.truth, scene.marker_subject)
    model_audit = (
        audit if model_scene is scene else audit_truth(model_scene.truth, scene.marker_subject)
    )
    return Built(done, scene, model_scene, (model,), audit, model_audit)


# --- compositions ------------------------------------------------------------------------------
def _uniform(rng: np.random.Generator, key: str) -> float:
    lo, hi = COMPOSITION_RANGES[key]
    return float(rng.uniform(lo, hi))


def composition_seed(half: str, index: int) -> int:
    """The seed of composition ``index`` of ``half``: fixed, so every run draws the same."""
    return 7000 + 1000 * HALVES.index(half) + index


def draw_composition(split: Split, half: str, index: int, *, quick: bool = False) -> Case:
    """Composition ``index`` of ``half``, its settings drawn from :data:`COMPOSITION_RANGES`."""
    if half not in HALVES:
        raise ConfigError(f"compositions are drawn from one half, not {half!r}")
    seed = composition_seed(half, index)
    rng = np.random.default_rng(seed)
    r = COMPOSITION_RANGES
    rate = float(r["rates"][index % len(r["rates"])])
    lo, hi = r["people"]
    n_people = int(rng.integers(lo, hi + 1))
    performers: dict[str, str] = {}
    for f in split.recordings(half):
        performers.setdefault(split.performer(f), f)
    order = rng.permutation(len(performers))
    files = [list(performers.values())[i] for i in order]
    duration = QUICK_DURATION_S if quick else round(_uniform(rng, "duration_s"), 2)
    people: list[dict[str, Any]] = []
    for k in range(n_people):
        file = files[k % len(files)]
        group = split.group_of(file)
        take = rng.choice(group.recordings) if group.takes else file  # one of the performer's
        copy = k // len(files)
        people.append(
            {
                "file": str(take),
                "mirrored": bool(copy % 2),
                "offset": 0.5 * copy,  # share of the recording a copy starts into
                "enter_s": (
                    round(_uniform(rng, "enter_after_s"), 2)
                    if rng.random() < r["p_enter_late"]
                    else 0.0
                ),
                "away": (
                    [
                        round(float(rng.uniform(0.3, 0.7)) * duration, 2),
                        round(_uniform(rng, "away_s"), 2),
                    ]
                    if rng.random() < r["p_leave"]
                    else None
                ),
            }
        )
    if all(p["enter_s"] > 0 for p in people):
        people[0]["enter_s"] = 0.0  # someone is there to start from
    settings = {
        "seed": seed,
        "rate": rate,
        "capture_rate": max(CAPTURE_RATE, rate),
        "duration_s": duration,
        "people": people,
        "closest_approach_mm": round(_uniform(rng, "closest_approach_mm")),
        "hold_apart_s": round(_uniform(rng, "hold_apart_s"), 2),
        "occlusion_fraction": round(_uniform(rng, "occlusion_fraction"), 4),
        "burst_max_frames": int(
            rng.integers(r["burst_max_frames"][0], r["burst_max_frames"][1], endpoint=True)
        ),
        "occlusion_before_downsample": bool(rng.random() < 0.5),
        "ghost_rate": round(_uniform(rng, "ghost_rate"), 2),
        "ghost_near_fraction": round(float(rng.uniform()), 2),
        "ghost_sd_mm": round(_uniform(rng, "ghost_sd_mm"), 1),
        "noise_mm": round(_uniform(rng, "noise_mm"), 2),
    }
    name = f"{half}-{index:02d}-{n_people}p-{rate:g}Hz"
    return Case(COMPOSITION, name, half, settings)


def composition_cases(
    split: Split, half: str, count: int | None = None, *, quick: bool = False
) -> list[Case]:
    """The compositions of ``half`` (``"all"``: the tuning half's, then the test half's)."""
    check_half(half)
    n = count if count is not None else (QUICK_COMPOSITIONS if quick else FULL_COMPOSITIONS)
    halves = HALVES if half == "all" else (half,)
    return [draw_composition(split, h, i, quick=quick) for h in halves for i in range(n)]


def _build_composition(case: Case, split: Split, folder: Path) -> Built:
    s = case.settings
    capture = float(s["capture_rate"])
    rate = float(s["rate"])
    step = round(capture / rate)
    parts: list[Recording] = []
    trainings: list[Recording] = []
    raw_names: list[str] = []
    offsets: list[float] = []
    for p in s["people"]:
        file = str(p["file"])
        person = _person(folder, file)
        marks = labeled_channels(person)
        training, part, _ = _model_source(split, folder, file, marks, None)
        if p["mirrored"]:
            part, training = mirror_left_right(part), mirror_left_right(training)
        parts.append(part)
        trainings.append(training)
        raw_names.append(subject_name(person, file))
        offsets.append(float(p["offset"]) * part.duration)
    names = unique_names(raw_names)
    n_capture = round(float(s["duration_s"]) * capture)
    composed = compose(
        parts,
        names=names,
        closest_approach_mm=float(s["closest_approach_mm"]),
        time_offsets_s=offsets,
        n_frames=n_capture,
        rate=capture,
        seed=int(s["seed"]),
        hold_apart_s=float(s["hold_apart_s"]),
    )
    n_out = -(-n_capture // step)
    subjects = [split_label(x)[0] for x in composed.labels]
    away = np.zeros((n_out, len(subjects)), dtype=bool)
    late = np.zeros_like(away)
    for name, p in zip(names, s["people"], strict=True):
        cols = [i for i, x in enumerate(subjects) if x == name]
        if p["enter_s"] > 0:
            late[: math.ceil(float(p["enter_s"]) * rate), cols] = True
        if p["away"] is not None:
            start = round(float(p["away"][0]) * rate)
            away[start : start + round(float(p["away"][1]) * rate), cols] = True
    burst = (1, int(s["burst_max_frames"]))

    def degraded(hidden: np.ndarray) -> Scene:
        return degrade(
            composed,
            noise_mm=float(s["noise_mm"]),
            occlusion_rate=occlusion_rate_for(float(s["occlusion_fraction"]), burst),
            occlusion_length=burst,
            ghost_rate=float(s["ghost_rate"]),
            ghost_near_fraction=float(s["ghost_near_fraction"]),
            ghost_near_sd_mm=float(s["ghost_sd_mm"]),
            downsample=step,
            seed=int(s["seed"]),
            clean_start_frames=1,
            occlusion_before_downsample=bool(s["occlusion_before_downsample"]),
            hidden=hidden,
        )

    # A first-frame start has everyone in its labeled frame: people entering late are a
    # model start's case (the same scene with their first seconds hidden).
    scene = degraded(away)
    model_scene = degraded(away | late) if late.any() else scene
    models = []
    for name, training in zip(names, trainings, strict=True):
        markers = [split_label(x)[1] for x in scene.labels if split_label(x)[0] == name]
        models.append(train_model(training, markers, name))
    audit = audit_truth(scene.truth, scene.marker_subject)
    return Built(case, scene, model_scene, tuple(models), audit, audit)


def build(case: Case, split: Split, folder: Path) -> Built:
    """The scenes, models and audits of ``case``, read from the recordings in ``folder``."""
    if case.kind == RECORDING:
        return _build_recording(case, split, Path(folder))
    if case.kind == COMPOSITION:
        return _build_composition(case, split, Path(folder))
    raise ConfigError(f"unknown case kind {case.kind!r}")
