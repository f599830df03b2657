"""Tests for the NGSIM reader: fixtures in the documented formats, written into tmp_path."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.data import formats
from cdstraj_jax.data.formats import ngsim
from cdstraj_jax.errors import InputError

FT = 0.3048
COLUMNS = ngsim.COLUMNS
EXTRA = ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement")


def row(vid, frame, local_x, local_y, *, length=15.0, width=6.0, cls=2, lane=2, origin=None):
    """One NGSIM row (18 values, feet) in file order."""
    gtime = (1118847000000 if origin is None else origin) + 100 * frame
    return [vid, frame, 50, gtime, local_x, local_y, 6451000.0 + local_x, 1873000.0 + local_y,
            length, width, cls, 30.0, 0.0, lane, 0, 0, 0.0, 0.0]  # fmt: skip


def fmt(v) -> str:
    return str(v) if isinstance(v, int) else repr(float(v))


def write_ws(path: Path, rows, *, header: bool = False) -> Path:
    """The raw .txt layout: runs of spaces, no header, leading blanks."""
    lines = ["  ".join(COLUMNS)] if header else []
    lines += ["   " + "    ".join(fmt(v) for v in r) + "  " for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_csv(path: Path, rows, *, header=True, location=None, extra=False, order=None) -> Path:
    """The data.transportation.gov export: comma-separated, header, optional extras."""
    names = list(COLUMNS)
    if extra:
        names = names[:14] + list(EXTRA) + names[14:]
    if location is not None:
        names.append("Location")
    records = []
    for i, r in enumerate(rows):
        values = dict(zip(COLUMNS, [fmt(v) for v in r], strict=True))
        values.update({e: "" for e in EXTRA})
        if location is not None:
            values["Location"] = location[i] if isinstance(location, list) else location
        records.append(values)
    names = order or names
    lines = [",".join(names)] if header else []
    lines += [",".join(rec[n] for n in names) for rec in records]
    path.write_text("\n".join(lines) + "\n")
    return path


def straight(vid, frames, x0, y0, vx_ft, vy_ft=0.0, **kw):
    """Rows of a vehicle moving at constant velocity; vx_ft is longitudinal (Local_Y), ft/s."""
    return [row(vid, f, x0 + vy_ft * 0.1 * (f - frames[0]), y0 + vx_ft * 0.1 * (f - frames[0]),
                **kw) for f in frames]  # fmt: skip


def fresh(parent: Path, name: str) -> Path:
    """A new sub-directory (files in different directories may share a stem)."""
    path = parent / name
    path.mkdir()
    return path


def col(table, name):
    return table.column(name).to_pylist()


def test_whitespace_file_exact_values(tmp_path):
    rows = straight(7, range(100, 104), 12.0, 50.0, 40.0, 2.0, lane=3, cls=3)
    rows += straight(2, range(101, 103), 6.0, 10.0, 30.0, lane=1, cls=1, length=7.0, width=3.0)
    path = write_ws(tmp_path / "trajectories-0750am-0805am.txt", rows)
    t = ngsim.read([path])
    assert col(t, "agent_id") == [2, 2, 7, 7, 7, 7]
    assert col(t, "source_id") == ["2", "2", "7", "7", "7", "7"]
    assert col(t, "frame") == [101, 102, 100, 101, 102, 103]
    assert col(t, "t") == [10.1, 10.2, 10.0, 10.1, 10.2, 10.3]
    assert set(col(t, "scene")) == {"trajectories-0750am-0805am"}
    assert set(col(t, "dataset")) == {"ngsim"}
    np.testing.assert_allclose(col(t, "x")[2:], [50.0 * FT, 54.0 * FT, 58.0 * FT, 62.0 * FT])
    np.testing.assert_allclose(col(t, "y")[2:], [-12.0 * FT, -12.2 * FT, -12.4 * FT, -12.6 * FT])
    np.testing.assert_allclose(col(t, "vx"), [30 * FT] * 2 + [40 * FT] * 4)
    # Local_X grows to the right, so a vehicle drifting right has vy < 0 (y points left).
    np.testing.assert_allclose(col(t, "vy"), [0.0] * 2 + [-2 * FT] * 4, atol=1e-9)
    np.testing.assert_allclose(col(t, "heading")[2:], [math.atan2(-2.0, 40.0)] * 4)
    np.testing.assert_allclose(col(t, "heading")[:2], [0.0, 0.0], atol=1e-12)
    assert col(t, "lane") == [1, 1, 3, 3, 3, 3]
    np.testing.assert_allclose(col(t, "length"), [7 * FT] * 2 + [15 * FT] * 4)
    np.testing.assert_allclose(col(t, "width"), [3 * FT] * 2 + [6 * FT] * 4)
    assert col(t, "agent_type") == ["motorcycle"] * 2 + ["truck"] * 4
    assert ngsim.duplicates_dropped(t) == 0


def test_registry_and_path_forms(tmp_path):
    path = write_ws(tmp_path / "a.txt", straight(1, range(5), 5.0, 0.0, 30.0))
    a = formats.read("ngsim", [path])
    assert a.equals(ngsim.read(str(path)))
    assert a.equals(ngsim.read(path))


def test_velocity_is_a_centred_difference_over_the_window(tmp_path):
    local_y = [0.0, 1.0, 4.0, 9.0, 16.0, 25.0]  # x = y_ft^2-ish: accelerating
    rows = [row(1, f, 5.0, ly) for f, ly in enumerate(local_y)]
    path = write_ws(tmp_path / "acc.txt", rows)
    t1 = ngsim.read([path], velocity_window=1)
    expect1 = np.array([1.0, 2.0, 4.0, 6.0, 8.0, 9.0]) / 0.1 * FT
    np.testing.assert_allclose(col(t1, "vx"), expect1)
    t2 = ngsim.read([path], velocity_window=2)
    y = np.array(local_y)
    lo, hi = np.array([0, 0, 0, 1, 2, 3]), np.array([2, 3, 4, 5, 5, 5])
    expect2 = (y[hi] - y[lo]) / ((hi - lo) * 0.1) * FT
    np.testing.assert_allclose(col(t2, "vx"), expect2)


def test_heading_is_held_through_a_stop(tmp_path):
    # Moves diagonally, stops for several frames, then moves again.
    pos = [(0, 0), (1, 10), (2, 20), (2, 20), (2, 20), (2, 20), (2, 20), (3, 30)]
    rows = [row(1, f, lx, ly) for f, (lx, ly) in enumerate(pos)]
    t = ngsim.read([write_ws(tmp_path / "stop.txt", rows)], velocity_window=1)
    heading = np.array(col(t, "heading"))
    moving = math.atan2(-1.0, 10.0)
    np.testing.assert_allclose(heading[[0, 1]], moving)
    np.testing.assert_allclose(heading[3:6], heading[2])  # stationary rows keep it
    assert np.hypot(col(t, "vx")[4], col(t, "vy")[4]) == 0.0


def test_comma_export_with_header_extras_and_locations(tmp_path):
    rows = straight(5, range(10, 13), 12.0, 100.0, 40.0) + straight(5, range(10, 13), 24, 0, 50)
    location = ["us-101"] * 3 + ["i-80"] * 3
    path = write_csv(tmp_path / "Next_Generation.csv", rows, location=location, extra=True)
    t = ngsim.read([path])
    assert col(t, "scene") == ["Next_Generation_i-80"] * 3 + ["Next_Generation_us-101"] * 3
    assert col(t, "agent_id") == [5] * 6  # the same Vehicle_ID in two locations is fine
    np.testing.assert_allclose(col(t, "y"), [-24 * FT] * 3 + [-12 * FT] * 3)


def test_location_with_several_recordings_is_split_by_frame_zero_epoch(tmp_path):
    early = straight(3, range(10, 13), 12.0, 0.0, 30.0, origin=1118847000000)
    late = straight(3, range(10, 13), 20.0, 0.0, 30.0, origin=1118847000000 + 900_000)
    path = write_csv(tmp_path / "export.csv", late + early, location="us-101")
    t = ngsim.read([path])
    assert sorted(set(col(t, "scene"))) == [
        "export_us-101_20050615T145001Z",
        "export_us-101_20050615T150501Z",
    ]
    assert col(t, "y")[:3] == [-12 * FT] * 3  # the earlier recording sorts first


def test_comma_and_whitespace_variants_agree(tmp_path):
    rows = straight(4, range(3, 9), 10.0, 20.0, 35.0, 1.0) + straight(9, range(0, 4), 3, 4, 20)
    shuffled = ["Local_Y", "Frame_ID", "v_Width", "v_length", "v_Class", "Vehicle_ID", "Lane_ID",
                "Local_X", "Global_Time"]  # fmt: skip
    variants = {
        "ws": write_ws(fresh(tmp_path, "ws") / "rec.txt", rows),
        "wsh": write_ws(fresh(tmp_path, "wsh") / "rec.txt", rows, header=True),
        "csv": write_csv(fresh(tmp_path, "csv") / "rec.csv", rows),
        "csvn": write_csv(fresh(tmp_path, "csvn") / "rec.csv", rows, header=False),
        "csvo": write_csv(fresh(tmp_path, "csvo") / "rec.csv", rows, order=shuffled),
    }
    tables = {k: ngsim.read([p]) for k, p in variants.items()}
    for k, table in tables.items():
        assert table.equals(tables["ws"]), k


def test_case_insensitive_header_and_crlf(tmp_path):
    rows = straight(1, range(3), 10.0, 0.0, 30.0)
    header = ",".join(c.upper() if i % 2 else c.lower() for i, c in enumerate(COLUMNS))
    body = "\r\n".join(",".join(fmt(v) for v in r) for r in rows)
    path = tmp_path / "crlf.csv"
    path.write_bytes(("\ufeff" + header + "\r\n" + body + "\r\n").encode())
    t = ngsim.read([path])
    assert col(t, "frame") == [0, 1, 2]


def test_exact_duplicate_rows_are_dropped_and_counted(tmp_path):
    rows = straight(1, range(5), 10.0, 0.0, 30.0) + straight(2, range(5), 20.0, 0.0, 30.0)
    dup = rows + [rows[2], rows[7], rows[2]]
    clean = ngsim.read([write_ws(tmp_path / "clean.txt", rows)])
    for writer, name in ((write_ws, "d.txt"), (write_csv, "d.csv")):
        t = ngsim.read([writer(tmp_path / name, dup)])
        assert ngsim.duplicates_dropped(t) == 3
        assert t.num_rows == 10
        assert t.drop_columns(["scene"]).equals(clean.drop_columns(["scene"]))


def test_conflicting_duplicate_rows_raise_naming_both_lines(tmp_path):
    rows = straight(1, range(5), 10.0, 0.0, 30.0)
    bad = rows + [row(1, 2, 10.0, 99.0)]
    for writer, name, first in ((write_ws, "c.txt", 3), (write_csv, "c.csv", 4)):
        path = writer(tmp_path / name, bad)
        with pytest.raises(InputError) as e:
            ngsim.read([path])
        msg = str(e.value)
        assert str(path) in msg and "'Local_Y'" in msg
        assert f"line {first} and line {first + 3}" in msg
        assert "Vehicle_ID 1" in msg and "Frame_ID 2" in msg


def test_metric_file_with_units_m(tmp_path):
    rows = [row(1, f, 3.0, 10.0 + f, length=4.5, width=1.8) for f in range(4)]
    t = ngsim.read([write_ws(tmp_path / "m.txt", rows)], units="m")
    np.testing.assert_allclose(col(t, "x"), [10.0, 11.0, 12.0, 13.0])
    np.testing.assert_allclose(col(t, "y"), [-3.0] * 4)
    np.testing.assert_allclose(col(t, "vx"), [10.0] * 4)
    np.testing.assert_allclose(col(t, "width"), [1.8] * 4)


@pytest.mark.parametrize(
    ("units", "width", "phrase"),
    [("ft", 1.8, "looks like metres"), ("m", 6.0, "looks like feet")],
)
def test_unit_mismatch_raises(tmp_path, units, width, phrase):
    rows = [
        row(1, f, 3.0, 10.0 + f, length=4.5 if width < 3 else 15, width=width) for f in range(3)
    ]
    path = write_ws(tmp_path / "u.txt", rows)
    with pytest.raises(InputError, match=phrase) as e:
        ngsim.read([path], units=units)
    assert str(path) in str(e.value) and "'v_Width'" in str(e.value)


def test_lane_zero_is_unknown_and_odd_class_is_unknown(tmp_path):
    rows = [row(1, 0, 3.0, 0.0, lane=0, cls=9), row(1, 1, 3.0, 3.0, lane=4, cls=9)]
    t = ngsim.read([write_ws(tmp_path / "l.txt", rows)])
    assert col(t, "lane") == [None, 4]
    assert col(t, "agent_type") == ["unknown", "unknown"]


def test_several_files_concatenate_and_a_repeated_stem_raises(tmp_path):
    a = write_ws(tmp_path / "a.txt", straight(1, range(3), 5.0, 0.0, 30.0))
    b = write_ws(tmp_path / "b.txt", straight(1, range(3), 5.0, 0.0, 30.0) * 2)
    t = ngsim.read([b, a])
    assert col(t, "scene") == ["a"] * 3 + ["b"] * 3
    assert ngsim.duplicates_dropped(t) == 3
    a2 = write_ws(fresh(tmp_path, "sub") / "a.txt", straight(1, range(3), 5.0, 0.0, 30.0))
    with pytest.raises(InputError, match="scene 'a' also comes from"):
        ngsim.read([a, a2])


def _lines(rows):
    return ["   " + "    ".join(fmt(v) for v in r) for r in rows]


GOOD = [row(1, f, 10.0, 3.0 * f) for f in range(4)]


def _replace(rows, i, j, text):
    out = [[fmt(v) for v in r] for r in rows]
    out[i][j] = text
    return out


@pytest.mark.parametrize(
    ("name", "content", "expect"),
    [
        ("empty.txt", "", ["file is empty"]),
        ("blank.txt", "\n  \n", ["file is empty"]),
        ("header_only.csv", ",".join(COLUMNS) + "\n", ["no data rows"]),
        (
            "nonnum.txt",
            "\n".join("  ".join(r) for r in _replace(GOOD, 2, 4, "abc")),
            ["column 'Local_X' line 3", "'abc'", "not a number"],
        ),
        (
            "nonnum.csv",
            ",".join(COLUMNS) + "\n" + "\n".join(",".join(r) for r in _replace(GOOD, 1, 5, "x")),
            ["column 'Local_Y' line 3", "'x'", "not a number"],
        ),
        (
            "nan.txt",
            "\n".join("  ".join(r) for r in _replace(GOOD, 3, 5, "nan")),
            ["column 'Local_Y' line 4", "not finite"],
        ),
        (
            "inf.txt",
            "\n".join("  ".join(r) for r in _replace(GOOD, 0, 9, "inf")),
            ["column 'v_Width' line 1", "not finite"],
        ),
        (
            "empty_cell.csv",
            ",".join(COLUMNS) + "\n" + "\n".join(",".join(r) for r in _replace(GOOD, 2, 0, "")),
            ["column 'Vehicle_ID' line 4", "missing value"],
        ),
        (
            "frac.txt",
            "\n".join("  ".join(r) for r in _replace(GOOD, 1, 1, "2.5")),
            ["column 'Frame_ID' line 2", "not an integer"],
        ),
        (
            "trunc.txt",
            "\n".join(_lines(GOOD)) + "\n   1   4   50   1118847000400   10.0",
            ["line 5", "5 fields, expected 18", "truncated"],
        ),
        (
            "trunc.csv",
            ",".join(COLUMNS)
            + "\n"
            + "\n".join(",".join(fmt(v) for v in r) for r in GOOD)
            + "\n1,4,50,1118847000400,10.0",
            ["line 6", "5 fields, expected 18", "truncated"],
        ),
        (
            "short.txt",
            "\n".join("  ".join(fmt(v) for v in r[:16]) for r in GOOD),
            ["line 1", "16 fields", "expected the 18 NGSIM columns"],
        ),
        (
            "missing.csv",
            ",".join(c for c in COLUMNS if c != "Local_Y")
            + "\n"
            + "\n".join(
                ",".join(fmt(v) for k, v in zip(COLUMNS, r, strict=True) if k != "Local_Y")
                for r in GOOD
            ),
            ["missing NGSIM column(s) ['Local_Y']", "the file has columns", "'Local_X'"],
        ),
    ],  # fmt: skip
)
def test_bad_input_raises_one_line_input_error(tmp_path, name, content, expect):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(InputError) as e:
        ngsim.read([path])
    msg = str(e.value)
    assert msg.startswith(str(path) + ": ") and "\n" not in msg
    for piece in expect:
        assert piece in msg


def test_missing_file_and_bad_options(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        ngsim.read([tmp_path / "nope.txt"])
    path = write_ws(tmp_path / "a.txt", GOOD)
    with pytest.raises(InputError, match="units"):
        ngsim.read([path], units="yd")
    with pytest.raises(InputError, match="velocity_window"):
        ngsim.read([path], velocity_window=0)
    with pytest.raises(InputError, match="no input files"):
        ngsim.read([])


_vehicle = st.tuples(
    st.integers(1, 50),  # vehicle id
    st.integers(0, 200),  # first frame
    st.integers(1, 6),  # frames
    st.floats(1.0, 70.0),  # Local_X, ft
    st.floats(0.0, 2000.0),  # Local_Y, ft
    st.floats(0.0, 90.0),  # speed, ft/s
)


def _random_rows(vehicles):
    rows, seen = [], set()
    for vid, f0, nf, lx, ly, speed in vehicles:
        if vid in seen:
            continue
        seen.add(vid)
        rows += straight(vid, range(f0, f0 + nf), round(lx, 3), round(ly, 3), round(speed, 2))
    return rows


@settings(max_examples=25, deadline=None)
@given(st.lists(_vehicle, min_size=1, max_size=5), st.randoms(use_true_random=False))
def test_property_row_order_does_not_matter(vehicles, rng):
    rows = _random_rows(vehicles)
    shuffled = list(rows)
    rng.shuffle(shuffled)
    with tempfile.TemporaryDirectory() as d:
        a = ngsim.read([write_ws(fresh(Path(d), "a") / "r.txt", rows)])
        b = ngsim.read([write_csv(fresh(Path(d), "b") / "r.csv", shuffled)])
    assert a.equals(b)


@settings(max_examples=25, deadline=None)
@given(st.lists(_vehicle, min_size=1, max_size=4))
def test_property_feet_and_metres_agree(vehicles):
    rows = _random_rows(vehicles)
    metric = [list(r) for r in rows]
    for r in metric:
        for j in (4, 5, 8, 9):
            r[j] = r[j] * FT
    with tempfile.TemporaryDirectory() as d:
        ft = ngsim.read([write_ws(Path(d) / "r.txt", rows)])
        m = ngsim.read([write_ws(fresh(Path(d), "m") / "r.txt", metric)], units="m")
    for name in ("x", "y", "vx", "vy", "length", "width"):
        np.testing.assert_allclose(col(ft, name), col(m, name), rtol=1e-9, atol=1e-9)
    for name in ("agent_id", "frame", "t", "lane", "agent_type", "scene"):
        assert col(ft, name) == col(m, name)


def test_cli_text_options_are_coerced(tmp_path):
    path = write_ws(tmp_path / "a.txt", GOOD)
    assert ngsim.read([path], velocity_window="1").equals(ngsim.read([path], velocity_window=1))
    with pytest.raises(InputError, match="option velocity_window='1.5'"):
        ngsim.read([path], velocity_window="1.5")


def test_location_without_global_time(tmp_path):
    rows = straight(5, range(3), 12.0, 0.0, 40.0)
    names = [c for c in COLUMNS if c != "Global_Time"]
    path = write_csv(tmp_path / "e.csv", rows, location="peachtree", order=names + ["Location"])
    assert set(col(ngsim.read([path]), "scene")) == {"e_peachtree"}


# --------------------------------------------------------------------------------------------
# NGSIM text export (cdstraj_jax.data.formats.ngsim_text): the reader's inverse


def _bundled():
    from cdstraj_jax.data.bundled import SUMO_HIGHWAY, bundled_tracks_path
    from cdstraj_jax.data.schema import read_tracks

    return read_tracks(bundled_tracks_path(SUMO_HIGHWAY))


def test_write_ngsim_round_trips_through_the_reader(tmp_path):
    import pyarrow.compute as pc

    from cdstraj_jax.data.formats.ngsim_text import write_ngsim

    tracks = _bundled()
    tracks = tracks.filter(pc.less(tracks.column("t"), 100.0))  # 10 s of each of the 10 scenes
    scenes = sorted(set(col(tracks, "scene")))
    paths = write_ngsim(tracks, tmp_path, block_rows=777)  # blocks end inside scenes
    assert paths == [tmp_path / f"{s}.txt" for s in scenes]
    first = paths[0].read_text().splitlines()[0].split()
    assert len(first) == len(COLUMNS) and all(
        v.lstrip("-").replace(".", "").isdigit() for v in first
    )
    back = ngsim.read(paths)
    assert back.num_rows == tracks.num_rows
    for name in ("scene", "agent_id", "frame", "t", "lane", "agent_type"):
        assert col(back, name) == col(tracks, name), name
    for name in ("x", "y", "length", "width"):
        np.testing.assert_allclose(col(back, name), col(tracks, name), rtol=0, atol=1e-3)
    # The reader re-derives velocities from positions over +-0.5 s: close, not equal.
    dv = np.hypot(
        np.subtract(col(back, "vx"), col(tracks, "vx")),
        np.subtract(col(back, "vy"), col(tracks, "vy")),
    )
    assert np.median(dv) < 0.2 and np.percentile(dv, 90) < 1.0
    # One block or many: the same bytes.
    again = write_ngsim(tracks, tmp_path / "one", block_rows=10**9)
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in paths]


def test_write_ngsim_columns_classes_and_refusals(tmp_path):
    import pyarrow as pa
    import pyarrow.compute as pc

    from cdstraj_jax.data.formats.ngsim_text import write_ngsim

    tracks = _bundled()
    first = tracks.column("agent_id")[0].as_py()
    keep = pc.and_(
        pc.equal(tracks.column("scene"), "sumo_highway_seed0"),
        pc.equal(tracks.column("agent_id"), first),
    )
    one = tracks.filter(keep).slice(0, 3)
    one = one.set_column(
        one.schema.get_field_index("lane"), "lane", pa.array([2, None, 3], pa.int32())
    )
    one = one.set_column(
        one.schema.get_field_index("agent_type"), "agent_type", pa.array(["bus"] * 3)
    )
    (path,) = write_ngsim(one, tmp_path)
    rows = np.loadtxt(path, ndmin=2)
    assert rows.shape == (3, len(COLUMNS))
    get = {c: rows[:, j] for j, c in enumerate(COLUMNS)}
    t = np.array(col(one, "t"))
    np.testing.assert_array_equal(get["Vehicle_ID"], [first] * 3)
    np.testing.assert_array_equal(get["Frame_ID"], np.round(t * 10))
    np.testing.assert_array_equal(get["Global_Time"], np.round(t * 1000))
    np.testing.assert_array_equal(get["Total_Frames"], [3, 3, 3])
    np.testing.assert_array_equal(get["Lane_ID"], [2, 0, 3])
    np.testing.assert_array_equal(get["v_Class"], [2, 2, 2])  # bus: written as a car
    np.testing.assert_allclose(get["Local_Y"], np.array(col(one, "x")) / FT, atol=5e-4)
    np.testing.assert_allclose(get["Local_X"], -np.array(col(one, "y")) / FT, atol=5e-4)
    speed = np.hypot(col(one, "vx"), col(one, "vy"))
    np.testing.assert_allclose(get["v_Vel"], speed / FT, atol=5e-4)
    assert col(ngsim.read([path]), "lane") == [2, None, 3]
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_ngsim(one, tmp_path)
    assert write_ngsim(one, tmp_path, overwrite=True) == [path]
    shifted = one.set_column(one.schema.get_field_index("t"), "t", pc.add(one.column("t"), 0.04))
    with pytest.raises(InputError, match="not on the 0.1 s grid"):
        write_ngsim(shifted, tmp_path / "off")
    assert not (tmp_path / "off" / "sumo_highway_seed0.txt").exists()
    with pytest.raises(InputError, match="missing track column"):
        write_ngsim(one.drop_columns(["lane"]), tmp_path / "x")
