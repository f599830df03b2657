"""NGSIM text read in blocks of whole vehicles gives the table of reading it whole."""

import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cdstraj_jax.data import pipeline
from cdstraj_jax.data.formats import ngsim, ngsim_stream
from cdstraj_jax.data.formats.ngsim_text import write_ngsim
from cdstraj_jax.data.schema import read_tracks
from cdstraj_jax.errors import InputError

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"


@pytest.fixture(scope="module")
def text_file(tmp_path_factory):
    table = read_tracks(BUNDLED)
    one = table.filter(pc.equal(table["scene"], table["scene"][0]))
    (path,) = write_ngsim(one, tmp_path_factory.mktemp("ng"))
    return path


def plain(table):
    return table.replace_schema_metadata(None)


@pytest.mark.parametrize("block_bytes", [20_000, 97_531, 1 << 20])
def test_pieces_equal_the_whole_file(text_file, block_bytes):
    pieces = list(ngsim_stream.read_pieces(text_file, block_bytes=block_bytes))
    whole = ngsim.read([text_file])
    assert len(pieces) > (1 if block_bytes < 1 << 20 else 0)
    assert plain(pa.concat_tables(pieces)).equals(plain(whole))
    for p in pieces:  # whole vehicles: no agent in two pieces
        others = set().union(*(set(q["agent_id"].to_pylist()) for q in pieces if q is not p))
        assert not set(p["agent_id"].to_pylist()) & others


def test_convert_streams_a_long_file_into_the_same_table(text_file, tmp_path, monkeypatch):
    whole = pipeline.convert("ngsim", [str(text_file)], tmp_path / "whole.parquet")
    monkeypatch.setattr(ngsim_stream, "BLOCK_BYTES", 50_000)
    calls = []
    real = ngsim_stream._raw_block
    monkeypatch.setattr(ngsim_stream, "_raw_block", lambda *a: calls.append(1) or real(*a))
    streamed = pipeline.convert("ngsim", [str(text_file)], tmp_path / "streamed.parquet")
    assert len(calls) > 5
    for k in ("rows", "scenes", "agents", "lane_changes", "agent_types"):
        assert streamed[k] == whole[k]
    assert streamed["duration_s"] == pytest.approx(whole["duration_s"], rel=1e-12)
    assert read_tracks(tmp_path / "streamed.parquet").equals(
        read_tracks(tmp_path / "whole.parquet")
    )


def test_a_malformed_line_is_worded_as_for_the_whole_file(text_file, tmp_path):
    lines = text_file.read_text().splitlines(keepends=True)
    lines[len(lines) // 2] = "1 2 3\n"
    bad = tmp_path / text_file.name
    bad.write_text("".join(lines))
    with pytest.raises(InputError) as whole:
        ngsim.read([bad])
    with pytest.raises(InputError) as streamed:
        list(ngsim_stream.read_pieces(bad, block_bytes=30_000))
    assert str(streamed.value) == str(whole.value)
    assert f"line {len(lines) // 2 + 1}" in str(whole.value)


def test_a_large_file_with_a_vehicle_in_two_places_is_refused(text_file, tmp_path):
    lines = text_file.read_text().splitlines(keepends=True)
    moved = lines[:3]  # vehicle of the first lines, repeated at the end
    bad = tmp_path / text_file.name
    bad.write_text("".join(lines[3:] + moved))
    with pytest.raises(InputError, match="also has rows in an earlier block") as e:
        list(ngsim_stream.read_pieces(bad, block_bytes=30_000))
    assert f"line {len(lines) - 2}" in str(e.value)
    assert ngsim.read([bad]).num_rows == len(lines)  # read whole, the same file is fine
