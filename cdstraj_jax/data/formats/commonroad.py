"""CommonRoad scenario XML (2018b, 2020a) → track table.

Parsing is done by the well-kept ``commonroad-io`` reader (extra ``commonroad``); this module
only maps its objects to the track table:

* one row per dynamic obstacle per ``timeStepSize`` state (the initial state and every state of
  its trajectory prediction); ``frame`` is CommonRoad's ``time_step`` and ``t = frame * dt``.
* ``x, y`` the state's position (the centre of the obstacle's shape), ``heading`` its
  orientation, ``vx, vy`` its scalar velocity along the orientation.
* ``lane``: the lanelet that contains the position (point in lanelet polygon, with shapely's
  vectorised predicate); where several overlap, the one whose centre line is best aligned with
  the heading. Lanelets are numbered across adjacent same-direction lanelets from the left:
  ``lane = 1 + (number of adj_left hops)``, so 1 is the leftmost lane in the driving direction.
  A position in no lanelet has a null lane.
* the planning problem's ego vehicle is not an obstacle and is not included.
"""

from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing
import os
import xml.etree.ElementTree as ET
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pyarrow as pa

from cdstraj_jax.data.schema import concat_tracks, make_track_table, velocity_from_positions
from cdstraj_jax.errors import InputError

log = logging.getLogger(__name__)

_TYPE_MAP = {
    "car": "car",
    "truck": "truck",
    "bus": "bus",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
    "pedestrian": "pedestrian",
    "priorityVehicle": "car",
    "taxi": "car",
}


def _import_reader():
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError:
        raise InputError(
            None, "the commonroad reader needs commonroad-io: pip install 'cdstraj-jax[commonroad]'"
        ) from None
    return CommonRoadFileReader


def lane_numbers(lanelet_network) -> dict[int, int]:
    """Lane index of every lanelet: 1 + hops to the leftmost same-direction adjacent lanelet."""
    by_id = {ll.lanelet_id: ll for ll in lanelet_network.lanelets}
    lanes = {}
    for lid, ll in by_id.items():
        hops, cur, seen = 0, ll, {lid}
        while cur.adj_left is not None and cur.adj_left_same_direction and cur.adj_left in by_id:
            if cur.adj_left in seen:
                break
            seen.add(cur.adj_left)
            cur = by_id[cur.adj_left]
            hops += 1
        lanes[lid] = hops + 1
    return lanes


def assign_lanes(lanelet_network, x, y, heading) -> np.ndarray:
    """Lane index (1 = leftmost) for each point, -1 outside every lanelet.

    Args:
        lanelet_network: a commonroad-io ``LaneletNetwork``.
        x, y: ``[n]`` positions, metres.
        heading: ``[n]`` yaw, radians.

    Returns:
        ``[n]`` int32 lane index.
    """
    import shapely

    numbers = lane_numbers(lanelet_network)
    best_cost = np.full(len(x), np.inf)
    lane = np.full(len(x), -1, dtype=np.int32)
    for ll in lanelet_network.lanelets:
        inside = shapely.contains_xy(ll.polygon.shapely_object, x, y)
        if not inside.any():
            continue
        idx = np.flatnonzero(inside)
        centre = np.asarray(ll.center_vertices, dtype=np.float64)
        seg = np.diff(centre, axis=0)
        if len(seg) == 0:
            cost = np.zeros(len(idx))
        else:
            mid = 0.5 * (centre[1:] + centre[:-1])
            d2 = (x[idx, None] - mid[None, :, 0]) ** 2 + (y[idx, None] - mid[None, :, 1]) ** 2
            nearest = np.argmin(d2, axis=1)
            direction = np.arctan2(seg[nearest, 1], seg[nearest, 0])
            cost = np.abs(np.angle(np.exp(1j * (heading[idx] - direction))))
        better = cost < best_cost[idx]
        best_cost[idx[better]] = cost[better]
        lane[idx[better]] = numbers[ll.lanelet_id]
    return lane


def initial_states_without(path: str) -> dict[str, set[int]]:
    """The obstacles whose ``initialState`` lacks ``velocity`` or ``orientation``.

    commonroad-io fills both with 0 (``InitialState.fill_with_defaults``), so only the XML can
    tell a missing value from a vehicle standing still facing east.

    Returns:
        ``{"velocity": ids, "orientation": ids}``.
    """
    missing = {"velocity": set(), "orientation": set()}
    for el in ET.parse(path).getroot().iter():
        initial = el.find("initialState")
        if initial is None or el.get("id") is None:
            continue
        for name, ids in missing.items():
            if initial.find(name) is None:
                ids.add(int(el.get("id")))
    return missing


