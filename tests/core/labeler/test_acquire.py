"""Markers never placed, acquired from unexplained points that move with their subject's body."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from mocaplabel.core.labeler.acquire import Acquirer, counterpart, mirror_plane
from mocaplabel.core.labeler.params import AcquireParams
from mocaplabel.core.types import FloatArray

#: A body symmetric about the plane x = 0 (mm): three left/right pairs to fit the plane by,
#: then RD, RE measured and their counterparts LD, LE never placed.
BODY = {
    "LA": [200.0, 0.0, 1400.0],
    "RA": [-200.0, 0.0, 1400.0],
    "LB": [150.0, 50.0, 1000.0],
    "RB": [-150.0, 50.0, 1000.0],
    "LC": [100.0, 0.0, 500.0],
    "RC": [-100.0, 0.0, 500.0],
    "RD": [-250.0, 100.0, 1100.0],
    "RE": [-120.0, -80.0, 300.0],
    "LD": [250.0, 100.0, 1100.0],
    "LE": [120.0, -80.0, 300.0],
}
FRAMES = 3


@pytest.mark.parametrize(
    ("name", "names", "expected"),
    [
        ("LWRA", ["LWRA", "RWRA", "CLAV"], "RWRA"),
        ("RKNE", ["LKNE", "RKNE"], "LKNE"),
        ("L_IAS", ["L_IAS", "R_IAS"], "R_IAS"),
        ("L.ASIS", ["L.ASIS", "R.ASIS"], "R.ASIS"),
        ("L1", ["L1", "R1"], "R1"),
        ("PVUL", ["PVUL", "PVUR"], "PVUR"),
        ("LWRA", ["LWRA", "CLAV"], None),  # counterpart absent
        ("CLAV", ["CLAV", "STRN"], None),  # no side
        ("Lhand", ["Lhand", "Rhand"], None),  # lower case after the side letter
        ("L", ["L", "R"], None),  # a side letter alone
    ],
)
def test_counterpart_mirrors_the_side_letter(
    name: str, names: list[str], expected: str | None
) -> None:
    """L/R prefixes (before a capital, '_', '.', a digit) and suffixes (after a capital) flip
    to the counterpart when it is among the names."""
    assert counterpart(name, names) == expected


def test_mirror_plane_of_symmetric_pairs() -> None:
    """Pairs symmetric about x = 50: the plane passes through x = 50 with normal ±x."""
    left = np.array([[150.0, 0.0, 0.0], [90.0, 40.0, 300.0], [60.0, -70.0, 900.0]])
    right = left * [-1.0, 1.0, 1.0] + [100.0, 0.0, 0.0]
    plane = mirror_plane(left, right)
    assert plane is not None
    point, normal = plane
    assert point[0] == pytest.approx(50.0)
    np.testing.assert_allclose(np.abs(normal), [1.0, 0.0, 0.0], atol=1e-12)
    # every left point mirrored through the plane lands on its right counterpart
    mirrored = left - 2.0 * ((left - point) @ normal)[:, None] * normal
    np.testing.assert_allclose(mirrored, right, atol=1e-9)


def test_mirror_plane_needs_three_distinct_pairs() -> None:
    """Fewer than three pairs, or pairs with no left/right separation: no plane."""
    left = np.array([[100.0, 0.0, 0.0], [80.0, 10.0, 0.0]])
    assert mirror_plane(left, left * [-1.0, 1.0, 1.0]) is None
    same = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    assert mirror_plane(same, same.copy()) is None


def _run(
    names: Sequence[str],
    body: FloatArray,
    unplaced: Sequence[str],
    extra: FloatArray | None = None,
    frames: int = FRAMES,
    show_unplaced: bool = True,
) -> list[list[tuple[int, int]]]:
    """Feed ``frames`` frames of ``body`` walking along +y: the measured markers' points first,
    then the unplaced markers' points (in reverse order; left out unless ``show_unplaced``),
    then ``extra`` points (``(frames, E, 3)``). Each frame's acquire() output."""
    n = len(names)
    acq = Acquirer(names, np.zeros(n, dtype=np.intp), AcquireParams(frames=frames))
    wanted = np.array([x in unplaced for x in names])
    order = [*np.flatnonzero(~wanted), *np.flatnonzero(wanted)[::-1]]
    history: list[FloatArray] = []
    out = []
    for f in range(frames):
        now = body + np.array([0.0, 8.0 * f, 0.0])
        known = np.where(wanted[:, None], np.nan, now)
        history.append(known)
        points = now[order if show_unplaced else list(np.flatnonzero(~wanted))]
        if extra is not None:
            points = np.vstack([points, extra[f]])
        free = np.arange(int((~wanted).sum()), points.shape[0])
        out.append(acq.acquire(points, free, np.stack(history), wanted))
    return out


def test_only_unplaced_marker_is_acquired_by_elimination_after_frames() -> None:
    """One marker never placed and a point that keeps its distances to the measured markers
    for ``frames`` frames: acquired on the last of them, not before."""
    names = list(BODY)
    body = np.array(list(BODY.values()))
    got = _run(names, body, ["LE"])
    assert got[:-1] == [[]] * (FRAMES - 1)
    assert got[-1] == [(names.index("LE"), len(names) - 1)]


