"""What the server's child processes share: how they are started, how their end is told, and
the error one that fails raises (the labeling worker of a session, and the identification
process beside it)."""

from __future__ import annotations

import signal
from typing import Any

from mocaplabel.errors import MocapLabelError

#: The start method, stated explicitly (design: no fork of an asyncio process).
START_METHOD = "spawn"
#: How long the server waits for a child whose pipe closed to exit, to learn why it ended.
REAP_TIMEOUT_S = 5.0


class WorkerError(MocapLabelError):
    """A labeling worker could not start, or stopped unexpectedly."""


def describe_exit(exitcode: int | None) -> str:
    """How a child process ended, from its :attr:`multiprocessing.Process.exitcode`, as the end
    of a sentence: ``"was killed by SIGKILL (signal 9)"``, ``"exited with code 1"``; ``None``
    (it has not exited yet, though its pipe closed) says so."""
    if exitcode is None:
        return f"closed its pipe but had not exited {REAP_TIMEOUT_S:g} s later"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = "an unknown signal"
        return f"was killed by {name} (signal {-exitcode})"
    return f"exited with code {exitcode}"


def reap(process: Any, timeout: float = REAP_TIMEOUT_S) -> int | None:
    """Wait (at most ``timeout`` s, blocking: run it in an executor) for ``process`` to exit;
    its exit code, or None if it is still running."""
    try:
        process.join(timeout)
        code: int | None = process.exitcode
    except (OSError, ValueError):  # closed meanwhile by whoever stopped it
        return None
    return code
