"""The results tables on real data, one command: convert → windows → train → evaluate → docs.

Usage:
    python benchmarks/reproduce_ngsim.py [--out runs/reproduce] [--dataset us101 urban]
        [--seeds 0 1 2] [--ablations A B C D E G] [--ablation-seeds 0]
        [--studies mirror sumo refit ensemble] [--sumo-seeds 0 1 2] [--pretrain-seed 1]
        [--pretrain-epochs MSE NLL]
        [--pretrain-data TRACKS] [--pretrain-t0-stride N] [--set KEY=VALUE ...]
        [--finetune-set train.KEY=VALUE ...]
        [--only MODEL ...] [--write docs/results.md] [--render-only] [--block NAME]

For each data set (``us101``: ``configs/ngsim.py`` on the US-101 scenes; ``urban``:
``configs/mocad.py`` on Lankershim + Peachtree) it converts the CommonRoad scenes of
``../shared/data/commonroad-ngsim`` (or ``$CDSTRAJ_SHARED_DATA``), windows them with the
config, then trains and evaluates, on the test split:

* ``F-s<seed>``: the full model, once per ``--seeds`` (reported as mean ± std);
* ``A-s<seed>`` … ``E-s<seed>``: the paper's ablations (:data:`cdstraj_jax.config.ABLATIONS`),
  and ``G-s<seed>``, which drops both the temporal LSTM and the ST fusion, once per
  ``--ablation-seeds`` (default 0); an ablation of several seeds is one row, its mean ± std,
  paired with the full model's mean at the same seeds;
* ``nomirror-s0`` (``--studies mirror``): the full model without the mirror augmentation;
* ``sumo-pretrain`` + ``sumo-s<seed>`` (``--studies sumo``): the full model pre-trained once on
  the bundled SUMO highway data (``--pretrain-epochs``, default 1 MSE + 1 NLL epoch over its
  ~17k training windows), or on a table of ``cdstraj simulate`` (``--pretrain-data``, e.g. the
  congested ``configs/sumo_us101.py``, windowed with a ``t0`` every ``--pretrain-t0-stride``
  frames), then fine-tuned on the data set with the config's whole schedule
  (``train.init_from``), once per ``--sumo-seeds`` (default 0, 1, 2); the pre-training's own
  seed is ``--pretrain-seed`` (default 1, the seed of every pre-training in the current
  tables), so which fine-tuning seeds are asked for never changes it. A ``--set`` reaches both
  stages; a ``--finetune-set train.KEY=VALUE`` reaches the fine-tunings only (e.g. their
  learning rate), so they start from the same cached pre-training;
* ``sumo-refit-s<seed>`` (``--studies refit``): the same fine-tunings from the same pre-training,
  on the training and validation scenes (:func:`cdstraj_jax.config.refit`: windowed into
  ``<out>/<dataset>/refit-samples``, no early stopping, the last checkpoint evaluated), scored
  on the test split of ``samples`` like every other row; a refit that cannot train (a hashed
  split, a ``--finetune-set`` early stopping) is refused before any run starts;
* ``F-ens``, ``sumo-ens`` and ``sumo-refit-ens`` (``--studies ensemble``): the ``--seeds``
  (``--sumo-seeds``) runs
  of a group scored as one predictor (:mod:`cdstraj_jax.evaluation.ensemble`: the mean of the
  members' points, the uniform mixture of their mixtures for the NLL), trained nothing; a
  group of fewer than two seeds has none. It is rescored when a member's record changes, and
  ``--only`` selects it by name (``--only sumo-ens`` scores the cached members);
* the constant-velocity and constant-acceleration baselines.

Every run's best checkpoint also leaves its per-window test errors
(``<out>/<dataset>/<name>.errors.npz``,
:func:`cdstraj_jax.evaluation.significance.save_errors`; a cached run without one gets it from
the next invocation that names it, unless that is ``--render-only``), so the tables carry
vehicle-clustered bootstrap intervals: each group's gain over CV, and the full model's gain
over each ablation at 4 and 5 s. Every run's best *and* last checkpoints are scored, which
measures early stopping / checkpoint selection for free, and the best one once more at its
mixture mean (``--point mean``) beside the paper's most probable mode. Each finished run leaves
``<out>/<dataset>/<name>.json``; a rerun skips finished runs and resumes interrupted ones from
their checkpoints, so the job can be split over sessions. ``--render-only`` just rewrites the
tables from the JSON files. The tables go between the ``reproduce_ngsim`` markers of
``--write`` with the commit, seeds and wall times; ``--block NAME`` writes them between
``reproduce_ngsim_NAME`` markers instead, so a recipe study (``--set`` overrides, its own
``--out``) sits beside the main tables.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cdstraj_jax import provenance
from cdstraj_jax.config import ABLATIONS

REPO = Path(__file__).resolve().parents[1]
DATASETS = {
    "us101": ("configs/ngsim.py", ("us101",)),
    "urban": ("configs/mocad.py", ("lankershim", "peachtree")),
}
HORIZONS = ("1s", "2s", "3s", "4s", "5s")
# Reported on the full NGSIM (the paper's Table 1); for scale only, not this data.
REPORTED = {
    "CS-LSTM (reported, full NGSIM)": (0.61, 1.27, 2.09, 3.10, 4.37),
    "CDSTraj (reported, full NGSIM)": (0.36, 0.86, 1.36, 2.02, 2.85),
}
COMPONENTS = (
    ("diffusion", "use_diffusion"),
    ("temporal LSTM", "use_temporal_encoder"),
    ("spatial attn", "use_spatial_encoder"),
    ("ST fusion", "use_st_fusion"),
    ("maneuver dec.", "use_maneuver_decoder"),
)
ABLATION_LETTERS = "".join(k for k in ABLATIONS if k != "F")
"""The ablations run by default and reported in the ablation table (A–E, and G)."""
GROUPS = (
    ("sumo-s", "CDSTraj (this code), SUMO pre-trained then fine-tuned"),
    (
        "sumo-refit-s",
        "CDSTraj (this code), SUMO pre-trained then fine-tuned on train + val, last checkpoint",
    ),
    ("F-s", "CDSTraj (this code), trained from scratch"),
)
"""Runs reported as mean ± std over their seeds: (name prefix, row label)."""
HEADLINE = {"us101": "sumo-s", "urban": "F-s"}
"""Each data set's headline recipe (its row in bold), chosen on validation by the rules in
docs/results.md: on US-101 the SUMO pre-training (3-6 % at 5 s over three seeds); on the urban
scenes training from scratch, since the pre-training failed its rule there."""
BEGIN, END = "<!-- reproduce_ngsim:begin -->", "<!-- reproduce_ngsim:end -->"
PAIRED_HORIZONS = ("4s", "5s")
"""Where the ablation table pairs the full model with each ablation: the goal's horizon, and
4 s, whose 495 US-101 test windows (52 vehicles) judge far more finely than 5 s's 36."""
BOOTSTRAP = {"num_resamples": 2000, "level": 0.95, "seed": 0}
"""The tables' intervals: as ``cdstraj compare``'s defaults."""


