"""Track tables read in bounded pieces and written scene by scene."""

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from cdstraj_jax.data.schema import (
    TRACK_SCHEMA,
    concat_tracks,
    read_tracks,
    summarize_tracks,
    write_tracks,
)
from cdstraj_jax.data.track_store import (
    TrackWriter,
    scan_tracks,
    scene_names,
    summarize_track_file,
)
from cdstraj_jax.errors import InputError

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"


def test_pieces_are_whole_agents_of_one_scene_and_cover_the_table():
    table = read_tracks(BUNDLED)
    pieces = list(scan_tracks(BUNDLED, batch_rows=1000))
    assert len(pieces) > 50
    assert pa.concat_tables(pieces).equals(table)
    seen = set()
    for p in pieces:
        assert len(pc.unique(p["scene"])) == 1
        keys = set(zip(p["scene"].to_pylist(), p["agent_id"].to_pylist(), strict=True))
        assert not keys & seen  # an agent is never split between pieces
        seen |= keys


def test_an_agent_longer_than_a_batch_stays_whole(tracks_builder):
    build_tracks, straight_agent = tracks_builder
    table = build_tracks([straight_agent(i, x0=5.0 * i, frames=range(300)) for i in (1, 2)])
    pieces = list(scan_tracks(table, batch_rows=64))
    assert [p.num_rows for p in pieces] == [300, 300]


def test_errors_name_the_row_of_the_file(tmp_path):
    table = read_tracks(BUNDLED)
    x = table["x"].to_numpy().copy()
    x[40_000] = np.nan
    bad = table.set_column(table.schema.get_field_index("x"), "x", pa.array(x))
    path = tmp_path / "bad.parquet"
    pq.write_table(bad.replace_schema_metadata(TRACK_SCHEMA.metadata), path)
    with pytest.raises(InputError, match=r"column 'x' row 40000: value nan is not finite"):
        for _ in scan_tracks(path, batch_rows=1000):
            pass


def test_rows_out_of_order_across_pieces_are_refused(tmp_path, tracks_builder):
    build_tracks, straight_agent = tracks_builder
    a = build_tracks([straight_agent(i, x0=5.0 * i, frames=range(50)) for i in (1, 2, 3)])
    # agent 1 again after agent 3: each piece is sorted, the whole is not
    swapped = pa.concat_tables([a, a.slice(0, 50)])
    with pytest.raises(InputError, match="row 150: rows are not sorted"):
        list(scan_tracks(swapped, batch_rows=60))


