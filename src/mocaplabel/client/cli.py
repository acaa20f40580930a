"""The ``mocaplabel replay`` and ``mocaplabel record`` commands (options and runners)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import TypeVar
from urllib.parse import urlsplit

from mocaplabel.argtypes import fraction, frame_range, nonneg_float, positive_float, positive_int
from mocaplabel.errors import ConfigError

from .labeled_c3d import DEFAULT_MAX_UNLABELED, MAX_UNLABELED_LIMIT
from .session import DEFAULT_UDP_PORT, DEFAULT_WS_URL
from .tokens import ENV_TOKEN

REPLAY_HELP = "stream a C3D, TRC or stream file to a server (labels stripped); --check scores it"
RECORD_HELP = "write a session's labeled frames to a C3D or stream file"
RECOVER_HELP = "finish the stream files a killed record or server left (.partial), and their C3D"
WS_PORT = 7601
T = TypeVar("T")


def targets(to: str, ws: str | None) -> tuple[str, str | None]:
    """``--to`` and ``--ws`` as (WebSocket URL for control, UDP ``host:port`` for frames or
    None). ``--to udp://HOST:PORT`` sends frames over UDP and controls over ``--ws`` (default
    ``ws://HOST:7601``); ``--to ws://HOST:PORT`` does everything over WebSocket."""
    parts = urlsplit(to)
    if parts.scheme in ("ws", "wss"):
        if ws is not None:
            raise ConfigError("--ws applies only with --to udp://HOST:PORT")
        return to, None
    if parts.scheme == "udp":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise ConfigError(f"--to udp://HOST:PORT needs a host and a port, got {to!r}")
        return ws or f"ws://{parts.hostname}:{WS_PORT}", f"{parts.hostname}:{port}"
    raise ConfigError(f"--to must be udp://HOST:PORT or ws://HOST:PORT, got {to!r}")


def add_token_option(p: argparse.ArgumentParser) -> None:
    """``--token``: the server's token (default ``$MOCAPLABEL_TOKEN``)."""
    p.add_argument(
        "--token",
        metavar="TOKEN",
        help=f"the server's token, when it has one (default: ${ENV_TOKEN}; prefer the "
        "variable: other users of this machine can read a command line; docs/security.md)",
    )


def configure_replay(p: argparse.ArgumentParser) -> None:
    p.description = (
        f"{REPLAY_HELP}. Paced at the recording's rate (x --speed), or --fast: lossless, as fast "
        "as the server labels. The session opens from the file's own labeled first frame "
        "(default) or from --model files; a stream file is sent exactly as recorded."
    )
    p.add_argument("file", metavar="FILE", help="a .c3d, .trc or .stream file")
    p.add_argument(
        "--to",
        default=DEFAULT_WS_URL,
        metavar="URL",
        help=f"udp://HOST:PORT or ws://HOST:PORT (default: {DEFAULT_WS_URL}; the server's UDP "
        f"port is {DEFAULT_UDP_PORT})",
    )
    p.add_argument(
        "--ws",
        metavar="URL",
        help=f"with --to udp://HOST:PORT: the WebSocket for opening the session "
        f"(default: ws://HOST:{WS_PORT})",
    )
    add_token_option(p)
    p.add_argument("--session", metavar="NAME", help="session name (default: from FILE)")
    how = p.add_mutually_exclusive_group()
    how.add_argument(
        "--first-frame",
        action="store_true",
        help="open from the file's own labeled first frame (the default)",
    )
    how.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="M.json",
        help="open from subject model files instead (repeatable)",
    )
    p.add_argument("--count", type=positive_int, default=1, metavar="N",
                   help="people per --model (default: 1)")  # fmt: skip
    p.add_argument("--subject", metavar="NAME",
                   help="the subject of a file whose labels have no Subject: prefix (default: "
                   "the one --model's name, else the file name)")  # fmt: skip
    p.add_argument("--source-up", choices=("y", "z"),
                   help="the capture's up axis, from which the server's unity and unreal OSC "
                   "presets turn it upright (default: the file's, from its markers)")  # fmt: skip
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                      help="play X times the recording's rate (default: 1)")  # fmt: skip
    pace.add_argument("--fast", action="store_true",
                      help="lossless mode, as fast as the server labels")  # fmt: skip
    p.add_argument("--lossless", action="store_true",
                   help="lossless session (label every frame) at the recording's pace")  # fmt: skip
    p.add_argument("--loop", action="store_true",
                   help="start again at the end, until Ctrl-C (tracking is reset)")  # fmt: skip
    p.add_argument("--frames", type=frame_range, metavar="A:B",
                   help="replay only frames A..B-1 of a C3D/TRC file")  # fmt: skip
    p.add_argument("--noise", type=nonneg_float, default=0.0, metavar="MM",
                   help="add Gaussian jitter, mm sd per axis (default: 0)")  # fmt: skip
    p.add_argument("--occlude", type=fraction, default=0.0, metavar="FRACTION",
                   help="hide this fraction of marker samples in bursts (default: 0)")  # fmt: skip
    p.add_argument("--ghosts", type=nonneg_float, default=0.0, metavar="RATE",
                   help="mean ghost points added per frame (default: 0)")  # fmt: skip
    p.add_argument("--downsample", type=positive_int, default=1, metavar="K",
                   help="keep every K-th frame (default: 1)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the shuffling and degradations")
    p.add_argument("--train-frames", type=positive_int, default=50, metavar="N",
                   help="the labeler's training window (default: 50)")  # fmt: skip
    p.add_argument("--labeler", default="online", metavar="NAME",
                   help="labeling algorithm on the server (default: online)")  # fmt: skip
    p.add_argument("--check", action="store_true",
                   help="subscribe: live accuracy against the file's labels")  # fmt: skip
    p.add_argument("--keep-open", action="store_true",
                   help="leave the session open at the end")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no live status line")


