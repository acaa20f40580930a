"""The suite's tables: per scene, in summary (mean and worst scene), the audit, the ablation.

Every summary groups runs by half, kind (recordings as captured, compositions), start mode,
labeler (and the steps it ran without) and, for compositions, frame rate (plus a row over all
rates). Accuracy is averaged over scenes (each scene counts once), the worst scene is named;
ghosts labeled are pooled (labeled ghosts / all ghosts of the group's scenes). Times are the
median of the scenes' medians, the largest p99 and the largest single frame, each beside the
closest-point baseline's measured in the same tasks.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from mocaplabel.core.registry import BASELINE
from mocaplabel.eval.suite.cases import COMPOSITION, RECORDING
from mocaplabel.eval.suite.runner import FIRST_FRAME, MODES, Row

#: An ablated step whose absence moves the mean accuracy by less than this (points) and the
#: ghosts labeled by less than :data:`NEUTRAL_GHOST_POINTS` changes nothing measurable.
NEUTRAL_POINTS = 0.02
NEUTRAL_GHOST_POINTS = 0.05
ALL_RATES = "all"


@dataclass(frozen=True)
class Summary:
    """One group of runs, summarized."""

    half: str
    kind: str
    mode: str
    labeler: str
    without: tuple[str, ...]
    rate: str
    scenes: int
    accuracy_mean: float
    accuracy_worst: float
    worst_scene: str
    ghost_rate: float
    never_labeled: int
    first_tenth: float
    last_tenth: float
    recovery_median_mm: float
    recovery_short_median_mm: float
    recovery_short_median_rel: float
    recovered_visible_far: int
    errors: int
    errors_flagged: int
    time_median_ms: float
    time_p99_ms: float
    time_max_ms: float
    baseline_median_ms: float
    baseline_p99_ms: float
    baseline_max_ms: float


def _nanmedian(values: Iterable[float]) -> float:
    x = np.array([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(np.median(x)) if x.size else float("nan")


def _nanmax(values: Iterable[float]) -> float:
    x = np.array([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(x.max()) if x.size else float("nan")


def _summary(key: tuple[str, str, str, str, tuple[str, ...], str], rows: Sequence[Row]) -> Summary:
    half, kind, mode, labeler, without, rate = key
    acc = [r.scores.accuracy for r in rows]
    worst = int(np.nanargmin(acc)) if any(math.isfinite(a) for a in acc) else 0
    ghosts = sum(r.scores.ghosts for r in rows)
    base = [r.baseline_time_ms for r in rows if r.baseline_time_ms is not None]
    return Summary(
        half=half,
        kind=kind,
        mode=mode,
        labeler=labeler,
        without=without,
        rate=rate,
        scenes=len(rows),
        accuracy_mean=float(np.nanmean(acc)) if rows else float("nan"),
        accuracy_worst=acc[worst] if rows else float("nan"),
        worst_scene=rows[worst].case if rows else "",
        ghost_rate=sum(r.scores.ghosts_labeled for r in rows) / ghosts if ghosts else float("nan"),
        never_labeled=sum(len(r.scores.never_labeled) for r in rows),
        first_tenth=float(np.nanmean([r.scores.first_tenth for r in rows])),
        last_tenth=float(np.nanmean([r.scores.last_tenth for r in rows])),
        recovery_median_mm=_nanmedian(r.scores.recovery_median_mm for r in rows),
        recovery_short_median_mm=_nanmedian(r.scores.recovery_short_median_mm for r in rows),
        recovery_short_median_rel=_nanmedian(r.scores.recovery_short_median_rel for r in rows),
        recovered_visible_far=sum(r.scores.recovered_visible_far for r in rows),
        errors=sum(r.scores.n_errors for r in rows),
        errors_flagged=sum(r.scores.errors_flagged for r in rows),
        time_median_ms=_nanmedian(r.scores.time_median_ms for r in rows),
        time_p99_ms=_nanmax(r.scores.time_p99_ms for r in rows),
        time_max_ms=_nanmax(r.scores.time_max_ms for r in rows),
        baseline_median_ms=_nanmedian(b[0] for b in base),
        baseline_p99_ms=_nanmax(b[1] for b in base),
        baseline_max_ms=_nanmax(b[2] for b in base),
    )


def unique_rows(rows: Iterable[Row]) -> list[Row]:
    """``rows`` with the baseline's repeated runs (one per task of a case) kept once."""
    seen: set[tuple[str, str, str]] = set()
    out = []
    for r in rows:
        key = (r.case, r.labeler, r.mode) if r.labeler == BASELINE else None
        if key is not None:
            if key in seen:
                continue
            seen.add(key)
        out.append(r)
    return out


