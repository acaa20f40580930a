"""The labeler's compiled kernels: the same results as their Python (the same code, run by the
interpreter), and as the search they replace; the warm-up reaches all of them."""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterator
from types import ModuleType

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher
from scipy.spatial import cKDTree

import mocaplabel.core.labeler as labeler_package
from mocaplabel.core import background, motion, tracks
from mocaplabel.core.labeler import assign, pose
from mocaplabel.core.labeler.assign import NEIGHBOURS, Component, pair_costs, solve
from mocaplabel.core.labeler.params import AssignParams
from mocaplabel.core.labeler.pipeline import Labeler
from mocaplabel.core.labeler.pose import fit_poses
from mocaplabel.core.labeler.state import Prediction, Structure
from mocaplabel.core.labeler.warmup import _scene, warm_up
from mocaplabel.core.tracks import TrackParams, UnlabeledTracker
from mocaplabel.core.types import FloatArray, FrameResult
from mocaplabel.errors import ConfigError

MODULES: list[ModuleType] = [
    *(
        importlib.import_module(f"{labeler_package.__name__}.{m.name}")
        for m in pkgutil.iter_modules(labeler_package.__path__)
    ),
    motion,
    tracks,
    background,
    importlib.import_module("mocaplabel.core.kernels"),
]


def _kernels(module: ModuleType) -> Iterator[tuple[str, CPUDispatcher]]:
    for name, obj in vars(module).items():
        if isinstance(obj, CPUDispatcher):
            yield name, obj


