"""Automatic identification from subject models: any pose, several people, ghosts, mirrors."""

from __future__ import annotations

import dataclasses
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from mocaplabel.core import identify as identify_module
from mocaplabel.core.identify import (
    Identification,
    IdentifyParams,
    identify,
    label_points,
    prepare,
)
from mocaplabel.core.model import SubjectModel, fit_subject_model
from mocaplabel.errors import InputError
from mocaplabel.io.recording import split_label
from mocaplabel.sim.scene import Scene
from mocaplabel.sim.synthetic import synthetic_subject
from tests.conftest import require_shared

FloatArray = npt.NDArray[np.float64]


@cache
def ada_recording() -> FloatArray:
    return synthetic_subject("Ada", "mix", n_frames=900, seed=1).positions


@cache
def ada() -> SubjectModel:
    rec = synthetic_subject("Ada", "mix", n_frames=900, seed=1)
    return fit_subject_model(rec.positions, rec.marker_names, "Ada", rec.rate)


def shuffled(x: FloatArray, seed: int) -> tuple[FloatArray, npt.NDArray[np.intp]]:
    """Points in random order and, per marker, the index of its point."""
    perm = np.random.default_rng(seed).permutation(x.shape[0])
    return x[perm], np.argsort(perm)


def test_single_subject_any_rigid_motion() -> None:
    """Every marker is found in any orientation and position, from no labeled frame."""
    model = ada()
    for k, t in enumerate([40, 300, 610, 880]):
        rot = Rotation.random(random_state=k).as_matrix()
        x = ada_recording()[t] @ rot.T + np.array([3000.0, -2000.0, 500.0]) * k
        pts, where = shuffled(x, k)
        found = identify([model], pts).subjects[0]
        assert np.array_equal(found.assign, where), f"frame {t}"
        assert found.found and found.score > 0.8
        assert np.all(found.body_found)


def test_chain_ranges_option() -> None:
    """Motion-independent cross-body bounds find the same single subject."""
    model = ada()
    pts, where = shuffled(ada_recording()[610], 2)
    found = identify([model], pts, params=IdentifyParams(chain_ranges=True)).subjects[0]
    assert np.array_equal(found.assign, where)


def test_chain_ranges_raise_the_upper_bounds_and_keep_the_lower_ones() -> None:
    """Cross-body pairs: with ``chain_ranges`` the upper end of the allowed range is the chain
    of rigid links (never below the training's), the lower end stays the training's, or with
    ``chain_keep_min`` off is gone."""
    from mocaplabel.core.identify import _cross_tables

    model = ada()
    plain = _cross_tables(model, IdentifyParams()).stack
    chain = _cross_tables(model, IdentifyParams(chain_ranges=True)).stack
    open_lo = _cross_tables(model, IdentifyParams(chain_ranges=True, chain_keep_min=False)).stack
    known = np.isfinite(plain[0])
    assert np.array_equal(chain[0][known], plain[0][known])
    assert np.all(chain[1][known] >= plain[1][known])
    assert np.any(chain[1][known] > plain[1][known] + 50.0)
    assert np.all(open_lo[0][known] == -np.inf)
    assert np.array_equal(open_lo[1][known], chain[1][known])


def test_chain_ranges_find_a_pose_the_training_window_never_saw() -> None:
    """A model fitted to the first 50 frames (the labeler's own training window) knows only
    their poses. At frame 620 the training ranges lose 7 markers and take one wrong point; the
    chain of rigid links finds all but one, wrong none (main pass only)."""
    rec = synthetic_subject("Ada", "mix", n_frames=900, seed=1)
    model = fit_subject_model(rec.positions[:50], rec.marker_names, "Ada", rec.rate)
    pts, where = shuffled(rec.positions[620], 3)
    got = {}
    for chain in (False, True):
        params = IdentifyParams(chain_ranges=chain, relaxed_pass=False)
        a = identify([model], pts, params=params).subjects[0].assign
        got[chain] = (int(np.sum(a == where)), int(np.sum((a >= 0) & (a != where))))
    assert got[True][0] >= 44 and got[True][1] == 0
    assert got[False][0] <= 38