def shared_data() -> Path:
    env = os.environ.get("CDSTRAJ_SHARED_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root / "commonroad-ngsim"


def commit() -> str:
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            # docs/ excluded: these scripts rewrite docs/results.md while runs go on.
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs"],
            cwd=REPO,
            capture_output=True,
            text=True,
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except OSError:
        return "unknown"


def experiments(args) -> list[tuple[str, dict]]:
    """``(name, overrides)`` in the order they run (the most informative first).

    Raises:
        ValueError: an ``--only`` name that is not a run of these flags.
    """
    out = [(f"F-s{s}", {"train.seed": s}) for s in args.seeds[:1]]
    for m in args.ablations:
        out += [(f"{m}-s{s}", {"ablation": m, "train.seed": s}) for s in args.ablation_seeds]
    out += [(f"F-s{s}", {"train.seed": s}) for s in args.seeds[1:]]
    if "mirror" in args.studies:
        out.append(("nomirror-s0", {"train.mirror_prob": 0.0, "train.seed": 0}))
    if "sumo" in args.studies:  # one pre-training, fine-tuned once per --sumo-seeds
        out += [
            (f"sumo-s{s}", {"train.seed": s, "pretrain": "sumo-pretrain"}) for s in args.sumo_seeds
        ]
    if "refit" in args.studies:  # the same fine-tunings on train + val (config.refit)
        out += [
            (f"sumo-refit-s{s}", {"train.seed": s, "pretrain": "sumo-pretrain", "refit": True})
            for s in args.sumo_seeds
        ]
    if args.only:
        # A name the plan lacks used to select nothing, silently: an ablation letter or seed
        # the flags do not ask for, or a typo.
        planned = [name for name, _ in out] + [name for name, _ in ensembles(args, only=False)]
        unknown = [n for n in args.only if n not in planned]
        if unknown:
            raise ValueError(
                f"--only {' '.join(unknown)}: not a run of this invocation (its runs: "
                f"{' '.join(planned)}); add the seed to --seeds, "
                "--ablation-seeds or --sumo-seeds, the letter to --ablations, the study to "
                "--studies"
            )
        out = [e for e in out if e[0] in args.only]
    return out


STUDIES = ("mirror", "sumo", "refit", "ensemble")
"""``--studies``, all run by default: no mirroring, the SUMO recipe, the SUMO recipe refit on
train + val, the seed ensembles."""
ENSEMBLE_GROUPS = {"F-s": "F-ens", "sumo-s": "sumo-ens", "sumo-refit-s": "sumo-refit-ens"}
"""The ``ensemble`` study's predictors: a seed group's name prefix → its ensemble's name."""


def ensembles(args, only: bool = True) -> list[tuple[str, list[str]]]:
    """``(name, member runs)`` of the ``ensemble`` study: each group of two or more seeds in
    this invocation (``--seeds``; ``--sumo-seeds`` with the ``sumo`` and ``refit`` studies), as
    one predictor.

    Args:
        only: keep only the ``--only`` names (when given).
    """
    if "ensemble" not in args.studies:
        return []
    seeds = {
        "F-s": args.seeds,
        "sumo-s": args.sumo_seeds if "sumo" in args.studies else [],
        "sumo-refit-s": args.sumo_seeds if "refit" in args.studies else [],
    }
    out = [
        (ENSEMBLE_GROUPS[prefix], [f"{prefix}{s}" for s in sorted(set(group))])
        for prefix, group in seeds.items()
        if len(set(group)) >= 2
    ]
    if only and args.only:
        out = [e for e in out if e[0] in args.only]
    return out


def record_fingerprint(record: dict) -> str:
    """A short hash of a run's record: an ensemble is rescored when one of its members' changes
    (retrained, rescored)."""
    import hashlib

    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


def run_config(base, overrides: dict):
    """``base`` with a run's ablation letter, refit (train + val) and ``train.*`` overrides
    applied."""
    from cdstraj_jax.config import ablation, override, refit

    cfg = base
    if "ablation" in overrides:
        cfg = ablation(cfg, overrides["ablation"])
    if overrides.get("refit"):
        cfg = refit(cfg)
    sets = [f"{k}={v}" for k, v in overrides.items() if k.startswith("train.")]
    return override(cfg, sets)


FINETUNE_OWN_KEYS = ("train.seed", "train.init_from")
"""What a fine-tuning takes from its name and its pre-training, not from ``--finetune-set``."""


def finetune_sets(args) -> list[str]:
    """``--finetune-set`` as ``override`` strings: ``train.*`` keys other than the run's own.

    Raises:
        ValueError: not ``train.KEY=VALUE``, or a key of :data:`FINETUNE_OWN_KEYS`.
    """
    for item in args.finetune_set:
        key, eq, _ = item.partition("=")
        if not eq or not key.startswith("train.") or key in FINETUNE_OWN_KEYS:
            raise ValueError(
                f"--finetune-set {item}: expected train.KEY=VALUE (a training key; the model "
                "must match the pre-training's checkpoint), not one of "
                + ", ".join(FINETUNE_OWN_KEYS)
            )
    return list(args.finetune_set)


def pretrain_config(base, args):
    """The SUMO pre-training's config, shared by every ``--sumo-seeds`` fine-tuning: ``base``
    with ``--pretrain-epochs``, no early stopping, and ``--pretrain-seed``. It starts from its
    seed, so ``train.init_from_checkpoint`` (which of its checkpoints the fine-tunings take,
    a ``--set`` for them) is reset: it must not make the cached pre-training another config.

    It must not depend on which fine-tuning asks for it: derived from each fine-tuning's own
    config (as before), it took that run's seed, so the second seed found the first one's
    cached pre-training "of another config" and stopped. Until ``--pretrain-seed`` it took the
    first ``--sumo-seeds`` value, so the order of the seeds on the command line changed it.
    """
    from cdstraj_jax.config import override

    mse_e, nll_e = args.pretrain_epochs
    cfg = override(
        base,
        [
            f"train.seed={args.pretrain_seed}",
            "train.early_stopping_patience=null",
            f"train.mse_epochs={mse_e}",
            f"train.nll_epochs={nll_e}",
            "train.init_from_checkpoint=null",
        ],
    )
    return dataclasses.replace(cfg, name=f"{base.name}-sumo-pretrain")


@contextlib.contextmanager
def locked(out: Path):
    """Holds an exclusive lock on ``out``'s data (``out/.data.lock``) while a block makes it,
    so invocations split over processes (``--only`` one run each) convert and window once: a
    second windowing would swap the directory under the first one's training."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".data.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def prepare_data(name: str, out: Path, cfg) -> Path:
    """Converts and windows one data set (cached); returns the sample directory."""
    from cdstraj_jax.data.pipeline import convert, make_windows

    tracks, samples = out / "tracks.parquet", out / "samples"
    t0 = time.perf_counter()
    with locked(out):
        if not tracks.exists():
            inputs = [str(shared_data() / d) for d in DATASETS[name][1]]
            convert("commonroad", inputs, tracks)
        if not samples.exists():
            make_windows(tracks, samples, cfg.data)
    print(f"[{name}] data ready in {time.perf_counter() - t0:.1f} s", flush=True)
    return samples


def prepare_refit(out: Path, cfg) -> Path:
    """Windows the data set's tracks with a :func:`~cdstraj_jax.config.refit` config (the
    validation scenes in the training split, at its ``t0`` stride); cached."""
    from cdstraj_jax.data.pipeline import make_windows

    samples = out / "refit-samples"
    with locked(out):
        if not samples.exists():
            make_windows(out / "tracks.parquet", samples, cfg.data)
    return samples


def prepare_sumo(out: Path, cfg, tracks: str | None = None, t0_stride: int | None = None) -> Path:
    """Windows the pre-training tracks with ``cfg``'s windowing (hashed scene split).

    Args:
        tracks: a SUMO track table (``cdstraj simulate``); ``None``: the bundled one.
        t0_stride: the windows' ``t0`` stride (``None``: the config's). Simulated scenes
            give far more windows than a CommonRoad scene, so a coarser stride keeps the
            pre-training to a few hundred steps without dropping scenes.
    """
    from cdstraj_jax.data.bundled import bundled_tracks_path
    from cdstraj_jax.data.pipeline import make_windows

    samples = out / "sumo-samples"
    with locked(out):
        if samples.exists():
            return samples
        data = dataclasses.replace(cfg.data, split_scenes=None)
        if t0_stride is not None:
            data = dataclasses.replace(data, t0_stride=t0_stride, eval_t0_stride=t0_stride)
        make_windows(bundled_tracks_path() if tracks is None else tracks, samples, data)
    return samples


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


def errors_path(result_path: Path) -> Path:
    """Where a run's (or baseline's) per-window test errors sit beside its record."""
    return result_path.with_name(f"{result_path.stem}.errors.npz")


def rmse_mismatch(errors, sample_hz: float, best: dict) -> str | None:
    """Where per-window errors disagree with a record's RMSE (relative 1e-3), or ``None``.

    Args:
        errors: :class:`~cdstraj_jax.evaluation.significance.PointErrors` of the test split.
        sample_hz: the windows' sample rate, Hz.
        best: the record's ``test.best`` result (its ``rmse_m`` in metres).
    """
    from cdstraj_jax.evaluation.significance import rmse_by_horizon

    got = rmse_by_horizon(errors, sample_hz)
    for h in HORIZONS:
        want = best["rmse_m"][h]
        if (want is None) != (got[h] is None) or (
            want is not None and not np.isclose(got[h], want, rtol=1e-3)
        ):
            return f"per-window errors give RMSE {got[h]} m at {h}, the record {want} m"
    return None


def save_run_errors(
    predictor: str | Path | list[Path], samples: Path, path: Path, best: dict
) -> bool:
    """Writes the per-window test errors of a run's best checkpoint, or of a baseline, to
    ``path``, if they give the record's RMSE.

    They come from a second prediction pass with the key :func:`evaluate_run` used, so they
    must give the record's RMSE; otherwise nothing is written (with a warning), rather than
    put intervals around other numbers than the table's (e.g. a run scored by an older
    version, or on another CPU), and the table shows that run's plain gain.

    Args:
        predictor: a training workdir (its best checkpoint at the most probable mode), a
            list of them (an ensemble: the mean of those points), or a baseline's name
            (``cv``, ``ca``).
        samples: the sample directory whose test split is scored.
        path: the ``.errors.npz`` file to write.
        best: the record's ``test.best`` result.

    Returns:
        Whether the file was written.
    """
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import predictor_errors
    from cdstraj_jax.evaluation.significance import save_errors

    ds = SampleDataset(samples)
    predictor = [str(p) for p in predictor] if isinstance(predictor, list) else str(predictor)
    errors = predictor_errors(predictor, ds, "test", which="best")
    hz = ds.data_config.sample_hz
    problem = rmse_mismatch(errors, hz, best)
    if problem:
        path.unlink(missing_ok=True)  # an older file would stand for the new record
        print(f"warning: {path}: not written: {problem}", file=sys.stderr, flush=True)
        return False
    save_errors(path, errors, hz)
    return True


def backfill_errors(predictor: str | Path | list[Path], samples: Path, result_path: Path) -> None:
    """Gives a record scored before the records had per-window errors (or whose errors were
    dropped) its ``.errors.npz``, from its recorded best result (:func:`save_run_errors`)."""
    if not errors_path(result_path).exists():
        best = json.loads(result_path.read_text())["test"]["best"]
        save_run_errors(predictor, samples, errors_path(result_path), best)


def fmt_row(result: dict) -> str:
    r = result["rmse_m"]
    return " / ".join("–" if r[h] is None else f"{r[h]:.2f}" for h in HORIZONS)


def is_cached(path: Path, config: dict) -> bool:
    """Whether ``path`` holds a finished run of ``config``; exits (status 2) if it holds a run
    of another config, which would otherwise be reported as this command's result."""
    from cdstraj_jax.config import config_diff

    if not path.exists():
        return False
    diff = config_diff(json.loads(path.read_text()).get("config", {}), config)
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


