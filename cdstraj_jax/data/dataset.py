"""Sample directories: Parquet shards of windowed samples plus a manifest; numpy batches.

A sample directory holds ``{split}-{k:05d}.parquet`` shards (``shard_size`` samples each) and
``manifest.json`` (counts per split, maneuver class balance, the data config, the source hash,
array shapes and the normalisation statistics of the train split). Array columns are Parquet
fixed-size lists of the flattened array; :data:`SAMPLE_ARRAYS` gives their shapes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cdstraj_jax.config import DataConfig, to_dict
from cdstraj_jax.data.chunks import PARALLEL_MIN_ROWS, Windower
from cdstraj_jax.data.loader import (
    BUFFER_ROWS,
    MAX_INTERLEAVE,
    Prefetch,
    finish_batch,
    num_local_batches,
    reader_batches,
    reader_blocks,
    reader_rows,
    table_arrays,
)
from cdstraj_jax.data.sample_stats import SplitStats
from cdstraj_jax.data.track_store import open_tracks, scene_names
from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_dir, sha256_files, write_json

SPLITS = ("train", "val", "test")
MANIFEST = "manifest.json"
FORMAT = "cdstraj-samples"
FORMAT_VERSION = 2
"""2: array columns are fixed-size binary (the array's little-endian bytes); 1: fixed-size
lists of the flattened values. Both are read."""

SAMPLE_KEYS = (
    "hist_len",
    "fut_len",
    "sample_hz",
    "base_hz",
    "grid_lon_cells",
    "grid_cell_m",
    "grid_lanes",
    "lane_width_m",
    "lat_window_s",
    "lat_offset_m",
    "lon_hist_s",
    "lon_fut_s",
    "braking_ratio",
)
"""The data settings a trained model depends on: samples must have been windowed with the
model's values of these."""

SCALAR_COLUMNS = {
    "dataset": pa.string(),
    "scene": pa.string(),
    "agent_id": pa.int64(),
    "t0": pa.float64(),
    "origin_x": pa.float64(),
    "origin_y": pa.float64(),
    "rotation": pa.float64(),
    "lat_maneuver": pa.int8(),
    "lon_maneuver": pa.int8(),
}


def sample_arrays(cfg: DataConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-sample array shapes and dtypes (``N`` = neighbours, ``H``/``F`` = hist/fut length).

    ``hist [H, 2]``, ``hist_mask [H]``, ``fut [F, 2]``, ``fut_mask [F]``, ``nbr_id [N]``,
    ``nbr_hist [N, H, 2]``, ``nbr_hist_mask [N, H]``, ``nbr_fut [N, F, 2]``,
    ``nbr_fut_mask [N, F]``; positions in metres in the target's agent frame.
    """
    h, f, n = cfg.hist_len, cfg.fut_len, cfg.num_neighbours
    f32, b, i64 = np.dtype(np.float32), np.dtype(bool), np.dtype(np.int64)
    return {
        "hist": ((h, 2), f32),
        "hist_mask": ((h,), b),
        "fut": ((f, 2), f32),
        "fut_mask": ((f,), b),
        "nbr_id": ((n,), i64),
        "nbr_hist": ((n, h, 2), f32),
        "nbr_hist_mask": ((n, h), b),
        "nbr_fut": ((n, f, 2), f32),
        "nbr_fut_mask": ((n, f), b),
    }


SPLIT_KEY = b"cdstraj.split"
"""Schema metadata of a shard: the split it was written for (checked when it is read)."""

ROW_GROUP = 512
"""Samples per Parquet row group of a shard: the unit the loader reads (about 8 MB)."""


def sample_schema(cfg: DataConfig) -> pa.Schema:
    """The Arrow schema of a sample shard.

    Each array column is Parquet fixed-length binary holding one sample's array as
    little-endian row-major bytes (bool as one byte 0/1): 4× faster to write and 7× to read
    than lists of values, which Parquet encodes with a level per element, at the same size.
    """
    fields = [pa.field(k, t) for k, t in SCALAR_COLUMNS.items()]
    for name, (shape, dtype) in sample_arrays(cfg).items():
        fields.append(pa.field(name, pa.binary(int(np.prod(shape)) * dtype.itemsize)))
    meta = {
        "cdstraj.table": "samples",
        "shapes": json.dumps({k: list(s) for k, (s, _) in sample_arrays(cfg).items()}),
        "dtypes": json.dumps(
            {k: d.newbyteorder("<").str for k, (_, d) in sample_arrays(cfg).items()}
        ),
    }
    return pa.schema(fields, metadata=meta)


def to_arrow(samples: dict, schema: pa.Schema) -> pa.Table:
    """Samples (column arrays, leading ``[n]`` axis) as a table of :func:`sample_schema`."""
    arrays = []
    for field in schema:
        v = samples[field.name]
        if pa.types.is_fixed_size_binary(field.type):
            n = len(v)
            raw = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<")).view(np.uint8)
            buf = pa.py_buffer(raw.reshape(n * field.type.byte_width))
            arrays.append(pa.FixedSizeBinaryArray.from_buffers(field.type, n, [None, buf]))
        else:
            arrays.append(pa.array(v, type=field.type))
    return pa.Table.from_arrays(arrays, schema=schema)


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


class SampleDataset:
    """A sample directory: metadata, whole splits as arrays, and shuffled batches.

    Args:
        path: the directory written by :func:`write_samples`.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        mpath = self.path / MANIFEST
        if not mpath.exists():
            raise InputError(path, f"not a sample directory (no {MANIFEST}; run `cdstraj windows`)")
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise InputError(mpath, f"manifest is not valid JSON ({e})") from None
        if self.manifest.get("format") != FORMAT:
            raise InputError(mpath, f"field 'format': value {self.manifest.get('format')!r}")
        dc = self.manifest["data_config"]
        self.data_config = DataConfig(
            **{k: (tuple(v) if isinstance(v, list) else v) for k, v in dc.items()}
        )
        self.shapes = {k: tuple(v) for k, v in self.manifest["shapes"].items()}
        self._dtypes = {k: d for k, (_, d) in sample_arrays(self.data_config).items()}
        self._groups: dict[str, list[int]] = {}

    def check_compatible(self, cfg: DataConfig) -> None:
        """Raises if the samples were windowed with settings that change what a sample holds
        (:data:`SAMPLE_KEYS`: lengths, rates, the neighbour grid, the maneuver rules) other
        than ``cfg``'s; which ``t0`` were taken (the strides, the split) may differ."""
        for key in SAMPLE_KEYS:
            have, want = getattr(self.data_config, key), getattr(cfg, key)
            if have != want:
                raise InputError(
                    self.path / MANIFEST,
                    f"field 'data_config.{key}': samples have {have}, the config expects {want}",
                )

    def num_samples(self, split: str) -> int:
        self._check_split(split)
        return int(self.manifest["splits"][split]["samples"])

    def _check_split(self, split):
        if split not in self.manifest["splits"]:
            raise InputError(self.path, f"unknown split '{split}' (have {SPLITS})")

    def _read_error(self, path, e) -> InputError:
        return InputError(path, f"unreadable shard ({e})")

    def _convert(self, table: pa.Table) -> dict[str, np.ndarray]:
        return table_arrays(table, self.shapes, self._dtypes, SCALAR_COLUMNS)

    def _read_shard(self, name: str) -> dict[str, np.ndarray]:
        path = self.path / name
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowInvalid) as e:
            raise self._read_error(path, e) from None
        return self._convert(table)

    def load(self, split: str) -> dict[str, np.ndarray]:
        """The whole split as arrays, in stored order."""
        self.blocks(split)  # the shards are the split's, and hold its count
        parts = [self._read_shard(s) for s in self.manifest["splits"][split]["shards"]]
        if not parts:
            return self._empty()
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def _empty(self):
        out = {
            k: np.zeros(0, dtype=object if pa.types.is_string(t) else t.to_pandas_dtype())
            for k, t in SCALAR_COLUMNS.items()
        }
        for k, shape in self.shapes.items():
            out[k] = np.zeros((0, *shape), self._dtypes[k])
        return out

    def blocks(self, split: str) -> list[tuple[str, int, int]]:
        """Every ``(shard, row group, samples)`` of a split in stored order, from the footers,
        which are checked against the manifest: each shard must have been written for this
        split, and their samples must add up to the manifest's count."""
        self._check_split(split)
        out = []
        names = self.manifest["splits"][split]["shards"]
        for name in names:
            if name not in self._groups:
                path = self.path / name
                try:
                    meta = pq.ParquetFile(path).metadata
                except (OSError, pa.ArrowInvalid) as e:
                    raise self._read_error(path, e) from None
                written_for = (meta.metadata or {}).get(SPLIT_KEY)
                if written_for is not None and written_for.decode() != split:
                    raise InputError(
                        self.path / MANIFEST,
                        f"field 'splits.{split}.shards': {name} holds samples of split "
                        f"'{written_for.decode()}'",
                    )
                self._groups[name] = [
                    meta.row_group(i).num_rows for i in range(meta.num_row_groups)
                ]
            out.extend((name, i, n) for i, n in enumerate(self._groups[name]))
        total = sum(b[2] for b in out)
        if total != self.num_samples(split):
            raise InputError(
                self.path / MANIFEST,
                f"field 'splits.{split}.samples': value {self.num_samples(split)}, but its "
                f"{len(names)} shard(s) hold {total}",
            )
        return out

    def num_batches(
        self, split: str, batch_size: int, *, drop_last: bool = False, num_readers: int = 1
    ) -> int:
        """Batches per epoch of :meth:`batches`, the same for every epoch and reader.

        With several readers it is the count of the reader owning the most samples (the
        fewest, with ``drop_last``); the others pad.
        """
        local = _local_batch(batch_size, num_readers)
        rows = reader_rows(self.blocks(split), num_readers)  # blocks: checked against the manifest
        return num_local_batches(rows, local, drop_last)

    def batches(
        self,
        split: str,
        batch_size: int,
        *,
        seed: int = 0,
        epoch: int = 0,
        shuffle: bool = True,
        drop_last: bool = False,
        pad: bool = True,
        start_batch: int = 0,
        num_readers: int = 1,
        reader_index: int | None = None,
        prefetch: int = 2,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Yields batches of one split, streaming over its shards (:mod:`cdstraj_jax.data.loader`).

        The order is a pure function of ``(seed, epoch, num_readers)``. Every sample is
        yielded exactly once per epoch: the last batch is padded to ``batch_size`` (``pad``)
        with ``sample_mask`` False on the padding, or kept short, or dropped only when
        ``drop_last`` is asked for.

        Args:
            start_batch: skip this many batches first (exact resume within an epoch).
            num_readers: readers the shards are dealt to (one per process of a multi-host
                run); each reader's local batch is ``batch_size // num_readers``.
            reader_index: yield only this reader's local batches; ``None``: the global
                batches, every reader's local batch concatenated, reader 0 first.
            prefetch: batches prepared ahead in a background thread (0: none).

        Yields:
            dicts of arrays with a leading ``[batch]`` axis, plus ``sample_mask [batch]``.
        """
        self._check_split(split)
        local = _local_batch(batch_size, num_readers)
        if reader_index is not None and not 0 <= reader_index < num_readers:
            raise InputError(None, f"reader_index {reader_index} is not in [0, {num_readers})")
        blocks = self.blocks(split)
        total = self.num_batches(split, batch_size, drop_last=drop_last, num_readers=num_readers)
        work = reader_blocks(
            blocks, seed=seed, epoch=epoch, shuffle=shuffle, num_readers=num_readers
        )
        readers = range(num_readers) if reader_index is None else [reader_index]
        width = 1
        if shuffle and blocks:
            per_block = max(min(b[2] for b in blocks[: max(len(blocks) - 1, 1)]), 1)
            width = int(np.clip(BUFFER_ROWS // per_block, 2, MAX_INTERLEAVE))

        def one_reader(r):
            """Reader ``r``'s batches, padded; padding repeats the reader's first sample (or
            the split's, for a reader that owns none), so a reader pads alike wherever it
            runs."""
            rng = np.random.default_rng([seed, epoch, r]) if shuffle else None
            it = reader_batches(
                [(self.path / s, groups) for s, groups in work[r]],
                local,
                convert=self._convert,
                read_error=self._read_error,
                rng=rng,
                interleave=width,
            )
            template = None
            for _ in range(total):
                batch = next(it, None)
                if template is None:
                    if batch is not None and len(batch["agent_id"]):
                        template = {k: v[:1] for k, v in batch.items()}
                    else:
                        first = pq.ParquetFile(self.path / blocks[0][0]).read_row_group(0)
                        template = {k: v[:1] for k, v in self._convert(first).items()}
                yield finish_batch(batch, local, pad or num_readers > 1, template)

        def generate():
            streams = [one_reader(r) for r in readers]
            for index in range(total):
                parts = [next(s) for s in streams]
                if index >= start_batch:
                    yield {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

        return Prefetch(generate(), prefetch) if prefetch > 0 else generate()


def _local_batch(batch_size: int, num_readers: int) -> int:
    if batch_size < 1:
        raise InputError(None, f"batch size {batch_size} is not >= 1")
    if num_readers < 1 or batch_size % num_readers:
        raise InputError(
            None, f"batch size {batch_size} does not divide among {num_readers} readers"
        )
    return batch_size // num_readers


def summarize_samples(path: str | os.PathLike) -> dict:
    """What ``cdstraj inspect`` prints for a sample directory."""
    ds = SampleDataset(path)
    m = ds.manifest
    return {
        "path": str(path),
        "window": {
            "hist_len": ds.data_config.hist_len,
            "fut_len": ds.data_config.fut_len,
            "sample_hz": ds.data_config.sample_hz,
            "neighbours": ds.data_config.num_neighbours,
        },
        "source": m["source"],
        "splits": {
            s: {k: v for k, v in d.items() if k not in ("scenes", "shards")}
            | {"scenes": len(d["scenes"]), "shards": len(d["shards"])}
            for s, d in m["splits"].items()
        },
    }
