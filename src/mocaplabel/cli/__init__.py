"""The ``mocaplabel`` command.

Each subcommand is a :class:`Command` in :data:`COMMANDS`: a help line, a function adding its
options to its parser, and a function running it (``Namespace -> exit status``). Adding one is
one entry in that table. Heavy modules (``sim``, ``eval``, matplotlib) are imported inside the
commands, so ``mocaplabel --help`` stays fast and works while parts are still being written.

Errors from mocaplabel's exception tree and bad option values print ``mocaplabel: error: ...`` to
stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NoReturn

from mocaplabel import __version__
from mocaplabel.errors import MocapLabelError

from . import demo, files, inspect_file, takes
from . import eval as eval_command
from .eval import FIG6, FIG8

__all__ = ["COMMANDS", "FIG6", "FIG8", "PROG", "Command", "build_parser", "main"]

PROG = "mocaplabel"


# --- argument parsing that reports instead of exiting --------------------------------------
class _UsageError(Exception):
    def __init__(self, usage: str, message: str) -> None:
        super().__init__(message)
        self.usage = usage


class _Exit(Exception):
    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises instead of calling ``sys.exit`` (so ``main`` returns)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(self.format_usage(), message)

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            sys.stderr.write(message)
        raise _Exit(status)


# --- the command table ---------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """A subcommand: one help line, its options, and what it runs (returns the exit status)."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {
    "eval": Command(
        "evaluate labelers against ground truth (accuracy vs frame rate, recovery error)",
        eval_command.configure_eval,
        eval_command.cmd_eval,
    ),
    "demo": Command(
        "live demo: a server labeling 5 synthetic people streamed in real time (--offline)",
        demo.configure_demo,
        demo.cmd_demo,
    ),
    "label": Command(
        "label an unlabeled recording from a labeled first frame (writes a labeled C3D)",
        files.configure_label,
        files.cmd_label,
    ),
    "train": Command(
        "train subject models (rigid bodies; -o writes a model file) from a labeled recording",
        files.configure_train,
        files.cmd_train,
    ),
    "strip": Command(
        "make label's inputs from a labeled take: the unlabeled take and its first frame",
        takes.configure_strip,
        takes.cmd_strip,
    ),
    "score": Command(
        "score a labeling against the take's own labels (accuracy, ghosts, per subject)",
        takes.configure_score,
        takes.cmd_score,
    ),
    "inspect": Command(
        "per label of a C3D or TRC file: measured, recovered and missing samples, frame range",
        inspect_file.configure,
        inspect_file.run,
    ),
    "serve": Command(
        "run the streaming server (UDP/WebSocket ingest, WebSocket and OSC output)",
        lambda p: importlib.import_module("mocaplabel.server.cli").configure(p),
        lambda args: importlib.import_module("mocaplabel.server.cli").run(args),
    ),
    "replay": Command(
        "stream a C3D, TRC or stream file to a server (labels stripped); --check scores it",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_replay(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_replay_command(args),
    ),
    "ingest": Command(
        "forward a capture system's live frames (qtm://, natnet://) into an open session",
        lambda p: importlib.import_module("mocaplabel.cli.ingest").configure(p),
        lambda args: importlib.import_module("mocaplabel.cli.ingest").run(args),
    ),
    "record": Command(
        "write a session's labeled frames to a C3D or stream file",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_record(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_record_command(args),
    ),
    "sessions": Command(
        "list the sessions of a running server (--close NAME closes one)",
        lambda p: importlib.import_module("mocaplabel.client.listing").configure_sessions(p),
        lambda args: importlib.import_module("mocaplabel.client.listing").run_sessions_command(
            args
        ),
    ),
    "recover": Command(
        "finish the stream files a killed record or server left (.partial), and their C3D",
        lambda p: importlib.import_module("mocaplabel.client.cli").configure_recover(p),
        lambda args: importlib.import_module("mocaplabel.client.cli").run_recover_command(args),
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Real-time labeling of optical motion-capture markers of interacting people.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name, command in COMMANDS.items():
        p = sub.add_parser(name, help=command.help, description=command.help)
        command.configure(p)
        p.set_defaults(run=command.run)
    return parser


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    root = logging.getLogger("mocaplabel")
    root.handlers[:] = [handler]
    root.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``mocaplabel`` command; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.error(f"choose a command: {', '.join(COMMANDS)}")
        _setup_logging(args.verbose)
        status: int = args.run(args)
        return status
    except _Exit as exc:
        return exc.status
    except _UsageError as exc:
        sys.stderr.write(exc.usage)
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    except MocapLabelError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        return 130
    except BrokenPipeError:  # e.g. `mocaplabel eval --json - | head`
        return 0