def lelb_moved() -> tuple[FloatArray, int]:
    """Ada's frame 300 with LELB placed again 15 mm farther out, and LELB's index."""
    x = ada_recording()[300].copy()
    m = ada().markers.index("LELB")
    out = x[m] - np.nanmean(x, axis=0)
    x[m] += 15.0 * out / np.linalg.norm(out)
    return x, m


def test_relaxed_pass_finds_a_marker_placed_again_off_the_model() -> None:
    """A marker re-placed 15 mm off where the model learned it (another session) breaks its
    3-marker body in the main pass; the relaxed pass, anchored on the markers found, allows
    ``relaxed_tol_mm`` and finds it (with the main pass's 6 mm it stays unfound)."""
    model = ada()
    x, m = lelb_moved()
    pts, where = shuffled(x, 5)
    for tol, found in ((16.0, True), (6.0, False)):
        got = identify([model], pts, params=IdentifyParams(relaxed_tol_mm=tol)).subjects[0]
        others = np.arange(model.n_markers) != m
        assert np.array_equal(got.assign[others], where[others])
        assert (got.assign[m] == where[m]) == found


def test_missing_markers_and_ghosts() -> None:
    """Hidden markers are left unassigned; ghosts near the body are not taken."""
    model = ada()
    rng = np.random.default_rng(5)
    x = ada_recording()[450]
    hidden = np.array([2, 17, 30])
    keep = np.setdiff1d(np.arange(45), hidden)
    ghosts = x[rng.choice(45, 6)] + rng.normal(0.0, 40.0, (6, 3))
    pts = np.concatenate([x[keep], ghosts])
    found = identify([model], pts).subjects[0]
    assert np.all(found.assign[hidden] == -1)
    assert np.array_equal(found.assign[keep], np.arange(keep.size))
    assert not np.any(found.assign >= keep.size)  # no ghost labeled


def test_mirrored_subject_is_rejected() -> None:
    """Distances cannot tell a subject from its mirror image; the template's handedness can."""
    model = ada()
    for t in (100, 500):
        pts = ada_recording()[t] * np.array([-1.0, 1.0, 1.0])
        found = identify([model], pts).subjects[0]
        assert not found.found


def test_a_leg_on_the_other_legs_points_is_taken_back() -> None:
    """A hypothesis with the right lower leg's markers on the left one's points: the right
    foot's rigid cluster fits the template far better mirrored, so the bodies holding its
    markers lose their score and the markers only they hold give their points back; the rest
    of the hypothesis stands. Placed right, or with ``mirror_veto_mm`` = 0, nothing changes."""
    from mocaplabel.core.identify import _unflip

    model = ada()
    p = IdentifyParams()
    names = list(model.markers)
    leg = ("KNE", "SHN", "TIB", "ANK", "HEE", "TOE", "MT5")
    right = [names.index("R" + n) for n in leg]
    left = [names.index("L" + n) for n in leg]
    foot = [names.index(n) for n in ("RANK", "RHEE", "RTOE", "RMT5")]
    n_b = len(model.bodies)
    for t in (100, 500):
        pos = ada_recording()[t].copy()
        assign = np.arange(model.n_markers)
        score = np.ones(n_b)
        _unflip(model, assign, score, pos, model.n_markers, p)
        assert np.array_equal(assign, np.arange(model.n_markers)) and np.all(score == 1.0)
        pos[right] = pos[left]
        pos[left] = np.nan
        assign[right] = assign[left]
        assign[left] = -1
        for q, changed in ((p, True), (dataclasses.replace(p, mirror_veto_mm=0.0), False)):
            a, sc, ps = assign.copy(), score.copy(), pos.copy()
            _unflip(model, a, sc, ps, model.n_markers, q)
            assert np.all(a[foot] == -1) == changed
            assert np.all(np.isnan(ps[foot])) == changed
            holds = np.array([bool(set(b) & set(foot)) for b in model.bodies])
            assert np.all(sc[holds] == 0.0) == changed
            assert np.all(sc[~holds] == 1.0)
            assert np.array_equal(a[: min(left)], assign[: min(left)])  # head to hips stand


