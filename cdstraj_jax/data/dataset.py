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
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cdstraj_jax.config import DataConfig, to_dict
from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES, grid_scene, iter_scene_rows
from cdstraj_jax.data.windows import scene_samples as _scene_samples
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_dir, sha256_files, write_json

SPLITS = ("train", "val", "test")
MANIFEST = "manifest.json"
FORMAT = "cdstraj-samples"
FORMAT_VERSION = 1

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


def _arrow_schema(cfg: DataConfig) -> pa.Schema:
    fields = [pa.field(k, t) for k, t in SCALAR_COLUMNS.items()]
    for name, (shape, dtype) in sample_arrays(cfg).items():
        fields.append(pa.field(name, pa.list_(pa.from_numpy_dtype(dtype), int(np.prod(shape)))))
    meta = {
        "cdstraj.table": "samples",
        "shapes": json.dumps({k: list(s) for k, (s, _) in sample_arrays(cfg).items()}),
    }
    return pa.schema(fields, metadata=meta)


def _to_arrow(samples: dict, cfg: DataConfig) -> pa.Table:
    schema = _arrow_schema(cfg)
    arrays = []
    for field in schema:
        v = samples[field.name]
        if pa.types.is_fixed_size_list(field.type):
            flat = np.ascontiguousarray(v).reshape(-1)
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat), field.type.list_size))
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


class _Stats:
    """Running counts and the train split's normalisation statistics."""

    def __init__(self):
        self.count = 0
        self.lat = np.zeros(len(LAT_CLASSES), np.int64)
        self.lon = np.zeros(len(LON_CLASSES), np.int64)
        self.full_future = 0
        self.scenes: set[str] = set()
        self.agents: set[tuple[str, int]] = set()
        self.moments = {}

    def add(self, s: dict):
        self.count += len(s["agent_id"])
        self.lat += np.bincount(s["lat_maneuver"], minlength=len(LAT_CLASSES))
        self.lon += np.bincount(s["lon_maneuver"], minlength=len(LON_CLASSES))
        self.full_future += int(s["fut_mask"].all(1).sum())
        self.scenes.update(s["scene"].tolist())
        self.agents.update(zip(s["scene"].tolist(), s["agent_id"].tolist(), strict=True))
        for key, mkey in (
            ("hist", "hist_mask"),
            ("fut", "fut_mask"),
            ("nbr_hist", "nbr_hist_mask"),
        ):
            x = s[key][s[mkey]].astype(np.float64)
            m = self.moments.setdefault(key, np.zeros((3, 2)))
            m += np.stack([np.full(2, len(x)), x.sum(0), (x**2).sum(0)])

    def summary(self) -> dict:
        return {
            "samples": self.count,
            "scenes": sorted(self.scenes),
            "agents": len(self.agents),
            "full_future": self.full_future,
            "lat_maneuver": dict(zip(LAT_CLASSES, self.lat.tolist(), strict=True)),
            "lon_maneuver": dict(zip(LON_CLASSES, self.lon.tolist(), strict=True)),
        }

    def normalization(self) -> dict:
        out = {}
        for key, (n, s1, s2) in self.moments.items():
            n = np.maximum(n, 1)
            mean = s1 / n
            std = np.sqrt(np.maximum(s2 / n - mean**2, 0.0))
            out[key] = {"mean": mean.tolist(), "std": std.tolist()}
        return out


class _ShardWriter:
    def __init__(self, directory: Path, split: str, cfg: DataConfig):
        self.dir, self.split, self.cfg = directory, split, cfg
        self.pending: list[dict] = []
        self.pending_n = 0
        self.shards: list[str] = []

    def add(self, s: dict):
        self.pending.append(s)
        self.pending_n += len(s["agent_id"])
        while self.pending_n >= self.cfg.shard_size:
            self._flush(self.cfg.shard_size)

    def _flush(self, n: int):
        merged = {k: np.concatenate([p[k] for p in self.pending]) for k in self.pending[0]}
        head = {k: v[:n] for k, v in merged.items()}
        rest = {k: v[n:] for k, v in merged.items()}
        name = f"{self.split}-{len(self.shards):05d}.parquet"
        pq.write_table(_to_arrow(head, self.cfg), self.dir / name, compression="zstd")
        self.shards.append(name)
        self.pending = [rest] if len(rest["agent_id"]) else []
        self.pending_n = len(rest["agent_id"])

    def close(self):
        if self.pending_n:
            self._flush(self.pending_n)


