"""Decoding the generic track reader's text columns: agent ids, agent types, scene and
dataset names; the per-type default sizes; and the checks on a time column's step.

Vectorised with Arrow (:func:`sorted_codes`), independent of row order. :func:`sorted_codes`
is shared with the NGSIM reader.
"""

from __future__ import annotations

import logging

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cdstraj_jax.errors import InputError

log = logging.getLogger("cdstraj_jax.data.formats.tracks")  # the reader's logger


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


def agent_types(col, path, name) -> tuple[np.ndarray, np.ndarray]:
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


def agent_ids(col, path, name, locate) -> tuple[np.ndarray, np.ndarray]:
    """Integer agent ids and the verbatim source ids.

    Text that is an integer (and distinct texts stay distinct) is used as the id; other text
    is numbered in sorted order (independent of row order).
    """
    col = pa.chunked_array(col)
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    check_present(col, path, name, locate)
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


def string_codes(col, path, name, locate) -> tuple[np.ndarray, np.ndarray]:
    """``(names, codes)`` of a scene/dataset column (no blanks allowed)."""
    col = pa.chunked_array(col)
    if pa.types.is_dictionary(col.type):
        col = pc.cast(col, col.type.value_type)
    check_present(col, path, name, locate)
    return sorted_codes(col)


def check_present(col: pa.ChunkedArray, path, name, locate) -> None:
    """Raises for the first null or blank value of an id/name column."""
    missing = col.is_null()
    if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
        blank = pc.equal(pc.utf8_trim_whitespace(col), "")
        missing = pc.or_(missing, pc.fill_null(blank, True))
    missing = missing.to_numpy(zero_copy_only=False)
    if missing.any():
        row = int(np.flatnonzero(missing)[0])
        raise InputError(path, f"column '{name}' {locate(row)}: missing value")


def median_step(t_sorted: np.ndarray, same: np.ndarray) -> float | None:
    steps = np.diff(t_sorted)[same[1:]]
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else None


def check_time_unit(path, column: str, dt: float | None, time_unit: str) -> None:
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