def test_cmu_hdm05_kneeling_leg_is_not_taken_mirrored() -> None:
    """CMU/HDM05 at 30 Hz, frame 156: male kneels on his right knee with his feet close. The
    best-scoring hypothesis put his right foot on his left foot's points (every foot body is a
    triangle, its own mirror image); the foot group's mirror veto refuses it. Every marker of
    his legs that is found gets its own point."""
    from mocaplabel.sim.presets import named_scene

    data = require_shared()
    models = scene_models(named_scene("cmu-hdm05", data))
    scene = named_scene("cmu-hdm05", data, downsample=4)
    k = scene.subjects.index("male")
    offset = int(np.flatnonzero(scene.marker_subject == k)[0])
    truth = scene.frame_truth(156)
    legs = [i for i, n in enumerate(models[k].markers) if n[1:] in ("KNE", "ANK", "HEE", "TOE")]
    found = identify(models, scene.frame(156)).subjects[k]
    taken = found.assign[legs]
    assert np.count_nonzero(taken >= 0) >= 4
    assert np.all(truth[taken[taken >= 0]] == offset + np.array(legs)[taken >= 0])


def test_two_instances_of_one_model() -> None:
    """--count 2: one model, two people wearing the marker set; both found, points disjoint."""
    model = ada()
    a = ada_recording()[200]
    b = ada_recording()[700] + np.array([1500.0, 300.0, 0.0])
    pts, where = shuffled(np.concatenate([a, b]), 7)
    twins = model.instances(2)
    ident = identify(twins, pts)
    got = {tuple(s.assign) for s in ident.subjects}
    assert got == {tuple(where[:45]), tuple(where[45:])}
    labels = label_points(twins, ident)
    assert sum(x is not None for x in labels) == 90
    assert {split_label(x)[0] for x in labels if x} == {"Ada", "Ada_2"}


def test_retry_crowd_grows_more_seeds_at_a_cold_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two people from nothing (a cold start): with ``retry_score`` above any score every
    accepted best is poor, so with ``retry_crowd`` each is grown again from up to
    ``retry_seeds`` seeds, as one looked for alone is; without it only ``seeds`` are grown.
    Both find the same two people."""
    import mocaplabel.core.identify as ident

    real = ident._grow_many
    grown: list[int] = []

    def counting(*args: Any, **kwargs: Any) -> Any:
        grown.append(len(args[5]))  # (todo: the seeds grown)
        return real(*args, **kwargs)

    monkeypatch.setattr(ident, "_grow_many", counting)
    a = ada_recording()[200]
    b = ada_recording()[700] + np.array([1500.0, 300.0, 0.0])
    pts, where = shuffled(np.concatenate([a, b]), 7)
    count = {}
    for crowd in (True, False):
        grown.clear()
        par = IdentifyParams(retry_score=1.01, retry_crowd=crowd, settled_score=1.01)
        found = identify(ada().instances(2), pts, params=par)
        assert {tuple(s.assign) for s in found.subjects} == {tuple(where[:45]), tuple(where[45:])}
        count[crowd] = sum(grown)
    assert count[True] > count[False] + 10


def test_exclude_wanted_and_known_reacquire_one_body() -> None:
    """Re-acquisition: one lost body is found given the tracked markers; nothing else moves."""
    model = ada()
    x = ada_recording()[333]
    pts, where = shuffled(x, 3)
    body = list(model.bodies[5])
    wanted = np.zeros(45, dtype=bool)
    wanted[body] = True
    known = x.copy()
    known[body] = np.nan
    exclude = np.ones(45, dtype=bool)
    exclude[where[body]] = False
    found = identify([model], pts, exclude=exclude, wanted=[wanted], known=[known]).subjects[0]
    assert np.array_equal(found.assign[body], where[body])
    assert np.all(found.assign[~wanted] == -1)


def test_known_markers_pick_the_right_person() -> None:
    """With two people of one model, the tracked markers decide whose body a lost one is."""
    model = ada()
    a = ada_recording()[200]
    b = ada_recording()[200] + np.array([700.0, 0.0, 0.0])  # same pose, 0.7 m apart
    pts = np.concatenate([a, b])
    body = list(model.bodies[3])
    wanted = np.zeros(45, dtype=bool)
    wanted[body] = True
    known = b.copy()
    known[body] = np.nan
    exclude = np.ones(90, dtype=bool)
    exclude[body] = False
    exclude[45 + np.array(body)] = False
    found = identify([model], pts, exclude=exclude, wanted=[wanted], known=[known]).subjects[0]
    assert np.array_equal(found.assign[body], 45 + np.array(body))


def _hidden_knee(t: int) -> tuple[FloatArray, FloatArray, npt.NDArray[np.intp], list[int]]:
    """Ada at frame ``t`` with LKNE hidden and LSHN, LTIB unknown (the rest tracked): points,
    known positions, each marker's point, and the two shank markers."""
    model = ada()
    x = ada_recording()[t].copy()
    x[model.markers.index("LKNE")] = np.nan  # NaN rows are no points
    pts, where = shuffled(x, t)
    where[model.markers.index("LKNE")] = -1
    shank = [model.markers.index(n) for n in ("LSHN", "LTIB")]
    known = x.copy()
    known[shank] = np.nan
    return pts, known, where, shank


