"""NGSIM US-101 / I-80 vehicle trajectories into the track table.

Inputs, one file per path:

* the original ``trajectories-0750am-0805am.txt`` files: whitespace-separated, no header, the
  18 columns of :data:`COLUMNS` in that order;
* the data.transportation.gov CSV export: comma-separated with a header row, possibly with
  extra columns (``O_Zone``, ``D_Zone``, ``Int_ID``, ``Section_ID``, ``Direction``,
  ``Movement``, ``Location``) in any order. Column names are matched case-insensitively
  (``v_Length``/``v_length``, ``Preceeding``/``Preceding``).

A whitespace file with a header row, or a comma file without one, is read too (a header is
recognised by a non-numeric first field).

Conversion (``units="ft"``, the NGSIM unit; ``units="m"`` for files already in metres):

==========  ======================  =============================================================
table       from                    how
==========  ======================  =============================================================
x           Local_Y                 ``0.3048 * Local_Y`` m: longitudinal, in the driving direction
y           Local_X                 ``-0.3048 * Local_X`` m: Local_X is the lateral distance from
                                    the left edge of the section, so ``y`` points left and the
                                    frame is right-handed with ``x`` forward
t           Frame_ID                ``Frame_ID / 10`` s: seconds since frame 0 of the recording
frame       Frame_ID                verbatim
vx, vy      positions               centred differences of (x, y) over ``±velocity_window``
                                    frames within each vehicle (default 5: a 1 s span, which
                                    smooths the noisy NGSIM positions); one-sided near the ends of
                                    a track. ``v_Vel`` (a scalar speed) and ``v_Acc`` are not used.
heading     vx, vy                  ``atan2(vy, vx)``; held through stops (speed < 0.2 m/s), 0
                                    (straight down the road) for a vehicle that never moves
lane        Lane_ID                 verbatim: 1 = leftmost lane, numbered to the right (US-101
                                    1-5 main lanes, 6 auxiliary, 7 on-ramp, 8 off-ramp; I-80 1-6,
                                    7 on-ramp); values <= 0 become null (unknown)
length      v_length                ``0.3048 * v_length`` m
width       v_Width                 ``0.3048 * v_Width`` m
agent_type  v_Class                 1 motorcycle, 2 car, 3 truck; other codes ``"unknown"``
agent_id    Vehicle_ID              verbatim (``source_id`` is its text)
scene       file stem               the stem; with a ``Location`` column, ``<stem>_<Location>``,
                                    and if one location holds several recordings (Frame_ID
                                    restarting, told apart by ``Global_Time - 100 * Frame_ID``,
                                    the epoch of frame 0) ``<stem>_<Location>_<start UTC>``,
                                    e.g. ``..._us-101_20050615T145000Z``
dataset     -                       ``"ngsim"``
==========  ======================  =============================================================

Duplicate rows: rows identical in every column are dropped (the public files contain some);
the number is logged and stored in the table's schema metadata under
``cdstraj.duplicates_dropped`` (see :func:`duplicates_dropped`). Two *different* rows with the
same (Vehicle_ID, Frame_ID) in one scene raise an :class:`InputError` naming both lines.

Unit sanity: the median ``v_Width`` of a file is about 6 ft (1.8 m). A median below 4 in a
file read as feet, or above 4 in one read as metres, raises an :class:`InputError`.
"""

from __future__ import annotations

import logging
import os
import re
import time
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cdstraj_jax.data.formats.kinematics import (
    heading_from_velocity,
    windowed_velocity,
)
from cdstraj_jax.data.formats.text import (
    FEET,
    RowLocator,
    check_final_line,
    check_option,
    duplicate_error,
    first_line,
    header_names,
    is_number,
    line_stats,
    number_option,
    numeric_column,
    read_csv,
)
from cdstraj_jax.data.formats.tracks_columns import sorted_codes
from cdstraj_jax.data.schema import concat_tracks, make_track_table
from cdstraj_jax.errors import InputError

log = logging.getLogger(__name__)

COLUMNS = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
"""The 18 columns of the original NGSIM trajectory files, in file order."""

REQUIRED = ("Vehicle_ID", "Frame_ID", "Local_X", "Local_Y", "v_length", "v_Width", "v_Class")
_INTEGER = ("Vehicle_ID", "Frame_ID", "v_Class", "Lane_ID")
_SPELLINGS = {"preceeding": "Preceding"}
CLASSES = {1: "motorcycle", 2: "car", 3: "truck"}
"""NGSIM ``v_Class`` codes."""

FRAME_S = 0.1
"""Seconds per NGSIM frame (10 Hz)."""

