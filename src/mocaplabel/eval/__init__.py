"""Evaluation: metrics against ground truth, evaluation runs, reports and plots
(docs/design.md §5)."""

from mocaplabel.eval.metrics import Metrics, score
from mocaplabel.eval.run import EvalReport, LabelerRun, evaluate, evaluate_rates

__all__ = ["EvalReport", "LabelerRun", "Metrics", "evaluate", "evaluate_rates", "score"]
