"""``mocaplabel label`` and ``mocaplabel train``: label a recording file, train subject models."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mocaplabel.argtypes import frame_range as _frame_range
from mocaplabel.argtypes import nonneg_float as _nonneg_float
from mocaplabel.argtypes import positive_int as _positive_int
from mocaplabel.errors import ConfigError, MocapLabelError

from ._common import emit


def configure_label(p: argparse.ArgumentParser) -> None:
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
    emit(format_label_summary(summary))
    return 0


def _label_with_models(args: argparse.Namespace) -> int:
    from mocaplabel.jobs import (
        format_consistency,
        format_label_summary,
        label_file_models,
        nothing_labeled,
    )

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
    emit(format_label_summary(summary))
    emit(format_consistency(report))
    if report.labeled_points == 0:
        Path(args.output).unlink(missing_ok=True)  # a file of no label is no output
        why = nothing_labeled(args.input, args.model, report)
        sys.stderr.write(f"mocaplabel: error: {why}; {args.output} not written\n")
        return 1
    return 0


def _size(text: str) -> int:
    value = _positive_int(text)
    if not 2 <= value <= 8:
        raise argparse.ArgumentTypeError(f"expected a body size from 2 to 8, got {text!r}")
    return value


def configure_train(p: argparse.ArgumentParser) -> None:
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
        help="training frames, a range like a Python slice (default: the whole recording, "
        "for --show, --plot and -o alike: a short window of a person standing still makes "
        "rigid bodies of markers that are not, such as both knees)",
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
        help="most markers in one rigid body, 2 to 8 (default: 6; below 3 the smallest body "
        "size follows it)",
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
            emit(format_model(model, path))
        if not (args.show or args.plot):
            return 0
    elif args.name is not None:
        raise ConfigError("--name names the model written by -o/--output")
    frames = args.frames if args.frames is not None else (0, None)  # the models' window
    summary = train_structure(args.recording, subject=args.subject, frames=frames, params=params)
    if args.show or not args.plot:
        emit(format_train_summary(summary))
    if args.plot:
        out = plot_deviation_matrix(summary, args.subject, args.plot)
        emit(f"plot: {out}")
    return 0
