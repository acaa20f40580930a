"""Degradation: ground truth, determinism, noise, occlusion bursts, ghosts, down-sampling."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from mocaplabel.errors import InputError
from mocaplabel.io.recording import Recording
from mocaplabel.sim.compose import compose
from mocaplabel.sim.degrade import degrade, hidden_fraction, occlusion_rate_for
from mocaplabel.sim.scene import GHOST, PAD, Scene
from mocaplabel.sim.synthetic import synthetic_subject

FULL = {
    "noise_mm": 0.8,
    "occlusion_rate": occlusion_rate_for(0.03),
    "ghost_rate": 2.0,
}


@lru_cache(maxsize=1)
def _recording() -> Recording:
    subjects = [
        synthetic_subject(f"P{k}", m, n_frames=1200, seed=k)
        for k, m in enumerate(("walk", "wave", "crouch"))
    ]
    return compose(subjects, seed=0)


@lru_cache(maxsize=4)
def _scene(seed: int = 0) -> Scene:
    return degrade(_recording(), seed=seed, **FULL)  # type: ignore[arg-type]


def _real_points(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    tt, pp = np.nonzero(scene.point_marker >= 0)
    return tt, pp


def test_same_seed_same_scene_other_seed_different() -> None:
    """Degradation is deterministic in its seed: identical arrays for the same seed."""
    a, b = _scene(0), degrade(_recording(), seed=0, **FULL)  # type: ignore[arg-type]
    for field in ("truth", "points", "n_points", "point_marker", "point_noise"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True)
    c = _scene(1)
    assert not np.array_equal(a.n_points, c.n_points)
    assert not np.array_equal(a.point_marker, c.point_marker)


def test_every_real_point_is_truth_plus_noise_exactly() -> None:
    """Each emitted real point equals its marker's true position plus the recorded noise."""
    s = _scene()
    tt, pp = _real_points(s)
    m = s.point_marker[tt, pp]
    assert np.array_equal(s.points[tt, pp], s.truth[tt, m] + s.point_noise[tt, pp])
    # No marker is emitted twice in a frame; padding is NaN and marked PAD.
    vis = s.visible
    assert vis.sum() == tt.size
    pad = np.arange(s.points.shape[1])[None, :] >= s.n_points[:, None]
    assert (s.point_marker[pad] == PAD).all() and np.isnan(s.points[pad]).all()
    assert (s.point_marker[~pad] != PAD).all() and np.isfinite(s.points[~pad]).all()


def test_ghosts_are_not_marker_positions_and_hidden_markers_keep_truth() -> None:
    """Ghost points are away from every true marker; hidden markers' truth is still known."""
    s = _scene()
    tt, pp = np.nonzero(s.point_marker == GHOST)
    assert tt.size > 0
    d = np.linalg.norm(s.points[tt, pp][:, None, :] - s.truth[tt], axis=2).min(axis=1)
    assert d.min() > 0.5
    near = d <= 30.0 + 1e-9
    assert 0.35 < near.mean() < 0.7  # about half are placed near a marker
    hidden = ~s.visible
    assert hidden.any() and np.isfinite(s.truth[hidden]).all()
    assert np.array_equal(s.truth, _recording().positions)


def test_noise_sd_matches_the_parameter() -> None:
    """The noise added to real points has the requested per-axis standard deviation."""
    s = _scene()
    tt, pp = _real_points(s)
    noise = s.point_noise[tt, pp]
    assert noise.std(axis=0) == pytest.approx([0.8, 0.8, 0.8], rel=0.02)
    assert np.abs(noise.mean(axis=0)).max() < 0.01
    quiet = degrade(_recording(), seed=0)
    tt, pp = _real_points(quiet)
    assert np.array_equal(quiet.points[tt, pp], quiet.truth[tt, quiet.point_marker[tt, pp]])


