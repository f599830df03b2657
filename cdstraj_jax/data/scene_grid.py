"""A scene resampled onto the ``base_hz`` grid: :class:`SceneGrid` and how it is built.

The first step of windowing (:mod:`cdstraj_jax.data.windows`): a scene's track-table rows are
checked for a constant time step (:func:`scene_dt`, :func:`check_rate`), resampled agent by
agent onto the base grid as sparse points (:func:`grid_points`) and laid out densely
(:func:`dense_grid`), for the whole scene (:func:`grid_scene`) or for one time window of it
(:mod:`cdstraj_jax.data.chunks`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa

from cdstraj_jax.config import DataConfig
from cdstraj_jax.errors import InputError


@dataclasses.dataclass
class SceneGrid:
    """One scene, or one time window of it, resampled onto the base grid.

    Grid frame ``G`` (an absolute frame number) is at ``t = G / base_hz``; the arrays hold the
    frames ``frame0 .. frame0 + n - 1`` of the agents present in them. A whole scene has
    ``frame0 == scene_frame0``; a time window of it (:mod:`cdstraj_jax.data.chunks`) carries
    the scene's own bounds, so that every rule that depends on them (the ``t0`` lattice, the
    end of the recording, an agent's first and last frame) gives what the whole scene gives.

    Attributes:
        scene: scene name.
        dataset: source family.
        agent_ids: ``[A]`` agent ids.
        t_start: time of the scene's first grid frame ``scene_frame0``, seconds.
        dt: base grid step, seconds.
        pos: ``[A, n, 2]`` positions, metres (NaN where absent).
        heading: ``[A, n]`` yaw, radians.
        lane: ``[A, n]`` lane index, -1 unknown or absent.
        present: ``[A, n]`` bool.
        frame0: absolute grid frame of column 0.
        scene_frame0: the scene's first grid frame (``t0`` candidates lie on
            ``scene_frame0 + (hist_len - 1) * stride + k * t0_stride``).
        scene_frames: grid frames of the whole scene (a frame at or after
            ``scene_frame0 + scene_frames`` is beyond the recording).
        first, last: ``[A]`` each agent's first and last present grid frame in the whole
            scene, absolute.
    """

    scene: str
    dataset: str
    agent_ids: np.ndarray
    t_start: float
    dt: float
    pos: np.ndarray
    heading: np.ndarray
    lane: np.ndarray
    present: np.ndarray
    frame0: int = 0
    scene_frame0: int = 0
    scene_frames: int = -1
    first: np.ndarray | None = None
    last: np.ndarray | None = None

    def __post_init__(self):
        n_agents, n = self.present.shape
        if self.scene_frames < 0:
            self.scene_frames = n
        if self.first is None or self.last is None:
            any_ = self.present.any(1)
            self.first = np.where(any_, np.argmax(self.present, 1), 0) + self.frame0
            self.last = np.where(any_, n - 1 - np.argmax(self.present[:, ::-1], 1), 0)
            self.last = self.last + self.frame0


def scene_dt(t, frame, agent, scene, source):
    """A scene's source time step from its rows, checked to be constant.

    Args:
        t, frame, agent: ``[rows]`` times (s), frames and agent ids, sorted by (agent, frame).
        scene: the scene's name; source: the file, for the error.

    Returns:
        The step in seconds, or ``None`` if no agent is seen in two frames.

    Raises:
        InputError: the step between an agent's consecutive rows is not the same everywhere.
    """
    same = agent[1:] == agent[:-1]
    df = np.diff(frame)[same]
    dtt = np.diff(t)[same]
    if len(df) == 0:
        return None
    step = dtt / df
    dt = float(np.median(step))
    if not np.allclose(step, dt, rtol=1e-4, atol=1e-6):
        i = int(np.flatnonzero(~np.isclose(step, dt, rtol=1e-4, atol=1e-6))[0])
        raise InputError(
            source,
            f"column 't': scene '{scene}' has a non-constant time step ({step[i]:.6f} s vs "
            f"{dt:.6f} s); t must equal t_origin + frame * dt",
        )
    return dt


def check_rate(dt_src: float, scene: str, cfg: DataConfig, source=None) -> None:
    """Raises if a scene sampled every ``dt_src`` seconds is too coarse for the samples."""
    base_dt = 1.0 / cfg.base_hz
    if dt_src > base_dt * (1 + 1e-6) and dt_src > 1.0 / cfg.sample_hz * (1 + 1e-6):
        raise InputError(
            source,
            f"column 't': scene '{scene}' is sampled every {dt_src:.3f} s, coarser than the "
            f"{1 / cfg.sample_hz:.3f} s of the samples",
        )


def grid_points(rows: dict, cfg: DataConfig, dt_src: float) -> dict[str, np.ndarray]:
    """Resamples whole agents' rows onto the ``base_hz`` grid, as sparse points.

    Grid frame ``g`` is at ``t = g / base_hz``. A source frame on the grid (10 Hz, 50 Hz, ...)
    is taken as it is; otherwise (25 Hz highD) positions, heading (unwrapped) and lane
    (previous frame) are interpolated linearly between the two source frames around it, never
    across a gap of more than one source frame and never beyond an agent's first/last frame.
    Each agent is resampled from its own rows only, so the agents of a scene can be gridded
    in any batches that hold each agent whole.

    Args:
        rows: track-table columns as numpy arrays, sorted by (agent_id, frame), each agent's
            rows all present.
        cfg: the data config.
        dt_src: the scene's source time step, seconds.

    Returns:
        ``agent [P]`` (index into ``agent_ids``), ``g [P]`` (absolute grid frame), ``x, y,
        heading [P]`` and ``lane [P]`` (-1 unknown) of every present grid point, sorted by
        (agent, g); per agent ``agent_ids [A]``, ``g_lo, g_hi [A]`` (first and last grid
        frame in its time span, present or not), ``first, last [A]`` (first/last present
        grid frame; -1 and -2 for an agent with none).
    """
    agent, t = rows["agent_id"], rows["t"]
    base_dt = 1.0 / cfg.base_hz
    starts = np.flatnonzero(np.r_[True, agent[1:] != agent[:-1]])
    ends = np.r_[starts[1:], len(agent)]
    g_lo = np.ceil(t[starts] / base_dt - 1e-6).astype(np.int64)
    g_hi = np.floor(t[ends - 1] / base_dt + 1e-6).astype(np.int64)
    x, y, hd = rows["x"], rows["y"], rows["heading"]
    ln = rows["lane"]
    first = np.full(len(starts), -1, np.int64)
    last = np.full(len(starts), -2, np.int64)
    parts = []
    for a, (s, e) in enumerate(zip(starts, ends, strict=True)):
        if g_hi[a] < g_lo[a]:
            continue
        gs = np.arange(g_lo[a], g_hi[a] + 1)
        tg = gs * base_dt
        ta = t[s:e]
        j = np.clip(np.searchsorted(ta, tg - 1e-9, side="left"), 0, len(ta) - 1)
        exact = np.abs(ta[j] - tg) < 1e-6
        jl = np.clip(np.searchsorted(ta, tg, side="right") - 1, 0, len(ta) - 1)
        jr = np.clip(jl + 1, 0, len(ta) - 1)
        span = ta[jr] - ta[jl]
        ok = exact | ((span > 0) & (span <= dt_src * 1.5 + 1e-9) & (ta[jl] <= tg) & (ta[jr] >= tg))
        if not ok.any():
            continue
        w = np.where(exact | (span <= 0), 0.0, (tg - ta[jl]) / np.where(span > 0, span, 1.0))
        il = np.where(exact, j, jl) + s
        ir = np.where(exact, j, jr) + s
        hu = np.unwrap(hd[s:e])
        il, ir, w, gs = il[ok], ir[ok], w[ok], gs[ok]
        first[a], last[a] = gs[0], gs[-1]
        parts.append(
            (
                np.full(len(gs), a, np.int64),
                gs,
                x[il] * (1 - w) + x[ir] * w,
                y[il] * (1 - w) + y[ir] * w,
                hu[il - s] * (1 - w) + hu[ir - s] * w,
                ln[il],
            )
        )
    names = ("agent", "g", "x", "y", "heading", "lane")
    dtypes = (np.int64, np.int64, np.float64, np.float64, np.float64, np.int32)
    if parts:
        out = {k: np.concatenate([p[i] for p in parts]) for i, k in enumerate(names)}
    else:
        out = {k: np.zeros(0, d) for k, d in zip(names, dtypes, strict=True)}
    out["lane"] = out["lane"].astype(np.int32, copy=False)
    out.update(agent_ids=agent[starts], g_lo=g_lo, g_hi=g_hi, first=first, last=last)
    return out


def dense_grid(
    points: dict, agent_ids, first, last, frame0: int, frame1: int, meta: dict
) -> SceneGrid:
    """The :class:`SceneGrid` of frames ``[frame0, frame1)`` from sparse grid points.

    Args:
        points: ``agent, g, x, y, heading, lane`` as :func:`grid_points` returns them (only
            the points inside the frames are used); ``agent`` indexes ``agent_ids``.
        agent_ids, first, last: ``[A]`` per agent.
        meta: ``scene, dataset, t_start, dt, scene_frame0, scene_frames``.
    """
    n_agents, n = len(agent_ids), frame1 - frame0
    inside = (points["g"] >= frame0) & (points["g"] < frame1)
    a, gi = points["agent"][inside], points["g"][inside] - frame0
    pos = np.full((n_agents, n, 2), np.nan)
    heading = np.full((n_agents, n), np.nan)
    lane = np.full((n_agents, n), -1, dtype=np.int32)
    present = np.zeros((n_agents, n), bool)
    pos[a, gi, 0] = points["x"][inside]
    pos[a, gi, 1] = points["y"][inside]
    heading[a, gi] = points["heading"][inside]
    lane[a, gi] = points["lane"][inside]
    present[a, gi] = True
    return SceneGrid(
        agent_ids=np.asarray(agent_ids),
        pos=pos,
        heading=heading,
        lane=lane,
        present=present,
        frame0=frame0,
        first=np.asarray(first),
        last=np.asarray(last),
        **meta,
    )


def grid_scene(rows: dict, cfg: DataConfig, *, source=None) -> SceneGrid | None:
    """Resamples one whole scene's rows onto the ``base_hz`` grid (see :func:`grid_points`).

    Args:
        rows: the scene's track-table columns as numpy arrays, sorted by (agent_id, frame).
        cfg: the data config.

    Returns:
        The :class:`SceneGrid`, or ``None`` if the scene has no agent seen in two frames.
    """
    agent, frame, t = rows["agent_id"], rows["frame"], rows["t"]
    scene = str(rows["scene"][0])
    dt_src = scene_dt(t, frame, agent, scene, source)
    if dt_src is None:
        return None
    check_rate(dt_src, scene, cfg, source)
    pts = grid_points(rows, cfg, dt_src)
    g0 = int(pts["g_lo"].min())
    g1 = max(int(pts["g_hi"].max()) + 1, g0)
    base_dt = 1.0 / cfg.base_hz
    meta = {
        "scene": scene,
        "dataset": str(rows["dataset"][0]),
        "t_start": g0 * base_dt,
        "dt": base_dt,
        "scene_frame0": g0,
        "scene_frames": g1 - g0,
    }
    return dense_grid(pts, pts["agent_ids"], pts["first"], pts["last"], g0, g1, meta)


def iter_scene_rows(tracks: pa.Table):
    """Yields each scene's columns as numpy arrays (the table is sorted by scene)."""
    scene = tracks.column("scene").to_numpy(zero_copy_only=False)
    bounds = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1], True])
    names = ("dataset", "scene", "agent_id", "frame", "t", "x", "y", "heading")
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        part = tracks.slice(lo, hi - lo)
        rows = {k: part.column(k).to_numpy(zero_copy_only=False) for k in names}
        rows["lane"] = part.column("lane").fill_null(-1).to_numpy().astype(np.int32)
        yield rows
