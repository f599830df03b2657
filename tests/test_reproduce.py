"""The results scripts: benchmarks/reproduce_ngsim.py (:mod:`cdstraj_jax.experiments`) and
benchmarks/schedules.py."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from cdstraj_jax.experiments import cli, plan, render, runs, scores, tables
from cdstraj_jax.experiments import data as ex_data
from cdstraj_jax.experiments.drift import MISSING, config_drift
from tests.helpers import TINY_SETS, load_script

schedules = load_script("schedules")


def fake_record(name, rmse, *, seed=0, nll=2.0, model=None):
    model = model or {k: True for _, k in tables.COMPONENTS}
    result = {
        "rmse_m": dict(zip(plan.HORIZONS, rmse, strict=True)),
        "nll": nll,
        "samples": 100,
        "valid_points_by_horizon": dict.fromkeys(plan.HORIZONS, 10),
        "checkpoint": {"which": "last", "step": 7},
    }
    return {
        "name": name,
        "commit": "abc1234",
        "machine": "test machine",
        "train_s": 60.0,
        "eval_s": 5.0,
        "config": {"train": {"seed": seed}, "model": model},
        "test": {"best": result, "last": result},
    }


def fake_errors(sq):
    """Per-window errors with squared errors ``sq`` ``[windows, future]``, every step valid,
    the windows spread over 8 vehicles of one scene."""
    from cdstraj_jax.evaluation.significance import PointErrors

    n, f = sq.shape
    return PointErrors(
        sq=sq,
        mask=np.ones((n, f), bool),
        scene=np.array(["s"] * n),
        agent_id=np.arange(n) % 8,
        t0=np.arange(n) * 0.1,
    )


def test_render_reports_seed_mean_std_gain_and_ablations():
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "F-s0": fake_record("F-s0", [0.5, 1.0, 2.0, 3.0, 5.0], seed=0),
        "F-s1": fake_record("F-s1", [0.7, 1.2, 2.2, 3.2, 7.0], seed=1),
        "A-s0": fake_record(
            "A-s0",
            [0.9, 1.9, 2.9, 3.9, 7.5],
            model={k: k != "use_diffusion" for _, k in tables.COMPONENTS},
        ),
    }
    del res["cv"]["train_s"]
    text = "\n".join(render.render_dataset("us101", res))
    assert "| constant velocity | 1.00 | 2.00 | 3.00 | 4.00 | 8.00 |" in text
    # mean ± population std over the two seeds
    assert "0.60 ± 0.10 | 1.10 ± 0.10 | 2.10 ± 0.10 | 3.10 ± 0.10 | 6.00 ± 1.00" in text
    assert "2 (seeds 0, 1)" in text
    assert "5 s +25.0 %" in text  # 1 − 6/8
    assert "SUMO pre-trained" not in text
    assert "| A (A-s0) | – | ✓ | ✓ | ✓ | ✓ | 0.90 |" in text
    assert "3 trainings" in text and "`abc1234`" in text
    assert "mixture-mean" not in text  # old records have no best_mean score


def test_render_puts_bootstrap_intervals_on_the_gains_from_per_window_errors(tmp_path):
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.significance import rmse_by_horizon

    rng = np.random.default_rng(0)
    cv_sq = rng.gamma(2.0, 1.0, (40, 25))  # 40 windows of 25 steps
    errors, res = {}, {}
    no_diffusion = {k: k != "use_diffusion" for _, k in tables.COMPONENTS}
    no_st = {k: k != "use_st_fusion" for _, k in tables.COMPONENTS}
    no_time = {k: k not in ("use_st_fusion", "use_temporal_encoder") for _, k in tables.COMPONENTS}
    # squared errors 0.5625× CV's in every window: RMSE 0.75× CV's in every resample, a 25 %
    # gain with a zero-width interval; A's are 1/0.81 of F's, so F gains 10 % over A, and
    # G's (no LSTM, no ST fusion) are 1/0.64 of F's, a 20 % gain.
    for name, scale, model in (
        ("cv", 1.0, None),
        ("F-s0", 0.5625, None),
        ("A-s0", 0.5625 / 0.81, no_diffusion),
        ("D-s0", 0.5, no_st),
        ("G-s0", 0.5625 / 0.64, no_time),
    ):
        e = fake_errors(cv_sq * scale)
        rmse = rmse_by_horizon(e, 5.0)
        res[name] = fake_record(name, [rmse[h] for h in plan.HORIZONS], model=model)
        errors[name] = (e, 5.0, tmp_path / f"{name}.errors.npz")
    res["F-s0"]["test"]["best_mean"] = res["F-s0"]["test"]["best"]
    del errors["D-s0"]  # scored before the records had errors: no interval in its row
    text = "\n".join(render.render_dataset("us101", res, errors=errors))
    gains = [x for x in text.splitlines() if x.startswith("Gain over constant velocity")]
    assert "95 % interval from 2000 resamples of the 8 test vehicles, 8 of them" in gains[0]
    assert "5 s +25.0 % [+25.0, +25.0]" in gains[0] and "1 s +25.0 % [+25.0, +25.0]" in gains[0]
    # the mixture-mean point has no per-window errors of its own: a plain gain
    assert "mixture mean): 1 s +25.0 %," in gains[1] and "[" not in gains[1]
    table = [x for x in text.splitlines() if x.startswith("| A (") or x.startswith("| D (")]
    assert table[0].endswith("| 60 | +10.0 % [+10.0, +10.0] | +10.0 % [+10.0, +10.0] |")
    assert table[1].endswith("| 60 | – | – |")
    g_row = next(x for x in text.splitlines() if x.startswith("| G (G-s0) |"))
    assert "| ✓ | – | ✓ | – | ✓ |" in g_row  # the ablation not in the paper: B's and D's switches
    assert g_row.endswith("| 60 | +20.0 % [+20.0, +20.0] | +20.0 % [+20.0, +20.0] |")
    header = next(x for x in text.splitlines() if x.startswith("| model | diffusion"))
    assert all(x.count("|") == header.count("|") for x in table)
    assert "the full model's gain over the ablation at 4 and 5 s, paired" in text
    assert "One seed each" in text
    # an error file that does not give its record's RMSE is refused, naming the file
    res["A-s0"]["test"]["best"]["rmse_m"]["5s"] *= 1.01
    with pytest.raises(InputError, match=r"A-s0.errors.npz: per-window errors give RMSE .* 5s"):
        render.render_dataset("us101", res, errors=errors)
    res["A-s0"]["test"]["best"]["rmse_m"]["5s"] /= 1.01
    # without the errors of every member, the gain is the plain one, without an interval
    del errors["F-s0"]
    text = "\n".join(render.render_dataset("us101", res, errors=errors))
    assert "5 s +25.0 %." in text and "interval" not in text


def test_render_gives_a_seed_ensemble_its_row_and_its_gains_over_cv_and_its_members(tmp_path):
    from cdstraj_jax.evaluation.significance import rmse_by_horizon

    rng = np.random.default_rng(1)
    cv_sq = rng.gamma(2.0, 1.0, (40, 25))
    res, errors = {}, {}
    # Members at 0.64× and 0.36× CV's squared errors; the ensemble at 0.25×: RMSE half CV's
    # (+50 %), and 1 − 0.5 / mean(0.8, 0.6) = +28.6 % over the members' mean.
    for name, scale, seed in (("cv", 1.0, 0), ("sumo-s0", 0.64, 0), ("sumo-s1", 0.36, 1)):
        e = fake_errors(cv_sq * scale)
        r = rmse_by_horizon(e, 5.0)
        res[name] = fake_record(name, [r[h] for h in plan.HORIZONS], seed=seed)
        errors[name] = (e, 5.0, tmp_path / f"{name}.errors.npz")
    del res["cv"]["train_s"]  # a baseline trains nothing
    e = fake_errors(cv_sq * 0.25)
    r = rmse_by_horizon(e, 5.0)
    res["sumo-ens"] = {
        "name": "sumo-ens",
        "commit": "abc1234",
        "machine": "test machine",
        "members": ["sumo-s0", "sumo-s1"],
        "member_records": {m: scores.record_fingerprint(res[m]) for m in ("sumo-s0", "sumo-s1")},
        "eval_s": 9.0,
        "test": {"best": fake_record("x", [r[h] for h in plan.HORIZONS])["test"]["best"]},
    }
    errors["sumo-ens"] = (e, 5.0, tmp_path / "sumo-ens.errors.npz")
    lines = render.render_dataset("us101", res, errors=errors)
    row = next(x for x in lines if "ensemble of the seeds" in x)
    assert row.endswith("| 2.00 | 2 (seeds 0, 1) as one predictor |") and "stale" not in row
    assert f"| {r['5s']:.2f} |" in row
    gains = [x for x in lines if "ensemble of seeds 0, 1" in x]
    assert len(gains) == 2
    assert (
        gains[0].startswith("Gain over constant velocity")
        and "5 s +50.0 % [+50.0, +50.0]" in gains[0]
    )
    assert gains[1].startswith("Gain of the ensemble over its members' mean")
    assert "5 s +28.6 % [+28.6, +28.6]" in gains[1]
    # It trains nothing: not among the trainings, nor in the overrides by run.
    # its evaluation time (9 s) counts in the total
    assert "2 trainings and 1 ensemble scored, 2 min of" in "\n".join(lines)
    # A member retrained since it was scored: the row says so and drops the members' gain.
    res["sumo-s1"]["train_s"] = 61.0
    lines = render.render_dataset("us101", res, errors=errors)
    assert "(stale: sumo-s1 changed since it was scored; rerun)" in "\n".join(lines)
    assert not any(x.startswith("Gain of the ensemble") for x in lines)


def test_the_ensemble_study_plans_one_predictor_per_group_of_two_seeds_or_more():
    parse = cli.build_parser().parse_args
    assert plan.ensembles(parse([])) == [
        ("F-ens", ["F-s0", "F-s1", "F-s2"]),
        ("sumo-ens", ["sumo-s0", "sumo-s1", "sumo-s2"]),
        ("sumo-refit-ens", ["sumo-refit-s0", "sumo-refit-s1", "sumo-refit-s2"]),
    ]
    assert plan.ensembles(parse(["--seeds", "0", "--sumo-seeds", "2", "1"])) == [
        ("sumo-ens", ["sumo-s1", "sumo-s2"]),
        ("sumo-refit-ens", ["sumo-refit-s1", "sumo-refit-s2"]),
    ]
    assert plan.ensembles(parse(["--studies", "ensemble"])) == [
        ("F-ens", ["F-s0", "F-s1", "F-s2"])  # no SUMO fine-tunings without --studies sumo
    ]
    only = parse(["--only", "sumo-ens"])
    assert plan.ensembles(only) == [("sumo-ens", ["sumo-s0", "sumo-s1", "sumo-s2"])]
    assert plan.experiments(only) == []  # it scores the cached members, trains none
    with pytest.raises(ValueError, match="--only F-ens: not a run"):
        plan.experiments(parse(["--seeds", "0", "--only", "F-ens"]))


def test_an_unknown_study_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--studies", "ensembles"])
    assert e.value.code == 2
    assert "invalid choice: 'ensembles'" in capsys.readouterr().err


def test_render_pairs_an_ablation_of_several_seeds_with_the_full_model_at_the_same_seeds(
    tmp_path,
):
    from cdstraj_jax.evaluation.significance import rmse_by_horizon

    rng = np.random.default_rng(1)
    base = rng.gamma(2.0, 1.0, (40, 25))  # 40 windows of 25 steps
    no_lstm = {k: k != "use_temporal_encoder" for _, k in tables.COMPONENTS}
    no_diffusion = {k: k != "use_diffusion" for _, k in tables.COMPONENTS}
    errors, res = {}, {}
    # F's squared errors are 0.64× and 0.81× the base at seeds 0 and 1 (RMSE 0.8× and 0.9×);
    # B's are 1.0× at both: the mean over seeds gains 1 − 0.85 = 15 % in every resample.
    # Paired seed by seed it is 0.85 against 1.0; against F-s0 alone it would be 20 %.
    for name, scale, seed, model in (
        ("cv", 1.0, 0, None),
        ("F-s0", 0.64, 0, None),
        ("F-s1", 0.81, 1, None),
        ("F-s2", 0.49, 2, None),  # a seed no ablation has: not in the ablation table
        ("B-s0", 1.0, 0, no_lstm),
        ("B-s1", 1.0, 1, no_lstm),
        ("A-s0", 1.0, 0, no_diffusion),
    ):
        e = fake_errors(base * scale)
        r = rmse_by_horizon(e, 5.0)
        res[name] = fake_record(name, [r[h] for h in plan.HORIZONS], seed=seed, model=model)
        errors[name] = (e, 5.0, tmp_path / f"{name}.errors.npz")
    text = "\n".join(render.render_dataset("us101", res, errors=errors))
    rows = {x.split(" | ")[0]: x for x in text.splitlines() if x.startswith("| ") and " (" in x}
    b_row = rows["| B (B-s0, B-s1)"]
    assert b_row.endswith("| +15.0 % [+15.0, +15.0] | +15.0 % [+15.0, +15.0] |")
    assert "| – | ✓ | ✓ | ✓ |" in b_row and "± 0.00" in b_row  # no LSTM; equal seeds
    assert rows["| A (A-s0)"].endswith("| +20.0 % [+20.0, +20.0] | +20.0 % [+20.0, +20.0] |")
    # The full model's rows: at seed 0 (A's) and at seeds 0 and 1 (B's), never with seed 2.
    assert "| F (F-s0) |" in text and "| F (F-s0, F-s1) |" in text and "F-s2)" not in text
    f01 = rows["| F (F-s0, F-s1)"]
    cv5 = res["cv"]["test"]["best"]["rmse_m"]["5s"]
    assert f"{0.85 * cv5:.2f} ± {0.05 * cv5:.2f}" in f01
    header = next(x for x in text.splitlines() if x.startswith("| model | diffusion"))
    assert all(x.count("|") == header.count("|") for x in rows.values() if "✓" in x)
    assert "A row of several seeds shows their mean ± std" in text


def test_render_names_every_machine_the_runs_came_from():
    res = {
        "F-s0": fake_record("F-s0", [0.5, 1.0, 2.0, 3.0, 5.0], seed=0),
        "F-s1": fake_record("F-s1", [0.7, 1.2, 2.2, 3.2, 7.0], seed=1),
    }
    res["F-s1"]["machine"] = "x86_64, AMD EPYC, 2 CPU cores"
    footer = [x for x in render.render_dataset("us101", res) if "trainings" in x]
    assert footer and footer[0].endswith("; test machine; x86_64, AMD EPYC, 2 CPU cores.")
    # runs trained under another --out and copied in say where they came from
    res["F-s1"]["copied_from"] = "runs/tune/long/us101"
    text = "\n".join(render.render_dataset("us101", res))
    assert "F-s1: trained under `runs/tune/long/us101` by an invocation with the same" in text
    assert "F-s0: trained under" not in text


def test_render_adds_the_mixture_mean_row_and_the_overrides():
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "F-s0": fake_record("F-s0", [0.5, 1.0, 2.0, 3.0, 5.0], seed=0),
        "F-s1": fake_record("F-s1", [0.7, 1.2, 2.2, 3.2, 7.0], seed=1),
    }
    for n, v in (("F-s0", 4.0), ("F-s1", 6.0)):
        mean = dict(res[n]["test"]["best"], rmse_m=dict.fromkeys(plan.HORIZONS, v))
        res[n]["test"]["best_mean"] = mean
        res[n]["sets"] = ["train.nll_epochs=12"]
    text = "\n".join(render.render_dataset("us101", res))
    label = "CDSTraj (this code), trained from scratch"
    assert f"| {label}, mixture-mean point | 5.00 ± 1.00 |" in text
    assert f"({label}, mean over seeds, mixture mean): 1 s" in text
    assert "5 s +37.5 %" in text  # 1 − 5/8
    assert "Every run here was trained by an invocation with `--set train.nll_epochs=12`." in text
    # runs of different invocations in one --out are listed one by one, not as the first one's
    res["F-s1"]["sets"] = []
    text = "\n".join(render.render_dataset("us101", res))
    assert "Every run here" not in text
    assert "by run: F-s0: `--set train.nll_epochs=12`; F-s1: none." in text
    assert "today's" not in text  # partial configs (hand-written records): no drift line


def test_block_markers_keep_a_recipe_study_apart(tmp_path):
    begin, end = render.markers("recipe")
    assert begin == "<!-- reproduce_ngsim_recipe:begin -->"
    doc = tmp_path / "r.md"
    doc.write_text(f"# R\n\n{render.BEGIN}\nmain\n{render.END}\n")
    text = render.render(tmp_path / "empty", [], "recipe")
    assert text.startswith(begin) and text.endswith(end) and "not run yet" not in text
    render.write_doc(doc, text)
    render.write_doc(doc, text)
    out = doc.read_text()
    assert out.count(begin) == 1 and "\nmain\n" in out
    with pytest.raises(ValueError, match="--block no spaces"):
        render.markers("no spaces")
    with pytest.raises(SystemExit) as e:
        cli.main(["--render-only", "--block", "a b", "--write", str(doc)])
    assert e.value.code == 2 and doc.read_text() == out  # nothing written
    (tmp_path / "out" / "us101").mkdir(parents=True)
    rec = fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0])
    (tmp_path / "out" / "us101" / "cv.json").write_text(json.dumps(rec))
    text = render.render(tmp_path / "out", [], "recipe")
    assert "\n#### NGSIM US-101\n" in text and "Urban" not in text  # under its own section
    assert "\n### NGSIM US-101\n" in render.render(tmp_path / "out", [])


def test_write_doc_replaces_only_between_markers(tmp_path):
    doc = tmp_path / "results.md"
    doc.write_text(
        "# Results\n\nintro\n\n<!-- reproduce_ngsim:begin -->\nold\n"
        "<!-- reproduce_ngsim:end -->\n\n## After\n"
    )
    new = f"{render.BEGIN}\nnew table\n{render.END}"
    render.write_doc(doc, new)
    render.write_doc(doc, new)  # idempotent
    text = doc.read_text()
    assert "old" not in text and text.count("new table") == 1
    assert text.startswith("# Results\n\nintro\n") and text.endswith("## After\n")


def test_each_base_and_finetuning_setting_has_its_own_schedule_cache(tmp_path):
    dirs = {
        schedules.study_dir(tmp_path, base, ep, lr, clip)
        for base, ep, lr, clip in [
            ("sumo-s0", 1, 3e-4, 5.0),
            ("F-s0", 1, 3e-4, 5.0),
            ("sumo-s0", 2, 3e-4, 5.0),
            ("sumo-s0", 1, 1e-4, 5.0),
            ("sumo-s0", 1, 3e-4, None),
        ]
    }
    assert len(dirs) == 5 and all(d.parent == tmp_path / "schedules" for d in dirs)


def test_schedule_study_refuses_a_bad_sampler_or_base(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        schedules.main(["--out", str(tmp_path), "--samplers", "ddim"])
    assert (
        e.value.code == 2
        and "argument --samplers: ddim: expected name:steps" in capsys.readouterr().err
    )
    from cdstraj_jax.errors import InputError

    with pytest.raises(InputError, match="nope: --base: not a trained run"):
        schedules.base_fingerprint(tmp_path / "runs" / "nope")


def test_full_future_split_keeps_only_windows_with_a_5s_truth():
    class Fake:
        def load(self, split):
            fut_mask = np.zeros((5, 25), bool)
            fut_mask[[0, 3], :] = True
            fut_mask[1, :10] = True
            return {"fut_mask": fut_mask, "fut": np.arange(5)[:, None, None] * np.ones((5, 25, 2))}

    data = schedules.FullFutureSplit(Fake(), "test")
    assert data.num == 2
    (batch,) = data.batches("test", 4)
    np.testing.assert_array_equal(batch["sample_mask"], [True, True, False, False])
    np.testing.assert_array_equal(batch["fut"][:2, 0, 0], [0.0, 3.0])
    assert batch["fut"].shape == (4, 25, 2) and not batch["fut_mask"][2:].any()


class LastStepIs5:
    """A stand-in Checkpointer whose newest checkpoint is step 5."""

    def __init__(self, workdir):
        pass

    def latest_step(self, which="last"):
        return 5

    def close(self):
        pass


def test_a_run_that_stopped_early_is_scored_not_retrained(tmp_path, monkeypatch):
    from cdstraj_jax.evaluation import evaluate
    from cdstraj_jax.training import checkpoint, loop

    calls = []

    def fake_train(cfg, workdir, data, *, resume, progress):
        calls.append(resume)
        (tmp_path / "run" / "checkpoints").mkdir(parents=True)
        return {"status": "early_stopped", "step": 5, "train_s": 123.0}

    evals = []

    def fake_eval(workdir, data, split, *, which, points=None):
        evals.append((which, points))
        step = {"best": 4, "last": 5}[which]
        res = {
            p: {
                "rmse_m": dict.fromkeys(plan.HORIZONS, 1.0),
                "checkpoint": {"which": which, "step": step},
                "point": p,
            }
            for p in points or ("mode",)
        }
        return res if points else res["mode"]

    saved = []
    monkeypatch.setattr(loop, "train", fake_train)
    monkeypatch.setattr(evaluate, "evaluate_run", fake_eval)
    monkeypatch.setattr(checkpoint, "Checkpointer", LastStepIs5)
    monkeypatch.setattr(runs, "save_run_errors", lambda *a: saved.append(a[2]))
    result = tmp_path / "F-s0.json"
    args = ("F-s0", None, tmp_path / "run", tmp_path / "samples", result, {})
    runs.train_and_score(*args)
    record = json.loads(result.read_text())
    # The record's time is the loop's own, which counts every session of a resumed run.
    assert calls == [False] and record["summary"]["step"] == 5 and record["train_s"] == 123.0
    result.unlink()  # as if the session ended between training and scoring
    runs.train_and_score(*args)
    assert calls == [False]  # not resumed past its early stop
    test = json.loads(result.read_text())["test"]
    assert test["last"]["checkpoint"] == {"which": "last", "step": 5}
    assert test["best_mean"]["point"] == "mean" and test["best"]["point"] == "mode"
    # both points of the best checkpoint come from one pass; the last one is scored apart
    assert evals[-2:] == [("best", ("mode", "mean")), ("last", None)]
    assert saved == [tmp_path / "F-s0.errors.npz"] * 2


def test_a_run_killed_before_its_first_checkpoint_starts_afresh(tmp_path, monkeypatch):
    from cdstraj_jax.training import loop

    calls = []

    def fake_train(cfg, workdir, data, *, resume, progress):
        calls.append(resume)
        return {"status": "interrupted", "step": 0, "train_s": 1.0}

    monkeypatch.setattr(loop, "train", fake_train)
    run = tmp_path / "run"
    (run / "checkpoints" / "last").mkdir(parents=True)  # what orbax leaves before a save
    args = ("F-s0", None, run, tmp_path / "samples", tmp_path / "F-s0.json", {})
    with pytest.raises(SystemExit):  # interrupted: "rerun to resume"
        runs.train_and_score(*args)
    (run / "checkpoints" / "last" / "7").mkdir()  # a saved step
    with pytest.raises(SystemExit):
        runs.train_and_score(*args)
    assert calls == [False, True]
    assert not loop.has_checkpoint(tmp_path / "nothing")


def test_the_last_checkpoint_is_not_rescored_when_it_is_the_best(tmp_path, monkeypatch):
    from cdstraj_jax.evaluation import evaluate
    from cdstraj_jax.training import checkpoint

    (tmp_path / "run").mkdir()
    summary = {"summary": {"status": "done", "step": 5}, "train_s": 1.0, "resumed": False}
    (tmp_path / "run" / "trained.json").write_text(json.dumps(summary))
    evals = []

    def fake_eval(workdir, data, split, *, which, points=None):
        evals.append(which)
        rmse = dict.fromkeys(plan.HORIZONS, 1.0)
        return {p: {"rmse_m": rmse, "checkpoint": {"which": which, "step": 5}} for p in points}

    monkeypatch.setattr(evaluate, "evaluate_run", fake_eval)
    monkeypatch.setattr(checkpoint, "Checkpointer", LastStepIs5)
    monkeypatch.setattr(runs, "save_run_errors", lambda *a: None)
    result = tmp_path / "F-s0.json"
    runs.train_and_score("F-s0", None, tmp_path / "run", tmp_path, result, {})
    test = json.loads(result.read_text())["test"]
    assert evals == ["best"]
    assert test["last"]["checkpoint"] == {"which": "last", "step": 5}
    assert test["best"]["checkpoint"] == {"which": "best", "step": 5}


def test_write_doc_keeps_each_scripts_block_in_its_own_place(tmp_path):
    doc = tmp_path / "results.md"
    doc.write_text(
        f"# R\n\n## Real\n\n{render.BEGIN}\n{render.END}\n\n"
        f"## Schedules\n\n{schedules.BEGIN}\n{schedules.END}\n"
    )
    for i in range(2):
        render.write_doc(doc, f"{render.BEGIN}\ntables {i}\n{render.END}")
        render.write_doc(doc, f"{schedules.BEGIN}\nstudy {i}\n{schedules.END}")
    text = doc.read_text()
    assert text == (
        f"# R\n\n## Real\n\n{render.BEGIN}\ntables 1\n{render.END}\n\n"
        f"## Schedules\n\n{schedules.BEGIN}\nstudy 1\n{schedules.END}\n"
    )


def test_render_reports_sumo_seeds_as_their_own_row():
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "F-s0": fake_record("F-s0", [0.5, 1.0, 2.0, 3.0, 5.0], seed=0),
        "sumo-pretrain": fake_record("sumo-pretrain", [2.0] * 5),
        "sumo-s0": fake_record("sumo-s0", [0.4, 0.8, 1.6, 2.4, 3.0], seed=0),
        "sumo-s1": fake_record("sumo-s1", [0.6, 1.0, 1.8, 2.6, 5.0], seed=1),
    }
    text = "\n".join(render.render_dataset("us101", res))
    row = "| **CDSTraj (this code), SUMO pre-trained then fine-tuned** | 0.50 ± 0.10 |"
    assert row in text and "2 (seeds 0, 1) |" in text
    label = "CDSTraj (this code), SUMO pre-trained then fine-tuned"
    assert f"({label}, mean over seeds): 1 s +50.0 %" in text
    # the headline recipe's row comes first
    assert text.index(row) < text.index("| CDSTraj (this code), trained from scratch |")
    # On the urban scenes the headline is the model trained from scratch (the pre-training
    # failed its rule there): the same records put that row in bold instead.
    urban = "\n".join(render.render_dataset("urban", res))
    assert "| **CDSTraj (this code), trained from scratch** | 0.50 |" in urban
    assert "| CDSTraj (this code), SUMO pre-trained then fine-tuned | 0.50 ± 0.10 |" in urban
    # the pre-training run is not one of the fine-tuning seeds
    assert (
        "| CDSTraj (this code), trained from scratch | 0.50 | 1.00 | 2.00 | 3.00 | 5.00 | 2.00 "
        "| 1 (seed 0) |" in text
    )


def test_the_refit_study_trains_on_train_and_val_and_is_scored_on_the_shared_test_split(
    tmp_path, commonroad_ngsim, monkeypatch
):
    from cdstraj_jax.config import load_config, to_dict
    from cdstraj_jax.data.dataset import SampleDataset

    calls = {}

    def fake_train_and_score(name, cfg, workdir, samples, result_path, meta, test_samples=None):
        calls[name] = (cfg, Path(samples), Path(test_samples or samples))

    monkeypatch.setattr(runs, "train_and_score", fake_train_and_score)
    monkeypatch.setattr(runs, "prepare_sumo", lambda *a, **k: tmp_path / "sumo")
    out = tmp_path / "out"
    sets = [a for s in TINY_SETS for a in ("--set", s)]
    args = cli.build_parser().parse_args(
        ["--out", str(out), "--dataset", "us101", "--studies", "refit", "--sumo-seeds", "0"]
        + ["--only", "sumo-refit-s0"]
        + sets
    )
    assert [n for n, _ in plan.experiments(args)] == ["sumo-refit-s0"]
    # The pre-training is cached, so only the refit is "trained".
    base = load_config(str(plan.REPO / "configs/ngsim.py"), args.set)
    (out / "us101").mkdir(parents=True)
    pre = {"config": to_dict(plan.pretrain_config(base, args))}
    (out / "us101" / "sumo-pretrain.json").write_text(json.dumps(pre))
    runs.run_dataset("us101", args, {"commit": "x"})
    cfg, train_samples, test_samples = calls["sumo-refit-s0"]
    us = out / "us101"
    assert (train_samples, test_samples) == (us / "refit-samples", us / "samples")
    assert cfg.train.checkpoint_selection == "last" and cfg.train.early_stopping_patience is None
    assert cfg.train.init_from == str(us / "runs" / "sumo-pretrain")
    assert cfg.train.seed == 0 and list(calls) == ["sumo-refit-s0"]
    refit_ds, ds = SampleDataset(train_samples), SampleDataset(test_samples)
    assert refit_ds.num_samples("val") == 0 < ds.num_samples("val")
    refit_test, test = refit_ds.load("test"), ds.load("test")
    assert len(test["t0"]) > 0 and refit_test.keys() == test.keys()
    for k in test:  # the same test windows, window for window
        np.testing.assert_array_equal(refit_test[k], test[k], err_msg=k)
    assert refit_ds.num_samples("train") > ds.num_samples("train")
    val_scenes = dict(base.data.split_scenes)["val"]
    assert set(val_scenes) <= set(refit_ds.manifest["splits"]["train"]["scenes"])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--set", "data.split_scenes=null"], "sumo-refit-s0 (us101): refit: data.split_scenes"),
        (
            ["--finetune-set", "train.early_stopping_patience=2"],
            "sumo-refit-s0 (us101): train.early_stopping_patience 2 from --finetune-set",
        ),
    ],
)
def test_a_refit_that_cannot_train_is_refused_before_any_work(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        cli.main(
            ["--out", str(out), "--dataset", "us101", "--studies", "sumo", "refit"]
            + ["--sumo-seeds", "0", "--write", str(tmp_path / "r.md"), *extra]
        )
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists() and not (tmp_path / "r.md").exists()  # nothing was done


def test_concurrent_invocations_window_the_data_once(tmp_path, monkeypatch):
    import threading

    from cdstraj_jax.data import pipeline

    calls = []

    def slow_windows(tracks, samples, cfg):
        calls.append(samples)
        time.sleep(0.3)  # long enough for the other thread to find nothing there yet
        samples.mkdir()

    monkeypatch.setattr(pipeline, "make_windows", slow_windows)
    out = tmp_path / "us101"
    out.mkdir()
    cfg = type("Cfg", (), {"data": None})()
    threads = [threading.Thread(target=ex_data.prepare_refit, args=(out, cfg)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [out / "refit-samples"]


def test_render_gives_the_refit_seeds_their_own_row():
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "sumo-s0": fake_record("sumo-s0", [0.4, 0.8, 1.6, 2.4, 3.0], seed=0),
        "sumo-refit-s0": fake_record("sumo-refit-s0", [0.4, 0.8, 1.6, 2.4, 4.0], seed=0),
        "sumo-refit-s1": fake_record("sumo-refit-s1", [0.6, 1.0, 1.8, 2.6, 6.0], seed=1),
    }
    text = "\n".join(render.render_dataset("us101", res))
    label = "CDSTraj (this code), SUMO pre-trained then fine-tuned on train + val, last checkpoint"
    assert f"| {label} | 0.50 ± 0.10 |" in text and "2 (seeds 0, 1) |" in text
    assert f"({label}, mean over seeds): 1 s +50.0 %" in text and "5 s +37.5 %" in text
    # not mixed into the validation-selected seeds' row
    assert "| **CDSTraj (this code), SUMO pre-trained then fine-tuned** | 0.40 |" in text
    assert "the train + val rows: the last checkpoint" in text
    assert "the train + val rows" not in "\n".join(
        render.render_dataset("us101", {k: v for k, v in res.items() if "refit" not in k})
    )


def test_render_names_a_simulated_pretraining_table():
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "sumo-pretrain": {
            **fake_record("sumo-pretrain", [2.0] * 5),
            "data": "runs/sumo_us101.parquet",
            "data_t0_stride": 10,
            "data_train_windows": 1234,
        },
        "sumo-s1": fake_record("sumo-s1", [0.6, 1.0, 1.8, 2.6, 5.0], seed=1),
    }
    text = "\n".join(render.render_dataset("us101", res))
    assert (
        "SUMO pre-training data: `runs/sumo_us101.parquet`, windows with a `t0` every 10 "
        "frames, 1234 training windows." in text
    )
    res["sumo-pretrain"]["data"] = "bundled SUMO"
    assert "pre-training data" not in "\n".join(render.render_dataset("us101", res))


def test_a_cached_run_of_another_config_is_refused_not_reported(tmp_path, capsys):
    from cdstraj_jax.config import Config, override, to_dict, to_record

    cfg = to_dict(Config())
    path = tmp_path / "F-s0.json"
    assert not runs.is_cached(path, cfg)
    path.write_text(json.dumps({"name": "F-s0", "config": cfg}))
    assert runs.is_cached(path, cfg)
    other = to_dict(override(Config(), ["model.cv_lookback_frames=1"]))
    with pytest.raises(SystemExit) as e:
        runs.is_cached(path, other)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert str(path) in err and "'model.cv_lookback_frames': 3 there, 1 now" in err
    assert "\n" not in err
    # A record of the first config format (a null where the code took the default) is the
    # same config; one of today's format holds its "format".
    old = json.loads(json.dumps(cfg))
    old["train"]["init_from_checkpoint"] = old["diffusion"]["prediction"] = None
    path.write_text(json.dumps({"name": "F-s0", "config": old}))
    assert runs.is_cached(path, cfg)
    path.write_text(json.dumps({"name": "F-s0", "config": to_record(Config())}))
    assert runs.is_cached(path, cfg)


@pytest.mark.parametrize(
    ("argv", "unknown"),
    [
        (["--only", "G-s1"], "G-s1"),  # an ablation seed not in --ablation-seeds
        (["--ablations", "A", "--only", "A-s0", "B-s0"], "B-s0"),  # a letter not asked for
        (["--only", "sumo-s0", "F-s9"], "sumo-s0 F-s9"),  # no --studies sumo; a typo
    ],
)
def test_an_only_name_that_selects_nothing_is_refused(tmp_path, capsys, argv, unknown):
    """It used to select nothing, silently, and the invocation "succeeded" without training."""
    doc = tmp_path / "results.md"
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--studies", "mirror", "--write", str(doc)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"--only {unknown}: not a run of this invocation" in err and "A-s0" in err
    assert not doc.exists()
    args = cli.build_parser().parse_args(["--ablation-seeds", "0", "1", "--only", "G-s1"])
    assert [n for n, _ in plan.experiments(args)] == ["G-s1"]


def test_every_sumo_seed_shares_one_pretraining_config():
    """The second fine-tuning seed used to derive a pre-training of its own seed and stop on
    the first one's cached record ("cached run was trained with another config")."""
    from cdstraj_jax.config import load_config, override, to_dict

    args = cli.build_parser().parse_args(["--studies", "sumo", "--sumo-seeds", "1", "2"])
    base = load_config(str(plan.REPO / "configs/ngsim.py"), [])
    pre = to_dict(plan.pretrain_config(base, args))
    assert pre["train"]["seed"] == 1 and pre["train"]["early_stopping_patience"] is None
    assert (pre["train"]["mse_epochs"], pre["train"]["nll_epochs"]) == tuple(args.pretrain_epochs)
    planned = dict(plan.experiments(args))
    fine = [plan.run_config(base, planned[f"sumo-s{s}"]) for s in (1, 2)]
    assert [c.train.seed for c in fine] == [1, 2]
    # Asked for by --only sumo-s2, it is still the same pre-training (the first seed's).
    only = cli.build_parser().parse_args(
        ["--studies", "sumo", "--sumo-seeds", "1", "2", "--only", "sumo-s2"]
    )
    assert [n for n, _ in plan.experiments(only)] == ["sumo-s2"]
    assert to_dict(plan.pretrain_config(base, only)) == pre
    # Nor does the seeds' order: the pre-training's seed is its own (--pretrain-seed, default 1).
    for seeds in (["0", "1", "2"], ["2", "0"]):
        other = cli.build_parser().parse_args(["--studies", "sumo", "--sumo-seeds", *seeds])
        assert to_dict(plan.pretrain_config(base, other)) == pre
    seed0 = cli.build_parser().parse_args(["--pretrain-seed", "0"])
    assert plan.pretrain_config(base, seed0).train.seed == 0
    # Which checkpoint the fine-tunings take from it is theirs: `--set
    # train.init_from_checkpoint=last` reaches every run's config but not the pre-training's,
    # so its cached record still matches.
    last = override(base, ["train.init_from_checkpoint=last"])
    assert to_dict(plan.pretrain_config(last, args)) == pre
    assert plan.run_config(last, planned["sumo-s1"]).train.init_from_checkpoint == "last"
    # the default command fine-tunes seeds 0, 1 and 2 after the pre-training
    default = dict(plan.experiments(cli.build_parser().parse_args([])))
    assert [n for n in default if n.startswith("sumo-s")] == ["sumo-s0", "sumo-s1", "sumo-s2"]
    # and every ablation once, G (both time-mixing parts off) included
    ablations = {n: o["ablation"] for n, o in default.items() if "ablation" in o}
    assert ablations == {f"{m}-s0": m for m in "ABCDEG"}


