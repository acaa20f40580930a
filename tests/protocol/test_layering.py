"""mocaplabel.protocol is sans-I/O: it imports no event loop, sockets, labeling core or server."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mocaplabel.protocol

FORBIDDEN = (
    "asyncio",
    "socket",
    "selectors",
    "mocaplabel.core",
    "mocaplabel.server",
    "mocaplabel.io",
)


def test_importing_the_protocol_loads_no_io_or_core() -> None:
    code = (
        "import sys, mocaplabel.protocol\n"
        f"bad = [m for m in sys.modules if m.startswith({FORBIDDEN!r})]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_protocol_sources_use_no_clock_or_io() -> None:
    folder = Path(mocaplabel.protocol.__file__).parent
    for path in folder.glob("*.py"):
        text = path.read_text(encoding="utf-8")
        for word in ("import time", "import socket", "import asyncio", "open(", "print("):
            assert word not in text, f"{path.name} uses {word!r}"
