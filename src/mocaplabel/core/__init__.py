"""The labeling core: numpy/scipy only, no I/O."""

from mocaplabel.core.types import (
    FLAG_HAS_MODEL,
    FLAG_MEASURED,
    FLAG_OCCLUDED,
    FLAG_RECOVERED,
    FLAG_UNLABELED,
    FrameResult,
    Labeler,
)

__all__ = [
    "FLAG_HAS_MODEL",
    "FLAG_MEASURED",
    "FLAG_OCCLUDED",
    "FLAG_RECOVERED",
    "FLAG_UNLABELED",
    "FrameResult",
    "Labeler",
]