def test_occlusion_fraction_and_burst_lengths() -> None:
    """About 3% of samples are hidden (±1%), in bursts of 1-20 frames."""
    s = _scene()
    assert hidden_fraction(s) == pytest.approx(0.03, abs=0.01)
    hidden = ~s.visible
    # Run lengths of hidden samples per marker (runs may merge when bursts overlap).
    padded = np.pad(hidden, ((1, 1), (0, 0))).astype(np.int8)
    edges = np.diff(padded, axis=0)
    starts = np.argwhere(edges == 1)
    ends = np.argwhere(edges == -1)
    order_s = np.lexsort((starts[:, 0], starts[:, 1]))
    order_e = np.lexsort((ends[:, 0], ends[:, 1]))
    lengths = ends[order_e, 0] - starts[order_s, 0]
    assert lengths.min() >= 1
    assert np.median(lengths) <= 20
    assert (lengths <= 20).mean() > 0.9
    short = degrade(_recording(), occlusion_rate=0.002, occlusion_length=(3, 5), seed=2)
    runs = np.diff(np.pad(~short.visible, ((1, 1), (0, 0))).astype(np.int8), axis=0)
    s_idx, e_idx = np.argwhere(runs == 1), np.argwhere(runs == -1)
    lens = (
        e_idx[np.lexsort((e_idx[:, 0], e_idx[:, 1])), 0]
        - s_idx[np.lexsort((s_idx[:, 0], s_idx[:, 1])), 0]
    )
    assert lens.min() >= 3 and (lens <= 5).mean() > 0.95


@pytest.mark.parametrize("fraction", [0.01, 0.03, 0.1])
def test_occlusion_rate_for_hits_the_fraction(fraction: float) -> None:
    """The start rate from occlusion_rate_for hides about the requested fraction."""
    rate = occlusion_rate_for(fraction, (1, 20))
    s = degrade(_recording(), occlusion_rate=rate, seed=3, clean_start_frames=1)
    assert hidden_fraction(s) == pytest.approx(fraction, rel=0.15)
    assert occlusion_rate_for(0.0) == 0.0


def test_ghost_count_per_frame_matches_the_rate() -> None:
    """The number of ghosts per frame averages the Poisson rate."""
    s = _scene()
    per_frame = (s.point_marker == GHOST).sum(axis=1)[50:]
    assert per_frame.mean() == pytest.approx(2.0, rel=0.1)
    assert per_frame.var() == pytest.approx(2.0, rel=0.25)
    lo = np.nanmin(s.truth.reshape(-1, 3), axis=0) - 200.0
    hi = np.nanmax(s.truth.reshape(-1, 3), axis=0) + 200.0
    tt, pp = np.nonzero(s.point_marker == GHOST)
    g = s.points[tt, pp]
    assert ((g >= lo - 30.0) & (g <= hi + 30.0)).all()


def test_first_frames_are_clean() -> None:
    """Frame 0 and the first clean_start_frames frames show every marker and no ghost."""
    s = _scene()
    assert s.visible[:50].all()
    assert (s.point_marker[:50] != GHOST).all()
    assert (s.n_points[:50] == s.n_markers).all()
    assert not s.visible[50:].all()
    s0 = degrade(_recording(), occlusion_rate=0.5, ghost_rate=5.0, clean_start_frames=0)
    assert s0.visible[0].all() and (s0.point_marker[0] != GHOST).all()
    assert np.array_equal(s0.first_frame(), s0.truth[0])


def test_downsample_halves_frames_and_nothing_else() -> None:
    """Down-sampling by 2 halves the frame count and the rate; markers and per-frame
    statistics (ghosts per frame, hidden fraction) are unchanged."""
    full = _scene()
    half = degrade(_recording(), downsample=2, seed=0, **FULL)  # type: ignore[arg-type]
    assert half.n_frames == full.n_frames // 2 and half.rate == full.rate / 2
    assert half.n_markers == full.n_markers and half.labels == full.labels
    assert np.array_equal(half.truth, _recording().positions[::2])
    ghosts = (half.point_marker == GHOST).sum(axis=1)[50:].mean()
    assert ghosts == pytest.approx(2.0, rel=0.15)
    assert hidden_fraction(half) == pytest.approx(hidden_fraction(full), abs=0.01)
    assert half.visible[:50].all()


def test_shuffle_and_source_gaps() -> None:
    """Points are shuffled per frame unless asked not to; source gaps are not emitted."""
    rec = _recording()
    pos = rec.positions.copy()
    pos[100:110, 7] = np.nan
    gappy = Recording(rec.labels, pos, rec.rate)
    s = degrade(gappy, shuffle=False)
    assert (s.point_marker == np.arange(s.n_markers)).all(axis=1)[:100].all()
    assert not s.visible[100:110, 7].any() and s.visible[110:, 7].all()
    assert (s.n_points[100:110] == s.n_markers - 1).all()
    shuffled = degrade(gappy, seed=1)
    assert not (shuffled.point_marker[0] == np.arange(s.n_markers)).all()
    assert np.isnan(shuffled.truth[100:110, 7]).all()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"noise_mm": -1.0},
        {"occlusion_rate": 1.5},
        {"ghost_rate": -0.1},
        {"downsample": 0},
        {"occlusion_length": (5, 2)},
        {"ghost_near_fraction": 2.0},
        {"ghost_near_sd_mm": 0.0},
        {"hidden": np.zeros((3, 3), dtype=bool)},
        {"extra_ghosts": np.zeros((3, 1, 3))},
    ],
)
def test_bad_parameters_raise_input_error(kwargs: dict[str, object]) -> None:
    """Out-of-range degradation parameters are reported as the caller's error."""
    rec = synthetic_subject("A", "walk", n_frames=20)
    with pytest.raises(InputError):
        degrade(rec, **kwargs)  # type: ignore[arg-type]