def summarize(rows: Iterable[Row]) -> list[Summary]:
    """The summaries of ``rows``: per group, compositions also per rate."""
    groups: dict[tuple[str, str, str, str, tuple[str, ...], str], list[Row]] = {}
    for r in unique_rows(rows):
        base = (r.half, r.kind, r.mode, r.labeler, r.without)
        groups.setdefault((*base, ALL_RATES), []).append(r)
        if r.kind == COMPOSITION:
            groups.setdefault((*base, f"{r.rate:g}"), []).append(r)

    def order(key: tuple[str, str, str, str, tuple[str, ...], str]) -> tuple[Any, ...]:
        half, kind, mode, labeler, without, rate = key
        return (
            half != "test",
            kind != RECORDING,
            labeler == BASELINE,
            labeler,
            without,
            MODES.index(mode),
            rate == ALL_RATES,
            float(rate) if rate != ALL_RATES else 0.0,
        )

    return [_summary(k, groups[k]) for k in sorted(groups, key=order)]


# --- text ------------------------------------------------------------------------------------
def _pct(x: float, digits: int = 2) -> str:
    return f"{100 * x:.{digits}f}" if math.isfinite(x) else "-"


def _num(x: float, digits: int = 2) -> str:
    if math.isinf(x):
        return "never"
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def _table(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    widths = [
        max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(header)
    ]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(r) for r in body)])


def _name(labeler: str, without: Sequence[str]) -> str:
    return labeler + (f" -{'-'.join(without)}" if without else "")


def format_summary(summaries: Sequence[Summary]) -> str:
    header = [
        "half", "kind", "start", "labeler", "Hz", "n", "acc %", "worst %", "ghosts %",
        "never", "1st 10th", "last 10th", "rec mm", "rec<=20 mm", ">50mm", "ms med",
        "ms p99", "ms max", "base med", "base p99",
    ]  # fmt: skip
    body = [
        [
            s.half, s.kind, s.mode, _name(s.labeler, s.without), s.rate, str(s.scenes),
            _pct(s.accuracy_mean), _pct(s.accuracy_worst), _pct(s.ghost_rate),
            str(s.never_labeled), _pct(s.first_tenth), _pct(s.last_tenth),
            _num(s.recovery_median_mm, 1), _num(s.recovery_short_median_mm, 1),
            str(s.recovered_visible_far), _num(s.time_median_ms), _num(s.time_p99_ms),
            _num(s.time_max_ms, 1), _num(s.baseline_median_ms), _num(s.baseline_p99_ms),
        ]
        for s in summaries
    ]  # fmt: skip
    return _table(header, body)


def format_scenes(rows: Iterable[Row]) -> str:
    header = [
        "scene", "half", "Hz", "start", "labeler", "acc %", "ghosts", "never",
        "acquire med/max", "late max", "1st/last 10th %", "rec mm", ">50mm", "ms med/p99/max",
        "errors (flagged)",
    ]  # fmt: skip
    body = []
    for r in unique_rows(rows):
        s = r.scores
        body.append(
            [
                r.case, r.half, f"{r.rate:g}", r.mode, _name(r.labeler, r.without),
                _pct(s.accuracy, 3), f"{s.ghosts_labeled}/{s.ghosts}",
                str(len(s.never_labeled)), f"{_num(s.acquire_median, 0)}/{_num(s.acquire_max, 0)}",
                _num(s.late_acquire_max, 0) if s.late_markers else "-",
                f"{_pct(s.first_tenth)}/{_pct(s.last_tenth)}", _num(s.recovery_median_mm, 1),
                str(s.recovered_visible_far),
                f"{_num(s.time_median_ms)}/{_num(s.time_p99_ms)}/{_num(s.time_max_ms, 1)}",
                f"{s.n_errors} ({s.errors_flagged})",
            ]
        )  # fmt: skip
    return _table(header, body)


