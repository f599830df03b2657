"""Track table → windowed samples (the CS-LSTM / STDAN protocol), vectorised per scene.

A sample is one target agent at one current time ``t0``:

* the scene is resampled to ``base_hz`` (10 Hz; :mod:`cdstraj_jax.data.scene_grid`, whose
  names are importable from here too) and every ``t0_stride``-th base frame is a
  candidate ``t0``; sample arrays step ``stride = base_hz / sample_hz`` base frames (5 Hz).
* ``hist`` ``[hist_len, 2]`` (oldest first, the last point is the position at ``t0``, i.e. the
  origin) and ``fut`` ``[fut_len, 2]`` in the agent-centric frame: origin at the target's
  position at ``t0``, x along its heading at ``t0``, y to its left (metres). A sample needs a
  full history; a shorter future is kept and masked (``fut_mask``).
* ``scene = origin + R(rotation) @ agent`` maps any point back exactly (:func:`to_scene`).
* neighbours: the 13 × 3 grid of CS-LSTM — 13 longitudinal cells of ``grid_cell_m`` (15 ft),
  ``cell = round(x / grid_cell_m) + 6`` so cell 6 is alongside, cell 0 six cells behind;
  columns left / same / right lane by lane index where both lanes are known, otherwise by the
  lateral offset ``y`` in the target's frame (``|y| < w/2`` same, ``y >= w/2`` left). Slot
  ``= column * 13 + cell``. Where two agents fall in one cell, the nearest to the cell centre is
  kept. Each neighbour's history and future are in the target's frame, with masks.
* maneuvers (``lat``: 0 keep, 1 left, 2 right; ``lon``: 0 normal, 1 braking), as CS-LSTM's
  preprocessing does it, in seconds rather than NGSIM frames: see :func:`maneuver_labels`.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data.scene_grid import (
    SceneGrid,
    check_rate,
    dense_grid,
    grid_points,
    grid_scene,
    iter_scene_rows,
)

__all__ = [
    "LAT_CLASSES",
    "LON_CLASSES",
    "SceneGrid",
    "candidate_samples",
    "check_rate",
    "dense_grid",
    "grid_points",
    "grid_scene",
    "iter_scene_rows",
    "maneuver_labels",
    "margins",
    "neighbour_slots",
    "samples_at",
    "scene_samples",
    "to_agent",
    "to_scene",
]

LAT_CLASSES = ("keep", "left", "right")
LON_CLASSES = ("normal", "braking")


def to_agent(points, origin, rotation):
    """Scene → agent frame: ``R(-rotation) @ (points - origin)``.

    Args:
        points: ``[..., 2]`` metres, broadcastable against ``origin`` ``[..., 2]``.
        rotation: heading of the agent frame's x axis, radians (broadcastable to ``[...]``).
    """
    d = np.asarray(points, dtype=np.float64) - origin
    c, s = np.cos(rotation)[..., None], np.sin(rotation)[..., None]
    x, y = d[..., :1], d[..., 1:]
    return np.concatenate([c * x + s * y, -s * x + c * y], -1)


def to_scene(points, origin_x, origin_y, rotation):
    """Agent → scene frame: ``origin + R(rotation) @ points`` (the inverse of :func:`to_agent`).

    Args:
        points: ``[n, ..., 2]`` agent-frame metres.
        origin_x, origin_y, rotation: ``[n]`` per-sample origin (m) and rotation (rad).
    """
    points = np.asarray(points, dtype=np.float64)
    extra = (1,) * (points.ndim - 2)
    ox = np.asarray(origin_x, np.float64).reshape(-1, *extra)
    oy = np.asarray(origin_y, np.float64).reshape(-1, *extra)
    th = np.asarray(rotation, np.float64).reshape(-1, *extra)
    c, s = np.cos(th), np.sin(th)
    x, y = points[..., 0], points[..., 1]
    return np.stack([ox + c * x - s * y, oy + s * x + c * y], -1)


def maneuver_labels(grid: SceneGrid, a, g, origin, rotation, cfg: DataConfig):
    """CS-LSTM maneuver labels for targets ``a`` at grid frames ``g``.

    Lateral (``lat``): with ``ub = min(g + lat_window, last)`` and ``lb = max(g - lat_window,
    first)`` (``first``/``last``: the agent's first and last frame on the grid):
    right (2) if ``lane[ub] > lane[g]`` or ``lane[g] > lane[lb]`` (lane numbers grow to the
    right), else left (1) if ``lane[ub] < lane[g]`` or ``lane[g] < lane[lb]``, else keep (0).
    Where any of the three lanes is unknown, the lateral offset ``y`` in the target's frame at
    ``t0`` decides instead: right if ``y[ub] <= -lat_offset_m`` or ``y[lb] >= lat_offset_m``,
    left if ``y[ub] >= lat_offset_m`` or ``y[lb] <= -lat_offset_m``.

    Longitudinal (``lon``): with ``ub = min(g + lon_fut, last)``, ``lb = max(g - lon_hist,
    first)``, mean speeds along the target's heading ``v_hist = (x[g] - x[lb]) / (g - lb)`` and
    ``v_fut = (x[ub] - x[g]) / (ub - g)``: braking (1) if ``v_fut < braking_ratio * v_hist``
    (i.e. ratio < 0.8 for ``v_hist > 0``), normal (0) otherwise or when ``ub == g`` or
    ``lb == g``.

    Args:
        grid: the scene.
        a, g: ``[n]`` agent indices and grid frames of the samples.
        origin: ``[n, 2]`` positions at ``t0``; rotation: ``[n]`` headings at ``t0``.

    Returns:
        ``(lat, lon)``, ``[n]`` int8 each.
    """
    present = grid.present
    # The agent's first and last frame in the whole scene, in this grid's columns (they may
    # lie outside a time window's columns; every frame clamped to them lies inside).
    first, last = grid.first - grid.frame0, grid.last - grid.frame0
    fps = cfg.base_hz

    def clamp_to_present(target, lo, hi):
        target = np.clip(target, lo, hi)
        # Fall back to the nearest present frame towards g if the target frame is a gap.
        ok = present[a, target]
        return np.where(ok, target, g)

    w = int(round(cfg.lat_window_s * fps))
    ub = clamp_to_present(g + w, first[a], last[a])
    lb = clamp_to_present(g - w, first[a], last[a])
    l0, lu, ll = grid.lane[a, g], grid.lane[a, ub], grid.lane[a, lb]
    known = (l0 > 0) & (lu > 0) & (ll > 0)
    yu = to_agent(grid.pos[a, ub], origin, rotation)[:, 1]
    yl = to_agent(grid.pos[a, lb], origin, rotation)[:, 1]
    thr = cfg.lat_offset_m
    right = np.where(known, (lu > l0) | (l0 > ll), (yu <= -thr) | (yl >= thr))
    left = np.where(known, (lu < l0) | (l0 < ll), (yu >= thr) | (yl <= -thr))
    lat = np.where(right, 2, np.where(left, 1, 0)).astype(np.int8)

    ub = clamp_to_present(g + int(round(cfg.lon_fut_s * fps)), first[a], last[a])
    lb = clamp_to_present(g - int(round(cfg.lon_hist_s * fps)), first[a], last[a])
    xu = to_agent(grid.pos[a, ub], origin, rotation)[:, 0]
    xl = to_agent(grid.pos[a, lb], origin, rotation)[:, 0]
    v_hist = -xl / np.maximum(g - lb, 1)
    v_fut = xu / np.maximum(ub - g, 1)
    braking = (ub != g) & (lb != g) & (v_fut < cfg.braking_ratio * v_hist)
    return lat, braking.astype(np.int8)


def margins(cfg: DataConfig) -> tuple[int, int]:
    """Grid frames before and after ``t0`` that a sample reads: ``(back, ahead)``.

    The history, the future and the maneuver labels' windows (:func:`maneuver_labels`); a
    time window of a scene that covers ``[lo - back, hi + ahead]`` windows every ``t0`` in
    ``[lo, hi)`` exactly as the whole scene does.
    """
    fps = cfg.base_hz
    back = max(
        (cfg.hist_len - 1) * cfg.stride,
        int(round(cfg.lat_window_s * fps)),
        int(round(cfg.lon_hist_s * fps)),
    )
    ahead = max(
        cfg.fut_len * cfg.stride,
        int(round(cfg.lat_window_s * fps)),
        int(round(cfg.lon_fut_s * fps)),
    )
    return back, ahead


def candidate_samples(
    grid: SceneGrid, cfg: DataConfig, lo: int | None = None, hi: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Targets with a full history and at least ``min_fut_len`` future frames.

    ``t0`` candidates are every ``t0_stride``-th grid frame from the scene's
    ``scene_frame0 + (hist_len - 1) * stride``.

    Args:
        lo, hi: only ``t0`` in the absolute grid frames ``[lo, hi)`` (default: the grid's).

    Returns:
        ``(a, g)``: ``[n]`` agent indices and grid columns of ``t0``, sorted by (g, a).
    """
    s, h, f = cfg.stride, cfg.hist_len, cfg.fut_len
    n_agents, n_grid = grid.present.shape
    first_t0 = grid.scene_frame0 + (h - 1) * s
    lo = max(grid.frame0 if lo is None else lo, first_t0)
    hi = min(grid.frame0 + n_grid if hi is None else hi, grid.frame0 + n_grid)
    start = first_t0 + -(-(lo - first_t0) // cfg.t0_stride) * cfg.t0_stride
    g = np.arange(start, hi, cfg.t0_stride) - grid.frame0
    if len(g) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    hist_idx = g[:, None] - s * np.arange(h - 1, -1, -1)[None, :]
    if hist_idx.min() < 0:
        raise ValueError("the grid does not cover the history of its first t0")
    full_hist = grid.present[:, hist_idx].all(-1)  # [A, n_g]
    fut_idx = g[:, None] + s * np.arange(1, f + 1)[None, :]
    fut_ok = (fut_idx + grid.frame0 < grid.scene_frame0 + grid.scene_frames) & (fut_idx < n_grid)
    fut_present = grid.present[:, np.minimum(fut_idx, n_grid - 1)] & fut_ok[None]
    ok = full_hist & (fut_present.sum(-1) >= cfg.min_fut_len)
    ai, gi = np.nonzero(ok.T)[::-1]
    order = np.lexsort((ai, gi))
    return ai[order].astype(np.int64), g[gi[order]].astype(np.int64)


def neighbour_slots(grid: SceneGrid, a, g, origin, rotation, cfg: DataConfig) -> np.ndarray:
    """The CS-LSTM grid of neighbours at ``t0`` for each sample.

    Args:
        a, g: ``[n]`` target agent indices and ``t0`` grid frames, sorted by ``g``.
        origin: ``[n, 2]``; rotation: ``[n]``.

    Returns:
        ``[n, grid_lanes * grid_lon_cells]`` agent indices, -1 where the cell is empty.
    """
    n = len(a)
    cells, lanes = cfg.grid_lon_cells, cfg.grid_lanes
    slots = np.full((n, cells * lanes), -1, dtype=np.int64)
    if n == 0:
        return slots
    # All (sample, agent present at t0) pairs, expanded CSR-style by grid frame.
    pres_g, pres_a = np.nonzero(grid.present.T)
    indptr = np.searchsorted(pres_g, np.arange(grid.present.shape[1] + 1))
    counts = indptr[g + 1] - indptr[g]
    sample = np.repeat(np.arange(n), counts)
    offset = np.arange(len(sample)) - np.repeat(np.cumsum(counts) - counts, counts)
    other = pres_a[indptr[g][sample] + offset]
    keep = other != a[sample]
    sample, other = sample[keep], other[keep]
    rel = to_agent(grid.pos[other, g[sample]], origin[sample], rotation[sample])
    half = cells // 2
    cell = np.round(rel[:, 0] / cfg.grid_cell_m).astype(np.int64) + half
    lt, lo = grid.lane[a[sample], g[sample]], grid.lane[other, g[sample]]
    by_lane = (lt > 0) & (lo > 0)
    w = cfg.lane_width_m
    col_offset = np.where(rel[:, 1] >= w / 2, -1, np.where(rel[:, 1] <= -w / 2, 1, 0))
    col_offset = np.where(np.abs(rel[:, 1]) >= 1.5 * w, 99, col_offset)
    col = np.where(by_lane, lo - lt, col_offset) + lanes // 2
    valid = (cell >= 0) & (cell < cells) & (col >= 0) & (col < lanes)
    sample, other, cell, col, rel = sample[valid], other[valid], cell[valid], col[valid], rel[valid]
    slot = col * cells + cell
    dist = np.abs(rel[:, 0] - (cell - half) * cfg.grid_cell_m)
    order = np.lexsort((other, dist, slot, sample))
    sample, other, slot = sample[order], other[order], slot[order]
    if len(sample) == 0:
        return slots
    first = np.r_[True, (sample[1:] != sample[:-1]) | (slot[1:] != slot[:-1])]
    slots[sample[first], slot[first]] = other[first]
    return slots


def scene_samples(grid: SceneGrid, cfg: DataConfig) -> dict[str, np.ndarray] | None:
    """All samples of one scene as column arrays (see ``docs/data.md`` for shapes)."""
    a, g = candidate_samples(grid, cfg)
    if len(a) == 0:
        return None
    return samples_at(grid, a, g, cfg)


def samples_at(grid: SceneGrid, a, g, cfg: DataConfig) -> dict[str, np.ndarray]:
    """The samples of targets ``a`` at grid columns ``g`` (:func:`candidate_samples`).

    Args:
        a, g: ``[n]`` agent indices and ``t0`` columns, sorted by (g, a).

    Returns:
        Column arrays with a leading ``[n]`` axis (see ``docs/data.md`` for shapes).
    """
    s, h, f = cfg.stride, cfg.hist_len, cfg.fut_len
    n_grid = grid.present.shape[1]
    scene_end = grid.scene_frame0 + grid.scene_frames - grid.frame0  # in this grid's columns
    origin = grid.pos[a, g]
    rotation = np.angle(np.exp(1j * grid.heading[a, g]))
    hist_idx = g[:, None] - s * np.arange(h - 1, -1, -1)[None, :]
    fut_raw = g[:, None] + s * np.arange(1, f + 1)[None, :]
    fut_idx = np.minimum(fut_raw, n_grid - 1)

    def track(agent, idx, valid_idx):
        """Agent-frame positions ``[n, T, 2]`` and masks of targets at frames ``idx``."""
        ai, o, r = agent[:, None], origin[:, None, :], rotation[:, None]
        mask = grid.present[ai, idx] & valid_idx
        local = to_agent(np.where(mask[..., None], grid.pos[ai, idx], 0.0), o, r)
        return np.where(mask[..., None], local, 0.0).astype(np.float32), mask

    def track_slots(slots, idx, valid_idx):
        """The same ``[n, k, T, 2]`` for neighbour slots (-1 empty), computed only where a
        slot is occupied: most are empty, and an empty slot is zeros with a False mask."""
        si, ki = np.nonzero(slots >= 0)
        ai, ti = slots[si, ki][:, None], idx[si]
        mask_m = grid.present[ai, ti] & valid_idx[si]
        local = to_agent(
            np.where(mask_m[..., None], grid.pos[ai, ti], 0.0),
            origin[si][:, None, :],
            rotation[si][:, None],
        )
        out = np.zeros((*slots.shape, idx.shape[1], 2), np.float32)
        mask = np.zeros((*slots.shape, idx.shape[1]), bool)
        out[si, ki] = np.where(mask_m[..., None], local, 0.0)
        mask[si, ki] = mask_m
        return out, mask

    fut_valid = (fut_raw < scene_end) & (fut_raw < n_grid)
    hist, hist_mask = track(a, hist_idx, np.ones_like(hist_idx, bool))
    fut, fut_mask = track(a, fut_idx, fut_valid)
    slots = neighbour_slots(grid, a, g, origin, rotation, cfg)
    nbr_hist, nbr_hist_mask = track_slots(slots, hist_idx, np.ones_like(hist_idx, bool))
    nbr_fut, nbr_fut_mask = track_slots(slots, fut_idx, fut_valid)
    lat, lon = maneuver_labels(grid, a, g, origin, rotation, cfg)
    n = len(a)
    return {
        "dataset": np.full(n, grid.dataset, dtype=object),
        "scene": np.full(n, grid.scene, dtype=object),
        "agent_id": grid.agent_ids[a].astype(np.int64),
        "t0": (grid.t_start + (g + grid.frame0 - grid.scene_frame0) * grid.dt).astype(np.float64),
        "origin_x": origin[:, 0].astype(np.float64),
        "origin_y": origin[:, 1].astype(np.float64),
        "rotation": rotation.astype(np.float64),
        "hist": hist,
        "hist_mask": hist_mask,
        "fut": fut,
        "fut_mask": fut_mask,
        "nbr_id": np.where(slots >= 0, grid.agent_ids[np.maximum(slots, 0)], -1).astype(np.int64),
        "nbr_hist": nbr_hist,
        "nbr_hist_mask": nbr_hist_mask,
        "nbr_fut": nbr_fut,
        "nbr_fut_mask": nbr_fut_mask,
        "lat_maneuver": lat,
        "lon_maneuver": lon,
    }
