"""``mocaplabel serve`` as a real process: configuration precedence and graceful SIGTERM."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import sys
from pathlib import Path

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from mocaplabel.cli import main
from mocaplabel.core.registry import labeler_names
from mocaplabel.errors import ConfigError
from mocaplabel.protocol.limits import PROTOCOL_REVISION, ErrorCode
from mocaplabel.protocol.messages import (
    Closed,
    Error,
    GetStats,
    LabeledFrame,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.config import ServerConfig, resolve
from mocaplabel.server.health import check
from mocaplabel.server.health import main as health_main
from mocaplabel.sim.scene import Scene
from tests.server.conftest import TIMEOUT, Client, frame_msg, open_msg, running


def test_precedence_flags_over_env_over_toml_over_defaults(tmp_path: Path) -> None:
    toml = tmp_path / "server.toml"
    toml.write_text(
        '[server]\nudp_port = 9001\nws_port = 9002\nmax_sessions = 3\nosc_profile = "oscjack"\n'
        'osc_targets = ["127.0.0.1:9100"]\n'
    )
    env = {"MOCAPLABEL_WS_PORT": "9012", "MOCAPLABEL_MAX_SESSIONS": "4", "HOME": "/x"}
    config = resolve({"max_sessions": 5, "host": None}, env, toml)
    assert config.host == ServerConfig().host == "127.0.0.1"  # default
    assert config.udp_port == 9001  # TOML
    assert config.ws_port == 9012  # environment over TOML
    assert config.max_sessions == 5  # flag over environment
    assert config.osc_profile == 4096 and config.osc_targets == ("127.0.0.1:9100",)
    env["MOCAPLABEL_CONFIG"] = str(toml)
    assert resolve({}, env).udp_port == 9001  # the file named by the environment
    assert resolve({"osc_targets": "a:1, b:2"}, {}).osc_targets == ("a:1", "b:2")
    assert resolve({}, {"MOCAPLABEL_OSC_UNLABELED": "false"}).osc_unlabeled is False


@pytest.mark.parametrize(
    ("toml", "env", "flags", "words"),
    [
        ("udp_port = 'x'\n", {}, {}, "udp_port"),
        ("nonsense = 1\n", {}, {}, "unknown setting"),
        ("udp_port = \n", {}, {}, "TOML"),
        ("", {"MOCAPLABEL_WS_PORT": "99999"}, {}, "ws_port"),
        ("", {"MOCAPLABEL_OSC_UNLABELED": "maybe"}, {}, "MOCAPLABEL_OSC_UNLABELED"),
        ("", {}, {"osc_targets": "nohostport"}, "host:port"),
        ("", {}, {"osc_preset": "blender"}, "osc_preset"),
        ("", {}, {"max_sessions": "0"}, "max_sessions"),
        ("", {"MOCAPLABEL_UDP_RECEIVE_BUFFER": "100"}, {}, r"udp_receive_buffer must be 4096\.\."),
        ("udp_receive_buffer = 2147483648\n", {}, {}, "1 GiB"),
        ("", {}, {"worker_restarts": "-1"}, r"worker_restarts must be 0\.\.1000"),
        ("worker_restart_window = 0\n", {}, {}, "worker_restart_window must be > 0"),
        ("", {"MOCAPLABEL_SNAPSHOT_INTERVAL": "0"}, {}, r"snapshot_interval must be 1\.\.10000"),
        ("", {"MOCAPLABEL_SNAPSHOT_INTERVAL": "many"}, {}, "snapshot_interval"),
        ("", {}, {"standby_worker": "perhaps"}, "standby_worker"),
    ],
)
def test_bad_configuration_says_what_is_wrong(
    tmp_path: Path, toml: str, env: dict[str, str], flags: dict[str, str], words: str
) -> None:
    path = tmp_path / "server.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=words):
        resolve(flags, env, path)


def test_serve_help_lists_every_setting(capsys: pytest.CaptureFixture[str]) -> None:
    """Every setting, the default ports and WebSocket URL, and the labelers an open may name
    (the registry's current names, docs/protocol.md §1 and §3)."""
    assert main(["serve", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "UDP to port 7600" in out and "ws://HOST:7601/" in out
    assert f"Labelers an open may name: {', '.join(labeler_names())}." in out
    for flag in (
        "--config",
        "--host",
        "--udp-port",
        "--ws-port",
        "--osc-targets",
        "--osc-preset",
        "--osc-profile",
        "--subscriber-queue",
        "--worker-restarts",
        "--snapshot-interval",
        "--standby-worker",
        "MOCAPLABEL_WS_PORT",
    ):
        assert flag in out


def test_serve_refuses_a_missing_config_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--config", "/nonexistent/server.toml"]) == 2
    assert "cannot read config file" in capsys.readouterr().err


async def test_sigterm_closes_subscribers_with_a_reason_and_exits_zero(scene: Scene) -> None:
    env = dict(os.environ, MOCAPLABEL_UDP_PORT="0", MOCAPLABEL_STATS_INTERVAL="0.2")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "mocaplabel",
        "serve",
        "--ws-port",
        "0",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=env,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode()
        found = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert found, line
        async with connect(f"ws://127.0.0.1:{found.group(1)}") as ws:
            c = Client(ws)
            await c.send(open_msg(scene, "term"))
            await c.expect(Opened)
            await c.send(Subscribe("term"))
            await c.expect(Subscribed)
            for t in range(1, 4):
                await c.send(frame_msg(scene, "term", t))
            assert [(await c.expect(LabeledFrame)).seq for _ in range(3)] == [1, 2, 3]
            await asyncio.sleep(0.5)  # a stats log line or two
            proc.send_signal(signal.SIGTERM)
            closed = await c.expect(Closed)
            assert closed.session == "term" and "shutting down" in closed.reason
            with pytest.raises(ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), TIMEOUT)
            assert info.value.rcvd is not None
            assert info.value.rcvd.code == 1001
            assert "shutting down" in info.value.rcvd.reason
        assert await asyncio.wait_for(proc.wait(), TIMEOUT) == 0
        err = (await proc.stderr.read()).decode()
        assert "session term stats: frames_in=3 frames_labeled=3" in err
        assert "server stats:" in err
        assert "Traceback" not in err
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


def test_docker_example_config_is_valid() -> None:
    path = Path(__file__).resolve().parents[2] / "docker" / "server.toml"
    config = resolve({}, {}, path)
    assert config.max_sessions == 8


async def test_server_stats_use_the_spec_names_and_any_websocket_path_works() -> None:
    """`udp_rejected` (and its old name), `protocol_revision`; the server ignores the
    WebSocket path and query and negotiates no compression or subprotocol (docs/protocol.md
    §1)."""
    async with running() as server:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(b"not msgpack", ("127.0.0.1", server.udp_port))
        url = f"ws://127.0.0.1:{server.ws_port}/any/path?x=1"
        async with connect(url, compression="deflate") as ws:  # offered, declined
            assert ws.response is not None
            assert "Sec-WebSocket-Extensions" not in ws.response.headers
            assert "Sec-WebSocket-Protocol" not in ws.response.headers
            c = Client(ws)
            for _ in range(500):
                await c.send(GetStats(id=1))
                stats = await c.expect(Stats)
                if stats.values["udp_datagrams"] == 1:
                    break
                await asyncio.sleep(0.01)
    assert stats.id == 1
    assert stats.values["udp_rejected"] == stats.values["datagrams_rejected"] == 1
    assert stats.values["protocol_revision"] == PROTOCOL_REVISION


async def test_an_open_may_name_every_registered_labeler(scene: Scene) -> None:
    """The spec's labeler names are the registry's: `closest-point` opens (not `closest`), and
    an unknown name is answered BAD_OPEN listing them all."""
    async with running() as server, connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
        c = Client(ws)
        await c.send(open_msg(scene, "baseline", labeler="closest-point"))
        assert (await c.expect(Opened)).session == "baseline"
        await c.send(open_msg(scene, "nope", labeler="closest"))
        error = await c.expect(Error)
        assert error.code == ErrorCode.BAD_OPEN
        assert f"choose from: {', '.join(labeler_names())}" in error.message


async def test_health_check_asks_a_running_server_for_stats() -> None:
    async with running() as server:
        stats = await check(f"ws://127.0.0.1:{server.ws_port}")
    assert isinstance(stats, Stats)
    assert stats.session is None and stats.values["sessions"] == 0


def test_health_check_fails_when_nothing_listens(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound but not listening: connection refused
        assert health_main([f"ws://127.0.0.1:{port}"]) == 1
    assert "mocaplabel health" in capsys.readouterr().err
