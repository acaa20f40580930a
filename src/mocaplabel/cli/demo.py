"""``mocaplabel demo``: the live demo (server, streamed scene, status, summary) or --offline."""

from __future__ import annotations

import argparse
import os

from mocaplabel.argtypes import positive_int as _positive_int
from mocaplabel.core.registry import DEMO, demo_labeler_name, labeler_names
from mocaplabel.errors import ConfigError

from ._common import emit, load_presets, pick_labelers

#: Default length of the demo scene (frames at 120 Hz): 10 s of capture, labeled in seconds.
DEMO_FRAMES = 1200
#: Where the live demo sends OSC unless told otherwise.
DEFAULT_OSC = "127.0.0.1:9000"
#: Options of the live demo alone, and of --offline alone (dests; unset: None or False).
_LIVE_ONLY = ("duration", "osc", "no_osc", "token", "quiet")
_OFFLINE_ONLY = ("frames", "no_progress")


def configure_demo(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Start a server here, stream a synthetic scene of interacting people to it in real "
        "time, subscribe, and show fps, accuracy, latency, skipped and dropped frames; "
        "Ctrl-C (or --duration) stops it with a summary. --offline runs the labelers in-process "
        "instead and prints the accuracy table (the labeler beside closest point)."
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
    p.add_argument("--osc", metavar="HOST:PORT",
                   help=f"OSC target (default: {DEFAULT_OSC})")  # fmt: skip
    p.add_argument("--no-osc", action="store_true", help="no OSC output")
    p.add_argument("--osc-preset", default="unity", choices=("unity", "unreal", "raw"),
                   help="OSC axes and units (default: unity)")  # fmt: skip
    p.add_argument("--token", metavar="TOKEN",
                   help="the demo server's token, which its clients must present ('generate': "
                   "make one and show it; default: $MOCAPLABEL_TOKEN, else none)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--labeler", choices=labeler_names(),
                   help=f"the session's labeler (default: {DEMO})")  # fmt: skip
    p.add_argument("--offline", action="store_true",
                   help="no server: label in-process and print the accuracy table")  # fmt: skip
    p.add_argument("--frames", type=_positive_int, metavar="N",
                   help=f"--offline: scene length at 120 Hz (default: {DEMO_FRAMES})")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="--offline: no progress bars")


def _flags(args: argparse.Namespace, names: tuple[str, ...]) -> list[str]:
    """The options among ``names`` (dests) given a value other than their unset default."""
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n) not in (None, False)]


def cmd_demo(args: argparse.Namespace) -> int:
    """The live demo (server, streamed synthetic scene, status line, summary), or --offline."""
    if args.no_osc and args.osc is not None:
        raise ConfigError("--osc names an OSC target and --no-osc turns OSC off: give one")
    if args.offline:
        live = _flags(args, _LIVE_ONLY)
        if live:
            raise ConfigError(f"{', '.join(live)} apply to the live demo, not to --offline")
        return _demo_offline(args)
    offline = _flags(args, _OFFLINE_ONLY)
    if offline:
        raise ConfigError(f"{', '.join(offline)} go(es) with --offline")
    from mocaplabel.client.cli import run_until_interrupted, status_printer
    from mocaplabel.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        subjects=args.subjects,
        rate=args.rate,
        duration=args.duration,
        seed=args.seed,
        ws_port=args.ws_port,
        udp_port=args.udp_port,
        osc=None if args.no_osc else (args.osc or DEFAULT_OSC),
        osc_preset=args.osc_preset,
        token=args.token if args.token is not None else os.environ.get("MOCAPLABEL_TOKEN", ""),
        labeler=args.labeler or demo_labeler_name(),
    )
    with status_printer(not args.quiet) as show:
        summary = run_until_interrupted(
            lambda stop: run_demo(cfg, stop=stop, emit=emit, status=show)
        )
    emit(summary.format())
    return 0


def _demo_offline(args: argparse.Namespace) -> int:
    """Label a synthetic multi-person scene with the demo's labeler beside the baseline."""
    from mocaplabel.core.registry import BASELINE
    from mocaplabel.eval.report import format_table
    from mocaplabel.eval.run import evaluate

    presets = load_presets()
    best = args.labeler or demo_labeler_name()
    frames = args.frames or DEMO_FRAMES
    emit(
        f"mocaplabel demo: {args.subjects} people, {frames} frames at 120 Hz; "
        f"labeling with {best!r}" + (f" beside {BASELINE!r}" if best != BASELINE else "")
    )
    scene = presets.synthetic_scene(args.subjects, n_frames=frames, seed=args.seed)
    report = evaluate(
        scene,
        pick_labelers([BASELINE, best]),
        progress=not args.no_progress,
        scene_name="synthetic",
    )
    emit(format_table(report))
    return 0
