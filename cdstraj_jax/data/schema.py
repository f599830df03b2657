"""The canonical track table: one row per agent per frame, in metres and seconds.

Every reader in :mod:`cdstraj_jax.data.formats` produces this table and everything downstream
(:mod:`cdstraj_jax.data.windows`) consumes only it. Columns (see ``docs/data.md``):

==========  ==============  =====================================================================
column      type            meaning
==========  ==============  =====================================================================
dataset     string          the source family, e.g. ``"commonroad"``, ``"ngsim"``, ``"highd"``
scene       string          the source's own scene/recording name (CommonRoad benchmarkID, the
                            NGSIM or highD file stem, the SUMO FCD file stem)
agent_id    int64           the agent's id within the scene (string ids are mapped to integers)
source_id   string          the source's original id, verbatim
frame       int64           the source's frame index; ``t = t_origin + frame * dt`` in a scene
t           float64         seconds from the source's own time origin
x, y        float64         position of the agent's centre, metres, the scene's frame
vx, vy      float64         velocity, metres per second, the scene's frame
heading     float64         yaw, radians, counter-clockwise from the scene's x axis
lane        int32 (null)    lane index, 1 = leftmost in the driving direction; null where unknown
length      float64         agent length, metres
width       float64         agent width, metres
agent_type  string          ``car``, ``truck``, ``bus``, ``motorcycle``, ``bicycle``,
                            ``pedestrian`` or ``unknown``
==========  ==============  =====================================================================

The table is always stored sorted by ``(scene, agent_id, frame)``.
"""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_path

TRACK_TABLE_VERSION = "1"

TRACK_SCHEMA = pa.schema(
    [
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("scene", pa.string(), nullable=False),
        pa.field("agent_id", pa.int64(), nullable=False),
        pa.field("source_id", pa.string(), nullable=False),
        pa.field("frame", pa.int64(), nullable=False),
        pa.field("t", pa.float64(), nullable=False),
        pa.field("x", pa.float64(), nullable=False),
        pa.field("y", pa.float64(), nullable=False),
        pa.field("vx", pa.float64(), nullable=False),
        pa.field("vy", pa.float64(), nullable=False),
        pa.field("heading", pa.float64(), nullable=False),
        pa.field("lane", pa.int32(), nullable=True),
        pa.field("length", pa.float64(), nullable=False),
        pa.field("width", pa.float64(), nullable=False),
        pa.field("agent_type", pa.string(), nullable=False),
    ],
    metadata={"cdstraj.table": "tracks", "cdstraj.version": TRACK_TABLE_VERSION, "units": "SI"},
)

TRACK_COLUMNS = tuple(TRACK_SCHEMA.names)
AGENT_TYPES = ("car", "truck", "bus", "motorcycle", "bicycle", "pedestrian", "unknown")
_FLOAT_COLUMNS = ("t", "x", "y", "vx", "vy", "heading", "length", "width")

# Plausibility bounds that catch a table in feet (or another unit) passed off as metres, or
# metres read as feet. Real road traffic in metres (measured: NGSIM US-101, Lankershim and
# Peachtree, the SUMO freeways) has a 99th-percentile speed of 15-35 m/s; in feet it is 49-112.
_MAX_MEDIAN_WIDTH_M = 3.2
_MAX_MEDIAN_LENGTH_M = 20.0
_MIN_MEDIAN_VEHICLE_WIDTH_M = 1.0
_MIN_MEDIAN_VEHICLE_LENGTH_M = 2.5
_VEHICLE_TYPES = ("car", "truck", "bus", "unknown")
_MAX_SPEED_M_S = 90.0
_MAX_P99_SPEED_M_S = 50.0