def test_a_tracked_subject_gets_markers_of_no_matchable_body() -> None:
    """LSHN and LTIB are only in the body LKNE-LSHN-LTIB: with the knee hidden no body can be
    matched, yet the tracked markers say where the subject is, and each shank marker fits the
    distances to its placed mates rigid within ``fill_pair_sd_mm`` (the ankle, the heel): both
    are found."""
    model = ada()
    for t in (40, 300, 610):
        pts, known, where, shank = _hidden_knee(t)
        wanted = np.zeros(45, dtype=bool)
        wanted[shank] = True
        found = identify([model], pts, wanted=[wanted], known=[known]).subjects[0]
        assert np.array_equal(found.assign[shank], where[shank]), f"frame {t}"
        assert np.all(found.assign[~wanted] == -1)


def test_two_markers_with_one_placed_mate_each_are_placed_together() -> None:
    """With ``fill_pair_sd_mm`` 1 the shank markers' only placed rigid mate is the ankle (the knee
    is hidden): alone, neither is placed; together (their own distance the third pair) both are,
    and ``fill_pairs=False`` leaves them unfound."""
    model = ada()
    for t in (40, 300, 610):
        pts, known, where, shank = _hidden_knee(t)
        wanted = np.zeros(45, dtype=bool)
        wanted[shank] = True
        for pairs in (True, False):
            par = IdentifyParams(fill_pair_sd_mm=1.0, fill_pairs=pairs)
            found = identify([model], pts, params=par, wanted=[wanted], known=[known])
            got = found.subjects[0].assign[shank]
            if pairs:
                assert np.array_equal(got, where[shank]), f"frame {t}"
            else:
                assert np.all(got == -1), f"frame {t}"


def _ankle_hub() -> SubjectModel:
    """Ada with her left foot body split into three 3-marker bodies that all hold LANK (the
    clustering of a real foot often ends so: the ankle is the hub of the foot)."""
    model = ada()
    foot = tuple(model.markers.index(n) for n in ("LANK", "LHEE", "LTOE", "LMT5"))
    k = model.bodies.index(foot)
    ank, hee, toe, mt5 = foot
    split: list[tuple[int, ...]] = [(ank, hee, toe), (ank, toe, mt5), (ank, hee, mt5)]
    bodies = [b for i, b in enumerate(model.bodies) if i != k]
    shapes = [s for i, s in enumerate(model.body_shapes) if i != k]
    for b in split:
        rows = model.template[list(b)]
        shapes.append(rows - rows.mean(axis=0))
    return dataclasses.replace(
        model, bodies=tuple(bodies + split), body_shapes=tuple(shapes), mean=np.array(model.mean)
    )


