"""The paper's evaluation figures as PNG files (matplotlib's Agg canvas: no screen needed).

- :func:`plot_accuracy_vs_rate`: Fig. 6, labeling accuracy against frame rate per labeler.
- :func:`plot_recovery_vs_gap`: Fig. 8, recovery error against occlusion gap length, per
  labeler, median and interquartile band: relative to the rigid body's largest marker-pair
  distance (the paper's measure) and, beside it, in millimetres.

Each is drawn by a ``figure_*`` function that returns the figure (what the tests look at) and
saved by the ``plot_*`` one. Lines differ in colour, marker and dash, so they stay apart in
grey print; value labels sit above or below their point by labeler, on a white box.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mocaplabel.errors import InputError
from mocaplabel.eval.run import EvalReport

logger = logging.getLogger("mocaplabel.eval")

_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_DASHES = ("-", "--", ":", "-.")
_LABEL_OFFSETS = (6, -7, 17, -18)  # points


def _figure(panels: int = 1) -> tuple[Figure, list[Axes]]:
    # A bare Figure on an Agg canvas: no pyplot state, no global backend switch, thread-safe.
    fig = Figure(figsize=(6.4 * (1 + 0.75 * (panels - 1)), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, panels, k + 1) for k in range(panels)]


def _style(i: int) -> dict[str, object]:
    """Colour, marker and dash of the ``i``-th line: three cues, the same in every panel."""
    return {
        "color": f"C{i % 10}",
        "marker": _MARKERS[i % len(_MARKERS)],
        "linestyle": _DASHES[i % len(_DASHES)],
    }


def _legend_below(fig: Figure, ax: Axes) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=min(3, len(handles)),
                   fontsize=8, frameon=False)  # fmt: skip


def _save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=120)
    except OSError as exc:
        raise InputError(f"cannot write plot {out}: {exc.strerror or exc}") from exc
    logger.info("wrote %s", out)
    return out


def _scene(report: EvalReport) -> str:
    """The scene in a title: ``: NAME (N subjects)``, or what of it is known."""
    name = str(report.scene.get("name") or "")
    n = len(report.scene.get("subjects", []))
    people = f"{n} subjects" if n else ""
    if name and people:
        return f": {name} ({people})"
    return f": {name}" if name else (f" ({people})" if people else "")


def figure_accuracy_vs_rate(report: EvalReport) -> Figure:
    """Fig. 6: labeling accuracy (%) against frame rate (Hz), one line per labeler."""
    fig, (ax,) = _figure()
    rates = sorted(report.rates)
    for i, name in enumerate(report.labelers):
        runs = sorted((r for r in report.runs if r.labeler == name), key=lambda r: r.rate)
        x = [r.rate for r in runs]
        y = [100 * r.metrics.accuracy for r in runs]
        (line,) = ax.plot(x, y, linewidth=1.8, label=name, **_style(i))  # type: ignore[arg-type]
        # labelers' values at their own height: above, below, further above, further below
        dy = _LABEL_OFFSETS[i % len(_LABEL_OFFSETS)]
        for xi, yi in zip(x, y, strict=True):
            ax.annotate(f"{yi:.1f}", (xi, yi), textcoords="offset points", xytext=(0, dy),
                        ha="center", va="bottom" if dy > 0 else "top", fontsize=8,
                        color=line.get_color(),
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                              "alpha": 0.85})  # fmt: skip
    if rates:
        ax.set_xticks(rates)
        ax.set_xticklabels([f"{r:g}" for r in rates])
        pad = max(5.0, 0.08 * (max(rates) - min(rates)))
        ax.set_xlim(min(rates) - pad, max(rates) + pad)
    ax.set_xlabel("frame rate (Hz)")
    ax.set_ylabel("labeling accuracy (%)")
    lo = min(
        (100 * r.metrics.accuracy for r in report.runs if np.isfinite(r.metrics.accuracy)),
        default=0.0,
    )
    ax.set_ylim(max(0.0, min(lo - 5.0, 90.0)), 104.0)
    ax.grid(True, alpha=0.3)
    ax.set_title("Labeling accuracy vs frame rate" + _scene(report))
    _legend_below(fig, ax)
    return fig


def plot_accuracy_vs_rate(report: EvalReport, path: str | Path) -> Path:
    """Fig. 6 (:func:`figure_accuracy_vs_rate`) written to ``path`` as PNG."""
    return _save(figure_accuracy_vs_rate(report), path)


#: Bins of gap length with fewer recovered samples than this are not drawn (too noisy).
MIN_BIN_SAMPLES = 5


def figure_recovery_vs_gap(report: EvalReport, *, rate: float | None = None) -> Figure:
    """Fig. 8: recovery error against gap length (frames), median and IQR band, relative to
    the body's largest pair distance (left) and in millimetres (right).

    One curve per labeler, from its run at ``rate`` (default: the report's highest rate, as the
    paper measured recovery at the capture rate); gap lengths are binned (at most 12 bins) and
    bins with fewer than :data:`MIN_BIN_SAMPLES` samples are left out. Labelers that recover
    nothing (the closest-point baseline) are named in the legend.
    """
    fig, (rel, mm) = _figure(panels=2)
    chosen = max(report.rates, default=0.0) if rate is None else rate
    drawn = 0
    for run in (r for r in report.runs if r.rate == chosen):
        table = run.metrics.recovery_vs_gap(max_bins=12)
        keep = table["n"] >= MIN_BIN_SAMPLES
        if not keep.any():
            rel.plot([], [], " ", color="none", label=f"{run.labeler}: no recovered markers")
            continue
        x = ((table["gap_lo"] + table["gap_hi"]) / 2)[keep]
        for ax, suffix in ((rel, ""), (mm, "_mm")):
            (line,) = ax.plot(x, table["median" + suffix][keep], markersize=4,
                              label=f"{run.labeler} (median, IQR)",
                              **_style(drawn))  # type: ignore[arg-type]  # fmt: skip
            ax.fill_between(x, table["q25" + suffix][keep], table["q75" + suffix][keep],
                            color=line.get_color(), alpha=0.2, linewidth=0)  # fmt: skip
        drawn += 1
    for ax in (rel, mm):
        ax.set_xlabel(f"occlusion gap length (frames at {chosen:g} Hz)")
        ax.grid(True, alpha=0.3)
        if drawn:
            ax.set_ylim(bottom=0)
            ax.set_xlim(left=0)
        else:
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
    rel.set_ylabel("recovery error / largest pair distance in body")
    mm.set_ylabel("recovery error (mm)")
    fig.suptitle("Missing-marker recovery error vs gap length" + _scene(report))
    if not drawn:
        rel.text(0.5, 0.5, "no labeler recovered hidden markers", transform=rel.transAxes,
                 ha="center", va="center", fontsize=10, color="0.35")  # fmt: skip
    _legend_below(fig, rel)
    return fig


def plot_recovery_vs_gap(
    report: EvalReport, path: str | Path, *, rate: float | None = None
) -> Path:
    """Fig. 8 (:func:`figure_recovery_vs_gap`) written to ``path`` as PNG."""
    return _save(figure_recovery_vs_gap(report, rate=rate), path)
