"""What a sample directory holds: its splits, manifest name, format version and the schema
of its shards.

A sample directory holds ``{split}-{k:05d}.parquet`` shards (``shard_size`` samples each) and
``manifest.json`` (counts per split, maneuver class balance, the data config, the source hash,
array shapes and the normalisation statistics of the train split). Each array column is
Parquet fixed-size binary holding one sample's array; :func:`sample_arrays` gives their shapes
and dtypes. :mod:`cdstraj_jax.data.dataset` writes a directory,
:mod:`cdstraj_jax.data.sample_dataset` reads it.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from cdstraj_jax.config import DataConfig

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
