"""Shared fixtures: where the real recordings live, and skipping cleanly when they are absent."""

from __future__ import annotations

import json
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