@contextlib.contextmanager
def status_printer(enabled: bool) -> Iterator[Callable[[str], None]]:
    tty = sys.stderr.isatty()
    shown = False

    def show(line: str) -> None:
        nonlocal shown
        if not enabled:
            return
        if tty:
            sys.stderr.write("\r" + line + "\x1b[K")
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
        shown = True

    try:
        yield show
    finally:
        if tty and shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


def run_until_interrupted(make: Callable[[asyncio.Event], Awaitable[T]]) -> T:
    """Run ``make(stop)`` on a new event loop; SIGINT/SIGTERM set ``stop`` so it can finish
    cleanly (a second Ctrl-C interrupts at once)."""

    async def main() -> T:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, _stopper(loop, stop, sig))
                installed.append(sig)
        try:
            return await make(stop)
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)

    return asyncio.run(main())


def _stopper(loop: asyncio.AbstractEventLoop, stop: asyncio.Event, sig: int) -> Callable[[], None]:
    def handler() -> None:
        if stop.is_set():  # second signal: give up at once
            loop.remove_signal_handler(sig)
            signal.raise_signal(sig)
        stop.set()

    return handler


def run_replay_command(args: argparse.Namespace) -> int:
    from .replay import format_status, load_replay, run_replay
    from .session import AsyncClient

    url, udp = targets(args.to, args.ws)
    plan = load_replay(
        args.file,
        session=args.session,
        mode="lossless" if args.lossless or args.fast else None,
        models=args.model,
        count=args.count,
        noise_mm=args.noise,
        occlusion=args.occlude,
        ghost_rate=args.ghosts,
        downsample=args.downsample,
        seed=args.seed,
        frames=args.frames or (None, None),
        train_frames=args.train_frames,
        labeler=args.labeler,
        subject=args.subject,
        up=args.source_up,
    )
    sys.stdout.write(
        f"replaying {plan.source}: {len(plan.frames)} frames at {plan.rate:g} Hz to session "
        f"{plan.session!r} ({url}{', frames over UDP ' + udp if udp else ''})\n"
    )
    sys.stdout.flush()
    tokens: list[str] = []

    def opened(client: AsyncClient) -> None:
        token = client.session_token()
        if token is not None:
            tokens.append(token)

    with status_printer(not args.quiet) as show:
        report = run_until_interrupted(
            lambda stop: run_replay(
                plan,
                url,
                udp=udp,
                speed=args.speed,
                fast=args.fast,
                loop=args.loop,
                check=args.check,
                close=not args.keep_open,
                stop=stop,
                status=lambda p: show(format_status(p)),
                on_open=opened,
                token=args.token,
            )
        )
    sys.stdout.write(report.format() + "\n")
    if args.keep_open and tokens:
        sys.stdout.write(
            f"session {plan.session!r} stays open; its token (to send it frames, reset or "
            f"close it from another connection): {tokens[0]}\n"
        )
    return 0