def plan(name: str, args) -> tuple:
    """``(base config, [(run name, overrides, the config it trains), ...])`` of data set
    ``name``, in the order :func:`experiments` runs them: a fine-tuning starts from the
    pre-training's best checkpoint, with the ``--finetune-set`` keys, which the pre-training
    does not see.

    Raises:
        InputError: a run whose config is refused (named), or an unknown ``--finetune-set`` key.
    """
    from cdstraj_jax.config import load_config, override
    from cdstraj_jax.errors import InputError

    base = load_config(str(REPO / DATASETS[name][0]), args.set)
    fine = finetune_sets(args)
    override(base, fine)  # an unknown key or bad value fails before any work
    out = Path(args.out) / name
    runs = []
    for run_name, overrides in experiments(args):
        try:
            cfg = run_config(base, overrides)
        except InputError as e:
            raise InputError(e.path, f"{run_name} ({name}): {e.message}") from None
        pre = overrides.get("pretrain")
        if pre:
            cfg = override(cfg, [*fine, f"train.init_from={out / 'runs' / pre}"])
        runs.append((run_name, overrides, cfg))
    return base, runs


def run_dataset(name: str, args, meta) -> None:
    from cdstraj_jax.config import to_dict
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import evaluate_baseline

    base, runs = plan(name, args)
    fine_sets = finetune_sets(args)
    out = Path(args.out) / name
    samples = prepare_data(name, out, base)
    for b in ("cv", "ca"):
        path = out / f"{b}.json"
        if not path.exists():
            r = evaluate_baseline(b, SampleDataset(samples), base, "test")
            path.write_text(json.dumps({"name": b, **meta, "test": {"best": r}}, default=str))
            errors_path(path).unlink(missing_ok=True)  # a new record: its errors are stale
        backfill_errors(b, samples, path)
    for run_name, overrides, run_cfg in runs:
        result_path = out / f"{run_name}.json"
        pre = overrides.get("pretrain")
        pre_dir = out / "runs" / pre if pre else None
        fine = fine_sets if pre else []
        if is_cached(result_path, to_dict(run_cfg)):
            workdir = out / "runs" / run_name
            if (workdir / "checkpoints").exists():
                backfill_errors(workdir, samples, result_path)
            continue
        if pre:
            pre_samples = prepare_sumo(out, base, args.pretrain_data, args.pretrain_t0_stride)
            pre_cfg = pretrain_config(base, args)
            if not is_cached(out / f"{pre}.json", to_dict(pre_cfg)):
                pre_ds = SampleDataset(pre_samples)
                train_and_score(
                    pre,
                    pre_cfg,
                    pre_dir,
                    pre_samples,
                    out / f"{pre}.json",
                    {
                        **meta,
                        "config": to_dict(pre_cfg),
                        "data": args.pretrain_data or "bundled SUMO",
                        "data_t0_stride": pre_ds.data_config.t0_stride,
                        "data_train_windows": pre_ds.num_samples("train"),
                    },
                    test_samples=samples,
                )
        rec_meta = {**meta, "overrides": overrides, "config": to_dict(run_cfg)}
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


