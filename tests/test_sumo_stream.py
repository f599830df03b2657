"""A SUMO FCD file streamed in pieces (sumo_stream) gives the table of reading it whole."""

from __future__ import annotations

import functools
import gzip
import os
import re

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdstraj_jax.data import formats, pipeline
from cdstraj_jax.data.formats import sumo, sumo_fcd, sumo_stream, sumo_xml
from cdstraj_jax.data.schema import read_tracks
from cdstraj_jax.errors import InputError

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"
SIZES = {"lengths": "car=4.5,truck=12,bus=14", "widths": "car=1.8,truck=2.5,bus=2.6"}


@pytest.fixture
def small(monkeypatch, tmp_path):
    """Streams every file, in chunks and pieces small enough that there are many of each;
    spills to a directory the test can look into."""
    monkeypatch.setattr(sumo_stream, "STREAM_BYTES", 0)
    monkeypatch.setattr(sumo_stream, "PIECE_ROWS", 2000)
    monkeypatch.setattr(sumo_stream, "TMP_DIR", str(tmp_path / "spill"))
    monkeypatch.setattr(sumo_xml, "STREAM_CHUNK", 20_000)
    monkeypatch.setattr(sumo_xml, "EXPAT_ROWS", 200)
    monkeypatch.setattr(sumo_xml, "_FEED", 4096)  # bytes expat parses between flushes
    monkeypatch.setattr(sumo_fcd, "CSV_BLOCK", 20_000)
    monkeypatch.setattr(sumo_fcd, "CHUNK_ROWS", 200)
    (tmp_path / "spill").mkdir()
    return tmp_path / "spill"


def write_fcd(path, rows, *, irregular=False, sized=False, drop_lane=()):
    """FCD of ``rows`` (dicts with t, id, x, y, angle, speed, type, lane, length, width), in
    their order within each time step; ``times`` with no rows become empty time steps."""
    rows = sorted(rows, key=lambda r: r["k"])  # stable: the order within a step is kept
    out = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    k = None
    for i, r in enumerate(rows):
        if r["k"] != k:
            if k is not None:
                out.append("    </timestep>")
            k = r["k"]
            out.append(f'    <timestep time="{r["t"]:.2f}">')
        if r.get("empty"):
            continue
        attrs = [("id", r["id"]), ("x", _num(r["x"])), ("y", f"{r['y']:.3f}")]
        attrs += [("angle", f"{r['angle']:.2f}"), ("type", r["type"])]
        attrs += [("speed", f"{r['speed']:.2f}"), ("pos", "1.00")]
        if i not in drop_lane:
            attrs.append(("lane", r["lane"]))
        attrs.append(("slope", "0.00"))
        if sized:
            attrs += [("length", f"{r['length']:.2f}"), ("width", f"{r['width']:.2f}")]
        if irregular and i % 7 == 3:
            attrs = attrs[::-1]
        text = " ".join(f'{a}="{v}"' for a, v in attrs)
        out.append(f"        <vehicle {text}/>")
    out += ["    </timestep>", "</fcd-export>"]
    data = ("\n".join(out) + "\n").encode()
    path.write_bytes(gzip.compress(data) if str(path).endswith(".gz") else data)
    return path


def _num(v) -> str:
    return v if isinstance(v, str) else f"{v:.3f}"


def write_csv(path, rows):
    names = ["timestep_time", "vehicle_id", "vehicle_x", "vehicle_y", "vehicle_angle"]
    names += ["vehicle_type", "vehicle_speed", "vehicle_lane"]
    lines = [";".join(names)]
    for r in sorted(rows, key=lambda r: r["k"]):
        if r.get("empty"):
            lines.append(f"{r['t']:.2f};;;;;;;")
            continue
        lines.append(
            f"{r['t']:.2f};{r['id']};{_num(r['x'])};{r['y']:.3f};{r['angle']:.2f};{r['type']};"
            f"{r['speed']:.2f};{r['lane']}"
        )
    path.write_text("\n".join(lines) + "\n")
    return path


@functools.cache
def _bundled_rows() -> tuple:
    return tuple(_rows_of_bundled())


def bundled_rows() -> list[dict]:
    return list(_bundled_rows())


