"""Generic track reader: any CSV or Parquet file with a column mapping, plus shared helpers.

This is how MoCAD or any other source comes in: the user names which file column holds which
track-table field (``--map id=vehicle,x=pos_x,y=pos_y,frame=step`` on the CLI, or
``mapping={"agent_id": "vehicle", ...}`` here) and the units; everything the file lacks is
filled with documented defaults:

=============  ========================================================================
field          when not mapped
=============  ========================================================================
agent_id       required (key ``id`` or ``agent_id``); integer ids are kept, other ids are
               numbered 0, 1, ... in sorted order of their text, so the result does not
               depend on row order (``source_id`` keeps the original text)
frame / t      at least one is required. ``frame`` only: ``t = frame / hz`` (``hz`` is
               then required). ``t`` only: ``frame = round(t / dt)`` with ``dt = 1 / hz``,
               or, without ``hz``, the median time step within agents
x, y           required, metres (or feet with ``units="ft"``)
vx, vy         central finite differences of the positions within each agent
               (one-sided at track ends, 0 for an agent seen once); map both or neither
heading        ``atan2(vy, vx)``; where the speed is below ``min_heading_speed`` the
               agent's last heading while moving is held (its first moving heading
               before it first moves, 0 if it never moves)
lane           unknown (null); mapped values <= 0 and empty cells are null too
length, width  per agent type: car 4.5 x 1.8 m, truck 12 x 2.5, bus 12 x 2.55,
               motorcycle 2.2 x 0.8, bicycle 1.8 x 0.6, pedestrian 0.5 x 0.5,
               unknown 4.5 x 1.8 (or ``default_length`` / ``default_width``);
               empty cells in a mapped size column get the same defaults
agent_type     ``"unknown"``; mapped values are matched case-insensitively against
               :data:`TYPE_SYNONYMS`, anything else becomes ``"unknown"`` (logged)
scene          the file stem
dataset        the ``dataset`` option, default ``"tracks"``
=============  ========================================================================

Columns whose name equals a field name (case-insensitive; ``id`` for ``agent_id``) are mapped
automatically unless the mapping names that field.

Text-file reading is :mod:`cdstraj_jax.data.formats.text`, velocity and heading derivation
:mod:`cdstraj_jax.data.formats.kinematics`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cdstraj_jax.data.formats.kinematics import heading_from_velocity
from cdstraj_jax.data.formats.text import (
    FEET,
    RowLocator,
    check_option,
    duplicate_error,
    first_line,
    header_names,
    number_option,
    numeric_column,
    read_csv,
)
from cdstraj_jax.data.schema import (
    concat_tracks,
    make_track_table,
    velocity_from_positions,
)
from cdstraj_jax.errors import InputError

log = logging.getLogger(__name__)
"""Metres per international foot (exact)."""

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

DEFAULT_SIZES = {
    "car": (4.5, 1.8),
    "truck": (12.0, 2.5),
    "bus": (12.0, 2.55),
    "motorcycle": (2.2, 0.8),
    "bicycle": (1.8, 0.6),
    "pedestrian": (0.5, 0.5),
    "unknown": (4.5, 1.8),
}
"""Default ``(length, width)`` in metres per agent type."""

TYPE_SYNONYMS = {
    "car": "car",
    "auto": "car",
    "automobile": "car",
    "passenger_car": "car",
    "passenger car": "car",
    "vehicle": "car",
    "van": "car",
    "truck": "truck",
    "lorry": "truck",
    "heavy": "truck",
    "hgv": "truck",
    "trailer": "truck",
    "bus": "bus",
    "motorcycle": "motorcycle",
    "motorbike": "motorcycle",
    "motorcyclist": "motorcycle",
    "moto": "motorcycle",
    "bicycle": "bicycle",
    "bike": "bicycle",
    "cyclist": "bicycle",
    "pedestrian": "pedestrian",
    "ped": "pedestrian",
    "person": "pedestrian",
    "unknown": "unknown",
}
"""Lower-case source agent types (after trimming) and the track-table type they mean."""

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


def _load(path: str, mapping: dict, delimiter):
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
    resolved = _resolve(path, names, mapping)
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


def _resolve(path, names: list[str], mapping: dict) -> dict[str, str]:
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


def sorted_codes(values) -> tuple[np.ndarray, np.ndarray]:
    """Distinct strings in sorted order and each row's index into them (Arrow, vectorised).

    Args:
        values: ``[rows]`` strings (pyarrow array/chunked array, or array-like).

    Returns:
        ``(names, codes)``: ``[distinct]`` str (sorted by code point) and ``[rows]`` int64, so
        ``names[codes]`` is the input.
    """
    arr = values if isinstance(values, (pa.Array, pa.ChunkedArray)) else pa.array(values)
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_dictionary(arr.type):
        arr = pc.cast(arr, arr.type.value_type)
    if not pa.types.is_string(arr.type):
        arr = pc.cast(arr, pa.string())
    encoded = pc.dictionary_encode(arr)
    names = np.asarray(encoded.dictionary.to_pylist(), dtype=str)
    order = np.argsort(names, kind="stable")
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    codes = rank[encoded.indices.to_numpy(zero_copy_only=False)] if len(names) else np.zeros(0, int)
    return names[order], codes.astype(np.int64)


def _agent_types(col, path, name) -> tuple[np.ndarray, np.ndarray]:
    """``(types, codes)``: track-table types for the distinct values and each row's code."""
    col = pa.chunked_array(col)
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    text = pc.utf8_lower(pc.utf8_trim_whitespace(pc.cast(col, pa.string())))
    names, codes = sorted_codes(pc.fill_null(text, "unknown"))
    odd = [u for u in names if u not in TYPE_SYNONYMS]
    if odd:
        log.warning("%s: column '%s': agent type(s) %s read as 'unknown'", path, name, odd[:10])
    return np.array([TYPE_SYNONYMS.get(u, "unknown") for u in names], dtype=str), codes


