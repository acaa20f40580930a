"""The client side of access control: the Python client, and the replay, record and demo
commands, present the server token (``token=`` / ``--token`` / ``MOCAPLABEL_TOKEN``), carry the
session's token (UDP frames too), re-attach to a session after a reconnect, and say clearly
when the server refuses them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mocaplabel.cli import main
from mocaplabel.client import AccessDenied, AsyncClient, Client
from mocaplabel.errors import InputError
from mocaplabel.io import Recording, write_c3d
from mocaplabel.protocol.limits import ErrorCode
from mocaplabel.sim.scene import Scene
from tests.client.test_client import server_in_thread
from tests.server.conftest import TRAIN, make_config, running, small_scene

TOKEN = "the-server-token-of-these-tests"


async def _open(client: AsyncClient, scene: Scene, name: str) -> None:
    await client.open(
        name,
        rate=scene.rate,
        labels=scene.labels,
        first_points=scene.first_frame(),
        mode="lossless",
        train_frames=TRAIN,
    )


async def test_the_client_presents_the_tokens_and_reattaches_after_a_reconnect(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MOCAPLABEL_TOKEN", TOKEN)  # the default of connect(token=None)
    async with running(make_config(token=TOKEN)) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        udp = ("127.0.0.1", server.udp_port)
        async with await AsyncClient.connect(url, udp=udp) as owner:
            await _open(owner, scene, "take")
            token = owner.session_token()
            assert token is not None
            sub = await owner.subscribe()
            for t in range(1, 4):  # over UDP: each datagram carries the session's token
                await owner.send(scene.frame(t), source_frame=t)
            assert [(await sub.next(30)).seq for _ in range(3)] == [0, 1, 2]
        async with await AsyncClient.connect(url, token=TOKEN) as intruder:
            with pytest.raises(AccessDenied) as info:
                await intruder.close_session("take")
            assert info.value.code == ErrorCode.FORBIDDEN
            assert intruder.connected  # a refusal costs nothing else
        async with await AsyncClient.connect(url, udp=udp) as again:
            desc = await again.attach("take", token)
            assert desc.subjects and again.session_token() == token
            sub = await again.subscribe()
            await again.send(scene.frame(4), seq=3)
            assert (await sub.next(30)).seq == 3
            assert (await again.close_session()).session == "take"
        assert server.stats()["udp_unauthorized"] == 0


async def test_a_client_without_the_token_gets_access_denied(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MOCAPLABEL_TOKEN", raising=False)
    async with running(make_config(token=TOKEN)) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        for token in (None, "a-token-that-is-not-the-one"):
            async with await AsyncClient.connect(url, token=token) as client:
                with pytest.raises(AccessDenied) as info:
                    await _open(client, scene, "x")
                assert info.value.code == ErrorCode.UNAUTHORIZED
                assert "--token or MOCAPLABEL_TOKEN" in info.value.message
                with pytest.raises(AccessDenied):  # every later request says the same
                    await client.stats()
        assert "x" not in server.sessions
    with pytest.raises(InputError, match="'generate', which tells a server"):
        await AsyncClient.connect(url, token="generate")
    with pytest.raises(InputError, match="printable ASCII"):
        await AsyncClient.connect(url, token="two words")


def test_blocking_client_with_a_token(scene: Scene) -> None:
    with server_in_thread(token=TOKEN) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        with Client.connect(url, token=TOKEN) as client:
            assert client.stats()["access_control"] == 1
        with Client.connect(url, token="") as client, pytest.raises(AccessDenied):
            client.stats()


def test_replay_record_and_demo_commands_take_the_token(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MOCAPLABEL_TOKEN", raising=False)
    scene = small_scene()
    labeled = tmp_path / "take.c3d"
    write_c3d(labeled, Recording(scene.labels, scene.truth[:30], scene.rate))
    with server_in_thread(token=TOKEN) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        replay = ["replay", str(labeled), "--to", url, "--fast", "--quiet"]
        replay += ["--train-frames", str(TRAIN)]
        assert main(replay) == 2
        assert "UNAUTHORIZED" in capsys.readouterr().err
        assert main([*replay, "--token", TOKEN, "--keep-open"]) == 0
        out = capsys.readouterr().out
        assert "sent 29, labeled 29" in out and "stays open; its token" in out
        record = ["record", "--session", "nobody", "-o", str(tmp_path / "o.c3d"), "--server", url]
        assert main(record) == 2
        assert "UNAUTHORIZED" in capsys.readouterr().err
        monkeypatch.setenv("MOCAPLABEL_TOKEN", TOKEN)
        assert main(record) == 2  # let in: the session is what is missing now
        assert "UNKNOWN_SESSION" in capsys.readouterr().err
    demo = ["demo", "--duration", "1", "--subjects", "1", "--no-osc", "--quiet"]
    assert main([*demo, "--ws-port", "0", "--udp-port", "0", "--token", "generate"]) == 0
    out = capsys.readouterr().out
    assert "mocaplabel demo summary" in out
    shown = [line for line in out.splitlines() if line.strip().startswith("token")]
    assert len(shown) == 1 and "WebSocket clients present it" in shown[0]
    assert re.search(r"frames labeled\s+[1-9]", out)  # its own client presented the token
