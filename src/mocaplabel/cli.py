"""The ``mocaplabel`` command.

Each subcommand is a :class:`Command` in :data:`COMMANDS`: a help line, a function adding its
options to its parser, and a function running it (``Namespace -> exit status``). Adding one is
one entry in that table. Heavy modules (``sim``, ``eval``, matplotlib) are imported inside the
commands, so ``mocaplabel --help`` stays fast and works while parts are still being written.

Errors from mocaplabel's exception tree and bad option values print ``mocaplabel: error: ...`` to
stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from mocaplabel import __version__
from mocaplabel.argtypes import fraction as _fraction
from mocaplabel.argtypes import frame_range as _frame_range
from mocaplabel.argtypes import nonneg_float as _nonneg_float
from mocaplabel.argtypes import positive_int as _positive_int
from mocaplabel.errors import ConfigError, MocapLabelError

if TYPE_CHECKING:
    from mocaplabel.eval.run import EvalReport
    from mocaplabel.sim.scene import Scene

PROG = "mocaplabel"
#: Environment variable naming the folder of real recordings.
DATA_ENV = "MOCAPLABEL_DATA"
#: Default folder of real recordings, relative to the current directory.
DEFAULT_DATA = Path("..") / "shared" / "data" / "mocap"
#: Scenes known when this was written (the authority is ``mocaplabel.sim.presets.scene_names``).
KNOWN_SCENES = ("synthetic", "cmu-hdm05", "vicon53", "clouthier62")
FIG6 = "fig6-accuracy-vs-rate.png"
FIG8 = "fig8-recovery-vs-gap.png"
#: Default length of the demo scene (frames at 120 Hz): 10 s of capture, labeled in seconds.
DEMO_FRAMES = 1200

logger = logging.getLogger("mocaplabel.cli")


# --- argument parsing that reports instead of exiting --------------------------------------
class _UsageError(Exception):
    def __init__(self, usage: str, message: str) -> None:
        super().__init__(message)
        self.usage = usage


class _Exit(Exception):
    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises instead of calling ``sys.exit`` (so ``main`` returns)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(self.format_usage(), message)

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            sys.stderr.write(message)
        raise _Exit(status)


def _rates(text: str) -> list[float]:
    out = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            value = float("nan")
        if not value > 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(
                f"expected comma-separated positive frame rates such as 120,60,30, got {text!r}"
            )
        out.append(value)
    return out


def _names(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated names")
    return names


# --- shared pieces -------------------------------------------------------------------------
def _data_dir(flag: str | None) -> Path:
    """The recordings folder: --data over $MOCAPLABEL_DATA over ../shared/data/mocap."""
    if flag:
        return Path(flag)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else Path.cwd() / DEFAULT_DATA


def _presets() -> Any:
    try:
        presets = importlib.import_module("mocaplabel.sim.presets")
    except ImportError as exc:
        raise ConfigError(
            f"scene presets are not available (mocaplabel.sim.presets cannot be imported: {exc})"
        ) from exc
    return presets


def _labelers(names: Sequence[str] | None) -> dict[str, Callable[[], Any]]:
    from mocaplabel.core.registry import LABELERS

    if names is None:
        return dict(LABELERS)
    unknown = [n for n in names if n not in LABELERS]
    if unknown:
        raise ConfigError(f"unknown labeler {unknown[0]!r}; choose from: {', '.join(LABELERS)}")
    return {n: LABELERS[n] for n in dict.fromkeys(names)}


def _downsample_factors(source_rate: float, rates: Sequence[float]) -> list[int]:
    factors = []
    for rate in rates:
        k = source_rate / rate
        if rate > source_rate or abs(k - round(k)) > 1e-6:
            raise ConfigError(
                f"cannot make {rate:g} Hz from a {source_rate:g} Hz scene: the rate must divide "
                f"the source rate (e.g. {source_rate:g}, {source_rate / 2:g}, {source_rate / 4:g})"
            )
        factors.append(round(k))
    return factors


def _emit(text: str, *, to_stderr: bool = False) -> None:
    print(text, file=sys.stderr if to_stderr else sys.stdout, flush=True)


def _write_outputs(report: EvalReport, args: argparse.Namespace) -> None:
    from mocaplabel.eval.plots import plot_accuracy_vs_rate, plot_recovery_vs_gap
    from mocaplabel.eval.report import to_json

    json_to_stdout = args.json == "-"
    plots = Path(args.plots)
    fig6 = plot_accuracy_vs_rate(report, plots / FIG6)
    fig8 = plot_recovery_vs_gap(report, plots / FIG8)
    _emit(f"plots: {fig6}, {fig8}", to_stderr=json_to_stdout)
    if args.json:
        _write_json(to_json(report), args.json, indent=2)


def _write_json(data: Any, target: str, indent: int | None = None) -> None:
    """``data`` as JSON to the file ``target`` (``-``: standard output)."""
    text = json.dumps(data, indent=indent)
    if target == "-":
        _emit(text)
        return
    try:
        Path(target).write_text(text + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write {target}: {exc.strerror or exc}") from exc
    _emit(f"json: {target}")


# --- eval ----------------------------------------------------------------------------------
#: Options that describe one preset scene, with their defaults: none of them applies to --suite.
_SCENE_DEFAULTS: dict[str, Any] = {
    "scene": "synthetic",
    "subjects": 5,
    "frames": None,
    "rates": [120.0, 60.0, 30.0],
    "noise": 0.5,
    "occlusion": 0.03,
    "ghosts": 1.0,
    "approach": None,
    "seed": 0,
    "with_models": False,
    "plots": "eval-out",
}
#: Options of --suite alone.
_SUITE_OPTIONS = ("split", "quick", "without", "ablate", "jobs", "compositions")


def _configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene",
        metavar="NAME",
        help=f"scene preset: {', '.join(KNOWN_SCENES)} (default: synthetic)",
    )
    p.add_argument(
        "--data",
        metavar="DIR",
        help=f"folder of real recordings (default: ${DATA_ENV}, else {DEFAULT_DATA} from the "
        "current directory)",
    )
    p.add_argument("--subjects", type=_positive_int, help="people (default: 5)")
    p.add_argument(
        "--frames", type=_positive_int, metavar="N", help="scene length (default: the preset's)"
    )
    p.add_argument(
        "--rates",
        type=_rates,
        metavar="HZ,...",
        help="frame rates to evaluate, each dividing the source rate (default: 120,60,30)",
    )
    p.add_argument(
        "--labelers",
        type=_names,
        metavar="NAME,...",
        help="labelers to run (default: all registered; with --suite: online); the "
        "closest-point baseline always runs",
    )
    p.add_argument("--noise", type=_nonneg_float, metavar="MM",
                   help="point jitter, mm (default: 0.5)")  # fmt: skip
    p.add_argument("--occlusion", type=_fraction, metavar="FRACTION",
                   help="fraction of marker samples hidden in bursts (default: 0.03)")  # fmt: skip
    p.add_argument("--ghosts", type=_nonneg_float, metavar="RATE",
                   help="mean ghost points per frame (default: 1.0)")  # fmt: skip
    p.add_argument("--approach", type=_nonneg_float, metavar="MM",
                   help="closest approach between people, mm (default: the preset's)")  # fmt: skip
    p.add_argument("--seed", type=int, help="random seed (default: 0)")
    p.add_argument(
        "--with-models",
        action="store_true",
        default=None,
        help="also run the online labeler started from subject models (no labeled "
        "frame), trained on each subject's trajectories in the scene",
    )
    p.add_argument("--json", metavar="FILE", help="write the report as JSON to FILE ('-': stdout)")
    p.add_argument("--plots", metavar="DIR",
                   help="folder for the Fig. 6 and Fig. 8 PNGs (default: ./eval-out)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    suite = p.add_argument_group(
        "accuracy suite",
        "--suite runs every shared recording as captured and randomized compositions of 2-8 "
        "people, each in its half of the fixed tuning/test split, from a first frame and from "
        "models, beside the closest-point baseline (docs/suite.md)",
    )
    suite.add_argument("--suite", action="store_true", help="run the accuracy suite")
    suite.add_argument("--split", choices=("tune", "test", "all"),
                       help="which half to run (default: all, both reported)")  # fmt: skip
    suite.add_argument("--quick", action="store_true",
                       help="a fixed subset for daily use: recordings cut to 1200 frames, "
                       "4 short compositions per half")  # fmt: skip
    suite.add_argument("--without", action="append", metavar="STEP",
                       help="run the labelers without this optional step (repeatable)")  # fmt: skip
    suite.add_argument("--ablate", action="store_true",
                       help="also run the test half with each optional step of the first "
                       "labeler off, one at a time, and report each step's effect")  # fmt: skip
    suite.add_argument("--compositions", type=_positive_int, metavar="N",
                       help="compositions per half (default: 16; 4 with --quick)")  # fmt: skip
    suite.add_argument("--jobs", type=_positive_int, metavar="N",
                       help="worker processes (default: one per core)")  # fmt: skip


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate labelers on a scene at several frame rates, or run the accuracy suite."""
    if args.suite:
        conflict = [_flag(k) for k in _SCENE_DEFAULTS if getattr(args, k) is not None]
        if conflict:
            raise ConfigError(
                f"{', '.join(conflict)} describe(s) one preset scene and do(es) not apply to "
                "--suite, which builds its own scenes"
            )
        return _eval_suite(args)
    extra = [_flag(k) for k in _SUITE_OPTIONS if getattr(args, k)]
    if extra:
        raise ConfigError(f"{', '.join(extra)} go(es) with --suite")
    for key, value in _SCENE_DEFAULTS.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return _eval_scene(args)


