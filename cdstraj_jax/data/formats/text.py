"""Text files of trajectories (delimited or whitespace-separated), read with pyarrow or numpy;
every problem is one :class:`~cdstraj_jax.errors.InputError` line naming the file, the line and
the value. Shared by the ``tracks``, ``ngsim`` and ``highd`` readers, with their option checks.
"""

from __future__ import annotations

import csv
import io
import logging
import os

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pcsv

from cdstraj_jax.errors import InputError

log = logging.getLogger(__name__)

FEET = 0.3048
"""Metres per foot."""


class RowLocator:
    """Names the place of a data row in its file, for error messages.

    For text files, data row ``i`` (0-based, in file order) is shown as its 1-based file line,
    counting the header and skipping blank lines the way the parser does. The line table is
    built only when an error needs it.

    Args:
        path: the file.
        kind: ``"csv"`` (lines with no characters are skipped), ``"ws"`` (whitespace-only lines
            are skipped) or ``"parquet"`` (rows are shown as ``row i``, 0-based).
        header_lines: non-blank lines before the first data row.
    """

    def __init__(self, path, kind: str = "csv", header_lines: int = 0):
        self.path = os.fspath(path)
        self.kind = kind
        self.header_lines = header_lines
        self._lines: np.ndarray | None = None

    def line(self, row: int) -> int | None:
        """The 1-based file line of data row ``row``, or None (Parquet, or beyond the file)."""
        if self.kind == "parquet":
            return None
        if self._lines is None:
            with open(self.path, "rb") as f:
                nonempty, _ = line_stats(f.read(), whitespace=self.kind == "ws")
            self._lines = np.flatnonzero(nonempty)[self.header_lines :] + 1
        row = int(row)
        return int(self._lines[row]) if 0 <= row < len(self._lines) else None

    def __call__(self, row: int) -> str:
        line = self.line(row)
        return f"row {int(row)}" if line is None else f"line {line}"


def line_stats(data: bytes, *, whitespace: bool, delimiter: bytes = b","):
    """Per-line statistics of a text buffer, vectorised.

    Args:
        data: the file's bytes.
        whitespace: fields are separated by runs of spaces/tabs (else by ``delimiter``).
        delimiter: one-byte field separator for delimited files (quoting is ignored).

    Returns:
        ``(nonempty, fields)``: ``[lines]`` bool (the line has content: any character for
        delimited files, a non-blank one for whitespace files) and ``[lines]`` int field
        counts.
    """
    arr = np.frombuffer(data, np.uint8)
    if len(arr) == 0:
        return np.zeros(0, bool), np.zeros(0, np.int64)
    nl = arr == 10
    starts = np.concatenate(([0], np.flatnonzero(nl) + 1))
    if starts[-1] >= len(arr):
        starts = starts[:-1]
    if whitespace:
        content = ~(nl | (arr == 32) | (arr == 9) | (arr == 13))
        first = content.copy()
        first[1:] &= ~content[:-1]
        fields = np.add.reduceat(first, starts, dtype=np.int64)
        nonempty = fields > 0
    else:
        content = ~(nl | (arr == 13))
        nonempty = np.add.reduceat(content, starts, dtype=np.int64) > 0
        fields = np.add.reduceat(arr == delimiter[0], starts, dtype=np.int64) + 1
    return nonempty, fields