def configure_record(p: argparse.ArgumentParser) -> None:
    p.description = (
        f"{RECORD_HELP}: C3D with one channel per marker (residual > 0 measured, 0 recovered, "
        "-1 missing) and at most --max-unlabeled *N channels for unlabeled points, or a stream "
        "file of labeled_frame messages. With --wait it may be started before the session is "
        "opened (it waits, and misses none of its frames). The C3D keeps the timeline: each "
        "frame at its source frame number, frames skipped or lost as gaps, at the session's "
        "rate. Frames are written to a stream file as they come (for "
        "a C3D, FILE.c3d.stream until the C3D is written). Ends after --frames or --duration, "
        "when the session closes, or on Ctrl-C (exit status 0). When the session fails or the "
        "connection is lost the frames received are written all the same and the exit status "
        "is 1; 2 means nothing was written."
    )
    p.add_argument("--session", required=True, metavar="NAME", help="the session to record")
    p.add_argument("--wait", action="store_true",
                   help="arm the recording: a session not open yet is waited for, and recorded "
                   "from its first frame")  # fmt: skip
    p.add_argument("-o", "--output", required=True, metavar="FILE.c3d|FILE.stream",
                   help="output file (by suffix)")  # fmt: skip
    p.add_argument("--server", default=DEFAULT_WS_URL, metavar="URL",
                   help=f"the server's WebSocket (default: {DEFAULT_WS_URL})")  # fmt: skip
    add_token_option(p)
    until = p.add_mutually_exclusive_group()
    until.add_argument("--frames", type=positive_int, metavar="N",
                       help="stop after N labeled frames")  # fmt: skip
    until.add_argument("--duration", type=positive_float, metavar="S",
                       help="stop after S seconds")  # fmt: skip
    p.add_argument(
        "--max-unlabeled",
        type=int,
        default=DEFAULT_MAX_UNLABELED,
        metavar="N",
        help=f"C3D: unlabeled channels, reused as tracks come and go; points of new tracks "
        f"beyond them are dropped and counted (0-{MAX_UNLABELED_LIMIT}, default: "
        f"{DEFAULT_MAX_UNLABELED})",
    )


def _say_waiting(session: str) -> None:
    sys.stderr.write(f"session {session!r} is not open yet: waiting for it (Ctrl-C to give up)\n")


def run_record_command(args: argparse.Namespace) -> int:
    from .labeled_c3d import check_max_unlabeled
    from .record import output_kind, record_session

    output_kind(args.output)
    check_max_unlabeled(args.max_unlabeled)
    summary = run_until_interrupted(
        lambda stop: record_session(
            args.server,
            args.session,
            args.output,
            frames=args.frames,
            duration=args.duration,
            stop=stop,
            max_unlabeled=args.max_unlabeled,
            token=args.token,
            wait=args.wait,
            waiting=_say_waiting,
        )
    )
    sys.stdout.write(summary.format() + "\n")
    if summary.interrupted:
        sys.stderr.write(
            f"mocaplabel: error: the recording of session {summary.session!r} was cut short "
            f"({summary.interrupted}); {summary.path} holds {summary.frames} labeled frames"
            + (
                f" ({summary.unwritten} more were received but could not be written)"
                if summary.unwritten
                else ""
            )
            + "\n"
        )
        return 1
    return 0


def configure_recover(p: argparse.ArgumentParser) -> None:
    p.description = (
        f"{RECOVER_HELP}. A recorder or server that is killed leaves its stream file as a "
        "hidden .NAME.XXXXXXXX.partial file beside its output (for record -o take.c3d: "
        ".take.c3d.stream.XXXXXXXX.partial, and no C3D). recover cuts it after its last whole "
        "record and gives it its name (NAME: take.c3d.stream), and with --c3d writes the C3D "
        "of its labeled frames (take.c3d). An existing file is never replaced without --force. "
        "Exit status 0: all recovered; 1: some file or C3D could not be (each one says why); "
        "2: bad arguments or input."
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="a .partial file, a stream file, or a folder (every .partial file in it)",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="FILE.stream",
        help="where the recovered stream file goes (one PATH only; default: the name it was "
        "to have)",
    )
    p.add_argument(
        "--c3d",
        nargs="?",
        const=True,
        default=False,
        metavar="FILE.c3d",
        help="also write the C3D of a labeled recording (default FILE: take.c3d for the spool "
        "take.c3d.stream, else the stream file's name with .c3d)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace files already at the outputs (said so)"
    )
    p.add_argument(
        "--max-unlabeled",
        type=int,
        default=DEFAULT_MAX_UNLABELED,
        metavar="N",
        help=f"C3D: unlabeled channels (0-{MAX_UNLABELED_LIMIT}, default: "
        f"{DEFAULT_MAX_UNLABELED}), as in record",
    )


def run_recover_command(args: argparse.Namespace) -> int:
    from mocaplabel.errors import MocapLabelError

    from .labeled_c3d import check_max_unlabeled
    from .recover import recover, targets

    check_max_unlabeled(args.max_unlabeled)
    files = targets(args.paths)
    single = len(args.paths) == 1 and len(files) == 1 and not Path(args.paths[0]).is_dir()
    if not single and (args.output is not None or isinstance(args.c3d, str)):
        raise ConfigError("-o and --c3d FILE name the outputs of a single file: give one PATH")
    failed = 0
    for path in files:
        try:
            done = recover(
                path,
                args.output,
                c3d=args.c3d,
                force=args.force,
                max_unlabeled=args.max_unlabeled,
            )
        except MocapLabelError as exc:
            if single:
                raise
            sys.stderr.write(f"mocaplabel: error: {exc}\n")
            failed += 1
            continue
        sys.stdout.write(done.format() + "\n")
        if done.problem:
            sys.stderr.write(
                f"mocaplabel: error: {path}: the C3D was not written: {done.problem}\n"
            )
            failed += 1
    return 1 if failed else 0
