"""Track tables of any size: read in bounded pieces, written scene by scene, summarised.

A track table file (:mod:`cdstraj_jax.data.schema`) can hold far more rows than memory: NGSIM
US-101 is millions of rows, highD tens of millions. Everything here touches it through
:func:`scan_tracks`, which yields validated pieces of at most about ``batch_rows`` rows (more
only when one agent alone is longer), each one scene's whole agents, so the peak memory of a
reader of the table does not grow with the table.

:class:`TrackWriter` is the other direction: tables of whole scenes, added in any order, become
one sorted, validated file, written atomically; memory holds one added table at a time.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cdstraj_jax.data.schema import TRACK_SCHEMA, validate_tracks
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_path

BATCH_ROWS = 1 << 18
"""Rows per piece of :func:`scan_tracks` (about 40 MB of columns)."""

ROW_GROUP_ROWS = 1 << 17
"""Rows per Parquet row group of a written track table."""

WINDOW_COLUMNS = ("agent_id", "frame", "t", "x", "y", "heading")


def open_tracks(path: str | os.PathLike) -> pq.ParquetFile:
    """Opens a track table file for streaming, checking that it is one.

    Raises:
        InputError: the file is missing, not Parquet, or not a cdstraj track table.
    """
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    if os.path.isdir(path):
        raise InputError(path, "is a directory, not a track table file")
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(path, f"not a readable Parquet file ({e})") from None
    meta = pf.schema_arrow.metadata or {}
    if meta.get(b"cdstraj.table") != b"tracks":
        raise InputError(path, "not a cdstraj track table (convert it with `cdstraj convert`)")
    return pf


def _batches(source, batch_rows: int) -> Iterator[pa.Table]:
    if isinstance(source, pa.Table):
        for rb in source.to_batches(max_chunksize=batch_rows):
            yield pa.Table.from_batches([rb])
        return
    pf = open_tracks(source)
    try:
        for rb in pf.iter_batches(batch_size=batch_rows):
            yield pa.Table.from_batches([rb])
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(source, f"unreadable Parquet data ({e})") from None


def scan_tracks(source, *, batch_rows: int = BATCH_ROWS) -> Iterator[pa.Table]:
    """Yields a track table in validated pieces, each one scene's whole agents.

    Every piece passes :func:`cdstraj_jax.data.schema.validate_tracks` (its row numbers in
    errors are the file's), and consecutive pieces are checked to continue the
    ``(scene, agent_id)`` order, so a whole scan validates what reading the whole table
    would, with the unit check made per piece rather than over the whole table.

    Args:
        source: a track table file, or an in-memory table.
        batch_rows: rows read at a time.

    Raises:
        InputError: the first problem, naming the source, the row and the value.
    """
    name = None if isinstance(source, pa.Table) else source
    carry: pa.Table | None = None
    offset = 0  # file row of the first row of the next piece
    last: tuple[str, int] | None = None
    empty = True

    def pieces(table: pa.Table, final: bool):
        nonlocal offset, last
        n = table.num_rows
        if n == 0:
            return table
        scene_col = table.column("scene").combine_chunks()
        codes = pc.dictionary_encode(scene_col).indices.to_numpy(zero_copy_only=False)
        agent = table.column("agent_id").to_numpy()
        key_change = np.r_[True, (codes[1:] != codes[:-1]) | (agent[1:] != agent[:-1])]
        starts = np.flatnonzero(key_change)
        cut = n if final else int(starts[-1])  # the last agent may continue in the next batch
        if cut == 0:
            return table
        scene_starts = np.flatnonzero(np.r_[True, codes[1:cut] != codes[: cut - 1]])
        for lo, hi in zip(scene_starts, np.r_[scene_starts[1:], cut], strict=True):
            piece = table.slice(int(lo), int(hi - lo))
            scene = piece.column("scene")[0].as_py()
            first_agent = int(piece.column("agent_id")[0].as_py())
            if last is not None and (scene, first_agent) <= last:
                raise InputError(
                    name, f"row {offset}: rows are not sorted by (scene, agent_id, frame)"
                )
            validate_tracks(piece, source=name, row_offset=offset)
            last = (scene, int(piece.column("agent_id")[-1].as_py()))
            offset += piece.num_rows
            yield piece
        return table.slice(cut)

    for batch in _batches(source, batch_rows):
        empty = empty and batch.num_rows == 0
        table = batch if carry is None else pa.concat_tables([carry, batch])
        carry = yield from pieces(table, final=False)
    if carry is not None and carry.num_rows:
        yield from pieces(carry, final=True)
    elif empty:
        raise InputError(name, "track table is empty")


def piece_arrays(piece: pa.Table, columns=WINDOW_COLUMNS) -> dict[str, np.ndarray]:
    """The numeric columns of a piece as numpy arrays; ``lane`` with -1 for unknown."""
    rows = {k: piece.column(k).to_numpy() for k in columns}
    rows["lane"] = piece.column("lane").fill_null(-1).to_numpy().astype(np.int32)
    return rows


def scene_names(source) -> list[str]:
    """The sorted scene names of a track table, reading only its ``scene`` column."""
    if isinstance(source, pa.Table):
        return sorted(pc.unique(source.column("scene")).to_pylist())
    pf = open_tracks(source)
    names: set[str] = set()
    try:
        for rb in pf.iter_batches(batch_size=BATCH_ROWS, columns=["scene"]):
            names.update(pc.unique(rb.column(0)).to_pylist())
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(source, f"unreadable Parquet data ({e})") from None
    return sorted(names)


class TrackWriter:
    """Writes tables of whole agents, added in any order, as one sorted track table file.

    Each added table is validated and spilled to a temporary Parquet file beside ``path``;
    :meth:`close` copies them into ``path`` in ``(scene, agent_id)`` order (row group by row
    group when the added tables cover disjoint ranges, scene by scene otherwise) and renames
    it into place. A scene may arrive in several tables only from one source (a reader's
    pieces of one file). Nothing is left at ``path`` unless the whole table was written.

    Args:
        path: the track table file to write.
        metadata: extra schema metadata (bytes keys and values) for the written file.
    """

    def __init__(self, path: str | os.PathLike, *, metadata: dict | None = None):
        self.path = Path(path)
        self.metadata = dict(TRACK_SCHEMA.metadata) | dict(metadata or {})
        if self.path.is_dir():
            raise InputError(self.path, "is a directory; --out names the track table file")
        # Made before any reading, so an unusable --out fails at once.
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._dir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        except OSError as e:
            raise InputError(self.path, f"cannot write here ({e.strerror or e})") from None
        self._parts: list[tuple[tuple, tuple, Path]] = []  # (first key, last key, file)
        self._scene_source: dict[str, str] = {}
        self.rows = 0

    def add(self, table: pa.Table, *, source=None) -> None:
        """Adds a validated table of whole agents.

        Args:
            source: the input the table was read from; a scene that an earlier table of
                another source held is refused, naming both.
        """
        if table.num_rows == 0:
            return
        validate_tracks(table, source=source or self.path)
        name = os.fspath(source) if source is not None else f"input {len(self._parts)}"
        for s in pc.unique(table.column("scene")).to_pylist():
            if self._scene_source.setdefault(s, name) != name:
                raise InputError(
                    source or self.path,
                    f"scene '{s}' also comes from {self._scene_source[s]} (rename one of the "
                    "files)",
                )
        part = self._dir / f"part-{len(self._parts):06d}.parquet"
        pq.write_table(table, part, row_group_size=ROW_GROUP_ROWS)

        def key(i):
            return (table.column("scene")[i].as_py(), table.column("agent_id")[i].as_py())

        self._parts.append((key(0), key(-1), part))
        self.rows += table.num_rows

    def close(self) -> None:
        """Writes the file (atomically) and removes the temporary parts."""
        try:
            if not self._parts:
                raise InputError(self.path, "track table is empty")
            parts = sorted(self._parts)
            disjoint = all(a[1] < b[0] for a, b in zip(parts[:-1], parts[1:], strict=False))
            schema = TRACK_SCHEMA.with_metadata(self.metadata)
            with atomic_path(self.path) as tmp:
                with pq.ParquetWriter(tmp, schema) as writer:
                    if disjoint:
                        for _, _, part in parts:
                            pf = pq.ParquetFile(part)
                            for i in range(pf.num_row_groups):
                                writer.write_table(pf.read_row_group(i).cast(schema))
                    else:
                        for scene in sorted(self._scene_source):
                            writer.write_table(self._scene(scene, schema), ROW_GROUP_ROWS)
        finally:
            self.abort()

    def _scene(self, scene: str, schema: pa.Schema) -> pa.Table:
        """One scene gathered from every part that holds it, sorted and validated."""
        tables = [
            pq.read_table(part, filters=[("scene", "=", scene)])
            for first, last, part in self._parts
            if first[0] <= scene <= last[0]
        ]
        table = pa.concat_tables(tables).combine_chunks()
        table = table.sort_by([("agent_id", "ascending"), ("frame", "ascending")])
        validate_tracks(table, source=self.path)
        return table.cast(schema)

    def abort(self) -> None:
        """Removes the temporary parts without writing anything."""
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def summarize_track_file(source) -> dict:
    """:func:`cdstraj_jax.data.schema.summarize_tracks` of a file of any size, piece by piece."""
    from cdstraj_jax.data.schema import merge_track_summaries, partial_track_summary

    parts = [partial_track_summary(piece) for piece in scan_tracks(source)]
    return merge_track_summaries(parts)