WIDTH_SPLIT = 4.0
"""Median v_Width above this is feet, below is metres (cars are ~6 ft = ~1.8 m wide)."""

RECORDING_GAP_MS = 60_000
"""Frame-0 epochs further apart than this (ms) are different recordings."""

METADATA_KEY = b"cdstraj.duplicates_dropped"

_LOADTXT_CONVERT = re.compile(r"could not convert string '(.*)' to \w+ at row (\d+), column (\d+)")


def _canonical(name: str) -> str:
    key = name.strip().lower()
    for column in COLUMNS:
        if column.lower() == key:
            return column
    return _SPELLINGS.get(key, "Location" if key == "location" else name.strip())


class _Raw:
    """One file's columns: ``cols`` (canonical name -> array), all columns for comparisons."""

    def __init__(self, path, names, get, all_columns, locate, n):
        self.path = path
        self.names = names  # as the file names them
        self.get = get  # canonical name -> raw column (numpy or pyarrow)
        self.all_columns = all_columns  # [(name, numpy array | pyarrow ChunkedArray)]
        self.locate = locate
        self.n = n


def _load(path: str) -> _Raw:
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    line, skipped = first_line(path)
    comma = "," in line
    tokens = header_names(line, ",", path) if comma else line.split()
    header = not is_number(tokens[0])
    names = tokens if header else list(COLUMNS)
    if not header and len(tokens) != len(COLUMNS):
        raise InputError(
            path,
            f"line {skipped + 1}: {len(tokens)} fields, expected the {len(COLUMNS)} NGSIM "
            f"columns ({', '.join(COLUMNS)}) or a header row",
        )
    canon = {_canonical(n): n for n in names}
    missing = [c for c in REQUIRED if c not in canon]
    if missing:
        raise InputError(
            path, f"missing NGSIM column(s) {missing}; the file has columns {list(names)}"
        )
    if comma:
        numeric = [canon[c] for c in (*REQUIRED, "Lane_ID", "Global_Time") if c in canon]
        strings = [canon["Location"]] if "Location" in canon else []
        table, locate = read_csv(
            path,
            delimiter=",",
            numeric=numeric,
            strings=strings,
            column_names=None if header else names,
        )

        def get(c):
            return table.column(canon[c])

        all_columns = [(name, table.column(name)) for name in table.column_names]
        return _Raw(path, names, get, all_columns, locate, table.num_rows)
    locate = RowLocator(path, "ws", header_lines=int(header))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            arr = np.loadtxt(
                path, comments=None, ndmin=2, skiprows=skipped + int(header), dtype=np.float64
            )
    except ValueError as e:
        _diagnose_loadtxt(path, e, names, locate)
        raise AssertionError("unreachable") from e
    if arr.shape[0] == 0:
        raise InputError(path, "no data rows (the file has only a header)")
    if arr.shape[1] != len(names):
        raise InputError(
            path, f"line {locate.line(0)}: {arr.shape[1]} fields, expected {len(names)}"
        )
    check_final_line(path, delimiter=None)
    index = {n: j for j, n in enumerate(names)}

    def get(c):
        return arr[:, index[canon[c]]]

    all_columns = [(name, arr[:, j]) for j, name in enumerate(names)]
    return _Raw(path, names, get, all_columns, locate, arr.shape[0])


def _diagnose_loadtxt(path, error, names, locate):
    message = str(error)
    match = _LOADTXT_CONVERT.search(message)
    if match:
        value, row, col = match.group(1), int(match.group(2)), int(match.group(3))
        name = names[col - 1] if 0 < col <= len(names) else f"#{col}"
        raise InputError(
            path, f"column '{name}' {locate(row)}: value {value!r} is not a number"
        ) from None
    with open(path, "rb") as f:
        nonempty, fields = line_stats(f.read(), whitespace=True)
    lines = np.flatnonzero(nonempty)[locate.header_lines :]
    bad = lines[fields[lines] != len(names)]
    if len(bad):
        line = int(bad[0])
        raise InputError(
            path,
            f"line {line + 1}: {fields[line]} fields, expected {len(names)} (truncated or "
            "malformed line)",
        ) from None
    raise InputError(path, f"not a readable NGSIM text file ({message})") from None


