"""SUMO vehicle types, networks and lane numbers for the FCD reader (:mod:`.sumo`).

Sizes and agent types per vehicle type (``vtypes`` route/additional files, SUMO 1.28's
vClass defaults, guesses from the type id), lane counts and ``cdstraj.lane`` params from a
network file, and the lane number of every SUMO lane id. Everything here is per type or per
lane id, never per row, so it is the same whether a file is read whole or streamed.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cdstraj_jax.data.formats.sumo_fcd import open_fcd
from cdstraj_jax.errors import InputError

# SUMO 1.28's default (length, width) in metres per vClass (queried with TraCI from the
# eclipse-sumo 1.28.0 wheel).
VCLASS_SIZES: dict[str, tuple[float, float]] = {
    "passenger": (5.0, 1.8),
    "private": (5.0, 1.8),
    "taxi": (5.0, 1.8),
    "vip": (5.0, 1.8),
    "army": (5.0, 1.8),
    "authority": (5.0, 1.8),
    "evehicle": (5.0, 1.8),
    "custom1": (5.0, 1.8),
    "custom2": (5.0, 1.8),
    "emergency": (6.5, 2.16),
    "delivery": (6.5, 2.16),
    "truck": (7.1, 2.4),
    "trailer": (16.5, 2.55),
    "bus": (12.0, 2.5),
    "coach": (14.0, 2.6),
    "motorcycle": (2.2, 0.9),
    "moped": (2.1, 0.78),
    "bicycle": (1.6, 0.65),
    "pedestrian": (0.215, 0.478),
    "tram": (22.0, 2.4),
    "rail_urban": (109.5, 3.0),
    "rail": (135.0, 2.84),
    "ship": (17.0, 4.0),
}
VCLASS_AGENT_TYPE: dict[str, str] = {
    **dict.fromkeys(
        (
            "passenger",
            "private",
            "taxi",
            "vip",
            "army",
            "authority",
            "evehicle",
            "emergency",
            "delivery",
            "custom1",
            "custom2",
        ),
        "car",
    ),  # fmt: skip
    "truck": "truck",
    "trailer": "truck",
    "bus": "bus",
    "coach": "bus",
    "motorcycle": "motorcycle",
    "moped": "motorcycle",
    "bicycle": "bicycle",
    "pedestrian": "pedestrian",
}
# SUMO's built-in vehicle type ids and their vClass.
BUILTIN_TYPES = {
    "DEFAULT_VEHTYPE": "passenger",
    "DEFAULT_TAXITYPE": "taxi",
    "DEFAULT_BIKETYPE": "bicycle",
    "DEFAULT_PEDTYPE": "pedestrian",
    "DEFAULT_RAILTYPE": "rail",
}
_TYPE_GUESSES = (
    (re.compile(r"truck|lkw|hgv|lorry|trailer|semi", re.I), "truck"),
    (re.compile(r"bus|coach", re.I), "bus"),
    (re.compile(r"moto|moped|scooter", re.I), "motorcycle"),
    (re.compile(r"bike|bicycle|cycl", re.I), "bicycle"),
    (re.compile(r"(?<![a-z])(ped|walk)", re.I), "pedestrian"),
    (re.compile(r"car|passenger|pkw|vehtype|taxi|sedan|suv|van", re.I), "car"),
)

_LANE_PARAM = "cdstraj.lane"


def _lane_number(v):
    if v is None or (isinstance(v, str) and v.strip().lower() in ("", "none", "null")):
        return None
    n = int(v)
    if n < 1:
        raise ValueError(v)
    return n


def _guess(type_id) -> str:
    if not type_id:
        return "unknown"
    for rx, kind in _TYPE_GUESSES:
        if rx.search(type_id):
            return kind
    return "unknown"


def type_sizes(names, opts, vtypes: dict):
    """Per type name: ``(lengths, widths, agent types)``, NaN where no size is known.

    In order: the ``lengths``/``widths``/``agent_types`` options, the ``<vType>`` of
    ``vtypes``, SUMO's vClass defaults (and built-in type ids), a guess from the type id.
    """
    lengths = np.full(len(names), np.nan)
    widths = np.full(len(names), np.nan)
    kinds = [""] * len(names)
    for i, name in enumerate(names):
        spec = vtypes.get(name, {})
        vclass = spec.get("vClass") or BUILTIN_TYPES.get(name)
        default = VCLASS_SIZES.get(vclass, (np.nan, np.nan)) if vclass else (np.nan, np.nan)
        lengths[i] = opts.lengths.get(name, spec.get("length", default[0]))
        widths[i] = opts.widths.get(name, spec.get("width", default[1]))
        kinds[i] = opts.agent_types.get(name) or VCLASS_AGENT_TYPE.get(vclass) or _guess(name)
    return lengths, widths, kinds


def lane_numbers(names, opts, net, path, label: str, locate) -> np.ndarray:
    """The lane number of each SUMO lane id in ``names`` (NaN = null, -1 = internal).

    ``locate(i)`` words where ``names[i]`` first occurs (``"vehicle 3 (line 7)"``) for the
    error about a malformed lane id or an edge missing from the network ``net``.
    """
    parsed = {}
    inferred: dict[str, int] = {}
    for i, name in enumerate(names):
        if not name or name.startswith(":"):
            continue
        edge, _, idx = name.rpartition("_")
        if not edge or not idx.isdigit():
            raise InputError(
                path, f"column '{label}' {locate(i)}: lane id {name!r} is not '<edge>_<index>'"
            )
        parsed[name] = (edge, int(idx))
        inferred[edge] = max(inferred.get(edge, 0), int(idx) + 1)
    numbers = np.full(len(names), np.nan)
    for i, name in enumerate(names):
        if name in opts.lane_map:
            v = opts.lane_map[name]
            numbers[i] = np.nan if v is None else v
        elif not name:
            numbers[i] = np.nan
        elif name.startswith(":"):
            numbers[i] = -1.0
        elif net is not None and name in net["params"]:
            v = net["params"][name]
            numbers[i] = np.nan if v is None else v
        else:
            edge, idx = parsed[name]
            if net is not None:
                if edge not in net["lanes"]:
                    raise InputError(
                        path,
                        f"column '{label}' {locate(i)}: edge '{edge}' of lane '{name}' is not "
                        f"in the network {net['path']}",
                    )
                count = net["lanes"][edge]
            else:
                count = inferred[edge]
            lefthand = bool(net and net["lefthand"])
            numbers[i] = idx + 1 if lefthand else count - idx
    return numbers


def network_and_vtypes(path: Path, header: dict, opts) -> tuple[dict | None, dict]:
    """The network (:func:`_read_net`) and the ``<vType>`` specs the file is read with: the
    ``net``/``vtypes`` options, else (``discover``) those the XML header names."""
    net = _read_net(opts.net) if opts.net else None
    vtypes = {}
    vtype_files = list(opts.vtypes)
    if opts.discover and header:
        base = path.parent
        if net is None and header.get("net-file"):
            p = _resolve(base, header["net-file"])
            net = _read_net(p) if p is not None else None
        if not vtype_files:
            for key in ("route-files", "additional-files"):
                for name in header.get(key, "").split(","):
                    p = _resolve(base, name.strip()) if name.strip() else None
                    if p is not None:
                        vtype_files.append(p)
    for f in vtype_files:
        vtypes.update(_read_vtypes(Path(f)))
    return net, vtypes


def _resolve(base: Path, name: str) -> Path | None:
    p = Path(name)
    p = p if p.is_absolute() else base / p
    return p if p.is_file() else None


def _read_net(path: Path) -> dict:
    """Lane counts per (non-internal) edge, ``cdstraj.lane`` params and ``lefthand``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such network file")
    lanes: dict[str, int] = {}
    params: dict[str, int | None] = {}
    lefthand = False
    edge = None
    lane = None
    try:
        for event, el in ET.iterparse(open_fcd(path), events=("start", "end")):
            if event == "start":
                if el.tag == "net":
                    lefthand = el.get("lefthand", "false").lower() in ("true", "1")
                elif el.tag == "edge":
                    edge = None if el.get("function") == "internal" else el.get("id")
                    if edge is not None:
                        lanes[edge] = 0
                elif el.tag == "lane" and edge is not None:
                    lanes[edge] += 1
                    lane = el.get("id")
                elif el.tag == "param" and lane is not None and el.get("key") == _LANE_PARAM:
                    try:
                        params[lane] = _lane_number(el.get("value"))
                    except (TypeError, ValueError):
                        raise InputError(
                            path,
                            f"lane '{lane}': param {_LANE_PARAM}={el.get('value')!r} "
                            "is not a lane number >= 1",
                        ) from None
            else:
                if el.tag == "lane":
                    lane = None
                elif el.tag == "edge":
                    edge = None
                    el.clear()
    except ET.ParseError as e:
        raise InputError(path, f"malformed network XML ({e})") from None
    if not lanes:
        raise InputError(path, "no edges: not a SUMO network file")
    return {"lanes": lanes, "params": params, "lefthand": lefthand, "path": path}


def _read_vtypes(path: Path) -> dict:
    """``{type_id: {"length", "width", "vClass"}}`` from a route or additional file."""
    if not path.is_file():
        raise InputError(path, "no such vType (route/additional) file")
    out = {}
    try:
        for _, el in ET.iterparse(open_fcd(path), events=("start",)):
            if el.tag != "vType":
                continue
            spec = {}
            for key in ("length", "width"):
                v = el.get(key)
                if v is not None:
                    try:
                        spec[key] = float(v)
                    except ValueError:
                        raise InputError(
                            path, f"vType '{el.get('id')}': {key}={v!r} is not a number"
                        ) from None
            if el.get("vClass"):
                spec["vClass"] = el.get("vClass")
            else:
                spec["vClass"] = "passenger"
            out[el.get("id")] = spec
    except ET.ParseError as e:
        raise InputError(path, f"malformed XML ({e})") from None
    return out
