"""SUMO FCD rows to the track table: value checks, time steps, sizes, lanes, centres.

:func:`read_file` converts one file read whole; :func:`assemble` is the per-row arithmetic
that it and the streaming reader (:mod:`.sumo_stream`) share, so both give the same table.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cdstraj_jax.data.formats.sumo_fcd import _REQUIRED, _kind, _Raw, _read_csv, _read_parquet
from cdstraj_jax.data.formats.sumo_net import lane_numbers, network_and_vtypes, type_sizes
from cdstraj_jax.data.formats.sumo_xml import _read_xml
from cdstraj_jax.data.schema import make_track_table, map_string_ids, velocity_from_positions
from cdstraj_jax.errors import InputError

DATASET = "sumo"
_NUMBER_RE = r"^[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|nan|inf|infinity)$"
_GRID_TOL = 0.05  # fraction of a step a time may be off the grid (print rounding)


def sumo_angle_to_heading(angle_deg):
    """SUMO angle (degrees clockwise from north) -> heading (radians CCW from +x), [-pi, pi)."""
    return np.mod(np.pi / 2 - np.deg2rad(angle_deg) + np.pi, 2 * np.pi) - np.pi


def heading_to_sumo_angle(heading):
    """Heading (radians CCW from +x) -> SUMO angle (degrees clockwise from north), [0, 360)."""
    return np.mod(90.0 - np.rad2deg(heading), 360.0)


def read_file(path: Path, opts, *, scene: str) -> pa.Table:
    """Reads one FCD file whole into a track table (see :mod:`cdstraj_jax.data.formats.sumo`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    if path.stat().st_size == 0:
        raise InputError(path, "empty file")
    kind = _kind(path)
    try:
        if kind == "csv":
            raw = _read_csv(path)
        elif kind == "parquet":
            raw = _read_parquet(path)
        else:
            raw = _read_xml(path)
    except (OSError, EOFError, gzip.BadGzipFile) as e:
        raise InputError(path, f"cannot read the file ({type(e).__name__}: {e})") from None
    return _to_tracks(raw, path, scene, opts)


def _floats(raw: _Raw, path: Path, name: str, *, steps: bool = False) -> np.ndarray:
    arr = raw.step_times if steps else raw.cols[name]
    where = raw.where_step if steps else raw.where
    label = raw.label(name)
    if arr.null_count:
        row = int(np.flatnonzero(pc.is_null(arr).to_numpy(zero_copy_only=False))[0])
        raise InputError(path, f"column '{label}' {where(row)}: missing value")
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        try:
            values = pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
            ok = pc.match_substring_regex(arr, _NUMBER_RE, ignore_case=True)
            bad = np.flatnonzero(~ok.to_numpy(zero_copy_only=False))
            if not len(bad):
                raise InputError(path, f"column '{label}': {e}") from None
            row = int(bad[0])
            raise InputError(
                path, f"column '{label}' {where(row)}: value {arr[row].as_py()!r} is not a number"
            ) from None
    else:
        try:
            values = pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            raise InputError(path, f"column '{label}' has type {arr.type}, not numeric") from None
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"column '{label}' {where(row)}: value {values[row]} is not finite")
    return values


def _strings(raw: _Raw, path: Path, name: str, *, nullable: bool = False) -> pa.Array:
    arr = raw.cols[name]
    if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
        arr = pc.cast(arr, pa.string())
    if not nullable:
        empty = pc.or_(pc.is_null(arr), pc.equal(arr, ""))
        empty = empty.to_numpy(zero_copy_only=False)
        if empty.any():
            row = int(np.flatnonzero(empty)[0])
            raise InputError(path, f"column '{raw.label(name)}' {raw.where(row)}: missing value")
    return arr


