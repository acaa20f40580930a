"""Access control (docs/security.md): each attack of issue 26 item 5 is refused on a server with
a token, the owner's own use works, and a loopback server without a token works as before."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.typing import Origin

from mocaplabel.cli import main
from mocaplabel.io import read_stream
from mocaplabel.protocol import codec
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.protocol.messages import (
    Close,
    Closed,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Opened,
    Reset,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.server.config import resolve
from mocaplabel.sim.scene import Scene
from tests.server.conftest import (
    TIMEOUT,
    Client,
    client,
    frame_msg,
    make_config,
    open_msg,
    running,
    until,
)

TOKEN = "the-server-token-of-these-tests"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WRONG = "not-the-token-of-anything-at-all"


def secured(**kw: Any) -> Any:
    return make_config(token=TOKEN, **kw)


async def refused(c: Client, code: ErrorCode) -> Error:
    error: Error = await c.expect(Error)
    assert error.code == code, error
    return error


async def test_a_connection_without_the_server_token_is_refused_and_not_read(
    scene: Scene,
) -> None:
    """No token, a wrong one, or another scheme: one UNAUTHORIZED error, close code 1008, and
    what the client sent is never read. The token in the header or in the URL is accepted."""
    async with running(secured()) as server:
        cases = [
            (None, "no token was given"),
            ({"Authorization": f"Bearer {WRONG}"}, "the token given is not the server's"),
            ({"Authorization": f"Basic {TOKEN}"}, "no token was given"),
        ]
        for headers, why in cases:
            async with client(server, additional_headers=headers) as c:
                with contextlib.suppress(ConnectionClosed):  # the server may have closed
                    await c.send(open_msg(scene, "stolen"))
                error = await refused(c, ErrorCode.UNAUTHORIZED)
                assert why in error.message and "MOCAPLABEL_TOKEN" in error.message
                assert error.session is None
                with pytest.raises(ConnectionClosed):
                    await c.recv()
                assert c.ws.close_code == 1008
        stats = server.stats()
        assert stats["ws_unauthorized"] == 3 and stats["ws_messages"] == 0
        assert "stolen" not in server.sessions
        async with client(server, additional_headers=AUTH) as c:
            await c.send(GetStats(id=1))
            assert (await c.expect(Stats)).values["access_control"] == 1
        async with connect(f"ws://127.0.0.1:{server.ws_port}/?token={TOKEN}") as ws:
            await Client(ws).send(GetStats(id=2))
            await Client(ws).expect(Stats)


async def test_a_web_page_is_refused_at_the_handshake() -> None:
    """A WebSocket handshake with an Origin not allowed (none is, by default) gets HTTP 403,
    on a loopback server without a token too; clients that send no Origin are not affected."""
    async with running() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        for origin in ("http://evil.example", "http://localhost:8080", "null"):
            with pytest.raises(InvalidStatus) as info:
                async with connect(url, origin=Origin(origin)):
                    pass
            assert info.value.response.status_code == 403
            assert b"is not allowed" in info.value.response.body
        async with connect(url) as ws:  # no Origin: a program, not a page
            await Client(ws).send(GetStats())
            stats: Stats = await Client(ws).expect(Stats)
        assert stats.values["ws_origin_refused"] == 3
    async with running(make_config(allowed_origins=("http://LocalHost:8080",))) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        async with connect(url, origin=Origin("http://localhost:8080")) as ws:
            await Client(ws).send(GetStats())
            await Client(ws).expect(Stats)
        with pytest.raises(InvalidStatus):
            async with connect(url, origin=Origin("http://localhost:8081")):
                pass


async def test_only_the_owner_may_feed_reset_or_close_its_session(scene: Scene) -> None:
    """Another client holding the server token may subscribe, but its frames, reset and close
    (without the session's token or with another) are refused FORBIDDEN, change nothing, and
    it cannot take the name over; the owner's frames are labeled and its close works."""
    name = "take"
    async with (
        running(secured()) as server,
        client(server, additional_headers=AUTH) as owner,
        client(server, additional_headers=AUTH) as intruder,
    ):
        await owner.send(open_msg(scene, name))
        await intruder.send(Close(name, id=1))  # also while the session opens
        assert (await refused(intruder, ErrorCode.FORBIDDEN)).id == 1
        opened: Opened = await owner.expect(Opened)
        assert opened.token is not None and len(opened.token) >= 32
        await owner.send(Subscribe(name))
        await owner.expect(Subscribed)
        attacks: list[Any] = [
            Frame(name, 1000, scene.frame(3).astype(np.float32)),
            Frame(name, 1001, scene.frame(3).astype(np.float32), token=WRONG),
            Reset(name, id=2),
            Reset(name, id=3, token=WRONG),
            Close(name, id=4),
            Close(name, id=5, token=WRONG),
        ]
        for attack in attacks:
            await intruder.send(attack)
            error = await refused(intruder, ErrorCode.FORBIDDEN)
            assert error.session == name
            assert (error.seq, error.id) == (
                getattr(attack, "seq", None),
                getattr(attack, "id", None),
            )
            assert opened.token not in error.message and WRONG not in error.message
        await intruder.send(open_msg(scene, name, id=6))  # take the name over
        assert (await refused(intruder, ErrorCode.SESSION_EXISTS)).id == 6
        await intruder.send(Subscribe(name, id=7))  # watching needs the server token only
        assert (await intruder.expect(Subscribed)).id == 7
        for t in range(1, 6):
            await owner.send(frame_msg(scene, name, t))
        seqs = [(await owner.expect(LabeledFrame)).seq for _ in range(5)]
        assert seqs == [1, 2, 3, 4, 5]
        assert [(await intruder.expect(LabeledFrame)).seq for _ in range(5)] == seqs
        values = server.stats(name)
        assert values["frames_in"] == 5 and values["requests_forbidden"] == 7
        assert values["frames_late"] == 0 and values["frames_missing"] == 0
        assert server.stats()["ws_forbidden"] == 7
        await owner.send(Close(name, id=8))
        assert (await owner.expect(Closed)).id == 8
        assert (await intruder.expect(Closed)).id is None


async def test_ownership_survives_a_reconnect_only_with_the_session_token(scene: Scene) -> None:
    """The owner's connection goes, the session stays; a new connection is no owner until a
    request carries the session's token, then it is (its later frames need no token)."""
    name = "again"
    async with running(secured()) as server:
        async with client(server, additional_headers=AUTH) as first:
            await first.send(open_msg(scene, name))
            opened: Opened = await first.expect(Opened)
        assert opened.token is not None
        async with client(server, additional_headers=AUTH) as second:
            await second.send(Close(name, id=1))
            assert (await refused(second, ErrorCode.FORBIDDEN)).id == 1
            await second.send(Subscribe(name))
            await second.expect(Subscribed)
            first_frame = frame_msg(scene, name, 1)
            await second.send(
                Frame(name, 1, first_frame.points, 1, 1, token=opened.token)  # claims it
            )
            assert (await second.expect(LabeledFrame)).seq == 1
            await second.send(frame_msg(scene, name, 2))  # an owner now: no token needed
            assert (await second.expect(LabeledFrame)).seq == 2
            await second.send(Close(name, id=2))
            assert (await second.expect(Closed)).id == 2


async def test_a_session_claimed_with_its_token_is_not_abandoned(scene: Scene) -> None:
    """The opener leaves; a connection that presented the session's token owns it, so the
    session is kept past abandoned_timeout while that connection stays (no subscriber, no
    frame), and closed as abandoned once it leaves too."""
    name = "claimed"
    async with running(secured(abandoned_timeout=0.3)) as server:
        async with client(server, additional_headers=AUTH) as first:
            await first.send(open_msg(scene, name))
            opened: Opened = await first.expect(Opened)
        async with client(server, additional_headers=AUTH) as second:
            frame = frame_msg(scene, name, 1)
            await second.send(Frame(name, 1, frame.points, 1, 1, token=opened.token))
            await until(lambda: server.sessions[name].frames_in == 1, "the frame is taken")
            await asyncio.sleep(1.5)  # five abandoned_timeouts with no frame, owner present
            assert name in server.sessions
        await until(lambda: name not in server.sessions, "closed once its owners are gone")
        assert server.stats()["sessions_abandoned"] == 1


async def test_udp_frames_need_the_session_token(scene: Scene, tmp_path: Path) -> None:
    """A datagram without the session's token, or with another, is dropped before the session
    sees it (its seq does not count), counted, never labeled; the recording keeps no token."""
    name = "udp"
    async with (
        running(secured(record_dir=str(tmp_path))) as server,
        client(server, additional_headers=AUTH) as c,
    ):
        await c.send(open_msg(scene, name))
        opened: Opened = await c.expect(Opened)
        token = opened.token
        assert token is not None
        await c.send(Subscribe(name))
        await c.expect(Subscribed)
        points = scene.frame(1).astype(np.float32)
        bad = [Frame(name, 900, points), Frame(name, 901, points, token=WRONG)]
        good = [
            Frame(name, t, scene.frame(t).astype(np.float32), t, t, token=token)
            for t in range(1, 6)
        ]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for frame in [*bad, *good]:
                sock.sendto(codec.encode(frame), ("127.0.0.1", server.udp_port))
            seqs = [(await c.expect(LabeledFrame)).seq for _ in good]
        assert seqs == [1, 2, 3, 4, 5]
        values = server.stats(name)
        assert values["frames_unauthorized"] == 2 and values["frames_in"] == 5
        assert values["frames_late"] == 0 and values["frames_missing"] == 0
        stats = server.stats()
        assert stats["udp_unauthorized"] == 2 and stats["udp_rejected"] == 2
        await c.send(Close(name))
        await c.expect(Closed)
    (path,) = tmp_path.glob("udp-*.stream")
    assert token.encode() not in path.read_bytes() and TOKEN.encode() not in path.read_bytes()
    recorded = [r.message for r in read_stream(path) if isinstance(r.message, Frame)]
    assert [f.seq for f in recorded] == seqs and all(f.token is None for f in recorded)


async def test_without_a_token_a_loopback_server_works_as_before(scene: Scene) -> None:
    """No token: `opened` has no token field, any local client may act on any session (what
    docs/security.md says a loopback server without a token does not protect)."""
    async with running() as server, client(server) as a, client(server) as b:
        await a.send(open_msg(scene, "open"))
        data = await asyncio.wait_for(a.ws.recv(), TIMEOUT)
        assert isinstance(data, bytes) and b"token" not in data
        assert isinstance(codec.decode(data), Opened)
        await b.send(frame_msg(scene, "open", 1))
        await b.send(Close("open", id=1))
        assert (await b.expect(Closed)).id == 1
        assert server.stats()["access_control"] == 0
        assert server.stats()["ws_forbidden"] == 0


# ------------------------------------------------------------------ the serve command ---------
def test_serve_beyond_loopback_without_a_token_refuses_to_start(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MOCAPLABEL_TOKEN", raising=False)
    monkeypatch.delenv("MOCAPLABEL_CONFIG", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--ws-port", "0", "--udp-port", "0"]) == 2
    err = capsys.readouterr().err
    assert "host 0.0.0.0 is reachable from beyond this machine" in err
    assert "--insecure" in err and "--token generate" in err


@pytest.mark.parametrize(
    ("values", "words"),
    [
        ({"token": "short"}, r"token must be 16\.\.128 characters, got 5"),
        ({"token": "with spaces in the token"}, "printable ASCII without spaces"),
        ({"host": "192.168.1.20"}, "reachable from beyond"),
        ({"host": "studio-pc.local"}, "reachable from beyond"),
        ({"allowed_origins": "http://x.example/app"}, "an allowed origin is scheme://host"),
        ({"allowed_origins": "null"}, "an allowed origin is scheme://host"),
    ],
)
def test_bad_access_settings_say_what_is_wrong(values: dict[str, str], words: str) -> None:
    from mocaplabel.errors import ConfigError

    with pytest.raises(ConfigError, match=words) as info:
        resolve(values, {})
    assert "with spaces" not in str(info.value)  # a token is never quoted


def test_the_token_comes_from_flags_environment_or_the_config_file(tmp_path: Path) -> None:
    toml = tmp_path / "server.toml"
    toml.write_text(f'[server]\ntoken = "{TOKEN}-file"\nallowed_origins = ["http://a:1"]\n')
    assert resolve({}, {}, toml).token == f"{TOKEN}-file"
    assert resolve({}, {"MOCAPLABEL_TOKEN": f"{TOKEN}-env"}, toml).token == f"{TOKEN}-env"
    assert resolve({"token": f"{TOKEN}-flag"}, {"MOCAPLABEL_TOKEN": "x" * 20}).token == (
        f"{TOKEN}-flag"
    )
    config = resolve({"host": "0.0.0.0"}, {"MOCAPLABEL_TOKEN": TOKEN})
    assert config.host == "0.0.0.0" and TOKEN not in repr(config)
    assert resolve({"host": "0.0.0.0", "insecure": "true"}, {}).token == ""
    assert resolve({}, {}, toml).allowed_origins == ("http://a:1",)
    assert resolve({"host": "::1"}, {}).token == ""  # loopback: no token needed


async def _serve(*args: str) -> tuple[asyncio.subprocess.Process, list[str]]:
    """``mocaplabel serve ARGS`` on free ports; its stdout lines up to the WebSocket one (and
    the token line after it, if any)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", "serve", "--ws-port", "0", "--udp-port", "0",
        "--standby-worker", "false", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, start_new_session=True,
        env={k: v for k, v in os.environ.items() if k != "MOCAPLABEL_TOKEN"},
    )  # fmt: skip
    assert proc.stdout is not None
    lines = [(await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode()]
    if "generate" in args:
        lines.append((await asyncio.wait_for(proc.stdout.readline(), TIMEOUT)).decode())
    return proc, lines


async def _stop(proc: asyncio.subprocess.Process) -> str:
    proc.send_signal(signal.SIGTERM)
    _, err = await asyncio.wait_for(proc.communicate(), TIMEOUT)
    assert proc.returncode == 0
    return err.decode()


async def test_serve_insecure_starts_beyond_loopback_and_says_so() -> None:
    proc, (line,) = await _serve("--host", "0.0.0.0", "--insecure")
    port = re.search(r"ws://0\.0\.0\.0:(\d+)", line)
    assert port, line
    async with connect(f"ws://127.0.0.1:{port.group(1)}") as ws:
        await Client(ws).send(GetStats())
        await Client(ws).expect(Stats)
    assert "no token: every process that can reach 0.0.0.0" in await _stop(proc)


async def test_serve_generates_a_token_prints_it_and_requires_it() -> None:
    proc, (line, token_line) = await _serve("--token", "generate")
    port = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
    found = re.search(r"token (\S+) \(clients", token_line)
    assert port and found, (line, token_line)
    url = f"ws://127.0.0.1:{port.group(1)}"
    async with connect(url) as ws:
        await refused(Client(ws), ErrorCode.UNAUTHORIZED)
    headers = {"Authorization": f"Bearer {found.group(1)}"}
    async with connect(url, additional_headers=headers) as ws:
        await Client(ws).send(GetStats())
        await Client(ws).expect(Stats)
    err = await _stop(proc)
    assert found.group(1) not in err  # never logged