def write_samples(
    tracks: pa.Table,
    out_dir: str | os.PathLike,
    cfg: DataConfig,
    *,
    source_paths=(),
    overwrite: bool = False,
) -> dict:
    """Windows a track table into a sample directory (atomically) and returns its manifest.

    Args:
        tracks: a validated track table.
        out_dir: the sample directory to create.
        cfg: windowing, grid, maneuver and split settings.
        source_paths: the files ``tracks`` came from, hashed into the manifest.
        overwrite: replace an existing ``out_dir`` once the new one is complete.
    """
    scenes = tracks.column("scene").unique().to_pylist()
    split_of = assign_splits(scenes, cfg)
    stats = {s: _Stats() for s in SPLITS}
    scenes_without_samples = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        writers = {s: _ShardWriter(tmp, s, cfg) for s in SPLITS}
        for rows in iter_scene_rows(tracks):
            scene = str(rows["scene"][0])
            grid = grid_scene(rows, cfg, source=source_paths[0] if source_paths else None)
            split = split_of[scene]
            scfg = cfg
            if split != "train" and cfg.eval_t0_stride is not None:
                scfg = dataclasses.replace(cfg, t0_stride=cfg.eval_t0_stride)
            samples = None if grid is None else _scene_samples(grid, scfg)
            if samples is None:
                scenes_without_samples.append(scene)
                continue
            writers[split].add(samples)
            stats[split].add(samples)
        for w in writers.values():
            w.close()
        manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "data_config": to_dict(cfg),
            "shapes": {k: list(s) for k, (s, _) in sample_arrays(cfg).items()},
            "classes": {"lat_maneuver": list(LAT_CLASSES), "lon_maneuver": list(LON_CLASSES)},
            "source": {
                "files": [os.path.basename(p) for p in source_paths],
                "sha256": sha256_files(source_paths) if source_paths else None,
                "rows": int(tracks.num_rows),
                "scenes": len(scenes),
            },
            "scenes_without_samples": sorted(scenes_without_samples),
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

    def check_compatible(self, cfg: DataConfig) -> None:
        """Raises if the samples were windowed with other lengths/grid than ``cfg`` expects."""
        for key in ("hist_len", "fut_len", "sample_hz", "grid_lon_cells", "grid_lanes"):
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

    def _read_shard(self, name: str) -> dict[str, np.ndarray]:
        path = self.path / name
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowInvalid) as e:
            raise InputError(path, f"unreadable shard ({e})") from None
        out = {}
        n = table.num_rows
        for k in SCALAR_COLUMNS:
            out[k] = table.column(k).to_numpy(zero_copy_only=False)
        for k, shape in self.shapes.items():
            flat = table.column(k).combine_chunks().values.to_numpy(zero_copy_only=False)
            out[k] = flat.astype(self._dtypes[k], copy=False).reshape(n, *shape)
        return out

    def load(self, split: str) -> dict[str, np.ndarray]:
        """The whole split as arrays, in stored order."""
        self._check_split(split)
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

    def num_batches(self, split: str, batch_size: int, *, drop_last: bool = False) -> int:
        n = self.num_samples(split)
        return n // batch_size if drop_last else -(-n // batch_size)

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
        buffer_shards: int = 2,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Yields batches of one split, streaming over its shards.

        The order is a pure function of ``(seed, epoch)``: shards are visited in a permuted
        order, ``buffer_shards`` at a time, and the samples of the buffer are permuted. Every
        sample is yielded exactly once per epoch: the last batch is padded to ``batch_size``
        (``pad``) with ``sample_mask`` False on the padding, or kept short, or dropped only
        when ``drop_last`` is asked for.

        Args:
            start_batch: skip this many batches first (exact resume within an epoch).

        Yields:
            dicts of arrays with a leading ``[batch]`` axis, plus ``sample_mask [batch]``.
        """
        self._check_split(split)
        shards = list(self.manifest["splits"][split]["shards"])
        rng = np.random.default_rng([seed, epoch])
        if shuffle:
            shards = [shards[i] for i in rng.permutation(len(shards))]
        carry = None
        index = 0
        for i in range(0, len(shards), buffer_shards):
            parts = [self._read_shard(s) for s in shards[i : i + buffer_shards]]
            if carry is not None:
                parts.insert(0, carry)
            buf = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            n = len(buf["agent_id"])
            order = rng.permutation(n) if shuffle else np.arange(n)
            full = n // batch_size
            for b in range(full):
                if index >= start_batch:
                    sel = order[b * batch_size : (b + 1) * batch_size]
                    batch = {k: v[sel] for k, v in buf.items()}
                    batch["sample_mask"] = np.ones(batch_size, bool)
                    yield batch
                index += 1
            rest = order[full * batch_size :]
            carry = {k: v[rest] for k, v in buf.items()} if len(rest) else None
        if carry is not None and not drop_last:
            if index >= start_batch:
                m = len(carry["agent_id"])
                batch = carry
                mask = np.ones(m, bool)
                if pad:
                    idx = np.r_[np.arange(m), np.zeros(batch_size - m, np.int64)]
                    batch = {k: v[idx] for k, v in carry.items()}
                    mask = np.arange(batch_size) < m
                batch["sample_mask"] = mask
                yield batch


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