def test_a_hidden_hub_does_not_strand_its_mates() -> None:
    """With LANK, the hub of all three foot bodies, hidden, each body has two markers and none
    can match; the foot's four markers are rigid to each other, so with ``hubless_bodies`` they
    form an extra body that matches without its ankle, and the heel, toe and MT5 are found (the
    rest of Ada tracked). Without it they are not (the fill, which places a marker from its rigid
    mates, is off: Ada's synthetic ankle joint barely moves)."""
    model = _ankle_hub()
    foot = [model.markers.index(n) for n in ("LHEE", "LTOE", "LMT5")]
    for t in (40, 300, 610):
        x = ada_recording()[t].copy()
        x[model.markers.index("LANK")] = np.nan
        pts, where = shuffled(x, t)
        known = x.copy()
        known[foot] = np.nan
        wanted = np.zeros(45, dtype=bool)
        wanted[foot] = True
        for on in (True, False):
            par = IdentifyParams(hubless_bodies=on, fill_min_mates=0)
            found = identify([model], pts, params=par, wanted=[wanted], known=[known])
            got = found.subjects[0]
            assert got.body_found.shape == (len(model.bodies),)  # the given bodies only
            if on:
                assert np.array_equal(got.assign[foot], where[foot]), f"frame {t}"
            else:
                assert np.all(got.assign[foot] == -1), f"frame {t}"


def test_nothing_to_find() -> None:
    model = ada()
    empty = identify([model], np.zeros((0, 3)))
    assert not empty.subjects[0].found and empty.taken().shape == (0,)
    noise = np.random.default_rng(0).uniform(-2000, 2000, (60, 3))
    assert identify([model], noise).subjects[0].n_found < 10


def test_bad_arguments() -> None:
    model = ada()
    with pytest.raises(InputError, match=r"\(P, 3\)"):
        identify([model], np.zeros((4, 2)))
    with pytest.raises(InputError, match="exclude"):
        identify([model], np.zeros((4, 3)), exclude=np.zeros(3, dtype=bool))
    with pytest.raises(InputError, match="wanted"):
        identify([model], np.zeros((4, 3)), wanted=[np.ones(3, dtype=bool)])
    with pytest.raises(InputError, match="known"):
        identify([model], np.zeros((4, 3)), known=[])
    with pytest.raises(InputError, match="one entry per model"):
        identify([model], np.zeros((4, 3)), trained_bodies=[])
    with pytest.raises(InputError, match=r"trained_bodies\[0\]"):
        identify([model], np.zeros((4, 3)), trained_bodies=[len(model.bodies) + 1])
    with pytest.raises(InputError, match="mirror_veto_mm"):
        IdentifyParams(mirror_veto_mm=-1.0)
    with pytest.raises(InputError):
        IdentifyParams(tol_mm=0.0)
    with pytest.raises(InputError, match="retry_seeds"):
        IdentifyParams(retry_seeds=-1)
    with pytest.raises(InputError, match="settled_score"):
        IdentifyParams(settled_score=-0.5)


def scene_models(scene: Scene) -> list[SubjectModel]:
    """One model per scene subject, trained on its true trajectories."""
    out = []
    subj = scene.marker_subject
    for k, name in enumerate(scene.subjects):
        idx = np.flatnonzero(subj == k)
        markers = [split_label(scene.labels[i])[1] for i in idx]
        out.append(fit_subject_model(scene.truth[:, idx], markers, name, scene.rate))
    return out


