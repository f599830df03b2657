"""The track table as original-style NGSIM trajectory text files (the inverse of the reader).

:func:`write_ngsim` writes one file per scene, ``<scene>.txt``, laid out like the public
``trajectories-0750am-0805am.txt`` files: whitespace-separated, no header, the 18 columns of
:data:`cdstraj_jax.data.formats.ngsim.COLUMNS` in that order, feet, rows sorted by
(Vehicle_ID, Frame_ID). :func:`cdstraj_jax.data.formats.ngsim.read` reads such a file back into
the same tracks (positions to the printed precision, 0.001 ft; velocities and headings are
re-derived by the reader from the positions). It needs a table at 10 Hz (``t`` on the 0.1 s
grid), as every NGSIM recording is.

==============  ==========================================================================
column          from the track table
==============  ==========================================================================
Vehicle_ID      ``agent_id`` (an integer; unique within a scene, as the reader requires)
Frame_ID        ``round(t / 0.1)``
Total_Frames    the vehicle's number of rows in the scene
Global_Time     ``100 * Frame_ID``: milliseconds since ``t = 0`` (no wall-clock epoch)
Local_X         ``-y / 0.3048`` ft: lateral, increasing to the right of the driving direction
Local_Y         ``x / 0.3048`` ft: longitudinal. The reader takes (Local_X, Local_Y) as the
                table's (centre) position unchanged, so the centre is written, not the front
                bumper of the real files
Global_X/Y      Local_X / Local_Y (the table has no geo-reference)
v_length        ``length / 0.3048`` ft
v_Width         ``width / 0.3048`` ft
v_Class         ``agent_type``: motorcycle 1, truck 3, anything else 2 (car)
v_Vel           ``hypot(vx, vy) / 0.3048`` ft/s
v_Acc           the time derivative of that speed (central differences within the vehicle),
                ft/s^2
Lane_ID         ``lane`` (1 = leftmost); 0 where null, which the reader reads as unknown
Preceding,      0 (not computed)
Following
Space_Headway,  0 (not computed)
Time_Headway
==============  ==========================================================================

Floats are printed with at most 3 decimals (0.001 ft = 0.3 mm; the real files have 3), in
Arrow's shortest form (``16.467``, ``0``). Files are written atomically
(:func:`cdstraj_jax.io.atomic_path`) and streamed: the table is read in blocks of
``block_rows`` rows (cut at vehicle boundaries), so the memory used beyond the table itself
does not grow with it.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pcsv

from cdstraj_jax.data.formats.ngsim import COLUMNS, FRAME_S
from cdstraj_jax.data.formats.text import FEET
from cdstraj_jax.data.schema import velocity_from_positions
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_path

_INTEGER = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "v_Class", "Lane_ID",
            "Preceding", "Following")  # fmt: skip
SCHEMA = pa.schema([(c, pa.int64() if c in _INTEGER else pa.float64()) for c in COLUMNS])
"""The Arrow schema of the written columns (int64 or float64), in file order."""

DECIMALS = 3
"""Decimals printed for the float columns (feet, ft/s, ft/s^2)."""

CLASS_CODES = {"motorcycle": 1, "car": 2, "truck": 3}
"""``agent_type`` -> NGSIM ``v_Class``; other types are written as 2 (car)."""

_NEEDED = ("scene", "agent_id", "t", "x", "y", "vx", "vy", "lane", "length", "width",
           "agent_type")  # fmt: skip
_OPTIONS = pcsv.WriteOptions(include_header=False, delimiter=" ", quoting_style="none")
_GRID_TOLERANCE = 1e-3  # frames: how far t / 0.1 may lie from an integer


def write_ngsim(
    tracks: pa.Table,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    block_rows: int = 1 << 18,
) -> list[Path]:
    """Writes one NGSIM trajectory text file per scene of a track table.

    Args:
        tracks: a valid track table (:mod:`cdstraj_jax.data.schema`: metres, seconds, sorted
            by (scene, agent_id, frame)) at 10 Hz: every ``t`` a multiple of 0.1 s.
        out_dir: the directory for the files (created if missing).
        overwrite: replace existing files; otherwise an existing ``<scene>.txt`` raises
            before anything is written.
        block_rows: rows read from the table at a time (a vehicle is never split).

    Returns:
        The written paths, ``out_dir / f"{scene}.txt"``, in scene order.

    Raises:
        InputError: a missing column, a scene name that is not a plain file name, a ``t``
            off the 0.1 s grid, rows not sorted by (scene, agent_id, frame).
        FileExistsError: a file exists and not ``overwrite``.
    """
    missing = [c for c in _NEEDED if c not in tracks.column_names]
    if missing:
        raise InputError(None, f"missing track column(s) {missing}")
    out_dir = Path(out_dir)
    scenes = pc.unique(tracks.column("scene")).to_pylist()
    for scene in scenes:
        if not scene or Path(scene).name != scene or scene.startswith("."):
            raise InputError(None, f"scene {scene!r} is not usable as a file name")
    if not overwrite:
        existing = [str(out_dir / f"{s}.txt") for s in scenes if (out_dir / f"{s}.txt").exists()]
        if existing:
            raise FileExistsError(f"{existing[0]}: exists; refusing to overwrite (pass overwrite)")
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    blocks = _blocks(tracks.select(list(_NEEDED)), max(1, int(block_rows)))
    for scene, group in itertools.groupby(blocks, key=lambda item: item[0]):
        dest = out_dir / f"{scene}.txt"
        if dest in written:
            raise InputError(None, f"scene '{scene}' comes back after another: rows not sorted")
        with atomic_path(dest, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
            writer = pcsv.CSVWriter(f, SCHEMA, write_options=_OPTIONS)
            last_agent = None
            for _, block in group:
                first = int(block.column("agent_id")[0].as_py())
                if last_agent is not None and first <= last_agent:
                    raise InputError(None, f"scene '{scene}': rows not sorted by agent_id")
                writer.write_table(_ngsim_rows(block, scene))
                last_agent = int(block.column("agent_id")[-1].as_py())
            writer.close()
        written.append(dest)
    return written


def _blocks(table: pa.Table, rows: int):
    """Yields ``(scene, block)``: runs of whole vehicles of one scene, about ``rows`` long.

    The rows of the last vehicle of each batch are held back and put in front of the next
    batch, so a block never ends inside a vehicle.
    """
    pending = None
    for batch in table.to_batches(max_chunksize=rows):
        block = pa.Table.from_batches([batch], schema=table.schema)
        if pending is not None:
            block = pa.concat_tables([pending, block])
        if block.num_rows == 0:
            continue
        code, names = _scene_codes(block)
        agent = block.column("agent_id").to_numpy()
        new = np.ones(block.num_rows, bool)
        new[1:] = (code[1:] != code[:-1]) | (agent[1:] != agent[:-1])
        last = int(np.flatnonzero(new)[-1])
        yield from _scene_runs(block.slice(0, last), code[:last], names)
        pending = block.slice(last)
    if pending is not None and pending.num_rows:
        code, names = _scene_codes(pending)
        yield from _scene_runs(pending, code, names)


def _scene_codes(block: pa.Table) -> tuple[np.ndarray, list[str]]:
    encoded = pc.dictionary_encode(block.column("scene").combine_chunks())
    return encoded.indices.to_numpy(zero_copy_only=False), encoded.dictionary.to_pylist()


def _scene_runs(block: pa.Table, code: np.ndarray, names: list[str]):
    if block.num_rows == 0:
        return
    starts = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])
    ends = np.r_[starts[1:], len(code)]
    for a, b in zip(starts, ends, strict=True):
        yield names[code[a]], block.slice(int(a), int(b - a))


def _ngsim_rows(block: pa.Table, scene: str) -> pa.Table:
    """The 18 NGSIM columns (feet) of a block of whole vehicles of one scene."""
    agent = block.column("agent_id").to_numpy()
    t = block.column("t").to_numpy()
    steps = t / FRAME_S
    frame = np.round(steps).astype(np.int64)
    off = np.abs(steps - frame) > _GRID_TOLERANCE
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise InputError(
            None,
            f"scene '{scene}' agent {agent[i]}: t = {t[i]} s is not on the 0.1 s grid (NGSIM "
            "files are 10 Hz; resample the table first)",
        )
    n = len(agent)
    new = np.ones(n, bool)
    new[1:] = agent[1:] != agent[:-1]
    if (~new[1:] & (frame[1:] <= frame[:-1])).any():
        raise InputError(None, f"scene '{scene}': frames do not increase within a vehicle")
    if (agent[1:] < agent[:-1]).any():
        raise InputError(None, f"scene '{scene}': rows not sorted by agent_id")
    group = np.cumsum(new)
    starts = np.flatnonzero(new)
    total = np.diff(np.r_[starts, n])[group - 1]
    speed = np.hypot(block.column("vx").to_numpy(), block.column("vy").to_numpy())
    accel, _ = velocity_from_positions(t, speed, np.zeros(n), group)
    local_x = -block.column("y").to_numpy() / FEET
    local_y = block.column("x").to_numpy() / FEET
    agent_type = block.column("agent_type")
    v_class = np.full(n, CLASS_CODES["car"], np.int64)
    for name, value in CLASS_CODES.items():
        v_class[pc.equal(agent_type, name).to_numpy(zero_copy_only=False)] = value
    zeros_i, zeros_f = np.zeros(n, np.int64), np.zeros(n)
    columns = {
        "Vehicle_ID": agent,
        "Frame_ID": frame,
        "Total_Frames": total,
        "Global_Time": 100 * frame,
        "Local_X": local_x,
        "Local_Y": local_y,
        "Global_X": local_x,
        "Global_Y": local_y,
        "v_length": block.column("length").to_numpy() / FEET,
        "v_Width": block.column("width").to_numpy() / FEET,
        "v_Class": v_class,
        "v_Vel": speed / FEET,
        "v_Acc": accel / FEET,
        "Lane_ID": pc.fill_null(block.column("lane"), 0).to_numpy().astype(np.int64),
        "Preceding": zeros_i,
        "Following": zeros_i,
        "Space_Headway": zeros_f,
        "Time_Headway": zeros_f,
    }
    arrays = [
        pa.array(v if f.type == pa.int64() else np.round(v, DECIMALS) + 0.0, f.type)
        for f, v in zip(SCHEMA, (columns[c] for c in COLUMNS), strict=True)
    ]
    return pa.Table.from_arrays(arrays, schema=SCHEMA)
