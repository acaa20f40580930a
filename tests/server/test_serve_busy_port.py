"""`mocaplabel serve` on a port another program holds: one line naming the port and the setting
to change, status 2, no traceback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from .conftest import TIMEOUT


@pytest.mark.parametrize("kind", ["ws", "udp"])
def test_a_busy_port_is_one_line_naming_it(kind: str) -> None:
    family = socket.SOCK_STREAM if kind == "ws" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, family) as holder:
        holder.bind(("127.0.0.1", 0))
        if kind == "ws":
            holder.listen()
        port = holder.getsockname()[1]
        ports = {"ws": "0", "udp": "0", kind: str(port)}
        env = dict(os.environ, MOCAPLABEL_STANDBY_WORKER="false")
        done = subprocess.run(
            [sys.executable, "-m", "mocaplabel", "serve",
             "--ws-port", ports["ws"], "--udp-port", ports["udp"]],
            capture_output=True, text=True, timeout=TIMEOUT, env=env,
        )  # fmt: skip
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert f"port {port} on 127.0.0.1 is in use" in lines[0]
    assert f"--{kind}-port PORT" in lines[0] and "Traceback" not in done.stderr
