"""A sample directory is checked against the model and against its own manifest."""

import dataclasses
import json

import pytest

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data.dataset import MANIFEST, SAMPLE_KEYS, SampleDataset, write_samples
from cdstraj_jax.data.schema import read_tracks
from cdstraj_jax.errors import InputError

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"
CFG = DataConfig(t0_stride=10, shard_size=512, split_fractions=(0.6, 0.2, 0.2))


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    out = tmp_path_factory.mktemp("s") / "samples"
    write_samples(read_tracks(BUNDLED), out, CFG)
    return out


def edited(samples, tmp_path, edit):
    """A copy of the sample directory whose manifest ``edit`` changed."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(samples, copy)
    manifest = json.loads((copy / MANIFEST).read_text())
    edit(manifest)
    (copy / MANIFEST).write_text(json.dumps(manifest))
    return SampleDataset(copy)


@pytest.mark.parametrize(
    "key, value",
    [("grid_cell_m", 3.0), ("lane_width_m", 3.5), ("lat_window_s", 2.0), ("hist_len", 12)],
)
def test_samples_of_other_windowing_settings_are_refused(samples, key, value):
    model_cfg = dataclasses.replace(CFG, **{key: value})
    with pytest.raises(InputError, match=rf"field 'data_config.{key}': samples have"):
        SampleDataset(samples).check_compatible(model_cfg)


def test_which_t0_were_taken_may_differ(samples):
    other = dataclasses.replace(
        CFG, t0_stride=2, eval_t0_stride=1, split_fractions=(1, 0, 0), shard_size=9
    )
    SampleDataset(samples).check_compatible(other)
    assert {"t0_stride", "eval_t0_stride", "split_scenes", "shard_size"}.isdisjoint(SAMPLE_KEYS)


def test_test_shards_that_are_the_val_shards_are_refused(samples, tmp_path):
    def point_test_at_val(m):
        m["splits"]["test"]["shards"] = m["splits"]["val"]["shards"]
        m["splits"]["test"]["samples"] = m["splits"]["val"]["samples"]

    ds = edited(samples, tmp_path, point_test_at_val)
    with pytest.raises(
        InputError, match=r"'splits.test.shards': val-00000.parquet holds samples of split 'val'"
    ):
        ds.load("test")
    with pytest.raises(InputError, match="holds samples of split 'val'"):
        next(iter(ds.batches("test", 8, shuffle=False)))


def test_a_count_that_the_shards_do_not_hold_is_refused(samples, tmp_path):
    def inflate(m):
        m["splits"]["train"]["samples"] += 7

    ds = edited(samples, tmp_path, inflate)
    n = SampleDataset(samples).num_samples("train")
    with pytest.raises(InputError, match=rf"value {n + 7}, but its \d+ shard\(s\) hold {n}"):
        ds.num_batches("train", 8)
    with pytest.raises(InputError, match="hold"):
        ds.load("train")
