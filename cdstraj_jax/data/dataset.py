"""Writing a sample directory: a track table windowed into Parquet sample shards and a
manifest (:func:`write_samples`, ``cdstraj windows``), split by scene (:func:`assign_splits`).

The directory's layout is :mod:`cdstraj_jax.data.sample_format`; it is read by
:class:`~cdstraj_jax.data.sample_dataset.SampleDataset`. Both modules' names are importable
from here too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cdstraj_jax.config import DataConfig, to_dict
from cdstraj_jax.data.chunks import PARALLEL_MIN_ROWS, Windower
from cdstraj_jax.data.sample_dataset import SampleDataset, summarize_samples
from cdstraj_jax.data.sample_format import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    ROW_GROUP,
    SAMPLE_KEYS,
    SCALAR_COLUMNS,
    SPLIT_KEY,
    SPLITS,
    sample_arrays,
    sample_schema,
    to_arrow,
)
from cdstraj_jax.data.sample_stats import SplitStats
from cdstraj_jax.data.track_store import open_tracks, scene_names
from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_dir, sha256_files, write_json

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "ROW_GROUP",
    "SAMPLE_KEYS",
    "SCALAR_COLUMNS",
    "SPLITS",
    "SPLIT_KEY",
    "SampleDataset",
    "assign_splits",
    "default_workers",
    "sample_arrays",
    "sample_schema",
    "summarize_samples",
    "to_arrow",
    "write_samples",
    "write_shard",
]


def assign_splits(scenes, cfg: DataConfig) -> dict[str, str]:
    """Scene → split, deterministic and by scene (so no agent is ever in two splits).

    With ``cfg.split_scenes`` the listed assignment is used (every scene must be listed).
    Otherwise scenes are ordered by ``sha256(f"{split_seed}:{scene}")`` and cut by
    ``split_fractions``, rounding so that each split gets at least one scene when there are
    three or more.
    """
    scenes = sorted(set(scenes))
    if cfg.split_scenes is not None:
        mapping = {}
        for split, names in cfg.split_scenes:
            if split not in SPLITS:
                raise InputError(None, f"data.split_scenes: unknown split '{split}'")
            for s in names:
                mapping[s] = split
        missing = [s for s in scenes if s not in mapping]
        if missing:
            raise InputError(None, f"data.split_scenes: scene(s) {missing[:5]} not assigned")
        return {s: mapping[s] for s in scenes}
    order = sorted(scenes, key=lambda s: hashlib.sha256(f"{cfg.split_seed}:{s}".encode()).digest())
    n = len(order)
    fr = np.asarray(cfg.split_fractions, dtype=float)
    if fr.shape != (3,) or (fr < 0).any() or fr.sum() <= 0:
        raise InputError(None, f"data.split_fractions: value {tuple(fr)} is not 3 fractions")
    fr = fr / fr.sum()
    n_val = int(round(fr[1] * n))
    n_test = int(round(fr[2] * n))
    if n >= 3:
        n_val = max(n_val, 1) if fr[1] > 0 else 0
        n_test = max(n_test, 1) if fr[2] > 0 else 0
    n_train = max(n - n_val - n_test, 0)
    out = {}
    for i, s in enumerate(order):
        out[s] = "train" if i < n_train else ("val" if i < n_train + n_val else "test")
    return out


class _ShardWriter:
    """Packs a split's samples, in order, into shards of ``shard_size`` samples.

    Shards are encoded on ``pool``'s threads (Parquet encoding releases the GIL), so the
    encoding of one shard overlaps the packing of the next.
    """

    def __init__(self, directory: Path, split: str, cfg: DataConfig, pool: ThreadPoolExecutor):
        self.dir, self.split, self.cfg, self.pool = directory, split, cfg, pool
        self.pending: list[pa.Table] = []
        self.pending_n = 0
        self.shards: list[str] = []
        self.futures: deque[Future] = deque()

    def add(self, table: pa.Table):
        self.pending.append(table)
        self.pending_n += table.num_rows
        while self.pending_n >= self.cfg.shard_size:
            self._flush(self.cfg.shard_size)

    def _flush(self, n: int):
        merged = pa.concat_tables(self.pending)
        name = f"{self.split}-{len(self.shards):05d}.parquet"
        head = merged.slice(0, n)
        head = head.replace_schema_metadata({**head.schema.metadata, SPLIT_KEY: self.split})
        self.futures.append(self.pool.submit(write_shard, head, self.dir / name))
        while len(self.futures) > 2:  # bounds the shards held in memory
            self.futures.popleft().result()
        self.shards.append(name)
        rest = merged.slice(n)
        self.pending = [rest] if rest.num_rows else []
        self.pending_n = rest.num_rows

    def close(self):
        if self.pending_n:
            self._flush(self.pending_n)
        while self.futures:
            self.futures.popleft().result()


def write_shard(table: pa.Table, path: Path) -> None:
    """Writes one sample shard (zstd; no dictionaries or statistics for the array columns,
    which makes it smaller and faster to write and to read)."""
    pq.write_table(
        table,
        path,
        compression="zstd",
        row_group_size=ROW_GROUP,
        use_dictionary=["dataset", "scene"],
        write_statistics=False,
    )


def default_workers() -> int:
    """Worker processes for windowing: the CPUs this process may use, at most 8."""
    return max(1, min(len(os.sched_getaffinity(0)), 8))


def write_samples(
    tracks,
    out_dir: str | os.PathLike,
    cfg: DataConfig,
    *,
    source_paths=(),
    overwrite: bool = False,
    workers: int | None = None,
) -> dict:
    """Windows a track table into a sample directory (atomically) and returns its manifest.

    The table is read in pieces and windowed in time buckets (:mod:`cdstraj_jax.data.chunks`),
    so memory does not grow with it; the samples and shards are those of windowing each scene
    whole, in scene order.

    Args:
        tracks: a track table file (streamed), or a validated in-memory table.
        out_dir: the sample directory to create.
        cfg: windowing, grid, maneuver and split settings.
        source_paths: the files ``tracks`` came from, hashed into the manifest (default: the
            table file).
        overwrite: replace an existing ``out_dir`` once the new one is complete.
        workers: processes that window (default: :func:`default_workers`; tables under
            ``PARALLEL_MIN_ROWS`` rows are windowed in this process).
    """
    in_memory = isinstance(tracks, pa.Table)
    if not in_memory and not source_paths:
        source_paths = [str(tracks)]
    rows = tracks.num_rows if in_memory else open_tracks(tracks).metadata.num_rows
    scenes = scene_names(tracks)
    split_of = assign_splits(scenes, cfg)
    if workers is None:
        workers = default_workers() if rows >= PARALLEL_MIN_ROWS else 1
    split_cfg = {}
    if cfg.eval_t0_stride is not None:
        eval_cfg = dataclasses.replace(cfg, t0_stride=cfg.eval_t0_stride)
        split_cfg = {"val": eval_cfg, "test": eval_cfg}
    stats = {s: SplitStats() for s in SPLITS}
    schema = sample_schema(cfg)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp, ThreadPoolExecutor(2) as pool:
        writers = {s: _ShardWriter(tmp, s, cfg, pool) for s in SPLITS}
        scratch = tmp / ".windowing"
        windower = Windower(
            tracks, cfg, split_of, scratch, schema, workers=workers, split_cfg=split_cfg
        )
        for task, samples_file, task_stats in windower:
            if samples_file is not None:
                with pa.memory_map(samples_file) as source:
                    reader = pa.ipc.open_file(source)
                    for i in range(reader.num_record_batches):
                        writers[task.split].add(pa.Table.from_batches([reader.get_batch(i)]))
                os.unlink(samples_file)
            stats[task.split].merge(task_stats)
        for w in writers.values():
            w.close()
        shutil.rmtree(scratch, ignore_errors=True)
        manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "data_config": to_dict(cfg),
            "shapes": {k: list(s) for k, (s, _) in sample_arrays(cfg).items()},
            "classes": {"lat_maneuver": list(LAT_CLASSES), "lon_maneuver": list(LON_CLASSES)},
            "source": {
                "files": [os.path.basename(p) for p in source_paths],
                "sha256": sha256_files(source_paths) if source_paths else None,
                "rows": int(rows),
                "scenes": len(scenes),
            },
            "scenes_without_samples": sorted(windower.scenes_without_samples),
            "splits": {s: {**stats[s].summary(), "shards": writers[s].shards} for s in SPLITS},
            "normalization": stats["train"].normalization(),
        }
        if sum(stats[s].count for s in SPLITS) == 0:
            raise InputError(
                source_paths[0] if source_paths else None,
                f"no sample has a full {cfg.hist_len}-frame history and a future at "
                f"{cfg.sample_hz} Hz",
            )
        write_json(tmp / MANIFEST, manifest)
    return manifest
