"""Each label checked against its neighbourhood's pair distances (Eq. 1-2).

A marker whose measured links to its partners (at least two) are mostly off their mean distance
``D`` by more than ``link_z`` sds ``A`` and more than ``link_mm`` is on a point its body does
not put it at: its label is released (the point stays unlabeled this frame) and it competes
again from the next frame on.
"""

from __future__ import annotations

import numpy as np

from mocaplabel.core.labeler.params import VerifyParams
from mocaplabel.core.labeler.state import BoolArray, Structure
from mocaplabel.core.types import FloatArray


def contradicted(
    s: Structure, positions: FloatArray, measured: BoolArray, p: VerifyParams
) -> BoolArray:
    """``(M,)`` measured markers most of whose measured links break the structure."""
    slot = np.maximum(s.partners, 0)
    rows = np.arange(s.partners.shape[0])[:, None]
    link = np.maximum(s.link, 0)
    both = (s.partners >= 0) & (s.link >= 0) & measured[:, None] & measured[slot]
    d = np.linalg.norm(positions[slot] - positions[:, None, :], axis=2)
    mean = s.mean[rows, link]
    sd = np.sqrt(np.maximum(s.var[rows, link], 0.0))
    with np.errstate(invalid="ignore"):
        off = np.abs(d - mean)
        bad = both & (off > p.link_mm) & (off > p.link_z * sd)
    n_links = both.sum(axis=1)
    out: BoolArray = (n_links >= 2) & (2 * bad.sum(axis=1) > n_links)
    return out
