"""Windowing in bounded chunks: a scene is gridded agent by agent, then windowed by time.

A scene of a track table (sorted by agent) is read in pieces of whole agents
(:func:`cdstraj_jax.data.track_store.scan_tracks`). Each piece is resampled onto the base grid
(:func:`cdstraj_jax.data.scene_grid.grid_points`) and its grid points are spilled to the scene's
time buckets: bucket ``k`` holds every point of grid frames ``[k B - back, (k + 1) B + ahead)``
(``B = bucket_frames``; ``back``, ``ahead``: :func:`cdstraj_jax.data.windows.margins`), so it
holds everything the samples with ``t0`` in ``[k B, (k + 1) B)`` read. Each bucket is then
windowed on its own (:func:`window_bucket`), in worker processes, into samples that are
array for array those of windowing the whole scene at once, in the same order.

Peak memory is a piece of rows, one bucket's grid (agents present in ``B + back + ahead``
frames) and ``sub_batch`` samples per worker: it grows neither with a scene's length nor with
the number of scenes. Time is linear in the rows.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data.sample_stats import SplitStats
from cdstraj_jax.data.scene_grid import check_rate, dense_grid, grid_points, scene_dt
from cdstraj_jax.data.track_store import piece_arrays, scan_tracks
from cdstraj_jax.data.windows import candidate_samples, margins, samples_at
from cdstraj_jax.errors import InputError

BUCKET_S = 30.0
"""Seconds of ``t0`` per time bucket."""

SUB_BATCH = 2048
"""Samples computed at a time within a bucket (about 30 MB of arrays)."""

PARALLEL_MIN_ROWS = 200_000
"""Tables with fewer rows are windowed in the calling process (no worker start-up)."""

_SPILL_SCHEMA = pa.schema(
    [
        ("agent", pa.int64()),
        ("g", pa.int64()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("heading", pa.float64()),
        ("lane", pa.int32()),
    ]
)
_IPC = pa.ipc.IpcWriteOptions(compression="lz4")


@dataclasses.dataclass(frozen=True)
class BucketTask:
    """One time bucket of one scene, to be windowed.

    Attributes:
        index: position in the windowing order (scenes sorted, buckets by time).
        split: the scene's split.
        spill: the Arrow IPC file of the bucket's grid points.
        agents: the ``.npz`` of the scene's ``agent_ids``, ``first`` and ``last``.
        frame0, frame1: the absolute grid frames the bucket holds, ``[frame0, frame1)``.
        lo, hi: the ``t0`` frames it windows, ``[lo, hi)``.
        meta: the scene's ``scene, dataset, t_start, dt, scene_frame0, scene_frames``.
        cfg: the data config of the scene's split.
        out: the Arrow IPC file the samples are written to.
    """

    index: int
    split: str
    spill: str
    agents: str
    frame0: int
    frame1: int
    lo: int
    hi: int
    meta: dict
    cfg: DataConfig
    out: str


class SceneSpill:
    """Grids one scene's pieces and spills the grid points into time-bucket files."""

    def __init__(self, directory: Path, scene: str, dataset: str, cfg: DataConfig, source):
        self.dir, self.scene, self.dataset, self.cfg, self.source = (
            directory,
            scene,
            dataset,
            cfg,
            source,
        )
        self.dir.mkdir(parents=True, exist_ok=True)
        self.bucket = max(int(round(BUCKET_S * cfg.base_hz)), 1)
        self.back, self.ahead = margins(cfg)
        self.dt_src: float | None = None
        self.writers: dict[int, pa.ipc.RecordBatchStreamWriter] = {}
        self.agent_ids: list[np.ndarray] = []
        self.first: list[np.ndarray] = []
        self.last: list[np.ndarray] = []
        self.g_lo, self.g_hi = None, None
        self.n_agents = 0

    def add(self, rows: dict) -> None:
        """Adds whole agents (:func:`piece_arrays` of a piece of this scene)."""
        dt = scene_dt(rows["t"], rows["frame"], rows["agent_id"], self.scene, self.source)
        if dt is not None:
            if self.dt_src is None:
                check_rate(dt, self.scene, self.cfg, self.source)
                self.dt_src = dt
            elif not np.isclose(dt, self.dt_src, rtol=1e-4, atol=1e-6):
                raise InputError(
                    self.source,
                    f"column 't': scene '{self.scene}' has a non-constant time step ({dt:.6f} "
                    f"s vs {self.dt_src:.6f} s); t must equal t_origin + frame * dt",
                )
        # Without a known step, only agents of one row remain, which need none (no
        # interpolation): their points are the same under any step.
        pts = grid_points(rows, self.cfg, self.dt_src if self.dt_src is not None else 0.0)
        self.agent_ids.append(pts["agent_ids"])
        self.first.append(pts["first"])
        self.last.append(pts["last"])
        lo, hi = int(pts["g_lo"].min()), int(pts["g_hi"].max())
        self.g_lo = lo if self.g_lo is None else min(self.g_lo, lo)
        self.g_hi = hi if self.g_hi is None else max(self.g_hi, hi)
        agent = pts["agent"] + self.n_agents
        self.n_agents += len(pts["agent_ids"])
        g = pts["g"]
        if len(g) == 0:
            return
        k_min = np.floor_divide(g - self.ahead, self.bucket)
        k_max = np.floor_divide(g + self.back, self.bucket)
        reps = k_max - k_min + 1
        idx = np.repeat(np.arange(len(g)), reps)
        k = np.repeat(k_min, reps) + (np.arange(len(idx)) - np.repeat(np.cumsum(reps) - reps, reps))
        order = np.argsort(k, kind="stable")
        idx, k = idx[order], k[order]
        bounds = np.flatnonzero(np.r_[True, k[1:] != k[:-1], True])
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            sel = idx[a:b]
            batch = pa.record_batch(
                [
                    agent[sel],
                    g[sel],
                    pts["x"][sel],
                    pts["y"][sel],
                    pts["heading"][sel],
                    pts["lane"][sel],
                ],
                schema=_SPILL_SCHEMA,
            )
            kk = int(k[a])
            if kk not in self.writers:
                path = self.dir / f"bucket-{kk:08d}.arrow"
                self.writers[kk] = pa.ipc.new_stream(str(path), _SPILL_SCHEMA, options=_IPC)
            self.writers[kk].write_batch(batch)

    def finish(self, split: str, cfg: DataConfig, first_index: int) -> list[BucketTask]:
        """Closes the spill; the scene's bucket tasks (none if it has no gridded agent)."""
        for w in self.writers.values():
            w.close()
        if self.dt_src is None or not self.writers:
            return []
        agents = self.dir / "agents.npz"
        np.savez(
            agents,
            agent_ids=np.concatenate(self.agent_ids),
            first=np.concatenate(self.first),
            last=np.concatenate(self.last),
        )
        g0, g1 = self.g_lo, max(self.g_hi + 1, self.g_lo)
        base_dt = 1.0 / self.cfg.base_hz
        meta = {
            "scene": self.scene,
            "dataset": self.dataset,
            "t_start": g0 * base_dt,
            "dt": base_dt,
            "scene_frame0": g0,
            "scene_frames": g1 - g0,
        }
        tasks = []
        for kk in sorted(self.writers):
            lo, hi = kk * self.bucket, (kk + 1) * self.bucket
            tasks.append(
                BucketTask(
                    index=first_index + len(tasks),
                    split=split,
                    spill=str(self.dir / f"bucket-{kk:08d}.arrow"),
                    agents=str(agents),
                    frame0=max(lo - self.back, g0),
                    frame1=min(hi + self.ahead, g1),
                    lo=lo,
                    hi=hi,
                    meta=meta,
                    cfg=cfg,
                    out=str(self.dir / f"samples-{kk:08d}.arrow"),
                )
            )
        return tasks