# --------------------------------------------------------------------------------------------
# Rendering.
# --------------------------------------------------------------------------------------------


def load_results(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}


def load_all_errors(out: Path) -> dict[str, tuple]:
    """``{name: (PointErrors, sample_hz, path)}`` of every ``<name>.errors.npz`` in ``out``."""
    from cdstraj_jax.evaluation.significance import load_errors

    return {
        p.name.removesuffix(".errors.npz"): (*load_errors(p), p)
        for p in sorted(out.glob("*.errors.npz"))
    }


def bootstrap_gain(res: dict, errors: dict, a: list[str], b: str | list[str]) -> dict | None:
    """The paired, vehicle-clustered bootstrap of the mean of runs ``a`` against ``b``.

    Args:
        res: the records (:func:`load_results`).
        errors: ``{name: (PointErrors, sample_hz, path)}`` (:func:`load_all_errors`).
        a: the runs averaged on side A (e.g. a model's seeds).
        b: the reference (e.g. ``cv``), or the runs averaged on side B (an ablation's seeds).

    Returns:
        :func:`cdstraj_jax.evaluation.significance.compare`'s result, or ``None`` when one of
        them has no per-window errors (e.g. it was scored by an older version of this script).

    Raises:
        InputError: an error file that does not give its record's RMSE, or error files of
            other windows than each other's (both name the files).
    """
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.significance import compare

    bs = [b] if isinstance(b, str) else list(b)
    names = [*a, *bs]
    if not a or not bs or any(n not in errors for n in names):
        return None
    for n in names:
        problem = rmse_mismatch(*errors[n][:2], res[n]["test"]["best"]) if n in res else None
        if problem:
            raise InputError(errors[n][2], f"{problem} ({n}.json); rescore, or remove the file")
    import jax

    try:
        return compare(
            [errors[n][0] for n in a],
            [errors[n][0] for n in bs],
            jax.random.key(BOOTSTRAP["seed"]),
            sample_hz=errors[bs[0]][1],
            num_resamples=BOOTSTRAP["num_resamples"],
            level=BOOTSTRAP["level"],
        )
    except InputError as e:
        files = ", ".join(str(errors[n][2]) for n in names)
        raise InputError(None, f"{files}: {e.message}") from e


def fmt_gain(h: dict | None) -> str:
    """``+24.3 % [+14.8, +33.3]`` from one horizon of :func:`bootstrap_gain`."""
    if h is None or h["gain"] is None or h["gain_ci"] is None:
        return "–"
    lo, hi = h["gain_ci"]
    return f"{100 * h['gain']:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def rmse(rec: dict, which: str = "best") -> np.ndarray:
    r = rec["test"][which]["rmse_m"]
    return np.array([np.nan if r[h] is None else r[h] for h in HORIZONS])


