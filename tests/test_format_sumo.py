"""The SUMO FCD reader: hand-written XML/CSV/Parquet fixtures with known values."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.data import formats
from cdstraj_jax.data.formats import sumo, sumo_net, sumo_xml
from cdstraj_jax.data.schema import TRACK_SCHEMA, map_string_ids
from cdstraj_jax.errors import InputError

ATTRS = ("x", "y", "angle", "type", "speed", "pos", "lane", "slope")

# (time, id, front x, front y, angle deg, type, speed, lane)
ROWS = [
    (0.0, "car.0", 105.0, -5.0, 90.0, "car", 20.0, "e1_0"),
    (0.0, "hgv.0", 50.0, 20.0, 0.0, "hgv", 10.0, "e2_1"),
    (0.1, "hgv.0", 50.0, 21.0, 0.0, "hgv", 10.0, "e2_1"),
    (0.1, "car.0", 107.0, -5.0, 90.0, "car", 20.0, ":j_0_0"),
    (0.1, "def.0", 10.0, 10.0, 225.0, "DEFAULT_VEHTYPE", 2.0, "e1_2"),
    (0.2, "car.0", 109.0, -4.0, 90.0, "car", 20.0, "e1_1"),
    (0.2, "def.0", 8.59, 8.59, 225.0, "DEFAULT_VEHTYPE", 2.0, "e1_2"),
]
TIMES = (0.0, 0.1, 0.2, 0.3)  # 0.3 has no vehicles

VTYPES = """<routes>
    <vType id="car" vClass="passenger" length="5.0" width="1.8"/>
    <vTypeDistribution id="mix">
        <vType id="hgv" vClass="truck" length="12.0" width="2.5" probability="1"/>
    </vTypeDistribution>
    <vType id="bus" vClass="bus"/>
</routes>
"""

NET = """<net version="1.20" junctionCornerDetail="5">
    <edge id=":j_0" function="internal">
        <lane id=":j_0_0" index="0" speed="30" length="3"/>
    </edge>
    <edge id="e1" from="a" to="j" priority="1">
        <lane id="e1_0" index="0" speed="30" length="100"/>
        <lane id="e1_1" index="1" speed="30" length="100"/>
        <lane id="e1_2" index="2" speed="30" length="100"/>
    </edge>
    <edge id="e2" from="j" to="b" priority="1">
        <lane id="e2_0" index="0" speed="30" length="100"/>
        <lane id="e2_1" index="1" speed="30" length="100">
            <param key="cdstraj.lane" value="7"/>
        </lane>
    </edge>
</net>
"""


def fcd_xml(rows=ROWS, times=TIMES, header: str = "") -> str:
    """SUMO-style FCD XML (the layout ``sumo --fcd-output`` writes)."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', *([header] if header else []), "<fcd-export>"]
    for t in times:
        these = [r for r in rows if r[0] == t]
        if not these:
            out.append(f'    <timestep time="{t:.2f}"/>')
            continue
        out.append(f'    <timestep time="{t:.2f}">')
        for _, vid, x, y, a, typ, v, lane in these:
            out.append(
                f'        <vehicle id="{vid}" x="{x:.2f}" y="{y:.2f}" angle="{a:.2f}" '
                f'type="{typ}" speed="{v:.2f}" pos="0.00" lane="{lane}" slope="0.00"/>'
            )
        out.append("    </timestep>")
    out.append("</fcd-export>")
    return "\n".join(out) + "\n"


def fcd_csv(rows=ROWS, times=TIMES) -> str:
    """SUMO 1.28-style FCD CSV (empty time steps as rows with empty vehicle fields)."""
    cols = ["timestep_time", "vehicle_id"] + [f"vehicle_{a}" for a in ATTRS]
    out = [";".join(cols)]
    for t in times:
        these = [r for r in rows if r[0] == t]
        if not these:
            out.append(f"{t:.2f}" + ";" * (len(cols) - 1))
        for _, vid, x, y, a, typ, v, lane in these:
            out.append(f"{t:.2f};{vid};{x:.2f};{y:.2f};{a:.2f};{typ};{v:.2f};0.00;{lane};0.00")
    return "\n".join(out) + "\n"


