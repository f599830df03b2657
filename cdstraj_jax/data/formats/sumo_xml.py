"""SUMO FCD XML as raw columns (:class:`.sumo_fcd._Raw`): a fast regular-line parser and an
expat fallback, each whole or in chunks of rows.

SUMO writes one ``<vehicle .../>`` per line with the same attributes in the same order, so
:func:`_xml_fast` parses the lines with :mod:`pyarrow.csv` in blocks of :data:`_CHUNK` bytes;
a file that is not that regular goes to :func:`_xml_expat`, which also words the errors for a
broken file. :func:`xml_chunks` yields the same rows block by block for :mod:`.sumo_stream`.
"""

from __future__ import annotations

import re
import xml.parsers.expat as expat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from cdstraj_jax.data.formats.sumo_fcd import _WANTED, _nowhere, _Raw, open_fcd
from cdstraj_jax.errors import InputError

_CHUNK = 32 << 20
"""Bytes of XML parsed at a time by the fast path, reading a file whole."""
STREAM_CHUNK = 8 << 20
"""Bytes of XML parsed at a time by the fast path of :func:`xml_chunks`."""
EXPAT_ROWS = 1 << 16
"""Vehicle rows of a chunk of :func:`xml_chunks` on the expat path."""
_FEED = 1 << 20
"""Bytes fed to expat at a time (a chunk of :func:`xml_chunks` ends between feeds)."""


def _xml_header(path: Path) -> dict:
    """Options SUMO recorded in the header comment (``{"net-file": ..., ...}``)."""
    with open_fcd(path) as f:
        head = f.read(1 << 20)
    end = head.find(b"<fcd-export")
    head = head[: end if end >= 0 else len(head)].decode("utf-8", "replace")
    return dict(re.findall(r'<([\w.-]+)\s+value="([^"]*)"\s*/>', head))


def _check_geo(path: Path, header: dict) -> None:
    if header.get("fcd-output.geo", "false").lower() in ("true", "1", "yes", "on"):
        raise InputError(
            path,
            "written with --fcd-output.geo (lon/lat degrees); positions must be metres "
            "(rerun SUMO without it)",
        )


def _read_xml(path: Path) -> _Raw:
    header = _xml_header(path)
    _check_geo(path, header)
    raw = _xml_fast(path)
    if raw is None:
        raw = _xml_expat(path)
    raw.header = header
    return raw


_ROOT = re.compile(rb"<fcd-export\b[^>]*?(/?)>")
_PROLOG = re.compile(rb"<\?xml[^>]*\?>|<!--.*?-->|\s+", re.S)
_STEP_TAG = re.compile(rb'<timestep\s+time="([^"<>]*)"\s*/?>')
_END = b"</fcd-export>"


class _Irregular(Exception):
    """The file is not regular SUMO output: the fast path declines."""


def _xml_fast(path: Path) -> _Raw | None:
    """Fast parse of regular SUMO output; None when the file is not regular.

    SUMO writes one ``<vehicle .../>`` per line with the same attributes in the same order,
    so splitting the lines at ``"`` gives the attribute values in the odd fields: the blocks
    of the file (cut before a ``<timestep``, 32 MiB each) are parsed by :mod:`pyarrow.csv`
    with ``"`` as the delimiter, the other lines (time steps, closing tags) are skipped, and
    each vehicle row gets the time of the last ``<timestep>`` before it (vehicles are counted
    between time-step tags). Anything irregular (another attribute order or set, several
    tags on a line, an entity, a comment holding ``<vehicle``, a truncated end) returns None
    and the caller uses the expat parser, which also words the error for a broken file.
    """
    tables, step_times, counts = [], [], []
    names = None
    try:
        for table, block_names, times, part_counts in _xml_fast_blocks(path, _CHUNK):
            names = block_names
            if table is not None:
                tables.append(table)
            step_times.extend(times)
            counts.extend(part_counts)
    except _Irregular:
        return None
    step_times = pa.array(step_times, type=pa.string())
    cols = {}
    if names:
        table = pa.concat_tables([t.select(list(range(1, 2 * len(names), 2))) for t in tables])
        cols = {n: table.column(i).combine_chunks() for i, n in enumerate(names)}
        cols["time"] = None  # see vehicle_step

    def where(i: int) -> str:
        return f"vehicle {i + 1} (line {_xml_line(path, b'<vehicle', i)})"

    def where_step(i: int) -> str:
        return f"timestep {i + 1} (line {_xml_line(path, b'<timestep', i)})"

    veh_steps = np.repeat(np.arange(len(counts)), counts)
    return _Raw(cols, "xml", step_times, where, where_step, vehicle_step=veh_steps)


