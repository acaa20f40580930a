"""What the server's child processes share: how they are started, and the error one that fails
raises (the labeling worker of a session, and the identification process beside it)."""

from __future__ import annotations

from mocaplabel.errors import MocapLabelError

#: The start method, stated explicitly (design: no fork of an asyncio process).
START_METHOD = "spawn"


class WorkerError(MocapLabelError):
    """A labeling worker could not start, or stopped unexpectedly."""
