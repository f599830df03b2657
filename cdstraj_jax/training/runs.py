"""A training run on disk: its workdir, its config record, its checkpoints; loading it back.

A run's workdir holds ``config.json`` (:func:`cdstraj_jax.config.to_record`: the config
with its format version), ``metrics.jsonl``, TensorBoard events and ``checkpoints/{last,
best}`` (:class:`~cdstraj_jax.training.checkpoint.Checkpointer`). This module is what reads
and prepares one, for training (:func:`prepare_workdir`, :func:`init_from_run`) and for
evaluation (:func:`load_run`, which :mod:`cdstraj_jax.evaluation.evaluate` re-exports). It
imports nothing of evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import optax

from cdstraj_jax.config import Config, config_diff, from_dict, to_dict, to_record
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import write_json
from cdstraj_jax.training.checkpoint import CHECKPOINT_KINDS, Checkpointer
from cdstraj_jax.training.state import TrainState, init_state, with_params
from cdstraj_jax.training.step import make_optimizer

CONFIG_FILE = "config.json"
"""A run's config record, in its workdir."""


def has_checkpoint(workdir: str | os.PathLike) -> bool:
    """Whether ``workdir`` holds a checkpoint to resume from (a run killed before its first save
    leaves an empty ``checkpoints/last``, which is nothing to resume)."""
    last = Path(workdir) / "checkpoints" / "last"
    return last.is_dir() and any(last.iterdir())


def read_config(workdir: str | os.PathLike) -> Config:
    """The config of the run in ``workdir``, from its ``config.json`` of any format
    (:func:`~cdstraj_jax.config.migrate`).

    Raises:
        InputError: ``workdir`` is not a run (with a hint where it holds runs, or is a demo's
            directory), or its record does not read.
    """
    workdir = Path(workdir)
    path = workdir / CONFIG_FILE
    if not path.exists():
        runs = workdir.glob(f"*/{CONFIG_FILE}") if workdir.is_dir() else []
        runs = sorted(p.parent for p in runs)[:3]
        hint = f"; its run is {runs[0]}" if len(runs) == 1 else ""
        if len(runs) > 1:
            hint = f"; it holds runs: {', '.join(map(str, runs))}"
        if (workdir / "results.json").exists() and (workdir / "train").is_dir():
            hint = f" but a demo directory{hint}"
        raise InputError(workdir, f"not a training workdir (no {CONFIG_FILE}){hint}")
    try:
        return from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError, AttributeError) as e:  # InputError too
        raise InputError(path, f"not a readable run config ({e})") from None


def prepare_workdir(workdir: Path, cfg: Config, *, resume: bool, write_config: bool = True) -> None:
    """Checks ``workdir`` against ``cfg`` before any work; writes ``config.json`` (unless
    ``write_config`` is false: the processes of a multi-process run other than process 0).

    Raises:
        InputError: the workdir was made with another config (a record of an older format is
            compared as migrated), or holds checkpoints and ``resume`` is false, or ``resume``
            is asked for with nothing to resume.
    """
    cfg_path = workdir / CONFIG_FILE
    if cfg_path.exists():
        diff = config_diff(to_dict(read_config(workdir)), to_dict(cfg))
        if diff:
            key, (a, b) = next(iter(diff.items()))
            raise InputError(
                cfg_path,
                f"workdir was made with another config ('{key}': {a!r} there, {b!r} now; "
                f"{len(diff)} difference(s)); use a new --workdir",
            )
    has_ckpt = has_checkpoint(workdir)
    if has_ckpt and not resume:
        raise InputError(
            workdir, "holds checkpoints; pass --resume to continue it, or use a new --workdir"
        )
    if resume and not has_ckpt:
        raise InputError(workdir, "--resume: no checkpoint to resume from")
    workdir.mkdir(parents=True, exist_ok=True)
    if write_config:
        write_json(cfg_path, to_record(cfg))


def load_run(workdir: str | os.PathLike, *, which: str = "best", data: SampleDataset | None = None):
    """``(cfg, params, step)`` of a training run's best (or last) checkpoint; ``params`` are
    its moving average where the run kept one (``train.ema_decay``).

    Args:
        which: ``"best"`` (the last where no validation picked one) or ``"last"``.
        data: the samples the run will be scored on; they are checked against the run's
            data config before any checkpoint is read.

    Raises:
        InputError: not a run, incompatible data, no checkpoint, or an unreadable one.
    """
    workdir = Path(workdir)
    cfg = read_config(workdir)
    if data is not None:
        data.check_compatible(cfg.data)
    if not has_checkpoint(workdir):  # before the checkpointer, which would make its folders
        raise InputError(workdir, "holds no checkpoint yet (train it, or --resume it, first)")
    ck = Checkpointer(workdir)
    try:
        if which == "best" and ck.best.best_step() is None:
            which = "last"
        # shapes only: restoring needs the structure, and building real arrays would compile
        # every initializer eagerly (seconds per load)
        target = jax.eval_shape(lambda: init_state(cfg, make_optimizer(cfg, 1)))
        try:
            state, meta = ck.restore(target, which=which)
        except InputError:
            raise
        except Exception as e:  # orbax's own error for a corrupt or truncated checkpoint
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
            raise InputError(
                workdir / "checkpoints" / which,
                f"checkpoint is unreadable ({type(e).__name__}: {first})",
            ) from None
        return cfg, state.eval_params, int(meta["step"])
    finally:
        ck.close()


def init_from_run(
    state: TrainState,
    optimizer: optax.GradientTransformation,
    workdir: str | os.PathLike,
    which: str | None = None,
) -> TrainState:
    """``state`` with the parameters of ``workdir``'s best (or last) checkpoint (its average,
    if it kept one) and a fresh optimizer; this run's average, if it keeps one, starts from
    them too.

    Args:
        which: ``"best"`` (or ``None``) or ``"last"``: ``train.init_from_checkpoint``.

    Raises:
        InputError: ``which`` is neither, ``workdir`` is not a run, or its parameters do not
            fit this model.
    """
    which = "best" if which is None else which
    if which not in CHECKPOINT_KINDS:
        raise InputError(
            None,
            f"train.init_from_checkpoint: unknown value {which!r} "
            f"(one of {', '.join(CHECKPOINT_KINDS)})",
        )
    _, pre, _ = load_run(workdir, which=which)
    want = jax.tree.map(lambda x: (x.shape, x.dtype), state.params.state)
    got = jax.tree.map(lambda x: (x.shape, x.dtype), pre.state)
    if jax.tree.structure(want) != jax.tree.structure(got) or jax.tree.leaves(
        want
    ) != jax.tree.leaves(got):
        diff = config_diff(to_dict(pre.arch.model), to_dict(state.params.arch.model))
        raise InputError(
            workdir,
            f"train.init_from: its parameters do not fit this model (model config differs: {diff})",
        )
    return with_params(state, dataclasses.replace(state.params, state=pre.state), optimizer)
