"""Lane lines around a sample, estimated from the lane ids of the tracks near it.

A track table knows each row's lane (``lane``, 1 = leftmost) but not the road's geometry. The
vehicles of a scene around a sample's ``t0`` trace the lanes: in the sample's agent frame
(:func:`~cdstraj_jax.data.windows.to_agent`), the median lateral position of each lane's rows
in 10 m slices along x is that lane's centre line there, and the line between two adjacent
lanes lies halfway between their centres. The outermost lines are half a lane width (the
median spacing of adjacent centres) outside the outermost centres. A slice with no row of a
lane leaves a gap in that lane's lines rather than a guess.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.data.windows import to_agent


def lane_lines(
    t: np.ndarray,
    xy: np.ndarray,
    lane: np.ndarray,
    *,
    origin: tuple[float, float],
    rotation: float,
    t0: float,
    window_s: float = 3.0,
    x_range_m: tuple[float, float] = (-80.0, 130.0),
    slice_m: float = 10.0,
    min_rows: int = 3,
) -> list[np.ndarray]:
    """The lane lines of one scene around one sample, in the sample's agent frame.

    Args:
        t: ``[rows]`` times of the scene's rows, seconds.
        xy: ``[rows, 2]`` their scene positions, metres.
        lane: ``[rows]`` their lane ids (negative or NaN: unknown; those rows are ignored).
        origin, rotation: the sample's agent frame (its ``origin_x, origin_y`` and
            ``rotation``: metres, radians).
        t0: the sample's ``t0``, seconds; rows within ``window_s`` of it are used.
        x_range_m: the agent-frame x range drawn, metres.
        slice_m: the length of the slices along x the centres are taken in, metres.
        min_rows: a lane's centre in a slice needs at least this many rows.

    Returns:
        One ``[P, 2]`` polyline (agent frame, metres) per lane line, left to right; gaps
        split a line. Empty when no lane is known there.
    """
    t = np.asarray(t, np.float64)
    lane = np.asarray(lane, np.float64)
    keep = (np.abs(t - t0) <= window_s) & np.isfinite(lane) & (lane >= 0)
    if not keep.any():
        return []
    p = to_agent(np.asarray(xy, np.float64)[keep], np.asarray(origin, np.float64), rotation)
    ids = lane[keep].astype(np.int64)
    inside = (p[:, 0] >= x_range_m[0]) & (p[:, 0] <= x_range_m[1])
    p, ids = p[inside], ids[inside]
    lanes = np.unique(ids)
    if len(lanes) == 0:
        return []
    edges = np.arange(x_range_m[0], x_range_m[1] + slice_m, slice_m)
    mids = 0.5 * (edges[:-1] + edges[1:])
    which = np.clip(np.digitize(p[:, 0], edges) - 1, 0, len(mids) - 1)
    centres = np.full((len(lanes), len(mids)), np.nan)  # [lanes, slices], metres
    for li, lid in enumerate(lanes):
        for si in range(len(mids)):
            y = p[(ids == lid) & (which == si), 1]
            if len(y) >= min_rows:
                centres[li, si] = np.median(y)
    centres = centres[np.isfinite(centres).any(axis=1)]
    if len(centres) == 0:
        return []
    # left to right: the larger agent-frame y is to the left
    centres = centres[np.argsort(-np.nanmedian(centres, axis=1))]
    spacing = np.abs(np.diff(centres, axis=0))
    width = float(np.nanmedian(spacing)) if np.isfinite(spacing).any() else 3.5
    lines = [centres[0] + width / 2]
    lines += [0.5 * (a + b) for a, b in zip(centres[:-1], centres[1:], strict=True)]
    lines.append(centres[-1] - width / 2)
    out = []
    for y in lines:
        finite = np.isfinite(y)
        # split at gaps: consecutive runs of slices with a value
        breaks = np.flatnonzero(np.diff(finite.astype(np.int8)) != 0) + 1
        for run in np.split(np.arange(len(y)), breaks):
            if finite[run[0]] and len(run) >= 2:
                out.append(np.stack([mids[run], y[run]], axis=1))
    return out
