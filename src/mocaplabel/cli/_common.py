"""Pieces the ``mocaplabel`` subcommands share: where the recordings are, the scene presets and
labelers, printing, JSON output and a few option types."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mocaplabel.errors import ConfigError

#: Environment variable naming the folder of real recordings.
DATA_ENV = "MOCAPLABEL_DATA"
#: Default folder of real recordings, relative to the current directory.
DEFAULT_DATA = Path("..") / "shared" / "data" / "mocap"

logger = logging.getLogger("mocaplabel.cli")


def rate_list(text: str) -> list[float]:
    out = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            value = float("nan")
        if not value > 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(
                f"expected comma-separated positive frame rates such as 120,60,30, got {text!r}"
            )
        out.append(value)
    return out


def name_list(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated names")
    return names


def data_dir(flag: str | None) -> Path:
    """The recordings folder: --data over $MOCAPLABEL_DATA over ../shared/data/mocap."""
    if flag:
        return Path(flag)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else Path.cwd() / DEFAULT_DATA


def load_presets() -> Any:
    try:
        presets = importlib.import_module("mocaplabel.sim.presets")
    except ImportError as exc:
        raise ConfigError(
            f"scene presets are not available (mocaplabel.sim.presets cannot be imported: {exc})"
        ) from exc
    return presets


def pick_labelers(names: Sequence[str] | None) -> dict[str, Callable[[], Any]]:
    from mocaplabel.core.registry import LABELERS

    if names is None:
        return dict(LABELERS)
    unknown = [n for n in names if n not in LABELERS]
    if unknown:
        raise ConfigError(f"unknown labeler {unknown[0]!r}; choose from: {', '.join(LABELERS)}")
    return {n: LABELERS[n] for n in dict.fromkeys(names)}


def emit(text: str, *, to_stderr: bool = False) -> None:
    print(text, file=sys.stderr if to_stderr else sys.stdout, flush=True)


def write_json(data: Any, target: str, indent: int | None = None) -> None:
    """``data`` as JSON to the file ``target`` (``-``: standard output)."""
    text = json.dumps(data, indent=indent)
    if target == "-":
        emit(text)
        return
    try:
        Path(target).write_text(text + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write {target}: {exc.strerror or exc}") from exc
    emit(f"json: {target}")
