"""``mocaplabel sessions``: the sessions a server holds, and closing one of them.

A table of every session (its state, mode, rate, subjects, subscribers, frames received and
labeled, age), from ``list_sessions`` (protocol revision 6), then ``describe`` and ``get_stats``
of each open one. ``--close NAME`` closes a session: on a server with a token only the
connection that opened it or a holder of its session token (``--session-token``, which its
``opened`` carried) may; on a server without one, anyone that can connect.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from dataclasses import dataclass

from mocaplabel.errors import ServerError
from mocaplabel.protocol.limits import ErrorCode

from .session import DEFAULT_WS_URL, AsyncClient

SESSIONS_HELP = "list the sessions of a running server (--close NAME closes one)"


@dataclass(frozen=True)
class SessionRow:
    """One line of the listing; the numbers are None for a session that is not open."""

    name: str
    state: str
    mode: str = ""
    rate: float | None = None
    subjects: int | None = None
    subscribers: int | None = None
    frames_in: int | None = None
    frames_labeled: int | None = None
    uptime_s: float | None = None


async def list_sessions(client: AsyncClient) -> list[SessionRow]:
    """Every session of the server behind ``client``, described where it is open (a session
    that closes between the list and its description is shown as closed)."""
    rows = []
    for name, state in (await client.list_sessions()).items():
        if state != "open":
            rows.append(SessionRow(name, state))
            continue
        try:
            desc = await client.describe(name)
            stats = await client.stats(name)
        except ServerError as exc:
            if exc.code != ErrorCode.UNKNOWN_SESSION:
                raise
            rows.append(SessionRow(name, "closed"))
            continue
        rows.append(
            SessionRow(
                name,
                state,
                desc.mode,
                desc.rate,
                len(desc.subjects),
                int(stats["subscribers"]),
                int(stats["frames_in"]),
                int(stats["frames_labeled"]),
                float(stats["uptime_s"]),
            )
        )
    return rows


_COLUMNS = ("session", "state", "mode", "rate Hz", "subjects", "subscribers", "frames in",
            "labeled", "age s")  # fmt: skip


def format_rows(rows: list[SessionRow]) -> str:
    """The listing as an aligned text table (or a line saying there is none)."""
    if not rows:
        return "no sessions"

    def cell(value: object) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.0f}" if value >= 10 else f"{value:.1f}"
        return str(value)

    table = [list(_COLUMNS)]
    for r in rows:
        numbers = (r.rate, r.subjects, r.subscribers, r.frames_in, r.frames_labeled, r.uptime_s)
        table.append([r.name, r.state, r.mode or "-"] + [cell(v) for v in numbers])
    widths = [max(len(row[i]) for row in table) for i in range(len(_COLUMNS))]
    lines = []
    for row in table:
        cells = [
            c.ljust(w) if i < 3 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def configure_sessions(p: argparse.ArgumentParser) -> None:
    from .cli import add_token_option

    p.description = (
        f"{SESSIONS_HELP}: each session's state, mode, rate, subjects, subscribers, frames "
        "received and labeled and age. --close NAME closes that session (its frames are labeled "
        "and published first, its subscribers get 'closed'); on a server with a token only its "
        "opener or a holder of its session token (--session-token) may close it."
    )
    p.add_argument("--server", default=DEFAULT_WS_URL, metavar="URL",
                   help=f"the server's WebSocket (default: {DEFAULT_WS_URL})")  # fmt: skip
    add_token_option(p)
    p.add_argument("--close", metavar="NAME", help="close this session")
    p.add_argument("--session-token", metavar="TOKEN",
                   help="with --close: the session's token, which its opened carried (on a "
                   "server with a token, for a session another client opened)")  # fmt: skip


def run_sessions_command(args: argparse.Namespace) -> int:
    """List the sessions, or close one (exit status 0; a refused close raises, status 1)."""
    return asyncio.run(_run(args))


async def _run(args: argparse.Namespace) -> int:
    async with await AsyncClient.connect(args.server, token=args.token) as client:
        if args.close is None:
            sys.stdout.write(format_rows(await list_sessions(client)) + "\n")
            return 0
        if args.session_token:
            await client.attach(args.close, args.session_token)
        closed = await client.close_session(args.close)
        sys.stdout.write(f"closed session {closed.session!r}: {closed.reason}\n")
        return 0
