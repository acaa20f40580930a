"""Batched rigid fit: numpy ``recovery.kabsch`` (per-row SVD) against numba ``kernels.kabsch``.

Both are timed in the same run on the same inputs: ``B`` rows of ``n`` random points (mm scale)
moved by random rotations and translations plus 1 mm noise, unit weights with about one point in
eight left out (weight 0, its coordinates NaN); the rotations are checked to agree to 1e-9 on
the rows with three or more points left. Each function is first called once untimed, so the
numba compile (or the load from its disk cache) is excluded; then each call is timed separately
and the table gives the median and the 99th percentile over ``REPEATS`` calls, which alternate
between the two functions so that both see the same machine load.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from mocaplabel.core import kernels, recovery

ROWS = (50, 410, 2000)
POINTS = (5, 8)
REPEATS = 300  #: timed calls per function and case

Fit = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def make_case(b: int, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(b, n, 3)) * 100
    rot = Rotation.random(b, random_state=seed).as_matrix()
    dst = np.einsum("bij,bnj->bni", rot, src) + rng.normal(size=(b, 1, 3)) * 1000
    dst += rng.normal(size=dst.shape)
    weight = (rng.random((b, n)) > 0.125).astype(np.float64)
    src[weight == 0] = np.nan
    dst[weight == 0] = np.nan
    return src, dst, weight


def time_call(fn: Fit, args: tuple[np.ndarray, np.ndarray, np.ndarray]) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return (time.perf_counter() - t0) * 1e3


def main() -> str:
    header = ("B", "n", "numpy med ms", "numpy p99 ms", "numba med ms", "numba p99 ms", "speed-up")
    rows = []
    for n in POINTS:
        for b in ROWS:
            args = make_case(b, n)
            r0, _ = recovery.kabsch(*args)  # warm-up: numba compiles or loads its cache here
            r1, _ = kernels.kabsch(*args)
            unique = (args[2] > 0).sum(axis=1) >= 3  # rotation unique (points in general position)
            assert np.allclose(r0[unique], r1[unique], atol=1e-9)
            ms_np, ms_nb = [], []
            for _ in range(REPEATS):
                ms_np.append(time_call(recovery.kabsch, args))
                ms_nb.append(time_call(kernels.kabsch, args))
            med_np, med_nb = float(np.median(ms_np)), float(np.median(ms_nb))
            rows.append(
                (
                    str(b),
                    str(n),
                    f"{med_np:.4f}",
                    f"{np.quantile(ms_np, 0.99):.4f}",
                    f"{med_nb:.4f}",
                    f"{np.quantile(ms_nb, 0.99):.4f}",
                    f"{med_np / med_nb:.1f}x",
                )
            )
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in (header, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(
        f"{REPEATS} timed calls each, after one untimed warm-up call (numba compile/cache load "
        "excluded); speed-up = numpy median / numba median"
    )
    return "\n".join(lines)
