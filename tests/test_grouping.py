"""Image grouping by shooting angle and brightness, at least two photos per group."""

import numpy as np

from roadsign_addon.core.grouping import GroupingSettings, group_views, view_directions


def ring(azimuths_deg, tilt_deg=45.0, distance=80.0):
    a = np.radians(azimuths_deg)
    t = np.radians(tilt_deg)
    return np.column_stack([distance * np.cos(t) * np.cos(a), distance * np.cos(t) * np.sin(a),
                            np.full(len(a), distance * np.sin(t))])


def test_views_from_two_sides_form_two_groups():
    centres = ring([0, 8, 15, 180, 172, 190])
    groups = group_views(view_directions(centres, np.zeros(3)))
    assert groups == [[0, 1, 2], [3, 4, 5]]


def test_every_group_is_within_the_angle_limit():
    rng = np.random.default_rng(0)
    centres = ring(rng.uniform(0, 360, 30), tilt_deg=rng.uniform(35, 90, 30))
    D = view_directions(centres, np.zeros(3))
    # Groups of one allowed, so that no lone view is merged past the limit.
    groups = group_views(D, settings=GroupingSettings(max_view_angle_deg=40.0, min_group_size=1))
    assert sorted(i for g in groups for i in g) == list(range(30))
    assert len(groups) > 1
    for g in groups:
        assert np.degrees(np.arccos(np.clip(D[g] @ D[g].T, -1.0, 1.0))).max() <= 40.0 + 1e-9
    # With the paper's two photos per group, every view is still in exactly one group.
    paired = group_views(D, settings=GroupingSettings(max_view_angle_deg=40.0))
    assert sorted(i for g in paired for i in g) == list(range(30))
    assert all(len(g) >= 2 for g in paired)


def test_a_lone_view_joins_its_nearest_group():
    # Azimuth 35 is beyond the limit from both pairs, but 35 deg of azimuth from the far member
    # of the first pair and 75 from the second's.
    centres = ring([0, 10, 100, 110, 35])
    groups = group_views(view_directions(centres, np.zeros(3)), settings=GroupingSettings(max_view_angle_deg=20))
    assert groups == [[0, 1, 4], [2, 3]]


def test_brightness_splits_views_from_one_side():
    centres = ring([0, 5, 10, 15])
    D = view_directions(centres, np.zeros(3))
    assert len(group_views(D)) == 1
    groups = group_views(D, brightness=np.array([0.2, 0.22, 0.9, 0.88]),
                         settings=GroupingSettings(max_view_angle_deg=15.0, brightness_weight_deg=20.0))
    assert groups == [[0, 1], [2, 3]]


def test_few_views_make_one_group():
    assert group_views(view_directions(ring([0]), np.zeros(3))) == [[0]]
    assert group_views(np.zeros((0, 3))) == []
