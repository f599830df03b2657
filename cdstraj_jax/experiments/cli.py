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
import sys
from pathlib import Path

from cdstraj_jax.experiments.folds import run_folds
from cdstraj_jax.experiments.plan import (
    ABLATION_LETTERS,
    DATASETS,
    REPO,
    STUDIES,
    check_plan,
    experiments,
    finetune_sets,
    invocation_meta,
)
from cdstraj_jax.experiments.pooled import render_folds
from cdstraj_jax.experiments.render import markers, render, write_doc
from cdstraj_jax.experiments.runs import run_dataset


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``benchmarks/reproduce_ngsim.py`` (this module's docstring)."""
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
    p.add_argument(
        "--folds",
        type=int,
        metavar="K",
        help="cross-validate by scene instead: the data set's scenes in K folds, each run "
        "trained once per fold on the others (less an inner validation) and scored on it, "
        "the folds pooled (their own block of --write, reproduce_ngsim_folds)",
    )
    p.add_argument(
        "--fold-seed", type=int, default=0, help="seed of the scenes' deal into --folds folds"
    )
    p.add_argument(
        "--fold-subset",
        nargs="+",
        type=int,
        metavar="k",
        help="train and score only these folds (e.g. to screen a variant, or to split the "
        "folds over processes); the pooled tables are written once every fold is scored",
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
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); a bad flag or plan exits
    with status 2 before any work."""
    argv = sys.argv[1:] if argv is None else argv
    p = build_parser()
    args = p.parse_args(argv)
    if args.folds is not None and args.folds < 2:
        p.error(f"--folds {args.folds}: cross-validation needs two folds or more")
    if args.fold_subset is not None:
        if args.folds is None:
            p.error("--fold-subset needs --folds")
        bad = [k for k in args.fold_subset if not 0 <= k < args.folds]
        if bad:
            p.error(f"--fold-subset {bad}: folds are 0 to {args.folds - 1}")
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


def run(args, argv: list[str]) -> None:
    """Trains and scores what ``args`` plans (unless ``--render-only``), then writes the
    tables."""
    out = Path(args.out)
    if args.folds:
        if not args.render_only:
            meta = invocation_meta(args)
            pooled = [run_folds(name, args, meta) for name in args.dataset]
            if not all(pooled):
                print("not every fold is scored yet: the pooled tables are not written")
                return
        text = render_folds(out, argv, args.folds, args.fold_seed, args.block)
    else:
        if not args.render_only:
            meta = invocation_meta(args)
            for name in args.dataset:
                run_dataset(name, args, meta)
        text = render(out, argv, args.block)
    write_doc(Path(args.write), text)
    print(f"wrote {args.write}")
