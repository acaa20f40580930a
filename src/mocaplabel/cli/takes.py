"""``mocaplabel strip`` (the inputs of ``label`` from a labeled take) and ``mocaplabel score`` (a
labeling against the take's own labels)."""

from __future__ import annotations

import argparse

from ._common import emit


def configure_strip(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Make the inputs 'mocaplabel label' takes from a labeled take: the unlabeled take (every "
        "channel unnamed, positions and residuals as they were; taken whole, a C3D keeps the "
        "rest of the take too) and, with --first-frame, its labeled first frame."
    )
    p.add_argument("labeled", metavar="LABELED.c3d|.trc", help="a labeled take")
    p.add_argument("-o", "--output", required=True, metavar="UNLABELED.c3d|.trc",
                   help="the unlabeled take (C3D or TRC by its suffix)")  # fmt: skip
    p.add_argument("--first-frame", metavar="FIRST.c3d|.trc",
                   help="also write the labeled first frame (for label --first-frame)")  # fmt: skip
    p.add_argument("--from", dest="start", type=int, metavar="FRAME",
                   help="begin at this frame number of the take (as 'mocaplabel inspect' "
                   "numbers them; default: its first)")  # fmt: skip


def cmd_strip(args: argparse.Namespace) -> int:
    from mocaplabel.io.strip import format_strip, strip_file

    summary = strip_file(
        args.labeled, args.output, first_frame_path=args.first_frame, start=args.start
    )
    c3d_take = str(args.labeled).lower().endswith(".c3d") and str(args.output).lower().endswith(
        ".c3d"
    )
    emit(format_strip(summary, started=args.start is not None and c3d_take))
    return 0


def configure_score(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Score a labeled output (from label, record, recover) against the take's own labels: "
        "frames lined up by number, points by position; accuracy, wrong and missing labels, "
        "ghosts labeled, markers never labeled, per subject (labels compared as "
        "Subject:Marker, or by marker name when each file has one subject of another name)."
    )
    p.add_argument("output", metavar="OUTPUT.c3d|.trc", help="the labeling to score")
    p.add_argument("labeled", metavar="LABELED.c3d|.trc", help="the take with its own labels")


def cmd_score(args: argparse.Namespace) -> int:
    from mocaplabel.eval.filescore import format_score, score_files

    emit(format_score(score_files(args.output, args.labeled)))
    return 0
