"""Resource-exhaustion attacks on a real ``mocaplabel serve`` over loopback (issue 26, items
6-8): what one hostile client costs the server and the others.

Each attack runs against a fresh server process on free ports:

- **buffering**: a client opens a session and at once sends a ``describe`` of it, which waits
  (the connection's handler with it) until the session's worker has started, seconds; meanwhile
  it sends 64 messages of just under twice ``max_message_bytes`` (8 MiB by default). Reported:
  the server process's resident memory (``psutil``) before, at its peak, once the messages are
  answered, and 3 s after the client has gone; how many big messages the server took in while
  the handler waited (their sends finished before the ``description`` came).
- **flood**: a healthy realtime session (synthetic scene, 3 people at 120 Hz, sent over UDP in
  real time, labeled frames received over WebSocket) for 5 s alone, then 10 s while a client
  sends malformed messages over WebSocket as fast as it can, connecting again whenever it is
  closed. Reported: labeled frames per second and the longest gap between two labeled frames,
  alone and under the flood; the server's log lines during the flood; the flood's messages
  (sent, and answered by the server) and connections; the CPU seconds the server process and
  the flooder spent during the flood (on a machine of few cores the flooder's own CPU slows the
  labeling too, whatever the server does).
- **slots**: the three ways of holding slots forever: idle connections up to the limit, then
  a new client; subscribers that never read up to ``max_subscribers`` on a session being fed,
  then a new subscriber; sessions opened and left (``max_sessions`` 4 for both, to spare the
  memory of 16 workers), then a new ``open``. Reported: whether the newcomer got in within
  ``--patience`` seconds. The timeouts are set short for this run (``MOCAPLABEL_*`` variables;
  a server that has no such setting ignores them).

``--server-src DIR`` runs the server from another source tree (``PYTHONPATH=DIR``), e.g. an
older commit's ``src`` (``git archive d4cc748 src | tar -x -C /tmp/before``), so the same
attacks measure before and after. From the repository root:
``python bench/bench_attacks.py [--attack buffering,flood,slots] [--server-src DIR]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import re
import socket
import sys
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import psutil
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from mocaplabel.protocol import codec
from mocaplabel.protocol.messages import (
    Describe,
    Description,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    Message,
    Open,
    Opened,
    Stats,
    Subscribe,
    Subscribed,
)
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene

TIMEOUT_S = 120.0
MIB = 1024 * 1024
#: Short timeouts for the slots attack (seconds), as MOCAPLABEL_* variables.
SHORT = {"IDLE_TIMEOUT": "2", "SEND_TIMEOUT": "2", "ABANDONED_TIMEOUT": "2", "MAX_SESSIONS": "4"}


# ---------------------------------------------------------------------- server ----------------
@dataclass
class Served:
    """A running ``mocaplabel serve``: its process, ports, and the log lines it wrote."""

    proc: asyncio.subprocess.Process
    udp_port: int
    ws_port: int
    log_times: list[float] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.ws_port}"

    def rss_mb(self) -> float:
        return psutil.Process(self.proc.pid).memory_info().rss / MIB

    def lines_between(self, start: float, end: float) -> int:
        return sum(start <= t < end for t in self.log_times)


@contextlib.asynccontextmanager
async def serve(src: str | None, env: dict[str, str] | None = None) -> AsyncIterator[Served]:
    """A server process on free loopback ports (from ``src`` when given)."""
    environ = dict(os.environ, MOCAPLABEL_STANDBY_WORKER="false", **(env or {}))
    if src:
        environ["PYTHONPATH"] = src
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", "serve", "--udp-port", "0", "--ws-port", "0",
        "--stats-interval", "0",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, env=environ,
        start_new_session=True,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT_S)).decode()
    found = re.search(r"UDP [\d.]+:(\d+), WebSocket ws://[\d.]+:(\d+)", line)
    if found is None:
        raise RuntimeError(f"unexpected start-up line from mocaplabel serve: {line!r}")
    served = Served(proc, int(found.group(1)), int(found.group(2)))
    stderr = proc.stderr

    async def count_lines() -> None:
        while await stderr.readline():
            served.log_times.append(time.monotonic())

    counting = asyncio.ensure_future(count_lines())
    try:
        yield served
    finally:
        if proc.returncode is None:
            proc.terminate()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proc.wait(), 30)
            if proc.returncode is None:
                os.killpg(proc.pid, 9)
                await proc.wait()
        counting.cancel()


def decode(data: str | bytes) -> Message:
    return codec.decode_json(data) if isinstance(data, str) else codec.decode(data)


async def request(ws: ClientConnection, msg: Message, kind: type) -> Any:
    await ws.send(codec.encode(msg))
    reply = decode(await asyncio.wait_for(ws.recv(), TIMEOUT_S))
    if not isinstance(reply, kind):
        raise RuntimeError(f"expected {kind.__name__}, got {reply!r}")
    return reply


def open_msg(scene: Scene, name: str, mode: str, labeler: str = "online") -> Open:
    return Open(
        name,
        scene.rate,
        mode=mode,  # type: ignore[arg-type]
        labels=scene.labels,
        first_points=scene.first_frame().astype(np.float32),
        train_frames=50,
        labeler=labeler,
    )


async def not_reading(url: str, port: int) -> ClientConnection:
    """A client that reads nothing: a small receive buffer, its library's queue one frame."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.setblocking(False)
    return await connect(url, sock=sock, max_queue=1, max_size=None)


