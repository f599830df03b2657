"""The generic track reader's column mapping: which file column holds which track-table field.

:func:`parse_mapping` reads the CLI's ``--map id=vehicle,x=pos_x,...``, :func:`normalize_mapping`
checks a mapping given as a string or a dict, and :func:`load_columns` loads the mapped columns
of one CSV or Parquet file, adding the columns named like a field (:func:`resolve_mapping`).
:mod:`cdstraj_jax.data.formats.tracks` reads them into the track table.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from cdstraj_jax.data.formats.text import RowLocator, first_line, header_names, read_csv
from cdstraj_jax.errors import InputError

TARGETS = (
    "agent_id",
    "frame",
    "t",
    "x",
    "y",
    "vx",
    "vy",
    "heading",
    "lane",
    "length",
    "width",
    "agent_type",
    "scene",
    "dataset",
)
"""Track-table fields a mapping may name (``id`` is accepted for ``agent_id``)."""

ALIASES = {"id": "agent_id"}

_NUMERIC_TARGETS = ("frame", "t", "x", "y", "vx", "vy", "heading", "lane", "length", "width")
_PARQUET_SUFFIXES = (".parquet", ".pq", ".parq")


def parse_mapping(spec: str | None) -> dict[str, str]:
    """Parses a CLI mapping ``"id=vehicle,x=pos_x,..."`` into ``{field: column}``.

    Args:
        spec: comma-separated ``field=column`` items; fields from :data:`TARGETS` (or ``id``),
            case-insensitive; a column name may contain ``=`` but not ``,``.

    Returns:
        ``{field: column}`` with canonical field names (``id`` becomes ``agent_id``).

    Raises:
        InputError: an item without ``=``, an unknown or repeated field, an empty column name.
    """
    out: dict[str, str] = {}
    for item in (spec or "").split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise InputError(None, f"--map: item {item.strip()!r} is not field=column")
        key, column = (s.strip() for s in item.split("=", 1))
        _add_mapping(out, key, column, where="--map")
    return out


def _add_mapping(out: dict, key: str, column, *, where: str) -> None:
    field = ALIASES.get(str(key).strip().lower(), str(key).strip().lower())
    if field not in TARGETS:
        known = ", ".join(("id",) + TARGETS)
        raise InputError(None, f"{where}: unknown field {key!r} (known: {known})")
    if field in out:
        raise InputError(None, f"{where}: field {field!r} is mapped twice")
    if not isinstance(column, str) or not column:
        raise InputError(None, f"{where}: field {key!r} has an empty column name")
    out[field] = column


def normalize_mapping(mapping) -> dict[str, str]:
    """A mapping given as a CLI string or a dict, checked, with canonical field names."""
    if mapping is None:
        return {}
    if isinstance(mapping, str):
        return parse_mapping(mapping)
    out: dict[str, str] = {}
    for key, column in dict(mapping).items():
        _add_mapping(out, key, column, where="mapping")
    return out


def _detect_delimiter(line: str) -> str:
    counts = {d: line.count(d) for d in (",", ";", "\t", "|")}
    best = max(counts, key=counts.get)
    return best if counts[best] else ","


def load_columns(path: str, mapping: dict, delimiter):
    """Loads the mapped columns of one file: ``(table {field: column}, locate, resolved)``."""
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    is_parquet = Path(path).suffix.lower() in _PARQUET_SUFFIXES
    if is_parquet:
        try:
            schema = pq.read_schema(path)
        except (pa.ArrowInvalid, OSError) as e:
            raise InputError(path, f"not a readable Parquet file ({e})") from None
        names = list(schema.names)
    else:
        line, _ = first_line(path)
        delimiter = delimiter or _detect_delimiter(line)
        names = header_names(line, delimiter, path)
    resolved = resolve_mapping(path, names, mapping)
    wanted = list(dict.fromkeys(resolved.values()))
    if is_parquet:
        try:
            table = pq.read_table(path, columns=wanted)
        except (pa.ArrowInvalid, OSError) as e:
            raise InputError(path, f"not a readable Parquet file ({e})") from None
        if table.num_rows == 0:
            raise InputError(path, "no data rows")
        locate = RowLocator(path, "parquet")
    else:
        numeric = [c for f, c in resolved.items() if f in _NUMERIC_TARGETS]
        strings = [c for f, c in resolved.items() if f not in _NUMERIC_TARGETS]
        table, locate = read_csv(
            path, delimiter=delimiter, numeric=numeric, strings=strings, columns=wanted
        )
    return table, locate, resolved


def resolve_mapping(path, names: list[str], mapping: dict) -> dict[str, str]:
    """Checks the mapping against the file's columns and adds same-named columns."""
    missing = [f"{f}={c}" for f, c in mapping.items() if c not in names]
    if missing:
        raise InputError(
            path,
            f"mapped column(s) not in the file: {', '.join(missing)}; the file has columns {names}",
        )
    resolved = dict(mapping)
    lower = {n.lower(): n for n in names}
    taken = set(resolved.values())
    for field in TARGETS:
        if field in resolved:
            continue
        for candidate in (field, *[a for a, f in ALIASES.items() if f == field]):
            column = lower.get(candidate)
            if column is not None and column not in taken:
                resolved[field] = column
                taken.add(column)
                break
    need = [f for f in ("agent_id", "x", "y") if f not in resolved]
    if "frame" not in resolved and "t" not in resolved:
        need.append("frame or t")
    if need:
        raise InputError(
            path,
            f"missing required column(s) for {need} (map them: --map field=column,...); the "
            f"file has columns {names}",
        )
    if ("vx" in resolved) != ("vy" in resolved):
        raise InputError(path, "map both vx and vy, or neither (velocity is then derived)")
    return resolved