def test_point_that_does_not_move_with_the_body_is_not_acquired() -> None:
    """A point drifting 40 mm a frame away from the body (followed from frame to frame, but not
    rigid to it) is never acquired; beside the rigid point, the rigid one is."""
    names = list(BODY)
    body = np.array(list(BODY.values()))
    drift = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)
    extra = np.array(
        [[body[names.index("LE")] + 40.0 * f * drift + [0.0, 8.0 * f, 0.0]] for f in range(FRAMES)]
    )
    alone = _run(names, body, ["LE"], extra=extra, show_unplaced=False)
    assert alone == [[]] * FRAMES
    both = _run(names, body, ["LE"], extra=extra)
    assert both[-1] == [(names.index("LE"), len(names) - 1)]


def test_several_unplaced_markers_are_named_by_their_mirrored_counterparts() -> None:
    """LD and LE both unplaced, their points in the other order: each is named by the mirror
    of its measured counterpart (RD, RE) through the fitted plane."""
    names = list(BODY)
    body = np.array(list(BODY.values()))
    got = _run(names, body, ["LD", "LE"])
    ld, le = names.index("LD"), names.index("LE")
    n_measured = len(names) - 2
    # points: LE's at n_measured, LD's at n_measured + 1
    assert sorted(got[-1]) == sorted([(ld, n_measured + 1), (le, n_measured)])


def test_several_unplaced_markers_without_counterparts_are_not_guessed() -> None:
    """Two unplaced markers with no left/right names: nothing names them, nothing acquired."""
    names = ["A1", "A2", "A3", "A4", "X", "Y"]
    body = np.array(
        [
            [0.0, 0.0, 1000.0],
            [100.0, 0.0, 1000.0],
            [0.0, 100.0, 1000.0],
            [0.0, 0.0, 1100.0],
            [50.0, 50.0, 1050.0],
            [-50.0, 20.0, 950.0],
        ]
    )
    got = _run(names, body, ["X", "Y"])
    assert got == [[]] * FRAMES


def test_mirror_naming_does_not_depend_on_the_order_of_left_and_right_markers() -> None:
    """A body 4 mm off symmetric (pairs A 400 mm, B 210 mm, C 200 mm wide): with LA listed
    before RA both unplaced markers are named; with RA before LA they must be too."""
    body = dict(BODY)
    body["LB"], body["RB"] = [105.0, 50.0, 1000.0], [-105.0, 50.0, 1000.0]
    body["RA"] = [-200.0, 4.0, 1400.0]
    n_measured = len(body) - 2
    for names in (list(body), ["RA", "LA", *[x for x in body if x not in ("LA", "RA")]]):
        got = _run(names, np.array([body[x] for x in names]), ["LD", "LE"])
        ld, le = names.index("LD"), names.index("LE")
        assert sorted(got[-1]) == sorted([(ld, n_measured + 1), (le, n_measured)]), names


def test_an_acquired_marker_learns_its_distances_from_the_frames_it_was_followed_in() -> None:
    """Through the labeler: a marker absent from the labeled frame appears, is acquired, and
    its candidate pairs carry the statistics of the frames its point was followed in (each
    seen that many times, at its true distances), so it has a neighbourhood at once."""
    from mocaplabel.core.labeler import Labeler, LabelerParams

    names = [f"S:{n}" for n in BODY]
    body = np.array(list(BODY.values()))
    first = body.copy()
    late = names.index("S:LE")
    first[late] = np.nan
    frames = LabelerParams().acquire.frames
    lab = Labeler()
    lab.start(names, first, 120.0)
    for f in range(1, 3 * frames):
        turn = 0.002 * f
        c, s = np.cos(turn), np.sin(turn)
        r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        lab.label((body @ r.T + [0.0, 2.0 * f, 0.0])[::-1])  # points in another order
    st = lab.structure
    seen = st.cand[late] >= 0
    assert seen.sum() >= 3
    assert (st.n[late][seen] >= frames).all()
    true = np.linalg.norm(body[st.cand[late][seen]] - body[late], axis=1)
    assert np.allclose(st.mean[late][seen], true, atol=0.5)
    assert st.has_body[late]


@pytest.mark.parametrize(("other_moves", "acquired"), [(False, True), (True, False)])
def test_a_point_moving_with_two_people_is_nobodys_yet(other_moves: bool, acquired: bool) -> None:
    """A point rigid to three markers of subject 0 is its only unplaced marker, unless it
    keeps its distances to three markers of subject 1 too (a hand resting on another person:
    both walk together); then it waits."""
    own = np.array(list(BODY.values()))[:6]
    other = own + np.array([1000.0, 0.0, 0.0])
    names = [f"A:{n}" for n in list(BODY)[:6]] + ["A:LE"] + [f"B:{n}" for n in list(BODY)[:6]]
    subject_of = np.array([0] * 7 + [1] * 6)
    acq = Acquirer(names, subject_of, AcquireParams(frames=FRAMES))
    wanted = np.zeros(13, dtype=bool)
    wanted[6] = True
    point = np.array(BODY["LE"])
    history: list[FloatArray] = []
    out: list[tuple[int, int]] = []
    for f in range(FRAMES):
        step = np.array([0.0, 8.0 * f, 0.0])
        b_step = step if other_moves else np.array([0.0, 0.0, 60.0 * f * f])
        known = np.vstack([own + step, np.full((1, 3), np.nan), other + b_step])
        history.append(known)
        points = np.vstack([own + step, other + b_step, (point + step)[None]])
        free = np.array([12])
        out = acq.acquire(points, free, np.stack(history), wanted)
    assert out == ([(6, 12)] if acquired else [])