def window_bucket(task: BucketTask, schema: pa.Schema) -> tuple[int, SplitStats]:
    """Windows one bucket into ``task.out`` (Arrow IPC, one batch per sub-batch).

    Returns:
        ``(samples, stats)``; no file is written for a bucket without samples.
    """
    from cdstraj_jax.data.sample_format import to_arrow

    with pa.ipc.open_stream(task.spill) as reader:
        points = reader.read_all()
    os.unlink(task.spill)
    stats = SplitStats()
    if points.num_rows == 0:
        return 0, stats
    pts = {k: points.column(k).to_numpy() for k in _SPILL_SCHEMA.names}
    with np.load(task.agents) as scene_agents:
        ids, first, last = (scene_agents[k] for k in ("agent_ids", "first", "last"))
    local, pts["agent"] = np.unique(pts["agent"], return_inverse=True)
    grid = dense_grid(
        pts, ids[local], first[local], last[local], task.frame0, task.frame1, task.meta
    )
    a, g = candidate_samples(grid, task.cfg, task.lo, task.hi)
    if len(a) == 0:
        return 0, stats
    with pa.OSFile(task.out, "wb") as sink, pa.ipc.new_file(sink, schema, options=_IPC) as w:
        for i in range(0, len(a), SUB_BATCH):
            samples = samples_at(grid, a[i : i + SUB_BATCH], g[i : i + SUB_BATCH], task.cfg)
            stats.add(samples)
            w.write_table(to_arrow(samples, schema))
    return len(a), stats


