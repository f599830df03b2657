"""Readers: one module per source format, each turning source files into the track table.

Every reader module exposes ``read(paths, **options) -> pyarrow.Table`` returning a validated
table with :data:`cdstraj_jax.data.schema.TRACK_SCHEMA` (metres, seconds), and raises
:class:`cdstraj_jax.errors.InputError` with a one-line message on bad input.
"""

from __future__ import annotations

import importlib
import os

import pyarrow as pa

from cdstraj_jax.errors import InputError

FORMATS = ("commonroad", "ngsim", "highd", "sumo", "tracks")


def read(fmt: str, paths, **options) -> pa.Table:
    """Reads ``paths`` with the reader for ``fmt`` (one of :data:`FORMATS`)."""
    if fmt not in FORMATS:
        raise InputError(None, f"unknown format '{fmt}' (known: {', '.join(FORMATS)})")
    module = importlib.import_module(f"cdstraj_jax.data.formats.{fmt}")
    return module.read([str(p) for p in paths], **options)


def read_pieces(fmt: str, paths, **options):
    """Yields ``paths``'s track table in pieces: an NGSIM text file of more than one block in
    blocks of whole vehicles (:mod:`cdstraj_jax.data.formats.ngsim_stream`), a long SUMO FCD
    file in pieces of whole vehicles (:mod:`cdstraj_jax.data.formats.sumo_stream`), anything
    else whole (:func:`read`)."""
    if fmt == "ngsim" and len(paths) == 1:
        from cdstraj_jax.data.formats.ngsim_stream import read_pieces as ngsim_pieces

        yield from ngsim_pieces(os.fspath(paths[0]), **options)
    elif fmt == "sumo":
        from cdstraj_jax.data.formats.sumo import read_pieces as sumo_pieces

        yield from sumo_pieces([os.fspath(p) for p in paths], **options)
    else:
        yield read(fmt, paths, **options)


COMMONROAD_GROUP = 64
"""CommonRoad files read together (in parallel) as one group."""


def input_groups(fmt: str, paths) -> list[list[str]]:
    """The inputs as groups that read independently, in order: one NGSIM, SUMO or tracks
    file, one highD recording, or up to :data:`COMMONROAD_GROUP` CommonRoad files.

    ``cdstraj convert`` reads one group at a time, so its memory holds one group's tracks.
    """
    if fmt not in FORMATS:
        raise InputError(None, f"unknown format '{fmt}' (known: {', '.join(FORMATS)})")
    paths = [os.fspath(p) for p in paths]
    if fmt == "highd":
        from cdstraj_jax.data.formats.highd import recording_files

        seen: dict[str, None] = {}
        for p in paths:
            for files in recording_files(p):
                seen.setdefault(os.path.abspath(files["tracks"]), None)
        return [[p] for p in seen]
    if fmt == "commonroad":
        files = []
        for p in paths:
            if os.path.isdir(p):
                files.extend(
                    sorted(os.path.join(p, f) for f in os.listdir(p) if f.endswith(".xml"))
                )
            else:
                files.append(p)
        if not files:
            return [paths]  # let the reader word the error
        return [files[i : i + COMMONROAD_GROUP] for i in range(0, len(files), COMMONROAD_GROUP)]
    return [[p] for p in paths]
