"""``mocaplabel eval``: labelers against ground truth on a preset scene, or the accuracy suite."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mocaplabel.argtypes import fraction as _fraction
from mocaplabel.argtypes import nonneg_float as _nonneg_float
from mocaplabel.argtypes import positive_int as _positive_int
from mocaplabel.errors import ConfigError

from ._common import (
    DATA_ENV,
    DEFAULT_DATA,
    data_dir,
    emit,
    load_presets,
    name_list,
    pick_labelers,
    rate_list,
    write_json,
)

if TYPE_CHECKING:
    from mocaplabel.eval.run import EvalReport
    from mocaplabel.sim.scene import Scene

#: Scenes known when this was written (the authority is ``mocaplabel.sim.presets.scene_names``).
KNOWN_SCENES = ("synthetic", "cmu-hdm05", "vicon53", "clouthier62")
FIG6 = "fig6-accuracy-vs-rate.png"
FIG8 = "fig8-recovery-vs-gap.png"

logger = logging.getLogger("mocaplabel.cli")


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


def _write_outputs(report: EvalReport, args: argparse.Namespace) -> None:
    from mocaplabel.eval.plots import plot_accuracy_vs_rate, plot_recovery_vs_gap
    from mocaplabel.eval.report import to_json

    json_to_stdout = args.json == "-"
    if args.plots:  # without --plots no file is written
        plots = Path(args.plots)
        fig6 = plot_accuracy_vs_rate(report, plots / FIG6)
        fig8 = plot_recovery_vs_gap(report, plots / FIG8)
        emit(f"plots: {fig6}, {fig8}", to_stderr=json_to_stdout)
    if args.json:
        write_json(to_json(report), args.json, indent=2)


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
    "plots": None,
}
#: Options of --suite alone.
_SUITE_OPTIONS = ("split", "quick", "without", "ablate", "jobs", "compositions")


def configure_eval(p: argparse.ArgumentParser) -> None:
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
        type=rate_list,
        metavar="HZ,...",
        help="frame rates to evaluate, each dividing the source rate (default: 120,60,30)",
    )
    p.add_argument(
        "--labelers",
        type=name_list,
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
    p.add_argument(
        "--plots",
        metavar="DIR",
        help="write the Fig. 6 and Fig. 8 PNGs to this folder (default: no file)",
    )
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

    presets = load_presets()
    names = tuple(presets.scene_names())
    if args.scene not in names:
        raise ConfigError(f"unknown scene {args.scene!r}; choose from: {', '.join(names)}")
    labelers = pick_labelers(args.labelers)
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
    data = data_dir(args.data)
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
    emit(format_table(report), to_stderr=args.json == "-")
    _write_outputs(report, args)
    return 0


def _eval_suite(args: argparse.Namespace) -> int:
    from mocaplabel.core.registry import ONLINE
    from mocaplabel.eval.suite import format_suite, run_suite
    from mocaplabel.eval.suite.report import to_json

    names = list(pick_labelers(args.labelers or [ONLINE]))
    result = run_suite(
        data_dir(args.data),
        half=args.split or "all",
        labelers=names,
        without=args.without or (),
        ablate=args.ablate,
        quick=args.quick,
        compositions=args.compositions,
        jobs=args.jobs,
        progress=not args.no_progress,
    )
    emit(format_suite(result), to_stderr=args.json == "-")
    if args.json:
        write_json(to_json(result.rows, meta=result.meta, ablation=result.ablation), args.json)
    return 0
