"""How long `open` takes: `open` sent → `opened` received, through a real `mocaplabel serve`.

Issue 25 asks for at most 200 ms for 10 people from a labeled first frame. A session's worker
starts its labeler (and, before it says it is ready, loads its labeler's compiled kernels,
``core/labeler/warmup.py``); a standby worker started ahead has its imports and kernels loaded
already. Measured for each labeler with the standby on (the default; the next open waits
:data:`STANDBY_WAIT_S` so that a new standby is ready) and off, realtime sessions of synthetic
people from their labeled first frame, :data:`REPEATS` opens each (median and max ms).

``python -m bench open`` (about 2 min); ``python bench/bench_open.py --subjects 1 10``.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections.abc import Sequence

import numpy as np

from bench.serving import serve
from mocaplabel.client import AsyncClient
from mocaplabel.sim.presets import synthetic_scene

RATE = 120.0
REPEATS = 3
#: Seconds between opens with the standby on: it is started 5 s after it is taken
#: (``server/standby.py``) and needs its imports and kernels at idle priority.
STANDBY_WAIT_S = 12.0
LABELERS = ("online", "online-v2")


async def _opens(n_subjects: int, standby: bool) -> list[str]:
    scene = synthetic_scene(n_subjects, n_frames=400, seed=0)
    rows = []
    # admission is not what is measured: 10 people of the first labeler at 120 Hz would be
    # refused realtime on two cores
    flags = ("--standby-worker", "true" if standby else "false", "--realtime-cores", "1000")
    async with serve(*flags) as url:
        client = await AsyncClient.connect(url)
        try:
            if standby:
                await asyncio.sleep(STANDBY_WAIT_S)  # the first standby
            for name in LABELERS:
                times = []
                for k in range(REPEATS):
                    session = f"open-{name}-{k}"
                    t0 = time.perf_counter()
                    await client.open(session, rate=RATE, labels=scene.labels,
                                      first_points=scene.first_frame(), labeler=name)  # fmt: skip
                    times.append((time.perf_counter() - t0) * 1e3)
                    await client.close_session(session)
                    if standby:
                        await asyncio.sleep(STANDBY_WAIT_S)
                rows.append(
                    f"| {name} | {n_subjects} | {'on' if standby else 'off'} "
                    f"| {np.median(times):.0f} | {max(times):.0f} |"
                )
        finally:
            await client.close()
    return rows


def run(subjects: Sequence[int]) -> str:
    rows = [
        "| labeler | subjects | standby | open → opened median ms | max ms |",
        "|---|---|---|---|---|",
    ]
    for n in subjects:
        for standby in (True, False):
            rows += asyncio.run(_opens(n, standby))
    return "\n".join(rows) + (
        f"\n\nrealtime sessions from a labeled first frame, {REPEATS} opens each, one "
        "`mocaplabel serve` on loopback; the target (issue 25): 200 ms for 10 people."
    )


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(prog="bench_open", description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", type=int, nargs="+", default=[10])
    return run(parser.parse_args(argv or []).subjects)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
