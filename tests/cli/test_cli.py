"""The ``mocaplabel`` command: help, errors, and the eval/demo subcommands end to end."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import pytest

from mocaplabel.cli import COMMANDS, FIG6, FIG8, main
from mocaplabel.eval.toy import random_walk_scene
from mocaplabel.sim.scene import Scene

REPO = Path(__file__).resolve().parents[2]


def _fake_scene(n_subjects: int = 5, *, n_frames: int = 1200, downsample: int = 1,
                seed: int = 0, **_: Any) -> Scene:  # fmt: skip
    scene = random_walk_scene(n_subjects, 4, n_frames=n_frames, seed=seed, ghost_rate=0.5)
    if downsample == 1:
        return scene
    from mocaplabel.eval.toy import scene_from_truth

    return scene_from_truth(scene.labels, scene.truth[::downsample], rate=120.0 / downsample)


@pytest.fixture
def fake_presets(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    """A stand-in for mocaplabel.sim.presets that builds small random-walk scenes, with only
    the baseline registered (so these tests check the command's wiring, whatever else is)."""
    from mocaplabel.core import registry

    monkeypatch.setattr(registry, "LABELERS", {"closest-point": registry.LABELERS["closest-point"]})
    mod = types.ModuleType("mocaplabel.sim.presets")
    mod.scene_names = lambda: ("synthetic",)  # type: ignore[attr-defined]
    mod.synthetic_scene = _fake_scene  # type: ignore[attr-defined]
    mod.named_scene = lambda name, data_dir=None, **kw: _fake_scene(**kw)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "mocaplabel.sim.presets", mod)
    return mod


def _real_presets() -> types.ModuleType:
    try:
        return importlib.import_module("mocaplabel.sim.presets")
    except ImportError as exc:
        pytest.skip(f"mocaplabel.sim.presets not available yet: {exc}")


