"""Running the plan: train (or resume), score and record each run, then the ensembles.

Every run's record is cached: a rerun skips finished runs, resumes interrupted ones from their
checkpoints and refuses a cached record of another config (:func:`is_cached`), so one job can
be split over sessions and processes.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cdstraj_jax.experiments.data import prepare_data, prepare_refit, prepare_sumo
from cdstraj_jax.experiments.plan import ensembles, finetune_sets, plan, pretrain_config
from cdstraj_jax.experiments.scores import (
    backfill_errors,
    errors_path,
    record_fingerprint,
    save_run_errors,
)
from cdstraj_jax.experiments.tables import fmt_row


def is_cached(path: Path, config: dict) -> bool:
    """Whether ``path`` holds a finished run of ``config``; exits (status 2) if it holds a run
    of another config, which would otherwise be reported as this command's result.

    Args:
        path: the run's record.
        config: the config it should have (:func:`~cdstraj_jax.config.to_dict`); the
            record's is read as migrated (:func:`~cdstraj_jax.config.migrate`), so a record of
            an older format holds the values its keys meant.
    """
    from cdstraj_jax.config import config_diff, migrate

    if not path.exists():
        return False
    diff = config_diff(migrate(json.loads(path.read_text()).get("config", {})), config)
    if diff:
        key, (was, now) = next(iter(diff.items()))
        print(
            f"error: {path}: cached run was trained with another config ('{key}': {was!r} "
            f"there, {now!r} now; {len(diff)} difference(s)); use another --out, or --set "
            "the values it was trained with",
            file=sys.stderr,
        )
        sys.exit(2)
    return True


def train_and_score(
    name: str, cfg, workdir: Path, samples: Path, result_path: Path, meta, test_samples=None
):
    """Trains one run (resuming a partial one) and writes its best/last test metrics.

    Args:
        test_samples: the sample directory whose test split is scored (default ``samples``).
    """
    from cdstraj_jax.evaluation.evaluate import evaluate_run
    from cdstraj_jax.training.checkpoint import Checkpointer
    from cdstraj_jax.training.loop import has_checkpoint, train

    finished = workdir / "trained.json"
    if finished.exists():  # trained (e.g. stopped early) but not yet scored
        done = json.loads(finished.read_text())
        summary, train_s, resume = done["summary"], done["train_s"], done["resumed"]
    else:
        # A run killed before its first save left an empty checkpoints/ and starts afresh.
        resume = has_checkpoint(workdir)
        summary = train(cfg, str(workdir), str(samples), resume=resume, progress=False)
        # The loop's time over all of the run's sessions, so a resumed run is not counted
        # from its resume only.
        train_s = summary["train_s"]
        if summary["status"] not in ("done", "early_stopped"):
            sys.exit(f"{name}: training {summary['status']}; rerun to resume")
        finished.write_text(
            json.dumps({"summary": summary, "train_s": train_s, "resumed": resume}, default=str)
        )
    t1 = time.perf_counter()
    test_samples = samples if test_samples is None else test_samples
    # The best checkpoint is also scored at its mixture mean (``--point mean``), not the
    # paper's most probable mode: what the choice of point prediction is worth. Both points
    # come from one prediction pass, and the last checkpoint is only rescored when it is not
    # the best one, because the diffusion sampling dominates an evaluation's cost.
    best = evaluate_run(workdir, test_samples, "test", which="best", points=("mode", "mean"))
    scores = {"best": best["mode"], "best_mean": best["mean"]}
    ck = Checkpointer(workdir)
    try:
        last_step = ck.latest_step("last")
    finally:
        ck.close()
    if last_step == best["mode"]["checkpoint"]["step"]:
        scores["last"] = {**best["mode"], "checkpoint": {"which": "last", "step": last_step}}
    else:
        scores["last"] = evaluate_run(workdir, test_samples, "test", which="last")
    save_run_errors(workdir, test_samples, errors_path(result_path), scores["best"])
    record = {
        "name": name,
        **meta,
        "train_s": train_s,
        "resumed": resume,
        "eval_s": time.perf_counter() - t1,
        "summary": summary,
        "test": scores,
    }
    result_path.write_text(json.dumps(record, indent=1, default=str))
    print(f"[{name}] {train_s:.0f} s, test RMSE {fmt_row(scores['best'])}", flush=True)


def score_ensemble(name: str, members: list[str], out: Path, samples: Path, meta) -> None:
    """Scores the runs ``members`` under ``out`` as one ensemble on the test split, at the mean
    of their most probable modes and of their mixture means (one prediction pass), and leaves
    its record and per-window errors beside theirs; cached while the members' records are
    unchanged. Members not trained (yet) are reported and the ensemble skipped, so a job split
    over sessions scores it once its last member is in."""
    from cdstraj_jax.evaluation.evaluate import evaluate_run

    missing = [
        m
        for m in members
        if not (out / f"{m}.json").exists() or not (out / "runs" / m / "checkpoints").exists()
    ]
    if missing:
        print(f"[{name}] not scored: {', '.join(missing)} not trained under {out}", flush=True)
        return
    fingerprints = {
        m: record_fingerprint(json.loads((out / f"{m}.json").read_text())) for m in members
    }
    path = out / f"{name}.json"
    workdirs = [out / "runs" / m for m in members]
    if path.exists() and json.loads(path.read_text()).get("member_records") == fingerprints:
        backfill_errors(workdirs, samples, path)
        return
    t1 = time.perf_counter()
    scores = evaluate_run(workdirs, samples, "test", which="best", points=("mode", "mean"))
    errors_path(path).unlink(missing_ok=True)  # they stand for the old members
    save_run_errors(workdirs, samples, errors_path(path), scores["mode"])
    record = {
        "name": name,
        **meta,
        "members": members,
        "member_records": fingerprints,
        "eval_s": time.perf_counter() - t1,
        "test": {"best": scores["mode"], "best_mean": scores["mean"]},
    }
    path.write_text(json.dumps(record, indent=1, default=str))
    print(
        f"[{name}] ensemble of {', '.join(members)}, test RMSE {fmt_row(record['test']['best'])}",
        flush=True,
    )


def score_baseline(baseline: str, out: Path, samples: Path, cfg, meta) -> None:
    """Scores a baseline on the test split of ``samples``: its record ``<out>/<baseline>.json``
    and per-window errors beside it (both cached).

    Args:
        baseline: ``cv`` or ``ca``.
        out: the folder of the records.
        samples: the sample directory.
        cfg: the config it is scored under (its data section; the CV base's look-back).
        meta: what the record carries.
    """
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import evaluate_baseline

    path = out / f"{baseline}.json"
    if not path.exists():
        r = evaluate_baseline(baseline, SampleDataset(samples), cfg, "test")
        path.write_text(json.dumps({"name": baseline, **meta, "test": {"best": r}}, default=str))
        errors_path(path).unlink(missing_ok=True)  # a new record: its errors are stale
    backfill_errors(baseline, samples, path)


def pretrain(pre: str, out: Path, base, args, samples: Path, meta) -> None:
    """Trains the SUMO pre-training ``pre`` that fine-tunings start from (cached): windows
    the pre-training tracks, then trains :func:`~cdstraj_jax.experiments.plan.pretrain_config`
    in ``<out>/runs/<pre>``, scored on the test split of ``samples`` for its record.

    Args:
        pre: its run name (``sumo-pretrain``).
        out: the data set's folder.
        base: the data set's config.
        args: the invocation (``--pretrain-*``).
        samples: the data set's sample directory.
        meta: what the record carries.
    """
    from cdstraj_jax.config import to_dict, to_record
    from cdstraj_jax.data.dataset import SampleDataset

    pre_samples = prepare_sumo(out, base, args.pretrain_data, args.pretrain_t0_stride)
    pre_cfg = pretrain_config(base, args)
    if is_cached(out / f"{pre}.json", to_dict(pre_cfg)):
        return
    pre_ds = SampleDataset(pre_samples)
    train_and_score(
        pre,
        pre_cfg,
        out / "runs" / pre,
        pre_samples,
        out / f"{pre}.json",
        {
            **meta,
            "config": to_record(pre_cfg),
            "data": args.pretrain_data or "bundled SUMO",
            "data_t0_stride": pre_ds.data_config.t0_stride,
            "data_train_windows": pre_ds.num_samples("train"),
        },
        test_samples=samples,
    )


def run_dataset(name: str, args, meta) -> None:
    """Everything the invocation ``args`` plans on data set ``name``: its data, the CV and CA
    baselines, each run (its pre-training first, where it has one) and the ensembles; cached.

    Args:
        meta: what every record carries (:func:`~cdstraj_jax.experiments.plan.invocation_meta`).
    """
    from cdstraj_jax.config import to_dict, to_record

    base, runs = plan(name, args)
    fine_sets = finetune_sets(args)
    out = Path(args.out) / name
    samples = prepare_data(name, out, base)
    for b in ("cv", "ca"):
        score_baseline(b, out, samples, base, meta)
    for run_name, overrides, run_cfg in runs:
        result_path = out / f"{run_name}.json"
        pre = overrides.get("pretrain")
        fine = fine_sets if pre else []
        if is_cached(result_path, to_dict(run_cfg)):
            workdir = out / "runs" / run_name
            if (workdir / "checkpoints").exists():
                backfill_errors(workdir, samples, result_path)
            continue
        if pre:
            pretrain(pre, out, base, args, samples, meta)
        rec_meta = {**meta, "overrides": overrides, "config": to_record(run_cfg)}
        if fine:
            rec_meta["finetune_sets"] = fine
        # A refit run trains on its own windows and is scored on the test split of the same
        # sample directory as every other row, so the bootstrap pairs the same windows.
        train_samples = prepare_refit(out, run_cfg) if overrides.get("refit") else samples
        train_and_score(
            run_name,
            run_cfg,
            out / "runs" / run_name,
            train_samples,
            result_path,
            rec_meta,
            test_samples=samples,
        )
    for ens_name, members in ensembles(args):
        score_ensemble(ens_name, members, out, samples, meta)