def _runs(hidden: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True per column of ``hidden`` ``(T, M)``."""
    edges = np.diff(np.pad(hidden, ((1, 1), (0, 0))).astype(np.int8), axis=0)
    starts, ends = np.argwhere(edges == 1), np.argwhere(edges == -1)
    by_marker_s = starts[np.lexsort((starts[:, 0], starts[:, 1]))]
    by_marker_e = ends[np.lexsort((ends[:, 0], ends[:, 1]))]
    return by_marker_e[:, 0] - by_marker_s[:, 0]


def test_occlusion_before_downsample_draws_bursts_at_the_capture_rate() -> None:
    """Bursts of 8 capture frames hide 2 output frames at a quarter of the rate; drawn after
    the reduction, the same lengths hide 8 output frames."""
    rec = _recording()
    kw = {"occlusion_rate": 0.001, "occlusion_length": (8, 8), "downsample": 4, "seed": 5}
    before = degrade(rec, occlusion_before_downsample=True, clean_start_frames=5, **kw)  # type: ignore[arg-type]
    after = degrade(rec, clean_start_frames=5, **kw)  # type: ignore[arg-type]
    assert before.n_frames == after.n_frames == -(-rec.n_frames // 4)
    b, a = _runs(~before.visible), _runs(~after.visible)
    assert b.size and a.size
    assert np.median(b) == 2 and b.max() <= 4  # 8 capture frames, maybe merged with a neighbour
    assert np.median(a) == 8
    assert before.visible[:5].all() and before.params["occlusion_before_downsample"] is True


def test_hidden_samples_are_never_emitted_even_in_the_clean_start() -> None:
    """A forced-hidden mask (a person not yet in the volume) hides its samples, frame 0
    included, and leaves every other sample as it was."""
    rec = _recording()
    hidden = np.zeros((rec.n_frames, rec.n_points), dtype=bool)
    hidden[:30, :5] = True
    s = degrade(rec, hidden=hidden, seed=1)
    assert not s.visible[:30, :5].any()
    assert s.visible[:30, 5:].all() and s.visible[30:50].all()
    assert np.isnan(s.first_frame()[:5]).all() and np.isfinite(s.first_frame()[5:]).all()


def test_gaussian_near_ghosts_have_the_requested_spread() -> None:
    """With ghost_near_sd_mm every ghost is placed near a marker with that sd per axis."""
    rec = _recording()
    s = degrade(rec, ghost_rate=3.0, ghost_near_fraction=1.0, ghost_near_sd_mm=25.0, seed=4)
    tt, pp = np.nonzero(s.point_marker == GHOST)
    d = np.linalg.norm(s.points[tt, pp][:, None, :] - s.truth[tt], axis=2).min(axis=1)
    # the nearest marker is at most the one it was placed by: |N(0, 25² I)| has median 38.5 mm
    assert 25.0 < np.median(d) < 40.0 and (d < 150.0).all()
    assert s.params["ghost_near_sd_mm"] == 25.0


def test_extra_ghosts_join_every_frame_including_the_first() -> None:
    """Points the capture emitted beside its markers enter as ghosts in every frame where they
    are finite, frame 0 too, whatever the clean start."""
    rec = _recording()
    extra = np.full((rec.n_frames, 2, 3), np.nan)
    extra[:, 0] = [5000.0, 0.0, 0.0]
    extra[::2, 1] = [0.0, 5000.0, 0.0]
    s = degrade(rec, extra_ghosts=extra, seed=2)
    ghosts = (s.point_marker == GHOST).sum(axis=1)
    assert ghosts[0] == 2 and ghosts[1] == 1
    assert np.array_equal(ghosts, 1 + (np.arange(rec.n_frames) % 2 == 0))
    tt, pp = np.nonzero(s.point_marker == GHOST)
    assert set(map(tuple, s.points[tt, pp].round(6))) == {(5000.0, 0.0, 0.0), (0.0, 5000.0, 0.0)}
    assert s.visible.all()
