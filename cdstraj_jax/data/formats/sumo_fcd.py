"""SUMO FCD files as raw columns: the file kinds, CSV and Parquet (XML: :mod:`.sumo_xml`).

A reader turns a file into a :class:`_Raw`, the vehicle rows as pyarrow arrays before any
conversion, either whole (``read_*``: what :func:`cdstraj_jax.data.formats.sumo.read` converts,
with the row locations its errors name) or in chunks of rows in file order (``*_chunks``:
what :mod:`.sumo_stream` spills, without row locations).
"""

from __future__ import annotations

import dataclasses
import gzip
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from cdstraj_jax.errors import InputError

_REQUIRED = ("time", "id", "x", "y", "angle", "speed")
_WANTED = (*_REQUIRED, "type", "lane", "length", "width")
CHUNK_ROWS = 1 << 18
"""Rows of a Parquet chunk (:func:`parquet_chunks`)."""
CSV_BLOCK = 16 << 20
"""Bytes of CSV pyarrow parses at a time (a chunk of :func:`csv_chunks`)."""


@dataclasses.dataclass
class _Raw:
    """Vehicle rows of one file as pyarrow arrays, before any conversion.

    ``cols`` maps normalised names (``time``, ``id``, ``x``, ...) to arrays over vehicle rows;
    ``style`` is ``"xml"`` (attribute names) or ``"csv"`` (SUMO's ``vehicle_x`` column names)
    for naming columns in errors; ``step_times`` holds the time of every time step (empty ones
    too); ``where(row)`` describes a vehicle row for errors (``"row 5 (line 7)"``) and
    ``where_step(i)`` a time step. XML has no per-row time column: ``vehicle_step`` gives
    each vehicle row's index into ``step_times`` instead.
    """

    cols: dict
    style: str
    step_times: pa.Array
    where: Callable[[int], str]
    where_step: Callable[[int], str]
    vehicle_step: np.ndarray | None = None
    header: dict = dataclasses.field(default_factory=dict)

    def label(self, name: str) -> str:
        """The file's own name of normalised column ``name``."""
        if self.style == "xml":
            return name
        return "timestep_time" if name == "time" else f"vehicle_{name}"


def _nowhere(i: int) -> str:
    return f"row {i + 1} of a chunk"


def open_fcd(path: Path):
    """Opens a file for reading bytes, decompressing it when it is gzip (by its magic)."""
    with open(path, "rb") as f:
        magic = f.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    suffix = Path(name).suffix
    if suffix in (".csv", ".txt"):
        return "csv"
    if suffix in (".parquet", ".pq"):
        return "parquet"
    return "xml"


def _normalise(name: str) -> str:
    if name == "timestep_time":
        return "time"
    return name[len("vehicle_") :] if name.startswith("vehicle_") else name


# ---- CSV


def _csv_options(path: Path):
    """``(delimiter, wanted columns, read, parse, convert options)`` from the header."""
    with open_fcd(path) as f:
        first = f.readline().decode("utf-8", "replace").rstrip("\r\n")
    if not first.strip():
        raise InputError(path, "empty file (no CSV header)")
    delimiter = max(";,\t", key=first.count)
    names = first.split(delimiter)
    if "vehicle_id" not in names and "timestep_time" not in names:
        raise InputError(
            path,
            f"not a SUMO FCD CSV: header {first[:80]!r} has no 'timestep_time'/'vehicle_id' "
            "(expected SUMO's or xml2csv's column names)",
        )
    wanted = [n for n in names if _normalise(n) in _WANTED]
    read_options = pacsv.ReadOptions(block_size=CSV_BLOCK)
    parse = pacsv.ParseOptions(delimiter=delimiter)
    convert = pacsv.ConvertOptions(
        column_types=dict.fromkeys(wanted, pa.string()),
        include_columns=wanted,
        strings_can_be_null=True,
    )
    return delimiter, wanted, read_options, parse, convert