def cold_start_accuracy(
    scene: Scene, models: list[SubjectModel], frames: npt.NDArray[np.intp]
) -> tuple[float, float, int]:
    """Share of real points labeled right, share labeled wrong, subjects found (all frames)."""
    subj = scene.marker_subject
    offset = [int(np.flatnonzero(subj == k)[0]) for k in range(len(models))]
    right = wrong = total = found = 0
    for t in frames:
        truth = scene.frame_truth(int(t))
        ident: Identification = identify(models, scene.frame(int(t)))
        label = np.full(truth.size, -1)
        for k, s in enumerate(ident.subjects):
            ok = s.assign >= 0
            label[s.assign[ok]] = offset[k] + np.flatnonzero(ok)
            found += s.found
        real = truth >= 0
        total += int(real.sum())
        right += int(np.sum(label[real] == truth[real]))
        wrong += int(np.sum((label[real] >= 0) & (label[real] != truth[real])))
    return right / total, wrong / total, found


def test_five_synthetic_people_close_together() -> None:
    """5 people meeting (350 mm apart), 1 ghost/frame, 3 % occluded: ≥ 98 % right, ≤ 0.5 % wrong."""
    from mocaplabel.sim.presets import synthetic_scene

    scene = synthetic_scene(5, n_frames=600, seed=3)
    models = scene_models(scene)
    frames = np.linspace(100, scene.n_frames - 1, 6).astype(np.intp)
    right, wrong, found = cold_start_accuracy(scene, models, frames)
    assert found == 5 * frames.size
    assert right >= 0.98
    assert wrong <= 0.005


def test_cmu_hdm05_cold_start() -> None:
    """The five real CMU/HDM05 performers, per-frame cold start: ≥ 95 % right, ≤ 2 % wrong."""
    from mocaplabel.sim.presets import named_scene

    scene = named_scene("cmu-hdm05", require_shared(), n_frames=600, seed=0)
    models = scene_models(scene)
    frames = np.linspace(100, scene.n_frames - 1, 5).astype(np.intp)
    right, wrong, found = cold_start_accuracy(scene, models, frames)
    assert found == 5 * frames.size
    assert right >= 0.95
    assert wrong <= 0.02


def _labeled(path: Path) -> tuple[FloatArray, tuple[str, ...], float]:
    from mocaplabel.io import read

    rec = read(path)
    rec = rec.select(np.flatnonzero(rec.labeled))
    pos = rec.positions.copy()
    pos[~(rec.residuals >= 0)] = np.nan
    return pos, rec.marker_names, rec.rate


def _frames_identified(
    model: SubjectModel, pos: FloatArray, frames: npt.NDArray[np.intp]
) -> tuple[float, float]:
    """Share of points right over the frames and share of frames fully right (one subject)."""
    right = total = full = 0
    for k, t in enumerate(frames):
        seen = np.flatnonzero(np.all(np.isfinite(pos[t]), axis=1))
        pts, where = shuffled(pos[t, seen], k)
        s = identify([model], pts).subjects[0]
        ok = int(np.sum(s.assign[seen] == where))
        right += ok
        total += seen.size
        full += ok == seen.size
    return right / total, full / frames.size


def test_clouthier62_model_identifies_the_subject() -> None:
    """Model from the whole Clouthier recording: single frames of it are identified (≥ 99 %);
    a model from its second half (prone) on frames of the first (kneeling), another motion of
    the same person and marker set: ≥ 80 % of points right."""
    pos, markers, rate = _labeled(require_shared() / "clouthier62_KneeltoProne01.c3d")
    whole = fit_subject_model(pos, markers, "C62", rate)
    frames = np.linspace(0, pos.shape[0] - 1, 12).astype(np.intp)
    right, full = _frames_identified(whole, pos, frames)
    assert right >= 0.99 and full >= 0.75
    half = pos.shape[0] // 2
    second = fit_subject_model(pos[half:], markers, "C62", rate)
    right, _ = _frames_identified(second, pos, np.linspace(0, half - 1, 12).astype(np.intp))
    assert right >= 0.8


