"""Live input from capture systems: adapters that yield unlabeled frames from their own streams.

:func:`open_source` makes the adapter a source URL names: ``qtm://HOST[:PORT]`` (Qualisys Track
Manager's real-time protocol, :mod:`mocaplabel.sources.qtm`) or
``natnet://SERVER?local=IP[&multicast=GROUP]`` (OptiTrack Motive's NatNet stream,
:mod:`mocaplabel.sources.natnet`). Every adapter gives
:class:`SourceFrame` values (points in mm, the capture system's ids, frame number and time) and
reconnects by itself (:class:`Backoff`). The ``ingest`` bridge (:mod:`mocaplabel.client.ingest`)
and the server use them alike; this package depends only on :mod:`mocaplabel.errors`.
Setting QTM and Motive up: docs/sources.md.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

from mocaplabel.errors import ConfigError

from .base import Backoff, Source, SourceFrame, usable_ids

__all__ = ["SCHEMES", "Backoff", "Source", "SourceFrame", "open_source", "usable_ids"]

#: The source URL schemes understood, with the form of their URL.
SCHEMES = {
    "qtm": "qtm://HOST[:PORT]",
    "natnet": "natnet://SERVER[:PORT]?local=IP[&multicast=239.255.42.99][&units=m|cm|mm]",
}


def open_source(url: str, **settings: Any) -> Source:
    """The source ``url`` names (not connected yet: its ``start`` or ``frames`` connects).
    ``settings`` go to the adapter (e.g. ``backoff``, ``timeout``, ``queue_size``)."""
    scheme = urlsplit(url).scheme
    if scheme == "qtm":
        from .qtm import QtmSource

        return QtmSource.from_url(url, **settings)
    if scheme == "natnet":
        from .natnet import NatNetSource

        return NatNetSource.from_url(url, **settings)
    forms = ", ".join(SCHEMES.values())
    raise ConfigError(f"unknown source {url!r}: a source is one of {forms}")