def test_render_says_what_the_runs_differ_in_from_todays_config():
    """A block rendered after the config file moved on says what to --set to retrain its runs."""
    from cdstraj_jax.config import load_config, override, to_dict

    base = load_config(str(plan.REPO / "configs/ngsim.py"), [])
    args = cli.build_parser().parse_args(["--studies", "sumo", "--sumo-seeds", "1"])

    def record(name, cfg, overrides):
        rec = fake_record(name, [0.5, 1.0, 2.0, 3.0, 5.0])
        return {**rec, "config": to_dict(cfg), "overrides": overrides}

    sumo = {"train.seed": 1, "pretrain": "sumo-pretrain"}
    res = {
        "cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]),
        "F-s0": record("F-s0", override(base, ["train.seed=0"]), {"train.seed": 0}),
        "A-s0": record(
            "A-s0",
            plan.run_config(base, {"ablation": "A", "train.seed": 0}),
            {"ablation": "A", "train.seed": 0},
        ),
        "sumo-pretrain": record("sumo-pretrain", plan.pretrain_config(base, args), {}),
        "sumo-s1": record(
            "sumo-s1",
            override(base, ["train.seed=1", "train.init_from=runs/x/sumo-pretrain"]),
            sumo,
        ),
    }
    # the runs' own seeds, ablations, pre-training epochs and init_from are not drift
    assert config_drift("us101", res) == ({}, sorted(set(res) - {"cv"}))
    text = "\n".join(render.render_dataset("us101", res))
    assert "Every run here has today's `configs/ngsim.py` config, apart from" in text
    # one run trained with an older value, one whose record predates a key
    res["F-s0"]["config"]["model"]["cv_lookback_frames"] = 3
    del res["A-s0"]["config"]["train"]["early_stopping_per_stage"]
    drift, compared = config_drift("us101", res)
    assert drift == {
        "model.cv_lookback_frames": {"3": ["F-s0"]},
        "train.early_stopping_per_stage": {MISSING: ["A-s0"]},
    }
    line = next(x for x in render.render_dataset("us101", res) if "today's" in x)
    assert "`model.cv_lookback_frames=3` (F-s0), now 1;" in line
    assert "no `train.early_stopping_per_stage` (older record) (A-s0), now true." in line
    # a value every run shares is not followed by the list of runs
    for n in ("A-s0", "sumo-pretrain", "sumo-s1"):
        res[n]["config"]["model"]["cv_lookback_frames"] = 3
    drift, _ = config_drift("us101", res)
    assert drift["model.cv_lookback_frames"] == {"3": compared}
    line = next(x for x in render.render_dataset("us101", res) if "today's" in x)
    assert "with `model.cv_lookback_frames=3`, now 1;" in line


