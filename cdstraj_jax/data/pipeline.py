"""The data path as library calls: convert, window, inspect (the CLI is a thin shell over these)."""

from __future__ import annotations

import inspect as _inspect
import math
import os

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data import formats
from cdstraj_jax.data.dataset import write_samples
from cdstraj_jax.data.formats.ngsim import METADATA_KEY as DUPLICATES_KEY
from cdstraj_jax.data.sample_dataset import summarize_samples
from cdstraj_jax.data.schema import merge_track_summaries, partial_track_summary
from cdstraj_jax.data.track_store import TrackWriter, summarize_track_file
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import check_output_file


def convert(
    fmt: str, inputs, out: str | os.PathLike, *, overwrite: bool = False, **options
) -> dict:
    """Reads ``inputs`` with the ``fmt`` reader and writes the track table to ``out``.

    Args:
        fmt: one of :data:`cdstraj_jax.data.formats.FORMATS`.
        inputs: source files (or directories, where the reader accepts them).
        out: the Parquet track table to write (atomically).
        overwrite: replace an existing ``out`` (else it is refused before any reading).
        **options: reader options (``mapping``, ``units``, ``hz``, ``net``, ``workers`` ...);
            ``None`` values are ignored.

    Returns:
        The summary of the written table (:func:`summarize_tracks`).

    The inputs are read one group at a time (:func:`formats.input_groups`: a file, a
    recording) and written scene by scene (:class:`TrackWriter`), so memory holds one group.
    """
    options = {k: v for k, v in options.items() if v is not None}
    if fmt in formats.FORMATS:
        module = __import__(f"cdstraj_jax.data.formats.{fmt}", fromlist=["read"])
        params = _inspect.signature(module.read).parameters
        accepts_any = any(p.kind == p.VAR_KEYWORD for p in params.values())
        unknown = [k for k in options if k not in params and not accepts_any]
        if unknown:
            flags = ", ".join("--" + k.replace("_", "-") for k in unknown)
            raise InputError(None, f"option(s) {flags} do not apply to format '{fmt}'")
    check_output_file(out, overwrite=overwrite)
    for p in inputs:
        if not os.path.exists(p):
            raise InputError(p, "no such file or directory")
    groups = formats.input_groups(fmt, inputs)
    dropped = 0
    summaries = []
    with TrackWriter(out) as writer:
        for group in groups:
            for table in formats.read_pieces(fmt, group, **options):
                meta = table.schema.metadata or {}
                dropped += int(meta.get(DUPLICATES_KEY, b"0"))
                writer.add(table, source=group[0])
                summaries.append(partial_track_summary(table))
                del table
        if dropped or fmt == "ngsim":
            writer.metadata[DUPLICATES_KEY] = str(dropped).encode()
    return merge_track_summaries(summaries)


def make_windows(
    tracks_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    cfg: DataConfig | None = None,
    *,
    overwrite: bool = False,
    workers: int | None = None,
) -> dict:
    """Windows a track table file into a sample directory; returns the inspect summary.

    Args:
        workers: processes (:func:`cdstraj_jax.data.dataset.write_samples`).
    """
    if os.path.exists(out_dir) and not overwrite:
        raise InputError(out_dir, "exists; pass --overwrite to replace it")
    cfg = DataConfig() if cfg is None else cfg
    if workers is not None and workers < 1:
        raise InputError(None, f"--workers {workers}: need at least 1")
    write_samples(
        tracks_path,
        out_dir,
        cfg,
        source_paths=[str(tracks_path)],
        overwrite=overwrite,
        workers=workers,
    )
    return summarize_samples(out_dir)


def inspect(path: str | os.PathLike) -> dict:
    """A summary of a track table (a Parquet file), a sample directory, a training run or a
    predictions file of ``cdstraj predict``."""
    from cdstraj_jax.evaluation.predict import is_predictions, summarize_predictions
    from cdstraj_jax.training.summary import is_run, summarize_run

    if is_run(path):
        return summarize_run(path)
    if os.path.isdir(path):
        return summarize_samples(path)
    if not os.path.exists(path):
        raise InputError(path, "no such file or directory")
    if is_predictions(path):
        return summarize_predictions(path)
    return {"path": str(path), **summarize_track_file(path)}


def format_summary(summary: dict) -> str:
    """A summary for the terminal: one ``key: value`` line per leaf, nested keys indented,
    numbers rounded to what a reader compares (``--json`` prints the exact values)."""
    return "\n".join(_summary_lines(summary, 0))


def _format_value(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e6 or abs(v) < 1e-3):
            return f"{v:.3e}"
        if abs(v) >= 1000:
            return f"{v:,.1f}"
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return ", ".join(_format_value(x) for x in v) if v else "(none)"
    return str(v)


def _summary_lines(obj, depth: int) -> list[str]:
    pad = "  " * depth
    lines = []
    for key, value in obj.items():
        if isinstance(value, dict) and value:
            lines.append(f"{pad}{key}:")
            lines += _summary_lines(value, depth + 1)
        elif isinstance(value, list | tuple) and value and isinstance(value[0], dict):
            lines.append(f"{pad}{key}:")
            for item in value:
                sub = _summary_lines(item, depth + 2)
                lines.append(f"{pad}  - {sub[0].strip()}")
                lines += sub[1:]
        else:
            lines.append(f"{pad}{key}: {_format_value(value)}")
    return lines