def test_lockstep_growth_makes_the_same_choices() -> None:
    """Hypotheses grown in lockstep (``_grow_many``) equal those grown one at a time."""
    from mocaplabel.core import identify as ident
    from mocaplabel.sim.presets import synthetic_scene

    scene = synthetic_scene(3, n_frames=300, seed=4)
    models = scene_models(scene)
    p = IdentifyParams()
    pts = scene.frame(150)
    ex = np.zeros(pts.shape[0], dtype=bool)
    checked = 0
    for k, model in enumerate(models):
        radius = float(ident._body_tables(model, p).radius.max())
        g = ident._build_graph(
            pts, np.zeros((0, 3)), np.zeros(0, np.intp), np.zeros(0, np.intp), radius, ex
        )
        which = np.arange(len(model.bodies))
        found = ident._match_bodies(g, k, model, which, p)
        matches = [found[b] for b in range(len(model.bodies))]
        usable = [np.ones(mt.score.size, dtype=bool) for mt in matches]
        consider = np.ones(len(model.bodies), dtype=bool)
        seeds = ident._seeds(matches, usable, 8)
        bodies = model.body_arrays()
        pad = ident._padded(bodies, matches)
        nowhere = np.full((model.n_markers, 3), np.nan)
        many = ident._grow_many(g, model, pad, usable, consider, seeds, p)
        for seed, h in zip(seeds, many, strict=True):
            one = ident._grow(g, model, bodies, matches, usable, consider, seed, nowhere, p)
            assert one is not None and h is not None
            assert np.array_equal(one.assign, h.assign), (k, seed)
            assert one.score == pytest.approx(h.score)
            checked += 1
    assert checked >= 3 * 8


def test_settled_hypotheses_and_caches_do_not_change_results() -> None:
    """Skipping seeds a settled hypothesis holds, and the per-model tables cached under each
    parameter set, leave every answer as it would be without them."""
    model = ada()
    never = IdentifyParams(settled_score=np.inf)
    wide = IdentifyParams(tol_mm=12.0, cross_margin_mm=60.0)
    for k, t in enumerate([120, 450, 800]):
        pts, where = shuffled(ada_recording()[t], 10 + k)
        first = identify([model], pts).subjects[0]
        identify([model], pts, params=wide)  # other tables for the same model
        again = identify([model], pts).subjects[0]
        fresh = identify([SubjectModel.from_dict(model.to_dict())], pts).subjects[0]
        slow = identify([model], pts, params=never).subjects[0]
        assert np.array_equal(first.assign, where)
        for other in (again, fresh, slow):
            assert np.array_equal(other.assign, first.assign)
            assert other.score == pytest.approx(first.score)


def identify_caches() -> list[dict[Any, Any]]:
    """identify's per-model table caches."""
    return [
        identify_module._PER_MODEL,
        identify_module._LINKS,
        identify_module._CHAIN,
        identify_module._GROUPS,
    ]


def test_prepare_builds_every_table_identify_uses() -> None:
    """After prepare(models, params), identify() with those params builds no table of its own,
    in the main pass or the relaxed one, and answers as it does without prepare()."""
    x, m = lelb_moved()  # LELB is found by the relaxed pass only (test above)
    pts, where = shuffled(x, 5)
    caches = identify_caches()
    for params in (None, IdentifyParams(tol_mm=8.0, hubless_bodies=False)):
        unprepared = SubjectModel.from_dict(ada().to_dict())  # arrays of its own: not cached
        ref = identify([unprepared], pts, params=params).subjects[0]
        model = SubjectModel.from_dict(ada().to_dict())
        for c in caches:
            c.clear()
        prepare([model], params)
        built = [len(c) for c in caches]
        got = identify([model], pts, params=params).subjects[0]
        assert [len(c) for c in caches] == built, f"params {params}"
        assert np.array_equal(got.assign, ref.assign)
        assert got.score == ref.score
    assert got.assign[m] == where[m]


