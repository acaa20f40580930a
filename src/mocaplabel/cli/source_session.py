"""``mocaplabel serve --source SOURCE --session NAME (--first-frame FILE | --model FILE ...)``:
one session, opened when the server starts, whose frames the server pulls from a capture system.

The session is opened through the server's own WebSocket, as any client would (``open`` with
``source``, docs/protocol.md), by a connection that stays open while the server runs (so the
session is never abandoned). Its rate is ``--rate``, else the source's own (the capture system
must then be reachable at start); from then on the server reconnects to the source by itself.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from mocaplabel.argtypes import positive_float, positive_int
from mocaplabel.errors import ConfigError

if TYPE_CHECKING:
    from mocaplabel.client import AsyncClient
    from mocaplabel.server.app import Server


def add_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "a session fed by a capture system (docs/sources.md)",
        "open one session at start whose frames the server pulls from SOURCE itself",
    )
    g.add_argument("--source", metavar="SOURCE",
                   help="qtm://HOST[:PORT] (QTM) or natnet://SERVER?local=IP (Motive; give "
                   "--rate, NatNet does not say it)")  # fmt: skip
    g.add_argument("--session", metavar="NAME", help="the session's name (with --source)")
    how = g.add_mutually_exclusive_group()
    how.add_argument("--first-frame", metavar="FILE",
                     help="a labeled C3D/TRC whose first frame opens the session")  # fmt: skip
    how.add_argument("--model", action="append", default=[], metavar="M.json",
                     help="open from subject model files instead (repeatable)")  # fmt: skip
    g.add_argument("--count", type=positive_int, default=1, metavar="N",
                   help="people per --model (default: 1)")  # fmt: skip
    g.add_argument("--rate", type=positive_float, metavar="HZ",
                   help="the session's rate (default: the source's, read at start)")  # fmt: skip
    g.add_argument("--lossless", action="store_true",
                   help="label every frame (default: realtime, the newest frame wins)")  # fmt: skip
    g.add_argument("--labeler", default="online", metavar="NAME",
                   help="labeling algorithm (default: online)")  # fmt: skip


def check(args: argparse.Namespace) -> None:
    """The options go together: --source with --session and one of --first-frame/--model."""
    given = [f"--{k.replace('_', '-')}" for k in ("session", "first_frame", "rate")
             if getattr(args, k) is not None] + (["--model"] if args.model else [])  # fmt: skip
    if args.source is None:
        if given:
            raise ConfigError(f"{', '.join(given)} go with --source SOURCE")
        return
    if args.session is None:
        raise ConfigError("--source needs --session NAME")
    if args.first_frame is None and not args.model:
        raise ConfigError("--source needs --first-frame FILE or --model FILE")


async def open_session(args: argparse.Namespace, server: Server) -> AsyncClient | None:
    """Open the session ``--source`` asks for on ``server`` (started); returns the client
    that owns it (close it after the server), None without ``--source``."""
    if args.source is None:
        return None
    from mocaplabel.client import AsyncClient
    from mocaplabel.sources import open_source

    rate = args.rate
    if rate is None:
        probe = open_source(args.source)
        await probe.start()  # unreachable: the error says so; --rate starts without it
        rate = probe.rate
        await probe.close()
        if rate is None:
            raise ConfigError(f"{args.source} gives no rate: give --rate HZ")
    labels, first = None, None
    if args.first_frame is not None:
        from mocaplabel.client.replay import load_replay

        plan = load_replay(args.first_frame, frames=(0, 2), session=args.session)
        labels, first = plan.open.labels, plan.open.first_points
    host = server.config.host
    host = "127.0.0.1" if host in ("", "0.0.0.0") else f"[{host}]" if ":" in host else host
    client = await AsyncClient.connect(f"ws://{host}:{server.ws_port}", token=server.token or "")
    try:
        await client.open(
            args.session,
            rate=rate,
            labels=labels,
            first_points=first,
            models=args.model,
            count=args.count,
            mode="lossless" if args.lossless else "realtime",
            labeler=args.labeler,
            source=args.source,
        )
    except BaseException:
        await client.close()
        raise
    sys.stdout.write(
        f"mocaplabel serve: session {args.session!r} ({rate:g} Hz) pulls its frames from "
        f"{args.source}\n"
    )
    return client