def read_file(path: str) -> pa.Table:
    """Reads one CommonRoad scenario file into a track table."""
    reader_cls = _import_reader()
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    if os.path.getsize(path) == 0:
        raise InputError(path, "file is empty")
    try:
        # commonroad-io prints format-upgrade notices on stdout; they are not ours to show.
        with contextlib.redirect_stdout(io.StringIO()):
            scenario, _ = reader_cls(path).open()
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - any parse failure of the source file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(path, f"not a readable CommonRoad scenario ({msg})") from None
    missing = initial_states_without(path)
    dt = float(scenario.dt)
    if not np.isfinite(dt) or dt <= 0:
        raise InputError(path, f"attribute 'timeStepSize': value {dt} is not > 0")
    cols = {k: [] for k in ("agent_id", "frame", "x", "y", "v", "heading", "length", "width")}
    types = []
    for obs in scenario.dynamic_obstacles:
        states = [obs.initial_state]
        pred = obs.prediction
        if pred is not None and getattr(pred, "trajectory", None) is not None:
            states += list(pred.trajectory.state_list)
        shape = obs.obstacle_shape
        if hasattr(shape, "length"):
            length, width = float(shape.length), float(shape.width)
        elif hasattr(shape, "radius"):
            length = width = 2.0 * float(shape.radius)
        else:
            raise InputError(path, f"obstacle {obs.obstacle_id}: unsupported shape {shape}")
        n = len(states)
        pos = np.array([s.position for s in states], dtype=np.float64).reshape(n, 2)
        cols["agent_id"].append(np.full(n, obs.obstacle_id, dtype=np.int64))
        cols["frame"].append(np.array([s.time_step for s in states], dtype=np.int64))
        cols["x"].append(pos[:, 0])
        cols["y"].append(pos[:, 1])
        cols["v"].append(np.array([getattr(s, "velocity", np.nan) for s in states], dtype=float))
        cols["heading"].append(np.array([getattr(s, "orientation", np.nan) for s in states], float))
        cols["length"].append(np.full(n, length))
        cols["width"].append(np.full(n, width))
        types.append(np.full(n, _TYPE_MAP.get(obs.obstacle_type.value, "unknown"), dtype=object))
    if not types:
        raise InputError(path, "scenario has no dynamic obstacles")
    c = {k: np.concatenate(v) for k, v in cols.items()}
    first = np.r_[True, c["agent_id"][1:] != c["agent_id"][:-1]]
    for name, key in (("velocity", "v"), ("orientation", "heading")):
        c[key][first & np.isin(c["agent_id"], list(missing[name]))] = np.nan
    bad = ~np.isfinite(c["heading"])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            path,
            f"obstacle {c['agent_id'][i]} time_step {c['frame'][i]}: state has no finite "
            "'orientation'",
        )
    # A state may omit its velocity (the schema makes it optional): its speed is the one its
    # positions give, and the repair is reported.
    no_speed = ~np.isfinite(c["v"])
    if no_speed.any():
        vx, vy = velocity_from_positions(c["frame"] * dt, c["x"], c["y"], c["agent_id"])
        alone = no_speed & first & np.r_[c["agent_id"][1:] != c["agent_id"][:-1], True]
        if alone.any():
            i = int(np.flatnonzero(alone)[0])
            raise InputError(
                path,
                f"obstacle {c['agent_id'][i]} time_step {c['frame'][i]}: state has no finite "
                "'velocity' and the obstacle has no other state to take it from",
            )
        c["v"][no_speed] = np.hypot(vx, vy)[no_speed]
        log.warning(
            "%s: %d state(s) of %d obstacle(s) have no 'velocity'; the speed is taken from "
            "their positions",
            path,
            int(no_speed.sum()),
            len(np.unique(c["agent_id"][no_speed])),
        )
    lane = assign_lanes(scenario.lanelet_network, c["x"], c["y"], c["heading"])
    return make_track_table(
        {
            "dataset": "commonroad",
            "scene": str(scenario.scenario_id),
            "agent_id": c["agent_id"],
            "frame": c["frame"],
            "t": c["frame"] * dt,
            "x": c["x"],
            "y": c["y"],
            "vx": c["v"] * np.cos(c["heading"]),
            "vy": c["v"] * np.sin(c["heading"]),
            "heading": c["heading"],
            "lane": lane,
            "length": c["length"],
            "width": c["width"],
            "agent_type": np.concatenate(types),
        },
        source=path,
    )


def read(paths, *, workers: int | None = None) -> pa.Table:
    """Reads CommonRoad scenario files (or directories of ``*.xml``) into one track table.

    Args:
        paths: files or directories.
        workers: parallel processes (default: the number of CPUs, at most the number of files).
    """
    files = []
    for p in paths:
        if os.path.isdir(p):
            found = sorted(os.path.join(p, f) for f in os.listdir(p) if f.endswith(".xml"))
            if not found:
                raise InputError(p, "directory has no *.xml CommonRoad files")
            files += found
        else:
            files.append(p)
    if not files:
        raise InputError(None, "no input files")
    workers = min(workers or os.cpu_count() or 1, len(files))
    if workers > 1:
        # forkserver, not fork: the caller may have started JAX's threads, and forking a
        # multithreaded process can deadlock.
        ctx = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            tables = list(pool.map(read_file, files))
    else:
        tables = [read_file(f) for f in files]
    scenes = [t.column("scene")[0].as_py() for t in tables]
    if len(set(scenes)) != len(scenes):
        dup = next(s for s in scenes if scenes.count(s) > 1)
        raise InputError(files[scenes.index(dup)], f"scene '{dup}' appears in two input files")
    return concat_tracks(tables, source=files[0] if len(files) == 1 else None)