def _xml_fast_blocks(path: Path, chunk: int):
    """Yields ``(table or None, attribute names, step times, vehicles per step)`` for each
    block of :func:`_xml_fast`; raises :class:`_Irregular` when the file is not regular."""
    state = {"names": None, "ncols": 0}
    with open_fcd(path) as f:
        buf = f.read(chunk)
        m = _ROOT.search(buf)
        if m is None or m.group(1) or _PROLOG.sub(b"", buf[: m.start()]):
            raise _Irregular
        buf = buf[m.end() :]
        while buf is not None:
            block = f.read(chunk)
            if block:
                buf += block
                cut = buf.rfind(b"<timestep")
                if cut <= 0:
                    continue
                part, buf = buf[:cut], buf[cut:]
            else:
                end = buf.rfind(_END)
                if end < 0 or _PROLOG.sub(b"", buf[end + len(_END) :]):
                    raise _Irregular  # truncated, or something after the root: let expat judge
                part, buf = buf[:end], None
            parsed = _xml_fast_part(part, state)
            if parsed is None:
                raise _Irregular
            table, times, part_counts = parsed
            yield table, state["names"], times, part_counts


def _xml_fast_part(part: bytes, state: dict):
    """One block for :func:`_xml_fast`: ``(table or None, step times, vehicles per step)``."""
    if b"&" in part or _END in part:
        return None
    steps = list(_STEP_TAG.finditer(part))
    if len(steps) != part.count(b"<timestep"):
        return None  # a <timestep> without a plain time attribute: expat words the error
    bounds = [m.start() for m in steps] + [len(part)]
    if part.count(b"<vehicle", 0, bounds[0]):
        return None  # a vehicle outside any time step
    counts = [part.count(b"<vehicle", a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    times = [m.group(1).decode() for m in steps]
    total = sum(counts)
    if not total:
        return None, times, counts
    if state["names"] is None:
        i = part.find(b"<vehicle")
        j = part.find(b"\n", i)
        line = part[i : j if j >= 0 else len(part)]
        names = [n.decode() for n in re.findall(rb'([\w.:-]+)="', line)]
        if not names or names[0] != "id" or len(set(names)) != len(names):
            return None
        state["names"], state["ncols"] = names, line.count(b'"') + 1
        if state["ncols"] != 2 * len(names) + 1:
            return None
    names, ncols = state["names"], state["ncols"]
    irregular = []

    def skip(row):
        if "<vehicle" in row.text:
            irregular.append(row.text)
        return "skip"

    columns = [f"f{i}" for i in range(ncols)]
    try:
        table = pacsv.read_csv(
            pa.py_buffer(part),
            # one thread: as fast on two cores, faster when they are busy
            read_options=pacsv.ReadOptions(column_names=columns, use_threads=False),
            parse_options=pacsv.ParseOptions(
                delimiter='"',
                quote_char=False,
                double_quote=False,
                escape_char=False,
                invalid_row_handler=skip,
            ),
            convert_options=pacsv.ConvertOptions(
                column_types=dict.fromkeys(columns, pa.string()), strings_can_be_null=True
            ),
        )
    except pa.ArrowInvalid:
        return None
    if irregular or table.num_rows != total:
        return None
    # The markup fields must be the same on every row: '<vehicle id=', ' x=', ..., '/>'.
    expected = [rb"\s*<vehicle\s+id="] + [rb"\s+" + re.escape(n.encode()) + b"=" for n in names[1:]]
    for j, rx in enumerate([*expected, rb"\s*/>\s*"]):
        col = table.column(2 * j)
        first = col[0].as_py()
        if first is None or not re.fullmatch(rx, first.encode()):
            return None
        if col.null_count or not pc.all(pc.equal(col, first)).as_py():
            return None
    return table, times, counts


def _xml_line(path: Path, tag: bytes, index: int) -> int | str:
    """The 1-based line of the ``index``-th (0-based) ``tag`` in the file (for errors)."""
    seen = 0
    line = 1
    in_body = False
    with open_fcd(path) as f:
        for raw_line in f:
            if not in_body:
                in_body = b"<fcd-export" in raw_line
                raw_line = raw_line[raw_line.find(b"<fcd-export") :] if in_body else b""
            n = raw_line.count(tag)
            if seen + n > index:
                return line
            seen += n
            line += 1
    return "?"


def _xml_expat(path: Path) -> _Raw:
    """Streaming expat parse: any attribute order or set, comments, persons, entities."""
    ((cols, times, veh_steps, lines, step_lines),) = _expat_parse(path, None)
    n = len(lines)
    out = {k: pa.array(col, type=pa.string()) for k, col in cols.items()}
    if n:
        out["time"] = None  # see vehicle_step

    def where(i: int) -> str:
        return f"vehicle {i + 1} (line {lines[i]})"

    def where_step(i: int) -> str:
        return f"timestep {i + 1} (line {step_lines[i]})"

    return _Raw(
        out,
        "xml",
        pa.array(times, type=pa.string()),
        where,
        where_step,
        np.asarray(veh_steps, np.int64),
    )


def _expat_parse(path: Path, flush_rows: int | None):
    """Parses the file with expat, yielding ``(columns, step times, vehicle steps, vehicle
    lines, step lines)`` every ``flush_rows`` vehicles (None: once, at the end).

    ``columns`` maps each attribute seen in the chunk to a list over its vehicles (None where
    a vehicle lacks it); the vehicle steps index all the file's time steps so far.
    """
    state = {"cols": {}, "lines": [], "times": [], "step_lines": [], "veh_steps": []}
    n_steps = 0
    root: list[str] = []
    parser = expat.ParserCreate()

    def start(name, attrs):
        nonlocal n_steps
        if not root:
            root.append(name)
            if name != "fcd-export":
                raise InputError(path, f"not a SUMO FCD file: root element <{name}>")
            return
        if name == "vehicle":
            line = parser.CurrentLineNumber
            if not n_steps:
                raise InputError(path, f"line {line}: <vehicle> outside a <timestep>")
            cols, lines = state["cols"], state["lines"]
            n = len(lines)
            for k, v in attrs.items():
                if k not in _WANTED:
                    continue  # pos, slope, ...: not converted
                col = cols.get(k)
                if col is None:
                    col = cols[k] = []
                if len(col) < n:
                    col.extend([None] * (n - len(col)))
                col.append(v)
            lines.append(line)
            state["veh_steps"].append(n_steps - 1)
        elif name == "timestep":
            state["times"].append(attrs.get("time"))
            state["step_lines"].append(parser.CurrentLineNumber)
            n_steps += 1

    def flush():
        n = len(state["lines"])
        for col in state["cols"].values():
            col.extend([None] * (n - len(col)))
        out = tuple(state[k] for k in ("cols", "times", "veh_steps", "lines", "step_lines"))
        state.update(cols={}, lines=[], times=[], step_lines=[], veh_steps=[])
        return out

    parser.StartElementHandler = start
    with open_fcd(path) as f:
        while True:
            data = f.read(_FEED)
            try:
                parser.Parse(data, not data)
            except expat.ExpatError as e:
                raise InputError(
                    path,
                    f"truncated or malformed XML at line {e.lineno}, column {e.offset}: "
                    f"{expat.errors.messages[e.code]}",
                ) from None
            if not data:
                yield flush()
                return
            if flush_rows is not None and len(state["lines"]) >= flush_rows:
                yield flush()


def xml_chunks(path: Path) -> Iterator[_Raw | str]:
    """The file's vehicle rows in chunks, in file order: the fast path's blocks, or, when the
    fast path declines, a restart with expat (a chunk ``"restart"`` says so).

    Each chunk's ``step_times`` are the time steps it adds and its ``vehicle_step`` indexes
    all the file's time steps so far. Errors in the file's structure are raised as
    :func:`_read_xml` raises them; values are not checked.
    """
    _check_geo(path, _xml_header(path))
    steps = 0
    try:
        for table, names, times, counts in _xml_fast_blocks(path, STREAM_CHUNK):
            cols = {}
            if table is not None:
                cols = {
                    n: table.column(2 * i + 1).combine_chunks()
                    for i, n in enumerate(names)
                    if n in _WANTED
                }
            vehicle_step = steps + np.repeat(np.arange(len(counts)), counts)
            steps += len(counts)
            yield _Raw(cols, "xml", pa.array(times, pa.string()), _nowhere, _nowhere, vehicle_step)
        return
    except _Irregular:
        pass
    yield "restart"
    for cols, times, veh_steps, _, _ in _expat_parse(path, EXPAT_ROWS):
        cols = {k: pa.array(v, type=pa.string()) for k, v in cols.items()}
        vehicle_step = np.asarray(veh_steps, np.int64)
        yield _Raw(cols, "xml", pa.array(times, pa.string()), _nowhere, _nowhere, vehicle_step)