def test_prepare_can_leave_the_relaxed_pass_tables_for_later() -> None:
    """prepare(relaxed=False) builds what a frame with every body found needs; a frame that
    runs the relaxed pass builds the rest, and a full prepare() after that builds nothing."""
    caches = identify_caches()
    plain, _ = shuffled(ada_recording()[300], 6)
    moved, _ = shuffled(lelb_moved()[0], 5)
    model = SubjectModel.from_dict(ada().to_dict())
    for c in caches:
        c.clear()
    prepare([model], relaxed=False)
    main = [len(c) for c in caches]
    assert np.all(identify([model], plain).subjects[0].body_found)
    assert [len(c) for c in caches] == main
    identify([model], moved)  # the relaxed pass runs (LELB)
    full = [len(c) for c in caches]
    assert sum(full) > sum(main)
    prepare([model])
    assert [len(c) for c in caches] == full


def _greedy_growth_order(d: FloatArray, tol: FloatArray) -> list[int]:
    """The growth order spelled out: the seed pair longest relative to its tolerance, then the
    marker farthest from its nearest placed one, each the first maximum in body order."""
    n = d.shape[0]
    rel = np.where(np.eye(n, dtype=bool), -np.inf, d / tol)
    i, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
    order = [int(i), int(j)]
    rest = [k for k in range(n) if k not in order]
    while rest:
        spread = [float(np.min(d[k, order])) for k in rest]
        order.append(rest.pop(int(np.argmax(spread))))
    return order


def test_growth_orders_of_all_bodies_at_once_are_each_bodys_greedy_order() -> None:
    """Bodies of 3-8 markers padded together, with ties (whole-millimetre distances): each
    body's order is its greedy order, and its padding slots come after it in place."""
    rng = np.random.default_rng(4)
    nb, w = 60, 8
    size = rng.integers(3, w + 1, size=nb)
    d = np.zeros((nb, w, w))
    tol = np.full((nb, w, w), np.inf)
    for b in range(nb):
        n = int(size[b])
        pos = rng.integers(0, 6, size=(n, 3)).astype(float) * 20.0
        db = np.round(np.linalg.norm(pos[:, None] - pos[None], axis=2))
        tb = rng.choice([4.0, 6.0], size=(n, n))
        d[b, :n, :n] = db
        tol[b, :n, :n] = np.minimum(tb, tb.T)
    got = identify_module._growth_orders(d, tol, size)
    for b in range(nb):
        n = int(size[b])
        assert got[b, :n].tolist() == _greedy_growth_order(d[b, :n, :n], tol[b, :n, :n])
        assert got[b, n:].tolist() == list(range(n, w))


def test_weak_subject_alone_gets_more_seeds() -> None:
    """A model of one motion on another (CMU 85: jump-twist model, breakdance frames): a subject
    looked for alone with a poor best hypothesis is grown from more seeds, which gets more
    points right and fewer wrong than the plain seeds."""
    data = require_shared()
    train, m_train, rate = _labeled(data / "cmu_85_02_jumptwist.c3d")
    test, m_test, _ = _labeled(data / "cmu_85_12_breakdance.c3d")
    names = [split_label(x)[1] for x in m_train]
    test = test[:, [[split_label(x)[1] for x in m_test].index(n) for n in names]]
    model = fit_subject_model(train, names, "S", rate)
    frames = np.linspace(0, test.shape[0] - 1, 30).astype(np.intp)

    def share(params: IdentifyParams) -> tuple[float, float]:
        right = wrong = total = 0
        for k, t in enumerate(frames):
            seen = np.flatnonzero(np.all(np.isfinite(test[t]), axis=1))
            pts, where = shuffled(test[t, seen], k)
            a = identify([model], pts, params=params).subjects[0].assign[seen]
            right += int(np.sum(a == where))
            wrong += int(np.sum((a >= 0) & (a != where)))
            total += seen.size
        return right / total, wrong / total

    right, wrong = share(IdentifyParams())
    right0, wrong0 = share(IdentifyParams(retry_seeds=0))
    assert right >= right0 + 0.03
    assert wrong <= wrong0
    assert right >= 0.8 and wrong <= 0.04