@pytest.fixture
def files(tmp_path):
    (tmp_path / "types.rou.xml").write_text(VTYPES)
    (tmp_path / "net.net.xml").write_text(NET)
    (tmp_path / "run.xml").write_text(fcd_xml())
    (tmp_path / "csv").mkdir()
    (tmp_path / "csv" / "run.csv").write_text(fcd_csv())
    return tmp_path


def by_agent(table, source_id):
    rows = [r for r in table.to_pylist() if r["source_id"] == source_id]
    assert rows, source_id
    return rows


def test_known_values(files):
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml")
    assert table.schema.equals(TRACK_SCHEMA, check_metadata=False)
    assert set(table.column("dataset").to_pylist()) == {"sumo"}
    assert set(table.column("scene").to_pylist()) == {"run"}

    car = by_agent(table, "car.0")
    assert [r["frame"] for r in car] == [0, 1, 2]
    assert [r["t"] for r in car] == pytest.approx([0.0, 0.1, 0.2])
    # angle 90 (east) -> heading 0; front bumper 105 -> centre 105 - 5/2.
    assert [r["x"] for r in car] == pytest.approx([102.5, 104.5, 106.5])
    assert [r["y"] for r in car] == pytest.approx([-5.0, -5.0, -4.0])
    assert all(r["heading"] == pytest.approx(0.0) for r in car)
    assert all(r["vx"] == pytest.approx(20.0) and r["vy"] == pytest.approx(0.0) for r in car)
    assert all((r["length"], r["width"], r["agent_type"]) == (5.0, 1.8, "car") for r in car)

    hgv = by_agent(table, "hgv.0")  # inside a vTypeDistribution; north: heading pi/2
    assert [r["heading"] for r in hgv] == pytest.approx([math.pi / 2] * 2)
    assert [(r["x"], r["y"]) for r in hgv] == [
        pytest.approx((50.0, 14.0)),
        pytest.approx((50.0, 15.0)),
    ]
    assert [(r["vx"], r["vy"]) for r in hgv] == [pytest.approx((0.0, 10.0), abs=1e-12)] * 2
    assert (hgv[0]["length"], hgv[0]["width"], hgv[0]["agent_type"]) == (12.0, 2.5, "truck")

    dflt = by_agent(table, "def.0")  # SUMO's built-in type: 5.0 x 1.8; angle 225 = south-west
    assert [r["heading"] for r in dflt] == pytest.approx([-3 * math.pi / 4] * 2)
    c = 2.5 / math.sqrt(2)
    assert (dflt[0]["x"], dflt[0]["y"]) == pytest.approx((10.0 + c, 10.0 + c))
    assert (dflt[0]["vx"], dflt[0]["vy"]) == pytest.approx((-math.sqrt(2), -math.sqrt(2)))
    assert (dflt[0]["length"], dflt[0]["width"], dflt[0]["agent_type"]) == (5.0, 1.8, "car")
    assert [r["frame"] for r in dflt] == [1, 2]


def test_id_mapping_matches_map_string_ids(files):
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml")
    file_order = [r[1] for r in ROWS]
    ints, originals = map_string_ids(file_order)
    expected = dict(zip(file_order, ints.tolist(), strict=True))
    for r in table.to_pylist():
        assert r["agent_id"] == expected[r["source_id"]]
        assert originals[r["agent_id"]] == r["source_id"]


def test_lane_numbering_inferred(files):
    # No net: e1 has indices 0..2 in the file -> 3 lanes; e2 only index 1 -> 2 lanes.
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml", discover=False)
    assert [r["lane"] for r in by_agent(table, "car.0")] == [3, 3, 2]  # ':j_0_0' -> previous
    assert [r["lane"] for r in by_agent(table, "hgv.0")] == [1, 1]
    assert [r["lane"] for r in by_agent(table, "def.0")] == [1, 1]


def test_lane_numbering_from_net_params_and_map(files):
    net = files / "net.net.xml"
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml", net=net)
    assert [r["lane"] for r in by_agent(table, "car.0")] == [3, 3, 2]
    assert [r["lane"] for r in by_agent(table, "hgv.0")] == [7, 7]  # cdstraj.lane param
    table = sumo.read(
        [files / "run.xml"],
        vtypes=files / "types.rou.xml",
        net=net,
        lane_map={"e2_1": None, "e1_0": 5},
    )
    assert [r["lane"] for r in by_agent(table, "car.0")] == [5, 5, 2]
    assert [r["lane"] for r in by_agent(table, "hgv.0")] == [None, None]
    lefthand = files / "left.net.xml"
    lefthand.write_text(NET.replace('<net version="1.20"', '<net version="1.20" lefthand="true"'))
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml", net=lefthand)
    assert [r["lane"] for r in by_agent(table, "car.0")] == [1, 1, 2]