def first_line(path, limit: int = 1 << 16) -> tuple[str, int]:
    """The first non-blank line of a text file and the number of lines before it.

    Raises:
        InputError: the file is missing, empty or blank.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(limit)
    except OSError as e:
        raise InputError(path, f"cannot read file ({e.strerror or e})") from None
    if head.startswith(b"\xef\xbb\xbf"):
        head = head[3:]
    nul = head.find(b"\x00")
    if nul >= 0:
        raise InputError(path, f"not a text file (a NUL byte at offset {nul}: binary?)")
    skipped = 0
    for raw in head.split(b"\n"):
        text = raw.decode("utf-8", "replace").strip()
        if text:
            return text, skipped
        skipped += 1
    raise InputError(path, "file is empty")


def header_names(line: str, delimiter: str, path=None) -> list[str]:
    """Splits a header line into trimmed column names (handles quotes).

    Raises:
        InputError: the line is not a delimited header (naming ``path``).
    """
    try:
        fields = next(csv.reader(io.StringIO(line), delimiter=delimiter))
    except csv.Error as e:
        raise InputError(path, f"first line: not a readable header row ({e})") from None
    return [name.strip() for name in fields]


def check_final_line(path, *, delimiter: str | None = ",") -> None:
    """Refuses a delimited file cut inside its last row; warns of any file without a final
    newline.

    A file copied or downloaded only in part ends in the middle of a line. Cut just after a
    delimiter, its last row would read as complete with an empty (so defaulted) last field:
    that is refused. Cut inside a number it cannot be told from a complete row: it is kept,
    with a warning.

    Args:
        path: the text file.
        delimiter: the field separator, or None for a whitespace-separated file.

    Raises:
        InputError: the last line has no newline and its last field is empty.
    """
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        f.seek(max(0, size - (1 << 16)))
        tail = f.read()
    if not tail or tail.endswith(b"\n"):
        return
    last = tail[tail.rfind(b"\n") + 1 :].decode("utf-8", "replace")
    if not last.strip():
        return
    with open(path, "rb") as f:
        line = 1 + sum(block.count(b"\n") for block in iter(lambda: f.read(1 << 20), b""))
    if delimiter is not None and not last.rstrip("\r").split(delimiter)[-1].strip():
        raise InputError(
            path,
            f"line {line}: the file ends inside this row (no final newline, its last field "
            "empty): truncated?",
        )
    log.warning(
        "%s: line %d: the file has no final newline; its last row is kept as it reads (truncated?)",
        path,
        line,
    )


def is_number(text: str) -> bool:
    """Whether ``text`` parses as a float."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_csv(
    path,
    *,
    delimiter: str = ",",
    numeric=(),
    strings=(),
    columns=None,
    column_names=None,
) -> tuple[pa.Table, RowLocator]:
    """Reads a delimited text file with pyarrow; bad input becomes a one-line InputError.

    Args:
        path: the file.
        delimiter: one-character field separator.
        numeric: column names to parse as float64 (a non-number raises, naming the column, the
            line and the value; empty cells, ``NA`` and ``NaN`` become nulls).
        strings: column names to keep as strings.
        columns: the columns to read (default all).
        column_names: the names for a file without a header row (default: the first line is
            the header).

    Returns:
        ``(table, locate)``: the table, rows in file order, and a :class:`RowLocator`.

    Raises:
        InputError: empty file, malformed or truncated line, non-numeric value.
    """
    _, skipped = first_line(path)
    header = column_names is None
    locate = RowLocator(path, "csv", header_lines=1 if header else 0)
    types = {name: pa.float64() for name in numeric}
    types.update({name: pa.string() for name in strings})
    read_opts = pcsv.ReadOptions(
        skip_rows=skipped, column_names=None if header else list(column_names)
    )
    parse_opts = pcsv.ParseOptions(delimiter=delimiter)
    conv = pcsv.ConvertOptions(column_types=types, include_columns=columns)
    try:
        table = pcsv.read_csv(path, read_opts, parse_opts, conv)
    except pa.ArrowInvalid as e:
        _diagnose_csv(path, e, delimiter, read_opts, parse_opts, list(numeric), locate)
        raise AssertionError("unreachable") from e
    if table.num_rows == 0:
        raise InputError(path, "no data rows (the file has only a header)")
    check_final_line(path, delimiter=delimiter)
    return table, locate


def _diagnose_csv(path, error, delimiter, read_opts, parse_opts, numeric, locate):
    """Turns a pyarrow CSV error into an InputError that names the line (and column)."""
    message = str(error).splitlines()[0]
    if "parse error" in message.lower() or "expected" in message.lower():
        with open(path, "rb") as f:
            nonempty, fields = line_stats(f.read(), whitespace=False, delimiter=delimiter.encode())
        lines = np.flatnonzero(nonempty)
        if len(lines):
            expected = fields[lines[0]]
            bad = lines[fields[lines] != expected]
            if len(bad):
                line = int(bad[0])
                raise InputError(
                    path,
                    f"line {line + 1}: {fields[line]} fields, expected {expected} as on line "
                    f"{lines[0] + 1} (truncated or malformed line)",
                ) from None
    if numeric and ("conversion" in message.lower() or "invalid value" in message.lower()):
        conv = pcsv.ConvertOptions(
            column_types={name: pa.string() for name in numeric}, include_columns=numeric
        )
        table = pcsv.read_csv(path, read_opts, parse_opts, conv)
        for name in numeric:
            row = _first_unparsable(table.column(name))
            if row is not None:
                value = table.column(name)[row].as_py()
                raise InputError(
                    path, f"column '{name}' {locate(row)}: value {value!r} is not a number"
                ) from None
    raise InputError(path, f"not a readable delimited text file ({message})") from None


