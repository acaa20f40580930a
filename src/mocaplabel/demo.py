"""The one-command live demo: a server, a synthetic scene streamed to it, a live status line.

:func:`run_demo` starts a :class:`~mocaplabel.server.app.Server` in this process on
127.0.0.1, builds :func:`~mocaplabel.sim.presets.synthetic_scene` (five interacting people by
default), streams it in real time over UDP through :func:`mocaplabel.client.replay.run_replay`
(looping, tracking reset at each pass), subscribes over WebSocket and scores every labeled
frame against the scene's truth. It says where to subscribe (WebSocket URL, OSC target and
preset, Unity and Unreal hints), shows frames per second, accuracy, latency, skipped and dropped
frames, and ends on Ctrl-C or after ``duration`` seconds with a summary.

This module is the one place that imports both the server and the client (docs/design.md §2: the
client never imports the server); it sits beside ``cli``, which may import both.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from mocaplabel.client.replay import format_status, plan_from_scene, run_replay
from mocaplabel.core.registry import DEMO, labeler_names
from mocaplabel.errors import ConfigError
from mocaplabel.server.app import Server
from mocaplabel.server.config import GENERATE_TOKEN, OSC_PROFILES, ServerConfig

log = logging.getLogger("mocaplabel.demo")

#: Session name of the demo stream (OSC addresses are /mocap/demo/<subject>/<marker>).
SESSION = "demo"
#: Longest synthetic scene built (seconds); longer demos loop over it.
MAX_SCENE_SECONDS = 30.0
#: Shortest scene (seconds): the subjects stay apart for the labeler's first frames.
MIN_SCENE_SECONDS = 4.0


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs. ``rate`` Hz of the capture; ``duration`` seconds of streaming (None:
    until stopped); ``ws_port`` / ``udp_port`` of the server (0 = any free port); ``osc``
    ``host:port`` target of the OSC output (None: no OSC) with ``osc_preset`` and
    ``osc_profile`` (``oscjack``: 4,096-byte datagrams for Unity's OscJack); ``labeler`` the
    session's (a registered name); ``token`` the
    server's token ("": none, as a loopback server allows; ``"generate"``: a random one, which
    the demo prints); the demo's own client presents it."""

    subjects: int = 5
    rate: float = 120.0
    duration: float | None = None
    seed: int = 0
    ws_port: int = 7601
    udp_port: int = 7600
    osc: str | None = "127.0.0.1:9000"
    osc_preset: str = "unity"
    osc_profile: str = "oscjack"
    token: str = field(default="", repr=False)
    labeler: str = DEMO

    def __post_init__(self) -> None:
        if self.labeler not in labeler_names():
            raise ConfigError(
                f"--labeler must be one of {', '.join(labeler_names())}, got {self.labeler!r}"
            )
        if self.subjects < 1:
            raise ConfigError(f"--subjects must be at least 1, got {self.subjects}")
        if not (self.rate > 0 and math.isfinite(self.rate)) or self.rate > 1000:
            raise ConfigError(f"--rate must be in (0, 1000] Hz, got {self.rate}")
        if self.duration is not None and not (self.duration > 0 and math.isfinite(self.duration)):
            raise ConfigError(
                f"--duration must be a positive number of seconds, got {self.duration}"
            )