def _agent_ids(col, path, name, locate) -> tuple[np.ndarray, np.ndarray]:
    """Integer agent ids and the verbatim source ids.

    Text that is an integer (and distinct texts stay distinct) is used as the id; other text
    is numbered in sorted order (independent of row order).
    """
    col = pa.chunked_array(col)
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    _check_present(col, path, name, locate)
    names, codes = sorted_codes(col)
    if pa.types.is_integer(col.type):
        return col.to_numpy().astype(np.int64), names[codes]
    try:
        as_int = pc.cast(pc.utf8_trim_whitespace(pa.array(names)), pa.int64()).to_numpy()
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        as_int = None
    if as_int is not None and len(np.unique(as_int)) == len(names):
        return as_int[codes].astype(np.int64), names[codes]
    return codes, names[codes]


def _strings(col, path, name, locate) -> tuple[np.ndarray, np.ndarray]:
    """``(names, codes)`` of a scene/dataset column (no blanks allowed)."""
    col = pa.chunked_array(col)
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    _check_present(col, path, name, locate)
    return sorted_codes(col)


def _check_present(col: pa.ChunkedArray, path, name, locate) -> None:
    """Raises for the first null or blank value of an id/name column."""
    missing = col.is_null()
    if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
        blank = pc.equal(pc.utf8_trim_whitespace(col), "")
        missing = pc.or_(missing, pc.fill_null(blank, True))
    missing = missing.to_numpy(zero_copy_only=False)
    if missing.any():
        row = int(np.flatnonzero(missing)[0])
        raise InputError(path, f"column '{name}' {locate(row)}: missing value")