def _eval_scene(args: argparse.Namespace) -> int:
    from mocaplabel.eval.report import format_table
    from mocaplabel.eval.run import evaluate_rates

    presets = _presets()
    names = tuple(presets.scene_names())
    if args.scene not in names:
        raise ConfigError(f"unknown scene {args.scene!r}; choose from: {', '.join(names)}")
    labelers = _labelers(args.labelers)
    kwargs: dict[str, Any] = {
        "n_subjects": args.subjects,
        "noise_mm": args.noise,
        "occlusion_fraction": args.occlusion,
        "ghost_rate": args.ghosts,
        "seed": args.seed,
    }
    if args.frames is not None:
        kwargs["n_frames"] = args.frames
    if args.approach is not None:
        kwargs["closest_approach_mm"] = args.approach
    data = _data_dir(args.data)
    cache: dict[int, Scene] = {}

    def make_scene(k: int) -> Scene:
        if k not in cache:
            logger.info("building scene %s (down-sampled by %d)", args.scene, k)
            cache[k] = presets.named_scene(args.scene, data, downsample=k, **kwargs)
        return cache[k]

    factors = _downsample_factors(make_scene(1).rate, args.rates)
    if args.with_models:
        from mocaplabel.core.online import ModelStartLabeler
        from mocaplabel.eval.run import models_from_truth

        models = models_from_truth(make_scene(1))
        labelers = {**labelers, "online-models": lambda: ModelStartLabeler(models)}
    report = evaluate_rates(
        make_scene, factors, labelers, progress=not args.no_progress, scene_name=args.scene
    )
    _emit(format_table(report), to_stderr=args.json == "-")
    _write_outputs(report, args)
    return 0


