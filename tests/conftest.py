"""Shared fixtures: where the real recordings live, and skipping cleanly when they are absent."""

from __future__ import annotations

import json
import resource
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

#: Real labeled recordings, beside the repository (never copied into it).
SHARED_MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"


def require_shared() -> Path:
    """The shared recordings folder, or skip the test with a message saying why."""
    if not SHARED_MOCAP.is_dir():
        pytest.skip(f"real recordings not found at {SHARED_MOCAP} (../shared/data/mocap)")
    return SHARED_MOCAP


@pytest.fixture
def shared_mocap() -> Path:
    return require_shared()


@pytest.fixture
def manifest() -> dict[str, Any]:
    folder = require_shared()
    data: dict[str, Any] = json.loads((folder / "manifest.json").read_text())
    return data


def file_size_limit(max_bytes: int) -> Callable[[], None]:
    """A ``preexec_fn`` for a child process that may write no file beyond ``max_bytes``: the
    kernel refuses the write past it (``RLIMIT_FSIZE``; ``SIGXFSZ`` ignored, so the write fails
    with ``EFBIG`` instead of killing the process), as a full disk would."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return limit