def cells(v) -> str:
    return " | ".join("–" if np.isnan(x) else f"{x:.2f}" for x in v)


def cells_pm(mean, std) -> str:
    """Table cells ``mean ± std`` per horizon (``–`` where there is no value)."""
    return " | ".join(
        "–" if np.isnan(a) else f"{a:.2f} ± {b:.2f}" for a, b in zip(mean, std, strict=True)
    )


def seed_stats(res: dict, prefix: str, key) -> tuple[np.ndarray, np.ndarray, list]:
    recs = [r for n, r in res.items() if n.startswith(prefix) and n[len(prefix) :].isdigit()]
    vals = np.array([key(r) for r in recs])
    return vals.mean(0), vals.std(0), sorted(r["config"]["train"]["seed"] for r in recs)


def ablation_rows(
    res: dict, errors: dict, ab: list[str]
) -> tuple[list[tuple[str, ...]], dict[tuple[str, ...], dict | None]]:
    """The ablation table's rows, each a tuple of runs (one ablation's seeds, or the full
    model's at a set of seeds the ablations were run at), and each ablation row's paired
    bootstrap: the full model at the same seeds against it (``None``: no interval)."""
    letters = sorted({n[0] for n in ab})
    groups = [
        tuple(sorted((n for n in ab if n[0] == m), key=lambda n: int(n[3:]))) for m in letters
    ]
    full_sets, paired = [], {}
    for g in groups:
        full = tuple(f"F-s{n[3:]}" for n in g)
        have = all(f in res for f in full)
        if have and full not in full_sets:
            full_sets.append(full)
        paired[g] = bootstrap_gain(res, errors, list(full), list(g)) if have else None
    if not full_sets and "F-s0" in res:
        full_sets = [("F-s0",)]
    full_sets.sort(key=len)
    return groups + full_sets, paired


def ablation_row(res: dict, names: tuple[str, ...], boot: dict | None, with_ci: bool) -> str:
    """One row of the ablation table: the runs' mean (± std over several seeds)."""
    mc = res[names[0]]["config"]["model"]
    marks = " | ".join("✓" if mc[k] else "–" for _, k in COMPONENTS)
    vals = np.array([rmse(res[n]) for n in names])
    nlls = np.array([res[n]["test"]["best"]["nll"] for n in names])
    train_s = np.mean([res[n]["train_s"] for n in names])
    if len(names) > 1:
        cols = cells_pm(vals.mean(0), vals.std(0))
        nll = f"{nlls.mean():.2f} ± {nlls.std():.2f}"
    else:
        cols, nll = cells(vals[0]), f"{nlls[0]:.2f}"
    row = f"| {names[0][0]} ({', '.join(names)}) | {marks} | {cols} | {nll} | {train_s:.0f} |"
    if with_ci:
        row += "".join(
            f" {fmt_gain(boot['horizons'][h]) if boot else '–'} |" for h in PAIRED_HORIZONS
        )
    return row


PER_RUN_KEYS = frozenset({"name", "train.seed", "train.init_from"})
"""Config keys each run sets for itself (its seed, the checkpoint it starts from), never drift."""
PRETRAIN_KEYS = frozenset({"train.mse_epochs", "train.nll_epochs", "train.early_stopping_patience"})
"""What :func:`pretrain_config` sets from the command line: part of the pre-training's recipe."""
MISSING = "<missing>"
"""A :func:`config_drift` value: the record has no such key (it predates it)."""


def dotted_get(d: dict, key: str) -> tuple[bool, object]:
    """``(present, value)`` of ``"section.leaf"`` in a nested config dict (``None`` if absent)."""
    for k in key.split("."):
        if not isinstance(d, dict) or k not in d:
            return False, None
        d = d[k]
    return True, d


def config_drift(name: str, res: dict) -> tuple[dict[str, dict[str, list[str]]], list[str]]:
    """Where the runs' recorded configs differ from what today's config file would give them.

    Each run's expected config is rebuilt from the data set's config file as it is now, with the
    run's own overrides (ablation letter, ``train.*``; for ``sumo-pretrain`` its epochs and no
    early stopping), so the result is what to ``--set`` to retrain the runs as they were: e.g.
    a block rendered after the config file moved on. Records whose config lacks a whole section
    (written by hand or by tests) are skipped.

    Args:
        name: the data set (:data:`DATASETS`).
        res: the records (:func:`load_results`).

    Returns:
        ``({"dotted.key": {recorded value as JSON: [run, ...]}}, [every run compared])``; the
        value is :data:`MISSING` for a record without the key (it predates it).
    """
    from cdstraj_jax.config import config_diff, load_config, to_dict

    base = load_config(str(REPO / DATASETS[name][0]))
    sections = set(to_dict(base))
    drift: dict[str, dict[str, list[str]]] = {}
    compared = []
    for run, rec in sorted(res.items()):
        got = rec.get("config")
        if not isinstance(got, dict) or not sections <= set(got):
            continue
        compared.append(run)
        if run == "sumo-pretrain":
            want, skip = base, PER_RUN_KEYS | PRETRAIN_KEYS
        else:
            want, skip = run_config(base, rec.get("overrides", {})), PER_RUN_KEYS
        for key, (was, _now) in config_diff(got, to_dict(want)).items():
            if key in skip:
                continue
            value = json.dumps(was) if dotted_get(got, key)[0] else MISSING
            drift.setdefault(key, {}).setdefault(value, []).append(run)
    return drift, compared


def fmt_drift(name: str, drift: dict[str, dict[str, list[str]]], compared: list[str]) -> str:
    """One sentence on :func:`config_drift`: what the runs were trained with, against today."""
    from cdstraj_jax.config import load_config, to_dict

    cfg_path = DATASETS[name][0]
    if not drift:
        return (
            f"Every run here has today's `{cfg_path}` config, apart from its own seed, ablation, "
            "pre-training and refit (train + val)."
        )
    now = to_dict(load_config(str(REPO / cfg_path)))
    parts = []
    for key, by_value in sorted(drift.items()):
        cur = dotted_get(now, key)[1]
        was = []
        for value, runs in sorted(by_value.items()):
            text = f"no `{key}` (older record)" if value == MISSING else f"`{key}={value}`"
            if len(runs) < len(compared):
                text += f" ({', '.join(runs)})"
            was.append(text)
        parts.append(f"{' or '.join(was)}, now {json.dumps(cur)}")
    return (
        f"Against today's `{cfg_path}` these runs were trained with "
        + "; ".join(parts)
        + ". `--set` those values (and a fresh `--out`) to retrain them as they were."
    )


