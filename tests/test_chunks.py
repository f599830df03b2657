"""Windowing in time buckets gives exactly the samples of windowing each scene whole."""

import dataclasses
import tempfile

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdstraj_jax.config import DataConfig
from cdstraj_jax.data import chunks
from cdstraj_jax.data.dataset import SampleDataset, assign_splits, write_samples
from cdstraj_jax.data.schema import concat_tracks
from cdstraj_jax.data.windows import grid_scene, iter_scene_rows, margins, scene_samples

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"


def whole_scene_samples(tracks: pa.Table, cfg: DataConfig) -> dict[str, dict]:
    """The reference: every scene windowed whole, concatenated per split in scene order."""
    split_of = assign_splits(tracks.column("scene").unique().to_pylist(), cfg)
    parts = {"train": [], "val": [], "test": []}
    for rows in iter_scene_rows(tracks):
        split = split_of[str(rows["scene"][0])]
        c = cfg
        if split != "train" and cfg.eval_t0_stride is not None:
            c = dataclasses.replace(cfg, t0_stride=cfg.eval_t0_stride)
        grid = grid_scene(rows, c)
        s = None if grid is None else scene_samples(grid, c)
        if s is not None:
            parts[split].append(s)
    return {k: {c: np.concatenate([p[c] for p in v]) for c in v[0]} for k, v in parts.items() if v}


def assert_same_samples(out_dir, expected: dict):
    ds = SampleDataset(out_dir)
    for split in ("train", "val", "test"):
        assert ds.num_samples(split) == (
            len(expected[split]["agent_id"]) if split in expected else 0
        )
        if split not in expected:
            continue
        got = ds.load(split)
        for k, v in expected[split].items():
            assert got[k].shape == v.shape, (split, k)
            np.testing.assert_array_equal(got[k], v.astype(got[k].dtype), err_msg=f"{split}/{k}")


@pytest.mark.parametrize("workers", [1, 2])
def test_buckets_equal_whole_scenes_on_the_bundled_freeway(tmp_path, monkeypatch, workers):
    # 4 s buckets: far shorter than the 9 s of margins, so samples read three buckets' frames.
    monkeypatch.setattr(chunks, "BUCKET_S", 4.0)
    from cdstraj_jax.data.schema import read_tracks

    tracks = read_tracks(BUNDLED)
    tracks = tracks.filter(
        pa.compute.is_in(tracks["scene"], pa.array(tracks["scene"].unique()[:4]))
    )
    cfg = DataConfig(t0_stride=3, eval_t0_stride=2, split_fractions=(0.5, 0.25, 0.25))
    write_samples(tracks, tmp_path / "s", cfg, workers=workers)
    assert_same_samples(tmp_path / "s", whole_scene_samples(tracks, cfg))


def test_buckets_equal_whole_scenes_on_real_ngsim(tmp_path, monkeypatch, commonroad_ngsim):
    from cdstraj_jax.data.formats import commonroad

    monkeypatch.setattr(chunks, "BUCKET_S", 2.5)
    files = sorted((commonroad_ngsim / "us101").glob("*.xml"))[:4]
    tracks = commonroad.read([str(f) for f in files], workers=1)
    cfg = DataConfig(split_fractions=(0.5, 0.25, 0.25))
    write_samples(tracks, tmp_path / "s", cfg, workers=1)
    assert_same_samples(tmp_path / "s", whole_scene_samples(tracks, cfg))


