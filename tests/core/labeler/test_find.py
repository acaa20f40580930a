"""Lost markers found again among the free points by their distances to rigid partners."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mocaplabel.core.background import Fitted, LaggedIdentifier
from mocaplabel.core.labeler.find import FOUND_SD_MM, Finder, by_distances
from mocaplabel.core.labeler.params import IdentifyStepParams
from mocaplabel.core.labeler.state import Structure
from mocaplabel.core.types import FloatArray
from mocaplabel.errors import MocapLabelError

#: Marker 0 and its four rigid partners 1-4 (mm); marker 5 is a second lost marker.
TRUE = np.array(
    [
        [0.0, 0.0, 1000.0],
        [120.0, 0.0, 1000.0],
        [0.0, 100.0, 1000.0],
        [0.0, 0.0, 1110.0],
        [90.0, 80.0, 950.0],
        [-150.0, 40.0, 1060.0],
    ]
)
RIGID_SD = 10.0


def structure(lost: list[int], var: float = 1.0) -> Structure:
    """Each marker of ``lost`` has candidates 1-4 with their true distances (``var`` mm²,
    100 observations)."""
    s = Structure.empty(TRUE.shape[0], 5, RIGID_SD**2)
    for m in lost:
        s.cand[m, :4] = [1, 2, 3, 4]
        s.mean[m, :4] = np.linalg.norm(TRUE[1:5] - TRUE[m], axis=1)
        s.var[m, :4] = var
        s.n[m, :4] = 100.0
    return s


def measured(*hidden: int) -> FloatArray:
    """The true positions, NaN for the hidden (and always for the lost markers 0 and 5)."""
    pos = TRUE.copy()
    pos[[0, 5, *hidden]] = np.nan
    return pos


def lost_mask(*m: int) -> np.ndarray:
    out = np.zeros(TRUE.shape[0], dtype=bool)
    out[list(m)] = True
    return out


def about(axis_a: FloatArray, axis_b: FloatArray, x: FloatArray, angle: float) -> FloatArray:
    """``x`` turned by ``angle`` about the line through ``axis_a`` and ``axis_b``."""
    u = (axis_b - axis_a) / np.linalg.norm(axis_b - axis_a)
    v = x - axis_a
    along = (v @ u) * u
    perp = v - along
    return axis_a + along + np.cos(angle) * perp + np.sin(angle) * np.cross(u, perp)


def test_trilateration_places_a_lost_marker_on_its_point() -> None:
    """Among a far decoy and the marker's true point, the point whose distances to the four
    measured partners fit their statistics is chosen, with sd FOUND_SD_MM."""
    points = np.array([[500.0, 500.0, 500.0], TRUE[0] + [0.5, -0.5, 0.0], [0.0, 0.0, 0.0]])
    out = by_distances(
        structure([0]), points, np.ones(3, dtype=bool), lost_mask(0), measured(), RIGID_SD
    )
    assert out.ok.tolist() == [True, False, False, False, False, False]
    np.testing.assert_array_equal(out.mu[0], points[1])
    assert out.var[0] == FOUND_SD_MM**2
    assert np.isinf(out.var[1:]).all()


def test_point_fitting_only_two_links_is_not_taken() -> None:
    """A point turned half round the axis through partners 1 and 2 keeps those two distances only:
    not enough links fit, nothing is found."""
    decoy = about(TRUE[1], TRUE[2], TRUE[0], np.pi)
    d_true = np.linalg.norm(TRUE[1:5] - TRUE[0], axis=1)
    d_decoy = np.linalg.norm(TRUE[1:5] - decoy, axis=1)
    np.testing.assert_allclose(d_decoy[:2], d_true[:2])
    assert (np.abs(d_decoy[2:] - d_true[2:]) > 20.0).all()
    out = by_distances(
        structure([0]), decoy[None], np.ones(1, dtype=bool), lost_mask(0), measured(), RIGID_SD
    )
    assert not out.ok.any()


def test_the_point_with_most_fitting_links_wins() -> None:
    """The mirror image of the marker through the plane of partners 1-3 fits three links, its
    true point four: the true point is chosen."""
    a, b, c = TRUE[1], TRUE[2], TRUE[3]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    mirror = TRUE[0] - 2.0 * ((TRUE[0] - a) @ n) * n
    points = np.array([mirror, TRUE[0]])
    free = np.ones(2, dtype=bool)
    out = by_distances(structure([0]), points, free, lost_mask(0), measured(), RIGID_SD)
    assert out.ok[0]
    np.testing.assert_array_equal(out.mu[0], TRUE[0])


def test_too_few_measured_rigid_links_find_nothing() -> None:
    """With two partners hidden (two links left), or all links loose (posterior sd above
    rigid_sd_mm), the marker is not looked for."""
    points = TRUE[:1].copy()
    free = np.ones(1, dtype=bool)
    out = by_distances(structure([0]), points, free, lost_mask(0), measured(3, 4), RIGID_SD)
    assert not out.ok.any()
    loose = structure([0], var=900.0)
    out = by_distances(loose, points, free, lost_mask(0), measured(), RIGID_SD)
    assert not out.ok.any()


def test_only_free_points_and_lost_markers_take_part() -> None:
    """The true point taken by another marker (not free) is not used; a marker not lost is not
    looked for."""
    points = TRUE[:1].copy()
    s = structure([0])
    out = by_distances(s, points, np.zeros(1, dtype=bool), lost_mask(0), measured(), RIGID_SD)
    assert not out.ok.any()
    out = by_distances(s, points, np.ones(1, dtype=bool), lost_mask(), measured(), RIGID_SD)
    assert not out.ok.any()


def test_two_lost_markers_each_take_their_own_point() -> None:
    """Two lost markers and their two points (in either order): one point each, the right one."""
    points = np.array([TRUE[5], TRUE[0]])
    out = by_distances(
        structure([0, 5]), points, np.ones(2, dtype=bool), lost_mask(0, 5), measured(), RIGID_SD
    )
    assert out.ok.tolist() == [True, False, False, False, False, True]
    np.testing.assert_array_equal(out.mu[0], TRUE[0])
    np.testing.assert_array_equal(out.mu[5], TRUE[5])


def test_finder_without_models_finds_nothing() -> None:
    """A Finder with no subject models has none and returns no prediction."""
    subject_of = np.zeros(TRUE.shape[0], dtype=np.intp)
    finder = Finder(subject_of, ["A"], 100.0, IdentifyStepParams())
    assert not finder.has_models()
    got = finder.find(0, TRUE.copy(), lost_mask(0), np.zeros(6, dtype=bool), measured())
    assert got is None


def walking(n_frames: int = 60) -> FloatArray:
    """Two subjects' rigid markers moving along x: ``(T, 12, 3)``."""
    steps = np.arange(n_frames)[:, None, None] * np.array([2.0, 0.0, 0.0])
    both = np.concatenate([TRUE, TRUE + np.array([1000.0, 0.0, 0.0])])
    return both[None] + steps