def make_track_table(columns: dict, *, source: str | os.PathLike | None = None) -> pa.Table:
    """Builds a validated, sorted track table from column arrays.

    Args:
        columns: a mapping from every name in :data:`TRACK_COLUMNS` to an array-like of equal
            length. ``lane`` may hold ``None``, NaN or values below 1 for unknown lanes;
            ``source_id`` may be omitted, in which case ``str(agent_id)`` is used.
        source: the file the columns came from, named in errors.

    Returns:
        A :class:`pyarrow.Table` with :data:`TRACK_SCHEMA`, sorted by (scene, agent_id, frame).

    Raises:
        InputError: a column is missing, or :func:`validate_tracks` fails.
    """
    columns = dict(columns)
    if "source_id" not in columns and "agent_id" in columns:
        columns["source_id"] = pc.cast(_as_arrow(columns["agent_id"]), pa.string())
    missing = [c for c in TRACK_COLUMNS if c not in columns]
    if missing:
        raise InputError(source, f"missing track column(s) {missing}")
    n = len(columns["x"])
    arrays = []
    for field in TRACK_SCHEMA:
        value = columns[field.name]
        if field.name == "lane":
            lane = np.asarray(
                [np.nan if v is None else v for v in value] if isinstance(value, list) else value,
                dtype=np.float64,
            )
            lane_mask = ~np.isfinite(lane) | (lane < 1)
            arr = pa.array(np.where(lane_mask, 0, lane).astype(np.int32), mask=lane_mask)
        elif isinstance(value, str):
            arr = pa.repeat(pa.scalar(value, field.type), n)
        else:
            arr = _as_arrow(value)
            if len(arr) != n:
                raise InputError(source, f"column '{field.name}' has {len(arr)} rows, not {n}")
            if arr.type != field.type:
                arr = pc.cast(arr, field.type)
        arrays.append(arr)
    table = pa.Table.from_arrays(arrays, schema=TRACK_SCHEMA)
    table = table.sort_by(
        [("scene", "ascending"), ("agent_id", "ascending"), ("frame", "ascending")]
    )
    validate_tracks(table, source=source)
    return table


def _as_arrow(value) -> pa.Array:
    """An Arrow array from an Arrow array, a numpy array or a list (no per-element copy)."""
    if isinstance(value, pa.ChunkedArray):
        return value.combine_chunks()
    if isinstance(value, pa.Array):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind == "O":
        return pa.array(arr.tolist())
    return pa.array(arr)


