"""Generic track reader: any CSV or Parquet file with a column mapping.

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

The mapping and the loading of the mapped columns are
:mod:`cdstraj_jax.data.formats.tracks_mapping`, the decoding of id, type and name columns and the
default sizes :mod:`cdstraj_jax.data.formats.tracks_columns` (their names are importable from
here too); text-file reading is :mod:`cdstraj_jax.data.formats.text`, velocity and heading
derivation :mod:`cdstraj_jax.data.formats.kinematics`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from cdstraj_jax.data.formats.kinematics import heading_from_velocity
from cdstraj_jax.data.formats.text import (
    FEET,
    check_option,
    duplicate_error,
    number_option,
    numeric_column,
)
from cdstraj_jax.data.formats.tracks_columns import (
    DEFAULT_SIZES,
    TYPE_SYNONYMS,
    agent_ids,
    agent_types,
    check_time_unit,
    median_step,
    sorted_codes,
    string_codes,
)
from cdstraj_jax.data.formats.tracks_mapping import (
    ALIASES,
    TARGETS,
    load_columns,
    normalize_mapping,
    parse_mapping,
)
from cdstraj_jax.data.schema import concat_tracks, make_track_table, velocity_from_positions
from cdstraj_jax.errors import InputError

__all__ = [
    "ALIASES",
    "DEFAULT_SIZES",
    "TARGETS",
    "TYPE_SYNONYMS",
    "normalize_mapping",
    "parse_mapping",
    "read",
    "sorted_codes",
]


def _read_one(path: str, opts: dict) -> pa.Table:
    table, locate, resolved = load_columns(path, opts["mapping"], opts["delimiter"])
    n = table.num_rows
    scale = FEET if opts["units"] == "ft" else 1.0

    def num(field, **kw):
        return numeric_column(table.column(resolved[field]), path, resolved[field], locate, **kw)

    def text(field, default):
        if field not in resolved:
            return np.array([default], dtype=str), np.zeros(n, np.int64)
        return string_codes(table.column(resolved[field]), path, resolved[field], locate)

    id_col = resolved["agent_id"]
    agent_id, source_id = agent_ids(table.column(id_col), path, id_col, locate)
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
        dt = 1.0 / hz if hz else median_step(t[order], same)
        if dt is None:
            raise InputError(
                path,
                f"column '{key_col}': cannot infer the time step (no agent has two rows); "
                "pass hz or map a frame column",
            )
        check_time_unit(path, key_col, dt, opts["time_unit"])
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
        check_time_unit(path, resolved["t"], median_step(t[order], same), opts["time_unit"])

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
        types, type_code = agent_types(table.column(col), path, col)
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