def _eval_suite(args: argparse.Namespace) -> int:
    from mocaplabel.core.registry import ONLINE
    from mocaplabel.eval.suite import format_suite, run_suite
    from mocaplabel.eval.suite.report import to_json

    names = list(_labelers(args.labelers or [ONLINE]))
    result = run_suite(
        _data_dir(args.data),
        half=args.split or "all",
        labelers=names,
        without=args.without or (),
        ablate=args.ablate,
        quick=args.quick,
        compositions=args.compositions,
        jobs=args.jobs,
        progress=not args.no_progress,
    )
    _emit(format_suite(result), to_stderr=args.json == "-")
    if args.json:
        _write_json(to_json(result.rows, meta=result.meta, ablation=result.ablation), args.json)
    return 0


# --- demo ----------------------------------------------------------------------------------
def _configure_demo(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Start a server here, stream a synthetic scene of interacting people to it in real "
        "time, subscribe, and show fps, accuracy, latency, skipped and dropped frames; "
        "Ctrl-C (or --duration) stops it with a summary. --offline runs the labelers in-process "
        "instead and prints the accuracy table (online vs closest point)."
    )
    p.add_argument("--subjects", type=_positive_int, default=5, help="people (default: 5)")
    p.add_argument("--rate", type=float, default=120.0, metavar="HZ",
                   help="capture rate (default: 120)")  # fmt: skip
    p.add_argument("--duration", type=float, metavar="S",
                   help="stream S seconds, then the summary (default: until Ctrl-C)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--ws-port", type=int, default=7601, metavar="PORT",
                   help="the server's WebSocket port (default: 7601; 0: any free)")  # fmt: skip
    p.add_argument("--udp-port", type=int, default=7600, metavar="PORT",
                   help="the server's UDP port (default: 7600; 0: any free)")  # fmt: skip
    p.add_argument("--osc", default="127.0.0.1:9000", metavar="HOST:PORT",
                   help="OSC target (default: 127.0.0.1:9000)")  # fmt: skip
    p.add_argument("--no-osc", action="store_true", help="no OSC output")
    p.add_argument("--osc-preset", default="unity", choices=("unity", "unreal", "raw"),
                   help="OSC axes and units (default: unity)")  # fmt: skip
    p.add_argument("--token", metavar="TOKEN",
                   help="the demo server's token, which its clients must present ('generate': "
                   "make one and show it; default: $MOCAPLABEL_TOKEN, else none)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--offline", action="store_true",
                   help="no server: label in-process and print the accuracy table")  # fmt: skip
    p.add_argument("--frames", type=_positive_int, default=DEMO_FRAMES, metavar="N",
                   help=f"--offline: scene length at 120 Hz (default: {DEMO_FRAMES})")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="--offline: no progress bars")


