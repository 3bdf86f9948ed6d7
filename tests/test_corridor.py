"""The corridor choice (navigation.planning.corridor.choose_corridor): continuous in the bone,
centred
on the plateau of best lines, held to the superior endplate's angle, blind to separate runs."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from navigation.planning.corridor import CORRIDOR_BAND_MM, choose_corridor

MEDIAL = np.deg2rad(np.arange(-10.0, 50.1, 2.0))
SAGITTAL = np.deg2rad(np.arange(-14.0, 14.1, 2.0))
PIVOTS = np.array([[0.0, 0.0, 0.0], [-1.5, 0.0, 0.0], [1.5, 0.0, 0.0], [0, 0, -1.5], [0, 0, 1.5]])


def _room(centre_deg: float, width_deg: float = 12.0, peak_mm: float = 5.0) -> np.ndarray:
    """A smooth corridor of room (mm) about a medial angle, best at sagittal 0 and pivot 0."""
    m = np.degrees(MEDIAL)[None, :, None]
    s = np.degrees(SAGITTAL)[None, None, :]
    q = np.array([0.0, 0.2, 0.2, 0.3, 0.3])[:, None, None]
    return peak_mm - ((m - centre_deg) / width_deg) ** 2 - (s / 20.0) ** 2 - q


def test_centre_of_a_symmetric_corridor():
    c = choose_corridor(_room(17.0), PIVOTS, MEDIAL, SAGITTAL)
    assert abs(np.degrees(c.medial) - 17.0) < 0.2  # deg
    assert abs(np.degrees(c.sagittal)) < 0.2
    np.testing.assert_allclose(c.pivot, [0.0, 0.0, 0.0], atol=0.05)  # mm


@settings(max_examples=40, deadline=None)
@given(st.floats(4.0, 30.0), st.floats(-0.05, 0.05), st.integers(0, 2**31 - 1))
def test_a_small_change_of_the_bone_moves_the_corridor_a_little(centre, shift, seed):
    """Room changed by up to 0.02 mm and the corridor shifted by `shift` deg: the choice moves
    by well under a fan step (2 deg), never to a neighbouring run."""
    rng = np.random.default_rng(seed)
    a = choose_corridor(_room(centre), PIVOTS, MEDIAL, SAGITTAL)
    room = _room(centre + shift) + rng.uniform(-0.02, 0.02, (5, len(MEDIAL), len(SAGITTAL)))
    b = choose_corridor(room, PIVOTS, MEDIAL, SAGITTAL)
    assert abs(np.degrees(a.medial - b.medial)) < 0.5
    assert abs(np.degrees(a.sagittal - b.sagittal)) < 0.5


def test_endplate_angle_is_kept_unless_the_room_is_elsewhere():
    room = _room(10.0)
    s = np.degrees(SAGITTAL)[None, None, :]
    tilted = room + 0.2 * np.clip(s / 14.0, 0, None)  # a little more room cranially
    c = choose_corridor(tilted, PIVOTS, MEDIAL, SAGITTAL)
    assert abs(np.degrees(c.sagittal)) < 4.0  # the endplate's cost outweighs 0.2 mm
    far = room + 3.0 * np.clip(s / 14.0, 0, None)  # much more room at 10-14 deg
    assert np.degrees(choose_corridor(far, PIVOTS, MEDIAL, SAGITTAL).sagittal) > 6.0


def test_two_separate_runs_are_not_averaged_into_a_wall():
    room = np.maximum(_room(0.0, 4.0), _room(30.0, 4.0) - 0.2 * CORRIDOR_BAND_MM)
    room[:, np.abs(np.degrees(MEDIAL) - 15.0) < 6.0, :] = -np.inf  # a wall between them
    c = choose_corridor(room, PIVOTS, MEDIAL, SAGITTAL)
    assert abs(np.degrees(c.medial)) < 3.0  # the better run, not the middle (15 deg)
    assert choose_corridor(np.full_like(room, -np.inf), PIVOTS, MEDIAL, SAGITTAL) is None