def gain_sentence(what: str, boot: dict) -> str:
    """``what`` (an open parenthesis naming the predictors), the bootstrap's level and
    clusters, and its gain with interval at every horizon (:func:`bootstrap_gain`)."""
    pct = int(round(100 * boot["level"]))
    at5 = boot["horizons"]["5s"]
    return (
        f"{what}, {pct} % interval from {boot['resamples']} resamples of the "
        f"{boot['clusters']} test vehicles, {at5['clusters'] if at5 else 0} of them with a "
        "true position at 5 s): "
        + ", ".join(f"{h[:-1]} s {fmt_gain(boot['horizons'][h])}" for h in HORIZONS)
        + "."
    )


def plain_gain_sentence(what: str, m: np.ndarray, cv: dict) -> str:
    """``what`` and the gain of RMSEs ``m`` ``[horizon]`` (metres) over CV's, without
    intervals (no per-window errors)."""
    gain = 100 * (1 - m / rmse(cv))
    return (
        f"{what}: "
        + ", ".join(
            f"{h[:-1]} s {'–' if np.isnan(g) else f'{g:+.1f} %'}"
            for h, g in zip(HORIZONS, gain, strict=True)
        )
        + "."
    )


def ensemble_rows(
    res: dict, errors: dict, prefix: str, label: str, cv: dict | None
) -> tuple[list[str], list[str]]:
    """The table row of a seed group's ensemble (``--studies ensemble``) and its sentences:
    its gain over CV and over its members' mean, with intervals where the per-window errors
    exist. Nothing when the group has no ensemble record."""
    name = ENSEMBLE_GROUPS.get(prefix)
    ens = res.get(name)
    if ens is None:
        return [], []
    members = ens["members"]
    stale = [
        m
        for m in members
        if m not in res or record_fingerprint(res[m]) != ens["member_records"].get(m)
    ]
    seeds = ", ".join(m[len(prefix) :] for m in members)
    row_label = f"{label}, ensemble of the seeds (the mean of their points)"
    if stale:
        row_label += f" (stale: {', '.join(stale)} changed since it was scored; rerun)"
    nll, ens_m = ens["test"]["best"]["nll"], rmse(ens)
    rows = [
        f"| {row_label} | {cells(ens_m)} | {nll:.2f} | "
        f"{len(members)} (seeds {seeds}) as one predictor |"
    ]
    sentences = []
    what = f"{label}, ensemble of seeds {seeds}"
    boot_cv = bootstrap_gain(res, errors, [name], "cv") if cv else None
    if boot_cv is not None:
        sentences.append(gain_sentence(f"Gain over constant velocity ({what}", boot_cv))
    elif cv:
        sentences.append(plain_gain_sentence(f"Gain over constant velocity ({what})", ens_m, cv))
    boot_members = bootstrap_gain(res, errors, [name], members) if not stale else None
    if boot_members is not None:
        sentences.append(
            gain_sentence(f"Gain of the ensemble over its members' mean ({what}", boot_members)
        )
    return rows, sentences