def cmd_demo(args: argparse.Namespace) -> int:
    """The live demo (server, streamed synthetic scene, status line, summary), or --offline."""
    if args.offline:
        return _demo_offline(args)
    from mocaplabel.client.cli import run_until_interrupted, status_printer
    from mocaplabel.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        subjects=args.subjects,
        rate=args.rate,
        duration=args.duration,
        seed=args.seed,
        ws_port=args.ws_port,
        udp_port=args.udp_port,
        osc=None if args.no_osc else args.osc,
        osc_preset=args.osc_preset,
        token=args.token if args.token is not None else os.environ.get("MOCAPLABEL_TOKEN", ""),
    )
    with status_printer(not args.quiet) as show:
        summary = run_until_interrupted(
            lambda stop: run_demo(cfg, stop=stop, emit=_emit, status=show)
        )
    _emit(summary.format())
    return 0


def _demo_offline(args: argparse.Namespace) -> int:
    """Label a synthetic multi-person scene with the best labeler beside the baseline."""
    from mocaplabel.core.registry import BASELINE, best_labeler_name
    from mocaplabel.eval.report import format_table
    from mocaplabel.eval.run import evaluate

    presets = _presets()
    best = best_labeler_name()
    _emit(
        f"mocaplabel demo: {args.subjects} people, {args.frames} frames at 120 Hz; "
        f"labeling with {best!r}" + (f" beside {BASELINE!r}" if best != BASELINE else "")
    )
    scene = presets.synthetic_scene(args.subjects, n_frames=args.frames, seed=args.seed)
    report = evaluate(
        scene, _labelers([BASELINE, best]), progress=not args.no_progress, scene_name="synthetic"
    )
    _emit(format_table(report))
    return 0