def test_internal_lane_first_is_back_filled(files):
    rows = [
        (0.0, "a", 0.0, 0.0, 90.0, "car", 1.0, ":j_0_0"),
        (0.1, "a", 0.1, 0.0, 90.0, "car", 1.0, "e1_0"),
    ]
    rows += [
        (0.0, "b", 0.0, 5.0, 90.0, "car", 1.0, ":j_0_0"),
        (0.1, "b", 0.1, 5.0, 90.0, "car", 1.0, ":j_0_0"),
    ]
    path = files / "internal.xml"
    path.write_text(fcd_xml(rows, (0.0, 0.1)))
    table = sumo.read([path], vtypes=files / "types.rou.xml", net=files / "net.net.xml")
    assert [r["lane"] for r in by_agent(table, "a")] == [3, 3]
    assert [r["lane"] for r in by_agent(table, "b")] == [None, None]  # never on a normal lane


def test_csv_xml_parquet_and_gzip_agree(files):
    opts = {"vtypes": files / "types.rou.xml", "net": files / "net.net.xml"}
    xml = sumo.read([files / "run.xml"], **opts)
    csv = sumo.read([files / "csv" / "run.csv"], **opts)
    assert csv.equals(xml)
    # SUMO's .parquet output has the CSV's column names.
    table = pacsv.read_csv(
        files / "csv" / "run.csv",
        parse_options=pacsv.ParseOptions(delimiter=";"),
        convert_options=pacsv.ConvertOptions(strings_can_be_null=True),
    )
    (files / "pq").mkdir()
    pq.write_table(table, files / "pq" / "run.parquet")
    assert sumo.read([files / "pq" / "run.parquet"], **opts).equals(xml)
    (files / "gz").mkdir()
    (files / "gz" / "run.xml.gz").write_bytes(gzip.compress(fcd_xml().encode()))
    assert sumo.read([files / "gz" / "run.xml.gz"], **opts).equals(xml)
    # through the registry
    assert formats.read("sumo", [files / "run.xml"], **opts).equals(xml)


def test_fast_and_expat_paths_agree(files, monkeypatch):
    opts = {"vtypes": files / "types.rou.xml", "net": files / "net.net.xml"}
    fast = sumo.read([files / "run.xml"], **opts)
    monkeypatch.setattr(sumo_xml, "_xml_fast", lambda path: None)
    assert sumo.read([files / "run.xml"], **opts).equals(fast)


def test_irregular_xml_uses_expat(files, monkeypatch):
    """Reordered attributes, a person, a comment and an entity: still the same table."""
    text = fcd_xml()
    text = text.replace(
        '<vehicle id="hgv.0" x="50.00" y="20.00" angle="0.00"',
        '<vehicle angle="0.00" id="hgv.0" y="20.00" x="50.00"',
    )
    text = text.replace(
        '<timestep time="0.10">',
        '<timestep time="0.10">\n        <!-- a <vehicle> in a comment -->\n'
        '        <person id="p" x="1" y="2" angle="0" speed="1" pos="0" edge="e1" slope="0"/>',
    )
    text = text.replace('id="car.0"', 'id="car&#46;0"')
    path = files / "irregular" / "run.xml"
    path.parent.mkdir()
    path.write_text(text)
    opts = {"vtypes": files / "types.rou.xml", "net": files / "net.net.xml"}
    calls = []
    real_fast = sumo_xml._xml_fast
    monkeypatch.setattr(sumo_xml, "_xml_fast", lambda p: calls.append(real_fast(p)) or calls[-1])
    irregular = sumo.read([path], **opts)
    assert calls == [None]  # the fast path declined
    assert irregular.equals(sumo.read([files / "run.xml"], **opts))


