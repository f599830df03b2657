"""SUMO FCD files of any length, converted in pieces of whole vehicles.

FCD is time-major (every vehicle's row of a time step, then the next step), the track table
agent-major, so a vehicle's rows are only all read at the end of the file. :func:`read_pieces`
therefore makes two passes:

1. It parses the file in chunks (:func:`.sumo_xml.xml_chunks`: 8 MiB blocks, or
   :data:`.sumo_xml.EXPAT_ROWS` vehicles on the expat path; pyarrow's CSV blocks; Parquet
   batches), checks each chunk's values as the whole-file reader does, numbers the vehicles
   in order of first appearance, and spills the chunk as one *run*: its rows in compact
   numeric columns (:data:`_FIELDS`, 52 bytes a row), sorted by vehicle, in a temporary
   directory. It keeps only what is global: the vehicle, type and lane ids, the distinct
   times (for the time step), and each run's vehicles and where their rows start.
2. With the time step, the sizes per type and the lane numbers then known (the same functions
   as the whole-file reader, :mod:`.sumo_net`), it cuts the vehicles into ranges of about
   :data:`PIECE_ROWS` rows, gathers each range's rows from every run (memory-mapped) and
   converts them with :func:`.sumo_convert.assemble`, the whole-file reader's arithmetic.

So memory holds a chunk, then a piece, whatever the file's length, and the pieces are the
whole-file table's rows, in order (vehicle ranges are consecutive, so :class:`TrackWriter`
copies them without re-sorting). The unit check (:func:`validate_tracks`) is then per piece.
The temporary directory is removed on every exit (:data:`TMP_DIR`, default ``$TMPDIR``).

Errors are the whole-file reader's, word for word: an error in the file's structure (a
truncated or malformed file, a missing column, an unreadable network) is raised as it would
be; for a bad value, the file is read whole by :func:`.sumo_convert.read_file` to word the
error (its row, its line), as are files with attributes that come and go between chunks.
A file of at most :data:`STREAM_BYTES` is read whole.
"""

from __future__ import annotations

import gzip
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cdstraj_jax.data.formats.sumo_convert import (
    _floats,
    _infer_step,
    _strings,
    assemble,
    check_columns,
    read_file,
)
from cdstraj_jax.data.formats.sumo_fcd import (
    _WANTED,
    _kind,
    _nowhere,
    _Raw,
    csv_chunks,
    parquet_chunks,
)
from cdstraj_jax.data.formats.sumo_net import lane_numbers, network_and_vtypes, type_sizes
from cdstraj_jax.data.formats.sumo_xml import _xml_header, xml_chunks
from cdstraj_jax.errors import InputError

STREAM_BYTES = 64 << 20
"""Files larger than this are streamed (a ``.gz`` file counts 8 times its size)."""
PIECE_ROWS = 1 << 17
"""Rows converted at a time, at most (more when one vehicle alone has more); one row group of
the track table (:data:`cdstraj_jax.data.track_store.ROW_GROUP_ROWS`)."""
TMP_DIR: str | None = None
"""Where the runs are spilled (None: :func:`tempfile.gettempdir`)."""

_FIELDS = [("agent", "<i4"), ("t", "<f8"), ("x", "<f8"), ("y", "<f8"), ("angle", "<f8")]
_FIELDS += [("speed", "<f8"), ("type", "<i4"), ("lane", "<i4")]
"""A spilled row (52 bytes; 8 more for each of a ``length``/``width`` column)."""


class _Whole(Exception):
    """The file is read whole instead: for a bad value, or columns that vary by chunk."""


class _SpillError(InputError):
    """The runs cannot be written (a full disk): raised as it is."""


def read_pieces(
    path: Path, opts, *, scene: str, stream_bytes: int | None = None, piece_rows=None
) -> Iterator[pa.Table]:
    """Yields one FCD file's track table in pieces of whole vehicles, in agent order.

    Concatenated, the pieces are :func:`.sumo_convert.read_file`'s table, row for row.
    ``stream_bytes`` and ``piece_rows`` default to :data:`STREAM_BYTES` and :data:`PIECE_ROWS`.
    """
    path = Path(path)
    limit = STREAM_BYTES if stream_bytes is None else stream_bytes
    if not path.is_file() or _size(path) <= limit:
        yield read_file(path, opts, scene=scene)
        return
    try:
        tmp = tempfile.mkdtemp(prefix="cdstraj-sumo-", dir=TMP_DIR)
    except OSError as e:
        raise InputError(path, f"cannot make a temporary directory ({e})") from None
    try:
        spill = _Spill(path, opts, Path(tmp))
        try:
            spill.read()
            whole = False
        except _Whole:
            whole = True
        if whole:
            shutil.rmtree(tmp, ignore_errors=True)
            yield read_file(path, opts, scene=scene)  # or raises the error, worded
            return
        rows = PIECE_ROWS if piece_rows is None else piece_rows
        for lo, hi in spill.ranges(rows):
            try:
                piece, error = spill.piece(lo, hi, scene), None
            except InputError as e:
                piece, error = None, e
            if error is not None:
                read_file(path, opts, scene=scene)  # raises the whole file's error, worded
                raise error  # a per-piece check that the whole table passes (units)
            yield piece
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _size(path: Path) -> int:
    size = path.stat().st_size
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    return 8 * size if gz else size


