"""The ``mocaplabel serve`` command: options (one per :class:`~.config.ServerConfig` field) and
the function that runs the server until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import os
import socket
import sys
from typing import Any

from mocaplabel.cli import source_session
from mocaplabel.errors import ConfigError
from mocaplabel.server.config import ENV_CONFIG, GENERATE_TOKEN, SETTINGS, ServerConfig

HELP = "run the streaming server (UDP/WebSocket ingest, WebSocket and OSC output)"


def configure(p: argparse.ArgumentParser) -> None:
    """Add ``--config`` and one flag per setting (flags > MOCAPLABEL_* env > TOML > defaults)."""
    from mocaplabel.core.registry import labeler_names

    defaults = ServerConfig()
    p.description = (
        f"{HELP}. Every setting can also come from the environment (MOCAPLABEL_<NAME>, e.g. "
        "MOCAPLABEL_WS_PORT) or from a TOML file (key <name>, top level or under [server]); "
        "flags win over the environment, which wins over the file."
    )
    p.epilog = (
        f"Clients: frames over UDP to port {defaults.udp_port}, control, frames and "
        f"subscriptions over WebSocket at ws://HOST:{defaults.ws_port}/ (docs/protocol.md). "
        f"Labelers an open may name: {', '.join(labeler_names())}."
    )
    p.add_argument(
        "--config",
        metavar="SERVER.toml",
        help=f"TOML file with settings (default: ${ENV_CONFIG} if set)",
    )
    for setting in SETTINGS:
        bare: dict[str, Any] = {}
        if setting.name == "insecure":  # `--insecure` alone means true
            bare = {"nargs": "?", "const": "true"}
        p.add_argument(
            setting.flag,
            dest=setting.name,
            metavar=setting.metavar,
            help=f"{setting.help} [{setting.env}]",
            **bare,
        )
    source_session.add_options(p)


def run(args: argparse.Namespace) -> int:
    """Resolve the configuration, serve until SIGINT/SIGTERM, shut down gracefully (exit 0)."""
    from mocaplabel.server.app import Server
    from mocaplabel.server.config import resolve

    source_session.check(args)
    flags = {s.name: getattr(args, s.name) for s in SETTINGS}
    config = resolve(flags, os.environ, args.config)
    if getattr(args, "verbose", 0) == 0:
        # The server's start-up, stats and shutdown lines are INFO: show them by default.
        logging.getLogger("mocaplabel.server").setLevel(logging.INFO)
    _check_ports(config)  # a port in use is said at once, not after the warm-up
    server = Server(config)
    log = logging.getLogger("mocaplabel.server")
    log.info("loading the labelers' compiled kernels (compiled once after an install: ~30 s)")
    from mocaplabel.core.labeler.warmup import warm_up

    warm_up()  # fills numba's cache, from which each session's worker then loads them

    async def main() -> None:
        await server.start()
        sys.stdout.write(
            f"mocaplabel serve: UDP {config.host}:{server.udp_port}, "
            f"WebSocket ws://{config.host}:{server.ws_port}\n"
        )
        if config.token == GENERATE_TOKEN:  # made now: the clients need it
            sys.stdout.write(
                f"mocaplabel serve: token {server.token} (clients: --token TOKEN or "
                "MOCAPLABEL_TOKEN=TOKEN)\n"
            )
        try:
            owner = await source_session.open_session(args, server)
        except BaseException:
            await server.stop()
            raise
        sys.stdout.flush()
        try:
            await server.serve_forever()
        finally:
            if owner is not None:
                await owner.close()

    try:
        asyncio.run(main())
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        raise ConfigError(_port_in_use(config, exc)) from exc
    return 0


def _check_ports(config: ServerConfig) -> None:
    """Bind the UDP and WebSocket ports for a moment (as the server will, address reuse on for
    TCP) and let them go: a port another program holds is a :class:`ConfigError` now."""
    for kind, port in ((socket.SOCK_DGRAM, config.udp_port), (socket.SOCK_STREAM, config.ws_port)):
        if port == 0:
            continue
        try:
            infos = socket.getaddrinfo(config.host, port, type=kind, flags=socket.AI_PASSIVE)
        except OSError:
            return  # the server's own bind says what is wrong with the address
        family, _, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            if kind == socket.SOCK_STREAM:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(address)
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    return
                raise ConfigError(_port_in_use(config, exc, ws=kind == socket.SOCK_STREAM)) from exc


def _port_in_use(config: ServerConfig, exc: OSError, *, ws: bool | None = None) -> str:
    """One line naming the port another program holds, and the setting that picks another
    (``ws``: which one; None: told by ``exc``)."""
    # The UDP socket is bound first and fails with the bare errno; the WebSocket listener's
    # error names the address it tried ("error while attempting to bind on address ...").
    if ws is None:
        ws = "attempting to bind" in str(exc)
    kind, port, flag = (
        ("WebSocket (TCP)", config.ws_port, "--ws-port")
        if ws
        else ("UDP", config.udp_port, "--udp-port")
    )
    env = f"MOCAPLABEL_{flag[2:].upper().replace('-', '_')}"
    return (
        f"{kind} port {port} on {config.host} is in use (another server running?): stop it, "
        f"or choose another port with {flag} PORT (or {env}; 0: any free port)"
    )