def render_dataset(name: str, res: dict, level: int = 3, errors: dict | None = None) -> list[str]:
    """The Markdown of one data set's tables; its heading at ``level`` (``###``).

    Args:
        errors: ``{run name: (PointErrors, sample_hz, path)}`` (:func:`load_all_errors`); the gains
            over CV and the ablations' comparison get bootstrap intervals where they exist.
    """
    errors = errors or {}
    hashes = "#" * level
    if not res:
        return [f"{hashes} {name}: not run yet", ""]
    cv = res.get("cv")
    lines = []
    sizes = cv["test"]["best"] if cv else None
    title = {"us101": "NGSIM US-101", "urban": "Urban NGSIM (Lankershim + Peachtree)"}[name]
    lines += [f"{hashes} {title}", ""]
    if sizes:
        counts = " / ".join(str(sizes["valid_points_by_horizon"][h]) for h in HORIZONS)
        lines += [
            f"Test split: {sizes['samples']} windows; {counts} have a true position at "
            "1 / 2 / 3 / 4 / 5 s. RMSE in metres, CS-LSTM protocol (the mean of the most "
            "probable maneuver's mode), best checkpoint on validation"
            + (
                " (the train + val rows: the last checkpoint, trained on the training and "
                "validation scenes with the recipe chosen on validation)"
                if any(n.startswith("sumo-refit-") for n in res)
                else ""
            )
            + ".",
            "",
        ]
    runs = {
        n: tuple(f"--set {a}" for a in r.get("sets") or ())
        + tuple(f"--finetune-set {a}" for a in r.get("finetune_sets") or ())
        for n, r in sorted(res.items())
        if n not in ("cv", "ca") and "members" not in r  # an ensemble trains nothing
    }
    distinct = set(runs.values())
    if len(distinct) == 1 and distinct != {()}:
        lines += [
            "Every run here was trained by an invocation with "
            + ", ".join(f"`{a}`" for a in distinct.pop())
            + ".",
            "",
        ]
    elif len(distinct) > 1:  # runs made by invocations with different --set share this --out
        per_run = "; ".join(
            f"{n}: " + (", ".join(f"`{a}`" for a in sets) if sets else "none")
            for n, sets in runs.items()
        )
        lines += [f"The invocations' overrides by run: {per_run}.", ""]
    drift, compared = config_drift(name, res)
    if compared:
        lines += [fmt_drift(name, drift, compared), ""]
    pre = res.get("sumo-pretrain")
    if pre and pre.get("data", "bundled SUMO") != "bundled SUMO":
        lines += [
            f"SUMO pre-training data: `{pre['data']}`, windows with a `t0` every "
            f"{pre['data_t0_stride']} frames, {pre['data_train_windows']} training windows.",
            "",
        ]
    lines += [
        "| model | 1 s | 2 s | 3 s | 4 s | 5 s | NLL (nats) | runs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b, label in (("cv", "constant velocity"), ("ca", "constant acceleration")):
        if b in res:
            lines.append(f"| {label} | {cells(rmse(res[b]))} | – | – |")
    for label, v in REPORTED.items():
        lines.append(f"| *{label}* | {cells(np.array(v))} | – | – |")
    gains = []
    for prefix, label in GROUPS:
        if HEADLINE.get(name) == prefix:
            label = f"**{label}**"
        names = [n for n in res if n.startswith(prefix) and n[len(prefix) :].isdigit()]
        group = [res[n] for n in names]
        if not group:
            continue
        points = [("best", label, "")]
        if all("best_mean" in r["test"] for r in group):
            points.append(
                ("best_mean", f"{label.strip('*')}, mixture-mean point", ", mixture mean")
            )
        for which, row_label, tag in points:
            m, s, seeds = seed_stats(res, prefix, lambda r, w=which: rmse(r, w))
            nll_m, nll_s, _ = seed_stats(res, prefix, lambda r: r["test"]["best"]["nll"])
            if len(seeds) > 1:
                row = cells_pm(m, s)
                nll = f"{nll_m:.2f} ± {nll_s:.2f}"
            else:
                row, nll = cells(m), f"{nll_m:.2f}"
            lines.append(
                f"| {row_label} | {row} | {nll} | "
                f"{len(seeds)} (seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}) |"
            )
            if not cv:
                continue
            boot = bootstrap_gain(res, errors, names, "cv") if which == "best" else None
            if boot is not None:
                what = f"Gain over constant velocity ({label.strip('*')}, mean over seeds"
                gains.append(gain_sentence(what, boot))
                continue
            what = f"Gain over constant velocity ({label.strip('*')}, mean over seeds{tag})"
            gains.append(plain_gain_sentence(what, m, cv))
        ens_lines, ens_gains = ensemble_rows(res, errors, prefix, label.strip("*"), cv)
        lines += ens_lines
        gains += ens_gains
    for g in gains:
        lines += ["", g]
    lines.append("")
    ab = [
        n for n in sorted(res) if n[:1] in ABLATION_LETTERS and n[1:3] == "-s" and n[3:].isdigit()
    ]
    if ab or any(n.startswith("F-s") for n in res):
        lines += [
            "Ablations (the paper's Table; one seed each unless stated; ✓ = component present):",
            "",
            "| model | "
            + " | ".join(c for c, _ in COMPONENTS)
            + " | 1 s | 2 s | 3 s | 4 s | 5 s | NLL | train (s) |",
            "|---|" + "---|" * (len(COMPONENTS) + 7),
        ]
        rows, paired = ablation_rows(res, errors, ab)
        with_ci = any(v is not None for v in paired.values())
        if with_ci:
            lines[-2] += "".join(f" full model's gain at {h[:-1]} s |" for h in PAIRED_HORIZONS)
            lines[-1] += "---|" * len(PAIRED_HORIZONS)
        for names in rows:
            lines.append(ablation_row(res, names, paired.get(names) if with_ci else None, with_ci))
        multi = any(len(names) > 1 for names in rows)
        if with_ci:
            lines += [
                "",
                "The last columns are the full model's gain over the ablation at "
                + " and ".join(h[:-1] for h in PAIRED_HORIZONS)
                + " s, paired on the same "
                "test vehicles and seeds (the full model at seed k against the ablation at "
                "seed k), "
                f"{int(round(100 * BOOTSTRAP['level']))} % interval from "
                f"{BOOTSTRAP['num_resamples']} resamples of vehicles (positive: the full model "
                "is better). "
                + (
                    "A row of several seeds shows their mean ± std, and its gain pairs the "
                    "mean of the full model's runs at those seeds with the mean of the "
                    "ablation's, in every resample; a one-seed row's interval does not hold "
                    "the seeds' spread."
                    if multi
                    else "One seed each, so the seeds' spread is not in it."
                ),
            ]
        lines.append("")
    extra = [n for n in ("nomirror-s0", "sumo-pretrain", "sumo-s0") if n in res]
    if extra or any(n.startswith("F-s") for n in res):
        lines += [
            "Training recipe (seed 0; the full model's last checkpoint shows what early "
            "stopping / best-checkpoint selection on validation buys):",
            "",
            "| variant | 1 s | 2 s | 3 s | 4 s | 5 s | NLL | train (s) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        labels = {
            "F-s0": "full recipe (mirroring, best checkpoint)",
            "nomirror-s0": "without mirroring",
            "sumo-pretrain": "SUMO pre-training only (never sees this data)",
            "sumo-s0": "SUMO pre-training, then fine-tuning",
        }
        for n in ["F-s0", *extra]:
            if n not in res:
                continue
            r = res[n]
            nll = r["test"]["best"]["nll"]
            lines.append(f"| {labels[n]} | {cells(rmse(r))} | {nll:.2f} | {r['train_s']:.0f} |")
            if n == "F-s0":
                r_last = r["test"]["last"]
                lines.append(
                    f"| full recipe, last checkpoint (step {r_last['checkpoint']['step']}) | "
                    f"{cells(rmse(r, 'last'))} | {r_last['nll']:.2f} | – |"
                )
        lines.append("")
    runs = [r for n, r in res.items() if "train_s" in r]
    scored = [r for r in res.values() if "members" in r]  # ensembles: evaluation only
    if runs:
        total = sum(r["train_s"] + r.get("eval_s", 0) for r in runs)
        total += sum(r.get("eval_s", 0) for r in scored)
        commits = sorted({r["commit"] for r in runs + scored})
        machines = sorted({r["machine"] for r in runs + scored})
        also = f" and {len(scored)} ensemble{'s' * (len(scored) > 1)} scored" if scored else ""
        lines += [
            f"{len(runs)} trainings{also}, {total / 60:.0f} min of training + evaluation in all; "
            f"commit(s) {', '.join(f'`{c}`' for c in commits)}; "
            f"{'; '.join(machines)}.",
            "",
        ]
        copied = {}
        for n, r in sorted(res.items()):
            if r.get("copied_from"):
                copied.setdefault(r["copied_from"], []).append(n)
        for src, names in copied.items():
            lines += [
                f"{', '.join(names)}: trained under `{src}` by an invocation with the same "
                "config, and copied here (with the path of the checkpoint they start from).",
                "",
            ]
    return lines


def markers(block: str | None) -> tuple[str, str]:
    """The begin/end markers of the generated block (``--block NAME`` gets its own)."""
    if not block:
        return BEGIN, END
    if not block.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"--block {block}: letters, digits, '-' and '_' only")
    return f"<!-- reproduce_ngsim_{block}:begin -->", f"<!-- reproduce_ngsim_{block}:end -->"


