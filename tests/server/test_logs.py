"""Rate-limited logging of bad UDP input."""

from __future__ import annotations

import logging

import pytest

from mocaplabel.server.logs import RateLimitedLog


def test_rate_limited_log_holds_back_and_counts(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("mocaplabel.server.test")
    quiet = RateLimitedLog(logger, interval=3600.0)
    with caplog.at_level(logging.WARNING, logger="mocaplabel.server.test"):
        for i in range(5):
            quiet.warning("bad datagram %d", i)
        chatty = RateLimitedLog(logger, interval=0.0)
        chatty.warning("first")
        chatty.warning("second")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["bad datagram 0", "first", "second"]
