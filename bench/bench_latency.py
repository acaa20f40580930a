"""End-to-end latency of the streaming server: frame sent → labeled frame received, over loopback.

A real ``mocaplabel serve`` process (started here on free ports) labels a synthetic scene
(``mocaplabel.sim.presets.synthetic_scene``, 5 subjects of 45 markers by default, 120 Hz, default
degradation) streamed in real time — each frame sent at its capture time — in ``realtime`` mode,
as a capture system would. The client here sends every frame (over UDP, then in a second session
over WebSocket) and subscribes over WebSocket (msgpack); the latency of a frame is the client's
:func:`time.perf_counter` from just before the send to the arrival of its labeled frame. A third
session gets its frames through the QTM adapter: the test QTM RT server
(``tests/sources/qtm_rt_server.py``) streams them over TCP in real time, ``ingest`` (the real
``qtm-rt`` client, in this process) forwards them over UDP; its latency runs from QTM's write of
the packet, so the difference to the ``udp`` row is what the adapter adds. A fourth does the
same through the NatNet adapter (``tests/sources/natnet_server.py``, unicast UDP). The
frames of the labeler's bootstrap (closest-point tracking and the training call) are reported
apart from the frames after training. The server's own view (receive → publish, its ``stats``)
and the frames it skipped because the labeler was behind are reported too.

From the repository root: ``python bench/bench_latency.py [--subjects 5] [--frames 1200]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import socket
import sys
import time
from collections.abc import AsyncIterator, Sequence
from typing import Any

import numpy as np

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    Close,
    Frame,
    GetStats,
    LabeledFrame,
    Open,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene

SUBJECTS = 5
N_FRAMES = 1200
RATE = 120.0
TRAIN_FRAMES = 50
TIMEOUT_S = 120.0
#: The online labeler (the product), and the closest-point baseline, whose labeling is so cheap
#: that its latency is mostly the server's own cost (transport, scheduling, encoding).
LABELERS = ("online", "closest-point")


@contextlib.asynccontextmanager
async def serve() -> AsyncIterator[tuple[int, int]]:
    """A ``mocaplabel serve`` process on free loopback ports: yields (udp_port, ws_port)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "mocaplabel",
        "serve",
        "--udp-port",
        "0",
        "--ws-port",
        "0",
        "--stats-interval",
        "0",
        stdout=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT_S)).decode()
        found = re.search(r"UDP [\d.]+:(\d+), WebSocket ws://[\d.]+:(\d+)", line)
        if found is None:
            raise RuntimeError(f"unexpected start-up line from mocaplabel serve: {line!r}")
        yield int(found.group(1)), int(found.group(2))
    finally:
        if proc.returncode is None:
            proc.terminate()
            await asyncio.wait_for(proc.wait(), TIMEOUT_S)