def _infer_step(raw: _Raw, path: Path, opts) -> tuple[float, float]:
    """``(step, offset)``: the most common interval between time steps (or ``opts.step``).

    The step must account for at least half of the intervals, and every time must lie on
    its grid (within 5 % of a step, for print rounding); gaps of whole steps are allowed.
    """
    step_times = _floats(raw, path, "time", steps=True)
    uniq, first = np.unique(step_times, return_index=True)
    label = raw.label("time")
    if opts.step is not None:
        step = opts.step
    elif len(uniq) < 2:
        raise InputError(
            path, f"column '{label}': one time step only ({uniq[0]} s); pass step=<seconds>"
        )
    else:
        gaps = np.round(np.diff(uniq), 6)
        values, counts = np.unique(gaps, return_counts=True)
        step = float(values[np.argmax(counts)])
        if counts.max() * 2 < len(gaps):
            i = int(np.flatnonzero(gaps != gaps[0])[0]) + 1  # where the interval changes
            raise InputError(
                path,
                f"column '{label}' {raw.where_step(int(first[i]))}: the time step is not "
                f"constant (intervals from {values.min():g} to {values.max():g} s; pass "
                "step=<seconds> if the file is sampled on a grid with gaps)",
            )
    offset = float(uniq[0] - np.round(uniq[0] / step) * step)
    k = (step_times - offset) / step
    off = np.abs(k - np.round(k)) > _GRID_TOL
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise InputError(
            path,
            f"column '{label}' {raw.where_step(i)}: time {step_times[i]:g} s is not on the "
            f"{step:g} s grid of the file's time steps (non-constant time step)",
        )
    return step, offset


def check_columns(cols, n_steps: int, path: Path, label) -> None:
    """The file has vehicles and the columns the conversion needs (``cols``: their names)."""
    if not cols or "id" not in cols:
        if n_steps == 0:
            raise InputError(path, "no time steps and no vehicles in the file")
        raise InputError(path, "no vehicles in the file")
    missing = [c for c in _REQUIRED if c not in cols]
    if "type" not in cols and not ("length" in cols and "width" in cols):
        missing.append("type")
    if missing:
        shown = [label(c) for c in missing]
        raise InputError(path, f"missing column(s)/attribute(s) {shown}")


def _to_tracks(raw: _Raw, path: Path, scene: str, opts) -> pa.Table:
    has_rows = bool(raw.cols) and "id" in raw.cols and len(raw.cols["id"]) > 0
    check_columns(raw.cols if has_rows else {}, len(raw.step_times), path, raw.label)
    net, vtypes = network_and_vtypes(path, raw.header, opts)

    ids = _strings(raw, path, "id")
    if raw.vehicle_step is not None:
        t = _floats(raw, path, "time", steps=True)[raw.vehicle_step]
    else:
        t = _floats(raw, path, "time")
    step, offset = _infer_step(raw, path, opts)
    x = _floats(raw, path, "x")
    y = _floats(raw, path, "y")
    angle = _floats(raw, path, "angle")
    speed = _floats(raw, path, "speed")
    n = len(t)

    agent, source_ids = map_string_ids(ids)  # in order of first appearance
    length, width, agent_type = _sizes(raw, path, opts, vtypes, n)
    lane = _lanes(raw, path, opts, net)
    return assemble(
        path=path,
        scene=scene,
        opts=opts,
        step=step,
        offset=offset,
        source_ids=source_ids.astype(str),
        agent=agent,
        t=t,
        x=x,
        y=y,
        angle=angle,
        speed=speed,
        length=length,
        width=width,
        agent_type=agent_type,
        lane=lane,
    )


