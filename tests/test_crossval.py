"""K-fold cross-validation by scene (``reproduce_ngsim.py --folds K``): a tiny model end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cdstraj_jax.config import DataConfig, override
from cdstraj_jax.experiments import cli, folds, plan, pooled
from tests.conftest import tiny_tracks
from tests.helpers import CFG

# The tiny training config with its NLL stage only, no checkpoint but each epoch's end, no
# TensorBoard: a third of the time of CFG's trainings. The folds train on three scenes each,
# so their steps are alike and only the first fold compiles.
FOLD_CFG = override(
    CFG, ["train.mse_epochs=0", "train.checkpoint_every_steps=1000", "train.tensorboard=false"]
)


def test_scenes_are_dealt_into_disjoint_folds_with_an_inner_validation_outside_the_fold():
    scenes = [f"s{i:02d}" for i in range(22)]
    dealt = folds.deal_folds(scenes, 5)
    assert sorted(s for f in dealt for s in f) == scenes  # every scene in exactly one fold
    assert sorted(len(f) for f in dealt) == [4, 4, 4, 5, 5]
    assert folds.deal_folds(list(reversed(scenes)), 5) == dealt  # by name, not by order
    assert folds.deal_folds(scenes, 5, seed=1) != dealt
    # configs/ngsim.py: 3 validation scenes of 17 → 3 of a fold's 17 or 18 training scenes
    us101 = DataConfig(split_scenes=(("train", tuple("abcdefghijklmn")), ("val", ("x", "y", "z"))))
    for k in range(5):
        split = dict(folds.fold_split(dealt, k, us101))
        assert split["test"] == dealt[k] and len(split["val"]) == 3
        assert not set(split["val"]) & set(split["test"])
        assert not set(split["train"]) & (set(split["val"]) | set(split["test"]))
        assert sorted(split["train"] + split["val"] + split["test"]) == scenes
    with pytest.raises(Exception, match="--folds 1: cross-validation needs two folds"):
        folds.deal_folds(scenes, 1)
    with pytest.raises(Exception, match="--folds 23: only 22 scenes"):
        folds.deal_folds(scenes, 23)


def test_folds_refuse_a_refit_or_an_ensemble_and_a_single_fold(tmp_path, capsys):
    parse = cli.build_parser().parse_args
    args = parse(["--folds", "5", "--sumo-seeds", "0", "1"])
    names = [n for n, _ in plan.experiments(args)]
    assert "sumo-s1" in names and not any("refit" in n for n in names)
    assert plan.ensembles(args) == []
    for argv, says in (
        (["--folds", "5", "--only", "sumo-refit-s0"], "--folds runs no refit and no ensemble"),
        (["--folds", "5", "--only", "F-ens"], "--only F-ens: not a run of this invocation"),
        (["--folds", "1"], "--folds 1: cross-validation needs two folds or more"),
        (["--fold-subset", "0"], "--fold-subset needs --folds"),
        (["--folds", "5", "--fold-subset", "1", "5"], "--fold-subset [5]: folds are 0 to 4"),
    ):
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--out", str(tmp_path / "o"), "--write", str(tmp_path / "r.md")])
        assert e.value.code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "r.md").exists()


@pytest.mark.slow  # three tiny trainings: ~80 s on 2 busy cores, the first one compiling
def test_cross_validation_scores_every_window_once_and_pools_the_folds(tmp_path):
    from cdstraj_jax.data.dataset import SampleDataset, write_samples
    from cdstraj_jax.data.schema import write_tracks
    from cdstraj_jax.evaluation.evaluate import evaluate_baseline
    from cdstraj_jax.evaluation.significance import clusters

    tracks = tmp_path / "tracks.parquet"
    write_tracks(tiny_tracks(6), tracks)
    samples = tmp_path / "samples"
    write_samples(str(tracks), samples, FOLD_CFG.data)
    root = tmp_path / "folds3"
    runs = [("F-s0", {"train.seed": 0}, FOLD_CFG)]
    meta = {"commit": "abc1234", "machine": "test machine"}
    # A subset of the folds trains only those and pools nothing until the rest are scored.
    assert folds.cross_validate(root, tracks, samples, FOLD_CFG, runs, meta, 3, subset={0, 2}) == {}
    assert (root / "fold2" / "F-s0.json").exists() and not (root / "fold1" / "F-s0.json").exists()
    got = folds.cross_validate(root, tracks, samples, FOLD_CFG, runs, meta, 3, subset=[1])
    rec = got["F-s0"]
    fold_plan = json.loads((root / "folds.json").read_text())
    # The folds' test scenes are disjoint and cover the sample directory's scenes; no fold
    # trains or validates on its own test scenes.
    tests = [set(s["test"]) for s in fold_plan["splits"]]
    assert (
        sorted(s for t in tests for s in t) == folds.sample_scenes(samples) == fold_plan["scenes"]
    )
    assert len(fold_plan["scenes"]) == 6
    for k, split in enumerate(fold_plan["splits"]):
        assert not tests[k] & (set(split["train"]) | set(split["val"])) and split["val"]
        ds = SampleDataset(root / f"fold{k}" / "samples")
        assert set(ds.manifest["splits"]["test"]["scenes"]) == tests[k]
        assert ds.num_samples("val") > 0 and ds.num_samples("train") > 0
    # Every window of every scene (all of them windowed as one test split) is scored exactly
    # once: the pooled windows are those, each once.
    everything = tmp_path / "all"
    every_scene = (("test", tuple(fold_plan["scenes"])),)
    write_samples(str(tracks), everything, folds.with_split(FOLD_CFG, every_scene).data)
    full = SampleDataset(everything).load("test")
    errors, hz = pooled.pooled_errors(root, "F-s0")
    cv_errors, _ = pooled.pooled_errors(root, "cv")
    ids = {
        (s, int(a), round(float(t), 3))
        for s, a, t in zip(errors.scene, errors.agent_id, errors.t0, strict=True)
    }
    want = {
        (s, int(a), round(float(t), 3))
        for s, a, t in zip(full["scene"], full["agent_id"], full["t0"], strict=True)
    }
    assert len(errors.sq) == len(ids) == len(want) == rec["windows"] and ids == want
    five = full["fut_mask"][:, -1]
    assert errors.mask[:, -1].sum() == five.sum() > 0
    # The pooled counts: every window and vehicle, at each horizon those with a true position,
    # as the folds' own records and the full windowing count them.
    assert rec["windows"] == sum(f["windows"] for f in rec["by_fold"])
    assert rec["vehicles"] == len({(s, a) for s, a, _ in want}) == clusters(errors).max() + 1
    for h, x in rec["pooled"]["horizons"].items():
        k = int(h[:-1]) * int(hz) - 1
        assert x["windows"] == sum(f["valid_points_by_horizon"][h] for f in rec["by_fold"])
        assert x["windows"] == full["fut_mask"][:, k].sum()
        with_truth = full["fut_mask"][:, k]
        vehicles = set(zip(full["scene"][with_truth], full["agent_id"][with_truth], strict=True))
        assert x["clusters"] == len(vehicles)
        # the pooled RMSE is that of all the folds' squared errors together
        n = [f["valid_points_by_horizon"][h] for f in rec["by_fold"]]
        sq = [f["rmse_m"][h] ** 2 * m for f, m in zip(rec["by_fold"], n, strict=True)]
        np.testing.assert_allclose(x["rmse_a_m"], np.sqrt(sum(sq) / sum(n)), rtol=1e-4)
        assert x["rmse_a_ci_m"][0] <= x["rmse_a_m"] <= x["rmse_a_ci_m"][1]
        assert x["gain"] == pytest.approx(1 - x["rmse_a_m"] / x["rmse_b_m"])
    # The pooled CV baseline is CV scored on every window at once.
    cv_all = evaluate_baseline("cv", SampleDataset(everything), FOLD_CFG, "test")
    for h, x in rec["pooled"]["horizons"].items():
        assert x["rmse_b_m"] == pytest.approx(cv_all["rmse_m"][h], rel=1e-4)
    assert len(cv_errors.sq) == len(errors.sq)
    # Cached: a second call trains nothing and returns the same record.
    mtime = (root / "fold0" / "F-s0.json").stat().st_mtime_ns
    assert folds.cross_validate(root, tracks, samples, FOLD_CFG, runs, meta, 3)["F-s0"] == rec
    assert (root / "fold0" / "F-s0.json").stat().st_mtime_ns == mtime
    # Its Markdown: the counts beside the RMSEs, CV pooled the same way, and the gain row.
    text = pooled.render_folds(tmp_path, ["--folds", "3"], 3)
    assert "No run cross-validated" in text  # tmp_path is no reproduce --out (no us101/)
    lines = pooled.render_pooled("us101", root, {"F-s0": rec})
    table = "\n".join(lines)
    five_s = rec["pooled"]["horizons"]["5s"]
    assert f"| {five_s['windows']:,} ({five_s['clusters']}) |" in table
    assert "| constant velocity | " in table and "| F-s0 | " in table
    assert any(x.startswith("| F-s0: gain over constant velocity | ") for x in lines)
    assert "The 6 scenes dealt into 3 folds (seed 0; 2 / 2 / 2 scenes)" in table
    assert "3 trainings" in table and "`abc1234`" in table
