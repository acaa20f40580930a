"""Ready-made evaluation scenes: synthetic people, and the issue's sets of real recordings.

Every preset composes several subjects walking up to each other (:func:`~.compose.compose`)
and degrades the result (:func:`~.degrade.degrade`) with the same keyword parameters:
``n_frames`` and ``rate`` describe the capture before down-sampling, ``downsample`` keeps every
k-th frame, ``occlusion_fraction`` is the share of marker samples hidden in bursts of 1-20
output frames, ``ghost_rate`` the mean number of ghost points per output frame. The first 50
output frames are clean and the subjects stay apart for at least that long (the labeler
trains there); for scenes of 5 s or more that span is the one 4x down-sampling needs, so
the same seed gives the same motion at 120, 60 and 30 Hz.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording
from mocaplabel.sim.compose import compose, labeled_channels, mirror_left_right, resample
from mocaplabel.sim.degrade import degrade, occlusion_rate_for
from mocaplabel.sim.scene import Scene
from mocaplabel.sim.synthetic import synthetic_subject

#: Five 41-marker CMU/HDM05 recordings of five different, upright performers
#: (TakeoMonday, Justin, male, meinard, Bastian). CMU 85 ("Male") is left out: its name
#: differs from CMU 135's "male" only by case, and its takes are jumps and breakdance.
CMU_HDM05_FIVE: tuple[str, ...] = (
    "cmu_02_05_punch_strike.c3d",
    "cmu_dribble_shoot_basketball.c3d",
    "cmu_135_02_karate_empi.c3d",
    "hdm05_mm_01-02_03_120.c3d",
    "hdm05_bd_05-01_01_120.c3d",
)
#: The two 53-marker Vicon recordings (two performers; copies are mirrored and time-shifted).
VICON53: tuple[str, ...] = ("vicon53_nick_freeform_001.c3d", "vicon53_sehoon_squat.c3d")
#: The one labeled 62-marker Clouthier recording (copies are time-shifted, every other mirrored).
CLOUTHIER62: tuple[str, ...] = ("clouthier62_KneeltoProne01.c3d",)

_REAL_SETS: dict[str, tuple[str, ...]] = {
    "cmu-hdm05": CMU_HDM05_FIVE,
    "vicon53": VICON53,
    "clouthier62": CLOUTHIER62,
}
#: Synthetic people: names, heights (mm) and motions, used in this order.
_SYNTH_NAMES = ("Ada", "Ben", "Cleo", "Dev", "Eli", "Fay", "Gus", "Hana", "Ivo", "Jun")
_SYNTH_HEIGHTS = (1750.0, 1600.0, 1880.0, 1680.0, 1810.0, 1550.0, 1950.0, 1720.0, 1640.0, 1840.0)
_SYNTH_MOTIONS = ("walk", "wave", "reach", "crouch", "turn", "mix")
#: Clean output frames at the start of every preset scene (the labeler trains on 50).
CLEAN_START_FRAMES = 50
#: Down-sampling factor up to which preset scenes share their motion (120 -> 30 Hz).
COMMON_DOWNSAMPLE = 4
#: Burst lengths (output frames) used by the presets.
OCCLUSION_LENGTH = (1, 20)


def scene_names() -> tuple[str, ...]:
    """Names accepted by :func:`named_scene`."""
    return ("synthetic", *_REAL_SETS)


def _finish(
    recordings: Sequence[Recording],
    names: Sequence[str] | None,
    time_offsets_s: Sequence[float] | None,
    *,
    n_frames: int,
    rate: float,
    downsample: int,
    noise_mm: float,
    occlusion_fraction: float,
    ghost_rate: float,
    closest_approach_mm: float,
    seed: int,
) -> Scene:
    if int(downsample) != downsample or downsample < 1:
        raise InputError(f"downsample must be a positive integer, got {downsample!r}")
    step = int(downsample)
    duration = n_frames / rate
    # Apart for the clean start plus a margin (10 output frames), never less than 1 s. Scenes
    # long enough use the span needed at 4x down-sampling whatever `downsample` is, so that
    # one seed gives the same motion at 120, 60 and 30 Hz (only the degradation differs).
    needed = max(1.0, (CLEAN_START_FRAMES + 10) * step / rate)
    common = max(1.0, (CLEAN_START_FRAMES + 10) * max(step, COMMON_DOWNSAMPLE) / rate)
    hold = common if duration >= common + 3.0 else needed
    if duration < hold + 0.5:
        raise InputError(
            f"{n_frames} frames at {rate:g} Hz is too short: subjects stay apart for {hold:.2f} s"
        )
    scene = compose(
        recordings,
        names=names,
        closest_approach_mm=closest_approach_mm,
        time_offsets_s=time_offsets_s,
        n_frames=n_frames,
        rate=rate,
        seed=seed,
        hold_apart_s=hold,
    )
    # The clean start hides nothing; raise the rate so the whole scene hits the target.
    n_out = -(-n_frames // step)
    eligible = max(n_out - CLEAN_START_FRAMES, 1) / n_out
    fraction = min(occlusion_fraction / eligible, 0.95)
    return degrade(
        scene,
        noise_mm=noise_mm,
        occlusion_rate=occlusion_rate_for(fraction, OCCLUSION_LENGTH),
        occlusion_length=OCCLUSION_LENGTH,
        ghost_rate=ghost_rate,
        downsample=step,
        seed=seed,
        clean_start_frames=CLEAN_START_FRAMES,
    )


def synthetic_scene(
    n_subjects: int = 5,
    *,
    n_frames: int = 1200,
    rate: float = 120.0,
    downsample: int = 1,
    noise_mm: float = 0.5,
    occlusion_fraction: float = 0.03,
    ghost_rate: float = 1.0,
    closest_approach_mm: float = 350.0,
    seed: int = 0,
) -> Scene:
    """``n_subjects`` synthetic people of different heights and motions meeting in a circle."""
    if n_subjects < 1:
        raise InputError(f"n_subjects must be at least 1, got {n_subjects!r}")
    rng = np.random.default_rng(seed)
    recordings = []
    names = []
    for k in range(n_subjects):
        base = _SYNTH_NAMES[k % len(_SYNTH_NAMES)]
        names.append(base if k < len(_SYNTH_NAMES) else f"{base}{k // len(_SYNTH_NAMES) + 1}")
        height = _SYNTH_HEIGHTS[k % len(_SYNTH_HEIGHTS)] + float(rng.uniform(-20.0, 20.0))
        recordings.append(
            synthetic_subject(
                names[-1],
                _SYNTH_MOTIONS[k % len(_SYNTH_MOTIONS)],
                n_frames=n_frames,
                rate=rate,
                height_mm=height,
                seed=int(rng.integers(2**31)),
            )
        )
    return _finish(
        recordings,
        names,
        None,
        n_frames=n_frames,
        rate=rate,
        downsample=downsample,
        noise_mm=noise_mm,
        occlusion_fraction=occlusion_fraction,
        ghost_rate=ghost_rate,
        closest_approach_mm=closest_approach_mm,
        seed=seed,
    )


def _read_subjects(files: Sequence[Path]) -> list[Recording]:
    from mocaplabel.io import read

    out = []
    for path in files:
        rec = read(Path(path))
        labeled = labeled_channels(rec)
        subjects = labeled.subject_names()
        if len(subjects) > 1:
            out += [labeled.subject(s) for s in subjects]
        else:
            out.append(labeled)
    return out


def real_scene(
    files: Sequence[Path],
    *,
    n_subjects: int | None = None,
    n_frames: int = 1200,
    rate: float = 120.0,
    downsample: int = 1,
    noise_mm: float = 0.5,
    occlusion_fraction: float = 0.03,
    ghost_rate: float = 1.0,
    closest_approach_mm: float = 350.0,
    seed: int = 0,
) -> Scene:
    """A scene of the performers in ``files`` (read with :func:`mocaplabel.io.read`).

    ``n_subjects`` defaults to the number of subjects found. Fewer are taken in order; more
    are made by repeating the recordings, each repeat time-shifted (spread over the recording)
    and every other one mirrored left-right, so no two subjects move in lock-step.
    """
    sources = _read_subjects(files)
    if not sources:
        raise InputError("real_scene needs at least one recording file")
    count = len(sources) if n_subjects is None else int(n_subjects)
    if count < 1:
        raise InputError(f"n_subjects must be at least 1, got {n_subjects!r}")
    recordings: list[Recording] = []
    offsets: list[float] = []
    names: list[str] = []
    for k in range(count):
        src = sources[k % len(sources)]
        copy = k // len(sources)
        n_copies = -(-count // len(sources))
        name = (src.subject_names() or ("",))[0] or Path(src.source).stem or f"S{k + 1}"
        if copy:
            # Spread the copies' start times over the (rate-converted) recording.
            duration = resample(src, rate).duration
            offsets.append(duration * copy / n_copies)
            if copy % 2:
                src = mirror_left_right(src)
        else:
            offsets.append(0.0)
        recordings.append(src)
        names.append(name)
    return _finish(
        recordings,
        names,
        offsets,
        n_frames=n_frames,
        rate=rate,
        downsample=downsample,
        noise_mm=noise_mm,
        occlusion_fraction=occlusion_fraction,
        ghost_rate=ghost_rate,
        closest_approach_mm=closest_approach_mm,
        seed=seed,
    )


def named_scene(name: str, data_dir: Path | str | None = None, **kwargs: Any) -> Scene:
    """The scene called ``name`` (see :func:`scene_names`); real ones read from ``data_dir``.

    Keyword arguments are those of :func:`synthetic_scene` / :func:`real_scene`. The real sets
    default to five subjects (the 53- and 62-marker sets repeat their performers).
    """
    if name == "synthetic":
        if kwargs.get("n_subjects") is None:
            kwargs.pop("n_subjects", None)
        return synthetic_scene(**kwargs)
    if name not in _REAL_SETS:
        raise InputError(f"unknown scene {name!r}; choose from: {', '.join(scene_names())}")
    if data_dir is None:
        raise InputError(f"scene {name!r} needs the folder of real recordings (data_dir)")
    folder = Path(data_dir)
    files = [folder / f for f in _REAL_SETS[name]]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise InputError(f"scene {name!r}: recording(s) not found: {', '.join(missing)}")
    if kwargs.get("n_subjects") is None:
        kwargs["n_subjects"] = 5
    return real_scene(files, **kwargs)
