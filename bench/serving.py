"""A real ``mocaplabel serve`` process for the benchmarks that measure the server from outside."""

from __future__ import annotations

import asyncio
import contextlib
import re
import sys
from collections.abc import AsyncIterator

#: Seconds the server may take to print its start-up line.
TIMEOUT_S = 120.0


@contextlib.asynccontextmanager
async def serve(*args: str) -> AsyncIterator[str]:
    """A ``mocaplabel serve`` process on free loopback ports: yields its WebSocket URL."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", "serve", "--udp-port", "0", "--ws-port", "0",
        "--stats-interval", "0", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT_S)).decode()
        found = re.search(r"WebSocket (ws://[\d.]+:\d+)", line)
        if found is None:
            raise RuntimeError(f"unexpected start-up line from mocaplabel serve: {line!r}")
        yield found.group(1)
    finally:
        if proc.returncode is None:
            proc.terminate()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proc.wait(), 30.0)
        if proc.returncode is None:
            proc.kill()
