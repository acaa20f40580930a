"""What a labeling worker's restart costs: snapshots of the labeler's state, and the restart.

1. **Snapshots, in this process.** The online labelers (``online``, ``online-v2``) on synthetic
   scenes (``mocaplabel.sim.presets.synthetic_scene``, 1, 5 and 10 subjects of 45 markers,
   120 Hz, default degradation) label 300 frames; then the worker's snapshot, pickling
   ``(labeler, unlabeled tracker)``, is timed (median of 5), with its size and the time to
   unpickle it, beside the median ``label()`` time of the next 60 frames. A worker takes one
   snapshot every ``snapshot_interval`` frames (60 by default), after the frame's reply: the
   table gives its cost per frame at that interval, and the replay a restart does on average
   (half an interval of ``label()`` calls).
2. **Restarts, through a real ``mocaplabel serve`` process.** A lossless session (``online``,
   1 and 5 subjects) gets frames over WebSocket at 120 Hz in real time; its worker (the
   ``worker_pid`` of its stats) is killed with SIGKILL half-way between two snapshots, three
   times, with the standby worker on and off. Timed on the client: kill → the ``restarted``
   event, and kill → the first relabeled frame; the event's ``replayed``, ``relabeled`` and
   ``lost``, and whether every frame sent came back labeled.

From the repository root: ``python bench/bench_restart.py [--subjects 1,5] [--kills 3]``.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import pickle
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np

from bench.serving import serve
from mocaplabel.client import AsyncClient
from mocaplabel.core.tracks import UnlabeledTracker
from mocaplabel.server.labelers import WorkerSpec, build_labeler
from mocaplabel.sim.presets import synthetic_scene

RATE = 120.0
INTERVAL = 60  # the default snapshot_interval
TIMEOUT_S = 120.0


# ------------------------------------------------------------------ 1. snapshots ---------------
def snapshot_rows(subjects: Sequence[int]) -> list[str]:
    rows = [
        "| labeler | subjects | label() ms | snapshot ms | size MB | unpickle ms "
        f"| snapshot ms/frame at {INTERVAL} | % of label() | mean replay ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in subjects:
        scene = synthetic_scene(n, n_frames=400, seed=0)
        for name in ("online", "online-v2"):
            spec = WorkerSpec(
                "bench", name, scene.labels, scene.first_frame().astype(np.float32), RATE
            )
            labeler, tracker = build_labeler(spec), UnlabeledTracker()
            for t in range(1, 301):
                pts = scene.frame(t).astype(np.float32).astype(np.float64)
                tracker.update(pts[labeler.label(pts).unlabeled])
            dumps, loads = [], []
            for _ in range(5):
                t0 = time.perf_counter()
                blob = pickle.dumps((labeler, tracker), protocol=pickle.HIGHEST_PROTOCOL)
                t1 = time.perf_counter()
                pickle.loads(blob)
                dumps.append(t1 - t0)
                loads.append(time.perf_counter() - t1)
            label = []
            for t in range(301, 361):
                pts = scene.frame(t).astype(np.float32).astype(np.float64)
                t0 = time.perf_counter()
                labeler.label(pts)
                label.append(time.perf_counter() - t0)
            snap, lab = 1e3 * float(np.median(dumps)), 1e3 * float(np.median(label))
            rows.append(
                f"| {name} | {n} | {lab:.2f} | {snap:.2f} | {len(blob) / 1e6:.1f} "
                f"| {1e3 * float(np.median(loads)):.2f} | {snap / INTERVAL:.3f} "
                f"| {100 * snap / INTERVAL / lab:.1f} | {lab * INTERVAL / 2:.0f} |"
            )
    return rows


# ------------------------------------------------------------------ 2. restarts ----------------
async def restarts(n_subjects: int, standby: bool, kills: int) -> list[str]:
    scene = synthetic_scene(n_subjects, n_frames=(kills + 1) * 2 * INTERVAL + 60, seed=0)
    flags = ("--standby-worker", "true" if standby else "false", "--worker-restarts", "100")
    async with serve(*flags) as url:
        client = await AsyncClient.connect(url)
        try:
            await client.open("take", rate=RATE, labels=scene.labels, mode="lossless",
                              first_points=scene.first_frame())  # fmt: skip
            sub = await client.subscribe("take")
            got: dict[int, float] = {}  # seq → when its labeled frame arrived
            events: list[float] = []  # when each restarted event arrived

            async def receive() -> None:
                while len(got) < scene.n_frames - 1:
                    frame = await sub.next(TIMEOUT_S)
                    got.setdefault(frame.seq, time.perf_counter())

            async def watch() -> None:
                while True:
                    if len(sub.restarts) > len(events):
                        events.append(time.perf_counter())
                    await asyncio.sleep(0.001)

            receiver = asyncio.create_task(receive())
            watcher = asyncio.create_task(watch())
            kill_at = {INTERVAL * (2 * k + 1) + INTERVAL // 2 for k in range(kills)}
            killed: list[float] = []
            start = time.perf_counter()
            for t in range(1, scene.n_frames):
                if t in kill_at:
                    for _ in range(int(TIMEOUT_S / 0.05)):  # the last restart is over, and
                        stats = await client.stats()  # the standby is back after its use
                        caught_up = len(got) == t - 1  # not a backlog's restart: the labeler's
                        if (
                            caught_up
                            and len(events) == len(killed)
                            and (not standby or stats["standby_pid"])
                        ):
                            break
                        await asyncio.sleep(0.05)
                    pid = int((await client.stats("take"))["worker_pid"])
                    start = time.perf_counter() - t / RATE  # paced from here again
                    os.kill(pid, signal.SIGKILL)
                    killed.append(time.perf_counter())
                await asyncio.sleep(max(0.0, start + t / RATE - time.perf_counter()))
                await client.send(scene.frame(t), seq=t)
            try:
                await asyncio.wait_for(receiver, TIMEOUT_S)
            except TimeoutError:
                missing = sorted(set(range(1, scene.n_frames)) - set(got))
                raise RuntimeError(
                    f"frames never labeled: {missing[:20]} ({len(missing)}); events "
                    f"{sub.restarts}; stats {await client.stats('take')}"
                ) from None
            watcher.cancel()
        finally:
            await client.close()
    rows = []
    for k, (t_kill, event) in enumerate(zip(killed, sub.restarts, strict=True)):
        relabeled = range(event.first_seq or 0, (event.last_seq or -1) + 1)
        first = min((got[s] for s in relabeled if s in got), default=float("nan"))
        rows.append(
            f"| {n_subjects} | {'on' if standby else 'off'} | {k + 1} "
            f"| {1e3 * (events[k] - t_kill):.0f} | {1e3 * (first - t_kill):.0f} "
            f"| {event.replayed} | {event.relabeled} | {event.lost} "
            f"| {sorted(got) == list(range(1, scene.n_frames))} |"
        )
    return rows


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(prog="bench_restart", description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", default="1,5", help="comma-separated (default 1,5)")
    parser.add_argument("--kills", type=int, default=3, help="kills per configuration")
    args = parser.parse_args(argv or [])
    subjects = [int(x) for x in args.subjects.split(",")]
    out = ["Snapshots (in this process):", "", *snapshot_rows(sorted({*subjects, 10})), ""]
    out += [
        "Restarts (lossless session, 120 Hz over WebSocket, SIGKILL half-way between snapshots):",
        "",
        "| subjects | standby | kill | kill → event ms | kill → first relabeled ms | replayed "
        "| relabeled | lost | every frame labeled |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in subjects:
        for standby in (True, False):
            out += asyncio.run(restarts(n, standby, args.kills))
    return "\n".join(out)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