# --- label ---------------------------------------------------------------------------------
def _configure_label(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "input",
        metavar="INPUT.c3d",
        help="unlabeled recording: each frame's points are its channels with data "
        "(channel names are ignored)",
    )
    start = p.add_mutually_exclusive_group(required=True)
    start.add_argument(
        "--first-frame",
        metavar="LABELED.c3d",
        help="labeled recording whose first frame names INPUT's first-frame points "
        "(Subject:Marker channels, matched by position)",
    )
    start.add_argument(
        "--model",
        action="append",
        metavar="SUBJECT.json",
        help="subject model file from 'mocaplabel train -o' (repeat for several subjects): "
        "label with no labeled frame, subjects found by identification",
    )
    p.add_argument(
        "--count",
        type=_positive_int,
        default=1,
        metavar="N",
        help="with --model: people wearing each model's marker set (default: 1)",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT.c3d|OUT.trc",
        help="labeled output, C3D or TRC by its suffix (checked before labeling; not an input): "
        "one channel per Subject:Marker, then *0.. for unlabeled points",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--baseline",
        action="store_true",
        help="use the closest-point baseline instead of the online labeler",
    )
    which.add_argument("--labeler", metavar="NAME", help="any registered labeler (default: online)")
    p.add_argument(
        "--train-frames",
        type=_positive_int,
        metavar="N",
        help="frames the online labeler trains on (default: 50)",
    )
    p.add_argument(
        "--match-tol",
        type=_nonneg_float,
        default=5.0,
        metavar="MM",
        help="first-frame matching tolerance, mm (default: 5)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_label(args: argparse.Namespace) -> int:
    """Label an unlabeled recording from a labeled first frame; write a labeled C3D."""
    from mocaplabel.core.registry import BASELINE
    from mocaplabel.jobs import format_label_summary, label_file, make_job_labeler

    if args.model:
        return _label_with_models(args)
    if args.count != 1:
        raise ConfigError("--count needs --model")
    name = BASELINE if args.baseline else args.labeler
    labeler = make_job_labeler(name, train_frames=args.train_frames)
    if not args.match_tol > 0:
        raise ConfigError("--match-tol must be greater than 0")
    summary = label_file(
        args.input,
        args.first_frame,
        args.output,
        labeler=labeler,
        match_tol_mm=args.match_tol,
        progress=not args.no_progress,
    )
    _emit(format_label_summary(summary))
    return 0


def _label_with_models(args: argparse.Namespace) -> int:
    from mocaplabel.jobs import format_consistency, format_label_summary, label_file_models

    if args.baseline or args.labeler or args.train_frames:
        raise ConfigError(
            "--model labels with the online labeler; drop --baseline, --labeler and --train-frames"
        )
    summary, report = label_file_models(
        args.input,
        args.model,
        args.output,
        count=args.count,
        progress=not args.no_progress,
    )
    _emit(format_label_summary(summary))
    _emit(format_consistency(report))
    return 0


# --- train ---------------------------------------------------------------------------------
def _size(text: str) -> int:
    value = _positive_int(text)
    if not 2 <= value <= 8:
        raise argparse.ArgumentTypeError(f"expected a body size from 2 to 8, got {text!r}")
    return value


def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "recording",
        metavar="LABELED.c3d|.trc",
        help="labeled recording (only Subject:Marker channels are used)",
    )
    p.add_argument("--subject", metavar="PREFIX", help="only this subject (default: every one)")
    p.add_argument(
        "--frames",
        type=_frame_range,
        metavar="A:B",
        help="training frames, a range like a Python slice (default: 0:50, the "
        "first 50 frames, the paper's training window; with -o: the whole recording)",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="SUBJECT.json",
        help="write a subject model file (docs/model-format.md) for `label --model`; with "
        "several subjects and no --subject, one file per subject, named "
        "SUBJECT_<Name>.json beside it",
    )
    p.add_argument(
        "--name",
        metavar="NAME",
        help="subject name stored in the model (default: the subject prefix, or the "
        "file name when labels have none); needs one subject",
    )
    p.add_argument(
        "--show",
        action="store_true",
        help="print each subject's rigid bodies (default when neither --plot nor -o is given)",
    )
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="write the deviation matrix with the bodies outlined (the paper's "
        "Fig. 3); needs --subject when the recording has several subjects",
    )
    p.add_argument(
        "--rigid-sd",
        type=_nonneg_float,
        metavar="MM",
        help="markers form one body while their pair-distance deviation stays "
        "below this, mm (default: 6)",
    )
    p.add_argument(
        "--max-size",
        type=_size,
        metavar="N",
        help="most markers in one rigid body, 3 to 8 (default: 6)",
    )