def two_subjects() -> Finder:
    subject_of = np.repeat(np.arange(2, dtype=np.intp), 6)
    return Finder(subject_of, ["A", "B"], 100.0, IdentifyStepParams())


NAMES = [[f"M{i}" for i in range(6)]] * 2


def test_refit_fits_one_subject_per_frame_inline() -> None:
    """Without an identifier, each step_fits() fits the next subject's model (a frame never
    pays for both); the models name their subject's markers."""
    finder = two_subjects()
    finder.refit(walking(), NAMES)
    finder.step_fits()
    assert finder.models[0] is not None and finder.models[1] is None
    finder.step_fits()
    assert finder.models[1] is not None
    assert finder.models[1].name == "B" and list(finder.models[1].markers) == NAMES[1]


def test_fits_off_the_labeling_path_arrive_when_they_come_back() -> None:
    """With an identifier whose results take 3 frames, one fit is in flight at a time and each
    model is used from the frame it comes back; the models are those fitted inline."""
    finder = two_subjects()
    finder.identifier = LaggedIdentifier(3)
    finder.refit(walking(), NAMES)
    got = []
    for _ in range(10):
        finder.step_fits()
        got.append([m is not None for m in finder.models])
    assert got[:4] == [[False, False]] * 4
    assert got[4] == [True, False] and got[8] == [True, True]
    inline = two_subjects()
    inline.refit(walking(), NAMES)
    inline.step_fits()
    inline.step_fits()
    for a, b in zip(finder.models, inline.models, strict=True):
        assert a is not None and b is not None
        np.testing.assert_array_equal(a.mean, b.mean)


def test_a_subject_that_cannot_be_fitted_keeps_no_model() -> None:
    """A fit that fails (too few frames seen of every marker) leaves that subject without a
    model and goes on with the next."""
    window = walking(5)
    window[:, :6] = np.nan
    finder = two_subjects()
    finder.refit(window, NAMES)
    finder.step_fits()
    finder.step_fits()
    assert finder.models[0] is None and finder.models[1] is not None


class GoneIdentifier(LaggedIdentifier):
    """An identifier whose process died: every call for results fails."""

    def fitted(self) -> Fitted | None:
        raise MocapLabelError("the identification process exited")


def test_fits_go_inline_when_the_identifier_fails(caplog: pytest.LogCaptureFixture) -> None:
    """The failure is logged with its reason; the identifier is dropped and the fits are made
    inside the labeler from then on."""
    finder = two_subjects()
    finder.identifier = GoneIdentifier(0)
    finder.refit(walking(), NAMES)
    with caplog.at_level(logging.WARNING, logger="mocaplabel.core.labeler"):
        finder.step_fits()
    assert finder.identifier is None
    assert "process exited" in caplog.text
    finder.step_fits()
    finder.step_fits()
    assert all(m is not None for m in finder.models)