def test_not_a_track_table_and_empty(tmp_path):
    pq.write_table(pa.table({"a": [1]}), tmp_path / "x.parquet")
    with pytest.raises(InputError, match="not a cdstraj track table"):
        list(scan_tracks(tmp_path / "x.parquet"))
    (tmp_path / "y.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match="not a readable Parquet file"):
        list(scan_tracks(tmp_path / "y.parquet"))
    with pytest.raises(InputError, match="is a directory"):
        list(scan_tracks(tmp_path))


def test_summary_of_a_file_equals_the_in_memory_summary():
    table = read_tracks(BUNDLED)
    streamed = summarize_track_file(BUNDLED)
    whole = summarize_tracks(table)
    for k in ("rows", "datasets", "scenes", "agents", "lane_changes", "agents_with_lane_change"):
        assert streamed[k] == whole[k]
    assert streamed["agent_types"] == whole["agent_types"]
    for k, v in whole["duration_s"].items():
        assert streamed["duration_s"][k] == pytest.approx(v, rel=1e-12)
    assert scene_names(BUNDLED) == sorted(pc.unique(table["scene"]).to_pylist())


@pytest.mark.parametrize("order", [[2, 0, 1], [0, 1, 2]])
def test_writer_sorts_scenes_added_in_any_order(tmp_path, order):
    table = read_tracks(BUNDLED)
    scenes = sorted(pc.unique(table["scene"]).to_pylist())[:3]
    parts = [table.filter(pc.equal(table["scene"], s)) for s in scenes]
    with TrackWriter(tmp_path / "t.parquet") as w:
        for i in order:
            w.add(parts[i])
    assert read_tracks(tmp_path / "t.parquet").equals(concat_tracks(parts))
    assert [p.name for p in tmp_path.iterdir()] == ["t.parquet"]


def test_writer_with_interleaved_scene_ranges(tmp_path):
    table = read_tracks(BUNDLED)
    s = sorted(pc.unique(table["scene"]).to_pylist())[:3]

    def of(*names):
        return table.filter(pc.is_in(table["scene"], pa.array(list(names))))

    with TrackWriter(tmp_path / "t.parquet") as w:
        w.add(of(s[0], s[2]))  # covers the range that the next one falls into
        w.add(of(s[1]))
    assert read_tracks(tmp_path / "t.parquet").equals(of(*s))


def test_writer_refuses_a_scene_twice_and_leaves_nothing(tmp_path):
    table = read_tracks(BUNDLED).slice(0, 500)
    with pytest.raises(InputError, match="also comes from a.xml"):
        with TrackWriter(tmp_path / "t.parquet") as w:
            w.add(table, source="a.xml")
            w.add(table, source="b.xml")
    assert list(tmp_path.iterdir()) == []
    write_tracks(table, tmp_path / "ok.parquet")  # the in-memory path is unchanged
    assert read_tracks(tmp_path / "ok.parquet").equals(table)


def test_pieces_of_one_scene_from_one_source_in_any_order(tmp_path):
    table = read_tracks(BUNDLED)
    scene = table.filter(pc.equal(table["scene"], table["scene"][0]))
    agents = np.unique(scene["agent_id"].to_numpy())
    halves = [
        scene.filter(pc.is_in(scene["agent_id"], pa.array(a))) for a in np.array_split(agents, 2)
    ]
    with TrackWriter(tmp_path / "t.parquet") as w:
        w.add(halves[1], source="f.txt")
        w.add(halves[0], source="f.txt")
    assert read_tracks(tmp_path / "t.parquet").equals(scene)
    with pytest.raises(InputError, match="duplicate frame"):  # an agent in both pieces
        with TrackWriter(tmp_path / "u.parquet") as w:
            w.add(halves[0], source="f.txt")
            w.add(halves[0].slice(0, 10), source="f.txt")


def test_an_unusable_out_fails_before_anything_is_read(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        TrackWriter(tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="cannot write here"):
        TrackWriter(tmp_path / "file" / "t.parquet")  # a file where a directory must be


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_outputs_honour_the_umask(tmp_path, umask):
    import os

    from cdstraj_jax.config import DataConfig
    from cdstraj_jax.data.dataset import write_samples

    old = os.umask(umask)
    try:
        table = read_tracks(BUNDLED).slice(0, 6732)  # one scene
        write_tracks(table, tmp_path / "t.parquet")
        write_samples(tmp_path / "t.parquet", tmp_path / "s", DataConfig(split_fractions=(1, 0, 0)))
    finally:
        os.umask(old)
    assert (tmp_path / "t.parquet").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "s").stat().st_mode & 0o777 == 0o777 & ~umask
    for f in (tmp_path / "s").iterdir():
        assert f.stat().st_mode & 0o777 == 0o666 & ~umask, f.name


def test_convert_reads_one_group_at_a_time(tmp_path, monkeypatch):
    """`convert` hands the reader one file per call and writes scenes sorted."""
    from cdstraj_jax.data import formats, pipeline
    from cdstraj_jax.data.formats.ngsim_text import write_ngsim

    table = read_tracks(BUNDLED)
    scenes = sorted(pc.unique(table["scene"]).to_pylist())[:3]
    files = write_ngsim(table.filter(pc.is_in(table["scene"], pa.array(scenes))), tmp_path / "ng")
    calls = []
    real = formats.read_pieces
    monkeypatch.setattr(
        formats,
        "read_pieces",
        lambda fmt, group, **kw: calls.append(list(group)) or real(fmt, group, **kw),
    )
    summary = pipeline.convert("ngsim", [str(f) for f in reversed(files)], tmp_path / "t.parquet")
    assert [len(c) for c in calls] == [1, 1, 1]
    out = read_tracks(tmp_path / "t.parquet")
    assert sorted(set(out["scene"].to_pylist())) == out["scene"].unique().to_pylist()
    assert summary["scenes"] == 3 and summary["rows"] == out.num_rows