@pytest.fixture
def interpreted(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every compiled kernel the labeler calls replaced by its Python function (numpy's
    scalars warn where the compiled code divides by zero to inf, as numpy's arrays do)."""
    for module in MODULES:
        for name, kernel in _kernels(module):
            monkeypatch.setattr(module, name, kernel.py_func)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        yield


def _label(frames: FloatArray, labels: list[str], rate: float) -> list[FrameResult]:
    lab = Labeler()
    lab.start(labels, frames[0], rate)
    rng = np.random.default_rng(1)
    out = []
    for t in range(1, frames.shape[0]):
        pts = frames[t][np.all(np.isfinite(frames[t]), axis=1)]
        ghost = pts[:1] + np.array([0.0, 60.0, 0.0])
        out.append(lab.label(np.concatenate([pts, ghost])[rng.permutation(pts.shape[0] + 1)]))
    return out


def _same(a: list[FrameResult], b: list[FrameResult]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.point_index, y.point_index)
        np.testing.assert_array_equal(x.positions, y.positions)
        np.testing.assert_array_equal(x.confidence, y.confidence)
        np.testing.assert_array_equal(x.flags, y.flags)


@pytest.fixture(scope="module")
def compiled_run() -> tuple[list[str], FloatArray, list[FrameResult]]:
    labels, frames = _scene()
    frames = frames[:45]  # acquisition, a lost marker found again, a competition, a refresh
    return labels, frames, _label(frames, labels, 30.0)


def test_the_whole_frame_interpreted_labels_bit_for_bit_as_compiled(
    compiled_run: tuple[list[str], FloatArray, list[FrameResult]], interpreted: None
) -> None:
    """The warm-up's scene (every step runs) labeled with every kernel interpreted: every
    frame's points, positions and confidences are the compiled run's, to the last bit."""
    labels, frames, compiled = compiled_run
    assert not isinstance(pose._fit_all, CPUDispatcher)  # the Python function runs
    _same(_label(frames, labels, 30.0), compiled)


def _random_components(
    rng: np.random.Generator, n_markers: int, points: FloatArray
) -> list[Component]:
    """Motion, body and fused-like components around the points (some markers unpredicted)."""
    truth = points[rng.permutation(points.shape[0])[:n_markers]]
    motion_mu = truth + rng.normal(0.0, 5.0, truth.shape)
    body_mu = truth + rng.normal(0.0, 5.0, truth.shape)
    ok = rng.random(n_markers) < 0.9
    var = rng.uniform(4.0, 400.0, n_markers)
    wide = np.where(ok, 625.0, np.inf)
    return [
        Component(motion_mu, wide, float(np.log(0.05)), ok),
        Component(motion_mu, np.where(ok, var, np.inf), float(np.log(0.95)), ok),
        Component(body_mu, rng.uniform(2.0, 50.0, n_markers), float(np.log(0.05)), ok),
    ]


def _pairs_by_tree(
    points: FloatArray, comps: list[Component], p: AssignParams
) -> tuple[list[int], list[int], list[float]]:
    """What pair_costs computes, searched with a k-d tree (its specification)."""
    limit = assign._threshold(p)
    tree = cKDTree(points)
    k = min(NEIGHBOURS, points.shape[0])
    n_markers = comps[0].mu.shape[0]
    base, radius = [], []
    for c in comps:
        var = np.where(c.ok, c.var, 1.0)
        b = 1.5 * (assign._LOG_2PI + np.log(var)) - c.logw
        good = c.ok & (limit - b > 0)
        base.append(np.where(good, b, np.inf))
        radius.append(np.where(good, np.sqrt(2.0 * var * np.maximum(limit - b, 0.0)), -1.0))
    cand: list[set[int]] = [set() for _ in range(n_markers)]
    groups: dict[int, list[int]] = {}
    for i, c in enumerate(comps):
        groups.setdefault(id(c.mu), []).append(i)
    for members in groups.values():
        reach = np.max([radius[i] for i in members], axis=0)
        idx = np.flatnonzero(reach > 0)
        if idx.size == 0:
            continue
        mu = comps[members[0]].mu[idx]
        _, near = tree.query(mu, k=k, distance_upper_bound=float(reach[idx].max()))
        for at, row in zip(idx.tolist(), np.asarray(near).reshape(idx.size, k), strict=True):
            cand[at].update(int(q) for q in row if q < points.shape[0])
    rows: list[int] = []
    cols: list[int] = []
    costs: list[float] = []
    for m in range(n_markers):
        for q in sorted(cand[m]):
            best = min(
                base[i][m] + float(np.sum((points[q] - c.mu[m]) ** 2)) / (2.0 * c.var[m]) - limit
                for i, c in enumerate(comps)
            )
            if best < 0.0:
                rows.append(m)
                cols.append(q)
                costs.append(float(best))
    return rows, cols, costs


@pytest.mark.parametrize("seed", range(6))
def test_pair_search_finds_the_k_d_trees_neighbours(seed: int) -> None:
    """On random scenes (clusters of points, a few far apart) the compiled sweep finds the
    same pairs as the k-d tree it replaces, at costs equal to rounding."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-3000.0, 3000.0, (6, 3))
    points = (centres[:, None, :] + rng.normal(0.0, 80.0, (6, 12, 3))).reshape(-1, 3)
    comps = _random_components(rng, 50, points)
    p = AssignParams()
    rows, cols, cost = pair_costs(points, comps, p)
    want_rows, want_cols, want_cost = _pairs_by_tree(points, comps, p)
    assert rows.tolist() == want_rows
    assert cols.tolist() == want_cols
    np.testing.assert_allclose(cost, want_cost, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_pair_costs_and_solve_interpreted_are_the_compiled(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 300.0, (40, 3))
    comps = _random_components(rng, 30, points)
    p = AssignParams()
    compiled = pair_costs(points, comps, p)
    assigned = solve(30, 40, *compiled)
    for module in (assign,):
        for name, kernel in _kernels(module):
            monkeypatch.setattr(module, name, kernel.py_func)
    for got, want in zip(pair_costs(points, comps, p), compiled, strict=True):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(solve(30, 40, *compiled), assigned, strict=True):
        np.testing.assert_array_equal(got, want)


def _moving_structure(rng: np.random.Generator) -> tuple[Structure, FloatArray]:
    """Twenty markers of two rigid bodies with learned neighbourhoods, and a frame of them."""
    from mocaplabel.core.labeler import structure as st
    from mocaplabel.core.labeler.params import StructureParams

    shape = rng.uniform(-150.0, 150.0, (20, 3)) + np.repeat([[0.0, 0, 0], [900.0, 0, 0]], 10, 0)
    subject = np.repeat([0, 1], 10)
    s = Structure.empty(20, 5, 100.0)
    st.start_from_frame(s, shape, subject)
    for _ in range(5):
        st.update_statistics(s, shape + rng.normal(0.0, 0.5, shape.shape), np.ones(20, bool), 0.1)
    st.choose_partners(s, shape[None], StructureParams())
    return s, shape + np.array([10.0, -20.0, 5.0])


def test_a_second_fit_on_the_same_neighbourhoods_equals_a_fresh_one() -> None:
    """The frame's poses fitted again after a few labels changed (the kept fits reused where no
    partner's point changed) are those of a fit from nothing on the same structure."""
    rng = np.random.default_rng(3)
    s, pos = _moving_structure(rng)
    measured = np.ones(20, dtype=bool)
    measured[4] = False
    fit_poses(s, np.where(measured[:, None], pos, np.nan), measured, 1.0)
    later = pos.copy()
    later[7] += [0.0, 3.0, 0.0]  # a partner's label moved to another point
    measured[4], measured[12] = True, False
    again = fit_poses(s, np.where(measured[:, None], later, np.nan), measured, 1.0)
    fresh_structure = Structure(**{f: getattr(s, f) for f in Structure.__dataclass_fields__})
    fresh_structure._fits = None
    fresh = fit_poses(fresh_structure, np.where(measured[:, None], later, np.nan), measured, 1.0)
    for name in ("est", "ok", "rms", "used", "r", "t", "full", "lever"):
        np.testing.assert_array_equal(getattr(again, name), getattr(fresh, name))
    assert again.ok[:4].all()


def test_the_fits_handed_out_are_not_the_kept_ones() -> None:
    """Changing a returned pose does not change the next call's."""
    rng = np.random.default_rng(4)
    s, pos = _moving_structure(rng)
    measured = np.ones(20, dtype=bool)
    first = fit_poses(s, pos, measured, 1.0)
    want = first.est.copy()
    first.est[:] = 0.0
    second = fit_poses(s, pos, measured, 1.0)
    np.testing.assert_array_equal(second.est, want)


def test_unlabeled_tracker_interpreted_is_the_compiled(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(5)
    frames = [rng.normal(0.0, 100.0, (int(rng.integers(0, 6)), 3)) for _ in range(30)]

    def ids(tracker: UnlabeledTracker) -> list[list[int]]:
        return [tracker.update(f).tolist() for f in frames]

    compiled = ids(UnlabeledTracker(TrackParams(gate_mm=150.0, max_missed=1)))
    for name, kernel in _kernels(tracks):
        monkeypatch.setattr(tracks, name, kernel.py_func)
    with np.errstate(all="ignore"):
        assert ids(UnlabeledTracker(TrackParams(gate_mm=150.0, max_missed=1))) == compiled


def test_follow_points_interpreted_is_the_compiled(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(6)
    where = rng.normal(0.0, 200.0, (12, 3))
    start = where.copy()
    start[::3] = np.nan  # nothing to follow
    frames = []
    for _ in range(8):
        where = where + rng.normal(0.0, 4.0, (12, 3))
        order = rng.permutation(12)
        frames.append((where[order], rng.random(12) < 0.8))
    compiled = background.follow_points(start, frames, 40.0, 20.0)
    for name, kernel in _kernels(background):
        monkeypatch.setattr(background, name, kernel.py_func)
    np.testing.assert_array_equal(background.follow_points(start, frames, 40.0, 20.0), compiled)
    assert (compiled >= 0).any()


def test_kalman_bank_interpreted_is_the_compiled(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)

    def run() -> list[FloatArray]:
        bank = motion.KalmanBank.create(rng_start.copy(), np.zeros((6, 3)), np.full(6, 9e6), 1.0)
        out = []
        for y in ys:
            bank.predict(1 / 120)
            seen = np.all(np.isfinite(y), axis=1)
            bank.update(seen, np.where(seen[:, None], y, 0.0))
            out += [bank.pos.copy(), bank.p00.copy(), bank.p11.copy()]
        return out

    rng_start = rng.normal(0.0, 100.0, (6, 3))
    rng_start[2] = np.nan  # started by its first measurement
    ys = [rng_start + rng.normal(0.0, 2.0, (6, 3)) * (t + 1) for t in range(10)]
    compiled = run()
    for name, kernel in _kernels(motion):
        monkeypatch.setattr(motion, name, kernel.py_func)
    for got, want in zip(run(), compiled, strict=True):
        np.testing.assert_array_equal(got, want)


def _signatures() -> int:
    return sum(len(kernel.signatures) for m in MODULES for _, kernel in _kernels(m))


def test_after_the_warm_up_labeling_compiles_nothing_more() -> None:
    """Labeling a scene after :func:`warm_up` (markers lost and found, points traded, partners
    chosen again) needs no kernel that was not yet compiled or loaded."""
    warm_up()
    before = _signatures()
    rng = np.random.default_rng(8)
    labels, frames = _scene()
    frames = frames + rng.normal(0.0, 1.0, frames.shape)
    frames[20:30, 4] = np.nan
    _label(frames, labels, 30.0)
    assert _signatures() == before


def test_after_the_warm_up_the_first_labeler_and_its_filters_compile_nothing_more() -> None:
    """The first labeler (``online``) shares the motion model, the rigid fit and the tracker of
    unlabeled points: after its own :func:`warm_up` neither it (frames skipped too) nor a filter
    update with read-only per-marker variances loads another kernel."""
    from mocaplabel.core.motion import KalmanBank
    from mocaplabel.core.online import OnlineLabeler

    warm_up(("online",))
    before = _signatures()
    rng = np.random.default_rng(10)
    labels, frames = _scene()
    frames = frames + rng.normal(0.0, 1.0, frames.shape)
    frames[50:60, 6] = np.nan
    lab = OnlineLabeler()
    lab.start(labels, frames[0], 30.0)
    for t in range(1, frames.shape[0]):
        lab.label(frames[t][np.all(np.isfinite(frames[t]), axis=1)], elapsed=1 + t % 2)
    bank = KalmanBank.create(frames[0, 1:], np.zeros((19, 3)), np.full(19, 10.0), 1.0)
    bank.predict(1 / 30)
    r = np.full(19, 4.0)
    r.flags.writeable = False
    bank.update(np.ones(19, dtype=bool), frames[1, 1:], r)
    assert _signatures() == before


def test_a_warm_up_for_an_unknown_labeler_is_refused() -> None:
    with pytest.raises(ConfigError, match="no warm-up for 'closest-point'"):
        warm_up(("closest-point",))


def test_the_prediction_dataclass_is_what_kernels_return() -> None:
    """The compiled steps hand back the dataclasses the pipeline reads (a smoke test of the
    body prediction's wrapper on an empty structure)."""
    s = Structure.empty(3, 3, 100.0)
    poses = pose.Poses.none(3, 3)
    body = pose.body_prediction(s, poses, 1.5, np.zeros(3), 1.0, 25.0)
    assert isinstance(body, Prediction)
    assert not body.ok.any() and np.isinf(body.var).all()


def test_the_frame_result_is_the_one_from_the_assignment() -> None:
    """:meth:`Frame.result` builds what :meth:`FrameResult.from_assignment` builds."""
    from mocaplabel.core.labeler.state import Frame

    rng = np.random.default_rng(9)
    points = rng.normal(0.0, 100.0, (12, 3))
    assign = np.array([3, -1, 0, 7, -1, -1, 11, 2], dtype=np.intp)
    frame = Frame(points, 1 / 120, Prediction.none(8))
    frame.set_assignment(assign, np.zeros(8))
    frame.recovered = np.where(rng.random((8, 1)) < 0.5, rng.normal(0.0, 1.0, (8, 3)), np.nan)
    conf = rng.random(8)
    got = frame.result(conf)
    want = FrameResult.from_assignment(points, assign, frame.recovered, conf)
    for name in ("positions", "flags", "point_index", "confidence", "unlabeled"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        assert getattr(got, name).dtype == getattr(want, name).dtype
