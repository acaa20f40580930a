"""Server configuration, resolved once: command-line flags over environment over TOML over defaults.

Every setting is a field of :class:`ServerConfig`. The same name is used everywhere:
``udp_port`` is the flag ``--udp-port``, the environment variable ``MOCAPLABEL_UDP_PORT`` and the
TOML key ``udp_port`` (top level or in a ``[server]`` table). :func:`resolve` merges the four
sources; :data:`SETTINGS` describes each setting (type, help) so the ``serve`` command can list
them all in ``--help``.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from mocaplabel.errors import ConfigError
from mocaplabel.protocol.limits import MAX_SESSIONS_LISTED, MAX_TOKEN_BYTES
from mocaplabel.protocol.messages import UP_AXES

#: Environment variable prefix: ``MOCAPLABEL_<SETTING NAME IN CAPITALS>``.
ENV_PREFIX = "MOCAPLABEL_"
#: Environment variable naming the TOML file when ``--config`` is not given.
ENV_CONFIG = "MOCAPLABEL_CONFIG"

#: OSC datagram profiles by name (bytes): docs/design.md §3 (1,472 default, 4,096 OscJack/OscCore).
OSC_PROFILES = {"default": 1472, "oscjack": 4096}
OSC_PRESETS = ("unity", "unreal", "raw")
#: Largest UDP payload (IPv4).
_UDP_MAX = 65507
#: Bounds of ``udp_receive_buffer`` (bytes): 4 KiB (about one datagram) to 1 GiB.
MIN_UDP_RECEIVE_BUFFER = 4096
MAX_UDP_RECEIVE_BUFFER = 1024**3
#: Upper bounds of ``worker_restarts``, ``worker_restart_window`` (s) and
#: ``snapshot_interval`` (frames).
MAX_WORKER_RESTARTS = 1000
MAX_RESTART_WINDOW_S = 86400.0
MAX_SNAPSHOT_INTERVAL = 10_000
#: The ``token`` value that asks the server to make a random token at start (and print it).
GENERATE_TOKEN = "generate"
#: Shortest server token accepted (characters): a guessable token protects nothing.
MIN_TOKEN_LENGTH = 16
#: Upper bound of every timeout below (s): a day.
MAX_TIMEOUT_S = 86400.0
#: Upper bound of ``ws_request_rate`` / ``ws_refused_rate`` (per second) and of their bursts.
MAX_REQUEST_RATE = 1_000_000
#: Upper bound of ``realtime_cores`` and of ``realtime_subject_ms`` (ms).
MAX_REALTIME_CORES = 4096.0
MAX_SUBJECT_MS = 1000.0


@dataclass(frozen=True)
class ServerConfig:
    """Everything the server can be told. Times in seconds, sizes in bytes unless named otherwise.

    ``host``: address every socket binds (default loopback only). ``udp_port`` / ``ws_port``:
    ingest ports (0 = any free port; the server reports the bound ones). ``osc_targets``:
    ``host:port`` destinations of the OSC output, ``osc_preset`` its axes/units
    (``unity``, ``unreal``, ``raw``), ``osc_source_up`` the capture's up axis the presets start
    from (``y`` or ``z``; empty: each session's own, as its ``open`` says, else Z up),
    ``osc_profile`` its largest datagram (bytes), and ``osc_unlabeled`` whether unlabeled points
    are sent. ``max_sessions``, ``max_connections``,
    ``max_subscribers`` (per session): resource bounds. ``subscriber_queue``: labeled frames
    buffered per WebSocket subscriber (oldest dropped beyond). ``lossless_queue``: frames waiting
    per lossless session. ``max_message_bytes`` / ``max_datagram_bytes``: largest WebSocket
    message / UDP datagram accepted. ``stats_interval``: period of the stats log lines
    (0 = never). ``latency_window``: frames kept for the latency percentiles.
    ``worker_start_timeout``: how long a labeling worker may take to start.
    ``shutdown_timeout``: the bound of a whole shutdown, seconds (> 0): in-flight frames
    labeled, each subscriber's last frames sent, each connection closed, within this one
    deadline; a subscriber or connection not done by then has its connection dropped.
    ``close_timeout``: how long a ``close`` waits for the frames the session accepted to be
    labeled and published (a lossless queue can hold ``lossless_queue`` of them).
    ``error_log_interval``: at most one log line per this period for bad UDP input.
    ``udp_receive_buffer``: receive buffer asked for the UDP ingest socket, bytes
    (:data:`MIN_UDP_RECEIVE_BUFFER`..:data:`MAX_UDP_RECEIVE_BUFFER`; default 4 MiB): datagrams
    arriving while it is full are dropped by the kernel (``udp_kernel_drops``). The
    kernel may grant less (Linux caps it at ``net.core.rmem_max``): the server logs a warning
    and reports what was granted in the stats (``udp_receive_buffer``,
    :mod:`mocaplabel.server.udp_socket`).
    ``record_dir``: when not empty, each session's ingest (its open message and every frame it
    accepted) is written to a stream file there (:mod:`mocaplabel.server.recorder`), each frame
    handed to the operating system as it comes; a server starting with it first finishes the
    recordings a killed server left there (hidden ``.partial`` files), logging each one.
    ``background_identify``: in ``realtime`` sessions, identification of what is missing runs
    in a process of its own beside each labeling worker, off the frame path
    (:mod:`mocaplabel.server.identifier`); ``lossless`` sessions identify inside each frame, so
    they label a recording as ``mocaplabel label`` does.
    ``worker_restarts``: a session's labeling worker (or its identification process) that dies
    is replaced at most this many times within ``worker_restart_window`` seconds; one more
    death fails the session (0..:data:`MAX_WORKER_RESTARTS`; 0 = never replaced, the session
    fails at once). ``worker_restart_window``: that window, seconds
    (0 < s <= :data:`MAX_RESTART_WINDOW_S`). ``snapshot_interval``: frames between snapshots
    of the labeler's state sent by each worker to the server, which keeps the last one and the
    frames labeled since (1..:data:`MAX_SNAPSHOT_INTERVAL`): a replacement labels those frames
    again before it goes on, so a larger interval costs fewer snapshots and a longer restart
    (and more memory: up to that many frames of points per session, beside the snapshot,
    about 1 MB per person for the online labelers; ``bench/bench_restart.py`` measures both).
    ``standby_worker``: keep one labeling worker process started ahead (its imports and
    compiled kernels loaded), so a session that opens, or whose worker died, is labeling
    without waiting for a process to start (seconds); it starts 5 s after the server does, and
    again after each use (at idle priority where the system lets it return to normal), and
    costs one idle process with the labeling modules imported (about 190 MB here).
    ``token``: the server's shared token (docs/security.md). Empty (the default): none, and
    every client on this machine may do anything; set (:data:`MIN_TOKEN_LENGTH` to
    ``MAX_TOKEN_BYTES`` printable ASCII characters, no spaces): every WebSocket connection must
    present it, the client that opens a session owns it, and UDP frames must carry the
    session's token; :data:`GENERATE_TOKEN`: a random one is made at start and printed.
    Never shown in a ``repr`` or a log line.
    ``insecure``: allow serving without a token on a ``host`` beyond loopback (without it such
    a server refuses to start).
    ``allowed_origins``: the web pages (``scheme://host[:port]``, as browsers send them in the
    ``Origin`` header) whose WebSocket connections are accepted; a handshake with any other
    ``Origin`` is refused (HTTP 403). Default none: no browser page may connect; clients that
    send no ``Origin`` (every non-browser client) are not affected.

    Resource limits (docs/protocol.md §4; :mod:`mocaplabel.server.watchdog`,
    :mod:`mocaplabel.server.admission`, :mod:`mocaplabel.server.budget`); every timeout is
    in seconds, 0..:data:`MAX_TIMEOUT_S`, where 0 means never:
    ``idle_timeout``: a WebSocket connection that has sent no request for this long and has no
    subscription and no session of its own is closed (code 1000). ``send_timeout``: a
    connection that leaves what the server sends it unread this long (a send waiting for the
    peer to read: a subscriber or a client that never reads) is dropped, its subscriptions
    freed. ``abandoned_timeout``: a session whose opening connection is gone, with no
    subscriber and no frame received for this long, is closed like a ``close`` (its frames
    labeled, its recording finished) and its worker stopped. ``handshake_timeout`` (> 0): the
    WebSocket opening handshake must finish within it. ``ping_interval`` / ``ping_timeout``:
    the WebSocket keepalive (0 = off): a peer that does not answer a ping within
    ``ping_timeout`` is dropped. ``max_connections_per_client`` / ``max_sessions_per_client``:
    the most connections and sessions (open or opening, whether their opening connection is
    still there or not) of one client, the peer's IP address: every process on this machine is
    one client (127.0.0.1 or ::1), so on a server that only listens on loopback these bound all
    local tools together. ``ws_request_rate`` (messages per second) and ``ws_request_burst``
    (messages): the request budget of each connection, a token bucket over every message it
    sends; beyond it the server reads no further from that connection until the budget has
    refilled (its sender waits: nothing is lost). ``ws_refused_rate`` / ``ws_refused_burst``:
    the budget of messages answered with an ``error``; the connection that spends it gets
    ``OVERLOADED`` and is closed (code 1008). ``realtime_cores``: the cores realtime sessions
    may keep busy together (0..:data:`MAX_REALTIME_CORES`), 0 = every core this process may run
    on but one, and at least half of them
    (:func:`~mocaplabel.server.admission.usable_cores`); an ``open`` of a realtime
    session whose estimated need would exceed it is refused ``OVERLOADED``. A session needs its
    rate times its CPU time per frame: measured on its labeling worker (and identification
    process) once it labels; for a new one, that of the sessions of its labeler per subject,
    else ``realtime_subject_ms`` per subject (ms, 0 < ms <= :data:`MAX_SUBJECT_MS`).
    """

    host: str = "127.0.0.1"
    udp_port: int = 7600
    ws_port: int = 7601
    osc_targets: tuple[str, ...] = ()
    osc_preset: str = "raw"
    osc_source_up: str = ""
    osc_profile: int = 1472
    osc_unlabeled: bool = True
    max_sessions: int = 16
    max_connections: int = 128
    max_subscribers: int = 32
    subscriber_queue: int = 64
    lossless_queue: int = 256
    max_message_bytes: int = 4 * 1024 * 1024
    max_datagram_bytes: int = _UDP_MAX
    stats_interval: float = 30.0
    latency_window: int = 4096
    worker_start_timeout: float = 60.0
    shutdown_timeout: float = 5.0
    close_timeout: float = 60.0
    error_log_interval: float = 5.0
    udp_receive_buffer: int = 4 * 1024 * 1024
    record_dir: str = ""
    background_identify: bool = True
    worker_restarts: int = 3
    worker_restart_window: float = 60.0
    snapshot_interval: int = 60
    standby_worker: bool = True
    token: str = field(default="", repr=False)
    insecure: bool = False
    allowed_origins: tuple[str, ...] = ()
    idle_timeout: float = 60.0
    send_timeout: float = 10.0
    abandoned_timeout: float = 60.0
    handshake_timeout: float = 10.0
    ping_interval: float = 20.0
    ping_timeout: float = 20.0
    max_connections_per_client: int = 64
    max_sessions_per_client: int = 8
    ws_request_rate: float = 5000.0
    ws_request_burst: int = 5000
    ws_refused_rate: float = 20.0
    ws_refused_burst: int = 200
    realtime_cores: float = 0.0
    realtime_subject_ms: float = 1.5

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if not self.host or any(c.isspace() for c in self.host):
                raise ConfigError(
                    f"host must be an address or host name, got {self.host!r}"
                ) from None
        for name in ("udp_port", "ws_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ConfigError(f"{name} must be in 0..65535, got {port}")
        for target in self.osc_targets:
            parse_target(target)
        if self.osc_preset not in OSC_PRESETS:
            raise ConfigError(
                f"osc_preset must be one of {', '.join(OSC_PRESETS)}, got {self.osc_preset!r}"
            )
        if self.osc_source_up not in ("", *UP_AXES):
            raise ConfigError(
                f"osc_source_up must be one of {', '.join(UP_AXES)} (or empty: each session's), "
                f"got {self.osc_source_up!r}"
            )
        if not 64 <= self.osc_profile <= _UDP_MAX:
            raise ConfigError(f"osc_profile must be 64..{_UDP_MAX} bytes, got {self.osc_profile}")
        for name in (
            "max_sessions",
            "max_connections",
            "max_subscribers",
            "subscriber_queue",
            "lossless_queue",
            "latency_window",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.max_sessions > MAX_SESSIONS_LISTED:
            raise ConfigError(
                f"max_sessions must be at most {MAX_SESSIONS_LISTED}, got {self.max_sessions}"
            )
        if not 1024 <= self.max_message_bytes <= 64 * 1024 * 1024:
            raise ConfigError(
                f"max_message_bytes must be 1 KiB..64 MiB, got {self.max_message_bytes}"
            )
        if not 64 <= self.max_datagram_bytes <= _UDP_MAX:
            raise ConfigError(
                f"max_datagram_bytes must be 64..{_UDP_MAX}, got {self.max_datagram_bytes}"
            )
        if not MIN_UDP_RECEIVE_BUFFER <= self.udp_receive_buffer <= MAX_UDP_RECEIVE_BUFFER:
            raise ConfigError(
                f"udp_receive_buffer must be {MIN_UDP_RECEIVE_BUFFER}..{MAX_UDP_RECEIVE_BUFFER} "
                f"bytes (4 KiB..1 GiB), got {self.udp_receive_buffer}"
            )
        for name in ("stats_interval", "error_log_interval"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0 seconds, got {getattr(self, name)}")
        if not 0 <= self.worker_restarts <= MAX_WORKER_RESTARTS:
            raise ConfigError(
                f"worker_restarts must be 0..{MAX_WORKER_RESTARTS} (0 = never restart a "
                f"worker), got {self.worker_restarts}"
            )
        if not 0 < self.worker_restart_window <= MAX_RESTART_WINDOW_S:
            raise ConfigError(
                f"worker_restart_window must be > 0 and <= {MAX_RESTART_WINDOW_S:g} seconds, "
                f"got {self.worker_restart_window}"
            )
        if not 1 <= self.snapshot_interval <= MAX_SNAPSHOT_INTERVAL:
            raise ConfigError(
                f"snapshot_interval must be 1..{MAX_SNAPSHOT_INTERVAL} frames, got "
                f"{self.snapshot_interval}"
            )
        for name in ("worker_start_timeout", "shutdown_timeout", "close_timeout"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0 seconds, got {getattr(self, name)}")
        check_token(self.token)
        if not self.token and not self.insecure and not is_loopback(self.host):
            raise ConfigError(
                f"host {self.host} is reachable from beyond this machine, and there is no "
                "token: anyone who can reach it could open, feed, reset and close sessions. "
                "Give a token (--token, MOCAPLABEL_TOKEN or token in the config file; "
                f"--token {GENERATE_TOKEN} makes one and prints it), or --insecure to serve "
                "without one (docs/security.md)"
            )
        for origin in self.allowed_origins:
            parse_origin(origin)
        self._check_limits()

    def _check_limits(self) -> None:
        """The resource limits (the class docstring's last paragraph)."""
        for name in (
            "idle_timeout",
            "send_timeout",
            "abandoned_timeout",
            "ping_interval",
            "ping_timeout",
        ):
            value = getattr(self, name)
            if not 0 <= value <= MAX_TIMEOUT_S:
                raise ConfigError(
                    f"{name} must be 0..{MAX_TIMEOUT_S:g} seconds (0 = never), got {value}"
                )
        if not 0 < self.handshake_timeout <= MAX_TIMEOUT_S:
            raise ConfigError(
                f"handshake_timeout must be > 0 and <= {MAX_TIMEOUT_S:g} seconds, got "
                f"{self.handshake_timeout}"
            )
        for name in ("max_connections_per_client", "max_sessions_per_client"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("ws_request_rate", "ws_refused_rate"):
            value = getattr(self, name)
            if not 0 < value <= MAX_REQUEST_RATE:
                raise ConfigError(
                    f"{name} must be > 0 and <= {MAX_REQUEST_RATE} per second, got {value}"
                )
        for name in ("ws_request_burst", "ws_refused_burst"):
            value = getattr(self, name)
            if not 1 <= value <= MAX_REQUEST_RATE:
                raise ConfigError(f"{name} must be 1..{MAX_REQUEST_RATE} messages, got {value}")
        if not 0 <= self.realtime_cores <= MAX_REALTIME_CORES:
            raise ConfigError(
                f"realtime_cores must be 0..{MAX_REALTIME_CORES:g} (0 = all cores but one), "
                f"got {self.realtime_cores}"
            )
        if not 0 < self.realtime_subject_ms <= MAX_SUBJECT_MS:
            raise ConfigError(
                f"realtime_subject_ms must be > 0 and <= {MAX_SUBJECT_MS:g} ms, got "
                f"{self.realtime_subject_ms}"
            )


def is_loopback(host: str) -> bool:
    """True if ``host`` is a loopback address (127.0.0.0/8, ::1) or ``localhost``: only
    processes of this machine can reach a socket bound there. Any other name counts as beyond."""
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_token(token: str) -> None:
    """Raise :class:`ConfigError` unless ``token`` is empty, :data:`GENERATE_TOKEN` or a usable
    token (the message never quotes it: it is a secret)."""
    if not token or token == GENERATE_TOKEN:
        return
    if not all("!" <= ch <= "~" for ch in token):
        raise ConfigError(
            "token must be printable ASCII without spaces (it travels in an HTTP header)"
        )
    if not MIN_TOKEN_LENGTH <= len(token) <= MAX_TOKEN_BYTES:
        raise ConfigError(
            f"token must be {MIN_TOKEN_LENGTH}..{MAX_TOKEN_BYTES} characters, got {len(token)} "
            f"(--token {GENERATE_TOKEN} makes a random one)"
        )


def parse_origin(text: str) -> str:
    """A web origin ``scheme://host[:port]`` as browsers send it (lower case), or
    :class:`ConfigError` saying what is wrong."""
    parts = urlsplit(text.strip())
    try:
        port = parts.port
    except ValueError:
        port = -1
    if (
        parts.scheme not in ("http", "https")
        or not parts.hostname
        or port == -1
        or parts.username is not None
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
    ):
        raise ConfigError(
            f"an allowed origin is scheme://host[:port] (http or https, no path), as a browser "
            f"sends it in the Origin header, e.g. http://localhost:8080; got {text!r}"
        )
    return text.strip().rstrip("/").lower()


def parse_target(text: str) -> tuple[str, int]:
    """``"host:port"`` → ``(host, port)``; :class:`ConfigError` saying what is wrong."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"an OSC target must be host:port with port 1..65535, got {text!r}")
    return host.strip("[]"), int(port_text)


# ------------------------------------------------------------------ settings table --------------
def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def _parse_profile(text: str) -> int:
    return OSC_PROFILES[text] if text in OSC_PROFILES else int(text)


def _parse_targets(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


@dataclass(frozen=True)
class Setting:
    """One configurable field: how to parse it from text, and its help line."""

    name: str
    kind: type
    parse: Callable[[str], Any]
    help: str
    metavar: str

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def env(self) -> str:
        return ENV_PREFIX + self.name.upper()


_HELP: dict[str, tuple[str, str]] = {
    "host": ("address to bind (default 127.0.0.1: this machine only)", "ADDR"),
    "udp_port": ("UDP frame ingest port, 0 = any free port (default 7600)", "PORT"),
    "ws_port": ("WebSocket port for control, ingest and subscriptions (default 7601)", "PORT"),
    "osc_targets": ("OSC destinations, comma-separated host:port (default none)", "HOST:PORT,..."),
    "osc_preset": ("OSC axes and units: unity, unreal or raw (default raw)", "PRESET"),
    "osc_source_up": (
        "the capture's up axis the OSC presets start from, y or z (default: each session's "
        "own, from its open message, else z)",
        "y|z",
    ),
    "osc_profile": ("largest OSC datagram: default (1472), oscjack (4096) or bytes", "PROFILE"),
    "osc_unlabeled": ("send unlabeled points over OSC: true/false (default true)", "BOOL"),
    "max_sessions": ("most sessions open at once (default 16)", "N"),
    "max_connections": ("most WebSocket connections at once (default 128)", "N"),
    "max_subscribers": ("most subscribers per session (default 32)", "N"),
    "subscriber_queue": ("labeled frames buffered per subscriber, oldest dropped (64)", "N"),
    "lossless_queue": ("frames waiting per lossless session (default 256)", "N"),
    "max_message_bytes": ("largest WebSocket message accepted (default 4 MiB)", "BYTES"),
    "max_datagram_bytes": ("largest UDP datagram accepted (default 65507)", "BYTES"),
    "stats_interval": ("seconds between stats log lines, 0 = never (default 30)", "S"),
    "latency_window": ("frames kept per session for latency p50/p99 (default 4096)", "N"),
    "worker_start_timeout": ("seconds a labeling worker may take to start (default 60)", "S"),
    "shutdown_timeout": ("seconds a shutdown takes at most; then it cuts off (default 5)", "S"),
    "close_timeout": ("seconds a close waits for the session's queued frames (default 60)", "S"),
    "error_log_interval": ("seconds between log lines about bad UDP input (default 5)", "S"),
    "udp_receive_buffer": (
        "UDP receive buffer to ask the kernel for, 4 KiB..1 GiB (default 4 MiB; it may grant "
        "less, see stats udp_receive_buffer)",
        "BYTES",
    ),
    "record_dir": ("record each session's ingest to a stream file in DIR (default: off)", "DIR"),
    "background_identify": (
        "realtime sessions identify in a process of their own: true/false (default true)",
        "BOOL",
    ),
    "worker_restarts": (
        "times a dead labeling worker is replaced within the window, 0..1000, 0 = never "
        "(default 3)",
        "N",
    ),
    "worker_restart_window": (
        "seconds over which worker_restarts counts, up to 86400 (default 60)",
        "S",
    ),
    "snapshot_interval": (
        "frames between snapshots of a labeler's state, 1..10000; a replacement worker labels "
        "the frames since again (default 60)",
        "N",
    ),
    "standby_worker": (
        "keep one labeling worker started ahead, for opens and restarts: true/false (default true)",
        "BOOL",
    ),
    "token": (
        "the server's token: every client must present it, sessions belong to who opens "
        f"them ({MIN_TOKEN_LENGTH}..{MAX_TOKEN_BYTES} characters; '{GENERATE_TOKEN}': make one "
        "and print it; default none, for a loopback host only; docs/security.md)",
        "TOKEN",
    ),
    "insecure": (
        "serve without a token on a host beyond loopback: true/false (default false: such a "
        "server refuses to start)",
        "BOOL",
    ),
    "allowed_origins": (
        "web pages allowed to connect, comma-separated scheme://host[:port] (default none: a "
        "WebSocket handshake with an Origin header is refused)",
        "ORIGIN,...",
    ),
    "idle_timeout": (
        "seconds a connection with no request, subscription or session is kept, 0 = forever "
        "(default 60)",
        "S",
    ),
    "send_timeout": (
        "seconds a connection may leave what it is sent unread before it is dropped, 0 = "
        "forever (default 10)",
        "S",
    ),
    "abandoned_timeout": (
        "seconds a session whose opener is gone, with no subscriber and no frame, is kept, "
        "0 = forever (default 60)",
        "S",
    ),
    "handshake_timeout": ("seconds the WebSocket opening handshake may take (default 10)", "S"),
    "ping_interval": ("seconds between WebSocket keepalive pings, 0 = none (default 20)", "S"),
    "ping_timeout": ("seconds a keepalive ping waits for its pong, 0 = forever (default 20)", "S"),
    "max_connections_per_client": (
        "most WebSocket connections from one IP address (default 64; every local process "
        "is one client)",
        "N",
    ),
    "max_sessions_per_client": (
        "most sessions opened from one IP address (default 8; every local process is one client)",
        "N",
    ),
    "ws_request_rate": (
        "messages per second a connection may send; beyond, it is read slower (default 5000)",
        "N",
    ),
    "ws_request_burst": ("messages a connection may send at once above the rate (5000)", "N"),
    "ws_refused_rate": (
        "refused messages per second a connection may send before it is closed (default 20)",
        "N",
    ),
    "ws_refused_burst": (
        "refused messages a connection may send at once above that rate (default 200)",
        "N",
    ),
    "realtime_cores": (
        "cores realtime sessions may keep busy together; an open beyond is refused, 0 = all "
        "but one (default 0)",
        "N",
    ),
    "realtime_subject_ms": (
        "CPU ms per subject per frame assumed for a new session until one of its labeler "
        "is measured (default 1.5)",
        "MS",
    ),
}


def _make_settings() -> tuple[Setting, ...]:
    out = []
    for f in dataclasses.fields(ServerConfig):
        default = f.default
        parse: Callable[[str], Any]
        kind: type
        if f.name == "osc_profile":
            kind, parse = int, _parse_profile
        elif f.name in ("osc_targets", "allowed_origins"):
            kind, parse = tuple, _parse_targets
        elif isinstance(default, bool):
            kind, parse = bool, _parse_bool
        elif isinstance(default, int):
            kind, parse = int, int
        elif isinstance(default, float):
            kind, parse = float, float
        else:
            kind, parse = str, str
        help_text, metavar = _HELP[f.name]
        out.append(Setting(f.name, kind, parse, help_text, metavar))
    return tuple(out)


#: Every setting of :class:`ServerConfig`, in field order.
SETTINGS: tuple[Setting, ...] = _make_settings()
_BY_NAME = {s.name: s for s in SETTINGS}


def _from_text(setting: Setting, text: str, source: str) -> Any:
    try:
        return setting.parse(text)
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"{source}: bad value {text!r} for {setting.name}: {exc}") from exc


def _from_toml_value(setting: Setting, value: object, source: str) -> Any:
    if isinstance(value, str) and setting.kind is not str:
        return _from_text(setting, value, source)
    if setting.kind is tuple:
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            return tuple(value)
    elif setting.kind is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif setting.kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(value, setting.kind):
        return value
    raise ConfigError(f"{source}: {setting.name} must be a {setting.kind.__name__}, got {value!r}")


def load_toml(path: Path) -> dict[str, Any]:
    """Settings from a TOML file: top-level keys or a ``[server]`` table; unknown keys refused."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    table = data.get("server", data)
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [server] must be a table")
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key == "server" and table is data:
            continue
        if key not in _BY_NAME:
            raise ConfigError(f"{path}: unknown setting {key!r}; valid: {', '.join(_BY_NAME)}")
        out[key] = _from_toml_value(_BY_NAME[key], value, str(path))
    return out


def resolve(
    flags: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
    toml_path: str | Path | None = None,
) -> ServerConfig:
    """Merge the sources: ``flags`` (values that are ``None`` count as not given) over ``env``
    (``MOCAPLABEL_*``; default :data:`os.environ`) over the TOML file (``toml_path``, else
    ``$MOCAPLABEL_CONFIG``, else none) over the defaults."""
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    if toml_path is None and env.get(ENV_CONFIG):
        toml_path = env[ENV_CONFIG]
    if toml_path is not None:
        values.update(load_toml(Path(toml_path)))
    for setting in SETTINGS:
        if setting.env in env:
            values[setting.name] = _from_text(setting, env[setting.env], setting.env)
    for name, value in (flags or {}).items():
        if value is None:
            continue
        if name not in _BY_NAME:
            raise ConfigError(f"unknown setting {name!r}")
        values[name] = (
            _from_text(_BY_NAME[name], value, name)
            if isinstance(value, str) and (_BY_NAME[name].kind is not str)
            else value
        )
    for name in ("osc_targets", "allowed_origins"):
        if isinstance(values.get(name), list):
            values[name] = tuple(values[name])
    return ServerConfig(**values)
