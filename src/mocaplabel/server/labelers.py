"""The labeler a worker runs: what it is built from (:class:`WorkerSpec`), how it is built and
started, its compiled kernels loaded before the first frame, and the identifier it uses while its
identification process is not ready."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

#: Millimetres per session unit.
UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass(frozen=True, eq=False)
class WorkerSpec:
    """What a worker needs to build and start its labeler (picklable).

    ``first_points`` ``(M, 3)`` in ``units`` (NaN = marker absent); ``rate`` in Hz.
    """

    session: str
    labeler: str
    labels: tuple[str, ...]
    first_points: npt.NDArray[np.float32]
    rate: float
    units: str = "mm"
    train_frames: int = 50
    log_level: int = logging.WARNING
    #: subject-model JSON texts (``Open.models``); when given, ``labels``/``first_points`` are
    #: unused and each model is used ``count`` times
    models: tuple[str, ...] = ()
    count: int = 1
    #: an online labeler identifies in a process of its own (:mod:`mocaplabel.server.identifier`)
    background_identify: bool = False
    #: frames between snapshots of the labeler's state sent to the server (0: none)
    snapshot_interval: int = 0


def build_labeler(spec: WorkerSpec, identifier: Any = None) -> Any:
    """The labeler of ``spec``: a registered name; ``train_frames`` applies to the online ones;
    ``identifier``: where an online labeler sends its identification jobs (None: inside
    ``label()``), given before it starts (it may build tables for it)."""
    from mocaplabel.core.online import OnlineLabeler
    from mocaplabel.core.registry import make_labeler

    labeler = make_labeler(spec.labeler)
    if identifier is not None and online_of(labeler) is not None:
        online_of(labeler).use_identifier(identifier)
    if spec.models:
        return _start_from_models(labeler, spec)
    if isinstance(labeler, OnlineLabeler) and labeler.params.train_frames != spec.train_frames:
        params = dataclasses.replace(labeler.params, train_frames=spec.train_frames)
        labeler = OnlineLabeler(params, name=labeler.name, identifier=identifier)
    scale = UNIT_SCALE[spec.units]
    first = np.asarray(spec.first_points, dtype=np.float64) * scale
    labeler.start(spec.labels, first, spec.rate)
    return labeler


def _start_from_models(labeler: Any, spec: WorkerSpec) -> Any:
    """Start an online labeler from the session's subject models (no labeled frame)."""
    import json

    from mocaplabel.core.model import SubjectModel
    from mocaplabel.errors import InputError

    if not hasattr(labeler, "start_models"):
        raise InputError(
            f"labeler {spec.labeler!r} cannot start from subject models; use 'online' or "
            "'online-v2'"
        )
    models: list[SubjectModel] = []
    for k, text in enumerate(spec.models):
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise InputError(f"model {k}: not JSON: {exc}") from exc
        models.extend(SubjectModel.from_dict(data).instances(spec.count))
    labeler.start_models(models, spec.rate)
    return labeler


_WARMED: set[str] = set()  # the labelers whose compiled kernels this process has loaded


def warm_up_once(labelers: tuple[str, ...] = ("online-v2", "online")) -> None:
    """Load (or compile) the compiled kernels of ``labelers``, once per process, before the
    first frame: loaded during the first frames instead, they would make a realtime session
    skip the frames its labeler trains on (milliseconds each from numba's cache, tens of
    seconds in all when the cache is empty)."""
    wanted = tuple(name for name in labelers if name not in _WARMED)
    if wanted:
        from mocaplabel.core.labeler.warmup import warm_up

        warm_up(wanted)
        _WARMED.update(wanted)


def online_of(labeler: Any) -> Any:
    """The online labeler inside ``labeler`` (itself, or a model-start wrapper's): one that
    identifies subjects and can do it in another process (``use_identifier``); else None."""
    from mocaplabel.core.online import ModelStartLabeler

    if isinstance(labeler, ModelStartLabeler):
        return labeler.online
    return labeler if hasattr(labeler, "use_identifier") else None


class Deferred:
    """An identifier that takes jobs and never answers. A restarted worker's labeler uses it
    while it replays frames that were identified in the background, and until its new
    identification process is ready (about a second), so that no identification runs inside
    ``label()`` meanwhile (tens of milliseconds a frame: a realtime session would skip frames);
    the job out is forgotten when the real one takes over (``use_identifier``)."""

    def prepare(self, models: Any, params: Any) -> None:
        pass

    def submit(self, job: Any) -> None:
        pass

    def poll(self) -> None:
        return None

    def fit(self, job: Any) -> None:
        pass

    def fitted(self) -> None:
        return None
