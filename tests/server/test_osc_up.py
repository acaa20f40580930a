"""The OSC presets start from the capture's up axis: the session's (``open``'s ``up``) unless the
server is told one (``osc_source_up``)."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from mocaplabel.core.types import FLAG_OCCLUDED
from mocaplabel.errors import ConfigError
from mocaplabel.protocol.messages import LabeledFrame, Opened, Subscribe, Subscribed
from mocaplabel.protocol.osc import convert_points
from mocaplabel.server.config import ServerConfig
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TIMEOUT, client, frame_msg, make_config, open_msg, running


async def _osc_markers(
    scene: Scene, preset: str, open_up: str | None, server_up: str = ""
) -> tuple[dict[str, np.ndarray], list[LabeledFrame]]:
    """Stream 4 frames of ``scene`` through a server with an OSC target; the marker positions
    the target got (address -> xyz of the last frame) and the labeled frames."""
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    raw.setblocking(False)
    port = raw.getsockname()[1]
    config = make_config(
        osc_targets=(f"127.0.0.1:{port}",), osc_preset=preset, osc_source_up=server_up
    )
    n = 4
    async with running(config) as server, client(server) as c:
        await c.send(open_msg(scene, "up", up=open_up))
        await c.expect(Opened)
        await c.send(Subscribe("up"))
        await c.expect(Subscribed)
        for t in range(1, n + 1):
            await c.send(frame_msg(scene, "up", t))
        frames = [await c.expect(LabeledFrame) for _ in range(n)]
        loop = asyncio.get_running_loop()
        markers: dict[str, np.ndarray] = {}
        ends = 0
        while ends < n:
            data = await asyncio.wait_for(loop.sock_recv(raw, 65536), TIMEOUT)
            for msg in OscBundle(data):
                if msg.address == "/mocap/up/frame/end":
                    ends += 1
                elif len(msg.params) == 4 and isinstance(msg.params[0], float):
                    markers[msg.address] = np.array(msg.params[:3], np.float32)
    raw.close()
    return markers, frames


def _expected(scene: Scene, frame: LabeledFrame, preset: str, up: str) -> dict[str, np.ndarray]:
    names: dict[str, list[str]] = {}
    for label in scene.labels:
        subject, marker = label.split(":")
        names.setdefault(subject, []).append(marker)
    out: dict[str, np.ndarray] = {}
    for s in frame.subjects:
        xyz = convert_points(s.positions, preset, "mm", up)  # type: ignore[arg-type]
        for name, pos, flag in zip(names[s.name], xyz, s.flags, strict=True):
            if not flag & FLAG_OCCLUDED:
                out[f"/mocap/up/{s.name}/{name}"] = pos
    return out


@pytest.mark.parametrize("preset", ["unity", "unreal"])
async def test_the_session_s_up_axis_turns_the_preset(scene: Scene, preset: str) -> None:
    markers, frames = await _osc_markers(scene, preset, open_up="y")
    expected = _expected(scene, frames[-1], preset, "y")
    assert expected and set(expected) <= set(markers)
    for address, pos in expected.items():
        np.testing.assert_allclose(markers[address], pos, atol=1e-5)
    # and Y up is not what Z up gives
    as_z = _expected(scene, frames[-1], preset, "z")
    assert not all(np.allclose(markers[a], as_z[a]) for a in expected)


async def test_the_server_s_setting_wins_over_the_session_s(scene: Scene) -> None:
    markers, frames = await _osc_markers(scene, "unity", open_up="y", server_up="z")
    expected = _expected(scene, frames[-1], "unity", "z")
    for address, pos in expected.items():
        np.testing.assert_allclose(markers[address], pos, atol=1e-5)


def test_the_server_s_source_up_is_y_z_or_the_session_s() -> None:
    assert ServerConfig(osc_source_up="y").osc_source_up == "y"
    assert ServerConfig().osc_source_up == ""
    with pytest.raises(ConfigError, match="osc_source_up must be one of z, y"):
        ServerConfig(osc_source_up="up")