class Windower:
    """Windows a track table bucket by bucket, yielding the buckets' samples in order.

    Iterating yields ``(task, samples_file or None, stats)`` in windowing order (scenes
    sorted, buckets by time); the caller reads and deletes each samples file. With more than
    one worker the buckets are windowed in a process pool while the calling process grids the
    next scene; at most ``2 * workers`` finished buckets wait on disk.

    Args:
        source: a track table file or an in-memory table.
        cfg: the data config.
        split_of: scene → split.
        scratch: an empty directory for the spill.
        schema: the samples' Arrow schema.
        workers: processes that window buckets (1: all in this process).
        split_cfg: split → the data config its scenes are windowed with.
    """

    def __init__(self, source, cfg, split_of, scratch, schema, *, workers=1, split_cfg=None):
        self.source, self.cfg, self.split_of = source, cfg, split_of
        self.scratch, self.schema, self.workers = Path(scratch), schema, workers
        self.split_cfg = split_cfg or {}
        self.scenes_without_samples: list[str] = []
        self._name = None if isinstance(source, pa.Table) else source

    def _scenes(self):
        """Yields ``(scene, tasks)`` as each scene's spill is finished."""
        spill: SceneSpill | None = None
        index = 0
        for piece in scan_tracks(self.source):
            scene = piece.column("scene")[0].as_py()
            if spill is None or spill.scene != scene:
                if spill is not None:
                    tasks = self._finish(spill, index)
                    index += len(tasks)
                    yield spill.scene, tasks
                dataset = piece.column("dataset")[0].as_py()
                spill = SceneSpill(
                    self.scratch / f"scene-{index:08d}", scene, dataset, self.cfg, self._name
                )
            spill.add(piece_arrays(piece))
        if spill is not None:
            yield spill.scene, self._finish(spill, index)

    def _finish(self, spill: SceneSpill, index: int) -> list[BucketTask]:
        split = self.split_of[spill.scene]
        return spill.finish(split, self.split_cfg.get(split, self.cfg), index)

    def __iter__(self):
        if self.workers <= 1:
            for scene, tasks in self._scenes():
                n = 0
                for task in tasks:
                    count, stats = window_bucket(task, self.schema)
                    n += count
                    yield task, (task.out if count else None), stats
                if n == 0:
                    self.scenes_without_samples.append(scene)
            return
        ctx = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(self.workers, mp_context=ctx) as pool:
            pending: deque[tuple[str, BucketTask, Future, bool]] = deque()
            counts: dict[str, int] = {}

            def drain(block: bool):
                while pending and (block or pending[0][2].done()):
                    scene, task, future, last = pending.popleft()
                    count, stats = future.result()
                    counts[scene] = counts.get(scene, 0) + count
                    if last and counts[scene] == 0:
                        self.scenes_without_samples.append(scene)
                    yield task, (task.out if count else None), stats

            for scene, tasks in self._scenes():
                if not tasks:
                    counts[scene] = 0
                    # Keep the order: a scene without buckets reports after those before it.
                    yield from drain(block=True)
                    self.scenes_without_samples.append(scene)
                    continue
                for i, task in enumerate(tasks):
                    future = pool.submit(window_bucket, task, self.schema)
                    pending.append((scene, task, future, i == len(tasks) - 1))
                    while len(pending) > 2 * self.workers:
                        yield from drain(block=False)
                        if len(pending) > 2 * self.workers:
                            pending[0][2].result()  # wait for the oldest
                    yield from drain(block=False)
            yield from drain(block=True)