def assemble(
    *, path, scene, opts, step, offset, source_ids, agent, t, x, y, angle, speed, length,
    width, agent_type, lane,
) -> pa.Table:  # fmt: skip
    """The track table of vehicle rows in file order (whole vehicles).

    ``agent`` indexes ``source_ids``; ``lane`` holds lane numbers, NaN = null, -1 = internal
    (None: no lane column).
    """
    frame = np.round((t - offset) / step).astype(np.int64)
    n = len(t)
    heading = sumo_angle_to_heading(angle)
    cos, sin = np.cos(heading), np.sin(heading)
    if opts.anchor == "front":
        x = x - 0.5 * length * cos
        y = y - 0.5 * length * sin

    if len(frame) < 2 or (np.diff(frame) >= 0).all():  # file in time order (SUMO's own)
        order = np.argsort(agent, kind="stable")
    else:
        order = np.lexsort((frame, agent))
    agent, frame, t, x, y = agent[order], frame[order], t[order], x[order], y[order]
    heading, speed, cos, sin = heading[order], speed[order], cos[order], sin[order]
    length, width, agent_type = length[order], width[order], agent_type[order]
    if opts.velocity == "diff":
        vx, vy = velocity_from_positions(t, x, y, agent)
    else:
        vx, vy = speed * cos, speed * sin
    if lane is not None:
        lane = _fill_internal(lane[order], agent)
    else:
        lane = np.full(n, np.nan)

    columns = {
        "dataset": DATASET,
        "scene": scene,
        "agent_id": agent,
        "source_id": source_ids[agent],
        "frame": frame,
        "t": t,
        "x": x,
        "y": y,
        "vx": vx,
        "vy": vy,
        "heading": heading,
        "lane": lane,
        "length": length,
        "width": width,
        "agent_type": agent_type,
    }
    return make_track_table(columns, source=path)


def _sizes(raw: _Raw, path: Path, opts, vtypes: dict, n: int):
    """Per-row (length, width, agent_type) arrays."""
    if "type" in raw.cols:
        types = pc.dictionary_encode(_strings(raw, path, "type"))
        codes = types.indices.to_numpy(zero_copy_only=False)
        names = types.dictionary.to_pylist()
    else:
        codes, names = np.zeros(n, np.int64), [None]
    lengths, widths, kinds = type_sizes(names, opts, vtypes)
    length, width = lengths[codes], widths[codes]
    if "length" in raw.cols:
        length = _floats(raw, path, "length")
    if "width" in raw.cols:
        width = _floats(raw, path, "width")
    for arr, what in ((length, "length"), (width, "width")):
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            name = names[codes[row]]
            raise InputError(
                path,
                f"column '{raw.label('type')}' {raw.where(row)}: vehicle type "
                f"'{name}' has no known {what} (FCD carries no sizes: pass vtypes=<route or "
                f"additional file with its <vType>>, or {what}s={{'{name}': metres}})",
            )
    return length, width, np.asarray(kinds)[codes]


def _lanes(raw: _Raw, path: Path, opts, net) -> np.ndarray | None:
    """Per-row lane numbers (file order): float, NaN = null, -1 = internal (to fill)."""
    if "lane" not in raw.cols:
        return None
    lanes = pc.dictionary_encode(_strings(raw, path, "lane", nullable=True))
    codes = lanes.indices
    valid = pc.is_valid(codes).to_numpy(zero_copy_only=False)
    codes = pc.fill_null(codes, 0).to_numpy(zero_copy_only=False)

    def locate(i: int) -> str:
        return raw.where(int(np.flatnonzero(valid & (codes == i))[0]))

    names = lanes.dictionary.to_pylist()
    numbers = lane_numbers(names, opts, net, path, raw.label("lane"), locate)
    out = numbers[codes]
    out[~valid] = np.nan
    return out


def _fill_internal(lane: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """Replaces internal-lane markers (-1) by the previous lane of the agent, else the next."""
    n = len(lane)
    known = lane >= 1
    internal = lane == -1
    if not internal.any():
        return lane
    start = np.ones(n, bool)
    start[1:] = agent[1:] != agent[:-1]
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    last_known = np.maximum.accumulate(np.where(known, np.arange(n), -1))
    fwd_ok = last_known >= first
    out = lane.copy()
    take = internal & fwd_ok
    out[take] = lane[last_known[take]]
    end = np.ones(n, bool)
    end[:-1] = agent[1:] != agent[:-1]
    rev = np.arange(n)[::-1]
    last = np.minimum.accumulate(np.where(end[::-1], rev, n))[::-1]
    next_known = np.minimum.accumulate(np.where(known[::-1], rev, n))[::-1]
    back = internal & ~fwd_ok & (next_known <= last)
    out[back] = lane[next_known[back]]
    out[out == -1] = np.nan
    return out
