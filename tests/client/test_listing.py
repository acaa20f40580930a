"""``mocaplabel sessions`` lists a running server's sessions and closes one (only its owner or
a holder of its session token, on a server with a token)."""

from __future__ import annotations

import pytest

from mocaplabel.cli import main
from mocaplabel.client import Client
from mocaplabel.client.listing import SessionRow, format_rows
from tests.client.test_client import server_in_thread
from tests.server.conftest import TRAIN, small_scene

TOKEN = "the-server-token-of-these-tests"


def _open(client: Client, name: str) -> None:
    scene = small_scene()
    client.open(
        name,
        rate=scene.rate,
        labels=scene.labels,
        first_points=scene.first_frame(),
        mode="lossless",
        train_frames=TRAIN,
    )
    for t in range(1, 6):
        client.send(scene.frame(t), session=name)


def test_lists_the_sessions_and_closes_one(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MOCAPLABEL_TOKEN", raising=False)
    with server_in_thread() as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        assert main(["sessions", "--server", url]) == 0
        assert capsys.readouterr().out.strip() == "no sessions"
        with Client.connect(url) as client:
            _open(client, "stage-a")
            _open(client, "stage-b")
            client.stats("stage-b")  # the frames sent before it are in
            assert client.list_sessions() == {"stage-a": "open", "stage-b": "open"}
        assert main(["sessions", "--server", url]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert lines[0].split()[:3] == ["session", "state", "mode"]
        rows = {line.split()[0]: line.split() for line in lines[1:]}
        assert set(rows) == {"stage-a", "stage-b"}
        # session, state, mode, rate, subjects, subscribers, frames in
        assert rows["stage-b"][1:5] == ["open", "lossless", f"{small_scene().rate:.0f}", "2"]
        assert rows["stage-b"][6] == "5"
        assert main(["sessions", "--server", url, "--close", "stage-a"]) == 0
        assert "closed session 'stage-a'" in capsys.readouterr().out
        with Client.connect(url) as client:
            assert client.list_sessions() == {"stage-b": "open"}
        assert main(["sessions", "--server", url, "--close", "nobody"]) != 0
        assert "UNKNOWN_SESSION" in capsys.readouterr().err


def test_on_a_server_with_a_token_only_the_session_token_closes_another_s_session(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MOCAPLABEL_TOKEN", TOKEN)
    with server_in_thread(token=TOKEN) as server:
        url = f"ws://127.0.0.1:{server.ws_port}"
        with Client.connect(url) as owner:
            _open(owner, "take")
            session_token = owner.session_token()
            assert session_token
            assert main(["sessions", "--server", url, "--close", "take"]) != 0
            assert "FORBIDDEN" in capsys.readouterr().err
            close = ["sessions", "--server", url, "--close", "take"]
            assert main([*close, "--session-token", session_token]) == 0
            assert "closed session 'take'" in capsys.readouterr().out
            assert owner.list_sessions() == {}


def test_the_table_shows_a_session_still_opening_without_numbers() -> None:
    text = format_rows([SessionRow("warming", "opening")])
    assert text.splitlines()[1].split() == ["warming", "opening", "-", "-", "-", "-", "-", "-", "-"]
