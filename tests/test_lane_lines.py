"""Lane lines estimated from lane ids: straight and rotated roads, gaps, unknown lanes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.data.lane_lines import lane_lines
from cdstraj_jax.data.windows import to_agent


def _road(heading: float, width: float = 3.5, lanes: int = 3, offset: float = 0.0, seed: int = 0):
    """Rows of vehicles on a straight road of ``lanes`` lanes (1 = leftmost) at ``heading``,
    each driving its lane's centre ± 0.2 m for 0-10 s at 10 Hz, every 8 m along the road."""
    rng = np.random.default_rng(seed)
    t, s, d, lane = [], [], [], []
    for lid in range(1, lanes + 1):
        centre = offset - (lid - 1) * width  # lane 1 leftmost: the largest lateral position
        for start in np.arange(-150.0, 150.0, 8.0):
            tt = np.arange(0.0, 10.0, 0.1)
            t.append(tt)
            s.append(start + 15.0 * tt)
            d.append(centre + rng.uniform(-0.2, 0.2, tt.shape))
            lane.append(np.full(tt.shape, lid))
    t, s, d, lane = map(np.concatenate, (t, s, d, lane))
    c, n = np.cos(heading), np.sin(heading)
    xy = np.stack([100.0 + c * s - n * d, 50.0 + n * s + c * d], axis=1)
    return t, xy, lane


@settings(max_examples=15, deadline=None)
@given(heading=st.floats(-np.pi, np.pi), width=st.floats(2.8, 4.0))
def test_lines_lie_between_the_lanes_of_a_rotated_straight_road(heading, width):
    t, xy, lane = _road(heading, width)
    # the sample's frame: on the middle lane's centre, along the road
    origin = (100.0 - np.sin(heading) * -width, 50.0 + np.cos(heading) * -width)
    lines = lane_lines(t, xy, lane, origin=origin, rotation=heading, t0=5.0)
    assert len(lines) == 4  # 3 lanes: 2 between them + the 2 outer edges
    levels = [float(np.median(line[:, 1])) for line in lines]
    np.testing.assert_allclose(
        levels, [1.5 * width, 0.5 * width, -0.5 * width, -1.5 * width], atol=0.1
    )
    for line in lines:
        assert line[:, 0].min() >= -80.0 and line[:, 0].max() <= 130.0
        np.testing.assert_allclose(line[:, 1], line[0, 1], atol=0.15)  # straight


def test_unknown_lanes_and_rows_far_in_time_are_ignored():
    t, xy, lane = _road(0.3)
    lines = lane_lines(t, xy, np.full(lane.shape, -1), origin=(100.0, 50.0), rotation=0.3, t0=5.0)
    assert lines == []
    assert lane_lines(t, xy, lane, origin=(100.0, 50.0), rotation=0.3, t0=100.0) == []


def test_a_lane_missing_from_slices_splits_its_lines_there():
    t, xy, lane = _road(0.0)
    p = to_agent(xy, np.array([100.0, 50.0]), 0.0)
    # no row of lane 3 between x = 0 and 40 m: the lines beside it stop there
    drop = (lane == 3) & (p[:, 0] >= 0.0) & (p[:, 0] < 40.0)
    lines = lane_lines(t[~drop], xy[~drop], lane[~drop], origin=(100.0, 50.0), rotation=0.0, t0=5.0)
    right_edges = [line for line in lines if np.median(line[:, 1]) < -8.0]
    assert len(right_edges) == 2  # the right edge, split in two
    for line in right_edges:
        assert not ((line[:, 0] > 0.0) & (line[:, 0] < 40.0)).any()


def test_one_lane_gets_edges_a_default_width_apart():
    t, xy, lane = _road(0.0, lanes=1)
    lines = lane_lines(t, xy, lane, origin=(100.0, 50.0), rotation=0.0, t0=5.0)
    assert [pytest.approx(float(np.median(line[:, 1])), abs=0.1) for line in lines] == [1.75, -1.75]
