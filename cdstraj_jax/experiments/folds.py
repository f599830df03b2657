"""K-fold cross-validation by scene: every window scored once, by models that never saw its scene.

The scenes of a sample directory (its splits' scenes and those that gave no window) are dealt
into K folds (:func:`deal_folds`). Fold ``k``'s data is the track table windowed again with
``data.split_scenes`` set to (:func:`fold_split`):

- ``test``: the fold's scenes, so the held-out windows are what a test split holds (a ``t0``
  every ``eval_t0_stride`` frames);
- ``val``: a few of the other folds' scenes, the inner validation that chooses the checkpoint
  and stops early (as many as the config's share of validation among its training and
  validation scenes: 3 of 17 in ``configs/ngsim.py``), never a scene of the held-out fold;
- ``train``: the rest.

Each run trains once per fold and is scored on its fold's test split, beside the CV baseline
on the same windows; :mod:`cdstraj_jax.experiments.pooled` pools the folds' per-window errors.
Everything is cached under the fold folder (:func:`fold_root`) of a data set's output::

    folds<K>[-seed<S>]/folds.json             the scenes, folds and each fold's split
    folds<K>[-seed<S>]/fold<k>/samples/       fold k's windows
    folds<K>[-seed<S>]/fold<k>/cv.json        the CV baseline on fold k (+ .errors.npz)
    folds<K>[-seed<S>]/fold<k>/<run>.json     a run trained and scored on fold k (+ .errors.npz)
    folds<K>[-seed<S>]/fold<k>/runs/<run>/    its training workdir
    folds<K>[-seed<S>]/<run>.pooled.json      the pooled scores
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from cdstraj_jax.experiments.data import locked


def fold_root(out: Path, folds: int, seed: int = 0) -> Path:
    """The fold folder of a data set's output ``out``: ``folds<K>``, ``-seed<S>`` unless 0."""
    return out / (f"folds{folds}" if seed == 0 else f"folds{folds}-seed{seed}")


def sample_scenes(samples: Path) -> list[str]:
    """Every scene of a sample directory, sorted: its splits' and those without a window."""
    from cdstraj_jax.data.dataset import SampleDataset

    manifest = SampleDataset(samples).manifest
    scenes = set(manifest.get("scenes_without_samples", []))
    for split in manifest["splits"].values():
        scenes.update(split["scenes"])
    return sorted(scenes)


def _hashed(names, salt: str) -> list[str]:
    return sorted(names, key=lambda s: hashlib.sha256(f"{salt}:{s}".encode()).digest())


def deal_folds(scenes, folds: int, seed: int = 0) -> list[tuple[str, ...]]:
    """The scenes dealt into ``folds`` folds, in the order of ``sha256(f"{seed}:{scene}")``,
    one at a time (fold sizes differ by one scene at most); each fold's scenes sorted.

    Raises:
        InputError: fewer than two folds, or fewer scenes than folds.
    """
    from cdstraj_jax.errors import InputError

    scenes = sorted(set(scenes))
    if folds < 2:
        raise InputError(None, f"--folds {folds}: cross-validation needs two folds or more")
    if len(scenes) < folds:
        raise InputError(None, f"--folds {folds}: only {len(scenes)} scenes to deal")
    order = _hashed(scenes, str(seed))
    return [tuple(sorted(order[i::folds])) for i in range(folds)]


def inner_val_count(data_cfg, pool: int) -> int:
    """How many of a fold's ``pool`` training scenes hold its inner validation.

    The config's share of validation among its training and validation scenes (its
    ``data.split_scenes`` lists, else its ``split_fractions``), rounded, at least one, and
    leaving at least one scene to train on.
    """
    if data_cfg.split_scenes is not None:
        sizes = {split: len(names) for split, names in data_cfg.split_scenes}
        train, val = sizes.get("train", 0), sizes.get("val", 0)
    else:
        train, val = data_cfg.split_fractions[:2]
    share = val / (train + val) if train + val > 0 else 0.0
    return min(max(1, round(share * pool)), pool - 1)


def fold_split(folds: list[tuple[str, ...]], k: int, data_cfg, seed: int = 0) -> tuple:
    """``data.split_scenes`` of fold ``k``: ``test`` its scenes, ``val`` :func:`inner_val_count`
    of the other folds' scenes (chosen by a hash of the seed, the fold and the scene), ``train``
    the rest.

    Raises:
        InputError: the other folds hold fewer than two scenes (one to train, one to validate).
    """
    from cdstraj_jax.errors import InputError

    pool = sorted(s for j, fold in enumerate(folds) if j != k for s in fold)
    if len(pool) < 2:
        raise InputError(
            None, f"fold {k}: {len(pool)} scene(s) outside it, too few to train and validate"
        )
    order = _hashed(pool, f"{seed}:val:{k}")
    n_val = inner_val_count(data_cfg, len(pool))
    return (
        ("train", tuple(sorted(order[n_val:]))),
        ("val", tuple(sorted(order[:n_val]))),
        ("test", tuple(folds[k])),
    )


def with_split(cfg, split: tuple):
    """``cfg`` with ``data.split_scenes`` set to ``split``."""
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, split_scenes=split))