def render(out: Path, argv: list[str], block: str | None = None) -> str:
    begin, end = markers(block)
    lines = [
        begin,
        "",
        "Generated by `python benchmarks/reproduce_ngsim.py` from the cached runs under "
        f"`{out}` (last invocation: `{' '.join(argv) or '(defaults)'}`); edit the script, not "
        "these tables.",
        "",
    ]
    for name in DATASETS:
        res = load_results(out / name)
        if res or not block:
            # a named block sits under its own section heading in the document
            lines += render_dataset(
                name, res, level=4 if block else 3, errors=load_all_errors(out / name)
            )
    lines.append(end)
    return "\n".join(lines)


def write_doc(path: Path, text: str) -> None:
    """Replaces the generated block of ``path`` whose markers ``text`` starts and ends with.

    ``text`` is ``<!-- NAME:begin -->`` … ``<!-- NAME:end -->``; each script owns one NAME,
    so the reproduce tables and the schedule study never overwrite each other. Without that
    block in ``path``, ``text`` is appended.
    """
    from cdstraj_jax.io import atomic_path

    lines = text.strip().splitlines()
    begin, end = lines[0], lines[-1]
    if not (begin.endswith(":begin -->") and end.endswith(":end -->")):
        raise ValueError("generated text must start and end with its begin/end markers")
    doc = path.read_text() if path.exists() else "# Results\n\n"
    if begin in doc and end in doc:
        head, rest = doc.split(begin, 1)
        doc = head + text + rest.split(end, 1)[1]
    else:
        doc = doc.rstrip() + "\n\n" + text + "\n"
    with atomic_path(path) as tmp:
        Path(tmp).write_text(doc)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/reproduce")
    p.add_argument("--dataset", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument(
        "--ablations", nargs="*", default=list(ABLATION_LETTERS), choices=list(ABLATION_LETTERS)
    )
    p.add_argument("--ablation-seeds", nargs="+", type=int, default=[0])
    p.add_argument(
        "--studies",
        nargs="*",
        default=list(STUDIES),
        choices=list(STUDIES),
        help="the studies beside the full model and its ablations (none: the bare flag)",
    )
    p.add_argument(
        "--pretrain-epochs",
        nargs=2,
        type=int,
        default=[1, 1],
        metavar=("MSE", "NLL"),
        help="epochs of the SUMO pre-training stages (the fine-tuning runs the config's)",
    )
    p.add_argument(
        "--pretrain-data",
        help="SUMO track table to pre-train on (cdstraj simulate; default: the bundled one)",
    )
    p.add_argument(
        "--pretrain-t0-stride",
        type=int,
        help="t0 stride of the pre-training windows (default: the config's data.t0_stride)",
    )
    p.add_argument(
        "--sumo-seeds",
        nargs="+",
        type=int,
        default=[0, 1, 2],
        help="fine-tuning seeds after the (shared) SUMO pre-training",
    )
    p.add_argument(
        "--pretrain-seed",
        type=int,
        default=1,
        help="seed of the SUMO pre-training (default 1: every pre-training in the current tables)",
    )
    p.add_argument("--only", nargs="*", help="run only these names (e.g. F-s0 A-s0)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config override for every run (the SUMO pre-training too)",
    )
    p.add_argument(
        "--finetune-set",
        action="append",
        default=[],
        metavar="train.KEY=VALUE",
        help="a training override for the SUMO fine-tunings only, so they share the cached "
        "pre-training (e.g. train.learning_rate=3e-4)",
    )
    p.add_argument("--write", default=str(REPO / "docs" / "results.md"))
    p.add_argument("--render-only", action="store_true")
    p.add_argument(
        "--block",
        help="write the tables to their own generated block of --write (e.g. a recipe study "
        "with --set overrides in its own --out), leaving the main tables alone",
    )
    return p


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = build_parser()
    args = p.parse_args(argv)
    try:
        markers(args.block)  # a bad name fails (exit status 2) before any training
        experiments(args)  # so does an --only name that selects nothing
        finetune_sets(args)  # and a --finetune-set that is not a training key
    except ValueError as e:
        p.error(str(e))
    from cdstraj_jax.errors import InputError

    try:
        if not args.render_only:
            check_plan(args)
        run(args, argv)
    except InputError as e:  # e.g. a broken per-window error file: one line, status 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def check_plan(args) -> None:
    """Builds every planned run's config before any work, so a run that cannot be trained (a
    refit of a hashed split, a ``--finetune-set`` that gives a refit early stopping) fails in
    one line at the start, not after hours of the runs planned before it.

    Raises:
        InputError: the first run whose config is refused.
    """
    from cdstraj_jax.errors import InputError

    for name in args.dataset:
        for run_name, _, cfg in plan(name, args)[1]:
            if cfg.train.checkpoint_selection == "last" and (
                cfg.train.early_stopping_patience is not None
            ):
                raise InputError(
                    None,
                    f"{run_name} ({name}): train.early_stopping_patience "
                    f"{cfg.train.early_stopping_patience} from --finetune-set: a refit keeps "
                    "its last checkpoint and has no validation split to stop on",
                )


def invocation_meta(args) -> dict:
    """What every record of one invocation carries: where, when and with which ``--set``."""
    return {
        "commit": commit(),
        "machine": provenance.machine(),
        "software": provenance.software(),
        "date": time.strftime("%Y-%m-%d"),
        "sets": args.set,
    }


def run(args, argv: list[str]) -> None:
    out = Path(args.out)
    if not args.render_only:
        meta = invocation_meta(args)
        for name in args.dataset:
            run_dataset(name, args, meta)
    write_doc(Path(args.write), render(out, argv, args.block))
    print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