# ---------------------------------------------------------------------- buffering -------------
async def buffering(src: str | None, big: int) -> dict[str, Any]:
    scene = synthetic_scene(2, n_frames=240, seed=3)
    async with serve(src) as served:
        await asyncio.sleep(1.0)
        before = served.rss_mb()
        peak = before
        started = time.monotonic()
        async with connect(served.url, max_size=None) as ws:
            # The describe waits until the session's worker has started (seconds): meanwhile
            # the connection's handler is blocked, and the big messages come.
            await ws.send(codec.encode(open_msg(scene, "slow", "lossless")))
            await ws.send(codec.encode(Describe("slow")))
            answered: list[float] = []

            async def read() -> None:
                with contextlib.suppress(ConnectionClosed):
                    async for data in ws:
                        if isinstance(decode(data), Description):
                            answered.append(time.monotonic())

            reading = asyncio.ensure_future(read())
            payload = b"\x80" * (8 * MIB - 64)
            sent: list[float] = []
            for _ in range(big):
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(ws.send(payload), TIMEOUT_S)
                sent.append(time.monotonic())
                peak = max(peak, served.rss_mb())
            while not answered:
                await asyncio.sleep(0.1)
                peak = max(peak, served.rss_mb())
            await asyncio.sleep(2.0)  # the big messages are answered (TOO_LARGE)
            handled = served.rss_mb()
            reading.cancel()
        taken = sum(t < answered[0] for t in sent)
        await asyncio.sleep(3.0)
        after = served.rss_mb()
        return {
            "rss before MB": before,
            "rss peak MB": peak,
            "peak - before MB": peak - before,
            "once handled MB": handled - before,
            "3 s after it left MB": after - before,
            "8 MiB messages taken while it waited": taken,
            "seconds it waited": answered[0] - started,
        }


# ---------------------------------------------------------------------- flood -----------------
async def flood(src: str | None, alone_s: float, flood_s: float) -> dict[str, Any]:
    scene = synthetic_scene(3, n_frames=round((alone_s + flood_s + 4) * 120), seed=0)
    name = "healthy"
    async with serve(src) as served, connect(served.url, max_size=None) as ws:
        await request(ws, open_msg(scene, name, "realtime"), Opened)
        await request(ws, Subscribe(name), Subscribed)
        arrivals: list[float] = []

        async def receive() -> None:
            with contextlib.suppress(ConnectionClosed):
                async for data in ws:
                    if isinstance(decode(data), LabeledFrame):
                        arrivals.append(time.monotonic())

        receiving = asyncio.ensure_future(receive())
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        start = time.monotonic()
        flood_at = start + 2.0 + alone_s  # 2 s for the labeler's training
        end = flood_at + flood_s
        counts: dict[str, Any] = {"messages": 0, "connections": 0}
        cpu: dict[str, float] = {}
        flooding = asyncio.ensure_future(_flood_until(served, flood_at, end, counts, cpu))
        for t in range(scene.n_frames):
            due = start + t / scene.rate
            now = time.monotonic()
            if now >= end:
                break
            if due > now:
                await asyncio.sleep(due - now)
            frame = Frame(name, t, scene.frame(t).astype(np.float32), source_frame=t)
            sock.sendto(codec.encode(frame), ("127.0.0.1", served.udp_port))
        await flooding
        await asyncio.sleep(0.5)
        receiving.cancel()
        sock.close()
        async with connect(served.url, max_size=None) as other:
            stats = (await request(other, GetStats(), Stats)).values
        alone = [a for a in arrivals if start + 2.0 <= a < flood_at]
        under = [a for a in arrivals if flood_at <= a < end]
        return {
            "fps alone": len(alone) / alone_s,
            "fps under flood": len(under) / flood_s,
            "longest gap alone ms": _longest_gap(alone, start + 2.0, flood_at),
            "longest gap under flood ms": _longest_gap(under, flood_at, end),
            "log lines during flood": served.lines_between(flood_at, end + 0.5),
            "flood messages sent": counts["messages"],
            "flood messages the server answered": int(stats["ws_rejected"]),
            "flood connections": counts["connections"],
            "server CPU s during flood": cpu["server"],
            "flooder CPU s": cpu["flooder"],
        }


