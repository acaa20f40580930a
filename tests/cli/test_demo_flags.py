"""demo refuses flags that contradict each other or do not apply to the mode chosen."""

from __future__ import annotations

import pytest

from mocaplabel.cli import main


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--osc", "127.0.0.1:9001", "--no-osc"], "--no-osc turns OSC off"),
        (["--frames", "100"], "--frames go(es) with --offline"),
        (["--no-progress"], "--no-progress go(es) with --offline"),
        (["--offline", "--duration", "3"], "--duration apply to the live demo"),
        (["--offline", "--no-osc"], "--no-osc apply to the live demo"),
    ],
)
def test_conflicting_demo_flags_are_refused(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert main(["demo", *argv]) == 2
    assert message in capsys.readouterr().err