def format_audit(rows: Iterable[Row]) -> str:
    """The truth audit per recording: share of its samples flagged."""
    shares: dict[str, tuple[str, float]] = {}
    for r in rows:
        if r.kind == RECORDING and r.mode == FIRST_FRAME:
            shares.setdefault(r.case, (r.half, r.audit_share))
    body = [[name, half, _pct(share, 3)] for name, (half, share) in shares.items()]
    return _table(["recording", "half", "flagged %"], body)


# --- ablation --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ablation:
    """One step's effect: the same group of runs with every step and without this one."""

    step: str
    kind: str
    mode: str
    scenes: int
    accuracy_with: float
    accuracy_without: float
    worst_with: float
    worst_without: float
    ghosts_with: float
    ghosts_without: float
    time_with_ms: float
    time_without_ms: float

    @property
    def delta_points(self) -> float:
        """What removing the step does to mean accuracy (points; negative: the step helps)."""
        return 100 * (self.accuracy_without - self.accuracy_with)

    @property
    def verdict(self) -> str:
        ghost = 100 * (self.ghosts_without - self.ghosts_with)
        if self.delta_points <= -NEUTRAL_POINTS or ghost >= NEUTRAL_GHOST_POINTS:
            return "helps"
        if self.delta_points >= NEUTRAL_POINTS or ghost <= -NEUTRAL_GHOST_POINTS:
            return "hurts"
        return "no effect"


def ablations(rows: Iterable[Row], labeler: str) -> list[Ablation]:
    """Each step's ablation, from the full runs (no step off) and the one-step-off runs."""
    all_rows = [r for r in unique_rows(rows) if r.labeler == labeler]
    full = [s for s in summarize(r for r in all_rows if not r.without) if s.rate == ALL_RATES]
    steps = sorted({r.without[0] for r in all_rows if len(r.without) == 1})
    out = []
    for step in steps:
        part = summarize(r for r in all_rows if r.without == (step,))
        for s in (x for x in part if x.rate == ALL_RATES):
            ref = next(
                (f for f in full if (f.half, f.kind, f.mode) == (s.half, s.kind, s.mode)), None
            )
            if ref is None or ref.scenes != s.scenes:
                continue
            out.append(
                Ablation(
                    step=step,
                    kind=s.kind,
                    mode=s.mode,
                    scenes=s.scenes,
                    accuracy_with=ref.accuracy_mean,
                    accuracy_without=s.accuracy_mean,
                    worst_with=ref.accuracy_worst,
                    worst_without=s.accuracy_worst,
                    ghosts_with=ref.ghost_rate,
                    ghosts_without=s.ghost_rate,
                    time_with_ms=ref.time_median_ms,
                    time_without_ms=s.time_median_ms,
                )
            )
    return out


def format_ablation(items: Sequence[Ablation]) -> str:
    header = [
        "step off", "kind", "start", "n", "acc % with", "without", "delta pts", "worst with",
        "without", "ghosts % with", "without", "ms with", "without", "verdict",
    ]  # fmt: skip
    body = [
        [
            a.step, a.kind, a.mode, str(a.scenes), _pct(a.accuracy_with, 3),
            _pct(a.accuracy_without, 3), f"{a.delta_points:+.3f}", _pct(a.worst_with),
            _pct(a.worst_without), _pct(a.ghosts_with), _pct(a.ghosts_without),
            _num(a.time_with_ms), _num(a.time_without_ms), a.verdict,
        ]
        for a in items
    ]  # fmt: skip
    return _table(header, body)


# --- JSON ------------------------------------------------------------------------------------
def _clean(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else (None if math.isnan(x) else str(x))
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


def to_json(
    rows: Sequence[Row], *, meta: Mapping[str, Any], ablation: Sequence[Ablation] = ()
) -> dict[str, Any]:
    """The suite's result as JSON-able data: its settings, every run, the summaries."""
    return _clean(
        {
            "meta": dict(meta),
            "summary": [asdict(s) for s in summarize(rows)],
            "runs": [asdict(r) for r in unique_rows(rows)],
            "ablation": [
                dict(asdict(a), delta_points=a.delta_points, verdict=a.verdict) for a in ablation
            ],
        }
    )
