"""A token bucket: how many events a client may cause, at a sustained rate with a burst above it.

Bytes in, events out: the bucket holds no clock; every call is given the time (seconds, any
monotonic origin). A bucket starts full. :meth:`TokenBucket.take` spends one token when there
is one; :meth:`TokenBucket.wait` says how long until there is one, for a caller that would
rather wait (read no further) than refuse.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Tokens short of one that still count as one (the refill's rounding).
EPSILON = 1e-9


@dataclass
class TokenBucket:
    """``rate`` tokens per second refill the bucket up to ``burst`` tokens; each event spends
    one. ``spent`` counts the events taken, ``refused`` those that found it empty."""

    rate: float
    burst: float
    now: float
    tokens: float = field(init=False)
    spent: int = field(default=0, init=False)
    refused: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not (self.rate > 0 and self.burst >= 1):
            raise ValueError(
                f"a token bucket needs rate > 0 and burst >= 1, got {self.rate}, {self.burst}"
            )
        self.tokens = float(self.burst)

    def _refill(self, now: float) -> None:
        if now > self.now:
            self.tokens = min(self.burst, self.tokens + (now - self.now) * self.rate)
            self.now = now

    def take(self, now: float) -> bool:
        """Spend one token if there is one (True); else count a refusal (False)."""
        self._refill(now)
        if self.tokens >= 1.0 - EPSILON:
            self.tokens = max(0.0, self.tokens - 1.0)
            self.spent += 1
            return True
        self.refused += 1
        return False

    def wait(self, now: float) -> float:
        """Seconds until a token is there (0.0: :meth:`take` would succeed now)."""
        self._refill(now)
        short = 1.0 - self.tokens
        return short / self.rate if short > EPSILON else 0.0