def prepare_folds(
    root: Path, tracks: Path, samples: Path, data_cfg, folds: int, seed: int = 0
) -> list[tuple[Path, tuple]]:
    """Deals the scenes of ``samples`` into folds and windows ``tracks`` once per fold (cached;
    locked like the data set's own windows).

    Args:
        root: the fold folder (:func:`fold_root`).
        tracks: the track table the samples were windowed from.
        samples: the sample directory whose scenes are dealt.
        data_cfg: the windowing (its scene split is replaced by each fold's).
        folds: K.
        seed: the deal's seed.

    Returns:
        ``[(fold folder, its split_scenes), ...]``, one per fold; the windows are in
        ``<fold folder>/samples``.

    Raises:
        InputError: ``root`` holds folds of other scenes or another windowing.
    """
    from cdstraj_jax.config import to_dict
    from cdstraj_jax.data.pipeline import make_windows
    from cdstraj_jax.errors import InputError

    scenes = sample_scenes(samples)
    dealt = deal_folds(scenes, folds, seed)
    splits = [fold_split(dealt, k, data_cfg, seed) for k in range(folds)]
    plan = {
        "folds": folds,
        "seed": seed,
        "scenes": scenes,
        "splits": [{name: list(names) for name, names in split} for split in splits],
        "data_config": to_dict(dataclasses.replace(data_cfg, split_scenes=None)),
    }
    path = root / "folds.json"
    with locked(root):
        if path.exists():
            if json.loads(path.read_text()) != plan:
                raise InputError(
                    path,
                    "folds of other scenes or another windowing (data set or data.* changed); "
                    "use another --out",
                )
        else:
            path.write_text(json.dumps(plan, indent=1))
        out = []
        for k, split in enumerate(splits):
            fold = root / f"fold{k}"
            if not (fold / "samples").exists():
                fold.mkdir(parents=True, exist_ok=True)
                make_windows(
                    tracks, fold / "samples", dataclasses.replace(data_cfg, split_scenes=split)
                )
            out.append((fold, split))
    return out


def cross_validate(
    root: Path,
    tracks: Path,
    samples: Path,
    base,
    runs: list[tuple],
    meta: dict,
    folds: int,
    seed: int = 0,
    subset=None,
) -> dict[str, dict]:
    """Trains and scores every run on every fold, then pools each run's folds (cached).

    Args:
        root: the fold folder (:func:`fold_root`).
        tracks: the track table of ``samples``.
        samples: the sample directory whose scenes are dealt.
        base: the data set's config (the CV baseline's and the windowing's).
        runs: ``[(run name, overrides, config), ...]``
            (:func:`~cdstraj_jax.experiments.plan.run_configs`); each config's scene split is
            replaced by each fold's.
        meta: what every record carries.
        folds: K.
        seed: the deal's seed.
        subset: train and score only these folds (``None``: all).

    Returns:
        ``{run name: pooled record}`` (:func:`~cdstraj_jax.experiments.pooled.pool_run`), or
        ``{}`` while a fold of a run is not scored (only with ``subset``).
    """
    from cdstraj_jax.config import to_dict, to_record
    from cdstraj_jax.experiments import runs as execute
    from cdstraj_jax.experiments.pooled import pool_run
    from cdstraj_jax.experiments.scores import backfill_errors

    fold_dirs = prepare_folds(root, tracks, samples, base.data, folds, seed)
    # The folds left out must already hold every run (of this config: a stale record exits
    # here, before any training) for the folds to pool.
    others_scored = all(
        (fold / "cv.json").exists()
        and execute.is_cached(fold / f"{name}.json", to_dict(with_split(cfg, split)))
        for k, (fold, split) in enumerate(fold_dirs)
        if subset is not None and k not in subset
        for name, _, cfg in runs
    )
    for k, (fold, split) in enumerate(fold_dirs):
        if subset is not None and k not in subset:
            continue
        fold_samples = fold / "samples"
        execute.score_baseline(
            "cv", fold, fold_samples, with_split(base, split), {**meta, "fold": k}
        )
        for run_name, overrides, cfg in runs:
            cfg = with_split(cfg, split)
            result = fold / f"{run_name}.json"
            workdir = fold / "runs" / run_name
            if execute.is_cached(result, to_dict(cfg)):
                if (workdir / "checkpoints").exists():
                    backfill_errors(workdir, fold_samples, result)
                continue
            rec_meta = {**meta, "fold": k, "overrides": overrides, "config": to_record(cfg)}
            execute.train_and_score(
                f"{run_name}-fold{k}", cfg, workdir, fold_samples, result, rec_meta
            )
    if not others_scored:
        return {}
    return {run_name: pool_run(root, run_name, meta) for run_name, _, _ in runs}


def run_folds(name: str, args, meta: dict) -> dict[str, dict]:
    """``--folds K``: the invocation's runs cross-validated on data set ``name``.

    The data set is converted and windowed as without ``--folds`` (its scenes are the ones
    dealt), and a fine-tuning's SUMO pre-training is the data set's own, shared by every fold
    (it never sees the data set).

    Returns:
        ``{run name: pooled record}``, or ``{}`` while a fold is not scored
        (``--fold-subset``).
    """
    from cdstraj_jax.experiments.data import prepare_data
    from cdstraj_jax.experiments.plan import plan
    from cdstraj_jax.experiments.runs import pretrain

    base, runs = plan(name, args)
    out = Path(args.out) / name
    samples = prepare_data(name, out, base)
    for pre in sorted({o["pretrain"] for _, o, _ in runs if o.get("pretrain")}):
        pretrain(pre, out, base, args, samples, meta)
    root = fold_root(out, args.folds, args.fold_seed)
    return cross_validate(
        root,
        out / "tracks.parquet",
        samples,
        base,
        runs,
        meta,
        args.folds,
        args.fold_seed,
        args.fold_subset,
    )