def _read_one(path: str, opts: dict) -> pa.Table:
    table, locate, resolved = _load(path, opts["mapping"], opts["delimiter"])
    n = table.num_rows
    scale = FEET if opts["units"] == "ft" else 1.0

    def num(field, **kw):
        return numeric_column(table.column(resolved[field]), path, resolved[field], locate, **kw)

    def text(field, default):
        if field not in resolved:
            return np.array([default], dtype=str), np.zeros(n, np.int64)
        return _strings(table.column(resolved[field]), path, resolved[field], locate)

    id_col = resolved["agent_id"]
    agent_id, source_id = _agent_ids(table.column(id_col), path, id_col, locate)
    scene_names, scene_code = text("scene", Path(path).stem)
    dataset_names, dataset_code = text("dataset", opts["dataset"])
    x = num("x") * scale
    y = num("y") * scale
    frame = num("frame", integer=True) if "frame" in resolved else None
    t = num("t") * (1e-3 if opts["time_unit"] == "ms" else 1.0) if "t" in resolved else None
    hz = opts["hz"]

    key_col = resolved["frame" if frame is not None else "t"]
    order = np.lexsort((frame if frame is not None else t, agent_id, scene_code))
    same = np.zeros(n, bool)
    same[1:] = (scene_code[order][1:] == scene_code[order][:-1]) & (
        agent_id[order][1:] == agent_id[order][:-1]
    )

    def check_unique(key, col):
        dup = same[1:] & (key[order][1:] == key[order][:-1])
        if dup.any():
            i = int(np.flatnonzero(dup)[0])
            a, b = sorted((int(order[i]), int(order[i + 1])))
            raise duplicate_error(
                path,
                locate,
                a,
                b,
                f"columns '{id_col}'/'{col}': agent {str(source_id[b])!r} appears twice at "
                f"{col} {key[b]:g} in scene {str(scene_names[scene_code[b]])!r}",
            )

    check_unique(frame if frame is not None else t, key_col)
    if frame is None:
        dt = 1.0 / hz if hz else _median_step(t[order], same)
        if dt is None:
            raise InputError(
                path,
                f"column '{key_col}': cannot infer the time step (no agent has two rows); "
                "pass hz or map a frame column",
            )
        _check_time_unit(path, key_col, dt, opts["time_unit"])
        ratio = t / dt
        frame = np.round(ratio)
        off = np.abs(ratio - frame) > 0.25
        if off.any():
            row = int(np.flatnonzero(off)[0])
            raise InputError(
                path,
                f"column '{key_col}' {locate(row)}: time {t[row]:g} s is not on the {dt:g} s "
                "frame grid (pass hz, or map a frame column)",
            )
        check_unique(frame, key_col)
    elif t is None:
        if not hz:
            raise InputError(
                path, f"column '{key_col}': frames without times need hz= (the frame rate)"
            )
        t = frame / hz
    else:
        _check_time_unit(path, resolved["t"], _median_step(t[order], same), opts["time_unit"])

    # From here on every array is in (scene, agent, frame) order.
    agent_id, source_id = agent_id[order], source_id[order]
    scene, dataset = scene_names[scene_code[order]], dataset_names[dataset_code[order]]
    x, y, t, frame = (a[order] for a in (x, y, t, frame))
    new_group = ~same
    if "vx" in resolved:
        vx, vy = num("vx")[order] * scale, num("vy")[order] * scale
    else:
        vx, vy = velocity_from_positions(t, x, y, np.cumsum(new_group))
    if "heading" in resolved:
        heading = num("heading")[order]
        if opts["heading_unit"] == "deg":
            heading = np.deg2rad(heading)
    else:
        heading = heading_from_velocity(vx, vy, new_group, min_speed=opts["min_heading_speed"])
    if "agent_type" in resolved:
        col = resolved["agent_type"]
        types, type_code = _agent_types(table.column(col), path, col)
        type_code = type_code[order]
    else:
        types, type_code = np.array(["unknown"]), np.zeros(n, np.int64)
    agent_type = types[type_code]
    lane = None
    if "lane" in resolved:
        lane = num("lane", integer=True, allow_null=True)[order]
        lane = np.where(lane > 0, lane, np.nan)  # 0, negative, empty: unknown
    sizes = {}
    for i, field in enumerate(("length", "width")):
        override = opts[f"default_{field}"]
        per_type = np.array([DEFAULT_SIZES[a][i] for a in types], dtype=np.float64)
        default = np.full(n, float(override)) if override is not None else per_type[type_code]
        if field in resolved:
            value = num(field, allow_null=True)[order] * scale
            sizes[field] = np.where(np.isnan(value), default, value)
        else:
            sizes[field] = default
    return make_track_table(
        {
            "dataset": dataset,
            "scene": scene,
            "agent_id": agent_id,
            "source_id": source_id,
            "frame": frame.astype(np.int64),
            "t": t,
            "x": x,
            "y": y,
            "vx": vx,
            "vy": vy,
            "heading": heading,
            "lane": np.full(n, np.nan) if lane is None else lane,
            "length": sizes["length"],
            "width": sizes["width"],
            "agent_type": agent_type,
        },
        source=path,
    )


