"""Logging helpers of the server."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """Logs at most one line per ``interval`` seconds, counting the ones it held back."""

    def __init__(self, logger: logging.Logger, interval: float) -> None:
        self._logger = logger
        self._interval = interval
        self._last = -float("inf")
        self._held = 0

    def warning(self, msg: str, *args: object) -> None:
        self.log(logging.WARNING, msg, *args)

    def info(self, msg: str, *args: object) -> None:
        self.log(logging.INFO, msg, *args)

    def log(self, level: int, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last >= self._interval:
            if self._held:
                msg += f" (and {self._held} more since the last report)"
            self._logger.log(level, msg, *args)
            self._last = now
            self._held = 0
        else:
            self._held += 1
