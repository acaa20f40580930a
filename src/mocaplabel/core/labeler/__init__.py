"""The online labeler: one frame labeled by one assignment of markers to points.

See :mod:`.pipeline` for one frame's steps and ``docs/labeler.md`` for the design.
"""

from __future__ import annotations

from mocaplabel.core.labeler.params import STEPS, LabelerParams
from mocaplabel.core.labeler.pipeline import Labeler

__all__ = ["STEPS", "Labeler", "LabelerParams"]