@dataclass(frozen=True)
class DemoSummary:
    """How the demo went (see :class:`mocaplabel.client.replay.ReplayReport` for the fields)."""

    subjects: int
    rate: float
    seconds: float
    frames_sent: int
    frames_labeled: int
    frames_skipped: int
    frames_dropped: int
    accuracy: float
    real_points: int
    ghost_labeled_rate: float
    latency_p50_ms: float
    latency_p99_ms: float

    def format(self) -> str:
        """The summary table printed at the end."""
        ghosts = (
            f"{100 * self.ghost_labeled_rate:.2f} %"
            if math.isfinite(self.ghost_labeled_rate)
            else "n/a"
        )
        rows = [
            ("people", f"{self.subjects}"),
            ("capture rate", f"{self.rate:g} Hz"),
            ("streamed", f"{self.seconds:.1f} s"),
            ("frames sent", f"{self.frames_sent}"),
            ("frames labeled", f"{self.frames_labeled}"),
            ("frames skipped", f"{self.frames_skipped} (realtime: the newest frame wins)"),
            ("frames dropped", f"{self.frames_dropped}"),
            ("accuracy", f"{100 * self.accuracy:.2f} % of {self.real_points} real points"),
            ("ghosts labeled", ghosts),
            ("latency p50", f"{self.latency_p50_ms:.2f} ms (server receive -> subscriber)"),
            ("latency p99", f"{self.latency_p99_ms:.2f} ms"),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(["mocaplabel demo summary"] + [f"  {k:<{width}}  {v}" for k, v in rows])


def where_to_subscribe(
    ws_url: str, udp_port: int, cfg: DemoConfig, token: str | None = None
) -> str:
    """The lines telling a user where the labeled frames can be received (and, when the demo
    server has a ``token``, that clients need it; a generated one is shown)."""
    lines = [
        f"  WebSocket  {ws_url}  (session {SESSION!r}; python: "
        f"Client.connect({ws_url!r}).subscribe({SESSION!r}), see docs/client.md)",
        f"  frames in  udp://127.0.0.1:{udp_port}  (try: mocaplabel replay FILE.c3d "
        f"--to udp://127.0.0.1:{udp_port} --ws {ws_url})",
    ]
    if token is not None:
        shown = token if cfg.token == GENERATE_TOKEN else "required (the one given)"
        lines.append(
            f"  token      {shown}: WebSocket clients present it (--token or MOCAPLABEL_TOKEN)"
        )
    if cfg.osc:
        port = cfg.osc.rpartition(":")[2]
        lines += [
            f"  OSC        {cfg.osc}, preset {cfg.osc_preset!r}, profile {cfg.osc_profile!r}; "
            f"addresses /mocap/{SESSION}/<subject>/<marker> (f x, f y, f z, i flags)",
            f"  Unity      OscJack: an OSC connection on UDP port {port}, an event receiver per "
            f"address /mocap/{SESSION}/<subject>/<marker>",
            f"  Unreal     OSC plugin: Create OSC Server on 0.0.0.0:{port}, bind "
            f"/mocap/{SESSION}/<subject>/<marker> (for Unreal units: --osc-preset unreal)",
        ]
    return "\n".join(lines)


async def run_demo(
    cfg: DemoConfig,
    *,
    stop: asyncio.Event | None = None,
    emit: Callable[[str], None] = lambda text: None,
    status: Callable[[str], None] | None = None,
) -> DemoSummary:
    """Run the demo (see the module docstring); ``emit`` gets the lines to print, ``status``
    the live status line about once a second."""
    from mocaplabel.sim.presets import synthetic_scene

    stop = stop or asyncio.Event()
    wanted = (cfg.duration or MAX_SCENE_SECONDS) + 1.0
    seconds = min(max(wanted, MIN_SCENE_SECONDS), MAX_SCENE_SECONDS)
    emit(
        f"mocaplabel demo: {cfg.subjects} synthetic people at {cfg.rate:g} Hz"
        + (f" for {cfg.duration:g} s" if cfg.duration else " until Ctrl-C")
    )
    loop = asyncio.get_running_loop()
    emit("loading the labeler's compiled kernels (compiled once after an install: ~30 s) ...")
    await loop.run_in_executor(None, _warm_up)
    scene = await loop.run_in_executor(
        None,
        lambda: synthetic_scene(
            cfg.subjects, n_frames=round(seconds * cfg.rate), rate=cfg.rate, seed=cfg.seed
        ),
    )
    plan = plan_from_scene(
        scene, SESSION, mode="realtime", source="synthetic scene", labeler=cfg.labeler
    )
    server = await _start_server(
        cfg, lambda ws, udp: ServerConfig(
            udp_port=udp,
            ws_port=ws,
            osc_targets=(cfg.osc,) if cfg.osc else (),
            osc_preset=cfg.osc_preset,
            osc_profile=OSC_PROFILES.get(cfg.osc_profile, 4096),
            stats_interval=0.0,
            token=cfg.token,
        ),
        emit,
    )  # fmt: skip
    ws_url = f"ws://127.0.0.1:{server.ws_port}"
    timer: list[asyncio.TimerHandle] = []

    def opened(_client: object) -> None:
        emit(f"labeling {scene.n_markers} markers of {cfg.subjects} people; subscribe at:")
        emit(where_to_subscribe(ws_url, server.udp_port, cfg, server.token))
        emit("Ctrl-C stops." if cfg.duration is None else f"stops after {cfg.duration:g} s.")
        if cfg.duration is not None:
            timer.append(loop.call_later(cfg.duration, stop.set))

    try:
        emit("starting the server and its labeling worker ...")
        report = await run_replay(
            plan,
            ws_url,
            udp=("127.0.0.1", server.udp_port),
            loop=True,
            check=True,
            stop=stop,
            status=(lambda p: status(format_status(p))) if status is not None else None,
            on_open=opened,
            close=False,  # server.stop() drains the session's in-flight frame, then closes it
            token=server.token or "",  # "": none (not $MOCAPLABEL_TOKEN)
        )
    finally:
        for t in timer:
            t.cancel()
        await server.stop("demo finished")
    return DemoSummary(
        subjects=cfg.subjects,
        rate=cfg.rate,
        seconds=report.stream_seconds,
        frames_sent=report.frames_sent,
        frames_labeled=report.frames_labeled,
        frames_skipped=report.frames_skipped,
        frames_dropped=report.frames_dropped,
        accuracy=report.accuracy,
        real_points=report.real_points,
        ghost_labeled_rate=report.ghost_labeled_rate,
        latency_p50_ms=report.latency_p50_ms,
        latency_p99_ms=report.latency_p99_ms,
    )


def _warm_up() -> None:
    """Fill numba's cache here, so that the server's labeling worker loads its kernels from it
    (compiling them there would count against the worker's start timeout)."""
    from mocaplabel.core.labeler.warmup import warm_up

    warm_up()


async def _start_server(
    cfg: DemoConfig, make: Callable[[int, int], ServerConfig], emit: Callable[[str], None]
) -> Server:
    """Start on the configured ports; if they are taken, on free ones (and say so)."""
    server = Server(make(cfg.ws_port, cfg.udp_port))
    try:
        await server.start()
    except OSError as exc:
        if cfg.ws_port == 0 and cfg.udp_port == 0:
            raise
        emit(
            f"ports {cfg.udp_port}/{cfg.ws_port} are busy ({exc.strerror or exc}): using free ones"
        )
        await server.stop()
        server = Server(make(0, 0))
        await server.start()
    return server