def _longest_gap(times: list[float], start: float, end: float) -> float:
    edges = [start, *times, end]
    return 1e3 * max(b - a for a, b in itertools.pairwise(edges))


async def _flood_until(
    served: Served, start: float, end: float, counts: dict[str, Any], cpu: dict[str, float]
) -> None:
    """The flood, from a process of its own (so it does not slow this one's pacing); the CPU
    seconds the server and the flooder spent meanwhile."""
    await asyncio.sleep(max(0.0, start - time.monotonic()))
    server = psutil.Process(served.proc.pid)
    before = sum(server.cpu_times()[:2])
    child = await asyncio.create_subprocess_exec(
        sys.executable, __file__, "--flood-child", served.url, str(end - time.monotonic()),
        stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, _ = await child.communicate()
    cpu["server"] = sum(server.cpu_times()[:2]) - before
    counts.update(json.loads(out.decode().strip().splitlines()[-1]))
    cpu["flooder"] = counts.pop("cpu_s")


async def flood_child(url: str, seconds: float) -> dict[str, float]:
    """Send malformed messages as fast as possible for ``seconds``, reading (and dropping) the
    replies, connecting again whenever the server closes the connection."""
    end = time.monotonic() + seconds
    counts: dict[str, float] = {"messages": 0, "connections": 0}
    junk = b"\xc1 not msgpack"
    while time.monotonic() < end:
        try:
            async with connect(url, max_size=None, open_timeout=5) as ws:
                counts["connections"] += 1

                async def drain(ws: ClientConnection = ws) -> None:
                    with contextlib.suppress(ConnectionClosed):
                        async for _ in ws:
                            pass

                reading = asyncio.ensure_future(drain())
                try:
                    while time.monotonic() < end:
                        await ws.send(junk)
                        counts["messages"] += 1
                        if counts["messages"] % 64 == 0:
                            await asyncio.sleep(0)  # let the reader run
                finally:
                    reading.cancel()
        except (ConnectionClosed, InvalidHandshake, OSError, TimeoutError):
            await asyncio.sleep(0)
    return {**counts, "cpu_s": time.process_time()}


# ---------------------------------------------------------------------- slots -----------------
async def slots(src: str | None, patience: float) -> dict[str, Any]:
    scene = synthetic_scene(2, n_frames=240, seed=3)
    out: dict[str, Any] = {}
    async with serve(src, {f"MOCAPLABEL_{k}": v for k, v in SHORT.items()}) as served:
        out.update(await _idle(served, patience))
        out.update(await _subscribers(served, scene, patience))
        out.update(await _abandoned(served, scene, patience))
    return out


async def _admitted(url: str) -> bool:
    """Whether a new client gets a ``stats`` reply."""
    try:
        async with connect(url, max_size=None, open_timeout=10) as ws:
            await ws.send(codec.encode(GetStats()))
            return isinstance(decode(await asyncio.wait_for(ws.recv(), 10)), Stats)
    except (ConnectionClosed, InvalidHandshake, OSError, TimeoutError):
        return False


async def _within(patience: float, attempt: Any) -> str:
    start = time.monotonic()
    while time.monotonic() - start < patience:
        if await attempt():
            return f"yes, {time.monotonic() - start:.1f} s"
        await asyncio.sleep(0.5)
    return "no"


async def _idle(served: Served, patience: float) -> dict[str, Any]:
    held: list[ClientConnection] = []
    for _ in range(128):
        try:
            ws = await connect(served.url, max_size=None)
        except (InvalidHandshake, OSError):
            break
        held.append(ws)
    await asyncio.sleep(0.5)
    open_now = sum(1 for ws in held if ws.state.name == "OPEN")
    got_in = await _within(patience, lambda: _admitted(served.url))
    for ws in held:
        ws.transport.abort()
    return {"idle connections held": open_now, "new client admitted": got_in}


async def _subscribers(served: Served, scene: Scene, patience: float) -> dict[str, Any]:
    name = "fed"
    async with connect(served.url, max_size=None) as feed:
        await request(feed, open_msg(scene, name, "realtime", "closest-point"), Opened)
        stuck = []
        for _ in range(32):
            ws = await not_reading(served.url, served.ws_port)
            await ws.send(codec.encode_json(Subscribe(name, format="json")))
            stuck.append(ws)
        stop = asyncio.Event()

        async def feeding() -> None:
            t = 0
            while not stop.is_set():
                t += 1
                frame = Frame(name, t, scene.frame(t % scene.n_frames).astype(np.float32))
                await feed.send(codec.encode(frame))
                await asyncio.sleep(1 / 240)

        fed = asyncio.ensure_future(feeding())

        async def subscribe() -> bool:
            async with connect(served.url, max_size=None) as ws:
                await ws.send(codec.encode(Subscribe(name)))
                while True:
                    reply = decode(await asyncio.wait_for(ws.recv(), 10))
                    if isinstance(reply, Subscribed | Error):
                        return isinstance(reply, Subscribed)

        await asyncio.sleep(1.0)
        got_in = await _within(patience, subscribe)
        stop.set()
        await fed
        for ws in stuck:
            ws.transport.abort()
    return {"new subscriber admitted": got_in}


async def _abandoned(served: Served, scene: Scene, patience: float) -> dict[str, Any]:
    opened = 0
    for i in range(4):
        async with connect(served.url, max_size=None) as ws:
            reply = await request(ws, open_msg(scene, f"left{i}", "lossless"), object)
            opened += isinstance(reply, Opened)

    async def opens() -> bool:
        async with connect(served.url, max_size=None) as ws:
            reply = await request(ws, open_msg(scene, "newcomer", "lossless"), object)
            return isinstance(reply, Opened)

    return {"sessions left open": opened, "new open admitted": await _within(patience, opens)}


# ---------------------------------------------------------------------- report ----------------
def _table(title: str, values: dict[str, Any]) -> str:
    width = max(len(k) for k in values)
    rows = [
        f"  {k:<{width}}  {v:.1f}" if isinstance(v, float) else f"  {k:<{width}}  {v}"
        for k, v in values.items()
    ]
    return "\n".join([title, *rows])


async def run(args: argparse.Namespace) -> str:
    src = args.server_src
    where = f"server from {src}" if src else "server from this tree"
    parts = [f"mocaplabel serve under attack ({where}, {psutil.cpu_count()} cores)"]
    attacks = args.attack.split(",")
    if "buffering" in attacks:
        result = await buffering(src, 64)
        parts.append(_table("buffering (a connection whose handler waits):", result))
    if "flood" in attacks:
        result = await flood(src, args.alone, args.flood)
        parts.append(_table("flood (malformed WebSocket messages, reconnecting):", result))
    if "slots" in attacks:
        parts.append(_table("slots held (short timeouts):", await slots(src, args.patience)))
    return "\n\n".join(parts)


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(prog="bench_attacks", description=__doc__.split("\n")[0])
    parser.add_argument("--attack", default="buffering,flood,slots")
    parser.add_argument("--server-src", default=None, help="PYTHONPATH of the server")
    parser.add_argument("--alone", type=float, default=5.0, help="seconds without the flood")
    parser.add_argument("--flood", type=float, default=10.0, help="seconds of flood")
    parser.add_argument("--patience", type=float, default=8.0, help="seconds a newcomer tries")
    return asyncio.run(run(parser.parse_args(argv or [])))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--flood-child"]:
        print(json.dumps(asyncio.run(flood_child(sys.argv[2], float(sys.argv[3])))))
    else:
        print(main(sys.argv[1:]))
