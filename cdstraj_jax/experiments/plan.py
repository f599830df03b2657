"""What an invocation runs: the data sets, the named runs and their configs.

A run is a name (``F-s0``, ``A-s0``, ``sumo-s1``, ``sumo-refit-s2``, ...) and its overrides of
the data set's config file; :func:`experiments` lists them in the order they run,
:func:`ensembles` the seed groups scored as one predictor, and :func:`plan` builds each run's
config, so that :func:`check_plan` can refuse a run that cannot train before any work.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import time
from pathlib import Path

from cdstraj_jax import provenance
from cdstraj_jax.config import ABLATIONS

REPO = Path(__file__).resolve().parents[2]
"""The source checkout this package sits in: the experiments read its ``configs/`` and
write its ``docs/``, so they run from a checkout, not from an installed wheel."""

DATASETS = {
    "us101": ("configs/ngsim.py", ("us101",)),
    "urban": ("configs/mocad.py", ("lankershim", "peachtree")),
}
"""``--dataset``: its config file (under :data:`REPO`) and its folders of
:func:`shared_data`."""

HORIZONS = ("1s", "2s", "3s", "4s", "5s")
"""The reported horizons, as the keys of a result's ``rmse_m``."""

ABLATION_LETTERS = "".join(k for k in ABLATIONS if k != "F")
"""The ablations run by default and reported in the ablation table (A–E, and G)."""

STUDIES = ("mirror", "sumo", "refit", "ensemble")
"""``--studies``, all run by default: no mirroring, the SUMO recipe, the SUMO recipe refit on
train + val, the seed ensembles."""

ENSEMBLE_GROUPS = {"F-s": "F-ens", "sumo-s": "sumo-ens", "sumo-refit-s": "sumo-refit-ens"}
"""The ``ensemble`` study's predictors: a seed group's name prefix → its ensemble's name."""

FINETUNE_OWN_KEYS = ("train.seed", "train.init_from")
"""What a fine-tuning takes from its name and its pre-training, not from ``--finetune-set``."""


def shared_data() -> Path:
    """The CommonRoad NGSIM scenes: ``$CDSTRAJ_SHARED_DATA/commonroad-ngsim``, by default
    ``../shared/data/commonroad-ngsim`` beside the checkout."""
    env = os.environ.get("CDSTRAJ_SHARED_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root / "commonroad-ngsim"


def commit() -> str:
    """The checkout's short commit, ``+dirty`` with uncommitted changes outside ``docs/``;
    ``unknown`` without git."""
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

    With ``--folds`` the refit runs are not among them: a fold's runs are chosen on its inner
    validation and scored on its held-out scenes, which a refit would train on.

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
    folds = getattr(args, "folds", None)
    if "refit" in args.studies and not folds:  # the same fine-tunings on train + val (refit)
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
                "--studies" + ("; --folds runs no refit and no ensemble" if folds else "")
            )
        out = [e for e in out if e[0] in args.only]
    return out


def ensembles(args, only: bool = True) -> list[tuple[str, list[str]]]:
    """``(name, member runs)`` of the ``ensemble`` study: each group of two or more seeds in
    this invocation (``--seeds``; ``--sumo-seeds`` with the ``sumo`` and ``refit`` studies), as
    one predictor.

    Args:
        only: keep only the ``--only`` names (when given).

    With ``--folds`` there are none: the folds pool single runs.
    """
    if "ensemble" not in args.studies or getattr(args, "folds", None):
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
    a ``--set`` for them) is reset to its default: it must not make the cached pre-training
    another config.

    It must not depend on which fine-tuning asks for it: derived from each fine-tuning's own
    config (as before), it took that run's seed, so the second seed found the first one's
    cached pre-training "of another config" and stopped. Until ``--pretrain-seed`` it took the
    first ``--sumo-seeds`` value, so the order of the seeds on the command line changed it.
    """
    from cdstraj_jax.config import TrainConfig, override

    mse_e, nll_e = args.pretrain_epochs
    cfg = override(
        base,
        [
            f"train.seed={args.pretrain_seed}",
            "train.early_stopping_patience=null",
            f"train.mse_epochs={mse_e}",
            f"train.nll_epochs={nll_e}",
            f"train.init_from_checkpoint={TrainConfig().init_from_checkpoint}",
        ],
    )
    return dataclasses.replace(cfg, name=f"{base.name}-sumo-pretrain")


def plan(name: str, args) -> tuple:
    """``(base config, [(run name, overrides, the config it trains), ...])`` of data set
    ``name``, in the order :func:`experiments` runs them: a fine-tuning starts from the
    pre-training's best checkpoint, with the ``--finetune-set`` keys, which the pre-training
    does not see.

    Raises:
        InputError: a run whose config is refused (named), or an unknown ``--finetune-set`` key.
    """
    from cdstraj_jax.config import load_config, override

    base = load_config(str(REPO / DATASETS[name][0]), args.set)
    override(base, finetune_sets(args))  # an unknown key or bad value fails before any work
    return base, run_configs(base, args, Path(args.out) / name, name)


def run_configs(base, args, out: Path, name: str) -> list[tuple]:
    """``[(run name, overrides, config), ...]``: each run of :func:`experiments` on ``base``.

    Args:
        base: the config the runs override (the data set's; a fold's, with its scene split).
        args: the invocation.
        out: the data set's folder, where a fine-tuning's pre-training is
            (``<out>/runs/<pretrain>``).
        name: the data set, named in an error.

    Raises:
        InputError: a run whose config is refused (named).
    """
    from cdstraj_jax.config import override
    from cdstraj_jax.errors import InputError

    fine = finetune_sets(args)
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
    return runs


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