def validate_tracks(
    table: pa.Table, *, source: str | os.PathLike | None = None, row_offset: int = 0
) -> None:
    """Checks a track table; raises a one-line :class:`InputError` on the first problem.

    Checks: the schema; finite values in every float column; known agent types; sort order by
    (scene, agent_id) with frames strictly increasing and ``t`` increasing with them within an
    agent (so no duplicate (scene, agent_id, frame)); positive sizes; units plausible for metres.

    Args:
        row_offset: the file row of the table's first row (a piece of a larger file), added
            to the row numbers in errors.
    """
    missing = [c for c in TRACK_COLUMNS if c not in table.column_names]
    if missing:
        raise InputError(source, f"missing track column(s) {missing}")
    for field in TRACK_SCHEMA:
        got = table.schema.field(field.name).type
        if got != field.type:
            raise InputError(source, f"column '{field.name}' has type {got}, expected {field.type}")
        if not field.nullable and table.column(field.name).null_count:
            row = int(np.flatnonzero(table.column(field.name).is_null().to_numpy(False))[0])
            raise InputError(source, f"column '{field.name}' row {row + row_offset}: null value")
    if table.num_rows == 0:
        raise InputError(source, "track table is empty")
    for name in _FLOAT_COLUMNS:
        col = table.column(name).to_numpy()
        bad = ~np.isfinite(col)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(
                source,
                f"column '{name}' row {row + row_offset}: value {col[row]} is not finite",
            )
    for name in ("length", "width"):
        col = table.column(name).to_numpy()
        if (col <= 0).any():
            row = int(np.flatnonzero(col <= 0)[0])
            raise InputError(
                source,
                f"column '{name}' row {row + row_offset}: value {col[row]} is not > 0 m",
            )
    lane = table.column("lane")
    bad_lane = pc.fill_null(pc.less(lane, 1), False).to_numpy(zero_copy_only=False)
    if bad_lane.any():
        row = int(np.flatnonzero(bad_lane)[0])
        raise InputError(
            source,
            f"column 'lane' row {row + row_offset}: value {lane[row]} (lanes count from 1; "
            "null = unknown)",
        )
    types = pc.unique(table.column("agent_type")).to_pylist()
    unknown = sorted(set(types) - set(AGENT_TYPES))
    if unknown:
        raise InputError(source, f"column 'agent_type': unknown value(s) {unknown}")

    n = table.num_rows
    if n > 1:
        # Arrow compares the strings; numpy would first make a Python object per row.
        sc = table.column("scene").combine_chunks()
        same_scene = pc.equal(sc.slice(1), sc.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        scene_back = pc.less(sc.slice(1), sc.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        agent = table.column("agent_id").to_numpy()
        frame = table.column("frame").to_numpy()
        t = table.column("t").to_numpy()
        same_agent = same_scene & (agent[1:] == agent[:-1])
        order_bad = (~same_scene & scene_back) | (same_scene & (agent[1:] < agent[:-1]))

        def where(row):
            return f"agent {agent[row]} in scene '{sc[row].as_py()}'"

        if order_bad.any():
            row = int(np.flatnonzero(order_bad)[0]) + 1
            raise InputError(
                source, f"row {row + row_offset}: rows are not sorted by (scene, agent_id, frame)"
            )
        dup = same_agent & (frame[1:] == frame[:-1])
        if dup.any():
            row = int(np.flatnonzero(dup)[0]) + 1
            raise InputError(
                source,
                f"column 'frame' row {row + row_offset}: duplicate frame {frame[row]} for "
                f"{where(row)}",
            )
        back = same_agent & (frame[1:] < frame[:-1])
        if back.any():
            row = int(np.flatnonzero(back)[0]) + 1
            raise InputError(
                source,
                f"column 'frame' row {row + row_offset}: frame {frame[row]} is not after "
                f"{frame[row - 1]} for {where(row)} (frames must increase)",
            )
        t_back = same_agent & (t[1:] <= t[:-1])
        if t_back.any():
            row = int(np.flatnonzero(t_back)[0]) + 1
            raise InputError(
                source,
                f"column 't' row {row + row_offset}: time {t[row]} s does not increase with "
                f"frame for {where(row)}",
            )
    _check_units(table, source, row_offset)


def _check_units(table: pa.Table, source, row_offset: int = 0) -> None:
    """Refuses sizes and speeds that are implausible for road traffic in metres.

    Sizes: a median width over 3.2 m or length over 20 m (feet); a median car, truck, bus or
    agent of unknown type narrower than 1 m or shorter than 2.5 m (metres read as feet).
    Speeds: any over 90 m/s, or a 99th percentile over 50 m/s (180 km/h; feet or km/h). A
    table whose sizes are the defaults and whose traffic is slow can still be in feet: the
    source's units are the user's declaration (``--units``).
    """
    width_col = table.column("width").to_numpy()
    length_col = table.column("length").to_numpy()
    width, length = float(np.median(width_col)), float(np.median(length_col))
    if width > _MAX_MEDIAN_WIDTH_M or length > _MAX_MEDIAN_LENGTH_M:
        raise InputError(
            source,
            f"column 'width'/'length': median {width:.2f} x {length:.2f} is implausible in "
            "metres (feet? NGSIM files are in feet: use the 'ngsim' reader or --units ft)",
        )
    vehicle = pc.is_in(table.column("agent_type"), pa.array(_VEHICLE_TYPES)).to_numpy(
        zero_copy_only=False
    )
    if vehicle.any():
        v_length = float(np.median(length_col[vehicle]))
        v_width = float(np.median(width_col[vehicle]))
        if v_length < _MIN_MEDIAN_VEHICLE_LENGTH_M or v_width < _MIN_MEDIAN_VEHICLE_WIDTH_M:
            raise InputError(
                source,
                f"column 'width'/'length': median vehicle {v_width:.2f} x {v_length:.2f} m is "
                "implausibly small (metres read as feet? then drop --units ft; pedestrians or "
                "bicycles? give their agent_type)",
            )
    speed = np.hypot(table.column("vx").to_numpy(), table.column("vy").to_numpy())
    if speed.max() > _MAX_SPEED_M_S:
        row = int(np.argmax(speed))
        raise InputError(
            source,
            f"column 'vx'/'vy' row {row + row_offset}: speed {speed[row]:.1f} m/s exceeds "
            f"{_MAX_SPEED_M_S} m/s (wrong units?)",
        )
    p99 = float(np.percentile(speed, 99))
    if p99 > _MAX_P99_SPEED_M_S:
        raise InputError(
            source,
            f"column 'vx'/'vy': 99th-percentile speed {p99:.1f} m/s ({p99 * 3.6:.0f} km/h) is "
            "implausible for road traffic in metres (feet? use the 'ngsim' reader or --units "
            "ft)",
        )


def concat_tracks(tables: list[pa.Table], *, source=None) -> pa.Table:
    """Concatenates track tables from distinct scenes, re-sorts and re-validates."""
    if not tables:
        raise InputError(source, "no tracks to concatenate")
    table = pa.concat_tables(tables).combine_chunks()
    table = table.sort_by(
        [("scene", "ascending"), ("agent_id", "ascending"), ("frame", "ascending")]
    )
    validate_tracks(table, source=source)
    return table


def write_tracks(table: pa.Table, path: str | os.PathLike) -> None:
    """Validates ``table`` and writes it to ``path`` as Parquet, atomically."""
    validate_tracks(table, source=path)
    with atomic_path(path) as tmp:
        # Row groups of 128k rows: what a streaming reader decodes at a time.
        pq.write_table(
            table.replace_schema_metadata(TRACK_SCHEMA.metadata), tmp, row_group_size=1 << 17
        )


def read_tracks(path: str | os.PathLike) -> pa.Table:
    """Reads and validates a track table written by :func:`write_tracks`.

    Raises:
        InputError: the file is missing, not Parquet, or fails :func:`validate_tracks`.
    """
    from cdstraj_jax.data.track_store import open_tracks  # it builds on this module

    pf = open_tracks(path)
    try:
        table = pf.read()
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(path, f"not a readable Parquet file ({e})") from None
    validate_tracks(table, source=path)
    return table


def map_string_ids(ids) -> tuple[np.ndarray, np.ndarray]:
    """Maps string ids to integers in order of first appearance.

    Args:
        ids: array-like of ids (any type; compared as strings).

    Returns:
        ``(int_ids, originals)``: ``int_ids[i]`` is the integer for ``ids[i]`` and
        ``originals[int_ids[i]] == str(ids[i])``.
    """
    arr = ids if isinstance(ids, pa.Array | pa.ChunkedArray) else pa.array(ids)
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if not pa.types.is_string(arr.type):
        arr = pc.cast(arr, pa.string())
    # Arrow's dictionary encoding numbers values in order of first appearance.
    encoded = pc.dictionary_encode(arr)
    ints = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    originals = np.asarray(encoded.dictionary.to_pylist(), dtype=object)
    return ints, originals


def velocity_from_positions(t, x, y, group) -> tuple[np.ndarray, np.ndarray]:
    """Velocities by finite differences within each agent (central inside, one-sided at ends).

    Args:
        t, x, y: ``[rows]`` times (s) and positions (m), sorted by group then time.
        group: ``[rows]`` integer agent key; differences never cross a change of group.

    Returns:
        ``(vx, vy)`` in metres per second; zero for an agent seen in one frame only.
    """
    t, x, y, group = (np.asarray(a) for a in (t, x, y, group))
    n = len(t)
    prev = np.arange(n) - 1
    nxt = np.arange(n) + 1
    prev_ok = np.zeros(n, bool)
    nxt_ok = np.zeros(n, bool)
    prev_ok[1:] = group[1:] == group[:-1]
    nxt_ok[:-1] = group[:-1] == group[1:]
    lo = np.where(prev_ok, prev, np.arange(n))
    hi = np.where(nxt_ok, np.minimum(nxt, n - 1), np.arange(n))
    dt = t[hi] - t[lo]
    safe = np.where(dt > 0, dt, 1.0)
    vx = np.where(dt > 0, (x[hi] - x[lo]) / safe, 0.0)
    vy = np.where(dt > 0, (y[hi] - y[lo]) / safe, 0.0)
    return vx, vy


def partial_track_summary(table: pa.Table) -> dict:
    """The additive parts of :func:`summarize_tracks` for a table of whole agents."""
    codes = pc.dictionary_encode(table.column("scene").combine_chunks()).indices
    scene = codes.to_numpy(zero_copy_only=False)
    agent = table.column("agent_id").to_numpy()
    t = table.column("t").to_numpy()
    lane_col = table.column("lane")
    lane = np.where(
        lane_col.is_null().to_numpy(False), np.nan, lane_col.fill_null(0).to_numpy()
    ).astype(float)
    new_agent = np.ones(len(agent), bool)
    new_agent[1:] = (scene[1:] != scene[:-1]) | (agent[1:] != agent[:-1])
    starts = np.flatnonzero(new_agent)
    ends = np.append(starts[1:], len(agent)) - 1
    durations = t[ends] - t[starts]
    changed = np.zeros(len(agent), bool)
    changed[1:] = ~new_agent[1:] & np.isfinite(lane[1:]) & np.isfinite(lane[:-1])
    changed[1:] &= lane[1:] != lane[:-1]
    types = pc.value_counts(table.column("agent_type")).to_pylist()
    return {
        "rows": int(table.num_rows),
        "datasets": set(pc.unique(table.column("dataset")).to_pylist()),
        "scenes": set(pc.unique(table.column("scene")).to_pylist()),
        "agents": int(len(starts)),
        "total_agent_s": float(durations.sum()),
        "max_per_agent_s": float(durations.max()),
        "lane_known": int(np.isfinite(lane).sum()),
        "lane_changes": int(changed.sum()),
        "agents_with_lane_change": int(len(np.unique(np.cumsum(new_agent)[changed]))),
        "agent_types": {d["values"]: int(d["counts"]) for d in types},
    }


def merge_track_summaries(parts: list[dict]) -> dict:
    """:func:`summarize_tracks` from the :func:`partial_track_summary` of disjoint agents."""
    rows = sum(p["rows"] for p in parts)
    agents = sum(p["agents"] for p in parts)
    total = float(sum(p["total_agent_s"] for p in parts))
    types: dict[str, int] = {}
    for p in parts:
        for k, v in p["agent_types"].items():
            types[k] = types.get(k, 0) + v
    return {
        "rows": rows,
        "datasets": sorted(set().union(*(p["datasets"] for p in parts))),
        "scenes": len(set().union(*(p["scenes"] for p in parts))),
        "agents": agents,
        "duration_s": {
            "total_agent_s": total,
            "mean_per_agent_s": total / max(agents, 1),
            "max_per_agent_s": max(p["max_per_agent_s"] for p in parts),
        },
        "lane_known_fraction": sum(p["lane_known"] for p in parts) / max(rows, 1),
        "lane_changes": sum(p["lane_changes"] for p in parts),
        "agents_with_lane_change": sum(p["agents_with_lane_change"] for p in parts),
        "agent_types": dict(sorted(types.items(), key=lambda kv: -kv[1])),
    }


def summarize_tracks(table: pa.Table) -> dict:
    """A summary of a track table: scenes, agents, rows, duration, lane changes, agent types."""
    return merge_track_summaries([partial_track_summary(table)])