@pytest.mark.parametrize("argv", [["--help"], *[[name, "--help"] for name in COMMANDS]])
def test_help_of_every_command_exits_0(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    """--help works on the command and every subcommand, in-process."""
    assert main(argv) == 0
    assert "usage: mocaplabel" in capsys.readouterr().out


def test_help_and_version_via_python_m() -> None:
    """`python -m mocaplabel --help` runs as a program; --version prints the version."""
    out = subprocess.run(
        [sys.executable, "-m", "mocaplabel", "--help"], capture_output=True, text=True, cwd=REPO
    )
    assert out.returncode == 0 and "eval" in out.stdout and "demo" in out.stdout
    ver = subprocess.run(
        [sys.executable, "-m", "mocaplabel", "--version"], capture_output=True, text=True
    )
    assert ver.returncode == 0 and ver.stdout.startswith("mocaplabel 0.")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--rates", "120,abc"], "argument --rates"),
        (["eval", "--subjects", "0"], "argument --subjects: expected a positive integer"),
        (["eval", "--occlusion", "1.5"], "argument --occlusion"),
        (["eval", "--no-such-option"], "unrecognized arguments"),
        (["no-such-command"], "invalid choice"),
        ([], "choose a command"),
    ],
)
def test_bad_option_value_exits_2_with_message(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Bad options: exit status 2, 'mocaplabel: error: ...' on stderr, no traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"mocaplabel: error: {message}" in err or (message in err and "error:" in err)
    assert "Traceback" not in err


@pytest.mark.usefixtures("fake_presets")
def test_our_errors_exit_2_without_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    """Errors raised by mocaplabel (unknown labeler/scene, rate not dividing) exit 2 cleanly."""
    assert main(["eval", "--labelers", "nope", "--no-progress"]) == 2
    assert "mocaplabel: error: unknown labeler 'nope'; choose from: closest-point" in (
        capsys.readouterr().err
    )
    assert main(["eval", "--scene", "moon"]) == 2
    assert "unknown scene 'moon'" in capsys.readouterr().err
    assert main(["eval", "--rates", "50", "--frames", "20"]) == 2
    assert "cannot make 50 Hz from a 120 Hz scene" in capsys.readouterr().err


def test_eval_json_and_plots(
    fake_presets: types.ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """eval --json - prints only JSON on stdout (table on stderr) and writes both plots."""
    plots = tmp_path / "plots"
    argv = ["eval", "--frames", "120", "--subjects", "2", "--json", "-", "--plots", str(plots)]
    assert main([*argv, "--no-progress"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert [r["rate_hz"] for r in doc["runs"]] == [120.0, 60.0, 30.0]
    assert "closest-point" in captured.err
    assert (plots / FIG6).stat().st_size > 0 and (plots / FIG8).stat().st_size > 0


def test_eval_json_file(
    fake_presets: types.ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """eval --json FILE writes the report there and prints the table on stdout."""
    out = tmp_path / "report.json"
    argv = ["eval", "--frames", "80", "--rates", "120,60", "--json", str(out)]
    assert main([*argv, "--plots", str(tmp_path), "--no-progress"]) == 0
    assert "acc %" in capsys.readouterr().out
    assert len(json.loads(out.read_text())["runs"]) == 2


def test_demo_prints_accuracy_table(
    fake_presets: types.ModuleType, capsys: pytest.CaptureFixture[str]
) -> None:
    """demo --offline labels a synthetic scene and prints the accuracy table."""
    assert main(["demo", "--offline", "--frames", "60", "--subjects", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "closest-point" in out and "acc %" in out


def test_demo_on_real_synthetic_scene(capsys: pytest.CaptureFixture[str]) -> None:
    """With sim's presets: demo runs its labeler (``--labeler``, by default the registry's
    demo labeler) beside the baseline."""
    _real_presets()
    from mocaplabel.core.registry import demo_labeler_name

    assert main(["demo", "--offline", "--frames", "300", "--subjects", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "closest-point" in out and f"labeling with {demo_labeler_name()!r}" in out
    argv = ["demo", "--offline", "--frames", "300", "--subjects", "2", "--labeler", "online"]
    assert main([*argv, "--no-progress"]) == 0
    assert "labeling with 'online' beside" in capsys.readouterr().out


def test_eval_on_real_synthetic_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """With sim's presets: eval --scene synthetic --subjects 2 --json - gives JSON and plots.

    400 frames: sim keeps subjects apart for a clean start of 50 output frames plus a margin,
    which at 30 Hz (down-sampling 4) needs 3 s of 120 Hz capture.
    """
    _real_presets()
    argv = ["eval", "--scene", "synthetic", "--frames", "400", "--subjects", "2", "--json", "-"]
    argv += ["--labelers", "online-v2"]  # and the baseline beside it
    assert main([*argv, "--plots", str(tmp_path), "--no-progress"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {r["rate_hz"] for r in doc["runs"]} == {120.0, 60.0, 30.0}
    assert {r["labeler"] for r in doc["runs"]} == {"online-v2", "closest-point"}
    assert (tmp_path / FIG6).stat().st_size > 0 and (tmp_path / FIG8).stat().st_size > 0


# --- label and train -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("command", "words"),
    [
        ("label", ["--first-frame", "--baseline", "--labeler", "--train-frames", "--no-progress"]),
        ("train", ["--subject", "--frames", "the whole recording", "--plot", "--rigid-sd"]),
    ],
)
def test_label_and_train_help(
    command: str, words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """label --help and train --help exit 0 and describe their options (train's default
    window is the whole recording)."""
    assert main([command, "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for word in words:
        assert word in out


@pytest.fixture
def exported_scene(tmp_path: Path) -> tuple[Path, Path]:
    from mocaplabel.sim.export import export_scene
    from mocaplabel.sim.presets import synthetic_scene

    scene = synthetic_scene(2, n_frames=200, seed=1)
    export_scene(scene, tmp_path / "take.c3d", tmp_path / "first.c3d")
    return tmp_path / "take.c3d", tmp_path / "first.c3d"


def test_label_then_train_end_to_end(
    exported_scene: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """label writes a labeled C3D and prints the summary; train --show on that output prints
    each subject's rigid bodies; train --plot writes the Fig. 3 PNG."""
    from mocaplabel.io import read

    take, first = exported_scene
    out = tmp_path / "labeled.c3d"
    argv = ["label", str(take), "--first-frame", str(first), "-o", str(out), "--no-progress"]
    assert main([*argv, "--train-frames", "40"]) == 0
    text = capsys.readouterr().out
    for word in ("frames:", "markers:", "measured:", "recovered:", "unlabeled:", "frames/s"):
        assert word in text
    rec = read(out)
    assert "Ada:LFHD" in rec.labels and rec.n_frames == 200

    assert main(["train", str(out), "--show", "--frames", "0:60"]) == 0
    shown = capsys.readouterr().out
    assert "subject Ada" in shown and "subject Ben" in shown and "body  0" in shown
    png = tmp_path / "fig3.png"
    assert main(["train", str(out), "--subject", "Ben", "--plot", str(png)]) == 0
    assert png.stat().st_size > 0
    assert "subject Ben" not in capsys.readouterr().out  # --plot alone does not --show


def test_label_and_train_errors_exit_2(
    exported_scene: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Missing files, mismatched option combinations and bad ranges exit 2 with a message."""
    take, first = exported_scene
    out = str(tmp_path / "o.c3d")
    assert main(["label", str(tmp_path / "nope.c3d"), "--first-frame", str(first), "-o", out]) == 2
    err = capsys.readouterr().err
    assert "mocaplabel: error:" in err and "nope.c3d" in err and "Traceback" not in err
    argv = ["label", str(take), "--first-frame", str(first), "-o", out, "--no-progress"]
    assert main([*argv, "--baseline", "--train-frames", "20"]) == 2
    assert "--train-frames applies only" in capsys.readouterr().err
    assert main([*argv, "--baseline", "--labeler", "online"]) == 2
    assert "not allowed with" in capsys.readouterr().err
    assert main(["train", str(first), "--frames", "9:3"]) == 2
    assert "frame range" in capsys.readouterr().err
    assert main(["train", str(first), "--subject", "Zed"]) == 2
    assert "no subject 'Zed'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--suite", "--scene", "vicon53"], "--scene describe(s) one preset scene"),
        (["eval", "--suite", "--rates", "60", "--seed", "3"], "--rates, --seed describe(s)"),
        (["eval", "--quick"], "--quick go(es) with --suite"),
        (["eval", "--without", "twins", "--ablate"], "--without, --ablate go(es) with --suite"),
        (["eval", "--suite", "--split", "middle"], "argument --split: invalid choice"),
        (["eval", "--suite", "--data", "/no/such/dir"], "/no/such/dir does not exist"),
    ],
)
def test_eval_suite_refuses_options_that_do_not_go_with_it(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Scene options with --suite, suite options without it, bad values: exit 2, one line."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_eval_suite_quick_with_the_baseline_writes_tables_and_json(
    shared_mocap: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`eval --suite --quick` end to end (baseline only, one composition per half): every case
    of both halves in the summary, the per-scene table, the audit and the JSON."""
    out = tmp_path / "suite.json"
    argv = ["eval", "--suite", "--quick", "--compositions", "1", "--labelers", "closest-point"]
    argv += ["--jobs", "1", "--no-progress", "--data", str(shared_mocap), "--json", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Summary" in text and "Truth audit" in text and f"json: {out}" in text
    assert "vicon53_sehoon_squat" in text and "test-00" in text
    data = json.loads(out.read_text())
    assert {(r["half"], r["kind"]) for r in data["runs"]} == {
        (h, k) for h in ("tune", "test") for k in ("recording", "composition")
    }
    assert data["meta"]["quick"] is True
    assert all(run["scores"]["accuracy"] is not None for run in data["runs"])
    assert not (tmp_path / "eval-out").exists()


def test_eval_suite_names_an_unknown_step_before_running(
    shared_mocap: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "--suite", "--without", "nope", "--data", str(shared_mocap)]) == 2
    err = capsys.readouterr().err
    assert "labeler 'online' has no step 'nope'; its steps: repair" in err


def test_eval_without_plots_writes_no_file(
    fake_presets: types.ModuleType,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "--frames", "80", "--rates", "120,60", "--no-progress"]) == 0
    assert "plots:" not in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
