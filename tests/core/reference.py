"""A plain, loop-by-loop transcription of Algorithm 1 used to check the vectorised search.

It follows the paper's pseudocode literally: per body an exhaustive ``itertools.product`` over its
markers' current candidate sets (each may stay unassigned), scored by Eq. 5 with the same
unassigned value and motion tie-breaker as :class:`mocaplabel.core.fitting.FitParams`; the best
body is fixed; its points leave the other bodies' candidate sets (markers shared with it are tied
to the point it gave them); only the bodies whose sets changed are searched again. Ties as in
``FitParams.tie_z``: of the rows with as many markers as the Eq. 5 best and every measured link
within ``tie_z`` deviations (the best one too), the first with the largest joint log-likelihood
(links and motion) is the body's choice.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from mocaplabel.core.fitting import BodySet, FitParams


def reference_fit(
    bodies: BodySet,
    mean: np.ndarray,
    sd: np.ndarray,
    points: np.ndarray,
    cand: np.ndarray,
    cand_m2: np.ndarray,
    params: FitParams,
) -> np.ndarray:
    lists = bodies.lists()
    n_markers = cand.shape[0]
    g0 = params.unassigned_value
    # candidate sets per (body, marker): lists of (candidate slot k, point)
    sets = [
        {int(m): [(k, int(cand[m, k])) for k in range(cand.shape[1]) if cand[m, k] >= 0] for m in b}
        for b in lists
    ]
    allow_none = [dict.fromkeys((int(m) for m in b), True) for b in lists]
    status = ["unsatisfied"] * len(lists)
    need = [True] * len(lists)
    best: list[tuple[float, dict[int, int]]] = [(-math.inf, {})] * len(lists)
    z_ok = math.exp(-0.5 * params.tie_z**2)
    assign = np.full(n_markers, -1, dtype=np.intp)
    pi, pj = bodies.pair_i, bodies.pair_j

    def fits(b: int, choice: dict[int, tuple[int, int] | None]) -> bool:
        row = bodies.markers[b]
        for p, (si, sj) in enumerate(zip(pi, pj, strict=True)):
            mi, mj = int(row[si]), int(row[sj])
            ci, cj = (choice[mi], choice[mj]) if mi >= 0 and mj >= 0 else (None, None)
            if ci is None or cj is None:
                continue
            d = float(np.linalg.norm(points[ci[1]] - points[cj[1]]))
            if math.exp(-((mean[b, p] - d) ** 2) / (2 * sd[b, p] ** 2)) < z_ok:
                return False
        return True

    def loglik(b: int, choice: dict[int, tuple[int, int] | None]) -> float:
        total = sum(-0.5 * cand_m2[m, c[0]] for m, c in choice.items() if c is not None)
        row = bodies.markers[b]
        for p, (si, sj) in enumerate(zip(pi, pj, strict=True)):
            mi, mj = int(row[si]), int(row[sj])
            ci, cj = (choice[mi], choice[mj]) if mi >= 0 and mj >= 0 else (None, None)
            if ci is not None and cj is not None:
                d = float(np.linalg.norm(points[ci[1]] - points[cj[1]]))
                total -= (mean[b, p] - d) ** 2 / (2 * sd[b, p] ** 2)
        return total

    def score(b: int, choice: dict[int, tuple[int, int] | None]) -> float:
        row = bodies.markers[b]
        total = 0.0
        for p, (si, sj) in enumerate(zip(pi, pj, strict=True)):
            mi, mj = int(row[si]), int(row[sj])
            if mi < 0 or mj < 0:
                continue
            ci, cj = choice[mi], choice[mj]
            if ci is None or cj is None:
                total += g0
                continue
            d = float(np.linalg.norm(points[ci[1]] - points[cj[1]]))
            total += math.exp(-((mean[b, p] - d) ** 2) / (2 * sd[b, p] ** 2))
        for m, c in choice.items():
            if c is not None:
                total += params.motion_weight * math.exp(-0.5 * cand_m2[m, c[0]])
        n = len(lists[b])
        return total / max(n * (n - 1) / 2, 1.0)

    while "unsatisfied" in status:
        for b, body in enumerate(lists):
            if status[b] != "unsatisfied" or not need[b]:
                continue
            options = [([None] if allow_none[b][int(m)] else []) + sets[b][int(m)] for m in body]
            rows = []
            for combo in itertools.product(*options):
                used = [c[1] for c in combo if c is not None]
                if len(used) != len(set(used)):
                    continue
                rows.append({int(m): c for m, c in zip(body, combo, strict=True)})
            scores = [score(b, c) for c in rows]
            top_i = max(range(len(rows)), key=lambda i: (scores[i], -i))
            pick = top_i
            if params.tie_z > 0 and fits(b, rows[top_i]):
                n_top = sum(c is not None for c in rows[top_i].values())
                tied = [
                    i
                    for i, c in enumerate(rows)
                    if sum(x is not None for x in c.values()) == n_top and fits(b, c)
                ]
                pick = max(tied, key=lambda i: (loglik(b, rows[i]), -i))
            top = (scores[top_i], {m: (c[1] if c else -1) for m, c in rows[pick].items()})
            best[b] = top
            need[b] = False
        r = max(
            (b for b in range(len(lists)) if status[b] == "unsatisfied"),
            key=lambda b: (best[b][0], -b),
        )
        status[r] = "satisfied"
        fixed = {m: p for m, p in best[r][1].items() if p >= 0}
        for m, p in fixed.items():
            assign[m] = p
        taken = set(fixed.values())
        for b in range(len(lists)):
            if status[b] != "unsatisfied":
                continue
            changed = False
            for m in sets[b]:
                if m in fixed:
                    new = [c for c in sets[b][m] if c[1] == fixed[m]]
                    if new != sets[b][m] or allow_none[b][m]:
                        changed = True
                    sets[b][m] = new
                    allow_none[b][m] = False
                else:
                    new = [c for c in sets[b][m] if c[1] not in taken]
                    if new != sets[b][m]:
                        changed = True
                    sets[b][m] = new
            if changed:
                need[b] = True
    return assign
