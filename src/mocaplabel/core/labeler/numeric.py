"""Compiled (numba) helpers that do numpy's arithmetic in numpy's order.

A step compiled from its numpy form must label exactly as before, so its sums must round as
numpy's did: :func:`pairwise_sum` is numpy's summation of a contiguous row (one running sum
below eight terms, eight interleaved ones from there on), :func:`dot3` its ``einsum`` of three
products (the first and last added first), :func:`norm3` ``np.linalg.norm`` of a 3-vector and
:func:`cap` and :func:`max_nan` ``np.minimum`` and ``np.maximum`` against a constant (a NaN
stays NaN). Transcendental functions
(``log``, ``exp``) are not reproduced: numpy's vectorised ones round differently from the
compiled ones, so the steps take them from numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocaplabel.core.types import FloatArray


@njit(cache=True, inline="always")
def pairwise_sum(a: FloatArray, n: int) -> float:
    """``a[:n].sum()`` as numpy adds a contiguous row (its pairwise summation, one block)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[0], a[1], a[2], a[3]
    r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
    i = 8
    while i + 8 <= n:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True, inline="always")
def dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
    """``np.einsum("c,c->", x, y)`` of two 3-vectors, in its order of additions."""
    return (x0 * y0 + x2 * y2) + x1 * y1


@njit(cache=True, inline="always")
def norm3(x0: float, x1: float, x2: float) -> float:
    """``np.linalg.norm`` of a 3-vector (its squares added in order)."""
    return np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)


@njit(cache=True, inline="always")
def cap(x: float, most: float) -> float:
    """``np.minimum(x, most)``: NaN stays NaN."""
    return most if x > most else x


@njit(cache=True, inline="always")
def max_nan(x: float, least: float) -> float:
    """``np.maximum(x, least)``: NaN stays NaN."""
    return least if x < least else x