async def run_session(
    scene: Scene, transport: str, labeler: str, udp_port: int, ws_port: int, frames: int
) -> dict[str, Any]:
    """Stream ``frames`` frames in real time; latencies (ms) of the frames that came back."""
    from websockets.asyncio.client import connect

    name = f"bench-{transport}-{labeler}"
    sent: dict[int, float] = {}
    back: dict[int, float] = {}
    async with connect(f"ws://127.0.0.1:{ws_port}", max_size=None) as ws:

        async def request(msg: Any, kind: type) -> Any:
            await ws.send(codec.encode(msg))
            data = await asyncio.wait_for(ws.recv(), TIMEOUT_S)
            reply = codec.decode_json(data) if isinstance(data, str) else codec.decode(data)
            if not isinstance(reply, kind):
                raise RuntimeError(f"expected {kind.__name__}, got {reply!r}")
            return reply

        await request(
            Open(
                name,
                scene.rate,
                mode="realtime",
                labels=scene.labels,
                first_points=scene.first_frame().astype(np.float32),
                train_frames=TRAIN_FRAMES,
                labeler=labeler,
            ),
            Opened,
        )
        await request(Subscribe(name), Subscribed)
        payloads = [
            codec.encode(
                Frame(
                    name,
                    t,
                    scene.frame(t).astype(np.float32),
                    source_frame=t,
                    source_time_us=int(t * 1e6 / scene.rate),
                )
            )
            for t in range(1, frames + 1)
        ]
        done = asyncio.Event()
        stats_box: list[Stats] = []

        async def receive() -> None:
            while True:
                data = await ws.recv()
                now = time.perf_counter()
                msg = codec.decode(data) if isinstance(data, bytes) else codec.decode_json(data)
                if isinstance(msg, LabeledFrame):
                    t = msg.source_frame  # = seq, except through QTM (ingest numbers from 0)
                    back[t] = now
                    if t == frames:
                        done.set()
                elif isinstance(msg, Stats):
                    stats_box.append(msg)

        receiver = asyncio.create_task(receive())
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.perf_counter() + 0.05
        try:
            if transport == "qtm":
                await _through_qtm(scene, name, udp_port, ws_port, frames, sent)
            elif transport == "natnet":
                await _through_natnet(scene, name, udp_port, ws_port, frames, sent)
            direct = transport in ("udp", "websocket")
            for t, payload in enumerate(payloads if direct else (), start=1):
                delay = t0 + (t - 1) / scene.rate - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                sent[t] = time.perf_counter()
                if transport == "udp":
                    udp.sendto(payload, ("127.0.0.1", udp_port))
                else:
                    await ws.send(payload)
            await asyncio.wait_for(done.wait(), TIMEOUT_S)
            await ws.send(codec.encode(GetStats(name)))
            while not stats_box:
                await asyncio.sleep(0.01)
            await ws.send(codec.encode(Close(name)))
        finally:
            receiver.cancel()
            udp.close()
    seqs = sorted(back)
    lat = np.array([(back[s] - sent[s]) * 1e3 for s in seqs])
    trained = np.array([s > TRAIN_FRAMES for s in seqs])
    return {
        "transport": transport,
        "labeler": labeler,
        "sent": frames,
        "received": len(seqs),
        "all": lat,
        "trained": lat[trained],
        "boot": lat[~trained],
        "stats": dict(stats_box[0].values),
    }


async def _through_qtm(
    scene: Scene, name: str, udp_port: int, ws_port: int, frames: int, sent: dict[int, float]
) -> None:
    """Frames 1..``frames`` from a test QTM RT server, paced at the scene's rate, through the
    QTM adapter and ``ingest`` (over UDP); ``sent[t]``: when QTM wrote frame t."""
    from tests.sources.qtm_rt_server import QtmRtServer, SourceFrames

    from mocaplabel.client.ingest import run_ingest
    from mocaplabel.sources import Backoff
    from mocaplabel.sources.qtm import QtmSource

    pts = [scene.frame(t).astype(np.float32) for t in range(1, frames + 1)]
    stream = SourceFrames(
        pts,
        [np.arange(len(p), dtype=np.int32) for p in pts],
        list(range(1, frames + 1)),
        [int(t * 1e6 / scene.rate) for t in range(1, frames + 1)],
    )
    async with QtmRtServer(stream, rate=scene.rate, pace_hz=scene.rate, hang_up=True) as qtm:
        source = QtmSource("127.0.0.1", qtm.port, backoff=Backoff(give_up_s=0.2))
        await run_ingest(source, f"ws://127.0.0.1:{ws_port}", name, udp=f"127.0.0.1:{udp_port}")
    sent.update({i + 1: at for i, at in qtm.sent_at.items()})


