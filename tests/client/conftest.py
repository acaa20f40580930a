"""The client tests use the server tests' small scene."""

from __future__ import annotations

import pytest

from mocaplabel.sim.scene import Scene
from tests.server.conftest import small_scene


@pytest.fixture
def scene() -> Scene:
    return small_scene()
