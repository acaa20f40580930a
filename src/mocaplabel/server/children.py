"""What the server's child processes share: how they are started, how their end is told, and
the error one that fails raises (the labeling worker of a session, and the identification
process beside it), and the budget that bounds their restarts."""

from __future__ import annotations

import multiprocessing.connection
import signal
from collections import deque
from typing import Any

from mocaplabel.errors import MocapLabelError

#: The start method, stated explicitly (design: no fork of an asyncio process).
START_METHOD = "spawn"
#: How long the server waits for a child whose pipe closed to exit, to learn why it ended.
REAP_TIMEOUT_S = 5.0


#: A started worker process and the server's end of its pipe (a standby, handed to a session).
StandbyProcess = tuple[Any, multiprocessing.connection.Connection]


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


class RestartBudget:
    """At most ``limit`` restarts within any ``window_s`` seconds (``limit`` 0: none), so a
    child that dies again and again is given up, never restarted in an endless loop."""

    def __init__(self, limit: int, window_s: float) -> None:
        self.limit = limit
        self.window_s = window_s
        self._times: deque[float] = deque()

    def spend(self, now: float) -> bool:
        """Count one restart at ``now`` (monotonic seconds) if the budget allows it."""
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        if len(self._times) >= self.limit:
            return False
        self._times.append(now)
        return True

    def refusal(self, what: str) -> str:
        """Why ``what`` is not restarted once :meth:`spend` said no."""
        if self.limit == 0:
            return f"{what} is not restarted (worker_restarts is 0)"
        return (
            f"{what} was restarted {self.limit} times within {self.window_s:g} s already: not again"
        )