async def _through_natnet(
    scene: Scene, name: str, udp_port: int, ws_port: int, frames: int, sent: dict[int, float]
) -> None:
    """As :func:`_through_qtm`, from a test NatNet server (unicast UDP, NatNet 4.1, mm)."""
    from tests.sources.natnet_server import NatNetServer

    from mocaplabel.client.ingest import run_ingest
    from mocaplabel.sources import Backoff
    from mocaplabel.sources.natnet import NatNetSource

    pts = [scene.frame(t).astype(np.float32) for t in range(1, frames + 1)]
    times = [t / scene.rate for t in range(1, frames + 1)]
    numbers = list(range(1, frames + 1))
    async with NatNetServer(pts, numbers, times, pace_hz=scene.rate, hang_up=True) as motive:
        source = NatNetSource(
            "127.0.0.1",
            "127.0.0.1",
            command_port=motive.port,
            units="mm",
            silence_s=0.3,
            timeout=1.0,
            backoff=Backoff(give_up_s=0.2),
        )
        await run_ingest(source, f"ws://127.0.0.1:{ws_port}", name, udp=f"127.0.0.1:{udp_port}")
    sent.update({i + 1: at for i, at in motive.sent_at.items()})


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    return ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in (header, *rows)]


def measure(subjects: int, frames: int, labelers: Sequence[str] = LABELERS) -> str:
    scene = synthetic_scene(subjects, n_frames=max(frames + 1, 600), rate=RATE, seed=0)

    async def both() -> list[dict[str, Any]]:
        async with serve() as (udp_port, ws_port):
            return [
                await run_session(scene, transport, labeler, udp_port, ws_port, frames)
                for labeler in labelers
                for transport in ("udp", "websocket", "qtm", "natnet")
            ]

    results = asyncio.run(both())
    header = (
        "labeler",
        "ingest",
        "frames",
        "labeled back",
        "skipped",
        "p50 ms",
        "p99 ms",
        "max ms",
        "server p50 ms",
        "server p99 ms",
        "labeling p50/p99/max ms",
        "boot p50 ms",
    )
    rows = []
    for r in results:
        tr = r["trained"]
        st = r["stats"]
        rows.append(
            (
                r["labeler"],
                r["transport"],
                str(r["sent"]),
                str(r["received"]),
                str(st.get("frames_skipped", "?")),
                f"{np.percentile(tr, 50):.2f}",
                f"{np.percentile(tr, 99):.2f}",
                f"{tr.max():.2f}",
                f"{st.get('latency_p50_ms', float('nan')):.2f}",
                f"{st.get('latency_p99_ms', float('nan')):.2f}",
                f"{st.get('labeling_p50_ms', float('nan')):.2f}/"
                f"{st.get('labeling_p99_ms', float('nan')):.2f}/"
                f"{st.get('labeling_max_ms', float('nan')):.0f}",
                f"{np.percentile(r['boot'], 50):.2f}" if r["boot"].size else "-",
            )
        )
    lines = _table(header, rows)
    lines += [
        "",
        f"{subjects} subjects x {scene.n_markers // subjects} markers "
        f"(~{scene.n_points[:frames].mean():.0f} points/frame), {frames} frames paced at "
        f"{RATE:g} Hz, realtime mode, one mocaplabel serve process, loopback;",
        f"p50/p99/max: client send -> labeled frame received (WebSocket msgpack), frames after "
        f"the {TRAIN_FRAMES}-frame bootstrap; server p50/p99: its receive -> publish (all frames);",
        "labeling: the worker's time in label() alone, frames it labeled (server stats); "
        "skipped: frames the server",
        "dropped because the labeler was still busy (realtime mode); ingest qtm / natnet: QTM's RT "
        "protocol / Motive's NatNet (test servers) -> the adapter and ingest -> UDP, timed from "
        "the capture system's send.",
    ]
    return "\n".join(lines)


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="bench_latency", description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=SUBJECTS)
    ap.add_argument("--frames", type=int, default=N_FRAMES)
    ap.add_argument("--labelers", nargs="+", default=list(LABELERS), metavar="NAME")
    args = ap.parse_args(list(argv))
    if args.frames <= TRAIN_FRAMES + 10 or args.subjects < 1:
        ap.error(f"need --frames > {TRAIN_FRAMES + 10} and --subjects >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> str:
    """The latency report (``argv``: options, or none for the defaults)."""
    args = _parse(argv or [])
    return measure(args.subjects, args.frames, args.labelers)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