class _Spill:
    """Pass 1 (:meth:`read`): the file's runs and global facts; pass 2: its pieces."""

    def __init__(self, path: Path, opts, tmp: Path):
        self.path, self.opts, self.tmp = path, opts, tmp
        self.kind = _kind(path)
        self._reset()

    def _reset(self) -> None:
        self.ids: dict[str, int] = {}
        self.types: dict = {}
        self.lanes: dict[str, int] = {}
        self.columns: set[str] = set()  # the relevant columns of any chunk
        self.chunk_columns: frozenset | None = None  # those of every chunk with vehicles
        self.has_lane = False
        self.step_t = np.zeros(1024)  # XML: every time step's time (the first n_added)
        self.n_added = 0
        self.times: list[np.ndarray] = []  # the distinct times of each chunk
        self.n_steps = 0
        self.vehicles = 0  # rows with a vehicle id
        self.runs: list[tuple] = []  # (file, its vehicles, the row where each one starts)
        self.counts = np.zeros(0, np.int64)  # rows per vehicle
        self.bad: Exception | None = None
        for f in self.tmp.iterdir():
            f.unlink()

    # ---- pass 1

    def read(self) -> None:
        """Parses and spills the file; raises :class:`_Whole` to have it read whole."""
        if self.kind == "csv":
            chunks = csv_chunks(self.path)
        elif self.kind == "parquet":
            chunks = _guarded(parquet_chunks(self.path))
        else:
            chunks = xml_chunks(self.path)
        while True:
            try:
                chunk = next(chunks)
            except StopIteration:
                break
            except (OSError, EOFError, gzip.BadGzipFile) as e:
                raise InputError(
                    self.path, f"cannot read the file ({type(e).__name__}: {e})"
                ) from None
            if isinstance(chunk, str):  # "restart": the fast XML path declined
                self._reset()
                continue
            self.columns.update(k for k in chunk.cols if k in _WANTED)
            if self.kind == "xml" and len(chunk.vehicle_step):
                self.columns.add("time")  # each vehicle's time is its time step's
            self.n_steps += len(chunk.step_times)
            self.vehicles += len(chunk.cols["id"]) if "id" in chunk.cols else 0
            if self.bad is None:
                try:
                    self._add(chunk)
                except _SpillError:
                    raise
                except (InputError, _Whole) as e:
                    self.bad = e  # parse on: an error in the file's structure comes first
        label = _label(self.kind)
        check_columns(self.columns if self.vehicles else set(), self.n_steps, self.path, label)
        header = _xml_header(self.path) if self.kind == "xml" else {}
        self.net, vtypes = network_and_vtypes(self.path, header, self.opts)
        if self.bad is not None:
            raise _Whole from self.bad
        self._globals(vtypes)

    def _add(self, raw: _Raw) -> None:
        path, cols = self.path, raw.cols
        times = _floats(raw, path, "time", steps=True)
        if raw.vehicle_step is not None:
            end = self.n_added + len(times)
            if end > len(self.step_t):
                self.step_t = np.resize(self.step_t, max(end, 2 * len(self.step_t)))
            self.step_t[self.n_added : end] = times
            self.n_added = end
        self.times.append(np.unique(times))
        n = len(raw.vehicle_step) if raw.vehicle_step is not None else len(cols.get("id", ()))
        if n == 0:
            return
        columns = frozenset(k for k in cols if k in _WANTED and k not in ("time", "lane"))
        if self.chunk_columns is None:
            self.chunk_columns = columns
        if columns != self.chunk_columns or not {"id", "x", "y", "angle", "speed"} <= columns:
            raise _Whole  # some of the file's rows lack a value
        if "type" not in cols and not ("length" in cols and "width" in cols):
            raise _Whole
        sizes = [(k, "<f8") for k in ("length", "width") if k in cols]
        rec = np.empty(n, np.dtype([*_FIELDS, *sizes]))
        rec["agent"] = _codes(_strings(raw, path, "id"), self.ids)
        if raw.vehicle_step is not None:
            rec["t"] = self.step_t[raw.vehicle_step]
        else:
            rec["t"] = _floats(raw, path, "time")
        for name in ("x", "y", "angle", "speed", *(k for k, _ in sizes)):
            rec[name] = _floats(raw, path, name)
        if "type" in cols:
            rec["type"] = _codes(_strings(raw, path, "type"), self.types)
        else:
            rec["type"] = self.types.setdefault(None, 0)
        if "lane" in cols:
            self.has_lane = True
            rec["lane"] = _codes(_strings(raw, path, "lane", nullable=True), self.lanes)
        else:
            rec["lane"] = -1
        self._spill(rec)

    def _spill(self, rec: np.ndarray) -> None:
        agents, counts = np.unique(rec["agent"], return_counts=True)
        self.counts = np.r_[self.counts, np.zeros(len(self.ids) - len(self.counts), np.int64)]
        self.counts[agents] += counts
        file = self.tmp / f"run-{len(self.runs):05d}.npy"
        try:
            np.save(file, rec[np.argsort(rec["agent"], kind="stable")])
        except OSError as e:
            raise _SpillError(
                self.path, f"cannot spill rows to {self.tmp} ({e.strerror or e})"
            ) from None
        self.runs.append((file, agents, np.r_[0, np.cumsum(counts)]))

    def _globals(self, vtypes: dict) -> None:
        """The time step, sizes per type and lane numbers; :class:`_Whole` on an error."""
        times = np.unique(np.concatenate(self.times))
        times = _Raw({}, "xml", pa.array(times), _nowhere, _nowhere)
        names = list(self.types)
        try:
            self.step, self.offset = _infer_step(times, self.path, self.opts)
            if self.has_lane:
                lanes = list(self.lanes)
                numbers = lane_numbers(lanes, self.opts, self.net, self.path, "lane", _nowhere)
                self.lane_of_code = np.r_[numbers, np.nan]  # code -1: null
        except InputError as e:
            raise _Whole from e
        self.lengths, self.widths, kinds = type_sizes(names, self.opts, vtypes)
        self.kinds = np.asarray(kinds)
        if "length" not in self.columns and not np.isfinite(self.lengths).all():
            raise _Whole
        if "width" not in self.columns and not np.isfinite(self.widths).all():
            raise _Whole
        self.source_ids = np.asarray(list(self.ids), dtype=object).astype(str)

    # ---- pass 2

    def ranges(self, piece_rows: int) -> list[tuple[int, int]]:
        """Consecutive vehicle ranges of at most ``piece_rows`` rows (or one vehicle)."""
        out, lo, acc = [], 0, 0
        for a, c in enumerate(self.counts.tolist()):
            if acc and acc + c > piece_rows:
                out.append((lo, a))
                lo, acc = a, 0
            acc += c
        out.append((lo, len(self.counts)))
        return out

    def piece(self, lo: int, hi: int, scene: str) -> pa.Table:
        """The track table of vehicles ``lo`` to ``hi - 1``."""
        parts = []
        for file, agents, starts in self.runs:
            a, b = starts[np.searchsorted(agents, [lo, hi])]
            if b > a:
                parts.append(np.array(np.load(file, mmap_mode="r")[a:b]))
        rec = np.concatenate(parts)
        names = rec.dtype.names
        length = rec["length"] if "length" in names else self.lengths[rec["type"]]
        width = rec["width"] if "width" in names else self.widths[rec["type"]]
        return assemble(
            path=self.path,
            scene=scene,
            opts=self.opts,
            step=self.step,
            offset=self.offset,
            source_ids=self.source_ids,
            agent=rec["agent"].astype(np.int64),
            t=rec["t"],
            x=rec["x"],
            y=rec["y"],
            angle=rec["angle"],
            speed=rec["speed"],
            length=length,
            width=width,
            agent_type=self.kinds[rec["type"]],
            lane=self.lane_of_code[rec["lane"]] if self.has_lane else None,
        )


def _codes(values: pa.Array, known: dict) -> np.ndarray:
    """Global codes of ``values`` in order of first appearance (null: -1)."""
    enc = pc.dictionary_encode(values)
    local = np.fromiter(
        (known.setdefault(v, len(known)) for v in enc.dictionary.to_pylist()), np.int64
    )
    local = np.r_[local, -1]
    return local[pc.fill_null(enc.indices, -1).to_numpy(zero_copy_only=False)]


def _label(kind: str):
    """The file's own name of a normalised column (as :meth:`_Raw.label`)."""
    return _Raw({}, "xml" if kind == "xml" else "csv", pa.array([]), _nowhere, _nowhere).label


def _guarded(chunks):
    """Parquet chunks; an unreadable file is read whole to word the error."""
    try:
        yield from chunks
    except (pa.ArrowInvalid, OSError) as e:
        raise _Whole from e