agent_spec = st.tuples(
    st.integers(0, 120),  # first frame
    st.integers(2, 140),  # frames
    st.floats(0.0, 30.0),  # speed
    st.floats(-8.0, 8.0),  # lateral offset
    st.sampled_from([None, 1, 2, 3]),  # lane
    st.integers(0, 3),  # a gap of this many frames in the middle
)


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    specs=st.lists(agent_spec, min_size=1, max_size=7),
    bucket_s=st.sampled_from([0.5, 1.3, 3.0, 40.0]),
    step=st.sampled_from([1, 4]),  # 10 Hz, or 25 Hz rows (every 0.04 s)
    t0_stride=st.integers(1, 3),
)
def test_buckets_equal_whole_scenes_on_random_scenes(
    tracks_builder, specs, bucket_s, step, t0_stride
):
    build_tracks, straight_agent = tracks_builder
    agents = []
    for i, (f0, n, speed, y0, lane, gap) in enumerate(specs):
        frames = np.arange(f0 * step, (f0 + n) * step, step if step == 1 else 1)
        if gap:
            mid = len(frames) // 2
            frames = np.r_[frames[:mid], frames[mid + gap * (step if step > 1 else 1) :]]
        dt = 0.1 if step == 1 else 0.04
        agents.append(
            straight_agent(i + 1, x0=5.0 * i, y0=y0, speed=speed, frames=frames, dt=dt, lane=lane)
        )
    tracks = build_tracks(agents, scene="r")
    cfg = DataConfig(hist_len=4, fut_len=6, t0_stride=t0_stride, split_fractions=(1, 0, 0))
    old = chunks.BUCKET_S
    chunks.BUCKET_S = bucket_s
    try:
        expected = whole_scene_samples(tracks, cfg)
        with tempfile.TemporaryDirectory() as tmp:
            if not expected:
                with pytest.raises(ValueError, match="no sample"):
                    write_samples(tracks, f"{tmp}/s", cfg, workers=1)
                return
            write_samples(tracks, f"{tmp}/s", cfg, workers=1)
            assert_same_samples(f"{tmp}/s", expected)
    finally:
        chunks.BUCKET_S = old


def test_margins_cover_history_future_and_maneuver_windows():
    cfg = DataConfig()
    back, ahead = margins(cfg)
    assert back == max(15 * 2, 40, 30) and ahead == max(25 * 2, 40, 50)
    assert margins(dataclasses.replace(cfg, lat_window_s=9.0)) == (90, 90)


def test_a_long_scene_spills_into_many_buckets(tmp_path, tracks_builder):
    build_tracks, straight_agent = tracks_builder
    """A 60 s scene with 3 s buckets is windowed from 20+ bucket files, none holding the scene."""
    agents = [straight_agent(i, x0=8.0 * i, frames=range(0, 600)) for i in range(1, 6)]
    tracks = build_tracks(agents, scene="long")
    cfg = DataConfig(t0_stride=5, split_fractions=(1, 0, 0))
    from cdstraj_jax.data.track_store import piece_arrays, scan_tracks

    old = chunks.BUCKET_S
    chunks.BUCKET_S = 3.0
    try:
        spill = chunks.SceneSpill(tmp_path / "spill", "long", "synthetic", cfg, None)
        for piece in scan_tracks(tracks, batch_rows=700):
            spill.add(piece_arrays(piece))
        tasks = spill.finish("train", cfg, 0)
    finally:
        chunks.BUCKET_S = old
    back, ahead = margins(cfg)
    assert len(tasks) == (599 + back) // 30 - (0 - ahead) // 30 + 1  # every bucket a frame reaches
    widest = max(t.frame1 - t.frame0 for t in tasks)
    assert widest <= 30 + sum(margins(cfg))  # a bucket's frames, not the scene's 600
    total = sum(chunks.window_bucket(t, _schema(cfg))[0] for t in tasks)
    expected = whole_scene_samples(tracks, cfg)
    assert total == len(expected["train"]["agent_id"])


def _schema(cfg):
    from cdstraj_jax.data.dataset import sample_schema

    return sample_schema(cfg)


def test_scenes_of_several_pieces_and_scenes_without_samples(tmp_path, tracks_builder):
    build_tracks, straight_agent = tracks_builder
    short = build_tracks([straight_agent(1, x0=0.0, frames=range(0, 10))], scene="a_short")
    long = build_tracks(
        [straight_agent(i, x0=6.0 * i, frames=range(0, 200)) for i in (1, 2)], scene="b"
    )
    tracks = concat_tracks([short, long])
    cfg = DataConfig(split_fractions=(1, 0, 0))
    m = write_samples(tracks, tmp_path / "s", cfg, workers=1)
    assert m["scenes_without_samples"] == ["a_short"]
    assert_same_samples(tmp_path / "s", whole_scene_samples(tracks, cfg))