def _null_strings(col: pa.ChunkedArray) -> pa.ChunkedArray:
    nulls = pa.array(pcsv.ConvertOptions().null_values)
    return pc.if_else(pc.is_in(col, value_set=nulls), pa.scalar(None, pa.string()), col)


def _first_unparsable(col) -> int | None:
    """The first row of a string column that Arrow cannot cast to float64 (bisection)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    col = _null_strings(col)

    def ok(lo, hi):
        try:
            pc.cast(col.slice(lo, hi - lo), pa.float64())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return False
        return True

    lo, hi = 0, len(col)
    if ok(lo, hi):
        return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(lo, mid):  # the first bad row is in [mid, hi)
            lo = mid
        else:
            hi = mid
    return lo


def to_float64(col, path, name: str, locate: RowLocator) -> pa.ChunkedArray:
    """Casts a column (numeric or numeric text) to float64, naming the first bad value."""
    col = pa.chunked_array(col) if not isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_floating(col.type) and col.type == pa.float64():
        return col
    if pa.types.is_integer(col.type) or pa.types.is_floating(col.type):
        return pc.cast(col, pa.float64())
    if pa.types.is_boolean(col.type) or pa.types.is_null(col.type):
        return pc.cast(col, pa.float64())
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        raise InputError(path, f"column '{name}': type {col.type} is not numeric")
    col = pc.cast(col, pa.string())
    row = _first_unparsable(col)
    if row is not None:
        raise InputError(
            path, f"column '{name}' {locate(row)}: value {col[row].as_py()!r} is not a number"
        )
    return pc.cast(_null_strings(col), pa.float64())


def numeric_column(
    values,
    path,
    name: str,
    locate: RowLocator,
    *,
    integer: bool = False,
    allow_null: bool = False,
) -> np.ndarray:
    """A checked float64 numpy array from a column.

    Args:
        values: a pyarrow array/chunked array, or a numpy array (NaN counts as non-finite).
        path: the file, named in errors.
        name: the column as the file names it.
        locate: maps a row index to ``"line N"``.
        integer: every value must be a whole number.
        allow_null: nulls (and NaN) become NaN instead of raising.

    Returns:
        ``[rows]`` float64.

    Raises:
        InputError: a null, NaN/inf or (with ``integer``) fractional value.
    """
    if isinstance(values, np.ndarray):
        arr = values.astype(np.float64, copy=False)
    else:
        col = to_float64(values, path, name, locate)
        if col.null_count and not allow_null:
            row = int(np.flatnonzero(col.is_null().to_numpy(False))[0])
            raise InputError(path, f"column '{name}' {locate(row)}: missing value (empty or NaN)")
        arr = col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        if col.null_count:
            arr = np.where(col.is_null().to_numpy(False), np.nan, arr)
    finite = np.isfinite(arr)
    if allow_null:
        finite |= np.isnan(arr)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise InputError(path, f"column '{name}' {locate(row)}: value {arr[row]} is not finite")
    if integer:
        frac = np.isfinite(arr) & (arr != np.round(arr))
        if frac.any():
            row = int(np.flatnonzero(frac)[0])
            raise InputError(
                path, f"column '{name}' {locate(row)}: value {arr[row]} is not an integer"
            )
    return arr


def check_option(name: str, value, allowed) -> None:
    """Raises an InputError for an option value outside ``allowed``."""
    if value not in allowed:
        raise InputError(None, f"option {name}={value!r}: expected one of {list(allowed)}")


def number_option(name: str, value, *, integer: bool = False, minimum: float = 0.0, strict=True):
    """An option value as a number (CLI ``--option`` values arrive as text).

    Args:
        name: the option, named in errors.
        value: a number or numeric text.
        integer: require a whole number (returned as int).
        minimum: the bound; ``strict`` makes it exclusive.

    Raises:
        InputError: not a finite number, not whole, or out of range.
    """
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    ok = np.isfinite(number) and (number > minimum if strict else number >= minimum)
    if ok and integer:
        ok = number == round(number)
    if not ok:
        bound = f"{'>' if strict else '>='} {minimum:g}"
        kind = "an integer" if integer else "a number"
        raise InputError(None, f"option {name}={value!r}: expected {kind} {bound}")
    return int(round(number)) if integer else number


def duplicate_error(path, locate, rows_a, rows_b, what: str) -> InputError:
    """An InputError for two file rows (data-row indices) that share a key."""
    return InputError(path, f"{locate(rows_a)} and {locate(rows_b)}: {what}")


# --------------------------------------------------------------------------------------------
# The generic reader
# --------------------------------------------------------------------------------------------