def _rows_equal(all_columns, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(equal, first_diff)``: whether rows ``a[i]`` and ``b[i]`` agree in every column."""
    equal = np.ones(len(a), bool)
    first_diff = np.full(len(a), -1)
    for j, (_, col) in enumerate(all_columns):
        if isinstance(col, np.ndarray):
            va, vb = col[a], col[b]
            eq = (va == vb) | (np.isnan(va) & np.isnan(vb))
        elif pa.types.is_null(col.type):
            eq = np.ones(len(a), bool)
        else:
            ca, cb = col.take(pa.array(a)), col.take(pa.array(b))
            eq = pc.fill_null(pc.equal(ca, cb), False).to_numpy(zero_copy_only=False)
            eq = eq | (ca.is_null().to_numpy(False) & cb.is_null().to_numpy(False))
        first_diff[(first_diff < 0) & ~eq] = j
        equal &= eq
    return equal, first_diff


def _value(col, row: int):
    value = col[row] if isinstance(col, np.ndarray) else col[row].as_py()
    return f"{value:g}" if isinstance(value, float) else repr(value)


def _scenes(raw: _Raw, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(names, code)``: sorted scene names and each row's index into them."""
    stem = Path(raw.path).stem
    present = {_canonical(n) for n in raw.names}
    if "Location" not in present:
        return np.array([stem]), np.zeros(raw.n, np.int64)
    loc_col = raw.get("Location")
    if loc_col.null_count:
        row = int(np.flatnonzero(loc_col.is_null().to_numpy(False))[0])
        raise InputError(raw.path, f"column 'Location' {raw.locate(row)}: missing value")
    loc_names, loc_code = sorted_codes(pc.utf8_trim_whitespace(loc_col))
    recording = np.zeros(raw.n, np.int64)
    labels = {}
    gtime = None
    if "Global_Time" in present:
        name = next(n for n in raw.names if _canonical(n) == "Global_Time")
        gtime = numeric_column(raw.get("Global_Time"), raw.path, name, raw.locate)
    for k, loc in enumerate(loc_names):
        rows = np.flatnonzero(loc_code == k)
        if gtime is None:
            labels[(k, 0)] = f"{stem}_{loc}"
            continue
        origin = gtime[rows] - 1000.0 * FRAME_S * frame[rows]
        uniq, inverse = np.unique(origin, return_inverse=True)
        cluster = np.concatenate(([0], np.cumsum(np.diff(uniq) > RECORDING_GAP_MS)))[inverse]
        recording[rows] = cluster
        n_rec = int(cluster.max()) + 1
        for r in range(n_rec):
            if n_rec == 1:
                labels[(k, r)] = f"{stem}_{loc}"
            else:
                start = float(gtime[rows[cluster == r]].min()) / 1000.0
                stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start))
                labels[(k, r)] = f"{stem}_{loc}_{stamp}"
    keys = sorted(labels, key=labels.get)
    names = np.array([labels[key] for key in keys])
    lookup = np.zeros((len(loc_names), int(recording.max()) + 1), np.int64)
    for i, (k, r) in enumerate(keys):
        lookup[k, r] = i
    return names, lookup[loc_code, recording]


def _read_one(path: str, units: str, velocity_window: int, min_heading_speed: float):
    return _convert(_load(path), path, units, velocity_window, min_heading_speed)