def _read_csv(path: Path) -> _Raw:
    delimiter, wanted, read_options, parse, convert = _csv_options(path)
    try:
        table = pacsv.read_csv(
            str(path), read_options=read_options, parse_options=parse, convert_options=convert
        )
    except pa.ArrowInvalid as e:
        raise InputError(path, _csv_error(path, delimiter, convert, e)) from None
    table = table.combine_chunks()
    cols = {_normalise(n): table.column(n).combine_chunks() for n in wanted}
    if "time" not in cols:
        raise InputError(path, "missing column 'timestep_time'")
    step_times = cols["time"]
    if "id" in cols:
        keep = pc.is_valid(cols["id"])
        rows = np.flatnonzero(keep.to_numpy(zero_copy_only=False))
        cols = {k: pc.filter(v, keep) for k, v in cols.items()}
    else:
        rows = np.arange(table.num_rows)

    def where(i: int) -> str:
        return f"row {int(rows[i]) + 1} (line {int(rows[i]) + 2})"

    def where_step(i: int) -> str:
        return f"row {i + 1} (line {i + 2})"

    return _Raw(cols, "csv", step_times, where, where_step)


def csv_chunks(path: Path) -> Iterator[_Raw]:
    """The CSV in chunks of rows (pyarrow's 16 MiB blocks), with :func:`_read_csv`'s errors
    for a malformed file; values are not checked."""
    delimiter, wanted, read_options, parse, convert = _csv_options(path)
    try:
        reader = pacsv.open_csv(
            str(path), read_options=read_options, parse_options=parse, convert_options=convert
        )
        for batch in reader:
            yield _chunk(path, {_normalise(n): batch.column(n) for n in wanted})
    except pa.ArrowInvalid as e:
        raise InputError(path, _csv_error(path, delimiter, convert, e)) from None


def _chunk(path: Path, cols: dict) -> _Raw:
    """A chunk of CSV/Parquet rows: the rows with a vehicle id, and every row's time."""
    if "time" not in cols:
        raise InputError(path, "missing column 'timestep_time'")
    step_times = cols["time"]
    if "id" in cols:
        keep = pc.is_valid(cols["id"])
        cols = {k: pc.filter(v, keep) for k, v in cols.items()}
    return _Raw(cols, "csv", step_times, _nowhere, _nowhere)


def _csv_error(path, delimiter, convert, e) -> str:
    bad = []

    def handler(row):
        if not bad:
            bad.append(row)
        return "skip"

    try:
        pacsv.read_csv(
            str(path),
            read_options=pacsv.ReadOptions(use_threads=False),
            parse_options=pacsv.ParseOptions(delimiter=delimiter, invalid_row_handler=handler),
            convert_options=convert,
        )
    except pa.ArrowInvalid:
        pass
    if bad:
        r = bad[0]
        return (
            f"line {r.number}: {r.actual_columns} fields, expected {r.expected_columns} "
            f"(truncated or malformed CSV row {r.text[:60]!r})"
        )
    return f"malformed CSV ({e})"


# ---- Parquet


def _read_parquet(path: Path) -> _Raw:
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(path, f"not a readable Parquet file ({e})") from None
    keep_names = [n for n in table.column_names if _normalise(n) in _WANTED]
    cols = {_normalise(n): table.column(n).combine_chunks() for n in keep_names}
    if "time" not in cols:
        raise InputError(path, "missing column 'timestep_time'")
    step_times = cols["time"]
    rows = np.arange(table.num_rows)
    if "id" in cols:
        keep = pc.is_valid(cols["id"])
        rows = np.flatnonzero(keep.to_numpy(zero_copy_only=False))
        cols = {k: pc.filter(v, keep) for k, v in cols.items()}
    return _Raw(
        cols,
        "csv",
        step_times,
        lambda i: f"row {int(rows[i]) + 1}",
        lambda i: f"row {i + 1}",
    )


def parquet_chunks(path: Path) -> Iterator[_Raw]:
    """The Parquet file in chunks of :data:`CHUNK_ROWS` rows (see :func:`csv_chunks`)."""
    pf = pq.ParquetFile(path)
    names = [n for n in pf.schema_arrow.names if _normalise(n) in _WANTED]
    for batch in pf.iter_batches(batch_size=CHUNK_ROWS, columns=names):
        yield _chunk(path, {_normalise(n): batch.column(n) for n in names})
