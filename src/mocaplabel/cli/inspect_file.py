"""``mocaplabel inspect FILE``: per label of a C3D or TRC file, its measured, recovered and
missing samples and the frames it spans (:mod:`mocaplabel.io.contents`).

Not to be confused with ``python -m mocaplabel.eval.suite.inspect``, which builds one case of the
accuracy suite: this command looks at any recording file, labeled or not.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from ._common import emit

if TYPE_CHECKING:
    from mocaplabel.io.contents import FileContents

#: How the residual convention is stated under the table.
CONVENTION = (
    "residuals (C3D standard): > 0 measured, 0 recovered (interpolated), < 0 missing; "
    "a TRC has no residuals (present = measured)"
)


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Print, per label (channel) of a C3D or TRC file, how many samples are measured, "
        "recovered and missing, and its first and last frame with a position; then the totals. "
        "Residuals are read by the C3D standard (residual in the low byte of the fourth point "
        "word), which ezc3d 1.7 reads swapped (README, 'Output files')."
    )
    p.add_argument("file", metavar="FILE.c3d|FILE.trc", help="the recording to look at")


def run(args: argparse.Namespace) -> int:
    from mocaplabel.io.contents import file_contents

    emit(format_contents(file_contents(args.file)))
    return 0


def format_contents(c: FileContents) -> str:
    """The table ``mocaplabel inspect`` prints."""
    from mocaplabel.io import is_unlabeled

    labeled = sum(1 for x in c.labels if not is_unlabeled(x.label))
    head = (
        f"{c.path}: {c.kind}, {c.frames} frames ({c.first_frame}-{c.last_frame}) at "
        f"{c.rate:g} Hz, {len(c.labels)} point channels ({labeled} labeled)"
    )
    if c.kind == "C3D":
        head += f", {c.analog_channels} analog channels\ngroups: {' '.join(c.groups)}"
    width = max([5, *(len(x.label) for x in c.labels)])
    rows = [head, f"{'label':<{width}}  measured  recovered  missing  frames"]
    for x in c.labels:
        span = f"{x.first}-{x.last}" if x.first >= 0 else "(none)"
        rows.append(
            f"{x.label:<{width}}  {x.measured:8d}  {x.recovered:9d}  {x.missing:7d}  {span}"
        )
    total = [sum(getattr(x, k) for x in c.labels) for k in ("measured", "recovered", "missing")]
    rows.append(f"{'total':<{width}}  {total[0]:8d}  {total[1]:9d}  {total[2]:7d}")
    rows.append(CONVENTION)
    return "\n".join(rows)
