"""The paper's evaluation figures as PNG files (matplotlib's Agg canvas: no screen needed).

- :func:`plot_accuracy_vs_rate`: Fig. 6, labeling accuracy against frame rate per labeler.
- :func:`plot_recovery_vs_gap`: Fig. 8, recovery error relative to the rigid body's largest
  marker-pair distance against occlusion gap length, per labeler: median and interquartile band.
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


def _figure() -> tuple[Figure, Axes]:
    # A bare Figure on an Agg canvas: no pyplot state, no global backend switch, thread-safe.
    fig = Figure(figsize=(6.4, 4.2))
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=120)
    except OSError as exc:
        raise InputError(f"cannot write plot {out}: {exc.strerror or exc}") from exc
    logger.info("wrote %s", out)
    return out


def plot_accuracy_vs_rate(report: EvalReport, path: str | Path) -> Path:
    """Fig. 6: labeling accuracy (%) against frame rate (Hz), one line per labeler."""
    fig, ax = _figure()
    rates = sorted(report.rates)
    for i, name in enumerate(report.labelers):
        runs = sorted((r for r in report.runs if r.labeler == name), key=lambda r: r.rate)
        x = [r.rate for r in runs]
        y = [100 * r.metrics.accuracy for r in runs]
        ax.plot(x, y, marker=_MARKERS[i % len(_MARKERS)], linewidth=1.8, label=name)
        for xi, yi in zip(x, y, strict=True):
            ax.annotate(
                f"{yi:.1f}",
                (xi, yi),
                textcoords="offset points",
                xytext=(0, 6),
                ha="center",
                fontsize=8,
            )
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
    ax.set_ylim(max(0.0, min(lo - 5.0, 90.0)), 101.5)
    ax.grid(True, alpha=0.3)
    if report.labelers:
        ax.legend(loc="lower right")
    scene = report.scene
    ax.set_title(
        f"Labeling accuracy vs frame rate ({len(scene.get('subjects', []))} subjects)"
        if scene
        else "Labeling accuracy vs frame rate"
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_recovery_vs_gap(report: EvalReport, path: str | Path) -> Path:
    """Fig. 8: relative recovery error against gap length (frames), median and IQR band.

    One curve per labeler and frame rate that recovered hidden markers; labelers that recover
    nothing (the closest-point baseline) are listed in a note instead.
    """
    fig, ax = _figure()
    without = []
    drawn = 0
    for run in report.runs:
        table = run.metrics.recovery_vs_gap()
        label = f"{run.labeler} @ {run.rate:g} Hz" if len(report.rates) > 1 else run.labeler
        if table["n"].size == 0:
            without.append(run.labeler)
            continue
        x = (table["gap_lo"] + table["gap_hi"]) / 2
        (line,) = ax.plot(
            x, table["median"], marker=_MARKERS[drawn % len(_MARKERS)], markersize=4, label=label
        )
        ax.fill_between(x, table["q25"], table["q75"], color=line.get_color(), alpha=0.2)
        drawn += 1
    ax.set_xlabel("occlusion gap length (frames)")
    ax.set_ylabel("recovery error / largest pair distance in rigid body")
    ax.set_title("Missing-marker recovery error vs gap length (median, IQR)")
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper left", fontsize=8)
    else:
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    if without:
        ax.text(
            0.98,
            0.02 if drawn else 0.5,
            "no recovered markers: " + ", ".join(dict.fromkeys(without)),
            transform=ax.transAxes,
            ha="right",
            va="bottom" if drawn else "center",
            fontsize=8,
            color="0.35",
            wrap=True,
        )
    fig.tight_layout()
    return _save(fig, path)
