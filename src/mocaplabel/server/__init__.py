"""The streaming server: UDP/WebSocket ingest, one labeling worker per session, fan-out to
WebSocket subscribers and OSC targets (``mocaplabel serve``).

``Server``, ``ServerConfig`` and ``resolve`` are imported on first use, so ``mocaplabel --help``
does not load the server's dependencies.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mocaplabel.server.app import Server
    from mocaplabel.server.config import ServerConfig, resolve

__all__ = ["Server", "ServerConfig", "resolve"]

_WHERE = {
    "Server": "mocaplabel.server.app",
    "ServerConfig": "mocaplabel.server.config",
    "resolve": "mocaplabel.server.config",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
