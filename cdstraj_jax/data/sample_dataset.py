"""Reading a sample directory: :class:`SampleDataset` (metadata, whole splits as arrays,
shuffled batches streamed by :mod:`cdstraj_jax.data.loader`) and ``cdstraj inspect``'s summary.

The directory's layout is :mod:`cdstraj_jax.data.sample_format`;
:func:`~cdstraj_jax.data.dataset.write_samples` writes it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cdstraj_jax.config import DataConfig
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
from cdstraj_jax.data.sample_format import (
    FORMAT,
    MANIFEST,
    SAMPLE_KEYS,
    SCALAR_COLUMNS,
    SPLIT_KEY,
    SPLITS,
    sample_arrays,
)
from cdstraj_jax.errors import InputError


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