def _rows_of_bundled():
    """The bundled table's ten scenes laid end to end as one FCD (front bumpers, SUMO
    angles): 59,489 rows of 452 vehicles, lanes of two edges, some on a junction."""
    table = read_tracks(BUNDLED)
    scenes = sorted(pc.unique(table["scene"]).to_pylist())
    c = {k: table[k].to_numpy(zero_copy_only=False) for k in table.column_names}
    s = np.searchsorted(scenes, c["scene"])
    h = c["heading"]
    front_x = c["x"] + c["length"] / 2 * np.cos(h)
    front_y = c["y"] + c["length"] / 2 * np.sin(h)
    angle = sumo.heading_to_sumo_angle(h)
    speed = np.hypot(c["vx"], c["vy"])
    k = s * 400 + c["frame"]
    for i in np.lexsort((c["y"], k)):  # per time step, vehicles in order of y
        lane = c["lane"][i]
        name = ":j_0_0" if i % 97 == 0 else f"{'ab'[int(s[i]) % 2]}_{4 - int(lane)}"
        yield (
            {
                "k": int(k[i]),
                "t": int(k[i]) / 10,
                "id": f"{scenes[s[i]][-5:]}.{c['source_id'][i]}",
                "x": front_x[i],
                "y": front_y[i],
                "angle": angle[i],
                "speed": speed[i],
                "type": str(c["agent_type"][i]),
                "lane": name,
                "length": c["length"][i],
                "width": c["width"][i],
            }
        )


def streamed(path, **opts):
    pieces = list(sumo.read_pieces([path], **opts))
    first = [p["agent_id"][0].as_py() for p in pieces]
    last = [p["agent_id"][-1].as_py() for p in pieces]
    assert first[0] == 0 and all(b + 1 == a for a, b in zip(first[1:], last[:-1], strict=True))
    for p, a, b in zip(pieces, first, last, strict=True):  # at most PIECE_ROWS rows,
        assert p.num_rows <= sumo_stream.PIECE_ROWS or a == b  # unless one vehicle has more
    return pa.concat_tables(pieces), len(pieces)


def outcome(fn):
    try:
        return fn()
    except InputError as e:
        return f"InputError: {e}"


@pytest.mark.parametrize("kind", ["xml", "irregular", "sized", "gz", "csv"])
def test_bundled_data_streamed_equals_whole(kind, small, tmp_path, monkeypatch):
    rows = bundled_rows() if kind != "gz" else bundled_rows()[:15_000]
    if kind == "csv":
        path = write_csv(tmp_path / "bundled.csv", rows)
    else:
        name = "bundled.xml.gz" if kind == "gz" else "bundled.xml"
        path = write_fcd(
            tmp_path / name, rows, irregular=kind == "irregular", sized=kind == "sized"
        )
    opts = {} if kind == "sized" else SIZES
    whole = sumo.read([path], **opts)
    assert whole.num_rows == len(rows)
    runs = []
    real = sumo_stream._Spill._spill
    monkeypatch.setattr(sumo_stream._Spill, "_spill", lambda s, rec: runs.append(1) or real(s, rec))
    got, n_pieces = streamed(path, **opts)
    assert got.equals(whole, check_metadata=True)
    assert n_pieces >= len(rows) // 2000 and len(runs) > 10
    assert os.listdir(small) == []