def _convert(raw: _Raw, path: str, units: str, velocity_window: int, min_heading_speed: float):
    """``(table, duplicates dropped)`` of a file's (or a block's) rows."""
    canon = {_canonical(n): n for n in raw.names}

    def num(c, **kw):
        return numeric_column(raw.get(c), path, canon[c], raw.locate, **kw)

    vid = num("Vehicle_ID", integer=True).astype(np.int64)
    frame = num("Frame_ID", integer=True).astype(np.int64)
    scene_names, scene_code = _scenes(raw, frame)

    order = np.lexsort((frame, vid, scene_code))
    s_scene, s_vid, s_frame = scene_code[order], vid[order], frame[order]
    same_key = (s_scene[1:] == s_scene[:-1]) & (s_vid[1:] == s_vid[:-1])
    same_key &= s_frame[1:] == s_frame[:-1]
    keep = np.ones(raw.n, bool)
    dropped = 0
    if same_key.any():
        pos = np.flatnonzero(same_key)
        a, b = order[pos], order[pos + 1]
        equal, first_diff = _rows_equal(raw.all_columns, a, b)
        if not equal.all():
            i = int(np.flatnonzero(~equal)[0])
            name, col = raw.all_columns[first_diff[i]]
            lo, hi = sorted((int(a[i]), int(b[i])))
            raise duplicate_error(
                path,
                raw.locate,
                lo,
                hi,
                f"same Vehicle_ID {vid[lo]} and Frame_ID {frame[lo]} but column '{name}' "
                f"differs ({_value(col, lo)} vs {_value(col, hi)})",
            )
        keep[pos + 1] = False
        dropped = int(len(pos))
        log.warning("%s: dropped %d exact duplicate row(s)", path, dropped)
    order = order[keep]

    width_raw = num("v_Width")[order]
    median_width = float(np.median(width_raw))
    if units == "ft" and median_width < WIDTH_SPLIT:
        raise InputError(
            path,
            f"column '{canon['v_Width']}': median {median_width:.2f} looks like metres, not "
            "feet (NGSIM cars are ~6 ft wide); pass units='m' for a metric file",
        )
    if units == "m" and median_width > WIDTH_SPLIT:
        raise InputError(
            path,
            f"column '{canon['v_Width']}': median {median_width:.2f} looks like feet, not "
            "metres (cars are ~1.8 m wide); the NGSIM files are in feet: use units='ft'",
        )
    scale = FEET if units == "ft" else 1.0
    vid, frame, scene_code = vid[order], frame[order], scene_code[order]
    x = num("Local_Y")[order] * scale
    y = -num("Local_X")[order] * scale
    t = frame / 10.0
    new_group = np.ones(len(order), bool)
    new_group[1:] = (scene_code[1:] != scene_code[:-1]) | (vid[1:] != vid[:-1])
    vx, vy = windowed_velocity(t, x, y, new_group, velocity_window)
    heading = heading_from_velocity(vx, vy, new_group, min_speed=min_heading_speed)
    if "Lane_ID" in canon:
        lane = num("Lane_ID", integer=True)[order]
        lane = np.where(lane > 0, lane, np.nan)
    else:
        lane = np.full(len(order), np.nan)
    cls = num("v_Class", integer=True)[order].astype(np.int64)
    agent_type = np.full(len(order), "unknown", dtype=object)
    for code, name in CLASSES.items():
        agent_type[cls == code] = name
    odd = np.unique(cls[~np.isin(cls, list(CLASSES))])
    if len(odd):
        log.warning("%s: column 'v_Class': code(s) %s read as 'unknown'", path, odd.tolist())
    table = make_track_table(
        {
            "dataset": "ngsim",
            "scene": scene_names[0] if len(scene_names) == 1 else scene_names[scene_code],
            "agent_id": vid,
            "frame": frame,
            "t": t,
            "x": x,
            "y": y,
            "vx": vx,
            "vy": vy,
            "heading": heading,
            "lane": lane,
            "length": num("v_length")[order] * scale,
            "width": width_raw * scale,
            "agent_type": agent_type.astype(str),
        },
        source=path,
    )
    return table, dropped


def options(units, velocity_window, min_heading_speed) -> dict:
    """The reader's options, checked and normalised (:func:`read`'s arguments)."""
    check_option("units", units, ("ft", "m"))
    return {
        "units": units,
        "velocity_window": number_option(
            "velocity_window", velocity_window, integer=True, minimum=1, strict=False
        ),
        "min_heading_speed": number_option("min_heading_speed", min_heading_speed, strict=False),
    }


def duplicates_dropped(table: pa.Table) -> int:
    """How many exact duplicate rows :func:`read` dropped (0 if not recorded)."""
    return int((table.schema.metadata or {}).get(METADATA_KEY, b"0"))


def read(
    paths,
    *,
    units: str = "ft",
    velocity_window: int = 5,
    min_heading_speed: float = 0.2,
) -> pa.Table:
    """Reads NGSIM trajectory files into the track table.

    Args:
        paths: one path or a list: raw ``.txt`` (whitespace) or CSV export files.
        units: ``"ft"`` (the NGSIM unit) or ``"m"`` for files already converted to metres
            (positions, lengths and widths; speeds are not read).
        velocity_window: half-width ``k`` (frames) of the centred difference for vx, vy.
        min_heading_speed: m/s below which the heading is held.

    Returns:
        The track table (``dataset="ngsim"``), sorted by (scene, agent_id, frame); its schema
        metadata holds the number of exact duplicate rows dropped.

    Raises:
        InputError: missing columns, non-numeric/non-finite values, truncated lines, two
            different rows for one (vehicle, frame), implausible units, two files giving the
            same scene name.
    """
    paths = [os.fspath(paths)] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not paths:
        raise InputError(None, "no input files")
    opts = options(units, velocity_window, min_heading_speed)
    tables, total, seen = [], 0, {}
    for p in paths:
        table, dropped = _read_one(os.fspath(p), **opts)
        for scene in pc.unique(table.column("scene")).to_pylist():
            if scene in seen:
                raise InputError(
                    p, f"scene '{scene}' also comes from {seen[scene]} (rename one of the files)"
                )
            seen[scene] = os.fspath(p)
        tables.append(table)
        total += dropped
    table = tables[0] if len(tables) == 1 else concat_tracks(tables)
    meta = dict(table.schema.metadata or {})
    meta[METADATA_KEY] = str(total).encode()
    return table.replace_schema_metadata(meta)
