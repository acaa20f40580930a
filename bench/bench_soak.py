"""Soak: a real server carrying several 120 Hz sessions for minutes, with subscribers joining
and leaving and a labeling worker killed every 2 minutes; what it costs, minute by minute.

A ``mocaplabel serve`` process on free loopback ports (OSC output on, to a socket here) gets
``--sessions`` realtime sessions (3 by default, ``online`` labeler, ``--subjects`` synthetic
people each: ``mocaplabel.sim.presets.synthetic_scene``, seeded per session, played forwards
then backwards so the motion never jumps). Each session's frames go over UDP, paced in real
time at 120 Hz from the scene, for ``--minutes`` (10 by default). Meanwhile:

- one subscriber per session (msgpack, with events) stays for the whole run and accounts for
  every frame: labeled, reported skipped (the ``skipped`` of the next labeled frame), or lost
  (sent, never labeled nor reported skipped);
- other subscribers come and go: every few seconds (seeded) a new connection subscribes to a
  session (msgpack or JSON), reads for 5-40 s, and unsubscribes then disconnects;
- every ``--kill-every`` minutes (2; the first at half that) one session's labeling worker, in
  turn, is killed with SIGKILL (its pid from the session's ``stats``); the server restarts it
  and the subscribers get a ``restarted`` event;
- OSC datagrams to this process are counted (``/mocap/<session>/frame/end``: frames sent).

Per minute (frames counted by the minute they were sent): the server's RSS and each session's
worker RSS (``/proc``; MB), the whole process tree's, the 1-minute load average, frames sent,
labeled, skipped, lost, and lost that a ``restarted`` event reported, send → labeled latency
p50/p99/max (the subscriber's arrival time of the labeled frame, less the time just before
its datagram was sent; ms), how late the sender here was (p99, ms: above a few ms the numbers
measure this process's share of the CPU too), the ``restarted`` events and the
subscribers that joined and left. Frames still in flight at the end are given 5 s.

From the repository root: ``python bench/bench_soak.py [--minutes 10] [--sessions 3]``
(``python -m bench soak`` runs the defaults: about 11 minutes).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import random
import re
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from mocaplabel.client import AsyncClient
from mocaplabel.client.session import Subscription, now_us
from mocaplabel.errors import ClientError
from mocaplabel.protocol.messages import Restarted
from mocaplabel.sim.presets import synthetic_scene
from mocaplabel.sim.scene import Scene

RATE = 120.0
SCENE_FRAMES = 2400  # 20 s, played forwards then backwards
TIMEOUT_S = 120.0
DRAIN_S = 5.0
CHURN_EVERY_S = (2.0, 8.0)  # a new subscriber joins after a pause in this range
CHURN_STAY_S = (5.0, 40.0)  # and reads for this long


# ------------------------------------------------------------------ the server ----------------
@dataclass
class Server:
    pid: int
    ws_url: str
    udp: tuple[str, int]


@contextlib.asynccontextmanager
async def serve(osc_port: int, restarts: int) -> AsyncIterator[Server]:
    """A ``mocaplabel serve`` process on free loopback ports, OSC to ``osc_port``."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocaplabel", "serve", "--udp-port", "0", "--ws-port", "0",
        "--stats-interval", "0", "--worker-restarts", str(restarts),
        "--osc-targets", f"127.0.0.1:{osc_port}",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT_S)).decode()
        ws = re.search(r"WebSocket (ws://[\d.]+:\d+)", line)
        udp = re.search(r"UDP ([\d.]+):(\d+)", line)
        if ws is None or udp is None:
            raise RuntimeError(f"unexpected start-up line from mocaplabel serve: {line!r}")
        yield Server(proc.pid, ws.group(1), (udp.group(1), int(udp.group(2))))
    finally:
        if proc.returncode is None:
            proc.terminate()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proc.wait(), 30.0)
        if proc.returncode is None:
            proc.kill()


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` (MB; NaN when it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (``/proc/PID/task/*/children``)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        with contextlib.suppress(OSError):
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
    return out


# ------------------------------------------------------------------ accounting ----------------
@dataclass
class Account:
    """One session's frames, by sequence number (seq = frame index, from 1)."""

    name: str
    sent_us: list[int] = field(default_factory=lambda: [0])  # send time of seq (index)
    late_ms: list[float] = field(default_factory=lambda: [0.0])  # how late seq was sent
    arrival_us: dict[int, int] = field(default_factory=dict)
    skipped: dict[int, int] = field(default_factory=dict)  # seq → skipped reported with it


def minute_of(t_us: int, start_us: int) -> int:
    return int((t_us - start_us) // 60_000_000)


async def send_loop(client: AsyncClient, acc: Account, scene: Scene, start: float, end: float):
    """Send the scene's frames (forwards, backwards, ...) at RATE until ``end`` (perf_counter)."""
    period = 2 * (scene.n_frames - 1)
    seq = 0
    while True:
        seq += 1
        due = start + seq / RATE
        if due >= end:
            return
        await asyncio.sleep(max(0.0, due - time.perf_counter()))
        k = seq % period
        t = k if k < scene.n_frames else period - k
        acc.late_ms.append(1e3 * max(0.0, time.perf_counter() - due))
        acc.sent_us.append(now_us())
        await client.send(scene.frame(t), seq=seq)


async def account_loop(sub: Subscription, acc: Account) -> None:
    """Take every labeled frame of the session (until the subscription ends)."""
    with contextlib.suppress(ClientError, StopAsyncIteration):
        async for frame in sub:
            acc.arrival_us.setdefault(frame.seq, frame.arrival_time_us)
            if frame.skipped:
                acc.skipped[frame.seq] = frame.skipped


# ------------------------------------------------------------------ churn ---------------------
@dataclass
class Churn:
    joined: list[int] = field(default_factory=list)  # minute of each join
    left: list[int] = field(default_factory=list)
    silent: int = 0  # subscribers that got no frame while they stayed
    errors: list[str] = field(default_factory=list)


async def churn_one(url: str, session: str, fmt: str, stay: float, churn: Churn, start_us: int):
    try:
        async with await AsyncClient.connect(url) as client:
            sub = await client.subscribe(session, fmt)  # type: ignore[arg-type]
            churn.joined.append(minute_of(now_us(), start_us))
            await asyncio.sleep(stay)
            if sub.received == 0:
                churn.silent += 1
            await client.unsubscribe(session)
            churn.left.append(minute_of(now_us(), start_us))
    except ClientError as exc:
        churn.errors.append(f"{session}: {exc}")


async def churn_loop(url: str, sessions: Sequence[str], end: float, rng: random.Random,
                     churn: Churn, start_us: int) -> None:  # fmt: skip
    tasks: set[asyncio.Task[None]] = set()
    while True:
        await asyncio.sleep(rng.uniform(*CHURN_EVERY_S))
        stay = rng.uniform(*CHURN_STAY_S)
        if time.perf_counter() + stay > end:
            break
        fmt = "json" if rng.random() < 1 / 3 else "msgpack"
        task = asyncio.create_task(churn_one(url, rng.choice(sessions), fmt, stay, churn, start_us))
        tasks.add(task)
        task.add_done_callback(tasks.discard)
    await asyncio.gather(*tasks)


# ------------------------------------------------------------------ OSC -----------------------
class OscCounter(asyncio.DatagramProtocol):
    """Counts ``/mocap/<session>/frame/end`` messages (one per labeled frame sent over OSC)."""

    def __init__(self, start_us: int) -> None:
        self.start_us = start_us
        self.frames: dict[tuple[str, int], int] = {}
        self.datagrams = 0

    def datagram_received(self, data: bytes, addr: object) -> None:
        self.datagrams += 1
        minute = minute_of(now_us(), self.start_us)
        for found in re.finditer(rb"/mocap/([^/\x00]+)/frame/end\x00", data):
            key = (found.group(1).decode(), minute)
            self.frames[key] = self.frames.get(key, 0) + 1


# ------------------------------------------------------------------ the run -------------------
@dataclass
class Sample:
    """What was measured at the end of one minute."""

    load: float
    server_mb: float
    worker_mb: list[float]
    tree_mb: float
    restarts: list[int]


@dataclass
class Kill:
    """One SIGKILL of a session's worker, and the ``restarted`` event that answered it."""

    session: int
    minute: int
    at: float  # perf_counter
    event_at: float = float("nan")
    event: Restarted | None = None


@dataclass
class Run:
    minutes: int
    subjects: int
    kill_every: float
    accounts: list[Account]
    samples: list[Sample]
    kills: list[Kill]
    churn: Churn
    osc: OscCounter
    final: list[dict[str, int | float]]
    events: list[list[Restarted]]
    start_us: int
    t0: float  # perf_counter at the first frame


async def soak(minutes: int, n_sessions: int, subjects: int, kill_every: float, seed: int):
    names = [f"soak{k + 1}" for k in range(n_sessions)]
    scenes = [
        synthetic_scene(subjects, n_frames=SCENE_FRAMES, seed=seed + k) for k in range(len(names))
    ]
    rng = random.Random(seed)
    loop = asyncio.get_running_loop()
    osc_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    osc_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    osc_sock.bind(("127.0.0.1", 0))
    kills = max(1, int(minutes / kill_every + 0.5)) * 2
    async with serve(osc_sock.getsockname()[1], restarts=kills) as server:
        start_us = now_us()
        osc = OscCounter(start_us)
        osc_transport, _ = await loop.create_datagram_endpoint(lambda: osc, sock=osc_sock)
        owners = [await AsyncClient.connect(server.ws_url, udp=server.udp) for _ in names]
        watchers = [await AsyncClient.connect(server.ws_url) for _ in names]
        accounts = [Account(n) for n in names]
        for owner, name, scene in zip(owners, names, scenes, strict=True):
            await owner.open(name, rate=RATE, labels=scene.labels, first_points=scene.first_frame())
        subs = [await w.subscribe(n) for w, n in zip(watchers, names, strict=True)]
        readers = [
            asyncio.create_task(account_loop(s, a)) for s, a in zip(subs, accounts, strict=True)
        ]
        t0 = time.perf_counter()
        start_us = now_us()
        osc.start_us = start_us
        end = t0 + 60.0 * minutes
        senders = [
            asyncio.create_task(send_loop(o, a, sc, t0, end))
            for o, a, sc in zip(owners, accounts, scenes, strict=True)
        ]
        churn = Churn()
        churner = asyncio.create_task(churn_loop(server.ws_url, names, end, rng, churn, start_us))
        samples: list[Sample] = []
        kill_at = [60.0 * kill_every * (k + 0.5) for k in range(kills)]
        kill_at = [t for t in kill_at if t < 60.0 * minutes]
        done: list[Kill] = []
        waits: list[asyncio.Task[None]] = []
        for minute in range(1, minutes + 1):
            while len(done) < len(kill_at) and kill_at[len(done)] < 60.0 * minute:
                await asyncio.sleep(max(0.0, t0 + kill_at[len(done)] - time.perf_counter()))
                k = len(done) % n_sessions
                pid = int((await watchers[k].stats(names[k]))["worker_pid"])
                kill = Kill(k, minute, time.perf_counter())
                before = len(subs[k].restarts)
                if pid:
                    os.kill(pid, signal.SIGKILL)
                done.append(kill)
                waits.append(asyncio.create_task(_await_event(subs[k], before, kill)))
            await asyncio.sleep(max(0.0, t0 + 60.0 * minute - time.perf_counter()))
            stats = [await w.stats(n) for w, n in zip(watchers, names, strict=True)]
            samples.append(
                Sample(
                    os.getloadavg()[0],
                    rss_mb(server.pid),
                    [rss_mb(int(s["worker_pid"])) for s in stats],
                    sum(rss_mb(p) for p in tree(server.pid)),
                    [int(s["worker_restarts"]) for s in stats],
                )
            )
        await asyncio.gather(*senders)
        await asyncio.sleep(DRAIN_S)
        await asyncio.gather(churner, *waits)
        final = [await w.stats(n) for w, n in zip(watchers, names, strict=True)]
        for client in (*owners, *watchers):
            await client.close()
        await asyncio.gather(*readers)
        osc_transport.close()
    events = [list(sub.restarts) for sub in subs]
    return Run(minutes, subjects, kill_every, accounts, samples, done, churn, osc, final, events,
               start_us, t0)  # fmt: skip


async def _await_event(sub: Subscription, before: int, kill: Kill) -> None:
    deadline = time.perf_counter() + 30.0
    while len(sub.restarts) <= before and time.perf_counter() < deadline:
        await asyncio.sleep(0.005)
    if len(sub.restarts) > before:
        kill.event_at = time.perf_counter()
        kill.event = sub.restarts[before]


# ------------------------------------------------------------------ the report ----------------
def per_minute(acc: Account, start_us: int, minutes: int) -> list[dict[str, float]]:
    """Frames of one session by the minute they were sent."""
    sent = np.asarray(acc.sent_us[1:], dtype=np.int64)
    minute = np.minimum((sent - start_us) // 60_000_000, minutes - 1)
    n = len(sent)
    labeled = np.zeros(n + 1, bool)
    latency = np.full(n + 1, np.nan)
    for seq, t in acc.arrival_us.items():
        if 1 <= seq <= n:
            labeled[seq] = True
            latency[seq] = (t - acc.sent_us[seq]) / 1e3
    # A labeled frame's `skipped` tells how many frames before it, since the previous labeled
    # one, were dropped: those of the gap (the last ones, say) are skipped, the rest lost.
    skipped = np.zeros(n + 1, bool)
    previous = 0
    for seq in sorted(s for s in acc.arrival_us if 1 <= s <= n):
        k = min(acc.skipped.get(seq, 0), seq - previous - 1)
        skipped[seq - k : seq] = True
        previous = seq
    late = np.asarray(acc.late_ms[1:])
    rows = []
    for m in range(minutes):
        idx = np.flatnonzero(minute == m) + 1
        lat = latency[idx][labeled[idx]]
        sk = int(skipped[idx].sum())  # told, and neither labeled
        rows.append(
            {
                "sent": len(idx),
                "labeled": int(labeled[idx].sum()),
                "skipped": sk,
                "lost": len(idx) - int(labeled[idx].sum()) - sk,
                "p50": float(np.percentile(lat, 50)) if lat.size else np.nan,
                "p99": float(np.percentile(lat, 99)) if lat.size else np.nan,
                "max": float(lat.max()) if lat.size else np.nan,
                "late99": float(np.percentile(late[idx - 1], 99)) if idx.size else np.nan,
            }
        )
    return rows


def report(run: Run) -> str:
    minutes, names = run.minutes, [a.name for a in run.accounts]
    per = [per_minute(a, run.start_us, minutes) for a in run.accounts]
    out = [
        f"{len(names)} realtime sessions x {run.subjects} synthetic subject(s) (45 markers, 1 "
        f"ghost per frame), 120 Hz over UDP for {minutes} min; a worker SIGKILLed every "
        f"{run.kill_every:g} min; subscribers joining and leaving; OSC out. Frames by the minute "
        "sent, all sessions; p50: the median session's, p99 and max: the worst session's; "
        "load: 1-minute load average; MB: resident memory.",
        "",
        "| min | load | server MB | worker MB | tree MB | sent | labeled | skipped | lost "
        "| p50 ms | p99 ms | max ms | sender late p99 ms | kills / events / restarts | subs +/- "
        "| OSC frames |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    before = [0] * len(names)
    for m in range(minutes):
        rows = [p[m] for p in per]
        s = run.samples[m]
        restarts = sum(s.restarts) - sum(before)
        before = s.restarts
        osc_frames = sum(v for (_, mm), v in run.osc.frames.items() if mm == m)
        kills = sum(1 for k in run.kills if k.minute == m + 1)
        events = sum(1 for k in run.kills if int((k.event_at - run.t0) // 60) == m)
        out.append(
            f"| {m + 1} | {s.load:.1f} | {s.server_mb:.0f} "
            f"| {'/'.join(f'{w:.0f}' for w in s.worker_mb)} | {s.tree_mb:.0f} "
            f"| {sum(r['sent'] for r in rows)} | {sum(r['labeled'] for r in rows)} "
            f"| {sum(r['skipped'] for r in rows)} | {sum(r['lost'] for r in rows)} "
            f"| {np.nanmedian([r['p50'] for r in rows]):.1f} "
            f"| {np.nanmax([r['p99'] for r in rows]):.1f} "
            f"| {np.nanmax([r['max'] for r in rows]):.0f} "
            f"| {np.nanmax([r['late99'] for r in rows]):.1f} | {kills} / {events} / {restarts} "
            f"| {run.churn.joined.count(m)}/{run.churn.left.count(m)} | {osc_frames} |"
        )
    out += [
        "",
        "Kills (SIGKILL of a session's labeling worker) and the `restarted` event answering each:",
        "",
        "| session | minute | kill → event ms | seq range | relabeled | lost | replayed |",
        "|---|---|---|---|---|---|---|",
    ]
    for kill in run.kills:
        e = kill.event
        what = (
            "no event within 30 s | | | |" if e is None
            else f"{e.first_seq}..{e.last_seq} | {e.relabeled} | {e.lost} | {e.replayed} |"
        )  # fmt: skip
        out.append(
            f"| {names[kill.session]} | {kill.minute} "
            f"| {1e3 * (kill.event_at - kill.at):.0f} | {what}"
        )
    out += [
        "",
        "Totals (here: what the session's lasting subscriber saw; server: its stats at the end):",
        "",
        "| session | sent | labeled | skipped | lost | lost told by `restarted` | server "
        "frames_in | labeled | skipped | missing (seq gaps) | dropped (kernel) "
        "| worker restarts |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rows, st, told_by in zip(names, per, run.final, run.events, strict=True):
        told = sum(int(e.lost or 0) for e in told_by)
        out.append(
            f"| {name} | {sum(r['sent'] for r in rows)} | {sum(r['labeled'] for r in rows)} "
            f"| {sum(r['skipped'] for r in rows)} | {sum(r['lost'] for r in rows)} | {told} "
            f"| {int(st['frames_in'])} | {int(st['frames_labeled'])} "
            f"| {int(st['frames_skipped'])} | {int(st.get('frames_missing', -1))} "
            f"| {int(st['frames_dropped'])} "
            f"| {int(st['worker_restarts'])} |"
        )
    churn = run.churn
    out += [
        "",
        f"Subscribers that came and went: {len(churn.joined)} joined, {len(churn.left)} left, "
        f"{churn.silent} got no frame while subscribed, {len(churn.errors)} errors"
        + (f" (first: {churn.errors[0]})" if churn.errors else "")
        + f". OSC: {run.osc.datagrams} datagrams received here.",
    ]
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> str:
    logging.getLogger("mocaplabel").setLevel(logging.ERROR)  # restarts are in the table
    parser = argparse.ArgumentParser(prog="bench_soak", description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=int, default=10, help="length of the run (default 10)")
    parser.add_argument("--sessions", type=int, default=3, help="sessions at 120 Hz (default 3)")
    parser.add_argument("--subjects", type=int, default=1, help="people per session (default 1)")
    parser.add_argument("--kill-every", type=float, default=2.0, help="minutes (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv or [])
    run = asyncio.run(soak(args.minutes, args.sessions, args.subjects, args.kill_every, args.seed))
    return report(run)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
