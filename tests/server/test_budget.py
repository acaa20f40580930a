"""The token bucket behind each connection's request budgets."""

from __future__ import annotations

import pytest

from mocaplabel.server.admission import client_of
from mocaplabel.server.budget import TokenBucket


def test_a_bucket_allows_its_burst_then_its_rate() -> None:
    bucket = TokenBucket(rate=10.0, burst=3, now=100.0)
    assert [bucket.take(100.0) for _ in range(4)] == [True, True, True, False]
    assert bucket.wait(100.0) == pytest.approx(0.1)
    assert not bucket.take(100.05) and bucket.take(100.1)
    assert bucket.take(200.0) and bucket.tokens == pytest.approx(2.0)  # refilled to the burst
    assert (bucket.spent, bucket.refused) == (5, 2)
    with pytest.raises(ValueError):
        TokenBucket(rate=0.0, burst=1, now=0.0)


def test_a_client_is_the_peer_ip_address() -> None:
    assert client_of(("127.0.0.1", 5000)) == client_of(("127.0.0.1", 5001)) == "127.0.0.1"
    assert client_of(("::ffff:10.0.0.7", 1, 0, 0)) == "10.0.0.7"
    assert client_of(("fe80::1%eth0", 1, 0, 2)) == "fe80::1"
    assert client_of(None) == "unknown"
