"""Batches from sample shards: interleaved, shuffled, dealt to readers, prefetched.

The order of an epoch is a pure function of ``(seed, epoch, num_readers)``:

1. The split's row groups (blocks of :data:`BLOCK_ROWS` samples in a written shard) are
   dealt round-robin to ``num_readers`` readers (one per process of a multi-host run), the
   same in every epoch: readers read disjoint windows, and their counts differ by at most a
   block. The shards are permuted with ``default_rng([seed, epoch])``.
2. Each reader streams its blocks of ``interleave`` shards at a time, a block from each in
   turn. One round (a block from each open shard, plus what the last round
   left) is permuted with ``default_rng([seed, epoch, reader])`` and cut into local batches of
   ``batch_size // num_readers``; what does not fill a batch waits for the next round.
   Shards hold consecutive windows of one scene, so a batch mixes windows of
   ``interleave`` shards (scenes and times) instead of one or two.
3. Every reader yields the same number of batches (the largest count; padding rows have
   ``sample_mask`` False), so processes stay in step. The global batch of a step is the
   readers' local batches, reader 0 first.

Each sample is yielded exactly once per epoch (or dropped with ``drop_last``). Unshuffled,
one reader yields the stored order. A background thread prepares the batches ahead
(:class:`Prefetch`), so reading and decoding overlap the train step.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

BLOCK_ROWS = 512
"""Rows read from a shard at a time (a written shard's row group)."""

BUFFER_ROWS = 8192
"""Rows a shuffle round holds at most (about 115 MB with the default grid)."""

MAX_INTERLEAVE = 16
"""Shards a reader has open at a time."""


def reader_blocks(
    blocks: list[tuple[str, int, int]],
    *,
    seed: int,
    epoch: int,
    shuffle: bool,
    num_readers: int,
) -> list[list[tuple[str, list[int]]]]:
    """Each reader's ``(shard, row groups)`` in the order it reads them.

    Args:
        blocks: every ``(shard, row group, rows)`` of the split in stored order; reader ``r``
            owns the blocks whose position ``j`` has ``j % num_readers == r`` (the same in
            every epoch, so each reader's sample count is fixed).
    """
    shards = list(dict.fromkeys(b[0] for b in blocks))
    if shuffle:
        rng = np.random.default_rng([seed, epoch])
        shards = [shards[i] for i in rng.permutation(len(shards))]
    out = []
    for r in range(num_readers):
        owned: dict[str, list[int]] = {}
        for j, (shard, group, _) in enumerate(blocks):
            if j % num_readers == r:
                owned.setdefault(shard, []).append(group)
        out.append([(s, owned[s]) for s in shards if s in owned])
    return out


def reader_rows(blocks: list[tuple[str, int, int]], num_readers: int) -> list[int]:
    """Samples each reader owns (see :func:`reader_blocks`)."""
    return [sum(b[2] for b in blocks[r::num_readers]) for r in range(num_readers)]


def num_local_batches(rows: list[int], local_batch: int, drop_last: bool) -> int:
    """Batches every reader yields, given each reader's sample count."""
    if drop_last:
        return min(n // local_batch for n in rows)
    return max(-(-n // local_batch) for n in rows)


def table_arrays(table: pa.Table, shapes: dict, dtypes: dict, scalars) -> dict[str, np.ndarray]:
    """A shard table (or part of one) as numpy arrays with their sample shapes.

    Reads both encodings of the array columns: fixed-size binary (format 2) without a copy
    where the column is one chunk, and fixed-size lists (format 1).
    """
    out = {}
    n = table.num_rows
    for k in scalars:
        out[k] = table.column(k).to_numpy(zero_copy_only=False)
    for k, shape in shapes.items():
        col = table.column(k).combine_chunks()
        dtype = np.dtype(dtypes[k])
        if pa.types.is_fixed_size_binary(col.type):
            width = col.type.byte_width
            data = col.buffers()[1]
            flat = np.frombuffer(data, np.uint8, count=n * width, offset=col.offset * width)
            out[k] = flat.view(dtype.newbyteorder("<")).astype(dtype, copy=False).reshape(n, *shape)
        else:
            flat = col.values.to_numpy(zero_copy_only=False)
            out[k] = flat.astype(dtype, copy=False).reshape(n, *shape)
    return out


def _blocks(path, groups, convert, read_error) -> Iterator[dict[str, np.ndarray]]:
    try:
        pf = pq.ParquetFile(path)
        for g in groups:
            yield convert(pf.read_row_group(g))
    except (OSError, pa.ArrowInvalid) as e:
        raise read_error(path, e) from None


def reader_batches(
    work: list[tuple[object, list[int]]],
    local_batch: int,
    *,
    convert,
    read_error,
    rng: np.random.Generator | None,
    interleave: int,
) -> Iterator[dict[str, np.ndarray]]:
    """One reader's batches (the last may be short); ``rng`` None: stored order.

    Args:
        work: ``(shard path, row groups)`` in reading order (:func:`reader_blocks`).
    """
    todo = list(work)
    active: list[Iterator] = []
    carry: dict | None = None
    while todo or active:
        while len(active) < interleave and todo:
            path, groups = todo.pop(0)
            active.append(_blocks(path, groups, convert, read_error))
        parts = [] if carry is None else [carry]
        for it in list(active):
            block = next(it, None)
            if block is None:
                active.remove(it)
            else:
                parts.append(block)
        if not parts:
            continue
        buf = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        n = len(buf["agent_id"])
        order = rng.permutation(n) if rng is not None else np.arange(n)
        full = n // local_batch
        for b in range(full):
            sel = order[b * local_batch : (b + 1) * local_batch]
            yield {k: v[sel] for k, v in buf.items()}
        rest = order[full * local_batch :]
        carry = {k: v[rest] for k, v in buf.items()} if len(rest) else None
    if carry is not None:
        yield carry


def finish_batch(batch: dict | None, size: int, pad: bool, template: dict) -> dict:
    """Pads a (possibly short or missing) batch to ``size`` rows, adding ``sample_mask``."""
    if batch is None:  # a reader that has run out: a batch of padding only
        batch = {k: v[:0] for k, v in template.items()}
    m = len(batch["agent_id"])
    if m == size or not pad:
        return {**batch, "sample_mask": np.ones(m, bool)}
    src = batch if m else template  # padding repeats the first row, masked out
    fill = np.zeros(size - m, np.int64)
    out = {k: np.concatenate([batch[k], src[k][:1][fill]]) for k in batch}
    return {**out, "sample_mask": np.arange(size) < m}


class Prefetch:
    """Runs an iterator in a background thread, ``size`` items ahead.

    Exceptions are raised in the consumer where the item would have been; closing (or
    dropping) the consumer stops the thread.
    """

    _END = object()

    def __init__(self, iterator: Iterator, size: int = 2):
        self._queue: queue.Queue = queue.Queue(maxsize=max(size, 1))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(iterator,), daemon=True)
        self._thread.start()

    def _run(self, iterator):
        try:
            for item in iterator:
                if not self._put((True, item)):
                    return
            self._put((True, self._END))
        except BaseException as e:  # handed to the consumer
            self._put((False, e))

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self):
        return self

    def __next__(self):
        ok, item = self._queue.get()
        if not ok:
            self.close()
            raise item
        if item is self._END:
            self.close()
            raise StopIteration
        return item

    def close(self, timeout: float = 60.0):
        """Stops the thread and waits for it: a thread still inside native code (a Parquet
        read, a device copy) when the interpreter exits aborts the process."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __del__(self):
        self._stop.set()