@settings(max_examples=25, deadline=None)
@given(chunk=st.integers(min_value=40, max_value=2000))
def test_block_size_does_not_matter(chunk, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("chunks")
    rows = [
        (round(0.1 * k, 1), f"v{i}", 10.0 * i + k, -1.5 * i, 90.0, "car", 10.0, f"e1_{i % 3}")
        for k in range(12)
        for i in range(5)
        if (i + k) % 4
    ]
    times = tuple(round(0.1 * k, 1) for k in range(12))
    (tmp / "run.xml").write_text(fcd_xml(rows, times))
    expected = sumo.read([tmp / "run.xml"], lengths={"car": 4.0}, widths={"car": 2.0})
    old = sumo_xml._CHUNK
    try:
        sumo_xml._CHUNK = chunk
        got = sumo.read([tmp / "run.xml"], lengths={"car": 4.0}, widths={"car": 2.0})
    finally:
        sumo_xml._CHUNK = old
    assert got.equals(expected)


def test_centre_anchor_keeps_positions(files):
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml", anchor="centre")
    assert [r["x"] for r in by_agent(table, "car.0")] == pytest.approx([105.0, 107.0, 109.0])
    assert sumo_net._guess("speedy") == "unknown"
    assert sumo_net._guess("DEFAULT_PEDTYPE") == "pedestrian"
    with pytest.raises(InputError, match="agent_types"):
        sumo.read([files / "run.xml"], agent_types={"car": "limousine"})


def test_velocity_from_differences(files):
    table = sumo.read([files / "run.xml"], vtypes=files / "types.rou.xml", velocity="diff")
    car = by_agent(table, "car.0")
    assert [r["vx"] for r in car] == pytest.approx([20.0, 20.0, 20.0])
    assert [r["vy"] for r in car] == pytest.approx([0.0, 5.0, 10.0])


def test_discovers_files_named_in_header(files):
    header = (
        '<!-- <configuration>\n    <net-file value="net.net.xml"/>\n'
        '    <route-files value="types.rou.xml"/>\n</configuration> -->'
    )
    (files / "disc.xml").write_text(fcd_xml(header=header))
    table = sumo.read([files / "disc.xml"])
    assert [r["lane"] for r in by_agent(table, "hgv.0")] == [7, 7]  # the net's param
    assert by_agent(table, "hgv.0")[0]["length"] == 12.0
    with pytest.raises(InputError, match="vehicle type 'car' has no known length"):
        sumo.read([files / "disc.xml"], discover=False)


def test_string_options_from_cli(files):
    table = sumo.read(
        [str(files / "run.xml")],
        lengths="car=4,hgv=10,DEFAULT_VEHTYPE=3",
        widths="car=2,hgv=2.5",
        agent_types="hgv=bus",
        step="0.1",
        discover="false",
    )
    assert by_agent(table, "hgv.0")[0]["agent_type"] == "bus"
    assert by_agent(table, "car.0")[0]["x"] == pytest.approx(103.0)
    assert by_agent(table, "def.0")[0]["width"] == 1.8


def test_multiple_files_are_scenes(files):
    other = files / "other.xml"
    other.write_text(fcd_xml())
    table = sumo.read([files / "run.xml", other], vtypes=files / "types.rou.xml")
    assert sorted(set(table.column("scene").to_pylist())) == ["other", "run"]
    with pytest.raises(InputError, match="scene name 'run'"):
        sumo.read([files / "run.xml", files / "csv" / "run.csv"], vtypes=files / "types.rou.xml")


# ---- bad input


def expect_error(path, match, **opts):
    with pytest.raises(InputError, match=match) as e:
        sumo.read([path], **opts)
    assert str(path) in str(e.value)
    assert "\n" not in str(e.value)
    return str(e.value)


def test_missing_attribute_and_column(files, tmp_path):
    vt = {"vtypes": files / "types.rou.xml"}
    text = fcd_xml().replace('y="21.00" ', "")  # hgv.0 at t=0.1: 3rd vehicle, line 8
    (tmp_path / "a.xml").write_text(text)
    msg = expect_error(tmp_path / "a.xml", r"column 'y' vehicle 3 \(line 8\): missing value", **vt)
    assert "line 8" in msg
    (tmp_path / "b.xml").write_text(fcd_xml().replace('speed="', 'sped="'))
    expect_error(tmp_path / "b.xml", r"missing column\(s\)/attribute\(s\) \['speed'\]", **vt)
    (tmp_path / "c.csv").write_text(fcd_csv().replace("vehicle_speed", "vehicle_sped"))
    expect_error(tmp_path / "c.csv", r"\['vehicle_speed'\]", **vt)
    lines = fcd_csv().splitlines()
    parts = lines[3].split(";")
    parts[2] = ""
    lines[3] = ";".join(parts)
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    expect_error(tmp_path / "d.csv", r"column 'vehicle_x' row 3 \(line 4\): missing value", **vt)


def test_non_numeric_value(files, tmp_path):
    vt = {"vtypes": files / "types.rou.xml"}
    (tmp_path / "a.xml").write_text(fcd_xml().replace('x="107.00"', 'x="1o7"'))
    expect_error(
        tmp_path / "a.xml", r"column 'x' vehicle 4 \(line 9\): value '1o7' is not a number", **vt
    )
    (tmp_path / "b.csv").write_text(
        fcd_csv().replace(";90.00;car;20.00;0.00;:j", ";east;car;20.00;0.00;:j")
    )
    expect_error(tmp_path / "b.csv", r"column 'vehicle_angle' row 4 \(line 5\): value 'east'", **vt)
    (tmp_path / "c.xml").write_text(fcd_xml().replace('time="0.20"', 'time="soon"'))
    expect_error(tmp_path / "c.xml", r"column 'time' .*value 'soon' is not a number", **vt)


def test_empty_and_truncated_files(files, tmp_path):
    vt = {"vtypes": files / "types.rou.xml"}
    (tmp_path / "empty.xml").write_text("")
    expect_error(tmp_path / "empty.xml", "empty file", **vt)
    (tmp_path / "empty.csv").write_text("")
    expect_error(tmp_path / "empty.csv", "empty file", **vt)
    text = fcd_xml()
    (tmp_path / "cut.xml").write_text(text[: text.index("def.0") + 30])
    expect_error(tmp_path / "cut.xml", r"truncated or malformed XML at line 10", **vt)
    text = fcd_csv()
    (tmp_path / "cut.csv").write_text(text[: text.index("def.0") + 10])
    expect_error(tmp_path / "cut.csv", r"line 6: 3 fields, expected 10 \(truncated", **vt)
    (tmp_path / "none.xml").write_text(fcd_xml(rows=[]))
    expect_error(tmp_path / "none.xml", "no vehicles", **vt)
    (tmp_path / "other.xml").write_text("<routes><vehicle id='a'/></routes>")
    expect_error(tmp_path / "other.xml", r"not a SUMO FCD file: root element <routes>", **vt)
    (tmp_path / "nocol.csv").write_text("a;b\n1;2\n")
    expect_error(tmp_path / "nocol.csv", "not a SUMO FCD CSV", **vt)
    expect_error(tmp_path / "missing.xml", "no such file", **vt)


def test_time_step_errors(files, tmp_path):
    vt = {"vtypes": files / "types.rou.xml"}
    (tmp_path / "a.xml").write_text(fcd_xml().replace('time="0.20"', 'time="0.25"'))
    expect_error(tmp_path / "a.xml", r"timestep 3 \(line 12\): .*not constant", **vt)
    times = (0.0, 0.1, 0.2, 0.3, 0.45)
    (tmp_path / "a2.xml").write_text(fcd_xml(times=times))
    expect_error(
        tmp_path / "a2.xml", r"timestep 5 \(line 17\): time 0.45 s is not on the 0.1 s grid", **vt
    )
    one = [r for r in ROWS if r[0] == 0.0]
    (tmp_path / "b.xml").write_text(fcd_xml(one, (0.0,)))
    expect_error(tmp_path / "b.xml", "one time step only", **vt)
    assert sumo.read([tmp_path / "b.xml"], step=0.04, **vt).num_rows == 2
    # gaps are fine: 0.0, 0.1, 0.3 (0.2 missing, e.g. --fcd-output.skip-empty)
    rows = [r for r in ROWS if r[0] != 0.2] + [
        (0.3, "car.0", 111.0, -4.0, 90.0, "car", 20.0, "e1_1")
    ]
    (tmp_path / "c.xml").write_text(fcd_xml(rows, (0.0, 0.1, 0.3)))
    assert [r["frame"] for r in by_agent(sumo.read([tmp_path / "c.xml"], **vt), "car.0")] == [
        0,
        1,
        3,
    ]


def test_unknown_type_size_and_bad_options(files, tmp_path):
    (tmp_path / "a.xml").write_text(fcd_xml().replace('type="hgv"', 'type="lorry"'))
    msg = expect_error(
        tmp_path / "a.xml",
        r"column 'type' vehicle 2 \(line 5\): vehicle type 'lorry' has no known length",
        vtypes=files / "types.rou.xml",
    )
    assert "lengths=" in msg
    with pytest.raises(InputError, match="unknown option"):
        sumo.read([files / "run.xml"], lenghts={"car": 4})
    with pytest.raises(InputError, match="velocity"):
        sumo.read([files / "run.xml"], velocity="fast")
    with pytest.raises(InputError, match="lengths"):
        sumo.read([files / "run.xml"], lengths="car")
    (tmp_path / "bad.rou.xml").write_text('<routes><vType id="car" length="long"/></routes>')
    with pytest.raises(InputError, match=r"vType 'car': length='long' is not a number"):
        sumo.read([files / "run.xml"], vtypes=tmp_path / "bad.rou.xml")


def test_unknown_edge_and_bad_lane_id(files, tmp_path):
    vt = {"vtypes": files / "types.rou.xml", "net": files / "net.net.xml"}
    (tmp_path / "a.xml").write_text(fcd_xml().replace('lane="e2_1"', 'lane="e9_1"', 1))
    expect_error(tmp_path / "a.xml", r"edge 'e9' of lane 'e9_1' is not in the network", **vt)
    (tmp_path / "b.xml").write_text(fcd_xml().replace('lane="e2_1"', 'lane="e2"', 1))
    expect_error(tmp_path / "b.xml", r"lane id 'e2' is not '<edge>_<index>'", **vt)


# ---- properties


@given(st.floats(min_value=0.0, max_value=360.0, exclude_max=True))
def test_heading_round_trip_from_angle(angle):
    heading = sumo.sumo_angle_to_heading(angle)
    assert -math.pi <= heading < math.pi
    back = sumo.heading_to_sumo_angle(heading)
    assert min(abs(back - angle), 360.0 - abs(back - angle)) < 1e-9


@given(st.floats(min_value=-math.pi, max_value=math.pi, exclude_max=True))
def test_heading_round_trip_from_heading(heading):
    angle = sumo.heading_to_sumo_angle(heading)
    assert 0.0 <= angle <= 360.0
    back = sumo.sumo_angle_to_heading(angle)
    d = abs(back - heading)
    assert min(d, 2 * math.pi - d) < 1e-9


@settings(max_examples=30, deadline=None)
@given(
    angle=st.floats(min_value=0.0, max_value=359.99),
    length=st.floats(min_value=2.5, max_value=20.0),  # a vehicle of at least 2.5 m
    speed=st.floats(min_value=0.0, max_value=40.0),
)
def test_front_is_centre_plus_half_length_along_heading(angle, length, speed, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("prop")
    angle, length, speed = round(angle, 2), round(length, 2), round(speed, 2)
    rows = [
        (0.0, "v", 100.0, 50.0, angle, "t", speed, "e_0"),
        (0.1, "v", 100.0, 50.0, angle, "t", speed, "e_0"),
    ]
    (tmp / "p.xml").write_text(fcd_xml(rows, (0.0, 0.1)))
    r = sumo.read([tmp / "p.xml"], lengths={"t": length}, widths={"t": 2.0}).to_pylist()[0]
    h = r["heading"]
    assert r["x"] + length / 2 * math.cos(h) == pytest.approx(100.0, abs=1e-9)
    assert r["y"] + length / 2 * math.sin(h) == pytest.approx(50.0, abs=1e-9)
    assert math.hypot(r["vx"], r["vy"]) == pytest.approx(speed, abs=1e-9)
    assert sumo.heading_to_sumo_angle(h) == pytest.approx(angle, abs=1e-9)


def test_vclass_tables_consistent():
    assert set(sumo.VCLASS_AGENT_TYPE) <= set(sumo.VCLASS_SIZES)
    assert set(sumo.BUILTIN_TYPES.values()) <= set(sumo.VCLASS_SIZES)
    assert np.all(np.array(list(sumo.VCLASS_SIZES.values())) > 0)
    assert pa.types.is_int32(TRACK_SCHEMA.field("lane").type)
