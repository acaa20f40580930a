"""The labeler: one frame is predict → assign → pose → find → assign → verify → acquire →
recover → update.

1. **predict** (:mod:`.predict`): each marker's Kalman filter says where its point should be.
2. **assign** (:mod:`.assign`): a first assignment of the frame on motion alone.
3. **pose** (:mod:`.pose`): each marker's rigid neighbourhood is fitted to its partners'
   points of that assignment: where the body puts the marker.
4. **find** (:mod:`.find`): lost markers (no motion, no body) looked for by identification
   from subject models.
5. **assign** again, on the mixture of motion, body and found predictions: this is the frame's
   labeling. It re-acquires markers after a gap (their body predicts them), undoes swaps (the
   body overrules a motion model that followed the wrong point) and leaves ghosts that fit no
   body unlabeled.
6. **verify** (:mod:`.verify`): markers whose labels break most of their neighbourhoods'
   distances, or their bodies' poses, and neighbours that traded points, compete again for
   the points they hold and the free points near them.
7. **acquire** (:mod:`.acquire`): a marker never placed takes a point nobody explains that
   moves with its subject's body.
8. **recover** (:mod:`.recover`): hidden markers placed by their neighbourhoods' poses.
9. **update** (:mod:`.structure`): filters, pair statistics, neighbourhoods and their shapes.

Started from a labeled first frame, the neighbourhoods come from that frame's shape, each pair
held rigid by the prior on its variance until motion shows otherwise; they are refined from
then on. Started from subject models, the neighbourhoods and shapes come from the models and
every subject is found by identification.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from mocaplabel.core.background import Identifier
from mocaplabel.core.labeler import structure as st
from mocaplabel.core.labeler.acquire import Acquirer
from mocaplabel.core.labeler.assign import assign_frame, components
from mocaplabel.core.labeler.find import Finder, by_distances
from mocaplabel.core.labeler.params import STEPS, LabelerParams
from mocaplabel.core.labeler.pose import Poses, body_prediction, fit_poses, remember
from mocaplabel.core.labeler.predict import adapt_noise, predict
from mocaplabel.core.labeler.recover import recover
from mocaplabel.core.labeler.state import Frame, History, Structure, Tracks
from mocaplabel.core.labeler.verify import compete, contradicted, traded
from mocaplabel.core.model import ModelStack, SubjectModel
from mocaplabel.core.types import FloatArray, FrameResult, IntArray, check_points
from mocaplabel.errors import InputError, LabelingError

log = logging.getLogger("mocaplabel.core.labeler")

#: Frames kept (a uniform sample of all so far) for the models that re-find lost subjects.
SAMPLE_FRAMES = 600
#: An unseen marker's velocity fades with this time constant (s): a hidden marker's filter
#: must not fly off on the last velocity it had.
COAST_S = 0.1


def _subjects(labels: Sequence[str]) -> tuple[list[str], IntArray, list[str]]:
    names = [x.partition(":")[0] if ":" in x else "" for x in labels]
    order = list(dict.fromkeys(names))
    index = {n: i for i, n in enumerate(order)}
    markers = [x.partition(":")[2] if ":" in x else x for x in labels]
    return order, np.array([index[n] for n in names], dtype=np.intp), markers


class Labeler:
    """Online labeling of several interacting people, from a labeled frame or from models.

    Implements :class:`~mocaplabel.core.types.Labeler`. ``without``: optional steps switched
    off (:data:`~.params.STEPS`). ``identifier``: where identification searches run
    (``None``: inside :meth:`label`).
    """

    optional_steps: tuple[str, ...] = STEPS

    def __init__(
        self,
        params: LabelerParams | None = None,
        *,
        name: str = "online",
        without: Sequence[str] = (),
        identifier: Identifier | None = None,
    ) -> None:
        self.params = (params or LabelerParams()).without(*without)
        self.name = name
        self._identifier = identifier
        self._labels: tuple[str, ...] = ()
        self._started = False

    # --- interface ---------------------------------------------------------------------------
    @property
    def labels(self) -> tuple[str, ...]:
        return self._labels

    def start(self, labels: Sequence[str], first_frame: FloatArray, rate: float) -> None:
        """Start from a labeled frame: ``first_frame[m]`` is marker ``labels[m]`` (NaN: absent)."""
        first = np.asarray(first_frame, dtype=np.float64)
        if len(labels) == 0:
            raise InputError("at least one labeled marker is needed")
        if first.shape != (len(labels), 3):
            raise InputError(
                f"first_frame must have shape ({len(labels)}, 3) for {len(labels)} labels, "
                f"got {first.shape}"
            )
        first = np.where(np.all(np.isfinite(first), axis=1)[:, None], first, np.nan)
        self._setup(tuple(str(x) for x in labels), rate, None)
        q = np.full(len(labels), self.params.predict.accel_sd_mm_s2**2)
        self.tracks = Tracks.start(first, q, self.params.predict.measurement_sd_mm**2)
        st.start_from_frame(self.structure, first, self.subject_of)
        self.history.push(first)
        st.choose_partners(self.structure, self.history.ordered(), self.params.structure)
        self._window: list[FloatArray] | None = [first]
        self._rng = np.random.default_rng(0)
        self._next_fit = self.window_frames
        self._from_models = False

    def start_models(self, models: Sequence[SubjectModel], rate: float) -> None:
        """Start from subject models alone: every subject is found by identification."""
        if not models:
            raise InputError("at least one subject model is needed")
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise InputError(f"subject names must be unique, got {names}")
        stack = ModelStack.of(models)
        self._setup(stack.labels, rate, tuple(models))
        n = len(stack.labels)
        mean = np.full((n, n), np.nan)
        sd = np.full((n, n), np.nan)
        template = np.full((n, 3), np.nan)
        for k, model in enumerate(models):
            idx = np.flatnonzero(self.subject_of == k)
            mean[np.ix_(idx, idx)] = model.mean
            sd[np.ix_(idx, idx)] = model.sd
            template[idx] = model.template
        q = np.maximum(
            np.concatenate([m.process_noise for m in models]), self.params.predict.accel_sd_mm_s2**2
        )
        self.tracks = Tracks.start(
            np.full((n, 3), np.nan), q, self.params.predict.measurement_sd_mm**2
        )
        st.start_from_models(self.structure, mean, sd, template, self.subject_of)
        st.choose_partners(self.structure, template[None], self.params.structure)
        self._window = None
        self._from_models = True

    def label(self, points: FloatArray, *, elapsed: int = 1) -> FrameResult:
        """Label the next frame; ``elapsed`` frames have passed since the last one."""
        if not self._started:
            raise LabelingError("label() called before start(): start from a labeled frame first")
        pts = check_points(points)
        if int(elapsed) != elapsed or elapsed < 1:
            raise InputError(f"elapsed must be a positive number of frames, got {elapsed!r}")
        frame = Frame(
            pts, elapsed / self.rate, predict(self.tracks, elapsed / self.rate, self.params.predict)
        )
        # no step needs a tree of the points (each finds its neighbours itself): verify's
        # competition only needs to know that free points near the contradicted may compete
        near = True if pts.shape[0] else None
        self._assign(frame, None)
        self._pose(frame)
        self._find(frame)
        if frame.body is not None or frame.found is not None:
            self._assign(frame, None)
        self._verify(frame, near)
        acquired = self._acquire(frame)
        poses = self._recover(frame)
        self._update(frame, poses, acquired, int(elapsed))
        conf = np.where(
            frame.measured, 1.0 / (1.0 + np.exp(np.minimum(frame.cost, 50.0))), frame.recovered_conf
        )
        return frame.result(conf)

    # --- extras ------------------------------------------------------------------------------
    def use_identifier(self, identifier: Identifier | None) -> None:
        """Run identification searches there from now on (``None``: inside :meth:`label`)."""
        self._identifier = identifier
        if self._started:
            self.finder.identifier = identifier

    @property
    def identifier(self) -> Identifier | None:
        return self.finder.identifier if self._started else self._identifier

    def __getstate__(self) -> dict[str, object]:
        """Pickled without its identifier (see :meth:`Finder.__getstate__`)."""
        state = self.__dict__.copy()
        state["_identifier"] = None
        return state

    def body_scale(self) -> FloatArray:
        """``(M,)`` largest distance between markers of each marker's neighbourhood (mm)."""
        ref = np.where(self.structure.ref_ok[:, :, None], self.structure.ref, np.nan)
        d = np.linalg.norm(ref[:, :, None, :] - ref[:, None, :, :], axis=3)
        with np.errstate(invalid="ignore"):
            scale = np.nanmax(np.where(np.isfinite(d), d, -np.inf), axis=(1, 2))
        return np.where(np.isfinite(scale) & (scale > 0), scale, np.nan)

    # --- steps -------------------------------------------------------------------------------
    def _setup(
        self, labels: tuple[str, ...], rate: float, models: tuple[SubjectModel, ...] | None
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise InputError(f"frame rate must be a positive number, got {rate!r}")
        p = self.params
        self._labels = labels
        self.rate = float(rate)
        self.subject_names, self.subject_of, self.marker_names = _subjects(labels)
        n = len(labels)
        self.structure = Structure.empty(n, p.structure.partners, p.structure.rigid_sd_mm**2)
        self.refresh_frames = max(1, round(p.structure.refresh_s * self.rate))
        self.history = History.empty(max(p.acquire.frames, self.refresh_frames), n)
        self.acquirer = Acquirer(self.marker_names, self.subject_of, p.acquire)
        self.finder = Finder(
            self.subject_of, self.subject_names, self.rate, p.identify, models, self._identifier
        )
        self.frame_no = 0
        self.window_frames = max(3, round(p.identify.window_s * self.rate))
        self._started = True

    def _assign(self, frame: Frame, tree: cKDTree | None) -> None:
        comps = components(
            frame.motion,
            frame.body,
            frame.found,
            self.params.predict.measurement_sd_mm**2,
            self.params.assign,
        )
        assign, cost = assign_frame(frame.points, comps, self.params.assign, tree=tree)
        frame.set_assignment(assign, cost)

    def _pose(self, frame: Frame) -> None:
        if self.structure.built and self.params.runs("pose"):
            poses = fit_poses(
                self.structure, frame.positions, frame.measured, self.params.structure.shape_s
            )
            hidden_s = np.minimum(self.tracks.unseen, 1 << 20) / self.rate
            frame.body = body_prediction(
                self.structure,
                poses,
                self.params.assign.body_sd_floor_mm,
                hidden_s,
                self.params.structure.shape_s,
                self.params.predict.max_sd_mm,
            )

    def _find(self, frame: Frame) -> None:
        if not self.params.runs("identify"):
            return
        lost = ~frame.motion.ok & (self.tracks.ever | self._from_models)
        if not lost.any() and self.finder._job is None:
            return
        holds = frame.measured & ~lost
        taken = np.zeros(frame.points.shape[0], dtype=bool)
        taken[frame.assign[holds]] = True
        known = np.where(holds[:, None], frame.positions, np.nan)
        found = by_distances(
            self.structure, frame.points, ~taken, lost, known, self.params.structure.rigid_sd_mm
        )
        if self.finder.has_models():
            more = self.finder.find(self.frame_no, frame.points, lost & ~found.ok, taken, known)
            found = found if more is None else Finder._merge(found, more)
        frame.found = found if found.ok.any() else None

    def _verify(self, frame: Frame, tree: cKDTree | bool | None) -> None:
        if not (self.structure.built and self.params.runs("verify")):
            return
        s, body = self.structure, frame.body
        bad = contradicted(s, frame.positions, frame.measured, self.params.verify, body)
        bad |= traded(s, frame.positions, frame.measured, self.params.verify)
        if bad.any():
            assign = compete(
                s,
                frame.points,
                frame.assign,
                bad,
                tree,
                frame.motion.mu,
                frame.motion.var,
                frame.motion.ok,
                body,
            )
            if not np.array_equal(assign, frame.assign):
                frame.set_assignment(assign, frame.cost)

    def _acquire(self, frame: Frame) -> list[tuple[int, int]]:
        if not self.params.runs("acquire"):
            return []
        # markers nothing else can place: never seen, or lost with neither body nor distances
        unplaced = ~frame.measured & ~frame.motion.ok
        for pred in (frame.body, frame.found):
            if pred is not None:
                unplaced &= ~pred.ok
        if not unplaced.any():
            return []
        taken = np.zeros(frame.points.shape[0], dtype=bool)
        taken[frame.assign[frame.measured]] = True
        free = np.flatnonzero(~taken)
        # the frames the acquirer reads, this one last (not the whole history: a copy a frame)
        earlier = self.history.last(self.acquirer.window - 1)
        window = np.concatenate([earlier, frame.positions[None]], axis=0)
        pairs = self.acquirer.acquire(frame.points, free, window, unplaced)
        if pairs:
            assign = frame.assign.copy()
            for m, q in pairs:
                assign[m] = q
                log.info("%s acquired from a point that moves with its body", self._labels[m])
            frame.set_assignment(assign, np.where(assign >= 0, frame.cost, 0.0))
        return pairs

    def _recover(self, frame: Frame) -> Poses:
        n = len(self._labels)
        if self.structure.built:
            poses = fit_poses(
                self.structure, frame.positions, frame.measured, self.params.structure.shape_s
            )
        else:
            poses = Poses.none(n, self.structure.partners.shape[1])
        unseen_s = (self.tracks.unseen + 1) / self.rate
        frame.recovered, frame.recovered_conf = recover(
            self.structure,
            poses,
            frame.motion,
            frame.positions,
            frame.measured,
            unseen_s,
            self.params.recover,
        )
        return poses

    def _update(
        self, frame: Frame, poses: Poses, acquired: list[tuple[int, int]], elapsed: int
    ) -> None:
        p = self.params
        t = self.tracks
        measured = frame.measured
        restart = measured & ~frame.motion.ok  # back after being lost: start afresh
        t.kalman.alive[restart] = False
        adapt_noise(t, measured, frame.positions, p.predict)
        t.kalman.update(measured, np.where(measured[:, None], frame.positions, 0.0))
        t.kalman.damp_velocity(~measured, math.exp(-frame.dt / COAST_S))
        t.unseen = np.where(measured, 0, t.unseen + elapsed)
        t.ever |= measured
        s = self.structure
        alpha = min(1.0, frame.dt / p.structure.memory_s)
        beta = min(1.0, frame.dt / p.structure.shape_s)
        st.update_statistics(s, frame.positions, measured, alpha)
        # clearly loose partners leave at once; those only a little loose, at the next choice
        loose = st.drop_loose(s, st.MUTUAL_FACTOR * p.structure.rigid_sd_mm)
        if s.built:
            st.update_shapes(s, poses.r, poses.t, poses.full, frame.positions, measured, beta)
            remember(s, poses, frame.dt)
        self.frame_no += 1
        self.history.push(frame.positions)
        for m, _ in acquired:  # its statistics from the frames its point was followed in
            window = self.history.ordered()[-self.params.acquire.frames :].copy()
            window[:, m] = self.acquirer.paths_of[m]
            st.add_marker(s, m, window, self.subject_of)
        # chosen again when a neighbourhood lost a partner: the motion that showed it loose
        # shows which pairs stayed rigid, for every marker
        if self.frame_no % self.refresh_frames == 0 or acquired or loose.size or not s.built:
            st.choose_partners(s, self.history.ordered(), p.structure)
        if self._window is not None:
            self._keep_frame(frame.positions)
            if self.frame_no >= self._next_fit:
                # at 1, 2, 4, 8... windows: the models change most while the motion is new
                self._next_fit = 2 * self.frame_no
                markers = [[self.marker_names[i] for i in cols] for cols in self.finder.cols]
                self.finder.refit(np.stack(self._window), markers)
        self.finder.step_fits()

    def _keep_frame(self, positions: FloatArray) -> None:
        """Keep a uniform sample of every frame labeled so far, at most :data:`SAMPLE_FRAMES`
        (reservoir sampling, seeded): the models of re-finding see every posture met, not only
        the calm first seconds."""
        assert self._window is not None
        if len(self._window) < SAMPLE_FRAMES:
            self._window.append(positions)
            return
        k = int(self._rng.integers(0, self.frame_no + 1))
        if k < SAMPLE_FRAMES:
            self._window[k] = positions
