"""NGSIM trajectory text files of any length, read in blocks of whole vehicles.

The original ``trajectories-*.txt`` files list each vehicle's rows together (sorted by
``Vehicle_ID``, then ``Frame_ID``). :func:`read_pieces` reads such a file in blocks of about
:data:`BLOCK_BYTES`, each cut where the vehicle changes, and converts each block exactly as
:func:`cdstraj_jax.data.formats.ngsim.read` converts a whole file (velocities and headings are
per vehicle, duplicates are within a vehicle), so memory holds one block, whatever the file's
length. The unit check is then per block. The CSV export, a file of at most one block, and a
file with a malformed line are read whole by ``ngsim.read`` (the same tables, the same one-line
errors). A large file whose vehicles' rows are not grouped is refused in one line.
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Iterator

import numpy as np
import pyarrow as pa

from cdstraj_jax.data.formats import ngsim
from cdstraj_jax.data.formats.text import (
    RowLocator,
    check_final_line,
    first_line,
    is_number,
)

BLOCK_BYTES = 64 << 20
"""Bytes of text converted at a time (about 700k rows)."""


def _blocks(path: str, skip_lines: int, block_bytes: int) -> Iterator[tuple[int, bytes]]:
    """``(first data row, text)`` blocks of whole vehicles (the first field of a line)."""
    row = 0
    with open(path, "rb") as f:
        for _ in range(skip_lines):
            f.readline()
        carry = b""
        while True:
            chunk = f.read(block_bytes)
            if not chunk:
                break
            data = carry + chunk
            end = data.rfind(b"\n")
            if end < 0:
                carry = data
                continue
            cut = _vehicle_start(data, end)
            if cut <= 0:  # one vehicle longer than the block: read on
                carry = data
                continue
            block, carry = data[:cut], data[cut:]
            yield row, block
            row += block.count(b"\n")
        if carry.strip():
            yield row, carry


def _vehicle_start(data: bytes, end: int) -> int:
    """The offset of the first line of the last complete line's vehicle (0: all one vehicle)."""
    start = data.rfind(b"\n", 0, end) + 1
    vid = data[start:end].split(None, 1)[:1]
    pos = start
    while pos > 0:
        prev = data.rfind(b"\n", 0, pos - 1) + 1
        if data[prev : pos - 1].split(None, 1)[:1] != vid:
            return pos
        pos = prev
    return 0


def _raw_block(path, text: bytes, row0: int, names, locator) -> ngsim._Raw:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        arr = np.loadtxt(io.BytesIO(text), comments=None, ndmin=2, dtype=np.float64)
    if arr.shape[1] != len(names):
        raise ValueError("field count")
    index = {n: j for j, n in enumerate(names)}
    canon = {ngsim._canonical(n): n for n in names}

    def get(c):
        return arr[:, index[canon[c]]]

    all_columns = [(name, arr[:, j]) for j, name in enumerate(names)]
    return ngsim._Raw(path, names, get, all_columns, lambda r: locator(r + row0), arr.shape[0])


def read_pieces(
    path,
    *,
    units: str = "ft",
    velocity_window: int = 5,
    min_heading_speed: float = 0.2,
    block_bytes: int | None = None,
) -> Iterator[pa.Table]:
    """Yields one NGSIM file's track table in pieces of whole vehicles (sorted each).

    Every piece carries the duplicates it dropped in its schema metadata
    (``ngsim.METADATA_KEY``). Arguments as :func:`cdstraj_jax.data.formats.ngsim.read`;
    ``block_bytes`` defaults to :data:`BLOCK_BYTES`.
    """
    path = os.fspath(path)
    block_bytes = BLOCK_BYTES if block_bytes is None else block_bytes
    options = ngsim.options(units, velocity_window, min_heading_speed)
    if not os.path.exists(path):
        raise ngsim.InputError(path, "no such file")
    line, skipped = first_line(path)
    tokens = line.split()
    header = not is_number(tokens[0])
    names = tokens if header else list(ngsim.COLUMNS)
    whole = (
        "," in line
        or os.path.getsize(path) <= block_bytes
        or (header and "Location" in {ngsim._canonical(n) for n in names})
    )
    if whole:
        yield ngsim.read([path], **options)
    else:
        check_final_line(path, delimiter=None)
        yield from _stream(path, names, skipped + int(header), options, block_bytes)


def _stream(path, names, skip, options, block_bytes):
    locator = RowLocator(path, "ws", header_lines=skip)
    seen: set[int] = set()
    for row0, text in _blocks(path, skip, block_bytes):
        try:
            raw = _raw_block(path, text, row0, names, locator)
        except ValueError:
            ngsim.read([path], **options)  # words the error for the whole file, and raises
            raise
        vid = raw.get("Vehicle_ID").astype(np.int64)
        again = np.isin(vid, np.fromiter(seen, np.int64, len(seen)))
        if again.any():
            row = int(np.flatnonzero(again)[0])
            raise ngsim.InputError(
                path,
                f"column 'Vehicle_ID' {raw.locate(row)}: vehicle {vid[row]} also has rows in an "
                "earlier block; a file this large is read in blocks of whole vehicles, so its "
                "rows must be grouped by Vehicle_ID (as the original NGSIM files are): sort it "
                "by Vehicle_ID, Frame_ID",
            )
        seen.update(np.unique(vid).tolist())
        table, dropped = ngsim._convert(raw, path, **options)
        meta = dict(table.schema.metadata or {})
        meta[ngsim.METADATA_KEY] = str(dropped).encode()
        yield table.replace_schema_metadata(meta)
