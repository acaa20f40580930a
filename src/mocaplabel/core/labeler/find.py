"""Lost markers found again: by their pair distances, or from subject models.

A marker without a motion prediction is lost. First, each lost marker with three or more
measured candidates rigid to it is looked for among the points nobody took, by its distances
to them (Eq. 1-2), a trilateration: a point is where it is if at least :data:`DISTANCE_LINKS`
of those distances, and half of them, fit their pair statistics, ``(d - D)² / (A² + σ₀²)`` at
most :data:`DISTANCE_Z2` (``A²`` the posterior variance; the others may have changed while it
was hidden: a squat bends the trunk); the most links first, then the best fit, one point per
marker. A marker whose body moved on while it was hidden is found this way the frame it
reappears.

Then, every ``every_s`` of capture while a subject still has lost markers,
:func:`~mocaplabel.core.identify.identify` looks for them among the points the others did not
take, anchored by the subject's measured markers; what it finds enters the frame's assignment
as one more prediction (the found point, within a few millimetres), where it competes with
everything else. A subject whose search finds nothing is looked for half as often next time,
down to once per :data:`SLOWEST_S` (a marker that never comes back must not cost a search
every few frames).

The models are given (a model start) or fitted to a sample of the labeler's own tracking
(:func:`~mocaplabel.core.model.fit_subject_model`) after 1, 2, 4... ``window_s``. With an
:class:`~mocaplabel.core.background.Identifier`, the searches and the fits run off the labeling
path: a search's result comes back frames later and its points are followed to the current
frame (:func:`~mocaplabel.core.background.follow_points`); a fitted model is used from the
frame it comes back.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

from mocaplabel.core.background import FitJob, Fitted, Identifier, IdentifyJob, follow_points
from mocaplabel.core.identify import IdentifyParams
from mocaplabel.core.labeler.numeric import norm3, pairwise_sum
from mocaplabel.core.labeler.params import IdentifyStepParams
from mocaplabel.core.labeler.state import BoolArray, Prediction, Structure
from mocaplabel.core.model import SubjectModel
from mocaplabel.core.types import FloatArray, IntArray
from mocaplabel.errors import MocapLabelError

log = logging.getLogger("mocaplabel.core.labeler")

#: A subject whose searches find nothing is looked for at least this often (s).
SLOWEST_S = 0.25
#: Sd (mm) of a found point as a prediction of its marker.
FOUND_SD_MM = 3.0
#: Gates (mm) for following a background result's points to the current frame: the first
#: step, then each later one.
FOLLOW_FIRST_MM = 40.0
FOLLOW_MM = 20.0
#: A background result older than this (s of capture) is dropped.
MAX_LAG_S = 0.5
#: A lost marker's distance to a measured partner fits at a point when its squared z is at
#: most this; the point is where the marker is when this many distances fit.
DISTANCE_Z2 = 6.25
DISTANCE_LINKS = 3
#: Sd (mm) added to each pair's own in that test (noise, a marker pressed on the skin).
DISTANCE_SD_MM = 3.0


def by_distances(
    structure: Structure,
    points: FloatArray,
    free: BoolArray,
    lost: BoolArray,
    positions: FloatArray,
    rigid_sd_mm: float,
) -> Prediction:
    """Lost markers found among the ``free`` points by their distances to measured candidates
    rigid to them (posterior sd at most ``rigid_sd_mm``). The costs are compiled (numba)."""
    n = lost.shape[0]
    out = Prediction.none(n)
    want, q, cost = _distance_costs(
        structure.cand,
        structure.mean,
        structure.posterior_var(),
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(free),
        np.ascontiguousarray(lost),
        np.ascontiguousarray(positions, dtype=np.float64),
        rigid_sd_mm**2,
    )
    if want.size == 0 or q.size == 0:
        return out
    ok_rows = np.isfinite(cost).any(axis=1)
    if not ok_rows.any():
        return out
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6)[ok_rows])
    good = cost[ok_rows][rows, cols] < np.inf
    m = want[ok_rows][rows[good]]
    out.mu[m] = points[q[cols[good]]]
    out.var[m] = FOUND_SD_MM**2
    out.ok[m] = True
    return out


@njit(cache=True)
def _distance_costs(
    cand: IntArray,
    mean: FloatArray,
    post: FloatArray,
    points: FloatArray,
    free: BoolArray,
    lost: BoolArray,
    positions: FloatArray,
    rigid_var: float,
) -> tuple[IntArray, IntArray, FloatArray]:
    """:func:`by_distances`' candidates: the lost markers with :data:`DISTANCE_LINKS` measured
    rigid candidates, the free points, and ``(L, Q)`` the cost of each marker at each point:
    minus the links that fit there, plus their mean squared z over ``DISTANCE_Z2 + 1`` (inf
    with too few). The mean's sum runs as numpy's over a ``(L, C, Q)`` array did: in order, or
    pairwise when there is one point (its rows then lie contiguous)."""
    n_markers, n_cand = cand.shape
    measured = np.empty(positions.shape[0], dtype=np.bool_)
    for m in range(positions.shape[0]):
        measured[m] = (
            np.isfinite(positions[m, 0])
            and np.isfinite(positions[m, 1])
            and np.isfinite(positions[m, 2])
        )
    links = np.zeros((n_markers, n_cand), dtype=np.bool_)
    n_links = np.zeros(n_markers, dtype=np.intp)
    for m in range(n_markers):
        for c in range(n_cand):
            links[m, c] = (
                cand[m, c] >= 0 and measured[max(cand[m, c], 0)] and post[m, c] <= rigid_var
            )
            n_links[m] += links[m, c]
    want = np.flatnonzero(lost & (n_links >= DISTANCE_LINKS))
    q = np.flatnonzero(free)
    cost = np.full((want.shape[0], q.shape[0]), np.inf)
    terms = np.empty(n_cand)
    for i in range(want.shape[0]):
        m = want[i]
        # enough links, and most of the measured ones; the most first, then the best fit
        need = max(DISTANCE_LINKS, (n_links[m] + 1) // 2)
        for j in range(q.shape[0]):
            p = q[j]
            count = 0
            for c in range(n_cand):
                terms[c] = 0.0
                if not links[m, c]:
                    continue
                other = cand[m, c]
                d = norm3(
                    positions[other, 0] - points[p, 0],
                    positions[other, 1] - points[p, 1],
                    positions[other, 2] - points[p, 2],
                )
                z2 = (d - mean[m, c]) ** 2 / (post[m, c] + DISTANCE_SD_MM**2)
                if z2 <= DISTANCE_Z2:
                    terms[c] = z2
                    count += 1
            if q.shape[0] == 1:
                total = pairwise_sum(terms, n_cand)
            else:
                total = 0.0
                for c in range(n_cand):
                    total += terms[c]
            mean_z2 = total / max(count, 1)
            if count >= need:
                cost[i, j] = -count + mean_z2 / (DISTANCE_Z2 + 1.0)
    return want, q, cost


@dataclass
class _Job:
    tag: int
    looked: tuple[int, ...]
    frames: deque[tuple[FloatArray, BoolArray]]


class Finder:
    """Schedules the searches, runs or sends them, and turns results into predictions."""

    def __init__(
        self,
        subject_of: IntArray,
        names: Sequence[str],
        rate: float,
        p: IdentifyStepParams,
        models: Sequence[SubjectModel] | None = None,
        identifier: Identifier | None = None,
    ) -> None:
        self.subject_of = subject_of
        self.names = list(names)
        self.rate = rate
        self.p = p
        self.cols = [np.flatnonzero(subject_of == s) for s in range(len(names))]
        self.models: list[SubjectModel | None] = list(models) if models else [None] * len(names)
        self.given = [m is not None for m in self.models]
        self.every = max(1, round(p.every_s * rate))
        self.wait = np.full(len(names), self.every, dtype=np.intp)
        self.next_at = np.zeros(len(names), dtype=np.intp)
        self.identifier = identifier
        self._job: _Job | None = None
        self._tag = 0
        self._sent: tuple[SubjectModel, ...] | None = None
        self.frame = 0
        self._fit_window: FloatArray | None = None
        self._fit_markers: list[tuple[str, ...]] = []
        self._fit_due: list[int] = []
        self._fit_sent: int | None = None  # the tag of the fit out with the identifier
        self._fit_sent_for = -1  # and its subject

    def __getstate__(self) -> dict[str, object]:
        """What pickling keeps (a snapshot, to restart the labeler in another process):
        everything but the identifier, whose end of a process cannot travel, and the work out
        with it: the search out is forgotten, the fit out is due again, the models it was given
        are given again to the next one. Unpickled, the searches run inside ``label()`` until
        an identifier is given (``use_identifier``)."""
        state = self.__dict__.copy()
        state["identifier"] = None
        state["_job"] = None
        state["_sent"] = None
        if self._fit_sent is not None:
            state["_fit_due"] = [self._fit_sent_for, *self._fit_due]
            state["_fit_sent"] = None
        return state

    # --- models ----------------------------------------------------------------------------
    def refit(self, window: FloatArray, markers: Sequence[Sequence[str]]) -> None:
        """Every subject without a given model is due a model fitted to ``window``
        ``(T, M, 3)`` (again at each window: the models follow the motion the labeler has
        seen); ``markers``: each subject's marker names. The fits are made by
        :meth:`step_fits`, one at a time."""
        self._fit_window = window
        self._fit_markers = [tuple(names) for names in markers]
        self._fit_due = [s for s in range(len(self.cols)) if not self.given[s]]

    def step_fits(self) -> None:
        """Once per frame: without an identifier, the next subject's fit due (one per frame:
        a frame never pays for every subject's); with one, a fit that came back taken and
        the next one sent (one in flight at a time, so the searches are not held up)."""
        if self.identifier is None:
            if self._fit_due:
                self._take(self._fit_job(self._fit_due.pop(0)).run())
            return
        try:
            got = self.identifier.fitted()
            if got is not None and self._fit_sent is not None and got.tag == self._fit_sent:
                self._fit_sent = None
                self._take(got)
            if self._fit_sent is None and self._fit_due:
                subject = self._fit_due.pop(0)
                job = self._fit_job(subject)
                self.identifier.fit(job)
                self._fit_sent, self._fit_sent_for = job.tag, subject
        except MocapLabelError as exc:  # the identifier failed: fit inline from now on
            log.warning("model fits off the labeling path failed (%s); fitting inline", exc)
            self.identifier = None
            self._job = None
            self._fit_sent = None

    def _fit_job(self, s: int) -> FitJob:
        assert self._fit_window is not None
        self._tag += 1
        return FitJob(
            self._tag,
            s,
            self._fit_window[:, self.cols[s]],
            self._fit_markers[s],
            self.names[s],
            self.rate,
        )

    def _take(self, fitted: Fitted) -> None:
        if fitted.model is None:
            log.info("no model for re-finding %s: %s", self.names[fitted.subject], fitted.reason)
            return
        self.models[fitted.subject] = fitted.model
        self._sent = None

    def has_models(self) -> bool:
        return any(m is not None for m in self.models)

    # --- per frame -------------------------------------------------------------------------
    def find(
        self,
        frame: int,
        points: FloatArray,
        lost: BoolArray,
        taken: BoolArray,
        positions: FloatArray,
    ) -> Prediction | None:
        """A prediction for the lost markers identification found this frame (``None``:
        nothing). ``frame`` counts the labeled frames; ``taken`` ``(P,)``: points held by
        markers that are not lost; ``positions``: their measured positions (NaN elsewhere),
        which anchor each subject."""
        self.frame = frame
        found = self._collect(points, taken)
        due = [
            s
            for s, cols in enumerate(self.cols)
            if self.models[s] is not None and lost[cols].any() and self.frame >= self.next_at[s]
        ]
        if due and (self.identifier is None or self._job is None):
            job = self._job_for(due, points, lost, taken, positions)
            if self.identifier is None:
                found = self._merge(found, self._placed(job, job.run(), points))
            else:
                self._send(job)
        if self._job is not None:
            self._job.frames.append((points, ~taken))
        return found

    def _job_for(
        self,
        due: list[int],
        points: FloatArray,
        lost: BoolArray,
        taken: BoolArray,
        positions: FloatArray,
    ) -> IdentifyJob:
        for s in due:
            self.next_at[s] = self.frame + self.wait[s]
        models = tuple(m for m in self.models if m is not None)
        index = [sum(m is not None for m in self.models[:s]) for s in due]
        self._tag += 1
        return IdentifyJob(
            tag=self._tag,
            models=models,
            looked=tuple(index),
            points=points,
            params=self._params(due),
            exclude=taken.copy(),
            wanted=tuple(lost[self.cols[s]].copy() for s in due),
            known=tuple(
                np.where(lost[self.cols[s], None], np.nan, positions[self.cols[s]]) for s in due
            ),
        )

    def _params(self, due: list[int]) -> IdentifyParams | None:
        """Models of the labeler's own calm frames bound their cross-body distances by chains
        of rigid links (:attr:`~mocaplabel.core.identify.IdentifyParams.chain_ranges`): the
        ranges they saw are narrower than the motion to come."""
        if all(self.given[s] for s in due):
            return None
        return IdentifyParams(chain_ranges=True)

    def _send(self, job: IdentifyJob) -> None:
        assert self.identifier is not None
        if job.models is not self._sent:
            self.identifier.prepare(job.models, job.params)
            self._sent = job.models
        self.identifier.submit(job)
        subjects = [s for s, m in enumerate(self.models) if m is not None]
        self._job = _Job(job.tag, tuple(subjects[k] for k in job.looked), deque())

    def _collect(self, points: FloatArray, taken: BoolArray) -> Prediction | None:
        """A background result that came back, its points followed to this frame."""
        if self.identifier is None or self._job is None:
            return None
        try:
            got = self.identifier.poll()
        except MocapLabelError as exc:  # the identifier failed: search inline from now on
            log.warning("identification off the labeling path failed (%s); searching inline", exc)
            self.identifier = None
            self._job = None
            return None
        job = self._job
        if len(job.frames) > MAX_LAG_S * self.rate:
            self._job = None
            return None
        if got is None:
            return None
        tag, result = got
        if tag != job.tag:
            return None
        self._job = None
        start = np.full((len(self.subject_of), 3), np.nan)
        first_points = job.frames[0][0] if job.frames else points
        for k, s in enumerate(job.looked):
            a = result.subjects[k].assign
            ok = a >= 0
            start[self.cols[s][ok]] = first_points[a[ok]]
            self._backoff(s, bool(ok.any()))
        frames = [*list(job.frames)[1:], (points, ~taken)]
        where = follow_points(start, frames, FOLLOW_FIRST_MM, FOLLOW_MM)
        return self._prediction(where, points)

    def _placed(self, job: IdentifyJob, result: object, points: FloatArray) -> Prediction:
        where = np.full(len(self.subject_of), -1, dtype=np.intp)
        subjects = [s for s, m in enumerate(self.models) if m is not None]
        for k, idx in enumerate(job.looked):
            s = subjects[idx]
            a = result.subjects[k].assign  # type: ignore[attr-defined]
            where[self.cols[s]] = a
            self._backoff(s, bool((a >= 0).any()))
        return self._prediction(where, points)

    def _backoff(self, s: int, found: bool) -> None:
        slowest = max(self.every, round(SLOWEST_S * self.rate))
        self.wait[s] = self.every if found else min(2 * self.wait[s], slowest)

    @staticmethod
    def _prediction(where: IntArray, points: FloatArray) -> Prediction:
        ok = where >= 0
        mu = np.full((where.shape[0], 3), np.nan)
        mu[ok] = points[where[ok]]
        return Prediction(mu, np.where(ok, FOUND_SD_MM**2, np.inf), ok)

    @staticmethod
    def _merge(a: Prediction | None, b: Prediction) -> Prediction:
        if a is None:
            return b
        take = b.ok & ~a.ok
        return Prediction(
            np.where(take[:, None], b.mu, a.mu), np.where(take, b.var, a.var), a.ok | b.ok
        )