def _median_step(t_sorted: np.ndarray, same: np.ndarray) -> float | None:
    steps = np.diff(t_sorted)[same[1:]]
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else None


def _check_time_unit(path, column: str, dt: float | None, time_unit: str) -> None:
    if dt is None:
        return
    if time_unit == "s" and dt >= 10.0:
        raise InputError(
            path,
            f"column '{column}': median time step {dt:g} s is implausible for trajectories "
            "(milliseconds? pass time_unit='ms')",
        )
    if time_unit == "ms" and dt < 1e-3:
        raise InputError(
            path,
            f"column '{column}': median time step {dt * 1e3:g} ms is implausible (seconds? "
            "pass time_unit='s')",
        )


def read(
    paths,
    *,
    mapping=None,
    units: str = "m",
    time_unit: str = "s",
    hz: float | None = None,
    dataset: str = "tracks",
    delimiter: str | None = None,
    heading_unit: str = "rad",
    default_length: float | None = None,
    default_width: float | None = None,
    min_heading_speed: float = 0.2,
) -> pa.Table:
    """Reads CSV/Parquet track files through a column mapping into the track table.

    Args:
        paths: one path or a list; ``.parquet``/``.pq`` files are Parquet, anything else is
            delimited text with a header row.
        mapping: ``{field: column}`` or a CLI string ``"id=vehicle,x=pos_x"`` (see
            :func:`parse_mapping`); unmapped fields fall back to same-named columns.
        units: ``"m"`` or ``"ft"``: the unit of x, y, vx, vy, length and width.
        time_unit: ``"s"`` or ``"ms"``: the unit of the mapped ``t`` column.
        hz: frame rate (frames per second): needed when only frames are given; with only
            times, fixes the frame grid (``frame = round(t * hz)``).
        dataset: the ``dataset`` value when no column is mapped to it.
        delimiter: field separator for text files (default: guessed from the header among
            ``, ; TAB |``).
        heading_unit: ``"rad"`` or ``"deg"`` for a mapped heading column.
        default_length, default_width: metres, overriding the per-type defaults.
        min_heading_speed: m/s below which a derived heading is held (see module docs).

    Returns:
        The validated track table, sorted by (scene, agent_id, frame).

    Raises:
        InputError: unknown option values, missing columns (naming those missing and those
            present), non-numeric or non-finite values, duplicate (agent, frame) rows, empty
            or truncated files, implausible units.
    """
    paths = [os.fspath(paths)] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not paths:
        raise InputError(None, "no input files")
    check_option("units", units, ("m", "ft"))
    check_option("time_unit", time_unit, ("s", "ms"))
    check_option("heading_unit", heading_unit, ("rad", "deg"))
    if hz is not None:
        hz = number_option("hz", hz)
    if default_length is not None:
        default_length = number_option("default_length", default_length)
    if default_width is not None:
        default_width = number_option("default_width", default_width)
    opts = {
        "mapping": normalize_mapping(mapping),
        "units": units,
        "time_unit": time_unit,
        "hz": hz,
        "dataset": dataset,
        "delimiter": delimiter,
        "heading_unit": heading_unit,
        "default_length": default_length,
        "default_width": default_width,
        "min_heading_speed": number_option("min_heading_speed", min_heading_speed, strict=False),
    }
    tables = [_read_one(os.fspath(p), opts) for p in paths]
    if len(tables) == 1:
        return tables[0]
    return concat_tracks(tables, source=paths[0] if len(paths) == 1 else None)
