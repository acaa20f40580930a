"""Value types for the command line's options (argparse ``type=``): each parses one option's
text or raises :class:`argparse.ArgumentTypeError` saying what was expected."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def fraction(text: str) -> float:
    value = nonneg_float(text)
    if value >= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {text!r}")
    return value


def frame_range(text: str) -> tuple[int | None, int | None]:
    start, sep, stop = text.partition(":")
    try:
        a = int(start) if start.strip() else None
        b = int(stop) if stop.strip() else None
    except ValueError:
        a = b = -1
    if not sep or (a is not None and a < 0) or (b is not None and b < 1):
        raise argparse.ArgumentTypeError(f"expected a frame range A:B such as 0:50, got {text!r}")
    if a is not None and b is not None and b <= a:
        raise argparse.ArgumentTypeError(f"the frame range {text!r} is empty (B must exceed A)")
    return a, b


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value
