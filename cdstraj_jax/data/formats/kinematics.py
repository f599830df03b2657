"""Velocity and heading of tracks from their positions, vectorised over groups of rows (one
group per agent). Shared by the readers whose sources lack them."""

from __future__ import annotations

import numpy as np


def group_bounds(new_group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last row index of each row's group.

    Args:
        new_group: ``[rows]`` bool, True where a group starts (row 0 must be True).

    Returns:
        ``(start, end)``: ``[rows]`` int64 indices of the first and last row of the group.
    """
    n = len(new_group)
    idx = np.arange(n)
    start = np.maximum.accumulate(np.where(new_group, idx, 0))
    last = np.zeros(n, bool)
    if n:
        last[:-1] = new_group[1:]
        last[-1] = True
    end = np.minimum.accumulate(np.where(last, idx, n - 1)[::-1])[::-1]
    return start, end


def windowed_velocity(t, x, y, new_group, half_window: int = 1):
    """Velocities by centred finite differences over ``±half_window`` rows within each group.

    ``v[i] = (p[hi] - p[lo]) / (t[hi] - t[lo])`` with ``lo = max(i - k, start)`` and
    ``hi = min(i + k, end)``: a centred difference inside a track, shrinking to one-sided at
    its ends. ``half_window=1`` equals
    :func:`cdstraj_jax.data.schema.velocity_from_positions`; a wider window smooths noisy
    positions (the difference over ``2k`` steps is the derivative of a moving average).

    Args:
        t, x, y: ``[rows]`` times (s) and positions (m), sorted by group then time.
        new_group: ``[rows]`` bool, True at the first row of each group.
        half_window: ``k`` >= 1, in rows.

    Returns:
        ``(vx, vy)``: ``[rows]`` m/s; 0 for a group of one row.
    """
    start, end = group_bounds(new_group)
    idx = np.arange(len(t))
    lo = np.maximum(idx - half_window, start)
    hi = np.minimum(idx + half_window, end)
    dt = t[hi] - t[lo]
    safe = np.where(dt > 0, dt, 1.0)
    vx = np.where(dt > 0, (x[hi] - x[lo]) / safe, 0.0)
    vy = np.where(dt > 0, (y[hi] - y[lo]) / safe, 0.0)
    return vx, vy


def heading_from_velocity(vx, vy, new_group, *, default=0.0, min_speed: float = 0.2):
    """Heading ``atan2(vy, vx)``, held through stops.

    Where the speed is below ``min_speed`` the heading is the group's last heading while
    moving; before its first moving row, its first moving heading; a group that never moves
    gets ``default``.

    Args:
        vx, vy: ``[rows]`` m/s, sorted by group then time.
        new_group: ``[rows]`` bool, True at the first row of each group.
        default: scalar or ``[rows]`` radians for groups that never move.
        min_speed: m/s.

    Returns:
        ``[rows]`` radians in ``(-pi, pi]``.
    """
    n = len(vx)
    heading = np.arctan2(vy, vx)
    heading[heading == -np.pi] = np.pi
    moving = np.hypot(vx, vy) >= min_speed
    start, end = group_bounds(new_group)
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(moving, idx, -1))
    nxt = np.minimum.accumulate(np.where(moving, idx, n)[::-1])[::-1]
    use_prev = prev >= start
    use_next = ~use_prev & (nxt <= end)
    src = np.where(use_prev, prev, np.where(use_next, nxt, 0))
    default = np.broadcast_to(np.asarray(default, np.float64), (n,))
    return np.where(use_prev | use_next, heading[np.clip(src, 0, max(n - 1, 0))], default)
