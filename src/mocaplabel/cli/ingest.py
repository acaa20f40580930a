"""``mocaplabel ingest SOURCE --session NAME``: a capture system's frames into an open session."""

from __future__ import annotations

import argparse
import os
import sys

from mocaplabel.argtypes import nonneg_float, positive_int

INGEST_HELP = "forward a capture system's live frames (qtm://, natnet://) into an open session"
#: Environment variable holding the session's own token (a server with a token wants it).
ENV_SESSION_TOKEN = "MOCAPLABEL_SESSION_TOKEN"
DEFAULT_WS = "ws://127.0.0.1:7601"


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        f"{INGEST_HELP}. The session must be open already on a running 'mocaplabel serve' "
        "(opened by any client, from a first frame or models). Each frame goes with the "
        "source's frame number and time stamp (source_frame, source_time_us). When the capture "
        "system goes away it is reconnected with backoff; not back within --reconnect-for, "
        "the source has ended and ingest exits 0. An unreachable source or server, or a session "
        "not open, exits 2 with one line saying which (docs/sources.md)."
    )
    p.add_argument(
        "source",
        metavar="SOURCE",
        help="qtm://HOST[:PORT] (QTM's RT port: 22223) or "
        "natnet://SERVER[:PORT]?local=IP[&multicast=GROUP][&units=m|cm|mm] (Motive)",
    )
    p.add_argument("--session", required=True, metavar="NAME", help="the open session to feed")
    p.add_argument("--ws", default=DEFAULT_WS, metavar="URL",
                   help=f"the server's WebSocket (default: {DEFAULT_WS})")  # fmt: skip
    p.add_argument("--udp", metavar="HOST:PORT",
                   help="send the frames to the server's UDP ingest there instead of the "
                   "WebSocket (the WebSocket still checks the session)")  # fmt: skip
    p.add_argument("--token", metavar="TOKEN",
                   help="the server's token, when it has one "
                   "(default: $MOCAPLABEL_TOKEN)")  # fmt: skip
    p.add_argument("--session-token", metavar="TOKEN",
                   help="the session's own token (its 'opened' reply carries it), which a "
                   f"server with a token wants (default: ${ENV_SESSION_TOKEN})")  # fmt: skip
    p.add_argument("--source-ids", action="store_true",
                   help="send the source's point ids (QTM's trajectory ids) as track ids, in "
                   "frames where they are unique")  # fmt: skip
    p.add_argument("--reconnect-for", type=nonneg_float, default=30.0, metavar="S",
                   help="how long to try reconnecting to a capture system gone away before "
                   "the source ends, seconds (0: forever; default: 30)")  # fmt: skip
    p.add_argument("--queue", type=positive_int, default=256, metavar="N",
                   help="frames kept while the server is slow; the oldest drop "
                   "(default: 256)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no start and end lines")


def run(args: argparse.Namespace) -> int:
    from mocaplabel.client.cli import run_until_interrupted
    from mocaplabel.client.ingest import run_ingest
    from mocaplabel.sources import Backoff, Source, open_source

    backoff = Backoff(give_up_s=args.reconnect_for or None)
    source = open_source(args.source, backoff=backoff, queue_size=args.queue)
    session_token = args.session_token or os.environ.get(ENV_SESSION_TOKEN) or None

    def started(src: Source) -> None:
        if not args.quiet:
            rate = f"{src.rate:g} Hz" if src.rate else "rate unknown"
            way = f"UDP {args.udp}" if args.udp else args.ws
            sys.stdout.write(f"ingest {src.url} ({rate}) -> session {args.session!r} ({way})\n")
            sys.stdout.flush()

    report = run_until_interrupted(
        lambda stop: run_ingest(
            source,
            args.ws,
            args.session,
            udp=args.udp,
            token=args.token,
            session_token=session_token,
            source_ids=args.source_ids,
            stop=stop,
            on_start=started,
        )
    )
    if not args.quiet:
        sys.stdout.write(report.format() + "\n")
    return 0