def cmd_train(args: argparse.Namespace) -> int:
    """Train and show each subject's structure model (rigid bodies) from a labeled recording."""
    from mocaplabel.core.structure import ClusterParams
    from mocaplabel.jobs import format_train_summary, plot_deviation_matrix, train_structure

    overrides: dict[str, Any] = {}
    if args.rigid_sd is not None:
        if not args.rigid_sd > 0:
            raise ConfigError("--rigid-sd must be greater than 0")
        overrides["rigid_sd_mm"] = args.rigid_sd
    if args.max_size is not None:
        overrides["max_size"] = args.max_size
        overrides["min_size"] = min(ClusterParams().min_size, args.max_size)
    try:
        params = ClusterParams(**overrides)
    except MocapLabelError as exc:
        raise ConfigError(str(exc)) from exc
    if args.output:
        from mocaplabel.core.model import ModelParams
        from mocaplabel.io import write_model
        from mocaplabel.jobs import format_model, model_paths, train_models

        models = train_models(
            args.recording,
            subject=args.subject,
            frames=args.frames,
            params=ModelParams(cluster=params),
            name=args.name,
        )
        for model, path in zip(models, model_paths(args.output, models), strict=True):
            write_model(path, model)
            _emit(format_model(model, path))
        if not (args.show or args.plot):
            return 0
    elif args.name is not None:
        raise ConfigError("--name names the model written by -o/--output")
    frames = args.frames if args.frames is not None or not args.output else (0, None)
    summary = train_structure(args.recording, subject=args.subject, frames=frames, params=params)
    if args.show or not args.plot:
        _emit(format_train_summary(summary))
    if args.plot:
        out = plot_deviation_matrix(summary, args.subject, args.plot)
        _emit(f"plot: {out}")
    return 0


# --- the command table ---------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """A subcommand: one help line, its options, and what it runs (returns the exit status)."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {
    "eval": Command(
        "evaluate labelers against ground truth (accuracy vs frame rate, recovery error)",
        _configure_eval,
        cmd_eval,
    ),
    "demo": Command(
        "live demo: a server labeling 5 synthetic people streamed in real time (--offline)",
        _configure_demo,
        cmd_demo,
    ),
    "label": Command(
        "label an unlabeled recording from a labeled first frame (writes a labeled C3D)",
        _configure_label,
        cmd_label,
    ),
    "train": Command(
        "train subject models (rigid bodies; -o writes a model file) from a labeled recording",
        _configure_train,
        cmd_train,
    ),
    "serve": Command(
        "run the streaming server (UDP/WebSocket ingest, WebSocket and OSC output)",
        lambda p: importlib.import_module("mocaplabel.server.cli").configure(p),
        lambda args: importlib.import_module("mocaplabel.server.cli").run(args),
    ),
    "replay": Command(
        "stream a C3D, TRC or stream file to a server (labels stripped); --check scores it",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_replay(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_replay_command(args),
    ),
    "record": Command(
        "write a session's labeled frames to a C3D or stream file",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_record(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_record_command(args),
    ),
    "recover": Command(
        "finish the stream files a killed record or server left (.partial), and their C3D",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_recover(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_recover_command(args),
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Real-time labeling of optical motion-capture markers of interacting people.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name, command in COMMANDS.items():
        p = sub.add_parser(name, help=command.help, description=command.help)
        command.configure(p)
        p.set_defaults(run=command.run)
    return parser


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    root = logging.getLogger("mocaplabel")
    root.handlers[:] = [handler]
    root.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``mocaplabel`` command; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.error(f"choose a command: {', '.join(COMMANDS)}")
        _setup_logging(args.verbose)
        status: int = args.run(args)
        return status
    except _Exit as exc:
        return exc.status
    except _UsageError as exc:
        sys.stderr.write(exc.usage)
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    except MocapLabelError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        return 130
    except BrokenPipeError:  # e.g. `mocaplabel eval --json - | head`
        return 0
