"""benchmarks/cv_lookback.py: the model's constant-velocity base scored as a predictor."""

from __future__ import annotations

import chex
import numpy as np
import pytest

from cdstraj_jax.config import Config, DataConfig
from cdstraj_jax.data.dataset import SampleDataset, write_samples
from cdstraj_jax.data.schema import concat_tracks
from cdstraj_jax.evaluation.evaluate import evaluate_baseline
from tests.conftest import build_tracks, straight_agent
from tests.helpers import load_script

cv_lookback = load_script("cv_lookback")

CFG = DataConfig(shard_size=16, split_fractions=(0.5, 0.25, 0.25))


@pytest.fixture(scope="module")
def accelerating(tmp_path_factory):
    """Scenes of vehicles that speed up (agents 1, 3) or brake (agent 2) at 1 m/s²."""
    tables = []
    for s in range(4):
        agents = [
            straight_agent(a, x0=12.0 * a, speed=12.0, accel=(-1.0) ** (a + 1), lane=a)
            for a in range(1, 4)
        ]
        tables.append(build_tracks(agents, scene=f"scene{s}"))
    out = tmp_path_factory.mktemp("cv") / "samples"
    write_samples(concat_tracks(tables), out, CFG)
    return SampleDataset(out)


def test_lookback_one_is_the_cv_baseline(accelerating):
    got = cv_lookback.score(accelerating, "train", 1, CFG.fut_len, CFG.sample_hz)
    want = evaluate_baseline("cv", accelerating, Config(data=CFG), "train")
    assert got["windows"] == want["samples"] > 0
    chex.assert_trees_all_close(got["rmse_m"], want["rmse_m"], atol=1e-4)


def test_longer_lookback_lags_under_acceleration(accelerating):
    r = {
        lb: cv_lookback.score(accelerating, "train", lb, CFG.fut_len, CFG.sample_hz)
        for lb in (1, 3)
    }
    # With acceleration a, averaging over L frames of dt lags the velocity by about a·L·dt/2,
    # so the error grows with L at every horizon; it is all longitudinal on a straight road.
    for h in ("1s", "3s"):
        assert r[3]["rmse_m"][h] > r[1]["rmse_m"][h] > 0
    assert r[1]["windows_5s"] > 0
    np.testing.assert_allclose(r[1]["y_5s_m"], 0.0, atol=1e-3)
    assert r[3]["x_5s_m"] > r[1]["x_5s_m"] > 1.0


def test_main_prints_one_row_per_split_and_lookback(accelerating, capsys):
    cv_lookback.main(
        ["--data", str(accelerating.path), "--splits", "train", "--lookbacks", "1", "2"]
    )
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| train")]
    assert [r.split("|")[2].strip() for r in rows] == ["1", "2"]
