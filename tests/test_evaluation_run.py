"""evaluate / predict / plot on a tiny trained run, through the CLI."""

from __future__ import annotations

import dataclasses
import importlib.util
import json

import chex
import jax
import numpy as np
import pyarrow.parquet as pq
import pytest

from cdstraj_jax.cli import main
from cdstraj_jax.data.dataset import SampleDataset, write_samples
from cdstraj_jax.data.windows import to_scene
from cdstraj_jax.models import default_sampling
from cdstraj_jax.training import loop
from tests.conftest import tiny_tracks
from tests.helpers import CFG, DATA_CFG


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalrun")
    write_samples(tiny_tracks(), root / "samples", DATA_CFG)
    loop.train(CFG, root / "run", root / "samples", progress=False)
    return root


def test_evaluate_json(run, capsys):
    assert (
        main(
            [
                "evaluate",
                "--workdir",
                str(run / "run"),
                "--data",
                str(run / "samples"),
                "--split",
                "test",
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert set(r["rmse_m"]) == {"1s", "2s", "3s", "4s", "5s"}
    assert {"nll", "ade_m", "fde_m", "samples", "model", "split"} <= set(r)
    assert r["model"] == "tiny" and r["split"] == "test"
    assert r["samples"] == SampleDataset(run / "samples").num_samples("test")
    assert all(np.isfinite(v) for v in r["rmse_m"].values())
    assert r["nbr_min_ade_m"] >= 0
    for baseline in ("cv", "ca"):
        assert (
            main(["evaluate", "--data", str(run / "samples"), "--baseline", baseline, "--json"])
            == 0
        )
        b = json.loads(capsys.readouterr().out)
        assert b["model"] == baseline and b["samples"] == r["samples"]
        assert b["nll"] is None


def test_predict_writes_both_frames(run, capsys, tmp_path):
    out = tmp_path / "preds.parquet"
    assert (
        main(
            [
                "predict",
                "--workdir",
                str(run / "run"),
                "--data",
                str(run / "samples"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    table = pq.read_table(out)
    shapes = json.loads(table.schema.metadata[b"shapes"])
    assert shapes["mu"] == [6, 25, 2] and shapes["mode_probs"] == [6]
    n = table.num_rows
    mu = np.asarray(table.column("mu").combine_chunks().values).reshape(n, 6, 25, 2)
    mu_scene = np.asarray(table.column("mu_scene").combine_chunks().values).reshape(n, 6, 25, 2)
    expect = to_scene(
        mu.reshape(n, -1, 2),
        table.column("origin_x").to_numpy(),
        table.column("origin_y").to_numpy(),
        table.column("rotation").to_numpy(),
    ).reshape(mu.shape)
    np.testing.assert_allclose(mu_scene, expect, atol=1e-3)
    probs = np.asarray(table.column("mode_probs").combine_chunks().values).reshape(n, 6)
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    # inspect names it a predictions file, not a track table to convert
    capsys.readouterr()
    assert main(["inspect", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["table"] == "predictions" and summary["rows"] == n and summary["modes"] == 6
    assert summary["split"] == "test" and summary["columns"]["mu"] == [6, 25, 2]
    assert isinstance(summary["checkpoint_step"], int) and "ensemble" not in summary


def test_plot_writes_pngs(run, capsys, tmp_path):
    pytest.importorskip("matplotlib")
    assert (
        main(
            [
                "plot",
                "--workdir",
                str(run / "run"),
                "--data",
                str(run / "samples"),
                "--out",
                str(tmp_path / "fig"),
                "--num",
                "2",
            ]
        )
        == 0
    )
    paths = capsys.readouterr().out.split()
    assert len(paths) == 3 and paths[-1].endswith("training_curves.png")
    for p in paths:
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_outputs_honour_the_umask_and_need_overwrite_to_be_replaced(run, capsys, tmp_path):
    pytest.importorskip("matplotlib")
    import os

    data = ["--workdir", str(run / "run"), "--data", str(run / "samples")]
    umask = 0o027
    old = os.umask(umask)
    try:
        pred, fig = tmp_path / "p.parquet", tmp_path / "fig"
        assert main(["predict", *data, "--out", str(pred)]) == 0
        assert main(["plot", *data, "--out", str(fig), "--num", "1"]) == 0
        made = [pred, *fig.iterdir()]
        assert len(made) == 3
        for path in made:
            assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path
        assert fig.stat().st_mode & 0o777 == 0o777 & ~umask
        # a second run refuses to replace them without --overwrite, and replaces them with it
        capsys.readouterr()
        assert main(["predict", *data, "--out", str(pred)]) == 2
        assert main(["plot", *data, "--out", str(fig), "--num", "1"]) == 2
        assert "--overwrite" in capsys.readouterr().err
        assert main(["predict", *data, "--out", str(pred), "--overwrite"]) == 0
        assert main(["plot", *data, "--out", str(fig), "--num", "1", "--overwrite"]) == 0
    finally:
        os.umask(old)
    # the run itself (config.json, metrics, orbax checkpoints) under the umask it was made in
    for path in (run / "run").rglob("*"):
        want = (0o777 if path.is_dir() else 0o666) & ~old
        assert path.stat().st_mode & 0o777 == want, path


@pytest.mark.parametrize("command", ["evaluate", "predict", "plot"])
def test_samples_windowed_for_another_model_are_refused(command, run, capsys, tmp_path):
    if command == "plot":
        pytest.importorskip("matplotlib")
    other = tmp_path / "other"
    write_samples(tiny_tracks(), other, dataclasses.replace(DATA_CFG, fut_len=DATA_CFG.fut_len - 5))
    args = [command, "--workdir", str(run / "run"), "--data", str(other)]
    if command != "evaluate":
        args += ["--out", str(tmp_path / ("pred.parquet" if command == "predict" else "fig"))]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "manifest.json" in err[0]
    assert f"'data_config.fut_len': samples have {DATA_CFG.fut_len - 5}" in err[0]
    assert not (tmp_path / "pred.parquet").exists() and not (tmp_path / "fig").exists()


def test_evaluate_refuses_a_foreign_workdir(tmp_path, run, capsys):
    assert main(["evaluate", "--workdir", str(tmp_path), "--data", str(run / "samples")]) == 2
    assert "not a training workdir" in capsys.readouterr().err


def test_mixture_mean_weights_modes_by_probability():
    from types import SimpleNamespace

    from cdstraj_jax.evaluation.evaluate import best_mode, mixture_mean

    mu = np.zeros((2, 3, 4, 2), np.float32)
    mu[:, 0] = 1.0
    mu[:, 1] = -2.0
    mu[:, 2, :, 1] = 6.0
    probs = np.array([[0.5, 0.25, 0.25], [0.1, 0.1, 0.8]])
    out = SimpleNamespace(mode_log_probs=np.log(probs), mu=mu)
    want = np.einsum("bm,bmfd->bfd", probs, mu)
    np.testing.assert_allclose(mixture_mean(out), want, atol=1e-6)
    np.testing.assert_allclose(want[0, 0], [0.0, 1.5], atol=1e-6)
    # The most probable mode is a different point wherever the mixture is not one-hot.
    np.testing.assert_allclose(best_mode(out)[1], mu[1, 2])
    assert not np.allclose(best_mode(out), mixture_mean(out))


def test_evaluate_point_mean_differs_from_mode(run, capsys):
    args = ["evaluate", "--workdir", str(run / "run"), "--data", str(run / "samples"), "--json"]
    assert main(args) == 0
    mode = json.loads(capsys.readouterr().out)
    assert main([*args, "--point", "mean"]) == 0
    mean = json.loads(capsys.readouterr().out)
    assert mode["point"] == "mode" and mean["point"] == "mean"
    assert mean["samples"] == mode["samples"]
    # Same network, same samples: the NLL does not depend on the point prediction.
    assert mean["nll"] == pytest.approx(mode["nll"], rel=1e-6)
    assert all(np.isfinite(v) for v in mean["rmse_m"].values())
    assert mean["rmse_m"] != mode["rmse_m"]
    with pytest.raises(SystemExit) as e:
        main([*args, "--point", "median"])
    assert e.value.code == 2


def test_one_pass_at_several_points_equals_one_pass_per_point(run):
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.evaluate import evaluate_run

    both = evaluate_run(run / "run", run / "samples", "test", points=("mode", "mean"))
    for p in ("mode", "mean"):
        one = evaluate_run(run / "run", run / "samples", "test", point=p)
        assert both[p]["point"] == p
        for k in ("rmse_m", "ade_m", "fde_m", "nll", "nbr_min_ade_m"):
            assert both[p][k] == pytest.approx(one[k], rel=1e-6), (p, k)
    assert both["mode"]["rmse_m"] != both["mean"]["rmse_m"]
    with pytest.raises(InputError, match="median"):
        evaluate_run(run / "run", run / "samples", "test", points=("mode", "median"))


def test_cli_point_choices_are_the_evaluators_points():
    import argparse

    from cdstraj_jax.cli import build_parser
    from cdstraj_jax.evaluation.evaluate import POINTS

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for cmd in ("evaluate", "compare"):
        point = next(a for a in sub.choices[cmd]._actions if a.dest == "point")
        assert tuple(point.choices) == tuple(POINTS), cmd


def test_compare_a_run_with_cv_scores_what_evaluate_scores(run, capsys):
    data = ["--data", str(run / "samples"), "--split", "test"]
    assert main(["evaluate", "--workdir", str(run / "run"), *data, "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "--baseline", "cv", *data, "--json"]) == 0
    cv = json.loads(capsys.readouterr().out)
    assert main(["compare", str(run / "run"), *data, "--resamples", "200", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["b"] == ["cv"]  # the default reference
    assert r["windows"] == ev["samples"] and r["resamples"] == 200
    for h, v in r["horizons"].items():
        if v is None:
            assert ev["rmse_m"][h] is None
            continue
        assert v["rmse_a_m"] == pytest.approx(ev["rmse_m"][h], rel=1e-6), h
        assert v["rmse_b_m"] == pytest.approx(cv["rmse_m"][h], rel=1e-6), h
        assert v["windows"] == ev["valid_points_by_horizon"][h]
        assert v["rmse_a_ci_m"][0] <= v["rmse_a_m"] <= v["rmse_a_ci_m"][1], h
        if v["rmse_b_m"] > 0:
            assert v["gain"] == pytest.approx(1 - v["rmse_a_m"] / v["rmse_b_m"])
            assert v["gain_ci"][0] <= v["gain_ci"][1] and 0 <= v["p_gain_le_0"] <= 1
    # The text form names both sides and has one row per horizon.
    assert main(["compare", str(run / "run"), "--against", "cv", *data, "--resamples", "50"]) == 0
    text = capsys.readouterr().out
    assert "A: " + str(run / "run") in text and "B: cv" in text
    assert sum(line.startswith(("1s", "2s", "3s", "4s", "5s")) for line in text.splitlines()) == 5
    # A run twice as a group of "seeds" against itself: the same RMSE, and no gain at all.
    group = [str(run / "run"), str(run / "run")]
    args = ["compare", *group, "--against", str(run / "run"), *data, "--resamples", "50"]
    assert main([*args, "--json"]) == 0
    g = json.loads(capsys.readouterr().out)
    assert g["a"] == group
    for h, v in g["horizons"].items():
        if v is not None:
            assert v["rmse_a_m"] == pytest.approx(ev["rmse_m"][h], rel=1e-6), h
            assert v["gain_ci"] == pytest.approx([0.0, 0.0], abs=1e-6), h  # float32 ulps


def test_compare_refuses_what_is_neither_a_run_nor_a_baseline(run, tmp_path, capsys):
    bogus = tmp_path / "nope"
    assert main(["compare", str(bogus), "--data", str(run / "samples")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bogus) in err and "config.json" in err


# --------------------------------------------------------------------------------------------
# Ensembles of runs (the pooling itself is tested without training in test_ensemble.py).
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run2(run):
    """A second member: the same tiny config at another seed, beside ``run``'s run (saved at
    the epochs' ends only: the periodic checkpoints cost time and no ensemble reads them)."""
    train = dataclasses.replace(
        CFG.train, seed=1, checkpoint_every_steps=10_000, log_every_steps=10_000
    )
    cfg = dataclasses.replace(CFG, train=train)
    loop.train(cfg, run / "run-s1", run / "samples", progress=False)
    return run / "run-s1"


def test_ensemble_members_predict_together_what_each_predicts_alone(run, run2):
    import jax

    from cdstraj_jax.evaluation import ensemble as ens
    from cdstraj_jax.evaluation.evaluate import load_predictor, predicted_batches

    ds = SampleDataset(run / "samples")
    members = [run / "run", run2]
    cfg, stacked, steps = load_predictor(members, data=ds)
    assert isinstance(stacked, ens.Ensemble) and stacked.size == 2 and len(steps) == 2
    traces = ens.TRACE_COUNTS["predict_members"]
    together = list(predicted_batches(stacked, ds, cfg, "test", jax.random.key(0)))
    assert len(together) > 1
    assert ens.TRACE_COUNTS["predict_members"] == traces + 1  # one compile for every batch
    for e, workdir in enumerate(members):
        _, params, _ = load_predictor(workdir, data=ds)
        alone = predicted_batches(params, ds, cfg, "test", jax.random.key(0))
        for (_, out), (_, single) in zip(together, alone, strict=True):
            mine = ens.member(out, e)
            np.testing.assert_allclose(mine.mu, single.mu, atol=1e-4)
            np.testing.assert_allclose(mine.mode_log_probs, single.mode_log_probs, atol=1e-4)
    # Another ensemble of the same architecture and size reuses the compilation.
    _, swapped, _ = load_predictor(members[::-1], data=ds)
    next(predicted_batches(swapped, ds, cfg, "test", jax.random.key(0)))
    assert ens.TRACE_COUNTS["predict_members"] == traces + 1
    # The mean point's squared error is at most the members' mean one, window by window
    # (equal where the members agree), and below it wherever they disagree.
    from cdstraj_jax.evaluation.evaluate import best_mode

    def sq(point, batch):
        m = np.asarray(batch["fut_mask"]) & np.asarray(batch["sample_mask"])[:, None]
        return ((point - np.asarray(batch["fut"])) ** 2).sum(-1)[m]

    both, mean_sq = [], []
    for batch, out in together:
        both.append(sq(ens.mean_point(out, best_mode), batch))
        members_sq = [sq(best_mode(ens.member(out, e)), batch) for e in range(2)]
        mean_sq.append(np.mean(members_sq, axis=0))
    both, mean_sq = np.concatenate(both), np.concatenate(mean_sq)
    assert np.all(both <= mean_sq + 1e-6)
    assert np.mean(both < mean_sq - 1e-7) > 0.5


def test_evaluate_and_compare_an_ensemble(run, run2, capsys):
    from cdstraj_jax.evaluation.significance import format_comparison

    data = ["--data", str(run / "samples"), "--split", "test"]
    r0, r1 = str(run / "run"), str(run2)
    assert main(["evaluate", "--ensemble", r0, r1, *data, "--json"]) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["ensemble"] == [r0, r1] and len(e["checkpoint"]["step"]) == 2
    assert "nbr_min_ade_m" not in e  # a min over the pooled E·K units is not one model's
    assert all(np.isfinite(v) for v in e["rmse_m"].values()) and np.isfinite(e["nll"])
    # One run twice is that run.
    assert main(["evaluate", "--ensemble", r0, r0, *data, "--json"]) == 0
    twice = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "--workdir", r0, *data, "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert twice["rmse_m"] == pytest.approx(alone["rmse_m"], rel=1e-5)
    assert twice["nll"] == pytest.approx(alone["nll"], rel=1e-5)
    # compare --ensemble scores A as that one predictor, against the members' mean.
    args = ["compare", r0, r1, "--ensemble", "--against", r0, r1, *data, "--resamples", "50"]
    assert main([*args, "--json"]) == 0
    c = json.loads(capsys.readouterr().out)
    assert c["ensemble"] is True
    for h, v in c["horizons"].items():
        if v is not None:
            assert v["rmse_a_m"] == pytest.approx(e["rmse_m"][h], rel=1e-5), h
    text = format_comparison(c)
    assert text.startswith(f"A: ensemble of 2: {r0}, {r1}\nB: mean of 2: {r0}, {r1}\n")
    # Bad input: one line, exit status 2.
    bogus = str(run / "nope")
    for bad, needle in (
        (["evaluate", "--ensemble", r0, *data], "two runs or more"),
        (["evaluate", "--ensemble", r0, r1, "--workdir", r0, *data], "not both"),
        (["evaluate", "--ensemble", r0, r1, "--baseline", "cv", *data], "--baseline and"),
        (["evaluate", "--ensemble", r0, bogus, *data], bogus),
        (["compare", r0, "--ensemble", *data], "two training runs or more"),
        (["compare", r0, "cv", "--ensemble", *data], "two training runs or more"),
    ):
        assert main(bad) == 2, bad
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, (bad, err)


def test_reproduce_scores_a_seed_ensemble_once_and_again_when_a_member_changes(
    run, run2, tmp_path, capsys
):
    from cdstraj_jax.evaluation.evaluate import evaluate_run
    from cdstraj_jax.evaluation.significance import load_errors, rmse_by_horizon
    from cdstraj_jax.experiments import runs, scores

    out = tmp_path / "us101"
    (out / "runs").mkdir(parents=True)
    members = ["sumo-s0", "sumo-s1"]
    for m, workdir in zip(members, (run / "run", run2), strict=True):
        (out / "runs" / m).symlink_to(workdir)
        (out / f"{m}.json").write_text(json.dumps({"name": m, "test": {}}))
    samples = run / "samples"
    # A member not trained yet: reported, nothing written.
    runs.score_ensemble("sumo-ens", [*members, "sumo-s2"], out, samples, {})
    assert "not scored: sumo-s2 not trained" in capsys.readouterr().out
    assert not (out / "sumo-ens.json").exists()
    runs.score_ensemble("sumo-ens", members, out, samples, {"commit": "abc"})
    rec = json.loads((out / "sumo-ens.json").read_text())
    want = evaluate_run([out / "runs" / m for m in members], samples, "test")
    assert rec["members"] == members and rec["commit"] == "abc"
    assert rec["test"]["best"]["rmse_m"] == pytest.approx(want["rmse_m"], rel=1e-6)
    assert rec["test"]["best"]["checkpoint"]["step"] == want["checkpoint"]["step"]
    assert rec["test"]["best_mean"]["point"] == "mean"
    errors, hz = load_errors(out / "sumo-ens.errors.npz")
    got = rmse_by_horizon(errors, hz)
    for h, v in want["rmse_m"].items():
        assert (v is None) == (got[h] is None) and (
            v is None or got[h] == pytest.approx(v, rel=1e-5)
        )
    # Cached while the members' records are unchanged; rescored when one changes.
    mtime = (out / "sumo-ens.json").stat().st_mtime_ns
    runs.score_ensemble("sumo-ens", members, out, samples, {"commit": "def"})
    assert (out / "sumo-ens.json").stat().st_mtime_ns == mtime
    assert json.loads((out / "sumo-ens.json").read_text())["commit"] == "abc"
    (out / "sumo-s1.json").write_text(json.dumps({"name": "sumo-s1", "test": {}, "retrained": 1}))
    runs.score_ensemble("sumo-ens", members, out, samples, {"commit": "def"})
    rec = json.loads((out / "sumo-ens.json").read_text())
    assert rec["commit"] == "def"
    assert rec["member_records"]["sumo-s1"] == scores.record_fingerprint(
        json.loads((out / "sumo-s1.json").read_text())
    )


def test_predict_and_plot_an_ensemble(run, run2, capsys, tmp_path, monkeypatch):
    import jax

    from cdstraj_jax.evaluation import ensemble as ens
    from cdstraj_jax.evaluation.evaluate import best_mode, load_predictor, predicted_batches

    r0, r1 = str(run / "run"), str(run2)
    data = ["--data", str(run / "samples")]
    out = tmp_path / "ens.parquet"
    assert main(["predict", "--ensemble", r0, r1, *data, "--out", str(out)]) == 0
    table = pq.read_table(out)
    meta = table.schema.metadata
    shapes = json.loads(meta[b"shapes"])
    assert shapes["mu"] == [12, 25, 2] and shapes["point"] == [25, 2]
    assert json.loads(meta[b"ensemble"]) == [r0, r1]
    assert len(json.loads(meta[b"checkpoint_step"])) == 2
    n = table.num_rows

    def col(name, *shape):
        return np.asarray(table.column(name).combine_chunks().values).reshape(n, *shape)

    probs, mu, point = col("mode_probs", 12), col("mu", 12, 25, 2), col("point", 25, 2)
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    # Member-major: the first six modes are the first member's, at half its probabilities;
    # the point is the mean of the members' most probable modes, as evaluate scores it.
    ds = SampleDataset(run / "samples")
    cfg, stacked, _ = load_predictor([r0, r1], data=ds)
    want_mu, want_point, want_p0 = [], [], []
    for batch, o in predicted_batches(stacked, ds, cfg, "test", jax.random.key(0)):
        keep = np.asarray(batch["sample_mask"])
        want_mu.append(np.asarray(o.mu[0])[keep])
        want_p0.append(np.asarray(ens.member(o, 0).mode_probs)[keep])
        want_point.append(ens.mean_point(o, best_mode)[keep])
    np.testing.assert_allclose(mu[:, :6], np.concatenate(want_mu), atol=1e-4)
    np.testing.assert_allclose(probs[:, :6], np.concatenate(want_p0) / 2, atol=1e-5)
    np.testing.assert_allclose(point, np.concatenate(want_point), atol=1e-4)
    expect = to_scene(
        point,
        table.column("origin_x").to_numpy(),
        table.column("origin_y").to_numpy(),
        table.column("rotation").to_numpy(),
    )
    np.testing.assert_allclose(col("point_scene", 25, 2), expect, atol=1e-3)
    capsys.readouterr()
    assert main(["inspect", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ensemble"] == [r0, r1] and summary["modes"] == 12 and summary["rows"] == n
    assert summary["columns"]["point"] == [25, 2] and len(summary["checkpoint_step"]) == 2
    if importlib.util.find_spec("matplotlib") is not None:
        from cdstraj_jax import viz

        drawn = []
        draw = viz.plot_scene
        monkeypatch.setattr(viz, "plot_scene", lambda *a, **kw: (drawn.append(kw), draw(*a, **kw)))
        fig = tmp_path / "fig"
        assert main(["plot", "--ensemble", r0, r1, *data, "--out", str(fig), "--num", "1"]) == 0
        paths = capsys.readouterr().out.split()
        assert len(paths) == 2 and paths[-1].endswith("training_curves.png")
        assert open(paths[0], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
        # What was drawn: the 12 pooled modes named by member, the mean point, and both
        # members' units of each neighbour, member-major ([N, E·K, F, 2]).
        (kw,) = drawn
        k = cfg.diffusion.num_units
        assert kw["modes"].shape == (12, 25, 2) and len(kw["names"]) == 12
        assert kw["names"][0].startswith("run: ") and kw["names"][6].startswith("run-s1: ")
        assert kw["point"].shape == (25, 2) and kw["legend_modes"] == 6
        units = kw["nbr_samples"]
        assert units.shape[1:] == (2 * k, 25, 2)
        # member e's K units of each neighbour are its own, at units[:, e·K:(e+1)·K]
        arrays = ds.load("test")
        idx = viz.pick_samples(arrays, 1, seed=0)
        one = {key: v[idx] for key, v in arrays.items()}
        one["sample_mask"] = np.ones(1, bool)
        own = ens.predict_members(
            stacked, one, jax.random.key(0), return_units=True, **default_sampling(cfg)
        )
        shown = np.asarray(own.nbr_pred_mask[0, 0])[:, None, None, None]
        for e in range(2):
            want = np.where(shown, np.asarray(own.nbr_units[e, 0]), np.nan)
            np.testing.assert_allclose(units[:, e * k : (e + 1) * k], want, atol=1e-4)
    # Neither predictor, or both: one line, exit status 2, nothing written.
    for command in ("predict", "plot"):
        dest = str(tmp_path / f"bad-{command}")
        for bad, needle in (
            ([], f"{command} needs --workdir or --ensemble"),
            (["--workdir", r0, "--ensemble", r0, r1], "give one predictor, not both"),
        ):
            assert main([command, *bad, *data, "--out", dest]) == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and needle in err, err
        assert not (tmp_path / f"bad-{command}").exists()


def test_a_bare_or_broken_run_is_one_line_and_left_as_it_was(run, tmp_path):
    import shutil

    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.evaluate import load_run

    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "run" / "config.json", bare / "config.json")
    with pytest.raises(InputError, match="holds no checkpoint yet"):
        load_run(bare)
    assert sorted(p.name for p in bare.iterdir()) == ["config.json"]  # no checkpoints/ made

    (bare / "config.json").write_text("{not json")
    with pytest.raises(InputError, match="not a readable run config"):
        load_run(bare)

    broken = tmp_path / "broken"
    shutil.copytree(run / "run", broken)
    for f in (broken / "checkpoints").rglob("*"):
        if f.is_file() and f.stat().st_size > 1000:  # every array file: cut to its first bytes
            f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(InputError, match="checkpoint is unreadable"):
        load_run(broken)


def test_the_readme_python_blocks_run_as_written(run, tmp_path, monkeypatch, capsys):
    """Every ```python block of README.md, in order, in one namespace; the trained run stands
    where `cdstraj demo` leaves its run."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 3
    demo = tmp_path / "runs" / "demo"
    demo.mkdir(parents=True)
    (demo / "samples").symlink_to(run / "samples")
    (demo / "train").symlink_to(run / "run")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "(20, 256, 25, 2)" in out and "(64, 6, 25, 2) (64, 6)" in out
    assert "(64, 50, 25, 2)" in out
    assert namespace["out"].mu.shape == (64, 6, 25, 2)
    assert namespace["sweep"].shape == (3, 20, 256, 25, 2)


def test_predict_writes_k_target_futures_from_the_mixture(run, tmp_path, capsys):
    data = ["--workdir", str(run / "run"), "--data", str(run / "samples")]
    plain, sampled = tmp_path / "plain.parquet", tmp_path / "sampled.parquet"
    assert main(["predict", *data, "--out", str(plain)]) == 0
    assert main(["predict", *data, "--out", str(sampled), "--target-samples", "7"]) == 0
    a, b = pq.read_table(plain), pq.read_table(sampled)
    assert json.loads(b.schema.metadata[b"shapes"])["target_samples"] == [7, 25, 2]
    n = b.num_rows

    def col(table, name, *shape):
        return np.asarray(table.column(name).combine_chunks().values).reshape(n, *shape)

    # the modes are the same with and without the samples (their own key stream)
    np.testing.assert_array_equal(col(a, "mu", 6, 25, 2), col(b, "mu", 6, 25, 2))
    futures = col(b, "target_samples", 7, 25, 2)
    assert np.isfinite(futures).all() and futures.std(1).mean() > 0
    expect = to_scene(
        futures.reshape(n, -1, 2),
        b.column("origin_x").to_numpy(),
        b.column("origin_y").to_numpy(),
        b.column("rotation").to_numpy(),
    ).reshape(futures.shape)
    np.testing.assert_allclose(col(b, "target_samples_scene", 7, 25, 2), expect, atol=1e-3)
    assert (
        main(["predict", *data, "--out", str(tmp_path / "x.parquet"), "--target-samples", "-1"])
        == 2
    )


def test_one_trained_model_scores_samplers_and_a_vmap_over_schedules(run):
    """A trained model, its architecture alone static: three samplers score it, and one
    compiled call scores a stack of two schedules of its Γ, equal to the separate calls."""
    import jax.numpy as jnp

    from cdstraj_jax import diffusion
    from cdstraj_jax.evaluation.evaluate import load_run
    from cdstraj_jax.models import cdstraj as model

    cfg, params, _ = load_run(run / "run")
    batch = next(SampleDataset(run / "samples").batches("test", 8, shuffle=False, pad=True))
    x, key, k = model.model_inputs(batch), jax.random.key(3), 3
    gamma = cfg.diffusion.num_steps
    samplers = [diffusion.DDPM(), diffusion.DDIM(2), diffusion.DDIM(2, eta=0.5)]
    outs = [
        model.predict(
            params, batch, key, schedule=model.default_schedule(cfg), sampler=s, num_units=k
        )
        for s in samplers
    ]
    for o in outs:
        assert np.all(np.isfinite(np.asarray(o.mu))) and np.all(np.isfinite(np.asarray(o.nbr_pred)))
    assert not np.allclose(np.asarray(outs[0].nbr_pred), np.asarray(outs[1].nbr_pred))
    assert not np.allclose(np.asarray(outs[1].nbr_pred), np.asarray(outs[2].nbr_pred))

    schedules = [diffusion.make_schedule("linear", gamma), diffusion.make_schedule("cosine", gamma)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *schedules)
    traces = []

    def one(schedule):
        traces.append(1)
        return model.apply(
            params, x, key=key, train=False, schedule=schedule, sampler=samplers[1], num_units=k
        )

    both = jax.jit(jax.vmap(one))(stacked)
    assert len(traces) == 1 and both.mu.shape[0] == 2
    for i, s in enumerate(schedules):
        alone = model.predict(params, batch, key, schedule=s, sampler=samplers[1], num_units=k)
        chex.assert_trees_all_close(both.mu[i], alone.mu, atol=1e-4, rtol=1e-4)
        chex.assert_trees_all_close(both.nbr_pred[i], alone.nbr_pred, atol=1e-4, rtol=1e-4)
    assert not np.allclose(np.asarray(both.nbr_pred[0]), np.asarray(both.nbr_pred[1]))
    # Another schedule or another η is traced, not a new program.
    before = model.TRACE_COUNTS["predict"]
    sched = schedules[1]
    model.predict(params, batch, key, schedule=sched, sampler=diffusion.DDIM(2), num_units=k)
    model.predict(params, batch, key, schedule=sched, sampler=diffusion.DDIM(2, 0.7), num_units=k)
    assert model.TRACE_COUNTS["predict"] == before


def test_evaluate_takes_the_sampling_flags(run, capsys):
    """``--sampler/--inference-steps/--eta/--spacing/--units`` reach the sampler: another
    sampler scores otherwise, the same flags score alike, and a bad one is one line, exit 2."""
    base = ["evaluate", "--workdir", str(run / "run"), "--data", str(run / "samples"), "--json"]
    flags = ["--sampler", "ddim", "--inference-steps", "3", "--eta", "0.5", "--units", "2"]
    assert main(base + flags) == 0
    a = json.loads(capsys.readouterr().out)
    assert main(base + flags) == 0
    assert json.loads(capsys.readouterr().out)["nbr_min_ade_m"] == a["nbr_min_ade_m"]
    assert main(base + ["--sampler", "ddpm", "--spacing", "leading", "--units", "2"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert b["nbr_min_ade_m"] != a["nbr_min_ade_m"] and np.isfinite(b["nbr_min_ade_m"])
    for bad, words in [
        (["--inference-steps", "999"], ["--inference-steps", "999"]),
        (["--sampler", "ddpm", "--eta", "0.5"], ["--sampler ddpm", "DDIM parameter"]),
        (["--units", "0"], ["--units", "0"]),
    ]:
        assert main(base + bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and all(w in err[0] for w in words), err
