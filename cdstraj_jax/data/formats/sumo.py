"""Reader for SUMO floating car data (``sumo --fcd-output``): XML, CSV and Parquet.

Accepted files (optionally gzip-compressed, ``.gz``):

* XML as SUMO writes it: ``<fcd-export><timestep time=".."><vehicle id=".." x=".." y=".."
  angle=".." type=".." speed=".." pos=".." lane=".." slope=".."/>...``;
* CSV as SUMO writes it for a ``.csv`` output name (and as ``tools/xml/xml2csv.py`` writes it):
  one row per vehicle and time step, columns ``timestep_time;vehicle_id;vehicle_x;...``
  (SUMO 1.28 also writes a row with empty vehicle fields for a time step without vehicles);
* Parquet as SUMO writes it for a ``.parquet`` output name (same column names).

Mapping to the track table (:mod:`cdstraj_jax.data.schema`):

===========  ===============================================================================
column       from
===========  ===============================================================================
dataset      ``"sumo"``
scene        the file name without ``.gz`` and its last suffix (``run1.xml`` -> ``run1``)
agent_id     the vehicle id as an integer, in order of first appearance in the file
source_id    the vehicle id verbatim
frame        ``round((time - offset) / step)``; ``step`` is the most common interval between
             the file's time steps (or the ``step`` option). It must account for at least
             half of the intervals and every time must lie on its grid, else the step is
             "not constant" (an error); gaps of whole steps (``--fcd-output.skip-empty``) are
             fine. ``offset`` is the first time's remainder, 0 for SUMO's own output.
t            ``time``, seconds
heading      ``radians(90 - angle)`` wrapped to [-pi, pi): SUMO's ``angle`` is degrees
             clockwise from north (+y), the track table's heading is counter-clockwise
             from +x
x, y         SUMO's position is the centre of the FRONT bumper; the centre is
             ``(x, y) - length / 2 * (cos heading, sin heading)`` (exact on straight lanes;
             on a curve the error is about ``length**2 / (8 radius)``). ``anchor="centre"``
             keeps the file's positions for FCD that already holds centres.
vx, vy       ``speed * (cos heading, sin heading)`` (``velocity="speed"``, default; with the
             sublane model SUMO's angle includes the lateral motion of a lane change, so
             this points along the path); or central finite differences of the centres
             within each vehicle (``velocity="diff"``)
lane         SUMO's lane id ``<edge>_<index>`` with index 0 = rightmost becomes
             ``lanes_on_edge - index`` (1 = leftmost in the driving direction; ``index + 1``
             in a left-hand network). The lane count of an edge comes from the network
             (``net``) or, without one, is inferred as the largest index seen on that edge in
             the file plus one (wrong where the leftmost lane is never used: pass ``net``).
             A lane ``<param key="cdstraj.lane" value="N"/>`` in the network, or
             ``lane_map={"lane_id": N}``, sets a lane's number explicitly (``None`` = null);
             :mod:`cdstraj_jax.data.simulate` numbers its ramps that way. Internal junction
             lanes (``:junction_...``) get the lane the vehicle came from (forward fill
             within the vehicle; back fill for a vehicle first seen on a junction).
length,      from a ``length``/``width`` column of the FCD when there is one; otherwise per
width        vehicle type: ``lengths``/``widths`` options, then the ``<vType>`` of the
             ``vtypes`` route/additional files, then SUMO 1.28's defaults for the type's
             vClass (and for SUMO's built-in type ids such as ``DEFAULT_VEHTYPE``). A type
             with no known size is an error: FCD does not carry sizes, and the centre
             conversion needs the length.
agent_type   ``agent_types`` option, else from the vType's vClass (passenger/private/taxi/
             ... -> car, truck/trailer -> truck, bus/coach -> bus, motorcycle/moped ->
             motorcycle, bicycle, pedestrian), else guessed from the type id ("truck",
             "lkw", "hgv", "bus", "bike", ...), else ``unknown``.
===========  ===============================================================================

``<person>``/``<container>`` elements are ignored. When ``net``/``vtypes`` are not given and
the XML's header comment (the configuration SUMO records) names a net file / route files that
exist relative to the FCD's directory, they are used (``discover=False`` turns this off).

Speed: SUMO writes one ``<vehicle/>`` per line with the same attributes in the same order, so
the XML path parses its lines with :mod:`pyarrow.csv` using ``"`` as the delimiter (the values
are the odd fields), in blocks of 32 MiB, and checks that every row has the same markup; a
file that is not that regular (attributes that vary, several tags on a line, entities,
comments holding ``<vehicle``) goes to a streaming expat parser instead, which also words the
errors for a broken file. CSV and Parquet go straight to pyarrow. Measured on 2 busy cores:
about 0.4 M rows per CPU-second for XML end to end (0.75 M for the parse alone), 0.7 M for
CSV, 0.15 M for the expat fallback.

Memory: :func:`read` holds a whole file. :func:`read_pieces` (what ``cdstraj convert``
uses) streams a file of more than 64 MiB: it spills the rows to a temporary directory in
compact runs sorted by vehicle and converts them in pieces of whole vehicles, the same rows
(:mod:`.sumo_stream`).

The reader is split by concern: :mod:`.sumo_fcd` (file kinds, CSV, Parquet), :mod:`.sumo_xml`
(XML), :mod:`.sumo_net` (vehicle types, networks, lane numbers), :mod:`.sumo_convert` (rows to
the track table), :mod:`.sumo_stream` (long files); this module holds the public API.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

from cdstraj_jax.data.formats import sumo_stream
from cdstraj_jax.data.formats.sumo_convert import (
    DATASET,
    heading_to_sumo_angle,
    read_file,
    sumo_angle_to_heading,
)
from cdstraj_jax.data.formats.sumo_net import (
    BUILTIN_TYPES,
    VCLASS_AGENT_TYPE,
    VCLASS_SIZES,
    _lane_number,
)
from cdstraj_jax.data.schema import AGENT_TYPES, concat_tracks
from cdstraj_jax.errors import InputError

__all__ = [
    "BUILTIN_TYPES",
    "DATASET",
    "VCLASS_AGENT_TYPE",
    "VCLASS_SIZES",
    "heading_to_sumo_angle",
    "read",
    "read_file",
    "read_pieces",
    "scene_name",
    "sumo_angle_to_heading",
]

# --------------------------------------------------------------------------------------------
# Public API


def read(
    paths,
    *,
    net: str | os.PathLike | None = None,
    vtypes=None,
    lengths=None,
    widths=None,
    agent_types=None,
    lane_map=None,
    step: float | str | None = None,
    velocity: str = "speed",
    anchor: str = "front",
    discover: bool | str = True,
    **unknown,
) -> pa.Table:
    """Reads SUMO FCD files (XML, CSV or Parquet; ``.gz`` too) into one track table.

    Args:
        paths: FCD file paths; each file is one scene named by its stem.
        net: a SUMO network (``.net.xml``) for lane counts, left-hand traffic and lanes'
            ``cdstraj.lane`` params.
        vtypes: route/additional file path(s) (list, or a comma-separated string) whose
            ``<vType>`` elements give lengths, widths and vClasses.
        lengths: ``{type_id: metres}`` (or ``"car=4.5,truck=12"``); overrides ``vtypes``.
        widths: ``{type_id: metres}``; overrides ``vtypes``.
        agent_types: ``{type_id: agent_type}``; overrides the vClass mapping.
        lane_map: ``{sumo_lane_id: lane_number or None}``; overrides everything else.
        step: the time step, seconds; inferred from the file when omitted.
        velocity: ``"speed"`` (speed along the heading) or ``"diff"`` (finite differences).
        anchor: ``"front"`` (SUMO: front bumper, converted to the centre) or ``"centre"``.
        discover: use the net/route files named in the XML header when not given.

    Returns:
        A validated track table (:data:`cdstraj_jax.data.schema.TRACK_SCHEMA`).

    Raises:
        InputError: a missing/empty/truncated file, a missing attribute or column, a value
            that is not a number, a non-constant time step, a vehicle type of unknown size.
    """
    _check_unknown(unknown)
    paths = _paths(paths)
    opts = _options(**_named(locals()))
    return _concat([read_file(p, opts, scene=s) for p, s in _scenes(paths)], paths)


def read_pieces(paths, **options) -> Iterator[pa.Table]:
    """Yields the table of :func:`read` in pieces: each file's whole vehicles, file by file.

    Takes :func:`read`'s arguments. A file larger than
    :data:`cdstraj_jax.data.formats.sumo_stream.STREAM_BYTES` is streamed
    (:mod:`.sumo_stream`), so memory holds a piece of it, not all of it; the pieces hold the
    rows of :func:`read`'s table, in its order, and its errors are :func:`read`'s.
    """
    _check_unknown({k: v for k, v in options.items() if k not in _OPTION_NAMES})
    paths = _paths(paths)
    opts = _options(**options)
    for path, scene in _scenes(paths):
        yield from sumo_stream.read_pieces(path, opts, scene=scene)


_OPTION_NAMES = (
    "net", "vtypes", "lengths", "widths", "agent_types", "lane_map", "step", "velocity",
    "anchor", "discover",
)  # fmt: skip


def _named(names: dict) -> dict:
    return {k: names[k] for k in _OPTION_NAMES}


def _check_unknown(unknown: dict) -> None:
    if unknown:
        raise InputError(
            None,
            f"unknown option(s) for the sumo reader: {sorted(unknown)} (known: net, vtypes, "
            "lengths, widths, agent_types, lane_map, step, velocity, anchor, discover)",
        )


def _options(
    *,
    net=None,
    vtypes=None,
    lengths=None,
    widths=None,
    agent_types=None,
    lane_map=None,
    step=None,
    velocity="speed",
    anchor="front",
    discover=True,
):
    """The parsed options (:class:`_Options`), as :func:`read` takes them."""
    return _Options(
        net=Path(net) if net else None,
        vtypes=[Path(p) for p in _as_list(vtypes)],
        lengths=_mapping(lengths, "lengths", float),
        widths=_mapping(widths, "widths", float),
        agent_types=_mapping(agent_types, "agent_types", _agent_type),
        lane_map=_mapping(lane_map, "lane_map", _lane_number),
        step=_positive(step, "step"),
        velocity=_choice(velocity, "velocity", ("speed", "diff")),
        anchor=_choice(anchor, "anchor", ("front", "centre", "center")),
        discover=_boolean(discover, "discover"),
    )


def _paths(paths) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError(None, "sumo reader: no input files")
    return paths


def _scenes(paths: list[Path]) -> Iterator[tuple[Path, str]]:
    """``(path, scene)`` of each file; two files of one scene name are an error."""
    scenes: dict[str, Path] = {}
    for path in paths:
        scene = scene_name(path)
        if scene in scenes:
            raise InputError(
                path, f"scene name '{scene}' is also the name of {scenes[scene]} (rename one)"
            )
        scenes[scene] = path
        yield path, scene


def _concat(tables: list[pa.Table], paths: list[Path]) -> pa.Table:
    if len(tables) == 1:
        return tables[0]
    return concat_tracks(tables, source=paths[0].parent)


def scene_name(path: str | os.PathLike) -> str:
    """The scene name of an FCD file: its name without ``.gz`` and its last suffix."""
    name = Path(path).name
    if name.lower().endswith(".gz"):
        name = name[:-3]
    return Path(name).stem


# --------------------------------------------------------------------------------------------
# Options


@dataclasses.dataclass
class _Options:
    net: Path | None = None
    vtypes: list = dataclasses.field(default_factory=list)
    lengths: dict = dataclasses.field(default_factory=dict)
    widths: dict = dataclasses.field(default_factory=dict)
    agent_types: dict = dataclasses.field(default_factory=dict)
    lane_map: dict = dataclasses.field(default_factory=dict)
    step: float | None = None
    velocity: str = "speed"
    anchor: str = "front"
    discover: bool = True


def _as_list(value) -> list:
    """Paths from None, one path, a comma-separated string or an iterable of paths."""
    if value is None:
        return []
    if isinstance(value, str):
        return [p.strip() for p in value.split(",") if p.strip()]
    if isinstance(value, os.PathLike):
        return [value]
    return list(value)


def _mapping(value, name: str, cast) -> dict:
    if value is None:
        return {}
    if isinstance(value, str):
        items = []
        for part in value.split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise InputError(None, f"sumo option {name}: '{part}' is not key=value")
            k, v = part.split("=", 1)
            items.append((k.strip(), v.strip()))
    else:
        items = list(dict(value).items())
    out = {}
    for k, v in items:
        try:
            out[str(k)] = cast(v)
        except (TypeError, ValueError):
            raise InputError(None, f"sumo option {name}: bad value {v!r} for '{k}'") from None
    if cast is float and any(not (np.isfinite(v) and v > 0) for v in out.values()):
        raise InputError(None, f"sumo option {name}: values must be positive metres")
    return out


def _agent_type(v):
    if v not in AGENT_TYPES:
        raise ValueError(v)
    return v


def _positive(v, name):
    if v is None:
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise InputError(None, f"sumo option {name}: {v!r} is not a number") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(None, f"sumo option {name}: {v} must be > 0")
    return v


def _choice(v, name, choices):
    if v not in choices:
        raise InputError(None, f"sumo option {name}: {v!r} is not one of {choices}")
    return v


def _boolean(v, name):
    if isinstance(v, bool):
        return v
    if str(v).lower() in ("1", "true", "yes"):
        return True
    if str(v).lower() in ("0", "false", "no"):
        return False
    raise InputError(None, f"sumo option {name}: {v!r} is not a boolean")
