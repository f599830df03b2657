"""Sample shards, manifest, splits and the batch reader."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data.dataset import SampleDataset, assign_splits, write_samples
from cdstraj_jax.data.schema import concat_tracks
from cdstraj_jax.errors import InputError
from tests.conftest import build_tracks, straight_agent

CFG = DataConfig(shard_size=7, split_fractions=(0.5, 0.25, 0.25))


def scenes(n_scenes=4):
    tables = []
    for s in range(n_scenes):
        agents = [
            straight_agent(a, x0=8.0 * a, frames=range(0, 70 + 3 * a), lane=1 + a % 3)
            for a in range(1, 4)
        ]
        tables.append(build_tracks(agents, scene=f"scene{s}"))
    return concat_tracks(tables)


@pytest.fixture
def sample_dir(tmp_path):
    tracks = scenes()
    (tmp_path / "tracks.parquet").write_bytes(b"x")
    write_samples(
        tracks, tmp_path / "samples", CFG, source_paths=[str(tmp_path / "tracks.parquet")]
    )
    return tmp_path / "samples"


def test_manifest_counts_and_disjoint_splits(sample_dir):
    m = json.loads((sample_dir / "manifest.json").read_text())
    ds = SampleDataset(sample_dir)
    total = 0
    seen = {}
    for split in ("train", "val", "test"):
        arrays = ds.load(split)
        n = len(arrays["agent_id"])
        assert n == m["splits"][split]["samples"] == ds.num_samples(split)
        assert sum(m["splits"][split]["lat_maneuver"].values()) == n
        for sc in set(arrays["scene"]):
            assert seen.setdefault(sc, split) == split  # a scene (and its agents) in one split
        total += n
        assert all(len(arrays[k]) == n for k in arrays)
    assert len(seen) == 4
    assert m["splits"]["train"]["samples"] > 0 and m["splits"]["test"]["samples"] > 0
    assert m["shapes"]["nbr_fut"] == [39, 25, 2]
    assert m["source"]["sha256"] is not None
    assert total == sum(m["splits"][s]["samples"] for s in m["splits"])
    norm = m["normalization"]["hist"]
    assert len(norm["mean"]) == 2 and norm["std"][0] > 0


def test_assign_splits_is_deterministic_and_explicit_lists_win():
    names = [f"s{i}" for i in range(20)]
    a = assign_splits(names, DataConfig())
    assert a == assign_splits(list(reversed(names)), DataConfig())
    assert {v for v in a.values()} == {"train", "val", "test"}
    assert sum(v == "train" for v in a.values()) == 14
    explicit = DataConfig(split_scenes=(("train", ("a",)), ("test", ("b",))))
    assert assign_splits(["a", "b"], explicit) == {"a": "train", "b": "test"}
    with pytest.raises(InputError, match="not assigned"):
        assign_splits(["a", "b", "c"], explicit)


def test_batches_yield_every_sample_once_deterministically(sample_dir):
    ds = SampleDataset(sample_dir)
    n = ds.num_samples("train")
    keys = lambda bs: [  # noqa: E731
        (s, a, t)
        for b in bs
        for s, a, t, m in zip(b["scene"], b["agent_id"], b["t0"], b["sample_mask"], strict=True)
        if m
    ]
    e0 = list(ds.batches("train", 4, seed=3, epoch=0))
    assert all(len(b["agent_id"]) == 4 for b in e0)  # padded to a fixed shape
    k0 = keys(e0)
    assert len(k0) == n == len(set(k0))
    assert keys(ds.batches("train", 4, seed=3, epoch=0)) == k0
    assert keys(ds.batches("train", 4, seed=3, epoch=1)) != k0
    assert sorted(keys(ds.batches("train", 4, seed=3, epoch=1))) == sorted(k0)
    # Exact resume: skipping k batches yields the tail of the same order.
    assert keys(ds.batches("train", 4, seed=3, epoch=0, start_batch=2)) == keys(e0[2:])
    assert len(e0) == ds.num_batches("train", 4)
    dropped = list(ds.batches("train", 4, seed=3, drop_last=True))
    assert len(dropped) == n // 4


def test_window_length_mismatch_is_an_error(sample_dir):
    ds = SampleDataset(sample_dir)
    with pytest.raises(
        InputError, match="data_config.fut_len': samples have 25, the config expects 30"
    ):
        ds.check_compatible(dataclasses.replace(CFG, fut_len=30))


def test_existing_output_is_not_overwritten(sample_dir):
    before = (sample_dir / "manifest.json").read_text()
    with pytest.raises(FileExistsError):
        write_samples(scenes(), sample_dir, CFG)
    assert (sample_dir / "manifest.json").read_text() == before


def test_failed_windowing_leaves_nothing(tmp_path):
    short = build_tracks([straight_agent(1, x0=0.0, frames=range(0, 10))])
    with pytest.raises(InputError, match="no sample has a full 16-frame history"):
        write_samples(short, tmp_path / "out", CFG)
    assert list(tmp_path.iterdir()) == []


def test_not_a_sample_dir(tmp_path):
    with pytest.raises(InputError, match="not a sample directory"):
        SampleDataset(tmp_path)


def test_eval_t0_stride_applies_to_val_and_test_only(tmp_path):
    tracks = scenes()
    split = (
        ("train", ("scene0", "scene1")),
        ("val", ("scene2",)),
        ("test", ("scene3",)),
    )
    base = dataclasses.replace(CFG, t0_stride=2, split_scenes=split)
    dense = dataclasses.replace(base, t0_stride=1)
    mixed = dataclasses.replace(base, eval_t0_stride=1)
    counts = {}
    for name, cfg in (("base", base), ("dense", dense), ("mixed", mixed)):
        write_samples(tracks, tmp_path / name, cfg)
        ds = SampleDataset(tmp_path / name)
        counts[name] = {s: ds.num_samples(s) for s in ("train", "val", "test")}
    assert counts["mixed"]["train"] == counts["base"]["train"]
    assert counts["mixed"]["val"] == counts["dense"]["val"] > counts["base"]["val"]
    assert counts["mixed"]["test"] == counts["dense"]["test"] > counts["base"]["test"]
    t0 = SampleDataset(tmp_path / "mixed").load("test")["t0"]
    assert set(np.diff(np.unique(t0)).round(3)) == {0.1}  # every 10 Hz frame


def test_shards_of_format_1_read_as_format_2(tmp_path):
    """Array columns as fixed-size lists (format 1) read as the bytes of format 2 do."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from cdstraj_jax.data.dataset import MANIFEST, SampleDataset, sample_arrays

    cfg = dataclasses.replace(CFG, shard_size=512)  # one row group a shard in both formats
    write_samples("cdstraj_jax/data/bundled/sumo_highway.parquet", tmp_path / "v2", cfg)
    v2 = SampleDataset(tmp_path / "v2")
    shutil.copytree(tmp_path / "v2", tmp_path / "v1")
    arrays = sample_arrays(v2.data_config)
    for name in v2.manifest["splits"]["train"]["shards"]:
        table = pq.read_table(tmp_path / "v1" / name)
        for k, (shape, dtype) in arrays.items():
            flat = np.frombuffer(table[k].combine_chunks().buffers()[1], dtype)
            lists = pa.FixedSizeListArray.from_arrays(pa.array(flat), int(np.prod(shape)))
            table = table.set_column(table.schema.get_field_index(k), k, lists)
        pq.write_table(table, tmp_path / "v1" / name)
    manifest = json.loads((tmp_path / "v1" / MANIFEST).read_text())
    manifest["version"] = 1
    (tmp_path / "v1" / MANIFEST).write_text(json.dumps(manifest))
    assert pa.types.is_fixed_size_list(pq.read_schema(tmp_path / "v1" / name).field("nbr_fut").type)
    a, b = v2.load("train"), SampleDataset(tmp_path / "v1").load("train")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    first = next(iter(SampleDataset(tmp_path / "v1").batches("train", 8, seed=1)))
    ref = next(iter(v2.batches("train", 8, seed=1)))
    for k in ref:
        np.testing.assert_array_equal(first[k], ref[k], err_msg=k)