def test_a_finetune_set_reaches_the_finetunings_and_not_the_cached_pretraining(
    tmp_path, monkeypatch, capsys
):
    """``--set`` reaches both stages, so a fine-tuning-only change (its learning rate) used to
    retrain the pre-training too; ``--finetune-set`` leaves the cached one matching."""
    from cdstraj_jax.config import load_config, to_dict

    argv = ["--studies", "sumo", "--sumo-seeds", "0", "--out", str(tmp_path), "--dataset", "us101"]
    argv += ["--seeds", "0", "--ablations", "--only", "sumo-s0"]
    args = cli.build_parser().parse_args([*argv, "--finetune-set", "train.learning_rate=3e-4"])
    base = load_config(str(plan.REPO / "configs/ngsim.py"), [])
    out = tmp_path / "us101"
    out.mkdir()
    for b in ("cv", "ca"):
        (out / f"{b}.json").write_text("{}")
    pre = fake_record("sumo-pretrain", [0.9, 1.9, 2.8, 4.1, 6.5])
    pre["config"] = to_dict(plan.pretrain_config(base, args))
    (out / "sumo-pretrain.json").write_text(json.dumps(pre))
    trained = []
    monkeypatch.setattr(runs, "prepare_data", lambda *a: out / "samples")
    monkeypatch.setattr(runs, "prepare_sumo", lambda *a: out / "sumo-samples")
    monkeypatch.setattr(runs, "backfill_errors", lambda *a: None)
    monkeypatch.setattr(
        runs,
        "train_and_score",
        lambda name, cfg, *a, **k: trained.append((name, cfg, a)),
    )
    runs.run_dataset("us101", args, {"sets": []})
    # the pre-training was cached (not retrained); only the fine-tuning took the key
    assert [name for name, _, _ in trained] == ["sumo-s0"]
    _, cfg, (*_, meta) = trained[0]
    assert cfg.train.learning_rate == 3e-4 and base.train.learning_rate == 1e-3
    assert cfg.train.init_from == str(out / "runs" / "sumo-pretrain") and cfg.train.seed == 0
    assert meta["finetune_sets"] == ["train.learning_rate=3e-4"]
    assert meta["config"]["train"]["learning_rate"] == 3e-4
    # the rendered table says which runs had it, and the drift line names the value
    rec = {**fake_record("sumo-s0", [0.5, 1.0, 2.0, 3.0, 5.0]), **meta}
    res = {"cv": fake_record("cv", [1.0, 2.0, 3.0, 4.0, 8.0]), "sumo-pretrain": pre, "sumo-s0": rec}
    text = "\n".join(render.render_dataset("us101", res))
    assert "sumo-pretrain: none; sumo-s0: `--finetune-set train.learning_rate=3e-4`." in text
    assert "`train.learning_rate=0.0003` (sumo-s0), now 0.001" in text
    # not a training key, a run's own key, or an unknown one: status 2 before any work
    doc = tmp_path / "results.md"
    for bad, says in (
        ("model.embed_dim=8", "expected train.KEY=VALUE"),
        ("train.seed=3", "expected train.KEY=VALUE"),
        ("train.no_such_key=1", "config key 'train.no_such_key' does not exist"),
    ):
        trained.clear()
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--finetune-set", bad, "--write", str(doc)])
        assert e.value.code == 2
        assert says in capsys.readouterr().err.strip().splitlines()[-1]
        assert not trained and not doc.exists()
