"""Subject models: what one person wearing one marker set looks like, trained once, reused.

A :class:`SubjectModel` is the counterpart of a Vicon VSK, a Qualisys AIM model or an OptiTrack
asset. It holds the subject's marker names, its rigid bodies (the same clustering as the online
labeler's, :func:`mocaplabel.core.structure.train_bodies`), the pair statistics ``D`` (Eq. 1) and
``A`` (Eq. 2) of every marker pair within the subject, each marker's process noise for the
motion model (Eq. 3), a template pose, and per-body template shapes that keep the body's
handedness (distance matrices alone cannot tell a body from its mirror image).

:func:`fit_subject_model` trains one from labeled trajectories (typically a whole recording);
:meth:`SubjectModel.to_dict` / :meth:`SubjectModel.from_dict` are the pure (no I/O) halves of
the JSON model file (:mod:`mocaplabel.io.model`, format in ``docs/model-format.md``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from mocaplabel.core.motion import learn_process_noise
from mocaplabel.core.structure import (
    ClusterParams,
    pair_distances,
    pair_stats_from_distances,
    train_bodies,
)
from mocaplabel.errors import InputError, ModelError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: ``format`` tag of a model dictionary / file.
MODEL_FORMAT = "mocaplabel-subject-model"
#: Version written by this code. A file of a newer major version is refused.
MODEL_VERSION = 1


@dataclass(frozen=True)
class ModelParams:
    """How :func:`fit_subject_model` trains.

    ``cluster``: rigid-body clustering, the online labeler's defaults (on whole recordings they
    give bodies of 3-6 markers whose internal ``A`` has a median of 2-5 mm).
    ``min_frames``: a marker seen in fewer frames is kept in the model but in no body.
    ``max_frames``: pair statistics and clustering use at most this many frames, evenly spaced
    (memory grows with frames x markers²; the statistics barely change).
    ``accel_floor``: smallest acceleration deviation (mm/s²) of the process noise;
    ``accel_inflation``: factor on the measured mean squared acceleration (1: as measured).
    ``template_candidates``: frames (those seeing most markers) tried for the template pose.
    """

    cluster: ClusterParams = field(default_factory=ClusterParams)
    min_frames: int = 10
    max_frames: int = 3000
    accel_floor: float = 2000.0
    accel_inflation: float = 1.0
    template_candidates: int = 200

    def __post_init__(self) -> None:
        if self.min_frames < 3:
            raise InputError(f"min_frames must be at least 3, got {self.min_frames}")
        if self.max_frames < 3:
            raise InputError(f"max_frames must be at least 3, got {self.max_frames}")
        if not self.accel_floor > 0 or not self.accel_inflation > 0:
            raise InputError("accel_floor and accel_inflation must be positive")
        if self.template_candidates < 1:
            raise InputError("template_candidates must be at least 1")


def instance_name(name: str, k: int) -> str:
    """Subject name of instance ``k`` (0-based) of one model applied ``--count N`` times.

    The first keeps the model's name, the others get ``_2``, ``_3``, ...: ``Ada``, ``Ada_2``.
    """
    if k < 0:
        raise InputError(f"instance index must be non-negative, got {k}")
    return name if k == 0 else f"{name}_{k + 1}"


def _readonly(a: npt.ArrayLike, dtype: type, shape: tuple[int, ...], what: str) -> Any:
    if (
        isinstance(a, np.ndarray)
        and a.dtype == dtype
        and a.shape == shape
        and not a.flags.writeable
        and a.flags.owndata
    ):
        return a  # already validated and frozen (e.g. by renamed): share, do not copy
    try:
        arr: npt.NDArray[Any] = np.array(a, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{what}: not an array of numbers ({exc})") from exc
    if arr.shape != shape:
        raise ModelError(f"{what}: shape {arr.shape}, expected {shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class SubjectModel:
    """One subject's trained model; arrays are read-only, validated on construction.

    ``markers``: the ``M`` marker names (without subject prefix), unique.
    ``bodies``: rigid bodies as tuples of marker indices (sorted, 2-8 markers; bodies may share).
    ``mean``: ``D`` (Eq. 1), ``(M, M)`` mm, symmetric, NaN where the pair was never co-visible.
    ``sd``: ``A`` (Eq. 2), ``(M, M)`` mm, same pattern. ``count``: ``(M, M)`` co-visible frames.
    ``dist_min``, ``dist_max``: ``(M, M)`` mm, the range of each pair's distance in training
    (identification's test for pairs across bodies, whose distances are far from Gaussian).
    ``process_noise``: ``(M,)`` acceleration variance per axis (mm²/s⁴, Eq. 3's ``q``).
    ``template``: ``(M, 3)`` mm, one real training pose with the centroid of its visible markers
    at the origin (source axes), NaN where the marker was not seen in that frame.
    ``body_shapes``: per body, ``(n_b, 3)`` mm, the body's markers in the training frame that
    best matches ``D`` (centroid at the origin; NaN rows where unseen); keeps handedness.
    ``source``, ``frames`` (``start, stop``), ``rate`` (Hz): training provenance.
    """

    name: str
    markers: tuple[str, ...]
    bodies: tuple[tuple[int, ...], ...]
    mean: FloatArray
    sd: FloatArray
    count: IntArray
    dist_min: FloatArray
    dist_max: FloatArray
    process_noise: FloatArray
    template: FloatArray
    body_shapes: tuple[FloatArray, ...]
    source: str = ""
    frames: tuple[int, int] = (0, 0)
    rate: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or ":" in self.name:
            raise ModelError(f"name: must be a non-empty string without ':', got {self.name!r}")
        markers = tuple(self.markers)
        if not all(isinstance(x, str) and x and ":" not in x for x in markers):
            raise ModelError("markers: every marker must be a non-empty string without ':'")
        if len(set(markers)) != len(markers):
            dup = sorted({x for x in markers if markers.count(x) > 1})
            raise ModelError(f"markers: duplicate names {dup}")
        m = len(markers)
        if m == 0:
            raise ModelError("markers: a model needs at least one marker")
        object.__setattr__(self, "markers", markers)
        bodies: list[tuple[int, ...]] = []
        for k, body in enumerate(self.bodies):
            try:
                b = tuple(int(i) for i in body)
            except (TypeError, ValueError) as exc:
                raise ModelError(f"bodies[{k}]: not a list of marker indices") from exc
            if not 2 <= len(b) <= 8:
                raise ModelError(f"bodies[{k}]: {len(b)} markers, a body has 2-8")
            if any(not 0 <= i < m for i in b):
                raise ModelError(f"bodies[{k}]: marker index out of range 0..{m - 1}")
            if len(set(b)) != len(b):
                raise ModelError(f"bodies[{k}]: repeated marker index")
            bodies.append(tuple(sorted(b)))
        object.__setattr__(self, "bodies", tuple(bodies))
        mean = _readonly(self.mean, np.float64, (m, m), "mean")
        sd = _readonly(self.sd, np.float64, (m, m), "sd")
        count = _readonly(self.count, np.intp, (m, m), "count")
        dmin = _readonly(self.dist_min, np.float64, (m, m), "dist_min")
        dmax = _readonly(self.dist_max, np.float64, (m, m), "dist_max")
        for what, a in (("mean", mean), ("sd", sd), ("dist_min", dmin), ("dist_max", dmax)):
            both = np.isfinite(a) & np.isfinite(a.T)
            if not np.array_equal(np.isfinite(a), np.isfinite(a.T)) or not np.allclose(
                a[both], a.T[both], rtol=1e-9, atol=1e-6
            ):
                raise ModelError(f"{what}: not symmetric")
            if np.any(a[np.isfinite(a)] < 0):
                raise ModelError(f"{what}: negative distance")
            if np.any(np.isinf(a)):
                raise ModelError(f"{what}: infinite value")
        if np.any(dmin > dmax):
            raise ModelError("dist_min: larger than dist_max")
        if not np.array_equal(np.isfinite(dmin), np.isfinite(mean)) or not np.array_equal(
            np.isfinite(dmax), np.isfinite(mean)
        ):
            raise ModelError("dist_min: must be known exactly where mean is (and dist_max too)")
        if not np.array_equal(count, count.T) or np.any(count < 0):
            raise ModelError("count: must be symmetric and non-negative")
        for k, b in enumerate(bodies):
            sub = mean[np.ix_(b, b)]
            off = ~np.eye(len(b), dtype=bool)
            if not np.all(np.isfinite(sub[off])):
                raise ModelError(f"bodies[{k}]: a pair of the body has no mean distance")
        noise = _readonly(self.process_noise, np.float64, (m,), "process_noise")
        if not np.all(np.isfinite(noise)) or np.any(noise <= 0):
            raise ModelError("process_noise: every value must be positive and finite")
        template = _readonly(self.template, np.float64, (m, 3), "template")
        if np.any(np.isinf(template)):
            raise ModelError("template: infinite value")
        if len(self.body_shapes) != len(bodies):
            raise ModelError(
                f"body_shapes: {len(self.body_shapes)} shapes for {len(bodies)} bodies"
            )
        shapes = tuple(
            _readonly(s, np.float64, (len(b), 3), f"body_shapes[{k}]")
            for k, (s, b) in enumerate(zip(self.body_shapes, bodies, strict=True))
        )
        if any(np.any(np.isinf(s)) for s in shapes):
            raise ModelError("body_shapes: infinite value")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "sd", sd)
        object.__setattr__(self, "count", count)
        object.__setattr__(self, "dist_min", dmin)
        object.__setattr__(self, "dist_max", dmax)
        object.__setattr__(self, "process_noise", noise)
        object.__setattr__(self, "template", template)
        object.__setattr__(self, "body_shapes", shapes)
        if not isinstance(self.source, str):
            raise ModelError("source: must be a string")
        try:
            frames = (int(self.frames[0]), int(self.frames[1]))
        except (TypeError, ValueError, IndexError) as exc:
            raise ModelError("frames: must be two integers (start, stop)") from exc
        if len(self.frames) != 2 or frames[0] < 0 or frames[1] < frames[0]:
            raise ModelError(f"frames: must be 0 <= start <= stop, got {self.frames!r}")
        object.__setattr__(self, "frames", frames)
        if not isinstance(self.rate, int | float) or not math.isfinite(self.rate) or self.rate < 0:
            raise ModelError(f"rate: must be a non-negative number, got {self.rate!r}")
        object.__setattr__(self, "rate", float(self.rate))

    # ------------------------------------------------------------------ properties ------------
    @property
    def n_markers(self) -> int:
        return len(self.markers)

    @property
    def labels(self) -> tuple[str, ...]:
        """``Subject:Marker`` labels of this model's markers."""
        return tuple(f"{self.name}:{m}" for m in self.markers)

    @property
    def untracked(self) -> tuple[int, ...]:
        """Markers in no rigid body (seen too rarely in training)."""
        inside = {i for b in self.bodies for i in b}
        return tuple(i for i in range(self.n_markers) if i not in inside)

    def body_arrays(self) -> list[IntArray]:
        """Bodies as index arrays, the form the online labeler uses."""
        return [np.array(b, dtype=np.intp) for b in self.bodies]

    def renamed(self, name: str) -> SubjectModel:
        """The same model for another subject name (arrays are shared, not copied)."""
        return dataclasses.replace(self, name=name)

    def instances(self, count: int) -> tuple[SubjectModel, ...]:
        """``count`` copies named by :func:`instance_name` (``Name``, ``Name_2``, ...)."""
        if count < 1:
            raise InputError(f"count must be at least 1, got {count}")
        return tuple(self.renamed(instance_name(self.name, k)) for k in range(count))

    # ------------------------------------------------------------------ dictionary form -------
    def to_dict(self) -> dict[str, Any]:
        """The model as plain JSON-ready values (NaN as ``None``), keys in a stable order."""
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "name": self.name,
            "markers": list(self.markers),
            "bodies": [list(b) for b in self.bodies],
            "mean_mm": _to_list(self.mean),
            "sd_mm": _to_list(self.sd),
            "count": self.count.astype(int).tolist(),
            "min_mm": _to_list(self.dist_min),
            "max_mm": _to_list(self.dist_max),
            "process_noise_mm2_s4": _to_list(self.process_noise),
            "template_mm": _to_list(self.template),
            "body_shapes_mm": [_to_list(s) for s in self.body_shapes],
            "training": {
                "source": self.source,
                "frames": list(self.frames),
                "rate_hz": self.rate,
            },
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SubjectModel:
        """Validate and build a model from :meth:`to_dict`'s form; raises :class:`ModelError`."""
        if not isinstance(d, Mapping):
            raise ModelError(f"a model must be a JSON object, got {type(d).__name__}")
        fmt = d.get("format")
        if fmt != MODEL_FORMAT:
            raise ModelError(f"format: expected {MODEL_FORMAT!r}, got {fmt!r}")
        version = d.get("version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise ModelError(f"version: must be an integer, got {version!r}")
        if version > MODEL_VERSION:
            raise ModelError(
                f"version: the file is version {version}, newer than this mocaplabel reads "
                f"(up to {MODEL_VERSION}); upgrade mocaplabel"
            )
        if version < 1:
            raise ModelError(f"version: must be at least 1, got {version}")
        required = (
            "name",
            "markers",
            "bodies",
            "mean_mm",
            "sd_mm",
            "count",
            "min_mm",
            "max_mm",
            "process_noise_mm2_s4",
            "template_mm",
            "body_shapes_mm",
            "training",
        )
        missing = [k for k in required if k not in d]
        if missing:
            raise ModelError(f"missing field(s): {', '.join(missing)}")
        markers = d["markers"]
        if not isinstance(markers, list) or not all(isinstance(x, str) for x in markers):
            raise ModelError("markers: must be a list of strings")
        bodies = d["bodies"]
        if not isinstance(bodies, list) or not all(
            isinstance(b, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in b)
            for b in bodies
        ):
            raise ModelError("bodies: must be a list of lists of integer marker indices")
        shapes = d["body_shapes_mm"]
        if not isinstance(shapes, list):
            raise ModelError("body_shapes_mm: must be a list of (n, 3) arrays")
        training = d["training"]
        if not isinstance(training, Mapping):
            raise ModelError("training: must be an object with source, frames, rate_hz")
        source = training.get("source", "")
        frames = training.get("frames", [0, 0])
        rate = training.get("rate_hz", 0.0)
        if not isinstance(source, str):
            raise ModelError("training.source: must be a string")
        if (
            not isinstance(frames, list)
            or len(frames) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in frames)
        ):
            raise ModelError("training.frames: must be [start, stop] integers")
        if not isinstance(rate, int | float) or isinstance(rate, bool):
            raise ModelError("training.rate_hz: must be a number")
        count = d["count"]
        try:
            return cls._build(d, markers, bodies, shapes, count, source, frames, rate)
        except ModelError as exc:
            text = str(exc)
            head, sep, rest = text.partition(":")
            key = _DICT_KEYS.get(head.split("[")[0])
            if sep and key:
                raise ModelError(key + head[len(head.split("[")[0]) :] + ":" + rest) from exc
            raise

    @classmethod
    def _build(
        cls,
        d: Mapping[str, Any],
        markers: list[str],
        bodies: list[list[int]],
        shapes: list[Any],
        count: Any,
        source: str,
        frames: list[int],
        rate: float,
    ) -> SubjectModel:
        return cls(
            name=d["name"] if isinstance(d["name"], str) else _bad("name", "must be a string"),
            markers=tuple(markers),
            bodies=tuple(tuple(b) for b in bodies),
            mean=_from_list(d["mean_mm"], "mean_mm"),
            sd=_from_list(d["sd_mm"], "sd_mm"),
            count=_int_array(count, "count"),
            dist_min=_from_list(d["min_mm"], "min_mm"),
            dist_max=_from_list(d["max_mm"], "max_mm"),
            process_noise=_from_list(d["process_noise_mm2_s4"], "process_noise_mm2_s4"),
            template=_from_list(d["template_mm"], "template_mm"),
            body_shapes=tuple(_from_list(s, f"body_shapes_mm[{k}]") for k, s in enumerate(shapes)),
            source=source,
            frames=(frames[0], frames[1]),
            rate=float(rate),
        )


#: Dataclass field -> dictionary key, for messages about a model read from a dictionary.
_DICT_KEYS = {
    "mean": "mean_mm",
    "sd": "sd_mm",
    "dist_min": "min_mm",
    "dist_max": "max_mm",
    "process_noise": "process_noise_mm2_s4",
    "template": "template_mm",
    "body_shapes": "body_shapes_mm",
    "frames": "training.frames",
    "rate": "training.rate_hz",
    "source": "training.source",
}


def _bad(field_name: str, problem: str) -> Any:
    raise ModelError(f"{field_name}: {problem}")


def _to_list(a: FloatArray) -> Any:
    """Nested lists with NaN as ``None`` (JSON has no NaN)."""
    obj = a.astype(object)
    obj[~np.isfinite(a)] = None
    return obj.tolist()


def _check_nested(value: Any, what: str, allow_none: bool) -> None:
    """Reject anything but (nested) lists of numbers (and ``None``), with the field's name."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, list):
            stack.extend(v)
        elif v is None:
            if not allow_none:
                raise ModelError(f"{what}: null where an integer is needed")
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise ModelError(f"{what}: {type(v).__name__} where a number is needed")


def _from_list(value: Any, what: str) -> FloatArray:
    if not isinstance(value, list):
        raise ModelError(f"{what}: must be a (nested) list of numbers")
    _check_nested(value, what, allow_none=True)
    try:
        arr = np.array(value, dtype=object)
        if arr.dtype == object and arr.size and any(isinstance(x, list) for x in arr.ravel()):
            raise ValueError("ragged")
        out = np.where(arr == None, np.nan, arr).astype(np.float64)  # noqa: E711
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{what}: not a rectangular array of numbers") from exc
    return out


def _int_array(value: Any, what: str) -> IntArray:
    if not isinstance(value, list):
        raise ModelError(f"{what}: must be a (nested) list of integers")
    _check_nested(value, what, allow_none=False)
    try:
        arr = np.array(value)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{what}: not a rectangular array of integers") from exc
    if arr.dtype == object or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
        raise ModelError(f"{what}: not a rectangular array of integers")
    return arr.astype(np.intp)


# ---------------------------------------------------------------------- training -------------
def _pair_cost(frames: FloatArray, mean: FloatArray, sd: FloatArray) -> FloatArray:
    """Per frame, mean squared normalised deviation of visible pairs from ``D`` (low = typical)."""
    return _pair_cost_of(pair_distances(frames), mean, sd)


def _pair_cost_of(dist: FloatArray, mean: FloatArray, sd: FloatArray) -> FloatArray:
    """:func:`_pair_cost` from the frames' ``(T, M, M)`` pair distances."""
    z = (dist - mean[None]) / np.maximum(np.nan_to_num(sd, nan=1.0), 1.0)[None]
    ok = np.isfinite(z)
    n = ok.sum(axis=(1, 2))
    tot = np.where(ok, z**2, 0.0).sum(axis=(1, 2))
    return np.where(n > 0, tot / np.maximum(n, 1), np.inf)


def _pair_range(dist: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Smallest and largest distance of every pair over ``(T, M, M)`` pair distances (NaN where
    never seen)."""
    seen = np.isfinite(dist)
    lo = np.where(seen, dist, np.inf).min(axis=0)
    hi = np.where(seen, dist, -np.inf).max(axis=0)
    lo[~np.isfinite(lo)] = np.nan
    hi[~np.isfinite(hi)] = np.nan
    np.fill_diagonal(lo, 0.0)
    np.fill_diagonal(hi, 0.0)
    return lo, hi


def fit_subject_model(
    positions: FloatArray,
    markers: Sequence[str],
    name: str,
    rate: float,
    params: ModelParams | None = None,
    *,
    source: str = "",
    frames: tuple[int, int] | None = None,
) -> SubjectModel:
    """Train a :class:`SubjectModel` from one subject's labeled trajectories.

    ``positions`` is ``(T, M, 3)`` mm with NaN gaps (typically a whole recording, motion and
    all); ``markers`` the ``M`` names; ``rate`` Hz. Bodies come from
    :func:`~mocaplabel.core.structure.train_bodies` with ``params.cluster`` (the online labeler's
    clustering), ``D``/``A`` from :func:`~mocaplabel.core.structure.pair_distance_stats`, the
    process noise from :func:`~mocaplabel.core.motion.learn_process_noise`. ``frames`` records
    which frames of ``source`` these were (default ``(0, T)``). Raises :class:`InputError` on bad
    input and :class:`~mocaplabel.errors.TrainingError` when no marker was seen often enough.
    """
    from mocaplabel.errors import TrainingError

    params = params or ModelParams()
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise InputError(f"positions must be (T, M, 3), got {pos.shape}")
    t, m, _ = pos.shape
    if len(markers) != m:
        raise InputError(f"{len(markers)} marker names for {m} markers in positions")
    if t < 3:
        raise InputError(f"training needs at least 3 frames, got {t}")
    if not np.isfinite(rate) or rate <= 0:
        raise InputError(f"frame rate must be a positive number, got {rate!r}")
    pos = np.where(np.all(np.isfinite(pos), axis=2)[:, :, None], pos, np.nan)
    step = max(1, -(-t // params.max_frames))
    sample = pos[::step]
    seen = np.all(np.isfinite(sample), axis=2)
    min_frames = min(params.min_frames, max(3, sample.shape[0] // 5))
    dist = pair_distances(sample)  # once: the stats, the bodies, the ranges and the template
    bodies, _ = train_bodies(
        sample, np.zeros(m, dtype=np.intp), params.cluster, min_frames=min_frames, distances=dist
    )
    if not bodies:
        raise TrainingError(f"no marker of {name!r} was seen in {min_frames} or more frames")
    mean, sd, count = pair_stats_from_distances(dist)
    count = count * step if step > 1 else count
    np.fill_diagonal(mean, 0.0)
    np.fill_diagonal(sd, 0.0)
    dmin, dmax = _pair_range(dist)
    mean = 0.5 * (mean + mean.T)
    sd = 0.5 * (sd + sd.T)
    q = learn_process_noise(
        pos, 1.0 / rate, floor=params.accel_floor**2, inflation=params.accel_inflation
    )

    # Template pose: among the frames that see most markers, the one closest to D.
    n_seen = seen.sum(axis=1)
    top = np.argsort(-n_seen, kind="stable")[: params.template_candidates]
    cost = _pair_cost_of(dist[top], mean, sd)
    best = int(top[int(np.argmin(cost))])
    template = sample[best].copy()
    template -= np.nanmean(template, axis=0)

    # Per body, the frame with every marker seen whose internal distances best match D.
    shapes: list[FloatArray] = []
    for body in bodies:
        sub = sample[:, body]
        full = np.all(seen[:, body], axis=1)
        if full.any():
            cand = np.flatnonzero(full)
        else:
            cand = np.flatnonzero(seen[:, body].sum(axis=1) == seen[:, body].sum(axis=1).max())
        cand = cand[:: max(1, cand.size // 2000)]
        c = _pair_cost(sub[cand], mean[np.ix_(body, body)], sd[np.ix_(body, body)])
        shape = sub[int(cand[int(np.argmin(c))])].copy()
        shape -= np.nanmean(shape, axis=0)
        shapes.append(shape)

    return SubjectModel(
        name=name,
        markers=tuple(markers),
        bodies=tuple(tuple(int(i) for i in b) for b in bodies),
        mean=mean,
        sd=sd,
        count=count,
        dist_min=dmin,
        dist_max=dmax,
        process_noise=q,
        template=template,
        body_shapes=tuple(shapes),
        source=source,
        frames=frames if frames is not None else (0, t),
        rate=float(rate),
    )


@dataclass(frozen=True, eq=False)
class ModelStack:
    """Several subject models laid side by side, in the online labeler's global marker order.

    ``labels``: ``Subject:Marker`` of every marker of every model, model after model (``N``).
    ``subject_of``: ``(N,)`` index of each marker's model; ``offsets``: ``(len(models) + 1,)``,
    model ``k`` owns markers ``offsets[k]:offsets[k + 1]``. ``bodies``: every model's rigid
    bodies as global index arrays. ``mean``/``sd``: ``(N, N)`` mm, ``D``/``A`` within each
    subject, NaN across subjects. ``process_noise``: ``(N,)`` mm²/s⁴.
    """

    models: tuple[SubjectModel, ...]
    labels: tuple[str, ...]
    subject_of: IntArray
    offsets: IntArray
    bodies: tuple[IntArray, ...]
    mean: FloatArray
    sd: FloatArray
    process_noise: FloatArray

    @classmethod
    def of(cls, models: Sequence[SubjectModel]) -> ModelStack:
        """Stack ``models`` (subject names must differ: use :meth:`SubjectModel.instances`)."""
        models = tuple(models)
        if not models:
            raise InputError("at least one subject model is needed")
        names = [m.name for m in models]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InputError(f"subject names must differ, got {dup} more than once")
        sizes = np.array([m.n_markers for m in models], dtype=np.intp)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
        n = int(offsets[-1])
        mean = np.full((n, n), np.nan)
        sd = np.full((n, n), np.nan)
        bodies: list[IntArray] = []
        for k, m in enumerate(models):
            sl = slice(int(offsets[k]), int(offsets[k + 1]))
            mean[sl, sl] = m.mean
            sd[sl, sl] = m.sd
            bodies += [b + offsets[k] for b in m.body_arrays()]
        return cls(
            models=models,
            labels=tuple(label for m in models for label in m.labels),
            subject_of=np.repeat(np.arange(len(models), dtype=np.intp), sizes),
            offsets=offsets,
            bodies=tuple(bodies),
            mean=mean,
            sd=sd,
            process_noise=np.concatenate([m.process_noise for m in models]),
        )

    def split(self, values: npt.NDArray[Any]) -> list[npt.NDArray[Any]]:
        """Per model, its slice of a per-marker array (first axis ``N``)."""
        return [values[self.offsets[k] : self.offsets[k + 1]] for k in range(len(self.models))]
