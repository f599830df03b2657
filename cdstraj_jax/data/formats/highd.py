"""highD recordings into the track table.

A recording is three comma-separated files sharing a prefix ``XX``: ``XX_tracks.csv`` (one row
per vehicle per frame), ``XX_tracksMeta.csv`` (one row per vehicle) and
``XX_recordingMeta.csv`` (one row). Any of the three paths identifies the recording; a
directory means every ``*_tracks.csv`` recording in it.

Columns used:

* tracks: ``frame, id, x, y, width, height, xVelocity, yVelocity, laneId``;
* tracksMeta: ``id, class, drivingDirection``;
* recordingMeta: ``frameRate, upperLaneMarkings, lowerLaneMarkings``.

highD's frame is the image's: metres, ``x`` to the right, ``y`` *down*, ``(x, y)`` the top-left
corner of the bounding box, ``width`` its extent along x (the vehicle's length), ``height``
along y (the vehicle's width). Vehicles with ``drivingDirection`` 1 use the upper half of the
road and drive towards -x, those with 2 the lower half towards +x.

Conversion (all metres and seconds already):

==========  ===========================================================================
table       how
==========  ===========================================================================
x           ``x + width / 2`` (box centre)
y           ``-(y + height / 2)``: the centre with y flipped to point *up*, making the frame
            right-handed (x right, y up, headings counter-clockwise)
vx, vy      ``xVelocity``, ``-yVelocity``
heading     ``atan2(vy, vx)``: about 0 for direction 2, about pi for direction 1 (held
            through a stop, below 0.2 m/s, and 0 / pi if a vehicle never moves)
t, frame    ``frame / frameRate`` s (seconds since frame 0 of the recording), ``frame``
length      ``width``; ``width`` is ``height``
lane        per direction, 1 = leftmost lane *in the vehicle's driving direction* (next to
            the median: Germany drives on the right), see below
agent_type  tracksMeta ``class``: ``Car`` -> car, ``Truck`` -> truck (also ``Bus``,
            ``Motorcycle``, ... if present); anything else raises
agent_id    ``id``
scene       the tracks file stem, e.g. ``01_tracks``
dataset     ``"highd"``
==========  ===========================================================================

"The two driving directions made consistent" means: coordinates stay in the road's own frame
(no mirroring, so the two carriageways keep their real relative position and vehicles of both
directions can interact in one scene), and the *meaning* of every field is the same for both
directions: velocity and heading point where the vehicle drives (direction 1 has
``vx < 0``, heading ~ pi), and ``lane`` counts from the vehicle's own left. highD numbers
``laneId`` across the whole image from the top: with ``nU = len(upperLaneMarkings) - 1`` upper
lanes and ``nL`` lower ones, the upper lanes are ``laneId`` 2..nU+1 (top to bottom) and the
lower ones nU+3..nU+nL+2. A direction-1 vehicle faces -x, so its left is the image's bottom (the
median): ``lane = nU + 2 - laneId``. A direction-2 vehicle faces +x, its left is the image's top
(the median): ``lane = laneId - nU - 2``. A ``laneId`` outside its direction's range gives a null
lane (logged).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cdstraj_jax.data.formats.kinematics import heading_from_velocity
from cdstraj_jax.data.formats.text import (
    duplicate_error,
    first_line,
    header_names,
    number_option,
    numeric_column,
    read_csv,
)
from cdstraj_jax.data.schema import AGENT_TYPES, concat_tracks, make_track_table
from cdstraj_jax.errors import InputError

log = logging.getLogger(__name__)

_NAME = re.compile(r"^(?P<prefix>.+)_(?P<kind>tracks|tracksMeta|recordingMeta)\.csv$")
KINDS = ("tracks", "tracksMeta", "recordingMeta")

TRACK_COLUMNS = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "laneId")
META_COLUMNS = ("id", "class", "drivingDirection")
RECORDING_COLUMNS = ("frameRate", "upperLaneMarkings", "lowerLaneMarkings")


def recording_files(path) -> list[dict[str, str]]:
    """The recordings a path names: ``[{"tracks": p, "tracksMeta": p, "recordingMeta": p}]``.

    Args:
        path: any of a recording's three files, or a directory (every ``*_tracks.csv`` in it).

    Raises:
        InputError: no such path, a name not of the form ``XX_<kind>.csv``, a missing sibling.
    """
    path = Path(path)
    if path.is_dir():
        prefixes = sorted(
            m.group("prefix")
            for p in path.iterdir()
            if (m := _NAME.match(p.name)) and m.group("kind") == "tracks"
        )
        if not prefixes:
            raise InputError(path, "no highD recording (XX_tracks.csv) in this directory")
        folder = path
    else:
        if not path.exists():
            raise InputError(path, "no such file")
        m = _NAME.match(path.name)
        if not m:
            raise InputError(
                path,
                "not a highD file name (expected XX_tracks.csv, XX_tracksMeta.csv or "
                "XX_recordingMeta.csv)",
            )
        prefixes, folder = [m.group("prefix")], path.parent
    out = []
    for prefix in prefixes:
        files = {kind: str(folder / f"{prefix}_{kind}.csv") for kind in KINDS}
        for kind, p in files.items():
            if not os.path.exists(p):
                raise InputError(p, f"missing: recording '{prefix}' needs its {kind} file")
        out.append(files)
    return out


def _require(path, names, required):
    missing = [c for c in required if c not in names]
    if missing:
        raise InputError(path, f"missing column(s) {missing}; the file has columns {names}")


def _markings(text, path, column, locate) -> np.ndarray:
    """Parses ``"8.51;12.59;16.43"`` into increasing floats (metres, image y)."""
    try:
        values = np.array([float(v) for v in str(text).split(";") if v.strip()], np.float64)
    except ValueError:
        values = np.zeros(0)
        ok = False
    else:
        ok = len(values) >= 2 and np.isfinite(values).all() and (np.diff(values) > 0).all()
    if not ok:
        raise InputError(
            path,
            f"column '{column}' {locate(0)}: value {text!r} is not an increasing ';'-separated "
            "list of at least two lane-marking positions",
        )
    return values


def _read_recording(files: dict[str, str], min_heading_speed: float) -> pa.Table:
    rec_path, meta_path, tracks_path = files["recordingMeta"], files["tracksMeta"], files["tracks"]

    names = header_names(first_line(rec_path)[0], ",", rec_path)
    _require(rec_path, names, RECORDING_COLUMNS)
    rec, rec_loc = read_csv(
        rec_path,
        numeric=["frameRate"],
        strings=["upperLaneMarkings", "lowerLaneMarkings"],
        columns=list(RECORDING_COLUMNS),
    )
    rate = numeric_column(rec.column("frameRate"), rec_path, "frameRate", rec_loc)[0]
    if rate <= 0:
        raise InputError(rec_path, f"column 'frameRate' {rec_loc(0)}: value {rate} is not > 0")
    upper, lower = (
        _markings(rec.column(c)[0].as_py(), rec_path, c, rec_loc)
        for c in ("upperLaneMarkings", "lowerLaneMarkings")
    )
    n_upper, n_lower = len(upper) - 1, len(lower) - 1

    names = header_names(first_line(meta_path)[0], ",", meta_path)
    _require(meta_path, names, META_COLUMNS)
    meta, meta_loc = read_csv(
        meta_path,
        numeric=["id", "drivingDirection"],
        strings=["class"],
        columns=list(META_COLUMNS),
    )
    meta_id = numeric_column(meta.column("id"), meta_path, "id", meta_loc, integer=True)
    direction = numeric_column(
        meta.column("drivingDirection"), meta_path, "drivingDirection", meta_loc, integer=True
    )
    bad = ~np.isin(direction, (1, 2))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(
            meta_path,
            f"column 'drivingDirection' {meta_loc(row)}: value {direction[row]:g} is not 1 "
            "(upper, towards -x) or 2 (lower, towards +x)",
        )
    cls = meta.column("class")
    if cls.null_count:
        row = int(np.flatnonzero(cls.is_null().to_numpy(False))[0])
        raise InputError(meta_path, f"column 'class' {meta_loc(row)}: missing value")
    cls = pc.utf8_lower(pc.utf8_trim_whitespace(cls)).to_numpy(zero_copy_only=False).astype(str)
    bad = ~np.isin(cls, AGENT_TYPES)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(
            meta_path,
            f"column 'class' {meta_loc(row)}: unknown class {meta.column('class')[row].as_py()!r}"
            " (expected Car or Truck)",
        )
    meta_order = np.argsort(meta_id, kind="stable")
    sorted_ids = meta_id[meta_order]
    same = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
    if len(same):
        a, b = sorted((int(meta_order[same[0]]), int(meta_order[same[0] + 1])))
        raise duplicate_error(
            meta_path, meta_loc, a, b, f"column 'id': vehicle {meta_id[a]:g} listed twice"
        )

    names = header_names(first_line(tracks_path)[0], ",", tracks_path)
    _require(tracks_path, names, TRACK_COLUMNS)
    tracks, loc = read_csv(tracks_path, numeric=list(TRACK_COLUMNS), columns=list(TRACK_COLUMNS))

    def num(c, **kw):
        return numeric_column(tracks.column(c), tracks_path, c, loc, **kw)

    vid = num("id", integer=True)
    frame = num("frame", integer=True)
    pos = np.clip(np.searchsorted(sorted_ids, vid), 0, len(sorted_ids) - 1)
    unknown = sorted_ids[pos] != vid
    if unknown.any():
        row = int(np.flatnonzero(unknown)[0])
        raise InputError(
            tracks_path,
            f"column 'id' {loc(row)}: vehicle {vid[row]:g} is not in {Path(meta_path).name}",
        )
    meta_row = meta_order[pos]

    order = np.lexsort((frame, vid))
    dup = (vid[order][1:] == vid[order][:-1]) & (frame[order][1:] == frame[order][:-1])
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        a, b = sorted((int(order[i]), int(order[i + 1])))
        raise duplicate_error(
            tracks_path,
            loc,
            a,
            b,
            f"columns 'id'/'frame': vehicle {vid[a]:g} appears twice at frame {frame[a]:g}",
        )

    box_len, box_wid = num("width"), num("height")
    for name, values in (("width", box_len), ("height", box_wid)):
        if (values <= 0).any():
            row = int(np.flatnonzero(values <= 0)[0])
            raise InputError(
                tracks_path, f"column '{name}' {loc(row)}: value {values[row]:g} is not > 0 m"
            )
    x = num("x") + box_len / 2
    y = -(num("y") + box_wid / 2)
    vx, vy = num("xVelocity"), 0.0 - num("yVelocity")  # 0.0 - v: no negative zeros
    lane_id = num("laneId", integer=True)
    row_dir = direction[meta_row]
    lane = np.where(row_dir == 1, n_upper + 2 - lane_id, lane_id - n_upper - 2)
    n_dir = np.where(row_dir == 1, n_upper, n_lower)
    outside = (lane < 1) | (lane > n_dir)
    if outside.any():
        log.warning(
            "%s: %d row(s) with a laneId outside their direction's lanes (e.g. %s %s): "
            "lane set to null",
            tracks_path,
            int(outside.sum()),
            loc(int(np.flatnonzero(outside)[0])),
            f"laneId {lane_id[outside][0]:g}",
        )
    lane = np.where(outside, np.nan, lane)

    vid, frame, x, y, vx, vy = (a[order] for a in (vid, frame, x, y, vx, vy))
    new_group = np.ones(len(order), bool)
    new_group[1:] = vid[1:] != vid[:-1]
    default_heading = np.where(row_dir[order] == 1, np.pi, 0.0)
    heading = heading_from_velocity(
        vx, vy, new_group, default=default_heading, min_speed=min_heading_speed
    )
    return make_track_table(
        {
            "dataset": "highd",
            "scene": Path(tracks_path).stem,
            "agent_id": vid.astype(np.int64),
            "frame": frame.astype(np.int64),
            "t": frame / rate,
            "x": x,
            "y": y,
            "vx": vx,
            "vy": vy,
            "heading": heading,
            "lane": lane[order],
            "length": box_len[order],
            "width": box_wid[order],
            "agent_type": cls[meta_row[order]],
        },
        source=tracks_path,
    )


def read(paths, *, min_heading_speed: float = 0.2) -> pa.Table:
    """Reads highD recordings into the track table.

    Args:
        paths: one path or a list; each is one of a recording's three files or a directory.
        min_heading_speed: m/s below which the heading is held.

    Returns:
        The track table (``dataset="highd"``, one scene per recording), sorted by
        (scene, agent_id, frame).

    Raises:
        InputError: missing sibling files or columns, non-numeric/non-finite values, truncated
            lines, vehicles missing from tracksMeta, duplicate (id, frame) rows, bad lane
            markings, frame rate or driving direction.
    """
    paths = [os.fspath(paths)] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not paths:
        raise InputError(None, "no input files")
    min_heading_speed = number_option("min_heading_speed", min_heading_speed, strict=False)
    recordings: dict[str, dict] = {}
    for p in paths:
        for files in recording_files(p):
            recordings.setdefault(os.path.abspath(files["tracks"]), files)
    stems = {}
    for key in recordings:
        stem = Path(key).stem
        if stem in stems:
            raise InputError(key, f"scene '{stem}' also comes from {stems[stem]}")
        stems[stem] = key
    tables = [_read_recording(files, min_heading_speed) for files in recordings.values()]
    return tables[0] if len(tables) == 1 else concat_tracks(tables)
