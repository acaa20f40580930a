"""The Python client of a mocaplabel server: open sessions, send frames, iterate labeled frames.

:class:`AsyncClient` for asyncio code, :class:`Client` for scripts and notebooks (the same
client on a background event loop). Labeled frames arrive as :class:`LabeledResult` with numpy
arrays. Errors: :class:`~mocaplabel.errors.ConnectionRefused`,
:class:`~mocaplabel.errors.OpenRefused`, :class:`~mocaplabel.errors.AccessDenied`,
:class:`~mocaplabel.errors.ServerError`, :class:`~mocaplabel.errors.ConnectionLost` (all
:class:`~mocaplabel.errors.ClientError`). A server with a token wants it: ``connect(...,
token=...)`` or ``MOCAPLABEL_TOKEN``.
Usage: ``docs/client.md``. Replaying recordings: :mod:`mocaplabel.client.replay`.

>>> from mocaplabel.client import Client
>>> with Client.connect("ws://127.0.0.1:7601") as c:                  # doctest: +SKIP
...     c.open("take1", rate=120.0, labels=labels, first_points=first)
...     frames = c.subscribe()
...     c.send(points)
...     print(frames.next(timeout=5).positions)
"""

from mocaplabel.errors import (
    AccessDenied,
    ClientError,
    ConnectionLost,
    ConnectionRefused,
    OpenRefused,
    ServerError,
)

from .blocking import BlockingSubscription, Client
from .results import LabeledResult, SubjectResult
from .session import DEFAULT_UDP_PORT, DEFAULT_WS_URL, AsyncClient, Subscription
from .tokens import ENV_TOKEN

__all__ = [
    "DEFAULT_UDP_PORT",
    "DEFAULT_WS_URL",
    "ENV_TOKEN",
    "AccessDenied",
    "AsyncClient",
    "BlockingSubscription",
    "Client",
    "ClientError",
    "ConnectionLost",
    "ConnectionRefused",
    "LabeledResult",
    "OpenRefused",
    "ServerError",
    "SubjectResult",
    "Subscription",
]