@st.composite
def fcd_cases(draw):
    """Vehicles entering and leaving, with gaps, on several lanes and junction lanes, in a
    shuffled order within each time step; time steps with gaps and empty ones; now and then a
    vehicle twice in a step or a value that is not a number."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n_vehicles = draw(st.integers(1, 25))
    n_steps = draw(st.integers(2, 60))
    step = draw(st.sampled_from([0.1, 0.04, 0.5, 1.0]))
    skipped = set(rng.choice(n_steps, size=n_steps // 5, replace=False).tolist()[1:])
    lanes = ["a_0", "a_1", "a_2", "b_0", "b_1", ":j_0_0", ":j_1_0", "c_3"]
    rows = []
    for v in range(n_vehicles):
        start = int(rng.integers(0, n_steps))
        end = int(rng.integers(start, n_steps))
        typ = str(rng.choice(["car", "truck", "bus", "car"]))
        x, y = rng.uniform(-500, 500, 2)
        angle = rng.uniform(0, 360)
        vid = f"v{rng.integers(0, 10**6)}.{v}"
        lane = str(rng.choice(lanes))
        for k in range(start, end + 1):
            if k in skipped or (k > start and rng.random() < 0.15):
                continue  # a gap in the vehicle's rows
            if rng.random() < 0.2:
                lane = str(rng.choice(lanes))
            speed = rng.uniform(0, 30)
            x += speed * step
            rows.append(
                {"k": k, "t": k * step, "id": vid, "x": x, "y": y, "angle": angle,
                 "speed": speed, "type": typ, "lane": lane, "length": 5.0, "width": 2.0,
                 "r": rng.random()}
            )  # fmt: skip
    rows.sort(key=lambda r: (r["k"], r["r"]))
    fault = draw(st.sampled_from([None] * 6 + ["duplicate", "value"]))
    if fault and rows:
        i = int(rng.integers(0, len(rows)))
        if fault == "duplicate":  # a vehicle twice in one time step
            rows.insert(i, dict(rows[i]))
        else:
            rows[i] = {**rows[i], "x": "1o7"}
    seen = {r["k"] for r in rows}
    for k in range(n_steps):
        if k not in seen and k not in skipped:
            rows.append({"k": k, "t": k * step, "empty": True})
    return rows


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    rows=fcd_cases(),
    kind=st.sampled_from(["xml", "irregular", "csv"]),
    opts=st.sampled_from([{}, {"velocity": "diff"}, {"anchor": "centre"}]),
    piece_rows=st.integers(1, 80),
    chunk=st.integers(300, 5000),
)
def test_generated_files_streamed_equal_whole(
    rows, kind, opts, piece_rows, chunk, small, tmp_path_factory, monkeypatch
):
    tmp = tmp_path_factory.mktemp("gen")
    monkeypatch.setattr(sumo_stream, "PIECE_ROWS", piece_rows)
    monkeypatch.setattr(sumo_xml, "STREAM_CHUNK", chunk)
    monkeypatch.setattr(sumo_xml, "EXPAT_ROWS", max(1, chunk // 100))
    monkeypatch.setattr(sumo_xml, "_FEED", max(64, chunk // 10))
    monkeypatch.setattr(sumo_fcd, "CSV_BLOCK", chunk)
    if kind == "csv":
        path = write_csv(tmp / "g.csv", rows)
    else:
        path = write_fcd(tmp / "g.xml", rows, irregular=kind == "irregular")
    opts = {**SIZES, **opts}
    whole = outcome(lambda: sumo.read([path], **opts))
    got = outcome(lambda: streamed(path, **opts)[0])
    if isinstance(whole, str):
        assert got == whole
    else:
        assert isinstance(got, pa.Table), got
        assert got.equals(whole, check_metadata=True)
    assert os.listdir(small) == []


def test_lane_attribute_on_some_vehicles_only(small, tmp_path):
    """Vehicles without a lane (the expat path, chunks with and without the column) get a
    null lane, as read whole."""
    rows = bundled_rows()[:3000]
    drop = set(range(0, 400)) | set(range(1000, 1003))
    path = write_fcd(tmp_path / "l.xml", rows, drop_lane=drop)
    whole = sumo.read([path], **SIZES)
    assert whole["lane"].null_count > 0
    got, _ = streamed(path, **SIZES)
    assert got.equals(whole)


def test_fast_path_declining_late_restarts_with_expat(small, tmp_path, monkeypatch):
    rows = bundled_rows()[:5000]
    path = write_fcd(tmp_path / "late.xml", rows)
    text = path.read_text()
    cut = text.rindex("<vehicle id=")
    path.write_text(text[:cut] + text[cut:].replace('pos="1.00"', 'pos="&#49;.00"', 1))
    calls = []
    real = sumo_stream._Spill._reset
    monkeypatch.setattr(sumo_stream._Spill, "_reset", lambda s: calls.append(1) or real(s))
    got, _ = streamed(path, **SIZES)
    assert len(calls) == 2  # the start, and the restart with expat
    assert got.equals(sumo.read([path], **SIZES))


# ---- errors: word for word those of the whole-file reader


def bad_files(tmp_path):
    rows = bundled_rows()[:4000]
    good = write_fcd(tmp_path / "good.xml", rows).read_text()
    lines = good.splitlines(keepends=True)
    late = [i for i, line in enumerate(lines) if "<vehicle" in line][-20]  # near the end

    def variant(name, text):
        (tmp_path / name).write_text(text)
        return tmp_path / name

    def at_line(i, pattern, new):
        out = list(lines)
        out[i], n = re.subn(pattern, new, out[i], count=1)
        assert n == 1, out[i]
        return "".join(out)

    third_step = re.findall(r'<timestep time="([^"]*)"', good)[2]
    yield variant("value.xml", at_line(late, r' x="', ' x="1o7'))
    yield variant("missing.xml", at_line(late, r' y="', ' why="'))
    yield variant("cut.xml", good[: len(good) * 2 // 3])
    yield variant("nospeed.xml", good.replace(' speed="', ' sped="'))
    yield variant("type.xml", at_line(late, r'type="\w+"', 'type="lorry"'))
    yield variant("lane.xml", at_line(late, r'lane="[^"]*"', 'lane="nolane"'))
    yield variant("step.xml", good.replace(third_step, f"{float(third_step) + 0.05:.2f}"))
    yield variant("dup.xml", good.replace("</timestep>", lines[3].rstrip("\n") + "</timestep>", 1))
    yield variant("root.xml", good.replace("fcd-export", "routes"))


def test_errors_are_the_whole_readers(small, tmp_path):
    for path in bad_files(tmp_path):
        with pytest.raises(InputError) as whole:
            sumo.read([path], **SIZES)
        with pytest.raises(InputError) as got:
            list(sumo.read_pieces([path], **SIZES))
        assert str(got.value) == str(whole.value), path.name
        assert str(path) in str(got.value) and "\n" not in str(got.value)
        assert os.listdir(small) == [], path.name
    csv = write_csv(tmp_path / "cut.csv", bundled_rows()[:4000])
    text = csv.read_text()
    csv.write_text(text[: text.index("\n", len(text) // 2) + 20])  # a row cut short
    with pytest.raises(InputError) as whole:
        sumo.read([csv], **SIZES)
    with pytest.raises(InputError) as got:
        list(sumo.read_pieces([csv], **SIZES))
    assert str(got.value) == str(whole.value)


def test_structure_errors_are_raised_without_reading_whole(small, tmp_path, monkeypatch):
    """A truncated or malformed file is worded by the streaming parse itself (memory stays
    bounded); only a bad value needs the whole-file read for its row and line."""
    files = {p.name: p for p in bad_files(tmp_path)}
    whole = []
    real = sumo_stream.read_file
    monkeypatch.setattr(sumo_stream, "read_file", lambda *a, **k: whole.append(1) or real(*a, **k))
    for name in ("cut.xml", "nospeed.xml", "root.xml"):
        with pytest.raises(InputError, match="truncated|missing column|root element"):
            list(sumo.read_pieces([files[name]], **SIZES))
    assert whole == []
    with pytest.raises(InputError, match="is not a number"):
        list(sumo.read_pieces([files["value.xml"]], **SIZES))
    assert whole == [1]


def test_spill_directory_is_removed_on_every_exit(small, tmp_path, monkeypatch):
    path = write_fcd(tmp_path / "b.xml", bundled_rows()[:5000])
    pieces = sumo.read_pieces([path], **SIZES)
    next(pieces)
    assert len(os.listdir(small)) == 1  # a spill directory while pieces are read
    pieces.close()  # the consumer stops early
    assert os.listdir(small) == []

    def boom(*a, **k):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(sumo_stream, "assemble", boom)
    with pytest.raises(RuntimeError, match="interrupted"):
        list(sumo.read_pieces([path], **SIZES))
    assert os.listdir(small) == []


def test_a_full_disk_is_one_line(small, tmp_path, monkeypatch):
    path = write_fcd(tmp_path / "b.xml", bundled_rows()[:5000])

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sumo_stream.np, "save", full)
    with pytest.raises(InputError, match="cannot spill rows .*No space left on device") as e:
        list(sumo.read_pieces([path], **SIZES))
    assert "\n" not in str(e.value) and str(path) in str(e.value)
    assert os.listdir(small) == []


def test_small_files_are_read_whole(tmp_path, monkeypatch):
    path = write_fcd(tmp_path / "b.xml", bundled_rows()[:2000])
    monkeypatch.setattr(sumo_stream, "_Spill", None)  # not used for a file this small
    (piece,) = sumo.read_pieces([path], **SIZES)
    assert piece.equals(sumo.read([path], **SIZES))


def test_convert_streams_into_the_same_table(small, tmp_path):
    rows = bundled_rows()[:20_000]
    path = write_fcd(tmp_path / "b.xml", rows)
    options = {"lengths": SIZES["lengths"], "widths": SIZES["widths"]}
    summary = pipeline.convert("sumo", [str(path)], tmp_path / "streamed.parquet", **options)
    assert summary["rows"] == len(rows)
    whole = sumo.read([path], **SIZES)
    assert read_tracks(tmp_path / "streamed.parquet").equals(whole)
    assert sum(p.num_rows for p in formats.read_pieces("sumo", [path], **options)) == len(rows)
